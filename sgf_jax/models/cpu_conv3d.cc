// The project's C++ kernels for XLA:CPU, called through the XLA FFI (sgf_jax/models/cpu_kernels.py):
// a direct 3D convolution and its kernel gradient, the 3^3 and 5^3 convolutions and their kernel
// gradients in Winograd's F(2x2x2, 3x3x3) and F(2x2x2, 5x5x5) forms, BatchNorm's per-channel
// statistics, and the
// GraFormers' Chebyshev graph convolution (its basis, its Clenshaw sum, the whole layer with its
// projections, and the layer's kernel gradient; tests: tests/models/test_graph_ops.py, timings:
// benchmarks/chebconv.py) and their self-attention with dropout, forward and backward (tests:
// tests/models/test_attention_ops.py, timings: benchmarks/attention.py): the last sections of
// this file, which reuse the convolution's micro-kernels for their products.
//
// XLA's CPU backend has no fast 3D convolution (issue 8) and its 2D convolution and GEMM kernels
// run the voxel CNNs' layers at about half of what this CPU can do. The two convolution kernels
// compute the stride-1 "VALID" cross-correlation of a pre-padded channel-last input and its kernel
// gradient (skipping the taps of the rows the caller says are padding); the input gradient is the
// forward kernel applied to the padded output gradient with the flipped, transposed kernel (done in
// JAX). float32 only.
//
//   conv  : y[b, x, y, z, o] = sum_{i,j,k,c} xp[b, x+i, y+j, z+k, c] * w[i, j, k, c, o]
//   wgrad : dw[i, j, k, c, o] = sum_{b,x,y,z} xp[b, x+i, y+j, z+k, c] * g[b, x, y, z, o]
//
// Both loop over output rows (b, x, y), in chunks shared out over XLA's intra-op thread pool.
// For one row and one (i, j), the taps (k, c) form one contiguous index t = k * C + c in both the
// input row (offset z * C) and the kernel (row t), so the inner loops are a register-blocked GEMM
// micro-kernel: RZ output positions x NV vectors of output channels held in registers (conv), or RT taps x NV vectors
// (wgrad). The vector width follows the target (-march=native): 16 floats with AVX-512, 8 with AVX.
// The output-channel axis of w is padded to a multiple of the vector width by the caller (the
// kernel gradient pads its own). Tests: tests/models/test_conv3d.py; timings: benchmarks/conv3d.py.

#include <algorithm>
#include <array>
#include <type_traits>
#include <utility>
#include <atomic>
#include <condition_variable>
#include <memory>
#include <mutex>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <initializer_list>
#include <thread>
#include <tuple>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Floats per vector: the CPU's widest, unless the build asks for another (an exported artifact's
// kernel calls pad channels to the width of the machine that exported it; GCC's vector extensions
// lower a width the CPU lacks to narrower instructions)
#if defined(SGF_JAX_VECTOR_WIDTH)
constexpr int VW = SGF_JAX_VECTOR_WIDTH;
static_assert(VW == 4 || VW == 8 || VW == 16, "SGF_JAX_VECTOR_WIDTH must be 4, 8 or 16");
#elif defined(__AVX512F__)
constexpr int VW = 16;
#elif defined(__AVX__)
constexpr int VW = 8;
#else
constexpr int VW = 4;
#endif
// vector of VW floats; the unaligned variant for loads and stores at any float address
typedef float vf __attribute__((vector_size(VW * 4)));
typedef float vfu __attribute__((vector_size(VW * 4), aligned(4)));

// Register blocks of the GEMM micro-kernels: R rows (output positions or taps) x NV vectors of
// channels in accumulators, plus the NV vectors of the current tap and one broadcast scalar.
// AVX-512 (32 registers): up to 28 accumulators, groups of up to 4 vectors. AVX2 and narrower
// (16 registers): R * NV + NV + 1 <= 16, groups of up to 2 vectors (the 6 x 2-vector block of AVX2
// GEMM kernels). With 4-vector groups there GCC kept the 12 accumulators but read the tap vectors
// from memory at every position (15 loads per 12 FMAs: load-bound), and the Chebyshev kernel
// gradient's 7 x 4 block spilled accumulators to the stack (both seen in objdump). On AVX-512 the
// 7 x 4 GEMM block needs 28 + 4 + 1 = 33 of the 32 registers: GCC keeps one accumulator on the
// stack (a load and a store per step); 6 x 4 ran no faster (benchmarks/kernel_ab.py, session 35).
constexpr int kMaxGroup = (VW == 16) ? 4 : 2;
template <int NV>
constexpr int block_rows() {
  return (VW == 16) ? 28 / NV : (16 - 1 - NV) / NV;
}

// At most this many workers per kernel call: SGF_JAX_CONV_THREADS, else the hardware's threads.
int max_workers() {
  static const int n = [] {
    const char* env = std::getenv("SGF_JAX_CONV_THREADS");
    int v = env ? std::atoi(env) : 0;
    if (v <= 0) v = static_cast<int>(std::thread::hardware_concurrency());
    return std::max(v, 1);
  }();
  return n;
}

// Runs fn(begin, end, worker) over [0, n) in chunks of `grain`, on the calling thread and up to
// workers - 1 tasks scheduled on XLA's intra-op thread pool (so concurrent kernels and XLA's own
// ops share the cores instead of oversubscribing them). Chunks are claimed from a shared counter
// and the caller returns once every chunk is done, whether or not each scheduled task ever ran:
// a task that starts late finds no chunk left and touches nothing but the shared state it owns,
// so no pool thread ever waits for another (no deadlock when all pool threads are busy).
// worker ids are < workers; each is used by one thread at a time.
struct ParallelState {
  std::atomic<int64_t> next{0}, done{0};
  std::atomic<int> ids{1};
  std::mutex mu;
  std::condition_variable cv;
};

template <typename F>
void parallel_for(ffi::ThreadPool* pool, int64_t n, int64_t grain, int workers, F fn) {
  const int64_t chunks = (n + grain - 1) / grain;
  workers = static_cast<int>(std::min<int64_t>(workers, chunks));
  if (workers <= 1 || pool == nullptr) {
    fn(0, n, 0);
    return;
  }
  auto st = std::make_shared<ParallelState>();
  auto work = [st, chunks, n, grain, &fn](int id) {
    for (int64_t c; (c = st->next.fetch_add(1)) < chunks;) {
      fn(c * grain, std::min(n, (c + 1) * grain), id);
      if (st->done.fetch_add(1) + 1 == chunks) {
        std::lock_guard<std::mutex> lock(st->mu);
        st->cv.notify_all();
      }
    }
  };
  for (int w = 1; w < workers; ++w) {
    pool->Schedule([st, chunks, work, workers] {
      if (st->next.load() >= chunks) return;  // all claimed: fn (on the caller's stack) may be gone
      const int id = st->ids.fetch_add(1);
      if (id < workers) work(id);
    });
  }
  work(0);
  std::unique_lock<std::mutex> lock(st->mu);
  st->cv.wait(lock, [&] { return st->done.load() == chunks; });
}

// Splits n into the fewest blocks of at most `most`, of sizes differing by at most one:
// calls fn(start, size) for each.
template <typename F>
inline void balanced_blocks(int64_t n, int64_t most, F fn) {
  const int64_t nb = (n + most - 1) / most;
  if (nb == 0) return;
  const int64_t base = n / nb, rem = n % nb;
  int64_t start = 0;
  for (int64_t k = 0; k < nb; ++k) {
    const int64_t size = base + (k < rem ? 1 : 0);
    fn(start, size);
    start += size;
  }
}

// A table of fn<R> for R = 1 .. N (index R - 1), to pick a register block size at run time.
template <typename Fn, template <int> class Make, int... R>
constexpr auto table_of(std::integer_sequence<int, R...>) {
  return std::array<Fn, sizeof...(R)>{Make<R + 1>::value...};
}

struct AlignedFree {
  void operator()(float* p) const { std::free(p); }
};
using Floats = std::unique_ptr<float[], AlignedFree>;
Floats aligned_floats(int64_t n) {
  return Floats(static_cast<float*>(std::aligned_alloc(64, ((n * 4 + 63) / 64) * 64)));
}

// n zeroed buffers of `size` floats: the kernel gradients' partial sums, one per share of the work.
std::vector<Floats> zeroed_partials(int64_t n, int64_t size) {
  std::vector<Floats> part;
  for (int64_t p = 0; p < n; ++p) {
    part.push_back(aligned_floats(size));
    std::memset(part.back().get(), 0, size * 4);
  }
  return part;
}

// out (rows, O) = the sum of the partials' (rows, OP) rows cropped to O, added in share order
// (the same bits in every run, whichever thread filled which partial).
void sum_partials(const std::vector<Floats>& part, int64_t rows, int64_t O, int64_t OP, float* out) {
  for (int64_t t = 0; t < rows; ++t) {
    for (int64_t o = 0; o < O; ++o) {
      float sum = 0.f;
      for (const Floats& p : part) sum += p[t * OP + o];
      out[t * O + o] = sum;
    }
  }
}

struct ConvShape {
  int64_t B, Xp, Yp, Zp, C;   // padded input
  int64_t kx, ky, kz, O, OP;  // kernel; O output channels, OP padded to a multiple of VW
  int64_t Xo, Yo, Zo;         // output
  // input rows (x, y) outside [x_lo, x_hi) x [y_lo, y_hi) are known to be zero (the caller's
  // padding): their taps are skipped, in both kernels
  int64_t x_lo, x_hi, y_lo, y_hi;
};

// ---- forward -------------------------------------------------------------------------------

// One output row (b, x, y): output positions [z0, z0 + RZ), channel vectors [v0, v0 + NV).
// acc[r][v] = sum_{i,j} sum_t xrow_ij[(z0 + r) * C + t] * w_ij[t][v], t < kz * C, with w in panels
// (pack_panels): this group's NV vectors of every tap contiguous.
template <int RZ, int NV>
void conv_block(const ConvShape& s, const float* xp, const float* w, float* y, int64_t row, int64_t z0,
                int64_t v0) {
  const int64_t yy = row % s.Yo, x = (row / s.Yo) % s.Xo, b = row / (s.Yo * s.Xo);
  vf acc[RZ][NV];
  _Pragma("GCC unroll 32") for (int r = 0; r < RZ; ++r)
    _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] = vf{};
  const int64_t T = s.kz * s.C, C = s.C;
  constexpr int64_t PW = NV * VW;  // panel row
  const float* panel = w + s.kx * s.ky * T * v0 * VW;
  for (int64_t i = 0; i < s.kx; ++i) {
    if (x + i < s.x_lo || x + i >= s.x_hi) continue;
    for (int64_t j = 0; j < s.ky; ++j) {
      if (yy + j < s.y_lo || yy + j >= s.y_hi) continue;
      const float* xr = xp + (((b * s.Xp + x + i) * s.Yp + yy + j) * s.Zp + z0) * C;
      const float* wr = panel + (i * s.ky + j) * T * PW;
      for (int64_t t = 0; t < T; ++t) {
        vf wv[NV];
        _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v)
          wv[v] = *reinterpret_cast<const vf*>(wr + t * PW + v * VW);
        _Pragma("GCC unroll 32") for (int r = 0; r < RZ; ++r) {
          const float a = xr[r * C + t];
          _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] += a * wv[v];
        }
      }
    }
  }
  float* yr = y + (row * s.Zo + z0) * s.O;
  _Pragma("GCC unroll 32") for (int r = 0; r < RZ; ++r) {
    _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) {
      const int64_t o = (v0 + v) * VW;
      float* dst = yr + r * s.O + o;
      if (o + VW <= s.O) {
        *reinterpret_cast<vfu*>(dst) = acc[r][v];
      } else {
        for (int64_t l = 0; l < s.O - o; ++l) dst[l] = acc[r][v][l];
      }
    }
  }
}

using ConvBlockFn = void (*)(const ConvShape&, const float*, const float*, float*, int64_t, int64_t, int64_t);
template <int NV> struct ConvBlocks {
  template <int R> struct Make { static constexpr ConvBlockFn value = &conv_block<R, NV>; };
  static constexpr int kMost = block_rows<NV>();
  static constexpr auto table = table_of<ConvBlockFn, Make>(std::make_integer_sequence<int, kMost>{});
};

template <int NV>
void conv_rows(const ConvShape& s, const float* xp, const float* w, float* y, int64_t v0, int64_t r0, int64_t r1) {
  for (int64_t row = r0; row < r1; ++row) {
    balanced_blocks(s.Zo, ConvBlocks<NV>::kMost, [&](int64_t z0, int64_t n) {
      ConvBlocks<NV>::table[n - 1](s, xp, w, y, row, z0, v0);
    });
  }
}

// channel vectors in groups of kMaxGroup (4 or 2), then 2 and 1 (fewer accumulators per group,
// more rows)
template <typename F>
inline void vector_groups(int64_t nv, F fn) {
  int64_t v = 0;
  for (; v + kMaxGroup <= nv; v += kMaxGroup) fn(std::integral_constant<int, kMaxGroup>{}, v);
  if (kMaxGroup > 2 && v + 2 <= nv) { fn(std::integral_constant<int, 2>{}, v); v += 2; }
  if (v < nv) fn(std::integral_constant<int, 1>{}, v);
}

// The GEMM kernels' right-hand matrices in panels: each of `planes` matrices (rows, OP) with, for
// each group of channel vectors (vector_groups: v0, nv), its rows' nv vectors contiguous at
// plane + rows * v0 * VW, row t at + t * nv * VW. A micro-kernel then reads its weights
// sequentially; in the row-major (rows, OP) layout it read one cache line every OP floats, and for
// OP a multiple of 128 floats all of them fell into 1/8 of the L1 cache's sets (at OP = 128 a
// 384-row panel, 24 KB, was fetched from L2 again for every block of output rows).
// One plane: rows of O floats at stride ws -> dst (rows * OP floats, panels; channels >= O zero).
void pack_plane(const float* w, int64_t rows, int64_t ws, int64_t O, int64_t OP, float* dst) {
  vector_groups(OP / VW, [&](auto nv, int64_t v0) {
    constexpr int64_t PW = nv() * VW;
    const int64_t o0 = v0 * VW, width = std::min<int64_t>(PW, O - o0);
    float* d = dst + rows * o0;
    for (int64_t t = 0; t < rows; ++t) {
      std::memcpy(d + t * PW, w + t * ws + o0, width * sizeof(float));
      std::memset(d + t * PW + width, 0, (PW - width) * sizeof(float));
    }
  });
}

Floats pack_panels(ffi::ThreadPool* pool, const float* w, int64_t planes, int64_t rows, int64_t OP) {
  Floats out = aligned_floats(planes * rows * OP);
  const int64_t size = rows * OP, grain = std::max<int64_t>(1, (int64_t{1} << 16) / std::max<int64_t>(size, 1));
  parallel_for(pool, planes, grain, size * planes >= (int64_t{1} << 18) ? max_workers() : 1,
               [&](int64_t p0, int64_t p1, int) {
    for (int64_t p = p0; p < p1; ++p) pack_plane(w + p * size, rows, OP, OP, OP, out.get() + p * size);
  });
  return out;
}

// w packed (pack_panels: one plane of kx * ky * kz * C rows)
void conv_forward(ffi::ThreadPool* pool, const ConvShape& s, const float* xp, const float* w, float* y) {
  const int64_t rows = s.B * s.Xo * s.Yo;
  parallel_for(pool, rows, std::max<int64_t>(1, rows / (16 * max_workers())), max_workers(),
               [&](int64_t r0, int64_t r1, int) {
    vector_groups(s.OP / VW, [&](auto nv, int64_t v0) { conv_rows<nv()>(s, xp, w, y, v0, r0, r1); });
  });
}

