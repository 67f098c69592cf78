"""Per-layer 3D convolution timings: XLA's native conv3d vs the project's lowerings vs PyTorch.

    python benchmarks/conv3d.py                           # all layers, batch 1
    python benchmarks/conv3d.py --layers pose_front,pose_44_k3 --impls xla,stacked2d,direct,torch

The layers are the representative convolutions of PoseNet (k7 front at 88^3, k3 / k1 at 44^3 to
11^3, the k2 s2 transposed upsamplings) and VoxelNet (Inception k1 / k3 / k5 at 44^3 and 22^3).
fwd = y = conv(x, w); fwd+bwd = gradients of sum(y^2 * probe) w.r.t. x and w (w only for the first
layer, whose input is data, as in the network); the square makes the forward part of the gradient
program (a linear loss would let XLA skip it, PyTorch would not). Compilation is ahead of time and not timed.
The inputs are unit normals, except the front layer's: the network's, a binary occupancy grid with
3% of the voxels set (the voxelised depth; networks.py's input), which the C++ kernel's sparse path
for one input channel runs over (cpu_conv3d.cc); `--dense-front` gives it unit normals too.
Prints the median milliseconds and each impl's speed-up over 'xla' and over 'torch', all measured
in this run.
"""
from __future__ import annotations

import argparse
import os
import statistics

import jax
import jax.numpy as jnp
import numpy as np

from _timing import times_s
from sgf_jax.models import conv3d as c3

# name -> (grid, Cin, Cout, kernel, transposed, grad of input)
LAYERS = {
    "pose_front": (88, 1, 16, 7, False, False),
    "pose_44_k3": (44, 32, 32, 3, False, True),
    "pose_44_k1": (44, 32, 32, 1, False, True),
    "pose_22_k3": (22, 64, 64, 3, False, True),
    "pose_11_k3": (11, 128, 128, 3, False, True),
    "pose_up_11": (11, 128, 64, 2, True, True),
    "pose_up_22": (22, 64, 32, 2, True, True),
    "vox_44_k1": (44, 30, 8, 1, False, True),
    "vox_44_k3": (44, 30, 16, 3, False, True),
    "vox_44_k5": (44, 30, 32, 5, False, True),
    "vox_22_k5": (22, 56, 64, 5, False, True),
}


def _median_s(fn, reps: int) -> float:
    return statistics.median(times_s(fn, reps))


def layer_input(layer, batch: int, dense_front: bool = False) -> np.ndarray:
    """The layer's input: unit normals, or for the one-channel front layer (unless dense_front)
    a binary occupancy grid with 3% of the voxels set."""
    grid, cin = layer[:2]
    rng = np.random.default_rng(0)
    if cin == 1 and not dense_front:
        return (rng.random((batch, grid, grid, grid, cin)) < 0.03).astype(np.float32)
    return rng.standard_normal((batch, grid, grid, grid, cin)).astype(np.float32)


def jax_times(layer, batch: int, impl: str, reps: int, dense_front: bool = False) -> tuple[float, float]:
    if impl == "direct27":  # 'direct' with every 3^3 conv in the direct form, not Winograd's
        with c3.without_winograd():
            return jax_times(layer, batch, "direct", reps, dense_front)
    grid, cin, cout, k, transposed, grad_x = layer
    rng = np.random.default_rng(1)
    x = jnp.asarray(layer_input(layer, batch, dense_front))
    w = jnp.asarray(0.05 * rng.standard_normal((k, k, k, cin, cout)), jnp.float32)
    if transposed:
        fn = lambda x, w: c3.conv_transpose3d(x, w, k, impl)
    else:
        fn = lambda x, w: c3.conv3d(x, w, 1, "SAME", impl)
    probe = jax.eval_shape(fn, x, w)
    probe = jnp.asarray(rng.standard_normal(probe.shape), jnp.float32)
    fwd = jax.jit(fn).lower(x, w).compile()
    loss = lambda x, w, probe: jnp.sum(jnp.square(fn(x, w)) * probe)  # probe an argument: no constant folding
    bwd = jax.jit(jax.grad(loss, argnums=(0, 1) if grad_x else 1)).lower(x, w, probe).compile()
    return (_median_s(lambda: jax.block_until_ready(fwd(x, w)), reps),
            _median_s(lambda: jax.block_until_ready(bwd(x, w, probe)), reps))


def torch_times(layer, batch: int, reps: int, dense_front: bool = False) -> tuple[float, float]:
    import torch
    import torch.nn.functional as F

    grid, cin, cout, k, transposed, grad_x = layer
    x = torch.from_numpy(np.ascontiguousarray(np.moveaxis(layer_input(layer, batch, dense_front), -1, 1)))
    x.requires_grad_(grad_x)
    shape = (cin, cout, k, k, k) if transposed else (cout, cin, k, k, k)
    w = torch.randn(*shape).mul_(0.05).requires_grad_(True)
    fn = (lambda: F.conv_transpose3d(x, w, stride=k)) if transposed else (lambda: F.conv3d(x, w, padding=k // 2))
    probe = torch.randn_like(fn().detach())

    def fwd():
        with torch.no_grad():
            fn()

    def bwd():
        x.grad = w.grad = None
        (fn().square() * probe).sum().backward()

    fwd(), bwd()  # warm-up
    return _median_s(fwd, reps), _median_s(bwd, reps)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--layers", default=",".join(LAYERS))
    p.add_argument("--impls", default="xla,stacked2d,direct27,direct,torch",
                   help="Conv3D impls (xla = native baseline; direct27 = direct without Winograd) and/or 'torch'")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--xla-reps", type=int, default=1, help="repetitions of the slow native baseline")
    p.add_argument("--dense-front", action="store_true",
                   help="unit normals into the one-channel front layer too (not the network's sparse input)")
    args = p.parse_args(argv)
    impls = args.impls.split(",")
    if "torch" in impls:
        try:
            import torch  # noqa: F401
        except ImportError:
            print("torch not importable: skipping it (pip install -e '.[bench]')")
            impls.remove("torch")
    print(f"jax {jax.__version__} backend {jax.default_backend()}, {os.cpu_count()} CPUs, "
          f"batch {args.batch}, load average {os.getloadavg()[0]:.2f} at start")
    print(f"{'layer':11s} {'impl':14s} {'fwd ms':>9s} {'fwd+bwd ms':>11s}   speed-up fwd / fwd+bwd")
    totals: dict[str, list[float]] = {}
    for name in args.layers.split(","):
        layer = LAYERS[name]
        res = {}
        for impl in impls:
            if impl == "torch":
                res[impl] = torch_times(layer, args.batch, args.reps, args.dense_front)
            else:
                res[impl] = jax_times(layer, args.batch, impl, args.xla_reps if impl == "xla" else args.reps,
                                      args.dense_front)
            tot = totals.setdefault(impl, [0.0, 0.0])
            tot[0] += res[impl][0]
            tot[1] += res[impl][1]
            line = f"{name:11s} {impl:14s} {res[impl][0] * 1e3:9.1f} {res[impl][1] * 1e3:11.1f}"
            for base in ("xla", "direct27", "torch"):
                if base in res and base != impl:
                    line += (f"   {res[base][0] / res[impl][0]:5.2f}x / {res[base][1] / res[impl][1]:5.2f}x"
                             f" vs {base}")
            print(line, f" [load {os.getloadavg()[0]:.1f}]", flush=True)
    print("sum over layers (fwd ms, fwd+bwd ms):",
          ", ".join(f"{k} {v[0] * 1e3:.0f} / {v[1] * 1e3:.0f}" for k, v in totals.items()))
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
