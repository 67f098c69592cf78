"""BatchNorm and conv bias: flax's (autodiff of nn.BatchNorm, `y + bias`) vs sgf_jax.models.norm's
(custom backward; the conv bias added inside the BatchNorm), its per-channel sums either in XLA:CPU's
fast row layout (pure XLA, as exports run it) or on the project's C++ statistics kernels (the
default on one CPU device), in the voxel CNNs' train step.

    python benchmarks/batch_norm.py                      # tiny (32^3 / 16^3, batch 8) and paper (88^3 / 44^3, batch 1)
    python benchmarks/batch_norm.py --configs tiny --reps 7

One training-mode fwd+bwd step of PoseNet / VoxelNet (--conv-impl convolutions, as benchmarks/
networks.py times it; 'direct' is what 'auto' runs on CPU), built with flax's layers (the baseline:
what sgf_jax used before session 5), with models.norm's sums in pure XLA (its kernels switched off
while tracing) and as shipped (C++ kernels),
compiled ahead of time, timed in turns (one step of each per round); prints the medians, the
ratios against flax's, and how far each step's gradients are from flax's (relative L2 over all
parameters). Also the per-channel sum alone: jnp.sum over (B, X, Y, Z) vs models.norm.channel_sum
(the kernel where it runs).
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


def _build(net: str, grid: int, batch: int, variant: str, conv_impl: str):
    """Compiled fwd+bwd step and its arguments, the layers patched to `variant` while tracing."""
    shipped = (layers.batch_norm, conv3d.add_bias, layers.conv_bn, norm._kernels)
    if variant == "flax":
        layers.batch_norm, conv3d.add_bias = flax_batch_norm, lambda y, b: y + b
        layers.conv_bn = lambda x, conv_mod, bn_mod: bn_mod(conv_mod(x))
    if variant == "xla":
        norm._kernels = lambda x: False
    try:
        model = (PoseNet(PoseNetConfig(grid=grid, conv_impl=conv_impl)) if net == "posenet"
                 else VoxelNet(VoxelNetConfig(grid=grid, conv_impl=conv_impl)))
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
        layers.batch_norm, conv3d.add_bias, layers.conv_bn, norm._kernels = shipped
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
    """Per-channel sums alone, and BatchNorm's batch statistics (mean and variance of x + shift)."""
    for shape in [(8, 32, 32, 32, 8), (8, 16, 16, 16, 32), (1, 88, 88, 88, 16), (1, 44, 44, 44, 32)]:
        x = jnp.asarray(np.random.default_rng(0).random(shape, np.float32))
        shift = jnp.zeros(shape[-1:], jnp.float32)
        fns = {"jnp.sum": jax.jit(lambda x: jnp.sum(x, axis=(0, 1, 2, 3)))}
        with conv3d.portable():  # pure XLA: the row-layout sums
            fns["channel_sum XLA"] = jax.jit(norm.channel_sum).lower(x).compile()
            fns["stats XLA"] = jax.jit(lambda x: norm._stats(x, shift)[:2]).lower(x).compile()
        fns["channel_sum C++"] = jax.jit(norm.channel_sum).lower(x).compile()
        fns["stats C++"] = jax.jit(lambda x: norm._stats(x, shift)[:2]).lower(x).compile()
        for f in fns.values():
            jax.block_until_ready(f(x))
        times = {k: [] for k in fns}
        for _ in range(reps):
            for k, f in fns.items():
                times[k].append(_time(f, x))
        m = {k: statistics.median(t) * 1e3 for k, t in times.items()}
        print(f"{str(shape):20s} sum: jnp.sum {m['jnp.sum']:6.2f} ms  row layout {m['channel_sum XLA']:6.2f} ms"
              f"  C++ {m['channel_sum C++']:6.2f} ms ({m['jnp.sum'] / m['channel_sum C++']:5.2f}x jnp.sum)   "
              f"mean + var: XLA {m['stats XLA']:6.2f} ms  C++ {m['stats C++']:6.2f} ms"
              f" ({m['stats XLA'] / m['stats C++']:5.2f}x)", flush=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", default="tiny,paper")
    p.add_argument("--nets", default="posenet,voxelnet")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--conv-impl", default="direct", help="the networks' conv3d impl (direct, stacked2d, ...)")
    p.add_argument("--no-sums", action="store_true", help="skip the per-channel sums alone")
    args = p.parse_args(argv)
    print(f"jax {jax.__version__} backend {jax.default_backend()}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    if not args.no_sums:
        channel_sums(max(args.reps, 10))
    for config in args.configs.split(","):
        for net in args.nets.split(","):
            grid, batch = CONFIGS[config][net]
            variants = ("flax", "xla", "kernels")
            built = {v: _build(net, grid, batch, v, args.conv_impl) for v in variants}
            grads = {v: f(*a) for v, (f, a) in built.items()}  # warm-up, and the gradients compared
            times = {v: [] for v in variants}
            for _ in range(args.reps):
                for v, (f, a) in built.items():
                    times[v].append(_time(f, *a))
            med = {v: statistics.median(t) for v, t in times.items()}
            print(f"{net:8s} {config:5s} {grid}^3 b{batch}  {args.conv_impl} fwd+bwd  flax BatchNorm + bias {med['flax']:7.3f} s"
                  f"   models.norm XLA sums {med['xla']:7.3f} s ({med['flax'] / med['xla']:4.2f}x)"
                  f"   C++ statistics {med['kernels']:7.3f} s ({med['flax'] / med['kernels']:4.2f}x, "
                  f"{med['xla'] / med['kernels']:4.2f}x vs XLA sums)   gradients rel. L2 vs flax "
                  f"{_rel_l2(grads['xla'], grads['flax']):.1e} / {_rel_l2(grads['kernels'], grads['flax']):.1e}"
                  f"  [load {os.getloadavg()[0]:.1f}]", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