// The rows of a matrix whose columns are held in up to three pieces: row r is the
// concatenation of piece k's row r, len[k] floats at p[k] + r * stride[k] (k < n). The ChebConv
// layer's basis rows [v | T_1 .. T_{K-1} | T_K] where each term already lies (the input, one
// item's buffer of the middle terms, a block buffer), read in place instead of copied together.
struct RowPieces {
  const float* p[3];
  int64_t stride[3], len[3];
  int n;
  int64_t width() const { return n == 0 ? 0 : len[0] + (n > 1 ? len[1] : 0) + (n > 2 ? len[2] : 0); }
  RowPieces from(int64_t r0) const {  // the rows from r0 on
    RowPieces out = *this;
    for (int k = 0; k < n; ++k) out.p[k] += r0 * stride[k];
    return out;
  }
  RowPieces& add(const float* q, int64_t qs, int64_t l) {
    p[n] = q, stride[n] = qs, len[n] = l, ++n;
    return *this;
  }
};

inline RowPieces contiguous_rows(const float* a, int64_t C) { return RowPieces{}.add(a, C, C); }

// One register block of out (RZ rows x O, row-major) = a (RZ rows x K, K = a.width(), in pieces)
// @ w (K x OP, pack_plane's panels), the channel vectors [o0, o0 + NV * VW): project_rows'
// micro-kernel, for the GEMMs of the Winograd convolution, the ChebConv layer and the attention.
// The direct convolution's register blocks (conv_block's sums in conv_block's order) without its
// bookkeeping (an output row's position, three integer divisions per block, which at K = 16 taps
// cost as much as the block's multiply-adds). Each sum runs over t = 0 .. K - 1 in order, piece
// after piece: the same sums whether the rows come in one piece or several.
template <int RZ, int NV>
void gemm_block(const RowPieces& a, const float* panel, float* out, int64_t O, int64_t o0) {
  vf acc[RZ][NV];
  _Pragma("GCC unroll 32") for (int r = 0; r < RZ; ++r)
    _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] = vf{};
  constexpr int64_t PW = NV * VW;
  for (int k = 0; k < a.n; ++k) {
    const float* ak = a.p[k];
    const int64_t lda = a.stride[k], K = a.len[k];
    for (int64_t t = 0; t < K; ++t) {
      vf wv[NV];
      _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) wv[v] = *reinterpret_cast<const vf*>(panel + t * PW + v * VW);
      _Pragma("GCC unroll 32") for (int r = 0; r < RZ; ++r) {
        const float x = ak[r * lda + t];
        _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] += x * wv[v];
      }
    }
    panel += K * PW;
  }
  _Pragma("GCC unroll 32") for (int r = 0; r < RZ; ++r) {
    _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) {
      const int64_t o = o0 + v * VW;
      float* dst = out + r * O + o;
      if (o + VW <= O) {
        *reinterpret_cast<vfu*>(dst) = acc[r][v];
      } else {
        for (int64_t l = 0; l < O - o; ++l) dst[l] = acc[r][v][l];
      }
    }
  }
}

using GemmBlockFn = void (*)(const RowPieces&, const float*, float*, int64_t, int64_t);
template <int NV> struct GemmBlocks {
  template <int R> struct Make { static constexpr GemmBlockFn value = &gemm_block<R, NV>; };
  static constexpr int kMost = block_rows<NV>();
  static constexpr auto table = table_of<GemmBlockFn, Make>(std::make_integer_sequence<int, kMost>{});
};

// out rows (n, O) = rows (n, C) @ w (C, OP), w packed (pack_panels), both row-major; rows in
// pieces (C = rows.width()).
// Block of rows outer, channel groups inner: the block's rows (at most kMost x C floats) stay in
// L1 while w's panels stream past.
void project_rows(const RowPieces& rows, int64_t n, const float* w, int64_t O, int64_t OP, float* out) {
  const int64_t C = rows.width();
  balanced_blocks(n, GemmBlocks<kMaxGroup>::kMost, [&](int64_t r0, int64_t m) {
    const RowPieces block = rows.from(r0);
    vector_groups(OP / VW, [&](auto nv, int64_t v0) {
      GemmBlocks<nv()>::table[m - 1](block, w + C * v0 * VW, out + r0 * O, O, v0 * VW);
    });
  });
}

void project_rows(const float* rows, int64_t n, int64_t C, const float* w, int64_t O, int64_t OP, float* out) {
  project_rows(contiguous_rows(rows, C), n, w, O, OP, out);
}

// ---- kernel gradient -----------------------------------------------------------------------

// dw_ij[(t0 + r) * OP + v * VW] += sum_{rows, z} xrow_ij[z * C + t0 + r] * g[z * OP + v * VW] for
// r < RT taps of the tap row (i, j) and NV channel vectors, over a chunk of output rows.
template <int RT, int NV>
void wgrad_block(const ConvShape& s, const float* const* xrows, const float* const* grows, int64_t nrows,
                 float* dw_ij, int64_t t0, int64_t v0) {
  vf acc[RT][NV];
  const int64_t C = s.C, OP = s.OP;
  float* d = dw_ij + t0 * OP + v0 * VW;
  _Pragma("GCC unroll 32") for (int r = 0; r < RT; ++r)
    _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] = *reinterpret_cast<const vf*>(d + r * OP + v * VW);
  for (int64_t k = 0; k < nrows; ++k) {
    const float* x = xrows[k] + t0;
    const float* g = grows[k] + v0 * VW;
    for (int64_t z = 0; z < s.Zo; ++z) {
      vf gv[NV];
      _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) gv[v] = *reinterpret_cast<const vf*>(g + z * OP + v * VW);
      _Pragma("GCC unroll 32") for (int r = 0; r < RT; ++r) {
        const float a = x[z * C + r];
        _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] += a * gv[v];
      }
    }
  }
  _Pragma("GCC unroll 32") for (int r = 0; r < RT; ++r)
    _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) *reinterpret_cast<vf*>(d + r * OP + v * VW) = acc[r][v];
}

using WgradBlockFn = void (*)(const ConvShape&, const float* const*, const float* const*, int64_t, float*, int64_t,
                              int64_t);
template <int NV> struct WgradBlocks {
  template <int R> struct Make { static constexpr WgradBlockFn value = &wgrad_block<R, NV>; };
  static constexpr int kMost = block_rows<NV>();
  static constexpr auto table = table_of<WgradBlockFn, Make>(std::make_integer_sequence<int, kMost>{});
};

// Output rows per chunk of the kernel gradient: the accumulators are loaded and stored once per
// chunk; the chunk's input and gradient rows stay in cache while every tap is accumulated.
constexpr int64_t kWgradRows = 8;

void conv_wgrad(ffi::ThreadPool* pool, const ConvShape& s, const float* xp, const float* g, float* dw) {
  const int64_t rows = s.B * s.Xo * s.Yo, T = s.kz * s.C;
  const int64_t wsize = s.kx * s.ky * T * s.OP;
  if (rows == 0) {  // an empty batch or output: no shares to divide the rows into
    std::memset(dw, 0, s.kx * s.ky * T * s.O * 4);
    return;
  }
  const int workers = static_cast<int>(
      std::max<int64_t>(1, std::min<int64_t>(max_workers(), (rows + kWgradRows - 1) / kWgradRows)));
  // The rows in fixed shares (a multiple of kWgradRows rows each; several per worker, claimed as
  // threads come free, for balance, as far as their partials stay within ~16 MB), each share with
  // its own partial sum (padded channels) and padded gradient chunk, the partials added in share
  // order: the same sums in every run, whichever thread takes which share.
  const int64_t target = std::max<int64_t>(workers, std::min<int64_t>(4 * workers, (int64_t{4} << 20) / wsize));
  const int64_t per = ((rows + target - 1) / target + kWgradRows - 1) / kWgradRows * kWgradRows;
  const int64_t shares = (rows + per - 1) / per;
  const std::vector<Floats> part = zeroed_partials(shares, wsize);
  const std::vector<Floats> gbuf = zeroed_partials(shares, kWgradRows * s.Zo * s.OP);
  parallel_for(pool, rows, per, workers, [&](int64_t s0, int64_t s1, int) {
    float* acc = part[s0 / per].get();
    float* gc = gbuf[s0 / per].get();
    for (int64_t r0 = s0; r0 < s1; r0 += kWgradRows) {
      const int64_t r1 = std::min(s1, r0 + kWgradRows), n = r1 - r0;
      for (int64_t k = 0; k < n; ++k)
        for (int64_t z = 0; z < s.Zo; ++z)
          std::memcpy(gc + (k * s.Zo + z) * s.OP, g + ((r0 + k) * s.Zo + z) * s.O, s.O * 4);
      const float* xrows[kWgradRows];
      const float* grows[kWgradRows];
      for (int64_t i = 0; i < s.kx; ++i) {
        for (int64_t j = 0; j < s.ky; ++j) {
          int64_t m = 0;  // the chunk's rows whose input row for this (i, j) is not padding
          for (int64_t k = 0; k < n; ++k) {
            const int64_t row = r0 + k, yy = row % s.Yo, x = (row / s.Yo) % s.Xo, b = row / (s.Yo * s.Xo);
            if (x + i < s.x_lo || x + i >= s.x_hi || yy + j < s.y_lo || yy + j >= s.y_hi) continue;
            xrows[m] = xp + (((b * s.Xp + x + i) * s.Yp + yy + j) * s.Zp) * s.C;
            grows[m++] = gc + k * s.Zo * s.OP;
          }
          if (m == 0) continue;
          float* dij = acc + (i * s.ky + j) * T * s.OP;
          vector_groups(s.OP / VW, [&](auto nv, int64_t v0) {
            balanced_blocks(T, WgradBlocks<nv()>::kMost, [&](int64_t t0, int64_t nb) {
              WgradBlocks<nv()>::table[nb - 1](s, xrows, grows, m, dij, t0, v0);
            });
          });
        }
      }
    }
  });
  sum_partials(part, s.kx * s.ky * T, s.O, s.OP, dw);  // dw (kx, ky, kz, C, O) from the padded partials
}

// ---- one input channel, mostly zeros (PoseNet's first convolution) ----------------------------
//
// PoseNet's input is the voxelised depth, a surface in the volume: a few percent of its voxels are
// nonzero. Its 7^3, 1 -> 16 convolution (the step's largest single kernel call, forward and kernel
// gradient ~9% of the paper PoseNet step in a profile; benchmarks/README, "Session 22") then runs
// over the nonzeros only: each nonzero input
// value v at (b, x, y, z) adds v w[i][j][k] to the outputs (x - i, y - j, z - k) and
// v g[x - i][y - j][z - k] to dw[i][j][k], kx ky kz vector multiply-adds per nonzero instead of per
// output. Both go by output rows: the forward adds into a row buffer, the kernel gradient reads
// the row's gradient (in cache) and keeps each (i, j)'s kz sums in registers over an input row.
// Used when the nonzeros are at most 1 / kSparseInputDensity of the outputs (a margin, not a
// measured crossover: a multiply-add here goes through memory, the dense kernels' stay in
// registers); the same sums in another order, the same bits in every run.
constexpr int64_t kSparseInputDensity = 8;

struct SparseRows {  // xp's (B Xp Yp) rows of Zp values as their nonzeros: z and value, CSR
  std::vector<int64_t> ptr;
  std::vector<int32_t> z;
  std::vector<float> v;
};

// The nonzeros of a one-channel xp, or false (and nothing kept) when there are too many.
bool sparse_rows(const ConvShape& s, const float* xp, SparseRows* out) {
  if (s.C != 1) return false;
  const int64_t rows = s.B * s.Xp * s.Yp, total = rows * s.Zp;
  int64_t nnz = 0;
  for (int64_t i = 0; i < total; ++i) nnz += xp[i] != 0.f;
  if (nnz * kSparseInputDensity > s.B * s.Xo * s.Yo * s.Zo) return false;  // the dense kernels' work per tap
  out->ptr.assign(rows + 1, 0);
  out->z.resize(nnz);
  out->v.resize(nnz);
  int64_t k = 0;
  for (int64_t r = 0; r < rows; ++r) {
    const float* row = xp + r * s.Zp;
    for (int64_t z = 0; z < s.Zp; ++z) {
      if (row[z] != 0.f) {
        out->z[k] = static_cast<int32_t>(z);
        out->v[k++] = row[z];
      }
    }
    out->ptr[r + 1] = k;
  }
  return true;
}

// dst[0, n) += a * src[0, n), n a multiple of VW (dst and src unaligned)
inline void axpy_vectors(float a, const float* src, float* dst, int64_t n) {
  for (int64_t o = 0; o < n; o += VW)
    *reinterpret_cast<vfu*>(dst + o) += a * *reinterpret_cast<const vfu*>(src + o);
}

// y (B, Xo, Yo, Zo, O) from the nonzeros of xp and w (kx, ky, kz, 1, OP) (not packed): per output
// row, its (kx, ky) input rows' nonzeros added into a (Zo, OP) buffer, then stored.
void conv_forward_sparse(ffi::ThreadPool* pool, const ConvShape& s, const SparseRows& x, const float* w, float* y) {
  const int64_t rows = s.B * s.Xo * s.Yo;
  parallel_for(pool, rows, std::max<int64_t>(1, rows / (16 * max_workers())), max_workers(),
               [&](int64_t r0, int64_t r1, int) {
    std::vector<float> buf(s.Zo * s.OP);
    float* acc = buf.data();
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t yy = row % s.Yo, xx = (row / s.Yo) % s.Xo, b = row / (s.Yo * s.Xo);
      std::memset(acc, 0, s.Zo * s.OP * 4);
      for (int64_t i = 0; i < s.kx; ++i) {
        for (int64_t j = 0; j < s.ky; ++j) {
          const int64_t r = (b * s.Xp + xx + i) * s.Yp + yy + j;
          const float* wij = w + (i * s.ky + j) * s.kz * s.OP;
          for (int64_t e = x.ptr[r]; e < x.ptr[r + 1]; ++e) {
            const int64_t z = x.z[e];
            const float v = x.v[e];
            // outputs z - k for the taps k with 0 <= z - k < Zo
            for (int64_t k = std::max<int64_t>(0, z - s.Zo + 1); k < std::min<int64_t>(s.kz, z + 1); ++k)
              axpy_vectors(v, wij + k * s.OP, acc + (z - k) * s.OP, s.OP);
          }
        }
      }
      float* yr = y + row * s.Zo * s.O;
      for (int64_t z = 0; z < s.Zo; ++z) std::memcpy(yr + z * s.O, acc + z * s.OP, s.O * 4);
    }
  });
}

// One (output row, i, j) of conv_wgrad_sparse for O = VW outputs and kz <= kSparseTaps: d[k] +=
// v g[z - k] over the input row's nonzeros (v at z), the kz sums in registers (each summed in the
// same order as through memory).
constexpr int64_t kSparseTaps = 8;

inline void sparse_wgrad_row(const ConvShape& s, const SparseRows& x, int64_t r, const float* gr, float* d) {
  vf acc[kSparseTaps];
  _Pragma("GCC unroll 8") for (int k = 0; k < kSparseTaps; ++k)
    acc[k] = k < s.kz ? *reinterpret_cast<const vfu*>(d + k * VW) : vf{};
  for (int64_t e = x.ptr[r]; e < x.ptr[r + 1]; ++e) {
    const int64_t z = x.z[e];
    const vf v = vf{} + x.v[e];
    if (z >= s.kz - 1 && z < s.Zo) {  // every tap's output inside the row
      _Pragma("GCC unroll 8") for (int k = 0; k < kSparseTaps; ++k)
        if (k < s.kz) acc[k] += v * *reinterpret_cast<const vfu*>(gr + (z - k) * VW);
    } else {
      _Pragma("GCC unroll 8") for (int k = 0; k < kSparseTaps; ++k)
        if (k < s.kz && z - k >= 0 && z - k < s.Zo) acc[k] += v * *reinterpret_cast<const vfu*>(gr + (z - k) * VW);
    }
  }
  _Pragma("GCC unroll 8") for (int k = 0; k < kSparseTaps; ++k)
    if (k < s.kz) *reinterpret_cast<vfu*>(d + k * VW) = acc[k];
}

