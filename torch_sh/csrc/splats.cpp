// Fused CPU kernel of torch_sh.splats: one role's block-diagonal affine map, no autograd.
//
//   out[n, g·k + i] = round( Σ_j M[i, j] · x[n, g·k + j]  (+ b[i]) )
//
// for every row n and group g (each group of k values mapped alike), M (k, k) float64 block
// diagonal (blocks of `sizes`, consecutive from 0), b (k,) float64 or none. x and out are
// float32 or float64 (one dtype) with any strides; out may be x (in place) but must not
// overlap it otherwise. Each row is read once and written once: tiles of T rows, one group
// at a time, are converted into a small float64 buffer laid out column by column (so the
// inner loops run over rows, in vectors), multiplied in float64, rounded once to the
// output dtype, checked and stored.
//
// Rounding: every output is Σ_j M_ij x_j left to right in float64 (j from the block's first
// column), then + b_i; no fused multiply-adds (built with -ffp-contract=off; the AVX2 build
// is the same IEEE operations on wider vectors, so results do not depend on the CPU), one
// rounding to the output dtype. The eager path (a BLAS mm/addmm per block in float64) sums
// in its own order: float64 results differ by a few ulp, float32 results are the same
// rounding of float64 values that differ by ~1e-16 relatively, i.e. equal or (rarely) 1 ulp
// apart.
//
// Returns the index of the first row with a non-finite output (after rounding: a float32
// overflow counts; a non-finite input always gives a non-finite output), or -1. The outputs
// are written either way. One at::parallel_for over tiles (torch's thread count).
// Loaded by torch_sh/_fused.py as the "splats" family (torch.ops.torch_sh_splats).

#include <ATen/ATen.h>
#include <ATen/MemoryOverlap.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#if defined(__GNUC__)
#define SPLATS_INLINE inline __attribute__((always_inline))
#else
#define SPLATS_INLINE inline
#endif
#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define SPLATS_AVX2 1
#include <immintrin.h>
#endif

