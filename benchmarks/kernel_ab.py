"""Two versions of the C++ kernels' source, timed in turns in one process: the ChebConv layer.

    python benchmarks/kernel_ab.py [--base HEAD] [--new PATH] [--batch 8] [--reps 41] [--procs 1]

For a change to sgf_jax/models/cpu_conv3d.cc whose effect is a few percent: on a shared 2-vCPU
VM the same jitted layer ran 20-33 ms forward from one process to the next within minutes
(benchmarks/README, session 35), so two processes, one per version, cannot show it. Here both versions are compiled
into one program (each inside its own C++ namespace, no FFI handlers built), and each round calls
the old and the new kernel on the same inputs (the old first in even rounds, the new first in
odd ones); the medians of the rounds and their ratio are printed, and whether the two outputs are
the same bits.

--base: the git revision of the old source (`git show REV:sgf_jax/models/cpu_conv3d.cc`);
--new: the new source's file (default: the working tree's). Both must have the FFI_BUILD_PARTS
switch and the signatures of cheb_layer, cheb_wgrad and pack_panels called here (revisions from
52d8b24, session 33, on). The graph is benchmarks/chebconv.py's
(procedural hand + level-4 icosphere, N = 3342), batch --batch, K = 2, F = O = --features.
Timed, one thread each (the kernels' thread pool is XLA's; here none):
  layer : the whole layer forward (basis first: the basis rows then the (K + 1) F x O projection),
          as graph_ops' cpu_kernel form runs it (also its input gradient, over A^T);
  wgrad : the layer's kernel gradient (the basis block by block, times the output gradient).
--procs N runs N copies of the program at once (each printing its own line), so that each meets
the other's use of the shared caches and memory as the kernels' threads do in a jitted call.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SOURCE = "sgf_jax/models/cpu_conv3d.cc"

HARNESS = r"""
#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <initializer_list>
#include <memory>
#include <mutex>
#include <thread>
#include <tuple>
#include <type_traits>
#include <utility>
#include <vector>
#include "xla/ffi/api/ffi.h"
namespace oldv {
#include "old.cc"
}
namespace newv {
#include "new.cc"
}

template <class T> std::vector<T> read(const char* path, size_t n) {
  std::vector<T> v(n);
  FILE* f = std::fopen(path, "rb");
  if (!f || std::fread(v.data(), sizeof(T), n, f) != n) { std::fprintf(stderr, "cannot read %s\n", path); std::exit(2); }
  std::fclose(f);
  return v;
}

double median(std::vector<double> v) { std::sort(v.begin(), v.end()); return v[v.size() / 2]; }

