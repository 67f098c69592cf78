"""The cost of an idle pause before a step: freshly mapped memory after the machine's free-page reporting.

    python benchmarks/idle_gap.py                      # PoseNet 88^3 b1 'direct', gaps 0,1,2,3 s, glibc defaults
    python benchmarks/idle_gap.py --thp                # as python -m sgf_jax.train runs (huge pages)
    python benchmarks/idle_gap.py --thp --warm 1       # an untimed step after each pause, then the timed one
    python benchmarks/idle_gap.py --what touch --thp   # no network: first touch of a fresh 512 MiB numpy array
    SGF_JAX_MALLOC=1 python benchmarks/idle_gap.py --thp

A virtual machine whose guest reports its free pages to the host (a virtio balloon with free page
reporting; Firecracker's and QEMU's guests can) gives the host back the physical memory a process
freed once it has stayed free for a moment; the next fault on that memory then costs the host a
fault of its own, and zero-filling, too. XLA:CPU takes a step's temporary buffers from malloc and
frees them after (sgf_jax/runtime.py), so with glibc's defaults for such blocks (mmap / munmap)
every step maps fresh memory; back to back, the kernel hands back the pages just freed, but after
an idle pause they may be gone to the host.

Each round sleeps each --gaps value in turn and then times one step (--warm N: N untimed steps
between the sleep and the timed one), so a drift in the machine's speed reaches every gap alike.
Printed per gap: the median seconds per step, the ratio against gap 0 of this run, the minor page
faults per step, and, where the kernel exposes it
(/sys/module/page_reporting/parameters/reported_kib), the memory it reported free to the host from
the start of the pause to the end of the timed step. Also printed: what this machine says about its
balloon's features and its page-reporting order.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import resource
import statistics
import sys
import time

REPORTED = pathlib.Path("/sys/module/page_reporting/parameters/reported_kib")
VIRTIO = pathlib.Path("/sys/bus/virtio/devices")
BALLOON_DEVICE_ID = 5  # virtio device id of a memory balloon
BALLOON_F_REPORTING = 5  # feature bit VIRTIO_BALLOON_F_REPORTING (free page reporting)


def reported_kib() -> int | None:
    try:
        return int(REPORTED.read_text())
    except (OSError, ValueError):
        return None


def machine_report() -> str:
    """One line on the balloon's free page reporting and the kernel's reporting order, as far as sysfs says."""
    parts = []
    for dev in sorted(VIRTIO.glob("virtio*")) if VIRTIO.is_dir() else []:
        try:
            if int((dev / "device").read_text(), 16) != BALLOON_DEVICE_ID:
                continue
            bits = (dev / "features").read_text().strip()
        except (OSError, ValueError):
            continue
        on = len(bits) > BALLOON_F_REPORTING and bits[BALLOON_F_REPORTING] == "1"
        parts.append(f"virtio balloon {dev.name}: free page reporting {'on' if on else 'off'}")
    order = pathlib.Path("/sys/module/page_reporting/parameters/page_reporting_order")
    if order.exists():
        o = int(order.read_text())
        parts.append(f"page_reporting_order {o} ({4 << o} KiB blocks with 4 KiB pages)")
    so_far = reported_kib()
    if so_far is not None:
        parts.append(f"reported so far {so_far / 2**20:.1f} GiB")
    return "; ".join(parts) or "no virtio balloon or page-reporting parameters in sysfs"


def touch_step(mib: int):
    import numpy as np

    n = mib * 2**20 // 8

    def step():
        a = np.empty(n)
        a.fill(1.0)  # first touch of every page
        del a
    return 0.0, step


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--what", default="posenet", choices=("posenet", "voxelnet", "touch"))
    p.add_argument("--config", default="paper", choices=("paper", "tiny"), help="networks.py's grid and batch")
    p.add_argument("--impl", default="direct", help="conv impl (networks.py), or 'torch' for the PyTorch peer")
    p.add_argument("--mib", type=int, default=512, help="--what touch: the array's size")
    p.add_argument("--gaps", default="0,1,2,3", help="idle seconds before a step, comma separated")
    p.add_argument("--warm", type=int, default=0, help="untimed steps between each pause and the timed step")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--thp", action="store_true",
                   help="restart with glibc's transparent-huge-page tunable first, as python -m sgf_jax.train does")
    args = p.parse_args(argv)
    if args.thp:
        from sgf_jax import runtime
        runtime.reexec_with_thp()
    gaps = [float(g) for g in args.gaps.split(",")]
    if args.what == "touch":
        setup, step = touch_step(args.mib)
        label = f"first touch of {args.mib} MiB (numpy)"
    else:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        import networks

        grid, batch = networks.CONFIGS[args.config][args.what]
        setup, step = (networks.torch_step(args.what, grid, batch) if args.impl == "torch"
                       else networks.jax_step(args.what, grid, batch, args.impl))
        label = f"{args.what} {grid}^3 b{batch} {args.impl} fwd+bwd"
    print(f"{label}; setup {setup:.1f} s; --warm {args.warm}; GLIBC_TUNABLES="
          f"{os.environ.get('GLIBC_TUNABLES', '')!r} SGF_JAX_MALLOC={os.environ.get('SGF_JAX_MALLOC', '')!r}; "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    print(machine_report(), flush=True)
    step()
    times = {g: [] for g in gaps}
    faults = {g: [] for g in gaps}
    reported = {g: [] for g in gaps}
    for _ in range(args.rounds):
        for g in gaps:
            r0 = reported_kib()
            time.sleep(g)
            for _ in range(args.warm):
                step()
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            t = time.perf_counter()
            step()
            times[g].append(time.perf_counter() - t)
            faults[g].append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
            if r0 is not None:
                reported[g].append((reported_kib() - r0) / 1024)
    base = statistics.median(times[gaps[0]])
    for g in gaps:
        med = statistics.median(times[g])
        line = (f"  gap {g:4.1f} s: step median {med:7.3f} s ({args.rounds} rounds; min {min(times[g]):.3f}, "
                f"max {max(times[g]):.3f})  {med / base:5.2f}x the time at gap {gaps[0]:g}  "
                f"{statistics.median(faults[g]):8.0f} minor faults")
        if reported[g]:
            line += f"  {statistics.median(reported[g]):7.0f} MiB reported to the host"
        print(line, flush=True)


if __name__ == "__main__":
    main()