namespace {

#ifndef SPLATS_T
#define SPLATS_T 128
#endif
#ifndef SPLATS_PF
#define SPLATS_PF 2
#endif
constexpr int64_t T = SPLATS_T;  // rows per tile
constexpr int64_t PF = SPLATS_PF;  // tiles ahead to prefetch

// exponent field of a float: all ones ⇔ inf or NaN
template <typename X> struct Bits;
template <> struct Bits<float> {
  using U = uint32_t;
  static constexpr int kMant = 23, kExp = 8;
};
template <> struct Bits<double> {
  using U = uint64_t;
  static constexpr int kMant = 52, kExp = 11;
};

#ifdef SPLATS_AVX2
// streaming (non-temporal) stores of n values: written once and not read back, the output
// bypasses the cache (no read for ownership), as a large memcpy does; the ends that are not
// 32-byte aligned are stored normally
__attribute__((target("avx2"))) inline void stream_vec(float* o, const float* s) {
  _mm256_stream_ps(o, _mm256_loadu_ps(s));
}
__attribute__((target("avx2"))) inline void stream_vec(double* o, const double* s) {
  _mm256_stream_pd(o, _mm256_loadu_pd(s));
}
template <typename X>
__attribute__((target("avx2"))) inline void stream(X* o, const X* s, int64_t n) {
  constexpr int64_t L = 32 / sizeof(X);
  const auto a = reinterpret_cast<uintptr_t>(o);
  int64_t head = a % sizeof(X) ? n : std::min<int64_t>(n, ((32 - a % 32) % 32) / sizeof(X));
  std::memcpy(o, s, sizeof(X) * head);
  int64_t i = head;
  for (; i + L <= n; i += L) stream_vec(o + i, s + i);
  std::memcpy(o + i, s + i, sizeof(X) * (n - i));
}
#endif

struct Map {
  const double* M;   // (k, k) row-major
  const double* b;   // (k,) or nullptr
  const int64_t* sizes;
  int64_t nblocks, k, groups;
};

struct Strides {
  int64_t xr, xc, orow, oc;  // row and column strides of x and out (elements)
};

// one block of R rows: o[i][t] = round(Σ_j m[i][j] buf[j][t] (+ b[i])), t < T
template <int R, bool SHIFT, typename X>
SPLATS_INLINE void block_fixed(const double* __restrict m, int64_t k,
                               const double* __restrict buf, const double* b,
                               X* __restrict o) {
  for (int i = 0; i < R; ++i) {
    double mm[R];
    for (int j = 0; j < R; ++j) mm[j] = m[i * k + j];
    const double bi = SHIFT ? b[i] : 0.0;
    X* oi = o + i * T;
    for (int64_t t = 0; t < T; ++t) {
      double a = mm[0] * buf[t];
      for (int j = 1; j < R; ++j) a += mm[j] * buf[j * T + t];
      if (SHIFT) a += bi;
      oi[t] = static_cast<X>(a);
    }
  }
}

// any block size, the same operations in the same order (acc kept in a row buffer)
template <bool SHIFT, typename X>
SPLATS_INLINE void block_any(int64_t r, const double* __restrict m, int64_t k,
                             const double* __restrict buf, const double* b, X* __restrict o,
                             double* __restrict acc) {
  for (int64_t i = 0; i < r; ++i) {
    const double* mi = m + i * k;
    for (int64_t t = 0; t < T; ++t) acc[t] = mi[0] * buf[t];
    for (int64_t j = 1; j < r; ++j) {
      const double mj = mi[j];
      const double* bj = buf + j * T;
      for (int64_t t = 0; t < T; ++t) acc[t] += mj * bj[t];
    }
    if (SHIFT) {
      const double bi = b[i];
      for (int64_t t = 0; t < T; ++t) acc[t] += bi;
    }
    X* oi = o + i * T;
    for (int64_t t = 0; t < T; ++t) oi[t] = static_cast<X>(acc[t]);
  }
}

template <bool SHIFT, typename X>
SPLATS_INLINE void compute(const Map& mp, const double* buf, X* ob, double* acc) {
  for (int64_t q = 0, s = 0; q < mp.nblocks; s += mp.sizes[q++]) {
    const int64_t r = mp.sizes[q];
    const double* m = mp.M + s * mp.k + s;
    const double* b = SHIFT ? mp.b + s : nullptr;
    const double* bs = buf + s * T;
    X* o = ob + s * T;
    switch (r) {
      case 1: block_fixed<1, SHIFT>(m, mp.k, bs, b, o); break;
      case 3: block_fixed<3, SHIFT>(m, mp.k, bs, b, o); break;
      case 4: block_fixed<4, SHIFT>(m, mp.k, bs, b, o); break;
      case 5: block_fixed<5, SHIFT>(m, mp.k, bs, b, o); break;
      case 7: block_fixed<7, SHIFT>(m, mp.k, bs, b, o); break;
      case 9: block_fixed<9, SHIFT>(m, mp.k, bs, b, o); break;
      default: block_any<SHIFT>(r, m, mp.k, bs, b, o, acc);
    }
  }
}

// first row t < n of the (k, T) tile ob with a non-finite value, or -1
template <typename X>
SPLATS_INLINE int64_t first_bad(const X* ob, int64_t k, int64_t n) {
  using B = Bits<X>;
  typename B::U any = 0;
  for (int64_t c = 0; c < k; ++c) {
    const X* oc = ob + c * T;
    for (int64_t t = 0; t < n; ++t) {
      typename B::U u;
      std::memcpy(&u, oc + t, sizeof u);
      any |= (((u >> B::kMant) & ((typename B::U(1) << B::kExp) - 1)) + 1) >> B::kExp;
    }
  }
  if (!any) return -1;
  for (int64_t t = 0; t < n; ++t)
    for (int64_t c = 0; c < k; ++c)
      if (!std::isfinite(ob[c * T + t])) return t;
  return -1;
}

// rows [r0, r0 + n) of every group: load, compute, check, store; first bad row or -1
template <bool SHIFT, bool NT, typename X>
SPLATS_INLINE int64_t tile(const Map& mp, const X* x, X* out, const Strides& st, int64_t r0,
                           int64_t n, double* __restrict buf, X* __restrict ob, double* acc) {
  const int64_t k = mp.k;
  int64_t bad = -1;
  for (int64_t g = 0; g < mp.groups; ++g) {
    const X* xg = x + r0 * st.xr + g * k * st.xc;
    if (st.xr == 1) {                       // batch last: each column contiguous
      for (int64_t c = 0; c < k; ++c) {
        const X* p = xg + c * st.xc;
        double* d = buf + c * T;
        for (int64_t t = 0; t < n; ++t) d[t] = static_cast<double>(p[t]);
      }
    } else if (st.xc == 1) {                // rows contiguous
      for (int64_t t = 0; t < n; ++t) {
        const X* p = xg + t * st.xr;
        for (int64_t c = 0; c < k; ++c) buf[c * T + t] = static_cast<double>(p[c]);
      }
    } else {
      for (int64_t c = 0; c < k; ++c)
        for (int64_t t = 0; t < n; ++t)
          buf[c * T + t] = static_cast<double>(xg[c * st.xc + t * st.xr]);
    }
    compute<SHIFT, X>(mp, buf, ob, acc);
    const int64_t b = first_bad(ob, k, n);
    if (b >= 0 && (bad < 0 || b < bad)) bad = b;
    X* og = out + r0 * st.orow + g * k * st.oc;
    if (st.orow == 1) {
      for (int64_t c = 0; c < k; ++c) {
#ifdef SPLATS_AVX2
        if constexpr (NT) {
          stream(og + c * st.oc, ob + c * T, n);
          continue;
        }
#endif
        std::memcpy(og + c * st.oc, ob + c * T, sizeof(X) * n);
      }
    } else if (st.oc == 1) {
      for (int64_t t = 0; t < n; ++t) {
        X* p = og + t * st.orow;
        for (int64_t c = 0; c < k; ++c) p[c] = ob[c * T + t];
      }
    } else {
      for (int64_t c = 0; c < k; ++c)
        for (int64_t t = 0; t < n; ++t) og[c * st.oc + t * st.orow] = ob[c * T + t];
    }
  }
  return bad < 0 ? -1 : r0 + bad;
}

// batch last: every column's T values of a later tile, so that the ~k·groups concurrent
// streams (more than the hardware prefetcher tracks) arrive before they are needed
template <typename X>
SPLATS_INLINE void prefetch_tile(const X* x, const Strides& st, const Map& mp, int64_t r0) {
  const int64_t cols = mp.k * mp.groups;
  for (int64_t c = 0; c < cols; ++c) {
    const char* p = reinterpret_cast<const char*>(x + r0 + c * st.xc);
    for (int64_t o = 0; o < static_cast<int64_t>(sizeof(X) * T); o += 64)
      __builtin_prefetch(p + o, 0, 0);
  }
}

// tiles [t0, t1) of N rows; first bad row or -1
template <bool SHIFT, bool NT, typename X>
SPLATS_INLINE int64_t tiles(const Map& mp, const X* x, X* out, const Strides& st, int64_t N,
                            int64_t t0, int64_t t1) {
  std::vector<double> buf(static_cast<size_t>(mp.k * T + T), 0.0);
  std::vector<X> ob(static_cast<size_t>(mp.k * T));
  int64_t bad = -1;
  for (int64_t q = t0; q < t1; ++q) {
    const int64_t r0 = q * T, n = std::min(T, N - r0);
    if (st.xr == 1 && q + PF < t1) prefetch_tile(x, st, mp, (q + PF) * T);
    const int64_t b = tile<SHIFT, NT, X>(mp, x, out, st, r0, n, buf.data(), ob.data(),
                                     buf.data() + mp.k * T);
    if (b >= 0 && bad < 0) bad = b;  // tiles in order: the first one found is the first
  }
  return bad;
}

template <typename X>
int64_t run_plain(const Map& mp, const X* x, X* out, const Strides& st, int64_t N, int64_t t0,
                  int64_t t1) {
  return mp.b ? tiles<true, false, X>(mp, x, out, st, N, t0, t1)
              : tiles<false, false, X>(mp, x, out, st, N, t0, t1);
}
#ifdef SPLATS_AVX2
// AVX2 build of the same code: wider vectors, identical IEEE operations (no FMA); NT:
// streaming stores of a batch-last output
template <bool NT, typename X>
__attribute__((target("avx2"))) int64_t run_avx2(const Map& mp, const X* x, X* out,
                                                 const Strides& st, int64_t N, int64_t t0,
                                                 int64_t t1) {
  const int64_t bad = mp.b ? tiles<true, NT, X>(mp, x, out, st, N, t0, t1)
                           : tiles<false, NT, X>(mp, x, out, st, N, t0, t1);
  if (NT) _mm_sfence();  // streamed stores visible before the task ends
  return bad;
}
#endif

int64_t affine(const at::Tensor& x, const at::Tensor& M, const c10::optional<at::Tensor>& shift,
               at::IntArrayRef sizes, int64_t groups, at::Tensor out) {
  TORCH_CHECK(x.device().is_cpu() && out.device().is_cpu() && M.device().is_cpu(),
              "splats affine kernel: expected CPU tensors");
  TORCH_CHECK(x.scalar_type() == at::kFloat || x.scalar_type() == at::kDouble,
              "splats affine kernel: expected float32 or float64 x, got ", x.scalar_type());
  TORCH_CHECK(out.scalar_type() == x.scalar_type() && out.sizes() == x.sizes(),
              "splats affine kernel: expected out of x's dtype and shape ", x.sizes(), ", got ",
              out.scalar_type(), " ", out.sizes());
  TORCH_CHECK(x.dim() == 2, "splats affine kernel: expected x of shape (N, groups·k), got ",
              x.sizes());
  TORCH_CHECK(groups >= 1 && x.size(1) % groups == 0, "splats affine kernel: ", x.size(1),
              " columns are not ", groups, " groups");
  const int64_t N = x.size(0), k = x.size(1) / groups;
  TORCH_CHECK(M.scalar_type() == at::kDouble && M.dim() == 2 && M.size(0) == k &&
                  M.size(1) == k && M.is_contiguous(),
              "splats affine kernel: expected M a contiguous float64 (", k, ", ", k, "), got ",
              M.scalar_type(), " ", M.sizes());
  int64_t total = 0;
  for (const int64_t r : sizes) {
    TORCH_CHECK(r >= 1, "splats affine kernel: block sizes must be >= 1, got ", sizes);
    total += r;
  }
  TORCH_CHECK(total == k, "splats affine kernel: block sizes ", sizes, " do not sum to k = ", k);
  const double* b = nullptr;
  if (shift.has_value() && shift->defined()) {
    TORCH_CHECK(shift->scalar_type() == at::kDouble && shift->dim() == 1 &&
                    shift->size(0) == k && shift->is_contiguous() && shift->device().is_cpu(),
                "splats affine kernel: expected shift a contiguous float64 (", k, "), got ",
                shift->scalar_type(), " ", shift->sizes());
    b = shift->data_ptr<double>();
  }
  TORCH_CHECK(at::has_internal_overlap(out) != at::MemOverlap::Yes,
              "splats affine kernel: out has overlapping memory (an expanded tensor?)");
  TORCH_CHECK(at::get_overlap_status(x, out) != at::MemOverlapStatus::Partial,
              "splats affine kernel: out partially overlaps x (it may be x itself or apart)");
  if (N == 0 || k == 0) return -1;
  const Map mp{M.data_ptr<double>(), b, sizes.data(), static_cast<int64_t>(sizes.size()), k,
               groups};
  const Strides st{x.stride(0), x.stride(1), out.stride(0), out.stride(1)};
#ifdef SPLATS_AVX2
  static const bool avx2 = __builtin_cpu_supports("avx2");
#endif
  // stream a batch-last output too large to stay in the cache
  const bool nt = st.orow == 1 && N * groups * k * out.element_size() >= (int64_t(1) << 22);
  std::atomic<int64_t> first{-1};
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "splats_affine", [&] {
    const scalar_t* xv = x.data_ptr<scalar_t>();
    scalar_t* ov = out.data_ptr<scalar_t>();
    const int64_t ntiles = (N + T - 1) / T;
    // grain: about 2^16 values per task, so small inputs stay on the calling thread
    const int64_t grain = std::max<int64_t>(1, (int64_t(1) << 16) / (T * groups * k));
    at::parallel_for(0, ntiles, grain, [&](int64_t t0, int64_t t1) {
#ifdef SPLATS_AVX2
      const int64_t bad = !avx2 ? run_plain<scalar_t>(mp, xv, ov, st, N, t0, t1)
                          : nt ? run_avx2<true, scalar_t>(mp, xv, ov, st, N, t0, t1)
                               : run_avx2<false, scalar_t>(mp, xv, ov, st, N, t0, t1);
#else
      const int64_t bad = run_plain<scalar_t>(mp, xv, ov, st, N, t0, t1);
#endif
      if (bad < 0) return;
      int64_t cur = first.load();
      while ((cur < 0 || bad < cur) && !first.compare_exchange_weak(cur, bad)) {
      }
    });
  });
  return first.load();
}

}  // namespace

TORCH_LIBRARY(torch_sh_splats, m) {
  m.def("affine(Tensor x, Tensor M, Tensor? shift, int[] sizes, int groups, Tensor(a!) out) "
        "-> int");
}

TORCH_LIBRARY_IMPL(torch_sh_splats, CPU, m) {
  m.impl("affine", &affine);
}