int main(int argc, char** argv) {
  const int64_t M = std::atol(argv[1]), F = std::atol(argv[2]), reps = std::atol(argv[3]), K = 2, O = F;
  const int64_t OP = (O + oldv::VW - 1) / oldv::VW * oldv::VW;
  auto nn = read<int64_t>("csr_n.bin", 2);
  const int64_t N = nn[0], E = nn[1];
  auto ptr = read<int32_t>("csr_ptr.bin", N + 1);
  auto col = read<int32_t>("csr_col.bin", E);
  auto val = read<float>("csr_val.bin", E);
  std::vector<float> v(M * N * F), g(M * N * O), w((K + 1) * F * OP, 0.f), bias(O, 0.f);
  for (size_t i = 0; i < v.size(); ++i) v[i] = ((i * 7919) % 1000) * 1e-3f - 0.5f;
  for (size_t i = 0; i < g.size(); ++i) g[i] = ((i * 6007) % 1000) * 1e-3f - 0.5f;
  for (int64_t r = 0; r < (K + 1) * F; ++r)
    for (int64_t o = 0; o < O; ++o) w[r * OP + o] = (((r * O + o) * 104729) % 1000) * 1e-4f - 0.05f;
  oldv::Csr a1{ptr.data(), col.data(), val.data(), N};
  newv::Csr a2{ptr.data(), col.data(), val.data(), N};
  auto w1 = oldv::pack_panels(nullptr, w.data(), 1, (K + 1) * F, OP);
  auto w2 = newv::pack_panels(nullptr, w.data(), 1, (K + 1) * F, OP);
  std::vector<float> scratch(4 * M * N * std::max(F, O));
  std::vector<float> y1(M * N * O), y2(M * N * O), d1((K + 1) * F * O), d2((K + 1) * F * O);
  using clock = std::chrono::steady_clock;
  auto secs = [](clock::time_point a, clock::time_point b) { return std::chrono::duration<double>(b - a).count(); };
  std::vector<double> lo, ln, go, gn;
  auto layer_old = [&] { oldv::cheb_layer(nullptr, a1, v.data(), w1.get(), bias.data(), y1.data(), scratch.data(), M, F, O, OP, K, false); };
  auto layer_new = [&] { newv::cheb_layer(nullptr, a2, v.data(), w2.get(), bias.data(), y2.data(), scratch.data(), M, F, O, OP, K, false); };
  auto wgrad_old = [&] { oldv::cheb_wgrad(nullptr, a1, v.data(), g.data(), d1.data(), scratch.data(), M, F, O, K); };
  auto wgrad_new = [&] { newv::cheb_wgrad(nullptr, a2, v.data(), g.data(), d2.data(), scratch.data(), M, F, O, K); };
  auto timed = [&](auto fn) { auto t0 = clock::now(); fn(); return secs(t0, clock::now()); };
  for (int64_t rep = 0; rep <= reps; ++rep) {  // round 0 warms up, untimed; odd rounds run new first
    double a, b, c, d;
    if (rep % 2 == 0) a = timed(layer_old), b = timed(layer_new), c = timed(wgrad_old), d = timed(wgrad_new);
    else b = timed(layer_new), a = timed(layer_old), d = timed(wgrad_new), c = timed(wgrad_old);
    if (rep == 0) continue;
    lo.push_back(a), ln.push_back(b), go.push_back(c), gn.push_back(d);
  }
  const bool ly = std::memcmp(y1.data(), y2.data(), y1.size() * 4) == 0;
  const bool gd = std::memcmp(d1.data(), d2.data(), d1.size() * 4) == 0;
  std::printf("layer %.3f %.3f %d wgrad %.3f %.3f %d\n", median(lo) * 1e3, median(ln) * 1e3, ly, median(go) * 1e3,
              median(gn) * 1e3, gd);
}
"""


def compile_beside_kernels(folder: Path, main: str, exe: str) -> None:
    """Compile folder/main, a program that #includes cpu_conv3d.cc sources, with the kernels' own
    compiler and flags (ffi_build) but none of their FFI handlers (FFI_BUILD_PARTS = 1000 and
    FFI_BUILD_PART = 999 select no handler group), into folder/exe; SystemExit with the compiler's
    last lines if it fails."""
    import jax

    from sgf_jax.models import ffi_build

    cxx = ffi_build.compiler()
    if cxx is None:
        raise SystemExit("no C++ compiler (set $CXX, or install g++)")
    flags = [f for f in ffi_build.FLAGS if f not in ("-shared", "-fPIC")]
    built = subprocess.run([cxx, *flags, "-w", "-DFFI_BUILD_PARTS=1000", "-DFFI_BUILD_PART=999",
                            f"-I{jax.ffi.include_dir()}", main, "-o", exe], cwd=folder, capture_output=True,
                           text=True)
    if built.returncode:
        tail = "\n".join(built.stderr.strip().splitlines()[-15:])
        raise SystemExit(f"{main} did not compile:\n{tail}")


def _write_graph(folder: Path) -> str:
    sys.path.insert(0, str(REPO / "benchmarks"))
    from chebconv import _graph
    from sgf_jax.models import graph_ops

    graph, what = _graph()
    ptr, col, val = (np.asarray(x) for x in
                     graph_ops.csr_pair(np.asarray(graph.weights), graph_ops.tables_of(graph)).fwd)
    np.array([graph.num_nodes, len(col)], np.int64).tofile(folder / "csr_n.bin")
    ptr.astype(np.int32).tofile(folder / "csr_ptr.bin")
    col.astype(np.int32).tofile(folder / "csr_col.bin")
    val.astype(np.float32).tofile(folder / "csr_val.bin")
    return f"{what} + icosphere 4 -> N={graph.num_nodes}, E={len(col)}"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="HEAD", help="git revision of the old source")
    ap.add_argument("--new", default=str(REPO / SOURCE), help="the new source's file")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--features", type=int, default=128)
    ap.add_argument("--reps", type=int, default=41)
    ap.add_argument("--procs", type=int, default=1)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        old = subprocess.run(["git", "-C", str(REPO), "show", f"{args.base}:{SOURCE}"], capture_output=True,
                             text=True)
        if old.returncode:
            raise SystemExit(f"--base {args.base}: {old.stderr.strip()}")
        (folder / "old.cc").write_text(old.stdout)
        (folder / "new.cc").write_text(Path(args.new).read_text())
        (folder / "ab.cc").write_text(HARNESS)
        what = _write_graph(folder)
        try:
            compile_beside_kernels(folder, "ab.cc", "ab")
        except SystemExit as err:
            raise SystemExit(f"{err}\n(the old and the new source in one program: both need the "
                             f"FFI_BUILD_PARTS switch and today's cheb_layer / cheb_wgrad / pack_panels: "
                             f"revisions from 52d8b24 on)") from None
        print(f"old: {args.base}:{SOURCE}; new: {args.new}; graph: {what}; batch {args.batch}, "
              f"F = O = {args.features}, K = 2; one thread per program, {args.procs} program(s) at once; "
              f"medians of {args.reps} rounds, each version first in every other")
        procs = [subprocess.Popen(["./ab", str(args.batch), str(args.features), str(args.reps)], cwd=folder,
                                  stdout=subprocess.PIPE, text=True) for _ in range(args.procs)]
        for i, p in enumerate(procs):
            out, _ = p.communicate()
            if p.returncode:
                raise SystemExit(f"the timing program failed (exit {p.returncode})")
            f = out.split()
            for name, (a, b, same) in (("layer fwd", f[1:4]), ("kernel gradient", f[5:8])):
                a, b = float(a), float(b)
                print(f"  program {i}: {name:16s} old {a:8.2f} ms   new {b:8.2f} ms   old / new {a / b:5.3f}x   "
                      f"{'the same bits' if same == '1' else 'DIFFERENT BITS'}")


if __name__ == "__main__":
    main()