// dw (kx, ky, kz, 1, O) from the nonzeros of xp and g (B, Xo, Yo, Zo, O): per output row its
// gradient row (Zo x O, in cache) against the nonzeros of its (kx, ky) input rows, in fixed shares
// of the output rows, each adding into its own partial (kx ky kz, OP), the partials added in share
// order.
void conv_wgrad_sparse(ffi::ThreadPool* pool, const ConvShape& s, const SparseRows& x, const float* g, float* dw) {
  const int64_t rows = s.B * s.Xo * s.Yo, taps = s.kx * s.ky * s.kz, wsize = taps * s.OP;
  const int workers = max_workers();
  const int64_t per = std::max<int64_t>(1, (rows + 4 * workers - 1) / (4 * workers));
  const std::vector<Floats> part = zeroed_partials((rows + per - 1) / per, wsize);
  const int64_t ov = s.O / VW * VW;  // g's whole vectors; the rest of its O channels one by one
  parallel_for(pool, rows, per, workers, [&](int64_t s0, int64_t s1, int) {
    float* acc = part[s0 / per].get();
    for (int64_t row = s0; row < s1; ++row) {
      const int64_t yy = row % s.Yo, xx = (row / s.Yo) % s.Xo, b = row / (s.Yo * s.Xo);
      const float* gr = g + row * s.Zo * s.O;
      for (int64_t i = 0; i < s.kx; ++i) {
        for (int64_t j = 0; j < s.ky; ++j) {
          const int64_t r = (b * s.Xp + xx + i) * s.Yp + yy + j;
          float* dij = acc + (i * s.ky + j) * s.kz * s.OP;
          if (x.ptr[r] == x.ptr[r + 1]) continue;
          if (s.O == VW && s.kz <= kSparseTaps) {  // the kz taps' sums in registers over the row
            sparse_wgrad_row(s, x, r, gr, dij);
            continue;
          }
          for (int64_t e = x.ptr[r]; e < x.ptr[r + 1]; ++e) {
            const int64_t z = x.z[e];
            const float v = x.v[e];
            for (int64_t k = std::max<int64_t>(0, z - s.Zo + 1); k < std::min<int64_t>(s.kz, z + 1); ++k) {
              const float* gz = gr + (z - k) * s.O;
              float* d = dij + k * s.OP;
              axpy_vectors(v, gz, d, ov);
              for (int64_t o = ov; o < s.O; ++o) d[o] += v * gz[o];
            }
          }
        }
      }
    }
  });
  sum_partials(part, taps, s.O, s.OP, dw);
}

// acc (C, OP) += u^T g over n rows (the Chebyshev and Winograd kernel gradients): RT taps x NV
// vectors in registers over the rows, added into acc; g's NV vectors of row i at g + i * gs.
template <int RT, int NV>
inline void tn_block(const float* u, int64_t us, const float* g, int64_t gs, int64_t n, float* acc, int64_t OP,
                     int64_t t0, int64_t v0) {
  vf r[RT][NV];
  _Pragma("GCC unroll 8") for (int t = 0; t < RT; ++t)
    _Pragma("GCC unroll 8") for (int v = 0; v < NV; ++v) r[t][v] = vf{};
  for (int64_t i = 0; i < n; ++i) {
    vf gv[NV];
    _Pragma("GCC unroll 8") for (int v = 0; v < NV; ++v) gv[v] = *reinterpret_cast<const vfu*>(g + i * gs + v * VW);
    _Pragma("GCC unroll 8") for (int t = 0; t < RT; ++t) {
      const float x = u[i * us + t0 + t];
      _Pragma("GCC unroll 8") for (int v = 0; v < NV; ++v) r[t][v] += x * gv[v];
    }
  }
  _Pragma("GCC unroll 8") for (int t = 0; t < RT; ++t)
    _Pragma("GCC unroll 8") for (int v = 0; v < NV; ++v) {
      vfu* d = reinterpret_cast<vfu*>(acc + (t0 + t) * OP + (v0 + v) * VW);
      *d = *d + r[t][v];
    }
}

using TnBlockFn = void (*)(const float*, int64_t, const float*, int64_t, int64_t, float*, int64_t, int64_t, int64_t);
template <int NV> struct TnBlocks {
  template <int R> struct Make { static constexpr TnBlockFn value = &tn_block<R, NV>; };
  static constexpr int kMost = (VW == 16) ? 7 : block_rows<NV>();  // AVX-512: 7 x 4 = 28 accumulators
  static constexpr auto table = table_of<TnBlockFn, Make>(std::make_integer_sequence<int, kMost>{});
};

// acc (C, OP) += u^T g over n rows; u rows of stride us (C used); g (n, OP) row-major, or packed
// in panels (g_packed: pack_panels' layout, one plane of n rows). The taps in the fewest blocks of
// at most kMost, of even sizes.
void tn_rows(const float* u, int64_t us, int64_t C, const float* g, int64_t n, float* acc, int64_t OP,
             bool g_packed = false) {
  vector_groups(OP / VW, [&](auto nv, int64_t v0) {
    const float* gp = g_packed ? g + n * v0 * VW : g + v0 * VW;
    const int64_t gs = g_packed ? nv() * VW : OP;
    balanced_blocks(C, TnBlocks<nv()>::kMost, [&](int64_t t0, int64_t r) {
      TnBlocks<nv()>::table[r - 1](u, us, gp, gs, n, acc, OP, t0, v0);
    });
  });
}

// ---- Winograd F(2x2x2, 3x3x3) and F(2x2x2, 5x5x5) forward -----------------------------------
//
// Written out below for the 3^3 kernels; the 5^3 kernels (VoxelNet's Inception branches, 88% of
// its multiply-adds) take the same path with 6x6x6 patches, 216 transformed positions and
// F(2, 5)'s transforms (Wino5, WinoShape::P = 6; 27 multiply-adds per output and channel pair
// instead of 125). The kernels tell the two apart by u's (dU's) first extent, 64 or 216.
//
// The stride-1 3^3 convolutions (most of PoseNet's FLOPs) in Winograd's minimal
// filtering form (Lavin & Gray 2016, in 3D): each 2x2x2 block of outputs ("tile") is
//   y_tile = A^T [ sum_c (B^T d_c B) . U_c ] A     (per axis, separably)
// of its 4x4x4 input patch d_c per input channel c and the transformed kernel U = G w G^T
// (64 values per (c, o); computed in JAX, conv3d.py), with
//   B^T d = (d0 - d2, d1 + d2, d2 - d1, d1 - d3),  G g = (g0, (g0 + g1 + g2) / 2, (g0 - g1 + g2) / 2, g2),
//   A^T m = (m0 + m1 + m2, m1 - m2 - m3).
// The channel sums are 64 GEMMs (one per transformed position a): M_a = V_a U_a over a chunk of
// tiles, 8 multiply-adds per output and channel pair instead of the direct form's 27. Per chunk of
// tiles, on one thread: the input transform into V (64 x tiles x CP), the 64 GEMMs on the conv's
// register-blocked micro-kernel into M (64 x tiles x OP), the output transform into y. V and M of
// a chunk stay in the core's cache (about 1 MB together).
//
//   xp (B, 2TX + 2, 2TY + 2, 2TZ + 2, CP), u (64, CP, OP) -> y (B, 2TX, 2TY, 2TZ, O), u packed
//   (pack_panels: 64 planes of CP rows)
// CP and OP multiples of the vector width (the caller pads channels with zeros), O <= OP.

struct WinoShape {
  int64_t B, TX, TY, TZ, CP, OP, O;
  int64_t P = 4;  // the input patch's extent: 4 for F(2, 3) (3^3 kernels), 6 for F(2, 5) (5^3)
  int64_t Xp() const { return 2 * TX + P - 2; }
  int64_t Yp() const { return 2 * TY + P - 2; }
  int64_t Zp() const { return 2 * TZ + P - 2; }
  int64_t tiles() const { return B * TX * TY * TZ; }
  int64_t positions() const { return P * P * P; }  // transformed positions per tile (64 or 216)
};

// F(2, 5) along one axis (Lavin & Gray's construction at the points 0, 1, -1, 2, -2 and infinity;
// the 3^3 form's F(2, 3) transforms are written out below): d (6) -> B^T d, m (6) -> A^T m (2),
// and the gradient's g (2) -> A g (6). G (6 x 5), the kernel's, is in conv3d.py.
struct Wino5 {
  static constexpr float BT[6][6] = {{4, 0, -5, 0, 1, 0},  {0, -4, -4, 1, 1, 0}, {0, 4, -4, -1, 1, 0},
                                     {0, -2, -1, 2, 1, 0}, {0, 2, -1, -2, 1, 0}, {0, 4, 0, -5, 0, 1}};
  static constexpr float AT[2][6] = {{1, 1, 1, 1, 1, 0}, {0, 1, -1, 2, -2, 1}};
};

// sum_k c[k] a[k] over the nonzero constants c (the loops unroll and the zeros, ones and minus
// ones fold at compile time; no 0 * x terms, which IEEE arithmetic would keep)
template <int N>
inline vf wino_dot(const float (&c)[N], const vf* a) {
  vf acc{};
  bool first = true;
  _Pragma("GCC unroll 8") for (int k = 0; k < N; ++k) {
    if (c[k] == 0.f) continue;
    const vf t = c[k] == 1.f ? a[k] : c[k] == -1.f ? -a[k] : c[k] * a[k];
    acc = first ? t : acc + t;
    first = false;
  }
  return acc;
}

// tile n -> the (b, x, y, z) index of its first output
inline void tile_origin(const WinoShape& s, int64_t n, int64_t* b, int64_t* x, int64_t* y, int64_t* z) {
  *z = 2 * (n % s.TZ);
  n /= s.TZ;
  *y = 2 * (n % s.TY);
  n /= s.TY;
  *x = 2 * (n % s.TX);
  *b = n / s.TX;
}

// The 4x4x4 patch at (b, x, y, z) of VW input channels from cv -> V[a * vstride] for a = 64 positions.
inline void wino_input_tile(const WinoShape& s, const float* xp, int64_t b, int64_t x, int64_t y, int64_t z,
                            int64_t c, float* v, int64_t vstride) {
  const int64_t sz = s.CP, sy = s.Zp() * sz, sx = s.Yp() * sy;
  const float* p = xp + (((b * s.Xp() + x) * s.Yp() + y) * s.Zp() + z) * sz + c;
  vf d[4][4][4];
  _Pragma("GCC unroll 4") for (int i = 0; i < 4; ++i) {
    _Pragma("GCC unroll 4") for (int j = 0; j < 4; ++j) {
      const float* q = p + i * sx + j * sy;
      const vf a0 = *reinterpret_cast<const vfu*>(q), a1 = *reinterpret_cast<const vfu*>(q + sz),
               a2 = *reinterpret_cast<const vfu*>(q + 2 * sz), a3 = *reinterpret_cast<const vfu*>(q + 3 * sz);
      d[i][j][0] = a0 - a2, d[i][j][1] = a1 + a2, d[i][j][2] = a2 - a1, d[i][j][3] = a1 - a3;
    }
    _Pragma("GCC unroll 4") for (int k = 0; k < 4; ++k) {
      const vf a0 = d[i][0][k], a1 = d[i][1][k], a2 = d[i][2][k], a3 = d[i][3][k];
      d[i][0][k] = a0 - a2, d[i][1][k] = a1 + a2, d[i][2][k] = a2 - a1, d[i][3][k] = a1 - a3;
    }
  }
  _Pragma("GCC unroll 4") for (int j = 0; j < 4; ++j) {
    _Pragma("GCC unroll 4") for (int k = 0; k < 4; ++k) {
      const vf a0 = d[0][j][k], a1 = d[1][j][k], a2 = d[2][j][k], a3 = d[3][j][k];
      const int a = j * 4 + k;
      *reinterpret_cast<vf*>(v + a * vstride) = a0 - a2;
      *reinterpret_cast<vf*>(v + (16 + a) * vstride) = a1 + a2;
      *reinterpret_cast<vf*>(v + (32 + a) * vstride) = a2 - a1;
      *reinterpret_cast<vf*>(v + (48 + a) * vstride) = a1 - a3;
    }
  }
}

// The outputs (b, x, y, z) and (b, x + 1, y, z), channels [o, min(o + VW, O)), from r: both
// forward forms' last step.
inline void wino_store_pair(const WinoShape& s, const vf (&r)[2], int64_t b, int64_t x, int64_t y, int64_t z,
                            int64_t o, float* out) {
  const int64_t Xo = 2 * s.TX, Yo = 2 * s.TY, Zo = 2 * s.TZ, n = std::min<int64_t>(VW, s.O - o);
  _Pragma("GCC unroll 2") for (int i = 0; i < 2; ++i) {
    float* dst = out + (((b * Xo + x + i) * Yo + y) * Zo + z) * s.O + o;
    if (n == VW) {
      *reinterpret_cast<vfu*>(dst) = r[i];
    } else {
      for (int64_t l = 0; l < n; ++l) dst[l] = r[i][l];
    }
  }
}

// M[a * mstride] for the 64 positions a, VW output channels from o -> the 2x2x2 outputs at
// (b, x, y, z), channels [o, min(o + VW, O)).
inline void wino_output_tile(const WinoShape& s, const float* m, int64_t mstride, int64_t b, int64_t x, int64_t y,
                             int64_t z, int64_t o, float* out) {
  vf e[4][4][2];
  _Pragma("GCC unroll 4") for (int i = 0; i < 4; ++i) {
    _Pragma("GCC unroll 4") for (int j = 0; j < 4; ++j) {
      const float* q = m + (i * 16 + j * 4) * mstride;
      const vf a0 = *reinterpret_cast<const vf*>(q), a1 = *reinterpret_cast<const vf*>(q + mstride),
               a2 = *reinterpret_cast<const vf*>(q + 2 * mstride), a3 = *reinterpret_cast<const vf*>(q + 3 * mstride);
      e[i][j][0] = a0 + a1 + a2, e[i][j][1] = a1 - a2 - a3;
    }
  }
  vf f[4][2][2];
  _Pragma("GCC unroll 4") for (int i = 0; i < 4; ++i)
    _Pragma("GCC unroll 2") for (int k = 0; k < 2; ++k) {
      f[i][0][k] = e[i][0][k] + e[i][1][k] + e[i][2][k];
      f[i][1][k] = e[i][1][k] - e[i][2][k] - e[i][3][k];
    }
  _Pragma("GCC unroll 2") for (int j = 0; j < 2; ++j) {
    _Pragma("GCC unroll 2") for (int k = 0; k < 2; ++k) {
      const vf r[2] = {f[0][j][k] + f[1][j][k] + f[2][j][k], f[1][j][k] - f[2][j][k] - f[3][j][k]};
      wino_store_pair(s, r, b, x, y + j, z + k, o, out);
    }
  }
}

// The F(2, 5) tiles: the 6x6x6 patch -> V[a * vstride] for the 216 positions a = (i * 6 + j) * 6 + k.
inline void wino5_input_tile(const WinoShape& s, const float* xp, int64_t b, int64_t x, int64_t y, int64_t z,
                             int64_t c, float* v, int64_t vstride) {
  const int64_t sz = s.CP, sy = s.Zp() * sz, sx = s.Yp() * sy;
  const float* p = xp + (((b * s.Xp() + x) * s.Yp() + y) * s.Zp() + z) * sz + c;
  vf d[6][6][6];
  _Pragma("GCC unroll 6") for (int i = 0; i < 6; ++i) {
    _Pragma("GCC unroll 6") for (int j = 0; j < 6; ++j) {  // along z
      vf a[6];
      const float* q = p + i * sx + j * sy;
      _Pragma("GCC unroll 6") for (int k = 0; k < 6; ++k) a[k] = *reinterpret_cast<const vfu*>(q + k * sz);
      _Pragma("GCC unroll 6") for (int k = 0; k < 6; ++k) d[i][j][k] = wino_dot(Wino5::BT[k], a);
    }
    _Pragma("GCC unroll 6") for (int k = 0; k < 6; ++k) {  // along y
      vf a[6];
      _Pragma("GCC unroll 6") for (int j = 0; j < 6; ++j) a[j] = d[i][j][k];
      _Pragma("GCC unroll 6") for (int j = 0; j < 6; ++j) d[i][j][k] = wino_dot(Wino5::BT[j], a);
    }
  }
  _Pragma("GCC unroll 6") for (int j = 0; j < 6; ++j) {  // along x, stored
    _Pragma("GCC unroll 6") for (int k = 0; k < 6; ++k) {
      vf a[6];
      _Pragma("GCC unroll 6") for (int i = 0; i < 6; ++i) a[i] = d[i][j][k];
      _Pragma("GCC unroll 6") for (int i = 0; i < 6; ++i)
        *reinterpret_cast<vf*>(v + ((i * 6 + j) * 6 + k) * vstride) = wino_dot(Wino5::BT[i], a);
    }
  }
}

