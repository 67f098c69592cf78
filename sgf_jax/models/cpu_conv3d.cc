// The project's C++ kernels for XLA:CPU, called through the XLA FFI (sgf_jax/models/cpu_kernels.py):
// a direct 3D convolution and its kernel gradient, and BatchNorm's per-channel statistics (at the
// end of this file).
//
// XLA's CPU backend has no fast 3D convolution (issue 8) and its 2D convolution and GEMM kernels
// run the voxel CNNs' layers at about half of what this CPU can do. The two convolution kernels
// compute the stride-1 "VALID" cross-correlation of a pre-padded channel-last input and its kernel
// gradient (skipping the taps of the rows the caller says are padding); the input gradient is the forward kernel applied to the padded output gradient with
// the flipped, transposed kernel (done in JAX). float32 only.
//
//   conv  : y[b, x, y, z, o] = sum_{i,j,k,c} xp[b, x+i, y+j, z+k, c] * w[i, j, k, c, o]
//   wgrad : dw[i, j, k, c, o] = sum_{b,x,y,z} xp[b, x+i, y+j, z+k, c] * g[b, x, y, z, o]
//
// Both loop over output rows (b, x, y), in chunks shared out over XLA's intra-op thread pool.
// For one row and one (i, j), the taps (k, c) form one contiguous index t = k * C + c in both the
// input row (offset z * C) and the kernel (row t), so the inner loops are a register-blocked GEMM micro-kernel: RZ output
// positions x NV vectors of output channels held in registers (conv), or RT taps x NV vectors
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
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

#if defined(__AVX512F__)
constexpr int VW = 16;
#elif defined(__AVX__)
constexpr int VW = 8;
#else
constexpr int VW = 4;
#endif
// vector of VW floats; the unaligned variant for loads and stores at any float address
typedef float vf __attribute__((vector_size(VW * 4)));
typedef float vfu __attribute__((vector_size(VW * 4), aligned(4)));

