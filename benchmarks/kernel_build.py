"""First build of the C++ kernels (cpu_conv3d.cc): one compile vs its parts compiled at once.

    python benchmarks/kernel_build.py [--rounds 2] [--parts N]

A fresh machine (and every new jaxlib, compiler or source) compiles cpu_conv3d.cc once before
the first step of a CPU run, and an exported artifact's loader compiles it once on each machine.
ffi_build.build(parts=n) compiles the file n times at once, part i holding the handler groups
g with g % n == i (cpu_conv3d.cc, SGF_BUILD_GROUP), and links the objects. Each round builds
into an empty cache with parts=1 (the baseline, as before session 33) and with --parts (default
cpu_kernels.build_parts(): one per usable core, at most 5), in turns; prints the wall times,
their medians and the ratio, and checks that both libraries export the same symbols.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import tempfile
import time


def exported(path) -> set[str]:
    out = subprocess.run(["nm", "-D", "--defined-only", str(path)], capture_output=True, text=True).stdout
    return {line.split()[-1] for line in out.splitlines() if " T " in line}


def main():
    from sgf_jax.models import cpu_kernels, ffi_build

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--parts", type=int, default=cpu_kernels.build_parts())
    args = ap.parse_args()
    if ffi_build.compiler() is None:
        raise SystemExit("no C++ compiler")
    print(f"{ffi_build.compiler()}, {ffi_build.usable_cpus()} usable CPUs, parts {args.parts}, load "
          f"average {os.getloadavg()[0]:.2f} at start", flush=True)
    times: dict[int, list[float]] = {1: [], args.parts: []}
    symbols = {}
    for r in range(args.rounds):
        for parts in times:
            with tempfile.TemporaryDirectory() as cache:
                t = time.perf_counter()
                path = ffi_build.build(cpu_kernels.SOURCE, cache, parts=parts)
                times[parts].append(time.perf_counter() - t)
                symbols[parts] = exported(path)
            print(f"round {r + 1}: parts {parts}: {times[parts][-1]:6.1f} s  [load {os.getloadavg()[0]:.1f}]",
                  flush=True)
    med = {p: statistics.median(t) for p, t in times.items()}
    print(f"median: one compile {med[1]:.1f} s, {args.parts} parts at once {med[args.parts]:.1f} s: "
          f"{med[1] / med[args.parts]:.2f}x; exported symbols equal: {symbols[1] == symbols[args.parts]} "
          f"({len(symbols[1])})")


if __name__ == "__main__":
    main()