// M[a * mstride] for the 216 positions -> the 2x2x2 outputs at (b, x, y, z), channels [o, min(o + VW, O)).
inline void wino5_output_tile(const WinoShape& s, const float* m, int64_t mstride, int64_t b, int64_t x, int64_t y,
                              int64_t z, int64_t o, float* out) {
  vf e[6][6][2];
  _Pragma("GCC unroll 6") for (int i = 0; i < 6; ++i) {
    _Pragma("GCC unroll 6") for (int j = 0; j < 6; ++j) {
      vf a[6];
      const float* q = m + (i * 36 + j * 6) * mstride;
      _Pragma("GCC unroll 6") for (int k = 0; k < 6; ++k) a[k] = *reinterpret_cast<const vf*>(q + k * mstride);
      e[i][j][0] = wino_dot(Wino5::AT[0], a), e[i][j][1] = wino_dot(Wino5::AT[1], a);
    }
  }
  vf f[6][2][2];
  _Pragma("GCC unroll 6") for (int i = 0; i < 6; ++i)
    _Pragma("GCC unroll 2") for (int k = 0; k < 2; ++k) {
      vf a[6];
      _Pragma("GCC unroll 6") for (int j = 0; j < 6; ++j) a[j] = e[i][j][k];
      f[i][0][k] = wino_dot(Wino5::AT[0], a), f[i][1][k] = wino_dot(Wino5::AT[1], a);
    }
  _Pragma("GCC unroll 2") for (int j = 0; j < 2; ++j) {
    _Pragma("GCC unroll 2") for (int k = 0; k < 2; ++k) {
      vf a[6];
      _Pragma("GCC unroll 6") for (int i = 0; i < 6; ++i) a[i] = f[i][j][k];
      const vf r[2] = {wino_dot(Wino5::AT[0], a), wino_dot(Wino5::AT[1], a)};
      wino_store_pair(s, r, b, x, y + j, z + k, o, out);
    }
  }
}

// Tiles per chunk: V and M of a chunk within about 1 MB, at least 8 tiles.
int64_t wino_chunk(const WinoShape& s) {
  return std::max<int64_t>(8, std::min<int64_t>(256, (int64_t{1} << 20) / (s.positions() * (s.CP + s.OP) * 4)));
}

// The input tiles [t0, t0 + m) of a chunk into V: tile t's 64 positions at V + t * CP, planes vs
// apart (the forward and the kernel gradient alike).
inline void wino_input_chunk(const WinoShape& s, const float* xp, int64_t t0, int64_t m, float* V, int64_t vs) {
  for (int64_t t = 0; t < m; ++t) {
    int64_t b, x, y, z;
    tile_origin(s, t0 + t, &b, &x, &y, &z);
    for (int64_t c = 0; c < s.CP; c += VW) {
      if (s.P == 6) {
        wino5_input_tile(s, xp, b, x, y, z, c, V + t * s.CP + c, vs);
      } else {
        wino_input_tile(s, xp, b, x, y, z, c, V + t * s.CP + c, vs);
      }
    }
  }
}

void wino_forward(ffi::ThreadPool* pool, const WinoShape& s, const float* xp, const float* u, float* y) {
  const int64_t n = s.tiles(), nt = wino_chunk(s), chunks = (n + nt - 1) / nt;
  // the 64 planes of V and of M one cache line more than a chunk apart: a tile's transform touches
  // all 64, which at a multiple of 4 KB apart would all fall in one set of the L1 cache
  const int64_t vs = nt * s.CP + 16, ms = nt * s.OP + 16;
  const int workers = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(max_workers(), chunks)));
  std::vector<Floats> vbuf, mbuf;
  for (int w = 0; w < workers; ++w) {
    vbuf.push_back(aligned_floats(s.positions() * vs));
    mbuf.push_back(aligned_floats(s.positions() * ms));
  }
  parallel_for(pool, chunks, 1, workers, [&](int64_t c0, int64_t c1, int worker) {
    float* V = vbuf[worker].get();
    float* M = mbuf[worker].get();
    for (int64_t chunk = c0; chunk < c1; ++chunk) {
      const int64_t t0 = chunk * nt, m = std::min(nt, n - t0);
      wino_input_chunk(s, xp, t0, m, V, vs);
      for (int64_t a = 0; a < s.positions(); ++a) {
        const float* va = V + a * vs;
        const float* ua = u + a * s.CP * s.OP;
        float* ma = M + a * ms;
        project_rows(va, m, s.CP, ua, s.OP, s.OP, ma);
      }
      for (int64_t t = 0; t < m; ++t) {
        int64_t b, x, yy, z;
        tile_origin(s, t0 + t, &b, &x, &yy, &z);
        for (int64_t o = 0; o < s.O; o += VW) {
          if (s.P == 6) {
            wino5_output_tile(s, M + t * s.OP + o, ms, b, x, yy, z, o, y);
          } else {
            wino_output_tile(s, M + t * s.OP + o, ms, b, x, yy, z, o, y);
          }
        }
      }
    }
  });
}

// ---- Winograd F(2x2x2, 3x3x3) kernel gradient ----------------------------------------------
//
// The adjoint of the forward form: with V the transformed input tiles (as in the forward pass)
// and D = A g A^T the output gradient's tiles taken back through the output transform,
//   dU_a = sum_tiles V_a^T D_a   (64 GEMMs, reductions over the tiles),   dw = G^T dU G
// (the last in JAX, conv3d.py). Per axis, A g = (g0, g0 + g1, g0 - g1, -g1). Two schedules, both
// giving the same bits in every run: a small dU as the direct kernel gradient does, the tiles in
// fixed shares, each with its own partial sum, added in share order; a large one with the tiles in
// passes (wino_wgrad_chunk), each pass's transforms shared out by tiles, then its 64 (216)
// products by positions, each position's dU summed by one thread in pass order.
//
//   xp (B, 2TX + 2, 2TY + 2, 2TZ + 2, CP), g (B, Xo, Yo, Zo, O) with Xo in {2TX - 1, 2TX} (and so
//   for y, z; the missing row is zero) -> du (64, CP, OP)

// The 2x2x2 gradient block at (b, x, y, z), VW channels from o, into e (channels >= O and rows
// beyond the gradient's extent read as zero): both kernel-gradient forms' first step.
inline void wino_grad_block(const WinoShape& s, int64_t Xo, int64_t Yo, int64_t Zo, const float* g, int64_t b,
                            int64_t x, int64_t y, int64_t z, int64_t o, vf (&e)[2][2][2]) {
  const int64_t n = std::min<int64_t>(VW, s.O - o);
  _Pragma("GCC unroll 2") for (int i = 0; i < 2; ++i) {
    _Pragma("GCC unroll 2") for (int j = 0; j < 2; ++j) {
      _Pragma("GCC unroll 2") for (int k = 0; k < 2; ++k) {
        e[i][j][k] = vf{};
        if (x + i >= Xo || y + j >= Yo || z + k >= Zo) continue;
        const float* p = g + (((b * Xo + x + i) * Yo + y + j) * Zo + z + k) * s.O + o;
        if (n == VW) {
          e[i][j][k] = *reinterpret_cast<const vfu*>(p);
        } else {
          for (int64_t l = 0; l < n; ++l) e[i][j][k][l] = p[l];
        }
      }
    }
  }
}

// D[a * dstride] for the 64 positions a: the 2x2x2 gradient block at (b, x, y, z), VW channels
// from o (channels >= O and rows beyond the gradient's extent read as zero).
inline void wino_grad_tile(const WinoShape& s, int64_t Xo, int64_t Yo, int64_t Zo, const float* g, int64_t b,
                           int64_t x, int64_t y, int64_t z, int64_t o, float* d, int64_t dstride) {
  vf e[2][2][2];
  wino_grad_block(s, Xo, Yo, Zo, g, b, x, y, z, o, e);
  vf f[4][2][2];  // along x
  _Pragma("GCC unroll 2") for (int j = 0; j < 2; ++j)
    _Pragma("GCC unroll 2") for (int k = 0; k < 2; ++k) {
      const vf a0 = e[0][j][k], a1 = e[1][j][k];
      f[0][j][k] = a0, f[1][j][k] = a0 + a1, f[2][j][k] = a0 - a1, f[3][j][k] = -a1;
    }
  _Pragma("GCC unroll 4") for (int i = 0; i < 4; ++i) {
    vf h[4][2];  // along y
    _Pragma("GCC unroll 2") for (int k = 0; k < 2; ++k) {
      const vf a0 = f[i][0][k], a1 = f[i][1][k];
      h[0][k] = a0, h[1][k] = a0 + a1, h[2][k] = a0 - a1, h[3][k] = -a1;
    }
    _Pragma("GCC unroll 4") for (int j = 0; j < 4; ++j) {  // along z, stored
      const vf a0 = h[j][0], a1 = h[j][1];
      float* q = d + (i * 16 + j * 4) * dstride;
      *reinterpret_cast<vf*>(q) = a0;
      *reinterpret_cast<vf*>(q + dstride) = a0 + a1;
      *reinterpret_cast<vf*>(q + 2 * dstride) = a0 - a1;
      *reinterpret_cast<vf*>(q + 3 * dstride) = -a1;
    }
  }
}

// The F(2, 5) form's: the 2x2x2 gradient block -> D[a * dstride] for the 216 positions (A g per axis).
inline void wino5_grad_tile(const WinoShape& s, int64_t Xo, int64_t Yo, int64_t Zo, const float* g, int64_t b,
                            int64_t x, int64_t y, int64_t z, int64_t o, float* d, int64_t dstride) {
  vf e[2][2][2];
  wino_grad_block(s, Xo, Yo, Zo, g, b, x, y, z, o, e);
  constexpr float A[6][2] = {{1, 0}, {1, 1}, {1, -1}, {1, 2}, {1, -2}, {0, 1}};  // Wino5::AT transposed
  vf f[6][2][2];  // along x
  _Pragma("GCC unroll 2") for (int j = 0; j < 2; ++j)
    _Pragma("GCC unroll 2") for (int k = 0; k < 2; ++k) {
      const vf a[2] = {e[0][j][k], e[1][j][k]};
      _Pragma("GCC unroll 6") for (int i = 0; i < 6; ++i) f[i][j][k] = wino_dot(A[i], a);
    }
  _Pragma("GCC unroll 6") for (int i = 0; i < 6; ++i) {
    vf h[6][2];  // along y
    _Pragma("GCC unroll 2") for (int k = 0; k < 2; ++k) {
      const vf a[2] = {f[i][0][k], f[i][1][k]};
      _Pragma("GCC unroll 6") for (int j = 0; j < 6; ++j) h[j][k] = wino_dot(A[j], a);
    }
    _Pragma("GCC unroll 6") for (int j = 0; j < 6; ++j) {  // along z, stored
      float* q = d + (i * 36 + j * 6) * dstride;
      _Pragma("GCC unroll 6") for (int k = 0; k < 6; ++k) *reinterpret_cast<vf*>(q + k * dstride) = wino_dot(A[k], h[j]);
    }
  }
}

// The gradient tiles [t0, t0 + m) of a chunk into D: tile t's 64 (216) positions at D + t * OP,
// planes ds apart (both kernel-gradient schedules).
inline void wino_grad_chunk(const WinoShape& s, int64_t Xo, int64_t Yo, int64_t Zo, const float* g, int64_t t0,
                            int64_t m, float* D, int64_t ds) {
  for (int64_t t = 0; t < m; ++t) {
    int64_t b, x, y, z;
    tile_origin(s, t0 + t, &b, &x, &y, &z);
    for (int64_t o = 0; o < s.OP; o += VW) {
      if (s.P == 6) {
        wino5_grad_tile(s, Xo, Yo, Zo, g, b, x, y, z, o, D + t * s.OP + o, ds);
      } else {
        wino_grad_tile(s, Xo, Yo, Zo, g, b, x, y, z, o, D + t * s.OP + o, ds);
      }
    }
  }
}

// Tiles per pass of the kernel gradient: the pass's V and D (shared by the workers) within about
// 8 MB, so that each position's dU (CP x OP floats) is read and written once per pass while a
// pass's V_a^T D_a is a long product (at CP = OP = 128 per-worker chunks of 16 tiles, each adding
// into its own 4 MB partial dU, moved ~8 MB of partials per 16 tiles: the 11^3 layers' kernel
// gradients ran at a tenth of the forward's speed; benchmarks/README, "Session 21").
int64_t wino_wgrad_chunk(const WinoShape& s) {
  const int64_t fit = (int64_t{8} << 20) / (s.positions() * (s.CP + s.OP) * 4);
  return std::max<int64_t>(1, std::min<int64_t>(s.tiles(), std::max<int64_t>(16, fit)));
}

// A small dU (at most kWgradPartialBytes): each worker's chunks of the tiles (wino_chunk, within
// its L2 cache) add into the partial dU of their share, the shares are added in share order.
void wino_wgrad_partials(ffi::ThreadPool* pool, const WinoShape& s, int64_t Xo, int64_t Yo, int64_t Zo, const float* xp,
                         const float* g, float* du) {
  const int64_t n = s.tiles(), nt = wino_chunk(s), chunks = (n + nt - 1) / nt;
  const int64_t vs = nt * s.CP + 16, ds = nt * s.OP + 16;  // planes a cache line apart (wino_forward)
  const int64_t usize = s.positions() * s.CP * s.OP;
  const int workers = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(max_workers(), chunks)));
  // fixed shares of whole chunks (several per worker, for balance, as far as their partials stay
  // within ~16 MB), each with its own partial dU
  const int64_t target = std::max<int64_t>(workers, std::min<int64_t>(4 * workers, (int64_t{4} << 20) / usize));
  const int64_t per = (chunks + target - 1) / target, shares = (chunks + per - 1) / per;
  const std::vector<Floats> part = zeroed_partials(shares, usize);
  std::vector<Floats> vbuf, dbuf;
  for (int w = 0; w < workers; ++w) {
    vbuf.push_back(aligned_floats(s.positions() * vs));
    dbuf.push_back(aligned_floats(s.positions() * ds));
  }
  parallel_for(pool, chunks, per, workers, [&](int64_t c0, int64_t c1, int worker) {
    float* acc = part[c0 / per].get();
    float* V = vbuf[worker].get();
    float* D = dbuf[worker].get();
    for (int64_t chunk = c0; chunk < c1; ++chunk) {
      const int64_t t0 = chunk * nt, m = std::min(nt, n - t0);
      wino_input_chunk(s, xp, t0, m, V, vs);
      wino_grad_chunk(s, Xo, Yo, Zo, g, t0, m, D, ds);
      for (int64_t a = 0; a < s.positions(); ++a) {
        const float* va = V + a * vs;
        const float* da = D + a * ds;
        float* ua = acc + a * s.CP * s.OP;
        tn_rows(va, s.CP, s.CP, da, m, ua, s.OP);
      }
    }
  });
  sum_partials(part, s.positions() * s.CP, s.OP, s.OP, du);
}

