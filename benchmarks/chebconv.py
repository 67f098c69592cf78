"""ChebConv forms side by side: dense vs segment_sum vs sorted segments vs padded-neighbour gather vs
the C++ kernel (cpu_kernel: each Chebyshev term one pass over A's CSR rows, graph_ops.chebyshev_basis).

    python benchmarks/chebconv.py [--reps 15] [--batch 8] [--features 128]

Graph: the union of the level-4 icosphere (2562 vertices) and the procedural hand (780 vertices,
the ~778-vertex MANO stand-in) = 3342 nodes, A_hat of geometry.graph. K = 2 (three terms).
Two measurements per form, each fwd and fwd+bwd (gradient w.r.t. the input), jitted, medians:
  'basis': the sparse part alone, [X, T1 X, T2 X] with T1 X = L X and T2 X = 2 L T1 X - X
           (two propagations; graph_ops.chebyshev_basis);
  'layer': the whole ChebConv layer F -> F (basis + the (K+1) F x F projections + bias); its
           fwd+bwd also with the gradients w.r.t. the kernel and bias (as in training).
Also timed: the layer's projection alone as XLA's dot ((B N, 3F) @ (3F, F)), the floor of a layer whose
propagations cost little next to it; each layer's forward is printed as a multiple of it.
Ratios are against segment_sum and dense measured in the same run; the forms are timed in turns
(each round runs every form --burst times in a row and times all but the first call, which takes
the previous form's buffer release: _round_robin) so a shared machine's changing load hits all of
them alike. All forms must agree (checked here too, max abs difference printed).

    python benchmarks/chebconv.py --reps 10 --forms segment_sum,cpu_kernel,dense [--burst 1]
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np


def _graph():
    from sgf_jax.geometry.graph import mesh_graph, union
    from sgf_jax.geometry.icosphere import icosphere
    _, sphere_faces = icosphere(4)
    sphere = mesh_graph(sphere_faces, 2562)
    try:
        from sgf_jax.hands import get_hand_model
        hand = get_hand_model("procedural")
        hand_graph, what = mesh_graph(hand.faces, hand.num_verts), f"procedural hand ({hand.num_verts} v)"
    except Exception as e:  # pragma: no cover - the hands package is part of the project
        _, f3 = icosphere(3)
        hand_graph, what = mesh_graph(f3, 642), f"icosphere 3 (642 v; hand unavailable: {e})"
    return union(hand_graph, sphere), what


def _round_robin(fns: dict, x, reps: int, burst: int) -> tuple[dict, dict]:
    """Median ms of each jitted fn, timed in turns so that a shared, fluctuating machine load hits
    every form alike: each of `reps` rounds runs every form `burst` times in a row and times all
    but the first of them. XLA releases a call's large buffers after its results are ready (the
    segment_sum forms' ~130 MB, mapped afresh and unmapped on every call under glibc's defaults),
    and that work slows whatever runs next (printed: the untimed first calls, e.g. the C++ layer's
    forward ~23 ms there vs ~17 ms timed; benchmarks/README, session 16). The untimed first call
    of a burst takes the previous form's release, so each form's timed calls carry its own.
    burst=1: every call timed, each right after another form.
    Returns the medians (ms) and, for burst > 1, those of the untimed first calls too, and each
    form's median minor page faults per timed call (getrusage: the kernel zero-filling freshly
    mapped memory)."""
    for fn in fns.values():
        jax.block_until_ready(fn(x))  # compile + warm up
    times = {k: [] for k in fns}
    first = {k: [] for k in fns}
    faults = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            for i in range(burst):
                f0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
                jax.block_until_ready(fn(x))
                t, f = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
                if burst > 1 and i == 0:
                    first[k].append(t)
                else:
                    times[k].append(t)
                    faults[k].append(f)
    med = lambda d, scale=1e3: {k: statistics.median(v) * scale for k, v in d.items() if v}
    return med(times), med(first), med(faults, 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--features", type=int, default=128)
    ap.add_argument("--forms", default="dense,segment_sum,sorted_segment,gather,cpu_kernel")
    ap.add_argument("--burst", type=int, default=3,
                    help="calls of one form in a row per round, all but the first timed (1: each call timed, "
                         "right after another form's; _round_robin)")
    ap.add_argument("--thp", action="store_true",
                    help="restart with glibc's transparent-huge-page tunable first, as python -m sgf_jax.train does")
    args = ap.parse_args()
    if args.thp:
        from sgf_jax import runtime
        runtime.reexec_with_thp()

    from sgf_jax.models import graph_ops
    from sgf_jax.models.graformer import ChebConv

    graph, what = _graph()
    tables = graph_ops.tables_of(graph)
    n, f, b = graph.num_nodes, args.features, args.batch
    print(f"jax {jax.__version__} backend {jax.default_backend()} ({jax.devices()[0].device_kind}), "
          f"GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '')!r}; "
          f"graph: {what} + icosphere 4 -> N={n}, E={len(graph.senders)}, max in-degree "
          f"{tables.fwd_src.shape[1]}; F={f}, batch {b}, K=2; median of {args.reps} rounds x "
          f"{max(args.burst - 1, 1)} timed call(s) per form (--burst {args.burst})")
    x = jax.random.normal(jax.random.PRNGKey(0), (b, n, f), jnp.float32)
    w = graph.weights

    def basis(impl):
        return lambda x: graph_ops.chebyshev_basis(x, w, tables, 2, impl)  # [X, T1 X, T2 X]

    forms = args.forms.split(",")
    fns, outs = {}, {}
    for impl in forms:
        conv = ChebConv(f, graph, 2, impl)
        params = conv.init(jax.random.PRNGKey(1), x[:1])
        layer = lambda x, conv=conv, params=params: conv.apply(params, x)
        for kind, fn in (("basis", basis(impl)), ("layer", layer)):
            fwd = jax.jit(fn)
            bwd = jax.jit(jax.grad(lambda x, fn=fn: jnp.sum(jnp.square(fn(x)))))
            outs[impl, kind] = (np.asarray(fwd(x)), np.asarray(bwd(x)))
            fns[impl, kind, "fwd"], fns[impl, kind, "bwd"] = fwd, bwd
        # as in training: the gradients w.r.t. the input and the layer's kernel and bias
        train = jax.jit(jax.grad(lambda p, x, conv=conv: jnp.sum(jnp.square(conv.apply(p, x))), argnums=(0, 1)))
        fns[impl, "layer", "train"] = lambda x, train=train, params=params: train(params, x)
        outs[impl, "train"] = jax.tree.leaves(fns[impl, "layer", "train"](x))
    # the layer's projection alone, [X, T1 X, T2 X] (B N, 3F) @ W (3F, F), as XLA's own dot: the
    # floor of any layer form whose propagations are cheap next to it (timed in the same rounds)
    u = jnp.concatenate([x] * 3, -1).reshape(b * n, 3 * f)
    wk = jax.random.normal(jax.random.PRNGKey(2), (3 * f, f), jnp.float32)
    gemm = jax.jit(lambda u, wk: u @ wk)
    fns["projection", "gemm", "fwd"] = lambda x: gemm(u, wk)
    med, first, faults = _round_robin(fns, x, args.reps, max(args.burst, 1))
    results = {(i, k): (med[i, k, "fwd"], med[i, k, "bwd"]) for i in forms for k in ("basis", "layer")}
    for (impl, kind), (tf, tb) in results.items():
        extra = f"   fwd+bwd with the param grads {med[impl, kind, 'train']:8.1f} ms" if kind == "layer" else ""
        print(f"  {impl:15s} {kind}: fwd {tf:8.1f} ms   fwd+bwd {tb:8.1f} ms{extra}   page faults per call "
              f"{faults[impl, kind, 'fwd']:.0f} / {faults[impl, kind, 'bwd']:.0f}")
    if first:
        print("the untimed first call of each burst (right after another form's calls; not in the ratios):")
        for impl in forms:
            print(f"  {impl:15s} layer: fwd {first[impl, 'layer', 'fwd']:8.1f} ms   fwd+bwd "
                  f"{first[impl, 'layer', 'bwd']:8.1f} ms   with the param grads {first[impl, 'layer', 'train']:8.1f} ms")

    tg = med["projection", "gemm", "fwd"]
    print(f"the layer's projection alone, XLA's dot ({b * n} x {3 * f}) @ ({3 * f} x {f}): {tg:8.1f} ms "
          f"({2 * b * n * 3 * f * f / tg / 1e6:.0f} GFLOP/s); each layer's fwd as a multiple of it: "
          + ", ".join(f"{impl} {results[impl, 'layer'][0] / tg:.2f}x" for impl in forms))

    ref = forms[0]
    print(f"\nagreement with {ref} (max abs diff, fwd / grad):")
    for impl in forms[1:]:
        for kind in ("basis", "layer"):
            (a, ga), (c, gc) = outs[ref, kind], outs[impl, kind]
            print(f"  {impl:15s} {kind}: {np.abs(a - c).max():.2e} / {np.abs(ga - gc).max():.2e} "
                  f"(scale {np.abs(a).max():.1e} / {np.abs(ga).max():.1e})")
        rel = max(float(np.abs(u - v).max() / np.abs(v).max()) for u, v in zip(outs[impl, "train"], outs[ref, "train"]))
        print(f"  {impl:15s} layer grads of x, kernel, bias: max relative diff {rel:.2e}")
    print("\nspeed-up of each form (fwd / fwd+bwd):")
    for base in ("segment_sum", "dense"):
        if base not in forms:
            continue
        for impl in forms:
            if impl == base:
                continue
            for kind in ("basis", "layer"):
                (bf, bb), (tf, tb) = results[base, kind], results[impl, kind]
                extra = (f" / with param grads {med[base, kind, 'train'] / med[impl, kind, 'train']:5.1f}x"
                         if kind == "layer" else "")
                print(f"  {impl:15s} vs {base:11s} {kind}: {bf / tf:5.1f}x / {bb / tb:5.1f}x{extra}")


if __name__ == "__main__":
    main()
