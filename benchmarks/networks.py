"""PoseNet and VoxelNet forward+backward: XLA's native conv3d vs the project's lowerings vs PyTorch.

    python benchmarks/networks.py                       # paper (88^3 / 44^3, batch 1) and tiny (32 / 16, batch 8)
    python benchmarks/networks.py --configs tiny --impls stacked2d,direct,torch --reps 5
    python benchmarks/networks.py --nets posenet --configs paper --impls direct27,direct   # Winograd's gain
    python benchmarks/networks.py --impls direct,torch,torch_process --thp    # PyTorch in and out of this process

One training-mode step per repetition: BatchNorm on batch statistics, loss = mean of squared
outputs, gradients of all parameters (not of the input). Compilation is done ahead of time and not
timed, so the slow XLA-native baseline runs only --xla-reps times (1 by default at the paper size).
The entries are timed in turns (one step of each per round) and each prints its median seconds
per step, examples/s, and ratios against 'xla', 'stacked2d' and 'torch' measured in this same run.
In its turn each entry first runs --warm untimed steps (1 by default), so its timed step follows a
step of its own, as in a training loop: on a virtual machine that reports free memory to its host,
the memory a step freed is given back to the host while the other entries take their turns, and
the next step's first touches of it then cost several times more (benchmarks/idle_gap.py; PoseNet
88^3 under --thp: 1.58x slower after a 2 s pause, unchanged after a warm step). Without the warm
step the faster entries pay for the slower ones' turns (--warm 0 shows it).
'torch_process' is the same PyTorch peer in a child process of its own, driven in the same turns
through a pipe (each turn one step there, timed here, the pipe's round trip included). On the AMX
Xeon of sessions 21-22, before --warm, PyTorch's turns slowed the sgf_jax steps in or out of this
process alike (0.66-0.77 s alone, 0.85-1.1 s in turns at 88^3; benchmarks/README, "Session 22"):
that was the free-page reporting above (Session 23).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from _timing import times_s
from sgf_jax.models import conv3d as c3
from sgf_jax.models.posenet import PoseNet, PoseNetConfig
from sgf_jax.models.voxelnet import VoxelNet, VoxelNetConfig

CONFIGS = {  # name -> {net: (grid, batch)}
    "paper": {"posenet": (88, 1), "voxelnet": (44, 1)},
    "tiny": {"posenet": (32, 8), "voxelnet": (16, 8)},
}


def _inputs(net: str, grid: int, batch: int, seed: int = 0) -> np.ndarray:
    """Channel-last float32 input: sparse binary V_D for PoseNet, V_D + 29 heatmaps for VoxelNet."""
    rng = np.random.default_rng(seed)
    vd = (rng.random((batch, grid, grid, grid, 1)) < 0.03).astype(np.float32)
    if net == "posenet":
        return vd
    return np.concatenate([vd, rng.random((batch, grid, grid, grid, 29), np.float32)], -1)


def jax_step(net: str, grid: int, batch: int, impl: str):
    """(compile seconds, step()) of one jitted fwd+bwd of the sgf_jax network."""
    if impl == "direct27":  # 'direct' with every 3^3 conv in the direct form, not Winograd's
        with c3.without_winograd():
            return jax_step(net, grid, batch, "direct")
    if net == "posenet":
        model = PoseNet(PoseNetConfig(grid=grid, conv_impl=impl))
    else:
        model = VoxelNet(VoxelNetConfig(grid=grid, conv_impl=impl))
    x = jnp.asarray(_inputs(net, grid, batch))
    variables = model.init(jax.random.PRNGKey(0), x[:1])

    def loss(params, batch_stats, x):
        outs, _ = model.apply({"params": params, "batch_stats": batch_stats}, x, train=True,
                              mutable=["batch_stats"])
        out = outs[0] if net == "voxelnet" else outs  # VoxelNet: logits (F_V feeds the next stage)
        return sum(jnp.mean(jnp.square(o)) for o in jax.tree.leaves(out))

    step = jax.jit(jax.grad(loss))
    t = time.perf_counter()
    compiled = step.lower(variables["params"], variables["batch_stats"], x).compile()
    compile_s = time.perf_counter() - t
    args = (variables["params"], variables["batch_stats"], x)
    step = lambda: jax.block_until_ready(compiled(*args))
    step()  # warm-up (first-call allocations; the C++ kernels' build happened while tracing)
    return compile_s, step


def torch_step(net: str, grid: int, batch: int):
    """(warm-up seconds, step()) of the PyTorch peer (benchmarks/torch_v2v.py), eager."""
    import torch

    sys.path.insert(0, os.path.dirname(__file__))
    import torch_v2v

    model = torch_v2v.V2VPoseNet() if net == "posenet" else torch_v2v.VoxelNet()
    model.train()
    x = torch.from_numpy(np.ascontiguousarray(np.moveaxis(_inputs(net, grid, batch), -1, 1)))

    def step():
        model.zero_grad(set_to_none=True)
        outs = model(x)
        outs = outs[:1] if net == "voxelnet" else outs
        sum(torch.mean(o * o) for o in outs).backward()

    t = time.perf_counter()
    step()
    return time.perf_counter() - t, step


def _torch_server(conn, net: str, grid: int, batch: int) -> None:
    """The child of 'torch_process': sends the warm-up seconds, then runs one step per message
    until it gets None."""
    setup, step = torch_step(net, grid, batch)
    conn.send(setup)
    while conn.recv() is not None:
        step()
        conn.send(True)


def torch_process_step(net: str, grid: int, batch: int):
    """(warm-up seconds, step(), close()) of the PyTorch peer in a spawned child process (the
    environment, GLIBC_TUNABLES included, inherited)."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    here, there = ctx.Pipe()
    proc = ctx.Process(target=_torch_server, args=(there, net, grid, batch), daemon=True)
    proc.start()
    setup = here.recv()

    def step():
        here.send(True)
        here.recv()

    def close():
        here.send(None)
        proc.join(timeout=60)
    return setup, step, close


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nets", default="posenet,voxelnet")
    p.add_argument("--configs", default="paper,tiny")
    p.add_argument("--impls", default="xla,stacked2d,direct27,direct,torch",
                   help="Conv3D impls (xla = native baseline; direct27 = direct without Winograd) and/or 'torch' "
                        "(in this process) / 'torch_process' (in a child process, in the same turns)")
    p.add_argument("--reps", type=int, default=3, help="timed steps per fast entry")
    p.add_argument("--xla-reps", type=int, default=1, help="timed steps of the native-XLA baseline")
    p.add_argument("--warm", type=int, default=1,
                   help="untimed steps of an entry in its turn before its timed one (0: none)")
    p.add_argument("--thp", action="store_true",
                   help="restart with glibc's transparent-huge-page tunable first (every entry, PyTorch's "
                        "included, runs under it), as python -m sgf_jax.train does (sgf_jax/runtime.py)")
    args = p.parse_args(argv)
    if args.thp:
        from sgf_jax import runtime
        runtime.reexec_with_thp()
    impls = args.impls.split(",")
    if {"torch", "torch_process"} & set(impls):
        try:
            import torch  # noqa: F401
        except ImportError:
            print("torch not importable: skipping the PyTorch peer (pip install -e '.[bench]')")
            impls = [i for i in impls if i not in ("torch", "torch_process")]
    print(f"jax {jax.__version__} backend {jax.default_backend()}, --warm {args.warm}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '')!r}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    rows = []
    for cfg in args.configs.split(","):
        for net in args.nets.split(","):
            grid, batch = CONFIGS[cfg][net]
            steps, setup, closers = {}, {}, []
            for impl in impls:
                if impl == "torch_process":
                    setup[impl], steps[impl], close = torch_process_step(net, grid, batch)
                    closers.append(close)
                else:
                    setup[impl], steps[impl] = (torch_step(net, grid, batch) if impl == "torch"
                                                else jax_step(net, grid, batch, impl))
            # timed in turns (one step of each per round), so a drift in this machine's speed
            # reaches every entry alike; the slow native baseline only in the first --xla-reps rounds
            times: dict[str, list[float]] = {impl: [] for impl in impls}
            for r in range(args.reps):
                for impl in impls:
                    if impl != "xla" or r < args.xla_reps:
                        for _ in range(args.warm):
                            steps[impl]()
                        times[impl] += times_s(steps[impl], 1)
            del steps
            for close in closers:
                close()
            med = {impl: statistics.median(ts) for impl, ts in times.items()}
            for impl in impls:
                ts = times[impl]
                line = (f"{net:8s} {cfg:5s} {grid:3d}^3 b{batch}  {impl:13s} setup {setup[impl]:6.1f} s  "
                        f"fwd+bwd median {med[impl]:7.3f} s ({len(ts)} reps)  {batch / med[impl]:6.2f} ex/s")
                for base in ("xla", "stacked2d", "direct27", "torch", "torch_process"):
                    if base in med and base != impl:
                        line += f"  {med[base] / med[impl]:5.2f}x vs {base}"
                print(line, f" [load {os.getloadavg()[0]:.1f}]", flush=True)
            rows.append((net, cfg, med))
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
