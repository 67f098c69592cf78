"""This CPU's fp32 multiply-add peak, and what the GEMMs of the layers get of it.

    python benchmarks/cpu_peak.py [--seconds 2] [--rounds 3]

The ceiling against which the C++ kernels' GEMMs (the ChebConv layer, the Winograd
convolution's) and XLA's own dot are read. A small C++ loop (compiled here with the kernels'
compiler and -O2 -march=native) runs 10 independent chains of fused multiply-adds on the widest
vectors the CPU has (16 floats with AVX-512, else 8), in one thread and in one thread per usable
core; FLOP/s = 2 x lanes x chains x iterations / wall time. In the same run, in turns with it:
XLA's dot and numpy's on the ChebConv layer's projection shape ((B N, 3F) @ (3F, F) = (26736 x 384)
@ (384 x 128), benchmarks/chebconv.py) and on 2000 x 2000 squares, and the C++ kernels' own GEMM
(cpu_conv3d.cc's project_rows, which the ChebConv layer, the Winograd convolutions and the
attention run; compiled here from the package's source with its flags) on the projection's shape,
the rows split among the threads; each printed as GFLOP/s and as a share of the peak of as many
threads. Medians of --rounds.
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


KERNEL_GEMM = r"""
#include <chrono>
#include <cstdio>
#include <thread>
#include "cpu_conv3d.cc"  // built without its FFI handlers (FFI_BUILD_PARTS below)

int main(int argc, char** argv) {
  const int64_t n = std::atol(argv[1]), C = std::atol(argv[2]), O = std::atol(argv[3]);
  const int threads = std::atoi(argv[4]), reps = std::atoi(argv[5]);
  const int64_t OP = (O + VW - 1) / VW * VW;
  std::vector<float> a(n * C), w(C * OP, 0.f), out(n * O);
  for (size_t i = 0; i < a.size(); ++i) a[i] = ((i * 7919) % 1000) * 1e-3f - 0.5f;
  for (int64_t r = 0; r < C; ++r)
    for (int64_t o = 0; o < O; ++o) w[r * OP + o] = (((r * O + o) * 104729) % 1000) * 1e-4f - 0.05f;
  Floats wp = pack_panels(nullptr, w.data(), 1, C, OP);
  std::vector<double> times;
  for (int rep = 0; rep <= reps; ++rep) {  // the first untimed
    auto t0 = std::chrono::steady_clock::now();
    std::vector<std::thread> pool;
    for (int t = 0; t < threads; ++t)
      pool.emplace_back([&, t] {
        const int64_t r0 = n * t / threads, r1 = n * (t + 1) / threads;
        project_rows(a.data() + r0 * C, r1 - r0, C, wp.get(), O, OP, out.data() + r0 * O);
      });
    for (auto& th : pool) th.join();
    if (rep) times.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
  std::sort(times.begin(), times.end());
  std::printf("%.6e %g\n", 2.0 * n * C * O / times[times.size() / 2], out[n * O / 2]);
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


def build_kernel_gemm(folder: Path) -> Path:
    """A program timing cpu_conv3d.cc's project_rows (the package's source and build flags)."""
    from kernel_ab import compile_beside_kernels

    from sgf_jax.models import cpu_kernels

    (folder / "cpu_conv3d.cc").write_text(Path(cpu_kernels.SOURCE).read_text())
    (folder / "gemm.cc").write_text(KERNEL_GEMM)
    compile_beside_kernels(folder, "gemm.cc", "gemm")
    return folder / "gemm"


def kernel_gemm(exe: Path, threads: int, shape=(26736, 384, 128), reps: int = 9) -> float:
    """GFLOP/s of the C++ kernels' project_rows on (n x C) @ (C x O), rows split among threads."""
    out = subprocess.run([str(exe), *map(str, shape), str(threads), str(reps)], capture_output=True, text=True,
                         check=True)
    return float(out.stdout.split()[0]) / 1e9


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
        kexe = build_kernel_gemm(Path(tmp))
        one, every, dots, kernel = [], [], {}, {1: [], cores: []}
        for _ in range(args.rounds):  # in turns, so a changing load hits all of them alike
            g1, lanes = peak(exe, 1, args.seconds)
            gn, _ = peak(exe, cores, args.seconds)
            one.append(g1)
            every.append(gn)
            for k, v in gemms().items():
                dots.setdefault(k, []).append(v)
            for t in kernel:
                kernel[t].append(kernel_gemm(kexe, t))
    p1, pn = statistics.median(one), statistics.median(every)
    print(f"fp32 FMA peak, {lanes}-float vectors: 1 thread {p1:.1f} GFLOP/s ({', '.join(f'{g:.1f}' for g in one)}); "
          f"{cores} threads {pn:.1f} GFLOP/s ({', '.join(f'{g:.1f}' for g in every)}); medians of {args.rounds}")
    for k, v in dots.items():
        g = statistics.median(v)
        print(f"  {k}: {g:6.1f} GFLOP/s = {g / pn:.2f} of the {cores}-thread peak")
    for t, v in kernel.items():
        g = statistics.median(v)
        print(f"  C++ project_rows, {t} thread(s), projection (26736 x 384) @ (384 x 128): {g:6.1f} GFLOP/s = "
              f"{g / (p1 if t == 1 else pn):.2f} of the {t}-thread peak ({', '.join(f'{x:.1f}' for x in v)})")


if __name__ == "__main__":
    main()
