"""ShapeGraFormer's node features as a NodeSum vs built as (B, V, F): FLOPs, memory, time.

    python benchmarks/node_sum.py [--batch 2] [--reps 3] [--stats-batch 32] [--dtype float32]

Each GraFormer's input is the part's shared vector (B, 1715 at the paper size) plus a positional
embedding per node. Built (`model.shape.node_sum=false`, sgf_jax before session 4), that is a
(B, V, 1715) array per GraFormer, projected by the input ChebConv at B * V rows; as a
graformer.NodeSum (the default) the ChebConv projects the factors: B + V rows for the first-stage
GraFormers, B * parts rows + a (3, 1715) kernel for the refinement. Same values and gradients
(tests/models/test_graformer.py).

The paper-size ShapeGraFormer alone (grid 44, d = 128 x 5 layers, the 780-vertex procedural hand,
a 2562-vertex icosphere object, refinement over both) in training mode (dropout on), gradients of
all parameters and of F_V, jit. Prints for both forms XLA's FLOP count and memory analysis of the
compiled step at --stats-batch (compiled, not run) and the fwd+bwd median at --batch, timed in
turns, with the ratio.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp


def build(node_sum: bool, dtype: str):
    from sgf_jax.geometry.icosphere import icosphere
    from sgf_jax.hands import get_hand_model
    from sgf_jax.models.shape_graformer import ShapeGraFormer, ShapeGraFormerConfig
    from sgf_jax.models.voxelnet import VoxelNetConfig

    hand = get_hand_model("procedural")
    cfg = ShapeGraFormerConfig(node_sum=node_sum, dtype=dtype)
    model = ShapeGraFormer(cfg, hand.template_verts, hand.faces, *icosphere(4))
    return model, cfg, VoxelNetConfig(grid=cfg.grid).fv_channels


def inputs(batch, g, c, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 3)
    return (jax.random.normal(k[0], (batch, g // 4, g // 4, g // 4, c)),
            jax.random.normal(k[1], (batch, g, g, g, 2)),
            (jax.random.uniform(k[2], (batch, g, g, g, 1)) > 0.8).astype(jnp.float32))


def step_fn(model):
    def loss(params, f_v, logits, vd, rng, batch_stats):
        out, _ = model.apply({"params": params, "batch_stats": batch_stats}, f_v, logits, vd,
                             train=True, rngs={"dropout": rng}, mutable=["batch_stats"])
        return sum(jnp.sum(jnp.sin(v.astype(jnp.float32))) for v in out.values())
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))


def stats(model, params, args):
    lowered = step_fn(model).lower(params, *args)
    cost = lowered.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    m = lowered.compile().memory_analysis()
    mem = (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) if m else float("nan")
    return float(cost.get("flops", float("nan"))), mem


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=2, help="batch of the timed steps")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--stats-batch", type=int, default=32, help="batch of the FLOP / memory figures (0: skip)")
    ap.add_argument("--dtype", default="float32")
    args = ap.parse_args()
    import sgf_jax  # noqa: F401  (the XLA:CPU flags, as in every sgf_jax run)
    jax.config.update("jax_default_prng_impl", "rbg")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, dtype "
          f"{args.dtype}, load average {os.getloadavg()[0]:.2f} at start")
    forms = {"built (B, V, F)": False, "NodeSum": True}
    models, params = {}, None
    for name, flag in forms.items():
        model, cfg, c = build(flag, args.dtype)
        models[name] = model
        if params is None:  # one set of parameters for both (the same tree)
            variables = jax.jit(model.init)(jax.random.PRNGKey(0), *inputs(1, cfg.grid, c))
            params, batch_stats = variables["params"], variables["batch_stats"]
    g = cfg.grid
    if args.stats_batch:
        ref = None
        for name, model in models.items():
            flops, mem = stats(model, params, (*inputs(args.stats_batch, g, c), jax.random.PRNGKey(1),
                                               batch_stats))
            ratio = "" if ref is None else f"   {ref[0] / flops:.2f}x fewer FLOPs, {ref[1] / mem:.2f}x less memory"
            ref = ref or (flops, mem)
            print(f"batch {args.stats_batch:3d}  {name:16s} {flops / 1e9:9.1f} GFLOP/step  XLA memory "
                  f"{mem / 2**30:7.2f} GiB{ratio}", flush=True)
    x = (*inputs(args.batch, g, c), jax.random.PRNGKey(1), batch_stats)
    fns = {name: step_fn(m) for name, m in models.items()}
    outs = {name: jax.block_until_ready(fn(params, *x)) for name, fn in fns.items()}  # compile + warm
    (l0, g0), (l1, g1) = outs.values()
    # the whole gradient's relative L2 difference (per-leaf maxima are dominated by ReLU kinks in
    # training mode: a 1e-6 relative perturbation of F_V alone moves some leaves by 1e-3 in
    # float32; in float64 the two forms agree to 1e-6 in every leaf whose gradient is not 0)
    diff = jnp.sqrt(sum(jnp.sum((u - v) ** 2) for u, v in zip(jax.tree.leaves(g0), jax.tree.leaves(g1))))
    norm = jnp.sqrt(sum(jnp.sum(u ** 2) for u in jax.tree.leaves(g0)))
    times = {name: [] for name in fns}
    for _ in range(args.reps):
        for name, fn in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(params, *x))
            times[name].append(time.perf_counter() - t)
    med = {name: statistics.median(t) for name, t in times.items()}
    base = med["built (B, V, F)"]
    for name, t in med.items():
        print(f"batch {args.batch:3d}  {name:16s} fwd+bwd median {t:8.3f} s ({args.reps} reps)  "
              f"{base / t:5.2f}x  [load {os.getloadavg()[0]:.1f}]")
    print(f"NodeSum vs built: loss relative difference {abs(float(l1 - l0)) / abs(float(l0)):.1e}, "
          f"gradient relative L2 difference {float(diff / norm):.1e}")


if __name__ == "__main__":
    main()
