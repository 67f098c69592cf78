"""First build of the C++ kernels (cpu_conv3d.cc): one compile vs its parts compiled at once;
or several processes that need them at the same moment.

    python benchmarks/kernel_build.py [--rounds 2] [--parts N]
    python benchmarks/kernel_build.py --ranks 2 [--base b5339fa] [--rounds 2]

A fresh machine (and every new jaxlib, compiler or source) compiles cpu_conv3d.cc once before
the first step of a CPU run, and an exported artifact's loader compiles it once on each machine.
ffi_build.build(parts=n) compiles the file n times at once, part i holding the handler groups
g with g % n == i (cpu_conv3d.cc, SGF_BUILD_GROUP), and links the objects. Each round builds
into an empty cache with parts=1 (the baseline, as before session 33) and with --parts (default
cpu_kernels.build_parts(): one per usable core, at most 5), in turns; prints the wall times,
their medians and the ratio, and checks that both libraries export the same symbols.

--ranks N: N processes started together with one empty cache, each asking for the kernels
(ffi_build.build as cpu_kernels.build calls it), as the ranks of a node on a fresh machine do;
timed until all N have the library, with the working tree's ffi_build.py against the one at
--base (default b5339fa, before the build lock: there each process ran the compiler itself), in
turns.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# one rank: the ffi_build module at argv[1] builds the kernels into the cache argv[2]
_RANK = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("ffi_build_under_test", sys.argv[1])
fb = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fb)
from sgf_jax.models import cpu_kernels
fb.build(cpu_kernels.SOURCE, sys.argv[2], parts=cpu_kernels.build_parts())
"""


def ranks(n: int, builder: str) -> float:
    """Seconds until n processes started together have built the kernels into one empty cache."""
    with tempfile.TemporaryDirectory() as cache:
        t = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-c", _RANK, builder, cache]) for _ in range(n)]
        if any(p.wait() != 0 for p in procs):
            raise SystemExit("a rank's build failed")
        return time.perf_counter() - t


def main_ranks(args) -> None:
    from sgf_jax.models import cpu_kernels
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "ffi_build_base.py"
        base.write_text(subprocess.run(["git", "-C", str(REPO), "show", f"{args.base}:sgf_jax/models/ffi_build.py"],
                                       check=True, capture_output=True, text=True).stdout)
        new = str(REPO / "sgf_jax/models/ffi_build.py")
        print(f"{args.ranks} processes at once, each building with {cpu_kernels.build_parts()} parts; "
              f"ffi_build.py at {args.base} vs the working tree's; load {os.getloadavg()[0]:.2f} at start", flush=True)
        times: dict[str, list[float]] = {"base": [], "new": []}
        for r in range(args.rounds):
            for name in (("base", "new") if r % 2 == 0 else ("new", "base")):
                times[name].append(ranks(args.ranks, str(base) if name == "base" else new))
                print(f"round {r + 1}: {name}: all {args.ranks} built in {times[name][-1]:6.1f} s  "
                      f"[load {os.getloadavg()[0]:.1f}]", flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"median: {args.base} {med['base']:.1f} s, working tree {med['new']:.1f} s: {med['base'] / med['new']:.2f}x")


def exported(path) -> set[str]:
    out = subprocess.run(["nm", "-D", "--defined-only", str(path)], capture_output=True, text=True).stdout
    return {line.split()[-1] for line in out.splitlines() if " T " in line}


def main():
    from sgf_jax.models import cpu_kernels, ffi_build

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--parts", type=int, default=cpu_kernels.build_parts())
    ap.add_argument("--ranks", type=int, default=0, help="N processes building at once (see above)")
    ap.add_argument("--base", default="b5339fa", help="with --ranks: the revision of ffi_build.py to compare")
    args = ap.parse_args()
    if ffi_build.compiler() is None:
        raise SystemExit("no C++ compiler")
    if args.ranks:
        return main_ranks(args)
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
