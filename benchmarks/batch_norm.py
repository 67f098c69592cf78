"""BatchNorm and conv bias: flax's (autodiff of nn.BatchNorm, `y + bias`) vs sgf_jax.models.norm's
(custom backward, per-channel sums in XLA:CPU's fast row layout), in the voxel CNNs' train step.

    python benchmarks/batch_norm.py                      # tiny (32^3 / 16^3, batch 8) and paper (88^3 / 44^3, batch 1)
    python benchmarks/batch_norm.py --configs tiny --reps 7

One training-mode fwd+bwd step of PoseNet / VoxelNet ('stacked2d' convolutions, as benchmarks/
networks.py times it), built once with flax's layers (the baseline: what sgf_jax used before) and
once as shipped, compiled ahead of time, timed in turns (one step of each per round); prints the
medians, the ratio, and how far the two steps' gradients are apart (relative L2 over all
parameters). Also the per-channel sum alone: jnp.sum over (B, X, Y, Z) vs models.norm.channel_sum.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sgf_jax.models import conv3d, layers, norm
from sgf_jax.models.posenet import PoseNet, PoseNetConfig
from sgf_jax.models.voxelnet import VoxelNet, VoxelNetConfig

CONFIGS = {"tiny": {"posenet": (32, 8), "voxelnet": (16, 8)},
           "paper": {"posenet": (88, 1), "voxelnet": (44, 1)}}


def flax_batch_norm(train, dtype, name=None):
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, dtype=dtype,
                        name=name)


def _build(net: str, grid: int, batch: int, variant: str):
    """Compiled fwd+bwd step and its arguments, the layers patched to `variant` while tracing."""
    shipped = (layers.batch_norm, conv3d.add_bias)
    if variant == "flax":
        layers.batch_norm, conv3d.add_bias = flax_batch_norm, lambda y, b: y + b
    try:
        model = (PoseNet(PoseNetConfig(grid=grid, conv_impl="stacked2d")) if net == "posenet"
                 else VoxelNet(VoxelNetConfig(grid=grid, conv_impl="stacked2d")))
        rng = np.random.default_rng(0)
        vd = (rng.random((batch, grid, grid, grid, 1)) < 0.03).astype(np.float32)
        x = jnp.asarray(vd if net == "posenet" else np.concatenate(
            [vd, rng.random((batch, grid, grid, grid, 29), np.float32)], -1))
        variables = model.init(jax.random.PRNGKey(0), x[:1])

        def loss(params, batch_stats, x):
            outs, _ = model.apply({"params": params, "batch_stats": batch_stats}, x, train=True,
                                  mutable=["batch_stats"])
            out = outs[0] if net == "voxelnet" else outs
            return sum(jnp.mean(jnp.square(o)) for o in jax.tree.leaves(out))

        args = (variables["params"], variables["batch_stats"], x)
        compiled = jax.jit(jax.grad(loss)).lower(*args).compile()
    finally:
        layers.batch_norm, conv3d.add_bias = shipped
    return compiled, args


def _rel_l2(a, b) -> float:
    da = np.concatenate([np.ravel(np.asarray(t, np.float64)) for t in jax.tree.leaves(a)])
    db = np.concatenate([np.ravel(np.asarray(t, np.float64)) for t in jax.tree.leaves(b)])
    return float(np.linalg.norm(da - db) / max(np.linalg.norm(db), 1e-30))


def _time(fn, *args) -> float:
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t


def channel_sums(reps: int) -> None:
    for shape in [(8, 32, 32, 32, 8), (8, 16, 16, 16, 32), (1, 88, 88, 88, 16), (1, 44, 44, 44, 32)]:
        x = jnp.asarray(np.random.default_rng(0).random(shape, np.float32))
        plain = jax.jit(lambda x: jnp.sum(x, axis=(0, 1, 2, 3)))
        ours = jax.jit(norm.channel_sum)
        for f in (plain, ours):
            jax.block_until_ready(f(x))
        tp, to = [], []
        for _ in range(reps):
            tp.append(_time(plain, x))
            to.append(_time(ours, x))
        p, o = statistics.median(tp), statistics.median(to)
        print(f"channel sum {str(shape):22s} jnp.sum {p * 1e3:7.2f} ms   channel_sum {o * 1e3:7.2f} ms"
              f"   {p / o:5.2f}x", flush=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", default="tiny,paper")
    p.add_argument("--nets", default="posenet,voxelnet")
    p.add_argument("--reps", type=int, default=5)
    args = p.parse_args(argv)
    print(f"jax {jax.__version__} backend {jax.default_backend()}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    channel_sums(max(args.reps, 10))
    for config in args.configs.split(","):
        for net in args.nets.split(","):
            grid, batch = CONFIGS[config][net]
            base, base_args = _build(net, grid, batch, "flax")
            ours, ours_args = _build(net, grid, batch, "sgf_jax")
            grads = base(*base_args), ours(*ours_args)  # warm-up, and the gradients compared
            tb, to = [], []
            for _ in range(args.reps):
                tb.append(_time(base, *base_args))
                to.append(_time(ours, *ours_args))
            b, o = statistics.median(tb), statistics.median(to)
            print(f"{net:8s} {config:5s} {grid}^3 b{batch}  fwd+bwd  flax BatchNorm + bias {b:7.3f} s"
                  f"   models.norm {o:7.3f} s   {b / o:5.2f}x   gradients rel. L2 {_rel_l2(*grads):.1e}"
                  f"  [load {os.getloadavg()[0]:.1f}]", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