// A large dU: the tiles in passes (wino_wgrad_chunk), as above.
void wino_wgrad_passes(ffi::ThreadPool* pool, const WinoShape& s, int64_t Xo, int64_t Yo, int64_t Zo, const float* xp,
                       const float* g, float* du) {
  const int64_t n = s.tiles(), P = s.positions(), plane = s.CP * s.OP;
  const int64_t nt = wino_wgrad_chunk(s), passes = (n + nt - 1) / nt;
  const int64_t vs = nt * s.CP + 16, ds = nt * s.OP + 16;  // planes a cache line apart (wino_forward)
  const int workers = max_workers();
  Floats V = aligned_floats(P * vs), D = aligned_floats(P * ds);
  for (int64_t pass = 0; pass < passes; ++pass) {
    const int64_t t0 = pass * nt, m = std::min(nt, n - t0);
    // the pass's tiles through the input and gradient transforms, shared out by tiles
    parallel_for(pool, m, std::max<int64_t>(1, m / (8 * workers)), workers, [&](int64_t i0, int64_t i1, int) {
      wino_input_chunk(s, xp, t0 + i0, i1 - i0, V.get() + i0 * s.CP, vs);
      wino_grad_chunk(s, Xo, Yo, Zo, g, t0 + i0, i1 - i0, D.get() + i0 * s.OP, ds);
    });
    // dU_a += V_a^T D_a, shared out by positions: each position's sum is one thread's, over the
    // passes in order (the same bits in every run, whatever the number of threads)
    parallel_for(pool, P, std::max<int64_t>(1, P / (4 * workers)), workers, [&](int64_t a0, int64_t a1, int) {
      for (int64_t a = a0; a < a1; ++a) {
        float* ua = du + a * plane;
        if (pass == 0) std::memset(ua, 0, plane * 4);
        tn_rows(V.get() + a * vs, s.CP, s.CP, D.get() + a * ds, m, ua, s.OP);
      }
    });
  }
}

// dU bytes up to which the partial sums per share beat the passes (benchmarks/README, "Session 21":
// at 44^3 x 32 channels, dU 0.25 MB (3^3) / 0.9 MB (5^3), the passes ran 1.2-1.5x slower; at 11^3 x
// 128 channels, 4 MB, 1.3-1.4x faster; at 22^3 x 64 channels of 5^3, 3.5 MB, 1.02-1.04x)
constexpr int64_t kWgradPartialBytes = int64_t{1} << 20;

void wino_wgrad(ffi::ThreadPool* pool, const WinoShape& s, int64_t Xo, int64_t Yo, int64_t Zo, const float* xp,
                const float* g, float* du) {
  if (s.tiles() == 0) {  // an empty batch or output (neither schedule divides zero tiles)
    std::memset(du, 0, s.positions() * s.CP * s.OP * 4);
  } else if (s.positions() * s.CP * s.OP * 4 <= kWgradPartialBytes) {
    wino_wgrad_partials(pool, s, Xo, Yo, Zo, xp, g, du);
  } else {
    wino_wgrad_passes(pool, s, Xo, Yo, Zo, xp, g, du);
  }
}

// ---- per-channel statistics ----------------------------------------------------------------
//
// BatchNorm's sums over every axis but the channels of a channel-last (N, C) array (N = all other
// axes): XLA:CPU runs such a reduction with a fused elementwise producer (x * x, g * (x - mean))
// at 3-6 GB/s (benchmarks/batch_norm.py); these read the array once at memory speed.
//   moments: s1[c] = sum_n v,          s2[c] = sum_n (v - s1[c] / N)^2,   v = x[n, c] + shift[c]
//   dots:    s1[c] = sum_n g[n, c],    s2[c] = sum_n g[n, c] * v
// Rows are summed in float over blocks of kStatRows, the block sums in double (per chunk of rows,
// then over the chunks in order: deterministic), so the result is as accurate as a pairwise sum. moments sums v - p and (v - p)^2
// about a pivot p = the first row's v (near the mean for any real feature map), so the centred
// second moment (sum (v - p)^2 - (sum (v - p))^2 / N, in double) has no E[v^2] - E[v]^2
// cancellation when the mean is large against the spread.

constexpr int64_t kStatRows = 64;

template <bool kDots>
void channel_stats(ffi::ThreadPool* pool, const float* x, const float* g, const float* shift, int64_t n,
                   int64_t c, float* out1, float* out2) {
  // moments: v - p = x + adj with adj = shift - p, p = x[0] + shift (see above)
  std::vector<float> adj(shift, shift + c);
  if (!kDots && n > 0)
    for (int64_t k = 0; k < c; ++k) adj[k] = shift[k] - (x[k] + shift[k]);
  const float* sh = adj.data();
  const int workers = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(max_workers(), n / 4096)));
  const int64_t grain = std::max<int64_t>(kStatRows, (n / (8 * workers) + kStatRows - 1) / kStatRows * kStatRows);
  // one partial per chunk of rows, added in chunk order: the same sums in every run
  const int64_t chunks = std::max<int64_t>(1, (n + grain - 1) / grain);
  std::vector<double> part(static_cast<size_t>(chunks) * 2 * c, 0.0);
  parallel_for(pool, n, grain, workers, [&](int64_t r0, int64_t r1, int) {
    double* d1 = part.data() + static_cast<size_t>(r0 / grain) * 2 * c;
    double* d2 = d1 + c;
    std::vector<float> buf(2 * c);
    float* a1 = buf.data();
    float* a2 = a1 + c;
    for (int64_t b0 = r0; b0 < r1; b0 += kStatRows) {
      const int64_t b1 = std::min(r1, b0 + kStatRows);
      std::fill(buf.begin(), buf.end(), 0.f);
      for (int64_t r = b0; r < b1; ++r) {
        const float* xr = x + r * c;
        if constexpr (kDots) {
          const float* gr = g + r * c;
          for (int64_t k = 0; k < c; ++k) {
            a1[k] += gr[k];
            a2[k] += gr[k] * (xr[k] + sh[k]);
          }
        } else {
          for (int64_t k = 0; k < c; ++k) {
            const float v = xr[k] + sh[k];
            a1[k] += v;
            a2[k] += v * v;
          }
        }
      }
      for (int64_t k = 0; k < c; ++k) {
        d1[k] += a1[k];
        d2[k] += a2[k];
      }
    }
  });
  for (int64_t k = 0; k < c; ++k) {
    double s1 = 0.0, s2 = 0.0;
    for (int64_t w = 0; w < chunks; ++w) {
      s1 += part[static_cast<size_t>(w) * 2 * c + k];
      s2 += part[static_cast<size_t>(w) * 2 * c + c + k];
    }
    if constexpr (kDots) {
      out1[k] = static_cast<float>(s1);
      out2[k] = static_cast<float>(s2);
    } else {  // s1, s2: sums of v - p and (v - p)^2; p = shift - adj
      out1[k] = static_cast<float>(s1 + static_cast<double>(n) * (static_cast<double>(shift[k]) - adj[k]));
      out2[k] = static_cast<float>(std::max(0.0, s2 - (n > 0 ? s1 * s1 / n : 0.0)));
    }
  }
}

ffi::Error stats_shape(ffi::Span<const int64_t> xd, ffi::Span<const int64_t> sd, ffi::Span<const int64_t> o1,
                       ffi::Span<const int64_t> o2, int64_t* n, int64_t* c) {
  if (xd.size() == 0 || sd.size() != 1 || o1.size() != 1 || o2.size() != 1)
    return ffi::Error::InvalidArgument("sgf_channel_stats: x must have a channel axis, shift and outputs (C,)");
  *c = xd[xd.size() - 1];
  *n = 1;
  for (size_t i = 0; i + 1 < xd.size(); ++i) *n *= xd[i];
  if (sd[0] != *c || o1[0] != *c || o2[0] != *c)
    return ffi::Error::InvalidArgument("sgf_channel_stats: inconsistent channel counts");
  return ffi::Error::Success();
}

// x (..., C), shift (C,) -> sum (C,), centred sum of squares (C,) of x + shift.
ffi::Error MomentsImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> shift,
                       ffi::ResultBuffer<ffi::F32> s1, ffi::ResultBuffer<ffi::F32> s2) {
  int64_t n, c;
  if (auto err = stats_shape(x.dimensions(), shift.dimensions(), s1->dimensions(), s2->dimensions(), &n, &c);
      err.failure())
    return err;
  channel_stats<false>(&pool, x.typed_data(), nullptr, shift.typed_data(), n, c, s1->typed_data(), s2->typed_data());
  return ffi::Error::Success();
}

// g (..., C), x (..., C), shift (C,) -> sum of g (C,), sum of g * (x + shift) (C,).
ffi::Error DotsImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> g, ffi::Buffer<ffi::F32> x,
                    ffi::Buffer<ffi::F32> shift, ffi::ResultBuffer<ffi::F32> s1, ffi::ResultBuffer<ffi::F32> s2) {
  int64_t n, c;
  if (auto err = stats_shape(x.dimensions(), shift.dimensions(), s1->dimensions(), s2->dimensions(), &n, &c);
      err.failure())
    return err;
  auto gd = g.dimensions();
  auto xd = x.dimensions();
  if (gd.size() != xd.size() || !std::equal(gd.begin(), gd.end(), xd.begin()))
    return ffi::Error::InvalidArgument("sgf_channel_dots: g and x must have the same shape");
  channel_stats<true>(&pool, x.typed_data(), g.typed_data(), shift.typed_data(), n, c, s1->typed_data(),
                      s2->typed_data());
  return ffi::Error::Success();
}

using Dims = ffi::Span<const int64_t>;

// zero: (x_lo, x_hi, y_lo, y_hi) of ConvShape as rows of padding at each end (lo x, hi x, lo y, hi y)
ffi::Error shape_of(Dims xd, Dims wd, Dims yd, int64_t padded_out, std::array<int64_t, 4> zero,
                    ConvShape* s) {
  if (xd.size() != 5 || wd.size() != 5 || yd.size() != 5)
    return ffi::Error::InvalidArgument("sgf_conv3d: input, kernel and output must be 5-D");
  *s = ConvShape{xd[0], xd[1], xd[2], xd[3], xd[4], wd[0], wd[1], wd[2], yd[4], padded_out,
                 yd[1], yd[2], yd[3], zero[0], xd[1] - zero[1], zero[2], xd[2] - zero[3]};
  if (*std::min_element(zero.begin(), zero.end()) < 0 || s->x_lo > s->x_hi || s->y_lo > s->y_hi)
    return ffi::Error::InvalidArgument("sgf_conv3d: padding rows out of range");
  if (wd[3] != s->C || s->OP % VW != 0 || s->O > s->OP || yd[0] != s->B || s->Xo != s->Xp - s->kx + 1 ||
      s->Yo != s->Yp - s->ky + 1 || s->Zo != s->Zp - s->kz + 1)
    return ffi::Error::InvalidArgument("sgf_conv3d: inconsistent shapes");
  return ffi::Error::Success();
}

// xp (B, Xp, Yp, Zp, C), w (kx, ky, kz, C, OP) -> y (B, Xo, Yo, Zo, O): w's output channels are
// padded with zeros to a multiple of the vector width (OP >= O).
// Attributes x_lo, x_hi, y_lo, y_hi: rows of xp at each end of x and y known to be zero (padding).
ffi::Error ConvImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> xp, ffi::Buffer<ffi::F32> w, ffi::ResultBuffer<ffi::F32> y,
                    int64_t x_hi, int64_t x_lo, int64_t y_hi, int64_t y_lo) {
  ConvShape s;
  auto wd = w.dimensions();
  if (auto err = shape_of(xp.dimensions(), wd, y->dimensions(), wd.size() == 5 ? wd[4] : 0, {x_lo, x_hi, y_lo, y_hi}, &s);
      err.failure())
    return err;
  if (SparseRows sx; sparse_rows(s, xp.typed_data(), &sx)) {
    conv_forward_sparse(&pool, s, sx, w.typed_data(), y->typed_data());
    return ffi::Error::Success();
  }
  const Floats wp = pack_panels(&pool, w.typed_data(), 1, s.kx * s.ky * s.kz * s.C, s.OP);
  conv_forward(&pool, s, xp.typed_data(), wp.get(), y->typed_data());
  return ffi::Error::Success();
}

// xp (B, Xp, Yp, Zp, C), g (B, Xo, Yo, Zo, O) -> dw (kx, ky, kz, C, O).
ffi::Error WgradImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> xp, ffi::Buffer<ffi::F32> g, ffi::ResultBuffer<ffi::F32> dw,
                     int64_t x_hi, int64_t x_lo, int64_t y_hi, int64_t y_lo) {
  ConvShape s;
  auto gd = g.dimensions();
  const int64_t o = gd.size() == 5 ? gd[4] : 0;
  if (auto err = shape_of(xp.dimensions(), dw->dimensions(), gd, (o + VW - 1) / VW * VW, {x_lo, x_hi, y_lo, y_hi}, &s);
      err.failure())
    return err;
  if (dw->dimensions()[4] != o) return ffi::Error::InvalidArgument("sgf_conv3d_wgrad: inconsistent shapes");
  // (no rows: conv_wgrad's zeros; the shares below index at least one partial)
  if (SparseRows sx; s.B * s.Xo * s.Yo > 0 && sparse_rows(s, xp.typed_data(), &sx)) {
    conv_wgrad_sparse(&pool, s, sx, g.typed_data(), dw->typed_data());
    return ffi::Error::Success();
  }
  conv_wgrad(&pool, s, xp.typed_data(), g.typed_data(), dw->typed_data());
  return ffi::Error::Success();
}

// xp (B, 2TX + 2, 2TY + 2, 2TZ + 2, CP), u (64, CP, OP) -> y (B, 2TX, 2TY, 2TZ, O): the Winograd form
// of the stride-1 3^3 convolution; CP and OP multiples of the vector width (zero-padded channels).
ffi::Error WinoImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> xp, ffi::Buffer<ffi::F32> u, ffi::ResultBuffer<ffi::F32> y) {
  auto xd = xp.dimensions(), ud = u.dimensions(), yd = y->dimensions();
  if (xd.size() != 5 || ud.size() != 3 || yd.size() != 5)
    return ffi::Error::InvalidArgument("sgf_conv3d_winograd: input and output must be 5-D, the kernel (64, CP, OP)");
  const WinoShape s{xd[0], yd[1] / 2, yd[2] / 2, yd[3] / 2, xd[4], ud[2], yd[4], ud[0] == 216 ? 6 : 4};
  if ((ud[0] != 64 && ud[0] != 216) || ud[1] != s.CP || s.CP % VW || s.OP % VW || s.O > s.OP || yd[0] != s.B ||
      yd[1] % 2 || yd[2] % 2 || yd[3] % 2 || xd[1] != s.Xp() || xd[2] != s.Yp() || xd[3] != s.Zp())
    return ffi::Error::InvalidArgument("sgf_conv3d_winograd: inconsistent shapes");
  const Floats up = pack_panels(&pool, u.typed_data(), s.positions(), s.CP, s.OP);
  wino_forward(&pool, s, xp.typed_data(), up.get(), y->typed_data());
  return ffi::Error::Success();
}

// xp (B, 2TX + 2, 2TY + 2, 2TZ + 2, CP), g (B, Xo, Yo, Zo, O), Xo in {2TX - 1, 2TX} (and so for y,
// z) -> du (64, CP, OP): the Winograd form's kernel gradient before the G^T transform.
ffi::Error WinoWgradImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> xp, ffi::Buffer<ffi::F32> g,
                         ffi::ResultBuffer<ffi::F32> du) {
  auto xd = xp.dimensions(), gd = g.dimensions(), ud = du->dimensions();
  if (xd.size() != 5 || gd.size() != 5 || ud.size() != 3)
    return ffi::Error::InvalidArgument("sgf_conv3d_winograd_wgrad: input and gradient must be 5-D, dU (64, CP, OP)");
  const int64_t P = ud[0] == 216 ? 6 : 4;
  const WinoShape s{xd[0], (xd[1] - P + 2) / 2, (xd[2] - P + 2) / 2, (xd[3] - P + 2) / 2, xd[4], ud[2], gd[4], P};
  bool ok = (ud[0] == 64 || ud[0] == 216) && ud[1] == s.CP && s.CP % VW == 0 && s.OP % VW == 0 && s.O <= s.OP &&
            gd[0] == s.B;
  const int64_t t[3] = {s.TX, s.TY, s.TZ};
  for (int i = 0; i < 3; ++i)
    ok = ok && xd[i + 1] == 2 * t[i] + P - 2 && (gd[i + 1] == 2 * t[i] || gd[i + 1] == 2 * t[i] - 1);
  if (!ok) return ffi::Error::InvalidArgument("sgf_conv3d_winograd_wgrad: inconsistent shapes");
  wino_wgrad(&pool, s, gd[1], gd[2], gd[3], xp.typed_data(), g.typed_data(), du->typed_data());
  return ffi::Error::Success();
}