constexpr int kRegs = (VW == 16) ? 28 : 14;  // accumulators that stay in registers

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
// acc[r][v] = sum_{i,j} sum_t xrow_ij[(z0 + r) * C + t] * w_ij[t * OP + v * VW], t < kz * C.
template <int RZ, int NV>
void conv_block(const ConvShape& s, const float* xp, const float* w, float* y, int64_t row, int64_t z0,
                int64_t v0) {
  const int64_t yy = row % s.Yo, x = (row / s.Yo) % s.Xo, b = row / (s.Yo * s.Xo);
  vf acc[RZ][NV];
  _Pragma("GCC unroll 32") for (int r = 0; r < RZ; ++r)
    _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] = vf{};
  const int64_t T = s.kz * s.C, C = s.C, OP = s.OP;
  for (int64_t i = 0; i < s.kx; ++i) {
    if (x + i < s.x_lo || x + i >= s.x_hi) continue;
    for (int64_t j = 0; j < s.ky; ++j) {
      if (yy + j < s.y_lo || yy + j >= s.y_hi) continue;
      const float* xr = xp + (((b * s.Xp + x + i) * s.Yp + yy + j) * s.Zp + z0) * C;
      const float* wr = w + (i * s.ky + j) * T * OP + v0 * VW;
      for (int64_t t = 0; t < T; ++t) {
        vf wv[NV];
        _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v)
          wv[v] = *reinterpret_cast<const vfu*>(wr + t * OP + v * VW);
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
  static constexpr int kMost = kRegs / NV;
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

// channel vectors in groups of 4, 2 and 1 (fewer accumulators per group, more positions)
template <typename F>
inline void vector_groups(int64_t nv, F fn) {
  int64_t v = 0;
  for (; v + 4 <= nv; v += 4) fn(std::integral_constant<int, 4>{}, v);
  if (v + 2 <= nv) { fn(std::integral_constant<int, 2>{}, v); v += 2; }
  if (v < nv) fn(std::integral_constant<int, 1>{}, v);
}

void conv_forward(ffi::ThreadPool* pool, const ConvShape& s, const float* xp, const float* w, float* y) {
  const int64_t rows = s.B * s.Xo * s.Yo;
  parallel_for(pool, rows, std::max<int64_t>(1, rows / (16 * max_workers())), max_workers(),
               [&](int64_t r0, int64_t r1, int) {
    vector_groups(s.OP / VW, [&](auto nv, int64_t v0) { conv_rows<nv()>(s, xp, w, y, v0, r0, r1); });
  });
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
  static constexpr int kMost = kRegs / NV;
  static constexpr auto table = table_of<WgradBlockFn, Make>(std::make_integer_sequence<int, kMost>{});
};

struct AlignedFree {
  void operator()(float* p) const { std::free(p); }
};
using Floats = std::unique_ptr<float[], AlignedFree>;
Floats aligned_floats(int64_t n) {
  return Floats(static_cast<float*>(std::aligned_alloc(64, ((n * 4 + 63) / 64) * 64)));
}

// Output rows per chunk of the kernel gradient: the accumulators are loaded and stored once per
// chunk; the chunk's input and gradient rows stay in cache while every tap is accumulated.
constexpr int64_t kWgradRows = 8;

void conv_wgrad(ffi::ThreadPool* pool, const ConvShape& s, const float* xp, const float* g, float* dw) {
  const int64_t rows = s.B * s.Xo * s.Yo, T = s.kz * s.C;
  const int64_t wsize = s.kx * s.ky * T * s.OP;
  const int workers = static_cast<int>(
      std::max<int64_t>(1, std::min<int64_t>(max_workers(), (rows + kWgradRows - 1) / kWgradRows)));
  // one partial sum (padded channels) and one padded gradient chunk per worker
  std::vector<Floats> part, gbuf;
  for (int t = 0; t < workers; ++t) {
    part.push_back(aligned_floats(wsize));
    std::memset(part.back().get(), 0, wsize * 4);
    gbuf.push_back(aligned_floats(kWgradRows * s.Zo * s.OP));
    std::memset(gbuf.back().get(), 0, kWgradRows * s.Zo * s.OP * 4);
  }
  parallel_for(pool, rows, kWgradRows, workers, [&](int64_t r0, int64_t r1, int id) {
    float* acc = part[id].get();
    float* gc = gbuf[id].get();
    const int64_t n = r1 - r0;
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
  });
  // dw (kx, ky, kz, C, O) from the padded partials (.., OP)
  for (int64_t t = 0; t < s.kx * s.ky * T; ++t) {
    for (int64_t o = 0; o < s.O; ++o) {
      float sum = 0.f;
      for (int p = 0; p < workers; ++p) sum += part[p][t * s.OP + o];
      dw[t * s.O + o] = sum;
    }
  }
}

// ---- per-channel statistics ----------------------------------------------------------------
//
// BatchNorm's sums over every axis but the channels of a channel-last (N, C) array (N = all other
// axes): XLA:CPU runs such a reduction with a fused elementwise producer (x * x, g * (x - mean))
// at 3-6 GB/s (benchmarks/batch_norm.py); these read the array once at memory speed.
//   moments: s1[c] = sum_n v,          s2[c] = sum_n (v - s1[c] / N)^2,   v = x[n, c] + shift[c]
//   dots:    s1[c] = sum_n g[n, c],    s2[c] = sum_n g[n, c] * v
// Rows are summed in float over blocks of kStatRows, the block sums in double (per worker, then
// over workers), so the result is as accurate as a pairwise sum. moments sums v - p and (v - p)^2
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
  std::vector<double> part(static_cast<size_t>(workers) * 2 * c, 0.0);
  const int64_t grain = std::max<int64_t>(kStatRows, (n / (8 * workers) + kStatRows - 1) / kStatRows * kStatRows);
  parallel_for(pool, n, grain, workers, [&](int64_t r0, int64_t r1, int id) {
    double* d1 = part.data() + static_cast<size_t>(id) * 2 * c;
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
    for (int w = 0; w < workers; ++w) {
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
  conv_forward(&pool, s, xp.typed_data(), w.typed_data(), y->typed_data());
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
  conv_wgrad(&pool, s, xp.typed_data(), g.typed_data(), dw->typed_data());
  return ffi::Error::Success();
}

}  // namespace

// (attributes in name order)
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfConv3d, ConvImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("x_hi").Attr<int64_t>("x_lo").Attr<int64_t>("y_hi").Attr<int64_t>("y_lo"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfConv3dWgrad, WgradImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("x_hi").Attr<int64_t>("x_lo").Attr<int64_t>("y_hi").Attr<int64_t>("y_lo"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfChannelMoments, MomentsImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgfChannelDots, DotsImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());

extern "C" int sgf_conv3d_vector_width() { return VW; }
