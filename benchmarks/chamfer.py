"""Nearest-neighbour terms without a (B, N, M) array: memory and time against the matrix product.

    python benchmarks/chamfer.py [--batches 8,32] [--reps 5]

The validation's object Chamfer (training.task._chamfer, metric) and the optional Chamfer loss
(losses.vertex_chamfer, its gradient) find each vertex's nearest in the other set. Before session
33 both took the squared distances as |a|^2 - 2 a.b + |b|^2, one batched matrix product whose
(B, N, M) output XLA keeps whole (the 'matmul' form, re-created here as the baseline); now the
distances are written per coordinate inside an argmin, which XLA fuses into the reduction, and
each nearest distance is recomputed from its point (losses.nearest_indices: the 'fused' form).

Sets: two level-4 icospheres (2562 points each, the object template), random radii per example.
For each batch: XLA's temporary memory of the compiled call (memory_analysis) and its median time
(forms timed in turns, jit, after one warm call), the ratios matmul / fused, and the largest
difference of the values (metric) and gradients (loss).
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np


def matmul_sq_distances(a, b):  # the pre-session-33 form (losses.pairwise_sq_distances)
    return (jnp.sum(a * a, -1)[:, :, None] - 2.0 * jnp.einsum("bnc,bmc->bnm", a, b)
            + jnp.sum(b * b, -1)[:, None, :])


def matmul_metric(a, b):
    d2 = matmul_sq_distances(a, b)
    near = lambda axis: jnp.sqrt(jnp.maximum(d2.min(axis), 0.0))
    return 0.5 * (near(2).mean(1) + near(1).mean(1))


def matmul_loss(p, t):
    d2 = matmul_sq_distances(jax.lax.stop_gradient(p), jax.lax.stop_gradient(t))
    to_t = jnp.take_along_axis(t, jnp.argmin(d2, 2)[..., None], 1)
    to_p = jnp.take_along_axis(p, jnp.argmin(d2, 1)[..., None], 1)
    return jnp.mean(jnp.sum(jnp.square(p - to_t), -1).mean(-1) + jnp.sum(jnp.square(t - to_p), -1).mean(-1))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", default="8,32")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    import sgf_jax  # noqa: F401  (the XLA:CPU flags, as in every sgf_jax run)
    from sgf_jax.geometry.icosphere import icosphere
    from sgf_jax.models import losses
    from sgf_jax.training.task import _chamfer

    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, load "
          f"average {os.getloadavg()[0]:.2f} at start")
    forms = {"metric": {"matmul": matmul_metric, "fused": _chamfer},
             "loss grad": {"matmul": jax.grad(matmul_loss), "fused": jax.grad(losses.vertex_chamfer)}}
    sphere = np.asarray(icosphere(4)[0], np.float32)
    rng = np.random.default_rng(0)
    for batch in (int(b) for b in args.batches.split(",")):
        a = jnp.asarray(sphere[None] * rng.uniform(0.5, 1.0, (batch, 1, 1)), jnp.float32)
        b = jnp.asarray(sphere[None] * rng.uniform(0.5, 1.0, (batch, 1, 1)) + 0.01, jnp.float32)
        for what, fns in forms.items():
            compiled = {name: jax.jit(f).lower(a, b).compile() for name, f in fns.items()}
            temp = {name: c.memory_analysis().temp_size_in_bytes for name, c in compiled.items()}
            outs = {name: np.asarray(jax.block_until_ready(c(a, b))) for name, c in compiled.items()}
            times = {name: [] for name in compiled}
            for _ in range(args.reps):
                for name, c in compiled.items():
                    t = time.perf_counter()
                    jax.block_until_ready(c(a, b))
                    times[name].append(time.perf_counter() - t)
            med = {name: statistics.median(t) for name, t in times.items()}
            for name in compiled:
                print(f"batch {batch:3d}  {what:9s} {name:6s}  XLA temp {temp[name] / 2**20:8.1f} MiB  "
                      f"median {med[name] * 1e3:8.1f} ms")
            print(f"batch {batch:3d}  {what:9s} fused vs matmul: {temp['matmul'] / max(temp['fused'], 1):6.0f}x "
                  f"less memory, {med['matmul'] / med['fused']:4.2f}x the speed, max |difference| "
                  f"{np.max(np.abs(outs['matmul'] - outs['fused'])):.1e}  [load {os.getloadavg()[0]:.1f}]",
                  flush=True)


if __name__ == "__main__":
    main()