// ---- Chebyshev graph convolution (the GraFormers' ChebConv, graph_ops.py) -------------------
//
// A graph's propagation matrix A in CSR form, rows = receivers: rowptr (N + 1), col (E), val (E);
// L = I - A. Two kernels over features v (M, N, F) (M = the flattened leading axes):
//
//   basis : out (M, N, (K + 1) F), slot k = T_k(L) v   (T0 = I, T1 = L, T_k = 2 L T_{k-1} - T_{k-2})
//   sum   : y (M, N, (K + 1) F) -> out (M, N, F) = sum_k T_k(L) y_k   (Clenshaw's recurrence)
//
// each the other's transpose: the gradient of `basis` over A is `sum` over A^T, and vice versa
// (the caller passes A^T's CSR). K propagations either way, each one pass over the rows:
//   dst[i] = alpha * (s[i] - sum_e val[e] * s[col[e]]) + beta * p[i] + q[i]
// whose neighbour rows s[col[e]] are F contiguous floats each (read from cache: one item's features
// at F = 128 and N = 3342 are 1.7 MB).
// Work is shared out by batch item (each runs its K steps alone: no synchronisation) when the
// items divide evenly among the workers, else step by step over node rows.

struct Csr {
  const int32_t* ptr;
  const int32_t* col;
  const float* val;
  int64_t n;
};

// One feature block [f0, f0 + NV * VW) of rows [i0, i1) (lap_rows); s, p, q, dst row strides in floats.
template <int NV>
inline void lap_block(const Csr& a, const float* s, int64_t ss, const float* p, int64_t ps, float beta,
                      const float* q, int64_t qs, float alpha, float* dst, int64_t ds, int64_t f0, int64_t i0,
                      int64_t i1) {
  for (int64_t i = i0; i < i1; ++i) {
    vf acc[NV];
    _Pragma("GCC unroll 8") for (int v = 0; v < NV; ++v) acc[v] = vf{};
    for (int32_t e = a.ptr[i]; e < a.ptr[i + 1]; ++e) {
      const float w = a.val[e];
      const float* src = s + a.col[e] * ss + f0;
      _Pragma("GCC unroll 8") for (int v = 0; v < NV; ++v) acc[v] += w * *reinterpret_cast<const vfu*>(src + v * VW);
    }
    _Pragma("GCC unroll 8") for (int v = 0; v < NV; ++v) {
      const int64_t f = f0 + v * VW;
      vf r = alpha * (*reinterpret_cast<const vfu*>(s + i * ss + f) - acc[v]);
      if (p) r += beta * *reinterpret_cast<const vfu*>(p + i * ps + f);
      if (q) r += *reinterpret_cast<const vfu*>(q + (i - i0) * qs + f);
      *reinterpret_cast<vfu*>(dst + (i - i0) * ds + f) = r;
    }
  }
}

// dst[i - i0] = alpha * (s[i] - (A s)[i]) + beta * p[i] + q[i - i0] for rows i in [i0, i1),
// features [0, F): s and p are indexed by node, q and dst from row i0 (a block of rows). p, q may
// be null. p may alias dst (read at the same row before it is written), s may not.
void lap_rows(const Csr& a, const float* s, int64_t ss, const float* p, int64_t ps, float beta, const float* q,
              int64_t qs, float alpha, float* dst, int64_t ds, int64_t F, int64_t i0, int64_t i1) {
  int64_t f = 0;
  for (; f + 8 * VW <= F; f += 8 * VW) lap_block<8>(a, s, ss, p, ps, beta, q, qs, alpha, dst, ds, f, i0, i1);
  for (; f + 4 * VW <= F; f += 4 * VW) lap_block<4>(a, s, ss, p, ps, beta, q, qs, alpha, dst, ds, f, i0, i1);
  for (; f + VW <= F; f += VW) lap_block<1>(a, s, ss, p, ps, beta, q, qs, alpha, dst, ds, f, i0, i1);
  if (f == F) return;
  for (int64_t i = i0; i < i1; ++i) {  // the last F % VW features
    for (int64_t c = f; c < F; ++c) {
      float acc = 0.f;
      for (int32_t e = a.ptr[i]; e < a.ptr[i + 1]; ++e) acc += a.val[e] * s[a.col[e] * ss + c];
      float r = alpha * (s[i * ss + c] - acc);
      if (p) r += beta * p[i * ps + c];
      if (q) r += q[(i - i0) * qs + c];
      dst[(i - i0) * ds + c] = r;
    }
  }
}

// How run_steps shares out M items of N rows: by whole items (each thread runs all the steps of
// its items: no synchronisation) when they divide evenly among the workers, else step by step in
// chunks of `grain` node rows.
struct StepPlan {
  int workers;
  bool by_item;
  int64_t grain;
  int64_t slots;  // the distinct `slot` values run_steps passes
};

StepPlan plan_steps(int64_t M, int64_t N, int64_t steps, int64_t work_per_row) {
  const int64_t total = M * N * steps * work_per_row;
  const int workers = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(max_workers(), total / 200000)));
  if (workers == 1 || M % workers == 0 || M >= 4 * workers) return {workers, true, N, std::max<int64_t>(M, 1)};
  const int64_t grain = std::max<int64_t>(16, N / (8 * workers));
  return {workers, false, grain, (N + grain - 1) / grain};
}

// Runs step(k, m, i0, i1, whole, slot) for k = 0 .. steps - 1 (in order: step k reads what step
// k - 1 wrote for the same item m, at any row) for every item m of M, rows [0, N). whole: this
// thread runs all the steps of item m, one after the other (so they may share thread-local
// buffers). slot < plan.slots names the share of the work, the same in every run whichever
// thread takes it (item m, or the chunk of rows): partial sums kept per slot and added up in slot
// order are deterministic. Calls with one slot never run at the same time.
template <typename Step>
void run_steps(ffi::ThreadPool* pool, const StepPlan& plan, int64_t M, int64_t N, int64_t steps, Step step) {
  if (plan.by_item) {
    parallel_for(pool, M, 1, plan.workers, [&](int64_t m0, int64_t m1, int) {
      for (int64_t m = m0; m < m1; ++m)
        for (int64_t k = 0; k < steps; ++k) step(k, m, 0, N, true, m);
    });
    return;
  }
  for (int64_t m = 0; m < M; ++m)
    for (int64_t k = 0; k < steps; ++k)
      parallel_for(pool, N, plan.grain, plan.workers,
                   [&](int64_t i0, int64_t i1, int) { step(k, m, i0, i1, false, i0 / plan.grain); });
}

template <typename Step>
void run_steps(ffi::ThreadPool* pool, int64_t M, int64_t N, int64_t steps, int64_t work_per_row, Step step) {
  run_steps(pool, plan_steps(M, N, steps, work_per_row), M, N, steps, step);
}

// v (M, N, F) -> out (M, N, (K + 1) F) = [T_0(L) v, ..., T_K(L) v] along the last axis.
void cheb_basis(ffi::ThreadPool* pool, const Csr& a, const float* v, float* out, int64_t M, int64_t F,
                int64_t K) {
  const int64_t N = a.n, W = (K + 1) * F;
  const int64_t nnz = 1 + a.ptr[N] / std::max<int64_t>(N, 1);  // per row, for the work estimate
  run_steps(pool, M, N, K + 1, F * nnz, [&](int64_t k, int64_t m, int64_t i0, int64_t i1, bool, int64_t) {
    const float* vm = v + m * N * F;
    float* om = out + m * N * W;
    if (k == 0) {
      for (int64_t i = i0; i < i1; ++i) std::memcpy(om + i * W, vm + i * F, F * sizeof(float));
    } else if (k == 1) {
      lap_rows(a, vm, F, nullptr, 0, 0.f, nullptr, 0, 1.f, om + i0 * W + F, W, F, i0, i1);
    } else {  // T_k = 2 L T_{k-1} - T_{k-2}
      lap_rows(a, om + (k - 1) * F, W, om + (k - 2) * F, W, -1.f, nullptr, 0, 2.f, om + i0 * W + k * F, W, F, i0,
               i1);
    }
  });
}

// y (M, N, (K + 1) F) -> out (M, N, F) = sum_k T_k(L) y_k by Clenshaw's recurrence:
//   b_K = y_K;  b_k = y_k + 2 L b_{k+1} - b_{k+2} (k = K-1 .. 1);  out = y_0 + L b_1 - b_2.
// scratch: (min(K - 1, 2), M, N, F) (b_k for k < K: buffer (K - 1 - k) % 2, written over b_{k+2}).
void cheb_sum(ffi::ThreadPool* pool, const Csr& a, const float* y, float* out, float* scratch, int64_t M,
              int64_t F, int64_t K) {
  const int64_t N = a.n, W = (K + 1) * F, MNF = M * N * F;
  if (K == 0) {
    std::memcpy(out, y, MNF * sizeof(float));
    return;
  }
  // b_j of item m: pointer and row stride
  auto b = [&](int64_t j, int64_t m) -> std::pair<float*, int64_t> {
    if (j == K) return {const_cast<float*>(y) + m * N * W + K * F, W};
    return {scratch + ((K - 1 - j) % 2) * MNF + m * N * F, F};
  };
  const int64_t nnz = 1 + a.ptr[N] / std::max<int64_t>(N, 1);
  run_steps(pool, M, N, K, F * nnz, [&](int64_t step, int64_t m, int64_t i0, int64_t i1, bool, int64_t) {
    const int64_t k = K - 1 - step;  // b_k from b_{k+1} (and b_{k+2}); k = 0 writes out
    const float* yk = y + m * N * W + k * F;
    auto [s, ss] = b(k + 1, m);
    const float* p = nullptr;
    int64_t ps = 0;
    if (k + 2 <= K) std::tie(p, ps) = b(k + 2, m);
    if (k == 0) {
      lap_rows(a, s, ss, p, ps, -1.f, yk + i0 * W, W, 1.f, out + (m * N + i0) * F, F, F, i0, i1);
    } else {
      auto [d, ds] = b(k, m);
      lap_rows(a, s, ss, p, ps, -1.f, yk + i0 * W, W, 2.f, d + i0 * ds, ds, F, i0, i1);
    }
  });
}

// ---- the whole ChebConv layer: out = sum_k T_k(L) v W_k + bias, with the projections inside ---
//
// v (M, N, F), w (K + 1, F, OP) (W_k with output channels padded to OP, a multiple of VW; packed,
// pack_panels: one plane of (K + 1) F rows when the basis comes first, else K + 1 planes of F rows),
// bias (O,) -> out (M, N, O). The projections run through the convolution's register-blocked
// micro-kernel (a 1^3 convolution over a block of rows) on blocks of kLayerRows rows held in
// cache, so neither the (M, N, (K + 1) F) basis nor the projected features are ever written out:
//   basis first (F <= O):   T_1 .. T_{K-1} of v first (K - 1 passes, basis_blocks), then per row
//                           block [v | T_1 | .. | T_K] (T_K computed there) @ [W_0; ..; W_K]
//   project first (F > O):  Clenshaw on O features, y_k = v W_k computed per row block:
//                           b_K = y_K, b_k = y_k + 2 L b_{k+1} - b_{k+2}, out = y_0 + L b_1 - b_2
//                           (b_j in buffer (K - j) % 2, written over b_{j+2}).
// The intermediate terms of one item live in this thread's buffer when the thread runs the whole
// item (it stays in cache), else in the caller's scratch. Both orders compute the same function
// (K = 0 always projects first); the caller picks the one whose propagations run on fewer
// features. The input gradient is this layer again over A^T with the transposed W_k, bias 0.
constexpr int64_t kLayerRows = 6 * block_rows<kMaxGroup>();

void add_bias(float* out, int64_t n, int64_t O, const float* bias) {
  if (!bias) return;
  for (int64_t i = 0; i < n; ++i)
    for (int64_t o = 0; o < O; ++o) out[i * O + o] += bias[o];
}

// This thread's buffers (kept between calls), one per Which: a block of rows (kBlockBuf), and
// one item's intermediate terms (kItemBuf).
enum { kBlockBuf, kItemBuf };

template <int Which>
float* thread_buffer(int64_t floats) {
  static thread_local std::vector<float> buf;
  if (static_cast<int64_t>(buf.size()) < floats) buf.resize(floats);
  return buf.data();
}

inline float* block_buffer(int64_t floats) { return thread_buffer<kBlockBuf>(floats); }
inline float* item_buffer(int64_t floats) { return thread_buffer<kItemBuf>(floats); }

// For every item m of v (M, N, F) and every block of at most `rows` node rows [r0, r0 + n):
// on_block(m, r0, n, basis, slot) (slot: run_steps') with basis the block's rows of
// [v | T_1 v | .. | T_K v] (n x (K + 1) F) in place, in up to three pieces: v's rows; T_1 ..
// T_{K-1}, computed first over all rows, in this thread's item buffer when it runs the whole item,
// else in scratch (M, N, (K - 1) F); T_K, computed for the block in this thread's block buffer.
// Read where they lie (the GEMM reads each piece at its own stride): copying them into one block
// made the layer's forward 2-5% slower (benchmarks/kernel_ab.py, session 35).
StepPlan plan_basis_blocks(const Csr& a, int64_t M, int64_t F, int64_t K, int64_t block_work_per_row) {
  const int64_t N = a.n, nnz = 1 + a.ptr[N] / std::max<int64_t>(N, 1);
  return plan_steps(M, N, std::max<int64_t>(K, 1), F * nnz + block_work_per_row);
}

template <typename OnBlock>
void basis_blocks(ffi::ThreadPool* pool, const StepPlan& plan, const Csr& a, const float* v, float* scratch,
                  int64_t M, int64_t F, int64_t K, int64_t rows, OnBlock on_block) {
  const int64_t N = a.n;
  const int64_t SW = std::max<int64_t>(K - 1, 0) * F;  // scratch row
  run_steps(pool, plan, M, N, std::max<int64_t>(K, 1),
            [&](int64_t step, int64_t m, int64_t i0, int64_t i1, bool whole, int64_t slot) {
    float* tm = whole ? item_buffer(N * SW) : scratch + m * N * SW;
    auto t = [&](int64_t j) -> std::pair<const float*, int64_t> {  // T_j: pointer, row stride
      if (j == 0) return {v + m * N * F, F};
      return {tm + (j - 1) * F, SW};
    };
    const int64_t j = step + 1;  // T_j; j >= K: the row blocks
    if (j < K) {
      auto [s, ss] = t(j - 1);
      const float* p = nullptr;
      int64_t ps = 0;
      if (j >= 2) std::tie(p, ps) = t(j - 2);
      lap_rows(a, s, ss, p, ps, -1.f, nullptr, 0, j == 1 ? 1.f : 2.f, tm + i0 * SW + (j - 1) * F, SW, F, i0, i1);
      return;
    }
    float* block = K ? block_buffer(rows * F) : nullptr;  // T_K of the block's rows
    for (int64_t r0 = i0; r0 < i1; r0 += rows) {
      const int64_t r1 = std::min(i1, r0 + rows), n = r1 - r0;
      RowPieces basis = contiguous_rows(v + (m * N + r0) * F, F);
      if (K == 0) {  // the basis is v itself
        on_block(m, r0, n, basis, slot);
        continue;
      }
      if (K >= 2) basis.add(tm + r0 * SW, SW, SW);  // T_1 .. T_{K-1}
      auto [s, ss] = t(K - 1);
      const float* p = nullptr;
      int64_t ps = 0;
      if (K >= 2) std::tie(p, ps) = t(K - 2);
      lap_rows(a, s, ss, p, ps, -1.f, nullptr, 0, K == 1 ? 1.f : 2.f, block, F, F, r0, r1);
      on_block(m, r0, n, basis.add(block, F, F), slot);
    }
  });
}

