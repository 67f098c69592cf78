"""First-use build time of the project's C++ kernels: cpu_conv3d.cc compiled whole vs in pieces.

What a fresh machine, home or source edit pays once before the first kernel call (and an exported
artifact's loader on a new machine): `ffi_build.build`, from an empty cache directory each time.
'whole' is one g++ process (cpus=1, the build before session 15); 'pieces' is the default, one
compile per CPU (up to the source's SGF_JAX_GROUPS handler groups, ffi_build.pieces) side by side,
then one link. The two forms are timed in turns; medians, the ratio, and the CPU seconds the
compilers used (the pieces parse the headers and the shared helpers each) are printed.

    python benchmarks/kernel_build.py [--reps 3] [--cpus N]
"""
from __future__ import annotations

import argparse
import os
import pathlib
import resource
import statistics
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from sgf_jax.models import cpu_kernels, ffi_build  # noqa: E402


def children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed_build(cpus: int) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as d:
        c0, t0 = children_cpu_s(), time.perf_counter()
        ffi_build.build(cpu_kernels.SOURCE, d, cpus=cpus)
        return time.perf_counter() - t0, children_cpu_s() - c0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--cpus", type=int, default=None, help="compile processes for 'pieces' (default: every CPU)")
    a = p.parse_args()
    cpus = a.cpus or len(os.sched_getaffinity(0))
    masks = ffi_build.pieces(cpu_kernels.SOURCE.read_text(), cpus)
    print(f"{cpu_kernels.SOURCE.name}: {len(cpu_kernels.SOURCE.read_text().splitlines())} lines, "
          f"compiler {ffi_build.compiler()}, {len(os.sched_getaffinity(0))} CPUs; pieces on {cpus}: "
          f"masks {masks or 'none (whole)'}")
    forms = {"whole": 1, "pieces": cpus}
    runs: dict[str, list[tuple[float, float]]] = {k: [] for k in forms}
    for _ in range(a.reps):
        for name, n in forms.items():
            runs[name].append(timed_build(n))
    med = {}
    for name, rs in runs.items():
        med[name] = statistics.median(w for w, _ in rs)
        print(f"  {name:7s} wall median {med[name]:6.2f} s  ({', '.join(f'{w:.2f}' for w, _ in rs)}), "
              f"compiler CPU median {statistics.median(c for _, c in rs):6.2f} s")
    print(f"pieces vs whole: {med['whole'] / med['pieces']:.2f}x faster")


if __name__ == "__main__":
    main()
