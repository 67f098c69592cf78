"""This CPU's fp32 multiply-add peak, and what the GEMMs of the layers get of it.

    python benchmarks/cpu_peak.py [--seconds 2] [--rounds 3]

The ceiling against which the C++ kernels' GEMMs (the ChebConv layer, the Winograd
convolution's) and XLA's own dot are read. A small C++ loop (compiled here with the kernels'
compiler and -O2 -march=native) runs 10 independent chains of fused multiply-adds on the widest
vectors the CPU has (16 floats with AVX-512, else 8), in one thread and in one thread per usable
core; FLOP/s = 2 x lanes x chains x iterations / wall time. In the same run, in turns with it:
XLA's dot and numpy's on the ChebConv layer's projection shape ((B N, 3F) @ (3F, F) = (26736 x 384)
@ (384 x 128), benchmarks/chebconv.py) and on 2000 x 2000 squares; each printed as GFLOP/s and as
a share of the all-core peak. Medians of --rounds.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

SOURCE = r"""
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <thread>
#include <vector>
#ifdef __AVX512F__
constexpr int LANES = 16;
#else
constexpr int LANES = 8;
#endif
typedef float vf __attribute__((vector_size(LANES * 4)));
constexpr int CHAINS = 10;  // > FMA latency x pipes on current x86 cores; fits 16 vector registers

float chains(long iters) {
  vf a[CHAINS];
  vf x, y;
  for (int l = 0; l < LANES; ++l) { x[l] = 1.0000001f; y[l] = 0.9999999f; }
  for (int i = 0; i < CHAINS; ++i) for (int l = 0; l < LANES; ++l) a[i][l] = float(i);
  for (long it = 0; it < iters; ++it) {
    _Pragma("GCC unroll 10") for (int i = 0; i < CHAINS; ++i) a[i] = a[i] * x + y;
  }
  float s = 0;
  for (int i = 0; i < CHAINS; ++i) for (int l = 0; l < LANES; ++l) s += a[i][l];
  return s;
}

int main(int argc, char** argv) {
  const int threads = std::atoi(argv[1]);
  const double seconds = std::atof(argv[2]);
  long iters = 1000000;
  for (;;) {  // grow until one thread's loop takes a tenth of the time asked
    auto t0 = std::chrono::steady_clock::now();
    volatile float s = chains(iters);
    (void)s;
    if (std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() > seconds / 10) break;
    iters *= 2;
  }
  iters *= 10;
  std::vector<std::thread> pool;
  std::vector<float> out(threads);
  auto t0 = std::chrono::steady_clock::now();
  for (int t = 0; t < threads; ++t) pool.emplace_back([&, t] { out[t] = chains(iters); });
  for (auto& t : pool) t.join();
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::printf("%d %d %.6f %.3e %g\n", threads, LANES, s, threads * double(iters) * CHAINS * LANES * 2 / s, out[0]);
}
"""


def build(folder: Path) -> Path:
    from sgf_jax.models import ffi_build

    cxx = ffi_build.compiler()
    if cxx is None:
        raise SystemExit("no C++ compiler (set $CXX, or install g++)")
    src, exe = folder / "peak.cc", folder / "peak"
    src.write_text(SOURCE)
    subprocess.run([cxx, "-O2", "-march=native", "-pthread", str(src), "-o", str(exe)], check=True)
    return exe


def peak(exe: Path, threads: int, seconds: float) -> tuple[float, int]:
    out = subprocess.run([str(exe), str(threads), str(seconds)], capture_output=True, text=True, check=True)
    _, lanes, _, flops, _ = out.stdout.split()
    return float(flops) / 1e9, int(lanes)


def gemms(reps: int = 9) -> dict[str, float]:
    """GFLOP/s of XLA's and numpy's dot on the projection shape and on 2000^2 squares (medians)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(0)
    out = {}
    for name, (m, k, n) in {"projection (26736 x 384) @ (384 x 128)": (26736, 384, 128),
                            "square 2000^3": (2000, 2000, 2000)}.items():
        a = rng.standard_normal((m, k), np.float32)
        b = rng.standard_normal((k, n), np.float32)
        ja, jb = jnp.asarray(a), jnp.asarray(b)
        dot = jax.jit(lambda x, y: x @ y)
        jax.block_until_ready(dot(ja, jb))
        for lib, fn in (("XLA", lambda: jax.block_until_ready(dot(ja, jb))), ("numpy", lambda: a @ b)):
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t0)
            out[f"{lib:5s} {name}"] = 2 * m * k * n / statistics.median(times) / 1e9
    return out


def main():
    from sgf_jax.models import ffi_build

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=2.0, help="wall time of each peak measurement")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    cores = ffi_build.usable_cpus()
    with tempfile.TemporaryDirectory() as tmp:
        exe = build(Path(tmp))
        one, every, dots = [], [], {}
        for _ in range(args.rounds):  # in turns, so a changing load hits all of them alike
            g1, lanes = peak(exe, 1, args.seconds)
            gn, _ = peak(exe, cores, args.seconds)
            one.append(g1)
            every.append(gn)
            for k, v in gemms().items():
                dots.setdefault(k, []).append(v)
    p1, pn = statistics.median(one), statistics.median(every)
    print(f"fp32 FMA peak, {lanes}-float vectors: 1 thread {p1:.1f} GFLOP/s ({', '.join(f'{g:.1f}' for g in one)}); "
          f"{cores} threads {pn:.1f} GFLOP/s ({', '.join(f'{g:.1f}' for g in every)}); medians of {args.rounds}")
    for k, v in dots.items():
        g = statistics.median(v)
        print(f"  {k}: {g:6.1f} GFLOP/s = {g / pn:.2f} of the {cores}-thread peak")


if __name__ == "__main__":
    main()