void cheb_layer(ffi::ThreadPool* pool, const Csr& a, const float* v, const float* w, const float* bias,
                float* out, float* scratch, int64_t M, int64_t F, int64_t O, int64_t OP, int64_t K,
                bool project_first) {
  const int64_t N = a.n, nnz = 1 + a.ptr[N] / std::max<int64_t>(N, 1);
  if (!project_first && K >= 1) {
    const int64_t W = (K + 1) * F;
    basis_blocks(pool, plan_basis_blocks(a, M, F, K, W * OP / 8), a, v, scratch, M, F, K, kLayerRows,
                 [&](int64_t m, int64_t r0, int64_t n, const RowPieces& basis, int64_t) {
      float* o = out + (m * N + r0) * O;
      project_rows(basis, n, w, O, OP, o);
      add_bias(o, n, O, bias);
    });
    return;
  }
  const int64_t MNO = M * N * O;
  run_steps(pool, M, N, K + 1, F * OP / 8 + O * nnz, [&](int64_t step, int64_t m, int64_t i0, int64_t i1, bool whole, int64_t) {
    // b_j of item m (rows of O): this thread's buffers when it runs the whole item, else scratch
    float* bm = whole ? item_buffer(std::min<int64_t>(K, 2) * N * O) : nullptr;
    auto b = [&](int64_t j, int64_t m) {
      return whole ? bm + ((K - j) % 2) * N * O : scratch + ((K - j) % 2) * MNO + m * N * O;
    };
    const int64_t k = K - step;  // b_k (k == 0: out)
    float* block = block_buffer(kLayerRows * O);
    for (int64_t r0 = i0; r0 < i1; r0 += kLayerRows) {
      const int64_t r1 = std::min(i1, r0 + kLayerRows), n = r1 - r0;
      const float* vr = v + (m * N + r0) * F;
      float* dst = k == 0 ? out + (m * N + r0) * O : b(k, m) + r0 * O;
      if (k == K) {  // b_K = y_K (or out = y_0 + bias when K == 0)
        project_rows(vr, n, F, w + k * F * OP, O, OP, dst);
      } else {
        project_rows(vr, n, F, w + k * F * OP, O, OP, block);  // y_k rows
        const float* p = k + 2 <= K ? b(k + 2, m) : nullptr;
        lap_rows(a, b(k + 1, m), O, p, O, -1.f, block, O, k == 0 ? 1.f : 2.f, dst, O, O, r0, r1);
      }
      if (k == 0) add_bias(dst, n, O, bias);
    }
  });
}

// ---- the layer's kernel gradient: dw = sum over rows of basis(u)^T g -------------------------
//
// u (M, N, F), g (M, N, O) -> dw ((K + 1) F, O) = sum_{m, i} basis(u)[m, i, :]^T g[m, i, :], the
// basis built block by block in cache as in the forward (not written out). With u = the layer's
// input and A, dw is the gradient of its kernel (K + 1, F, O); with u = the output gradient and
// A^T (and g = the input), the transposed one. Each share of the work (an item, or a chunk of
// rows: run_steps' slots) sums into its own (C, OP) accumulator (RT taps x NV vectors in
// registers over a block's rows); they are added up in a fixed order at the end (deterministic).
constexpr int64_t kWgradBlockRows = 64;

void cheb_wgrad(ffi::ThreadPool* pool, const Csr& a, const float* u, const float* g, float* dw, float* scratch,
                int64_t M, int64_t F, int64_t O, int64_t K) {
  const int64_t C = (K + 1) * F, OP = (O + VW - 1) / VW * VW;
  const StepPlan plan = plan_basis_blocks(a, M, F, K, C * OP / 8);
  std::vector<float> acc(static_cast<size_t>(plan.slots * C * OP), 0.f);  // one partial sum per slot
  // the basis block's rows an odd number of cache lines apart: at a multiple of 8 lines (C = 384)
  // the 64 rows' lines all fell into 8 of the L1 cache's 64 sets
  const int64_t bs = ((C + 15) / 16 + ((C + 15) / 16 + 1) % 2) * 16;
  basis_blocks(pool, plan, a, u, scratch, M, F, K, kWgradBlockRows,
               [&](int64_t m, int64_t r0, int64_t n, const RowPieces& basis, int64_t slot) {
    static thread_local std::vector<float> gp;  // the block's g rows, padded to OP, in panels
    static thread_local std::vector<float> block;  // the basis rows, together (tn_rows reads them so)
    gp.resize(static_cast<size_t>(n * OP));
    pack_plane(g + (m * a.n + r0) * O, n, O, O, OP, gp.data());
    if (basis.n == 1) {  // K = 0: the basis is v's rows, read in place
      tn_rows(basis.p[0], basis.stride[0], C, gp.data(), n, acc.data() + slot * C * OP, OP, true);
      return;
    }
    block.resize(static_cast<size_t>(n * bs));
    for (int64_t i = 0; i < n; ++i) {
      float* row = block.data() + i * bs;
      for (int k = 0; k < basis.n; ++k) {
        std::memcpy(row, basis.p[k] + i * basis.stride[k], basis.len[k] * sizeof(float));
        row += basis.len[k];
      }
    }
    tn_rows(block.data(), bs, C, gp.data(), n, acc.data() + slot * C * OP, OP, true);
  });
  for (int64_t c = 0; c < C; ++c) std::memcpy(dw + c * O, acc.data() + c * OP, O * sizeof(float));
  for (int64_t w = 1; w < plan.slots; ++w)  // in slot order: the same sum in every run
    for (int64_t c = 0; c < C; ++c) {
      const float* part = acc.data() + (w * C + c) * OP;
      for (int64_t o = 0; o < O; ++o) dw[c * O + o] += part[o];
    }
}

// ---- fused self-attention (the GraFormers' MultiHeadAttention core) -------------------------
//
// Per item m of M (= batch x heads), with q, k, v (N, c) the item's rows:
//   forward : S = (q k^T) * scale, P = softmax over each row of S, Pd = P . D (dropout: D = keep /
//             (1 - rate), keep from the mask below), o = Pd v; stats (N, 2) = each row's max of S
//             and sum of exp(S - max)
//   backward: P recomputed from S and the stats, dPd = do v^T, dS = P . (dPd . D - rowsum(do . o))
//             * scale, dq = dS k, dk = dS^T q, dv = Pd^T do
// Query rows go in blocks of R whose S, P and dPd (R x NP floats, NP = N rounded up to the vector
// width) stay in this thread's cache: the (M, N, N) scores and probabilities are never written
// (XLA's form writes several arrays of that size, forward and backward). The products are the
// convolution's register blocks: project_rows (a block of rows times a plane in panels) for S, o,
// dPd and dq, tn_rows (a transposed product accumulated over a block's rows) for dk and dv, with
// each item's k^T, v (and in the backward v^T, k) packed in panels once. The score columns past N
// are padding: their panels are zero, and -inf before the softmax, so they carry 0 everywhere.
// The dropout mask is graformer.mask_bits' counter hash of the element's index (m N + i) N + j
// under the two words, so the kernel drops exactly the elements XLA's form drops for one key.

typedef int32_t vi __attribute__((vector_size(VW * 4)));
typedef uint32_t vu __attribute__((vector_size(VW * 4)));

// exp(x), lane by lane: Cephes' expf (x = n ln2 + r, |r| <= ln2 / 2, exp(r) by its degree-7
// polynomial, 2^n from the exponent bits; relative error ~1e-7); 0 below -87.3 (where 2^n would
// leave the normal range), +inf-free above 88.4 (clamped), NaN stays NaN.
inline vf vexp(vf x) {
  const vi under = x < -87.33654f;
  x = x > 88.37626f ? vf{} + 88.37626f : x;
  x = x < -87.33654f ? vf{} - 87.33654f : x;
  const vf magic = vf{} + 12582912.f;  // 1.5 * 2^23: adding it rounds to the nearest integer
  const vf n = (x * 1.44269504088896341f + magic) - magic;
  vf r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  vf p = r * 1.9875691500e-4f + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * (r * r) + r + 1.f;
  const vi e = (__builtin_convertvector(n, vi) + 127) << 23;
  const vf res = p * (vf)e;
  return under ? vf{} : res;
}

inline vu vfmix32(vu x) {  // graformer._fmix32
  x ^= x >> 16;
  x *= 0x85EBCA6Bu;
  x ^= x >> 13;
  x *= 0xC2B2AE35u;
  return x ^ (x >> 16);
}

struct AttnShape {
  int64_t M, N, c;  // items, nodes (queries = keys), channels per head
  int64_t NP, cP;   // N and c rounded up to the vector width
  int64_t R;        // query rows per block
  float scale;      // on q k^T
  uint32_t threshold;  // dropout: keep where the 16-bit hash >= threshold (0: no dropout)
  float keep_scale;    // 1 / (1 - rate), on the kept probabilities
  uint32_t w0, w1;     // the mask's words
};

AttnShape attn_shape(int64_t M, int64_t N, int64_t c, float scale, int64_t threshold, float keep_scale,
                     const uint32_t* words) {
  constexpr int64_t kRows = GemmBlocks<kMaxGroup>::kMost;  // project_rows' register block
  const int64_t NP = (N + VW - 1) / VW * VW;
  const int64_t R = std::max<int64_t>(kRows, std::min<int64_t>(8 * kRows, 16384 / NP / kRows * kRows));
  return {M, N, c, NP, (c + VW - 1) / VW * VW, R, scale, static_cast<uint32_t>(threshold), keep_scale,
          words[0], words[1]};
}

// The panels (pack_plane's layout) of a plane of `rows` rows x OP channels whose element (t, o) is
// at(t, o) (at returns 0 for the padding).
template <typename At>
void pack_plane_of(int64_t rows, int64_t OP, float* dst, At at) {
  vector_groups(OP / VW, [&](auto nv, int64_t v0) {
    constexpr int64_t PW = nv() * VW;
    const int64_t o0 = v0 * VW;
    float* d = dst + rows * o0;
    for (int64_t t = 0; t < rows; ++t)
      for (int64_t l = 0; l < PW; ++l) d[t * PW + l] = at(t, o0 + l);
  });
}

// a (N, c) rows -> panels of a^T (c rows x NP) / of a (NP rows x cP), zero-padded
void pack_transposed(const AttnShape& s, const float* a, float* dst) {
  pack_plane_of(s.c, s.NP, dst, [&](int64_t t, int64_t o) { return o < s.N ? a[o * s.c + t] : 0.f; });
}
void pack_rows(const AttnShape& s, const float* a, int64_t rows, int64_t valid, float* dst) {
  pack_plane_of(rows, s.cP, dst, [&](int64_t t, int64_t o) { return t < valid && o < s.c ? a[t * s.c + o] : 0.f; });
}

// Whether the elements of mask indices idx (one per lane) are kept: their 16-bit hash >= threshold.
inline vi kept(const AttnShape& s, vu idx) {
  const vu bits = vfmix32(vfmix32(idx * 0x9E3779B9u + s.w0) ^ s.w1) >> 16;
  return bits >= s.threshold;
}

// The mask indices of query row i's first VW elements, (m N + i) N + lane (< 2^32: attn_of checks
// M N^2 when dropping).
inline vu row_index(const AttnShape& s, int64_t m, int64_t i) {
  vu idx;
  for (int l = 0; l < VW; ++l) idx[l] = static_cast<uint32_t>((m * s.N + i) * s.N + l);
  return idx;
}

inline float hsum(vf v) {
  float t = 0.f;
  for (int l = 0; l < VW; ++l) t += v[l];
  return t;
}

// One row of q k^T (NP floats, the first N valid) -> S = q k^T * scale with the padding -inf;
// returns S's max.
inline float scale_row(const AttnShape& s, float* row) {
  for (int64_t j = s.N; j < s.NP; ++j) row[j] = -__builtin_inff();
  vf m = vf{} - __builtin_inff();
  for (int64_t j = 0; j < s.NP; j += VW) {
    const vf x = *reinterpret_cast<vf*>(row + j) * s.scale;
    *reinterpret_cast<vf*>(row + j) = x;
    m = x > m ? x : m;
  }
  float mx = m[0];
  for (int l = 1; l < VW; ++l) mx = std::max(mx, m[l]);
  return mx;
}

// Forward, one row of query i: q k^T -> the dropped probabilities Pd in place; st = (max, sum of
// exp(S - max)).
inline void softmax_row(const AttnShape& s, int64_t m, int64_t i, float* row, float* st) {
  const float mx = scale_row(s, row);
  vf acc{};
  for (int64_t j = 0; j < s.NP; j += VW) {
    const vf e = vexp(*reinterpret_cast<vf*>(row + j) - mx);
    *reinterpret_cast<vf*>(row + j) = e;
    acc += e;
  }
  const float sum = hsum(acc), inv = 1.f / sum;
  st[0] = mx;
  st[1] = sum;
  if (!s.threshold) {
    for (int64_t j = 0; j < s.NP; j += VW) *reinterpret_cast<vf*>(row + j) *= inv;
    return;
  }
  const float kinv = inv * s.keep_scale;
  vu idx = row_index(s, m, i);
  for (int64_t j = 0; j < s.NP; j += VW, idx += VW) {
    vf* x = reinterpret_cast<vf*>(row + j);
    *x = kept(s, idx) ? *x * kinv : vf{};
  }
}

// Backward, one row of query i: q k^T -> P (in place) from the forward's st, and Pd into pd
// (when dropping).
inline void probs_row(const AttnShape& s, int64_t m, int64_t i, float* row, const float* st, float* pd) {
  scale_row(s, row);
  const float mx = st[0], inv = 1.f / st[1];
  vu idx = row_index(s, m, i);
  for (int64_t j = 0; j < s.NP; j += VW, idx += VW) {
    const vf p = vexp(*reinterpret_cast<vf*>(row + j) - mx) * inv;
    *reinterpret_cast<vf*>(row + j) = p;
    if (s.threshold) *reinterpret_cast<vf*>(pd + j) = kept(s, idx) ? p * s.keep_scale : vf{};
  }
}

// q, k, v (M, N, c) -> o (M, N, c), stats (M, N, 2)
void attn_forward(ffi::ThreadPool* pool, const AttnShape& s, const float* q, const float* k, const float* v,
                  float* o, float* stats) {
  const int64_t N = s.N, c = s.c, NP = s.NP, kt_size = c * NP, v_size = NP * s.cP;
  Floats kt = aligned_floats(s.M * kt_size), vp = aligned_floats(s.M * v_size);
  parallel_for(pool, s.M, 1, max_workers(), [&](int64_t m0, int64_t m1, int) {
    for (int64_t m = m0; m < m1; ++m) {
      pack_transposed(s, k + m * N * c, kt.get() + m * kt_size);
      pack_rows(s, v + m * N * c, NP, N, vp.get() + m * v_size);
    }
  });
  const int64_t nb = (N + s.R - 1) / s.R;
  parallel_for(pool, s.M * nb, 1, max_workers(), [&](int64_t u0, int64_t u1, int) {
    Floats S = aligned_floats(s.R * NP);
    for (int64_t u = u0; u < u1; ++u) {
      const int64_t m = u / nb, i0 = (u % nb) * s.R, n = std::min(s.R, N - i0);
      project_rows(q + (m * N + i0) * c, n, c, kt.get() + m * kt_size, NP, NP, S.get());
      for (int64_t r = 0; r < n; ++r) softmax_row(s, m, i0 + r, S.get() + r * NP, stats + (m * N + i0 + r) * 2);
      project_rows(S.get(), n, NP, vp.get() + m * v_size, c, s.cP, o + (m * N + i0) * c);
    }
  });
}

// The gradients dq, dk, dv (M, N, c) of <g, o> from q, k, v, o, g = do (M, N, c), stats (M, N, 2)
void attn_backward(ffi::ThreadPool* pool, const AttnShape& s, const float* q, const float* k, const float* v,
                   const float* o, const float* g, const float* stats, float* dq, float* dk, float* dv) {
  const int64_t N = s.N, c = s.c, NP = s.NP, cP = s.cP, R = s.R;
  parallel_for(pool, s.M, 1, max_workers(), [&](int64_t m0, int64_t m1, int) {
    Floats kt = aligned_floats(c * NP), vt = aligned_floats(c * NP), kp = aligned_floats(NP * cP);
    Floats P = aligned_floats(R * NP), E = aligned_floats(R * NP), blk = aligned_floats(R * cP);
    Floats Pd = aligned_floats(s.threshold ? R * NP : VW);
    Floats dka = aligned_floats(N * cP), dva = aligned_floats(N * cP);
    const float* pd = s.threshold ? Pd.get() : P.get();  // the dropped probabilities
    for (int64_t m = m0; m < m1; ++m) {
      const int64_t off = m * N * c;
      pack_transposed(s, k + off, kt.get());
      pack_transposed(s, v + off, vt.get());
      pack_rows(s, k + off, NP, N, kp.get());
      std::memset(dka.get(), 0, N * cP * sizeof(float));
      std::memset(dva.get(), 0, N * cP * sizeof(float));
      for (int64_t i0 = 0; i0 < N; i0 += R) {
        const int64_t n = std::min(R, N - i0);
        const float* qb = q + off + i0 * c;
        const float* gb = g + off + i0 * c;
        project_rows(qb, n, c, kt.get(), NP, NP, P.get());  // q k^T
        for (int64_t r = 0; r < n; ++r)
          probs_row(s, m, i0 + r, P.get() + r * NP, stats + (m * N + i0 + r) * 2, s.threshold ? Pd.get() + r * NP : nullptr);
        pack_rows(s, gb, n, n, blk.get());
        tn_rows(pd, NP, N, blk.get(), n, dva.get(), cP, true);  // dv += Pd^T do
        project_rows(gb, n, c, vt.get(), NP, NP, E.get());  // dPd = do v^T
        for (int64_t r = 0; r < n; ++r) {
          float di = 0.f;  // rowsum(do . o) = sum_j P_j dP_j
          for (int64_t x = 0; x < c; ++x) di += gb[r * c + x] * o[off + (i0 + r) * c + x];
          float* e = E.get() + r * NP;
          const float* p = P.get() + r * NP;
          const float* d = pd + r * NP;
          for (int64_t j = 0; j < NP; j += VW) {  // dS = P . (dPd . D - di) * scale
            const vf pv = *reinterpret_cast<const vf*>(p + j);
            vf dp = *reinterpret_cast<const vf*>(e + j);
            // D: keep_scale where Pd != 0 (kept; where P == 0 dS is 0 either way), else 0
            if (s.threshold) dp = *reinterpret_cast<const vf*>(d + j) != 0.f ? dp * s.keep_scale : vf{};
            *reinterpret_cast<vf*>(e + j) = pv * (dp - di) * s.scale;
          }
        }
        project_rows(E.get(), n, NP, kp.get(), c, cP, dq + off + i0 * c);  // dq = dS k
        pack_rows(s, qb, n, n, blk.get());
        tn_rows(E.get(), NP, N, blk.get(), n, dka.get(), cP, true);  // dk += dS^T q
      }
      for (int64_t j = 0; j < N; ++j) {
        std::memcpy(dk + off + j * c, dka.get() + j * cP, c * sizeof(float));
        std::memcpy(dv + off + j * c, dva.get() + j * cP, c * sizeof(float));
      }
    }
  });
}

// Checks a CSR operand triple against N nodes; fills `a`.
ffi::Error csr_of(ffi::Buffer<ffi::S32>& ptr, ffi::Buffer<ffi::S32>& col, ffi::Buffer<ffi::F32>& val, int64_t n,
                  Csr* a) {
  if (static_cast<int64_t>(ptr.element_count()) != n + 1)
    return ffi::Error::InvalidArgument("sgf_cheb: rowptr must have N + 1 entries");
  const int32_t* p = ptr.typed_data();
  const int64_t e = static_cast<int64_t>(col.element_count());
  if (static_cast<int64_t>(val.element_count()) != e || p[0] != 0 || p[n] != e)
    return ffi::Error::InvalidArgument("sgf_cheb: col and val must have rowptr[N] entries");
  for (int64_t i = 0; i < n; ++i)
    if (p[i] > p[i + 1]) return ffi::Error::InvalidArgument("sgf_cheb: rowptr must be non-decreasing");
  const int32_t* c = col.typed_data();
  for (int64_t i = 0; i < e; ++i)
    if (c[i] < 0 || c[i] >= n) return ffi::Error::InvalidArgument("sgf_cheb: column index out of range");
  *a = Csr{p, c, val.typed_data(), n};
  return ffi::Error::Success();
}

// Leading items M, nodes N, features F of a (..., N, F) array.
bool items_of(Dims d, int64_t* m, int64_t* n, int64_t* f) {
  if (d.size() < 2) return false;
  *f = d[d.size() - 1];
  *n = d[d.size() - 2];
  *m = 1;
  for (size_t i = 0; i + 2 < d.size(); ++i) *m *= d[i];
  return true;
}

// v (..., N, F), A's CSR -> out (..., N, (K + 1) F).
ffi::Error ChebBasisImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> v, ffi::Buffer<ffi::S32> ptr,
                         ffi::Buffer<ffi::S32> col, ffi::Buffer<ffi::F32> val, ffi::ResultBuffer<ffi::F32> out) {
  int64_t m, n, f, mo, no, fo;
  if (!items_of(v.dimensions(), &m, &n, &f) || !items_of(out->dimensions(), &mo, &no, &fo) || mo != m ||
      no != n || f == 0 || fo % f != 0 || fo == 0)
    return ffi::Error::InvalidArgument("sgf_cheb_basis: v must be (..., N, F) and out (..., N, (K + 1) F)");
  Csr a;
  if (auto err = csr_of(ptr, col, val, n, &a); err.failure()) return err;
  cheb_basis(&pool, a, v.typed_data(), out->typed_data(), m, f, fo / f - 1);
  return ffi::Error::Success();
}

// y (..., N, (K + 1) F), A's CSR -> out (..., N, F), scratch (min(K - 1, 2) or 1, ..., N, F).
ffi::Error ChebSumImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::S32> ptr,
                       ffi::Buffer<ffi::S32> col, ffi::Buffer<ffi::F32> val, ffi::ResultBuffer<ffi::F32> out,
                       ffi::ResultBuffer<ffi::F32> scratch) {
  int64_t m, n, fy, mo, no, f;
  if (!items_of(y.dimensions(), &m, &n, &fy) || !items_of(out->dimensions(), &mo, &no, &f) || mo != m ||
      no != n || f == 0 || fy % f != 0 || fy == 0)
    return ffi::Error::InvalidArgument("sgf_cheb_sum: y must be (..., N, (K + 1) F) and out (..., N, F)");
  const int64_t k = fy / f - 1;
  if (static_cast<int64_t>(scratch->element_count()) < std::min<int64_t>(std::max<int64_t>(k - 1, 0), 2) * m * n * f)
    return ffi::Error::InvalidArgument("sgf_cheb_sum: scratch too small");
  Csr a;
  if (auto err = csr_of(ptr, col, val, n, &a); err.failure()) return err;
  cheb_sum(&pool, a, y.typed_data(), out->typed_data(), scratch->typed_data(), m, f, k);
  return ffi::Error::Success();
}

// v (..., N, F), A's CSR, w (K + 1, F, OP), bias (O,) -> out (..., N, O), scratch (see cheb_layer:
// basis first (M, N, (K - 1) F), project first (min(K, 2), M, N, O); at least 1 element).
// Attribute project_first: 0 or 1.
ffi::Error ChebLayerImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> v, ffi::Buffer<ffi::S32> ptr,
                         ffi::Buffer<ffi::S32> col, ffi::Buffer<ffi::F32> val, ffi::Buffer<ffi::F32> w,
                         ffi::Buffer<ffi::F32> bias, ffi::ResultBuffer<ffi::F32> out,
                         ffi::ResultBuffer<ffi::F32> scratch, int64_t project_first) {
  int64_t m, n, f, mo, no, o;
  auto wd = w.dimensions();
  if (!items_of(v.dimensions(), &m, &n, &f) || !items_of(out->dimensions(), &mo, &no, &o) || mo != m || no != n ||
      wd.size() != 3 || wd[1] != f || wd[2] % VW != 0 || wd[2] < o || wd[0] < 1 ||
      static_cast<int64_t>(bias.element_count()) != o)
    return ffi::Error::InvalidArgument(
        "sgf_cheb_layer: v must be (..., N, F), w (K + 1, F, OP) with OP >= O a multiple of the vector width, "
        "bias (O,) and out (..., N, O)");
  const int64_t k = wd[0] - 1;
  const int64_t need = project_first ? std::min<int64_t>(k, 2) * m * n * o : std::max<int64_t>(k - 1, 0) * m * n * f;
  if (static_cast<int64_t>(scratch->element_count()) < need)
    return ffi::Error::InvalidArgument("sgf_cheb_layer: scratch too small");
  Csr a;
  if (auto err = csr_of(ptr, col, val, n, &a); err.failure()) return err;
  const bool basis_first = !project_first && k >= 1;  // cheb_layer's order
  const Floats wp = basis_first ? pack_panels(&pool, w.typed_data(), 1, (k + 1) * f, wd[2])
                                : pack_panels(&pool, w.typed_data(), k + 1, f, wd[2]);
  cheb_layer(&pool, a, v.typed_data(), wp.get(), bias.typed_data(), out->typed_data(), scratch->typed_data(),
             m, f, o, wd[2], k, !basis_first);
  return ffi::Error::Success();
}

// u (..., N, F), A's CSR, g (..., N, O) -> dw (K + 1, F, O) = basis(u)^T g, scratch (..., N, (K - 1) F)
// (at least 1 element).
ffi::Error ChebWgradImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> u, ffi::Buffer<ffi::S32> ptr,
                         ffi::Buffer<ffi::S32> col, ffi::Buffer<ffi::F32> val, ffi::Buffer<ffi::F32> g,
                         ffi::ResultBuffer<ffi::F32> dw, ffi::ResultBuffer<ffi::F32> scratch) {
  int64_t m, n, f, mg, ng, o;
  auto wd = dw->dimensions();
  if (!items_of(u.dimensions(), &m, &n, &f) || !items_of(g.dimensions(), &mg, &ng, &o) || mg != m || ng != n ||
      wd.size() != 3 || wd[1] != f || wd[2] != o || wd[0] < 1)
    return ffi::Error::InvalidArgument("sgf_cheb_wgrad: u must be (..., N, F), g (..., N, O), dw (K + 1, F, O)");
  const int64_t k = wd[0] - 1;
  if (static_cast<int64_t>(scratch->element_count()) < std::max<int64_t>(k - 1, 0) * m * n * f)
    return ffi::Error::InvalidArgument("sgf_cheb_wgrad: scratch too small");
  Csr a;
  if (auto err = csr_of(ptr, col, val, n, &a); err.failure()) return err;
  cheb_wgrad(&pool, a, u.typed_data(), g.typed_data(), dw->typed_data(), scratch->typed_data(), m, f, o, k);
  return ffi::Error::Success();
}


// Checks the attention operands: q, k, v (and o, g) (..., N, c) alike, stats (..., N, 2), the
// words (2,); fills `s`.
ffi::Error attn_of(Dims qd, std::initializer_list<Dims> same, Dims sd, ffi::Buffer<ffi::U32>& words, float scale,
                   int64_t threshold, float keep_scale, AttnShape* s) {
  int64_t m, n, c, ms, ns, two;
  if (!items_of(qd, &m, &n, &c) || n == 0 || c == 0)
    return ffi::Error::InvalidArgument("sgf_attention: q must be (..., N, c) with N, c > 0");
  for (Dims d : same)
    if (d.size() != qd.size() || !std::equal(d.begin(), d.end(), qd.begin()))
      return ffi::Error::InvalidArgument("sgf_attention: q, k, v (and o, do) must have one shape");
  if (!items_of(sd, &ms, &ns, &two) || ms != m || ns != n || two != 2)
    return ffi::Error::InvalidArgument("sgf_attention: stats must be (..., N, 2)");
  if (words.element_count() != 2) return ffi::Error::InvalidArgument("sgf_attention: words must be (2,)");
  if (threshold < 0 || threshold > 65536)
    return ffi::Error::InvalidArgument("sgf_attention: threshold must be in [0, 65536]");
  if (threshold > 0 && m * n * n >= (int64_t{1} << 32))
    return ffi::Error::InvalidArgument("sgf_attention: the dropout mask's 32-bit counter is too small for M N^2");
  *s = attn_shape(m, n, c, scale, threshold, keep_scale, words.typed_data());
  return ffi::Error::Success();
}

// q, k, v (..., N, c), words (2,) -> o (..., N, c), stats (..., N, 2) (attn_forward).
ffi::Error AttnImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                    ffi::Buffer<ffi::U32> words, ffi::ResultBuffer<ffi::F32> o, ffi::ResultBuffer<ffi::F32> stats,
                    float keep_scale, float scale, int64_t threshold) {
  AttnShape s;
  if (auto err = attn_of(q.dimensions(), {k.dimensions(), v.dimensions(), o->dimensions()}, stats->dimensions(),
                         words, scale, threshold, keep_scale, &s);
      err.failure())
    return err;
  attn_forward(&pool, s, q.typed_data(), k.typed_data(), v.typed_data(), o->typed_data(), stats->typed_data());
  return ffi::Error::Success();
}

// q, k, v, o, do (..., N, c), stats (..., N, 2), words (2,) -> dq, dk, dv (..., N, c) (attn_backward).
ffi::Error AttnBwdImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                       ffi::Buffer<ffi::F32> v, ffi::Buffer<ffi::F32> o, ffi::Buffer<ffi::F32> g,
                       ffi::Buffer<ffi::F32> stats, ffi::Buffer<ffi::U32> words, ffi::ResultBuffer<ffi::F32> dq,
                       ffi::ResultBuffer<ffi::F32> dk, ffi::ResultBuffer<ffi::F32> dv, float keep_scale, float scale,
                       int64_t threshold) {
  AttnShape s;
  if (auto err = attn_of(q.dimensions(),
                         {k.dimensions(), v.dimensions(), o.dimensions(), g.dimensions(), dq->dimensions(),
                          dk->dimensions(), dv->dimensions()},
                         stats.dimensions(), words, scale, threshold, keep_scale, &s);
      err.failure())
    return err;
  attn_backward(&pool, s, q.typed_data(), k.typed_data(), v.typed_data(), o.typed_data(), g.typed_data(),
                stats.typed_data(), dq->typed_data(), dk->typed_data(), dv->typed_data());
  return ffi::Error::Success();
}

}  // namespace

// The handlers in five groups (attributes in name order). A parallel build
// (ffi_build.build(..., parts=n)) compiles this file n times with FFI_BUILD_PART=i and
// FFI_BUILD_PARTS=n, part i holding the groups g with g % n == i, and links the objects: what
// the compiler spends its time on (the kernels' templates, instantiated from the handlers) is
// split between them, as everything else is in the anonymous namespace above (each part keeps
// the helpers it uses). A plain build holds every group.
#if defined(FFI_BUILD_PARTS)
#define SGF_BUILD_GROUP(g) ((g) % FFI_BUILD_PARTS == FFI_BUILD_PART)
#else
#define SGF_BUILD_GROUP(g) 1
#endif

#if SGF_BUILD_GROUP(0)
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfConv3d, ConvImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("x_hi").Attr<int64_t>("x_lo").Attr<int64_t>("y_hi").Attr<int64_t>("y_lo"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfConv3dWgrad, WgradImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("x_hi").Attr<int64_t>("x_lo").Attr<int64_t>("y_hi").Attr<int64_t>("y_lo"));
#endif

#if SGF_BUILD_GROUP(1)
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfConv3dWinograd, WinoImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfConv3dWinogradWgrad, WinoWgradImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());
#endif

#if SGF_BUILD_GROUP(2)
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfChannelMoments, MomentsImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfChannelDots, DotsImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());
#endif

#if SGF_BUILD_GROUP(3)
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfChebBasis, ChebBasisImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfChebSum, ChebSumImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfChebLayer, ChebLayerImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("project_first"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfChebWgrad, ChebWgradImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());
#endif

#if SGF_BUILD_GROUP(4)
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfAttention, AttnImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::U32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("keep_scale").Attr<float>("scale").Attr<int64_t>("threshold"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfAttentionBwd, AttnBwdImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::U32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("keep_scale").Attr<float>("scale").Attr<int64_t>("threshold"));
#endif

#if SGF_BUILD_GROUP(0)
extern "C" int sgf_conv3d_vector_width() { return VW; }
#endif
