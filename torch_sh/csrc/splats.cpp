// Fused CPU kernel of torch_sh.splats: one role's block-diagonal affine map, no autograd.
//
//   out[n, g·k + i] = round( Σ_j M[i, j] · x[n, g·k + j]  (+ b[i]) )
//
// for every row n and group g (each group of k values mapped alike), M (k, k) float64 block
// diagonal (blocks of `sizes`, consecutive from 0), b (k,) float64 or none. x and out are
// float32 or float64 (one dtype) with any strides; out may be x (in place) but must not
// overlap it otherwise. Each value is read once and written once, computed in float64 in
// registers and rounded once. Batch-last in and out (the layout read_ply gives) go straight
// from the input to the output, one block of one group at a time over chunks of C rows (a
// few long column streams), four rows per AVX2 vector; other layouts go through a float64
// tile of T whole rows laid out column by column.
//
// Rounding: out = +0, then one fused multiply-add per column (ascending; from +0, so that
// a zero row gives +0 as BLAS does), then + b_i, in float64; one rounding to the output
// dtype. The scalar and AVX2 + FMA builds do the same IEEE operations (std::fma is exact on
// every CPU), so results do not depend on the CPU. The eager path (a BLAS mm/addmm per block
// in float64) sums in its own order: float64 results differ by a few ulp of the vector's
// norm; float32 results are the same rounding of float64 values that differ by ~1e-16
// relatively, i.e. equal or (rarely) 1 ulp apart.
//
// Returns the index of the first row with a non-finite output (after rounding: a float32
// overflow counts; a non-finite input always gives a non-finite output), or -1; after such a
// row the outputs of later chunks may be left unwritten. One at::parallel_for over chunks
// (torch's thread count). Loaded by torch_sh/_fused.py as the "splats" family
// (torch.ops.torch_sh_splats).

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

constexpr int64_t T = 128;   // rows per tile of the float64 buffer (columns × T)
constexpr int64_t TB = T + 4, TO = T + 8;  // row strides of the tile buffers (not a power of
                                           // two: the columns of a tile fall in many L1 sets)
constexpr int64_t C = 8192;  // rows per chunk of a batch-last input (a task's unit)

struct Map {
  const double* M;   // (k, k) row-major
  const double* b;   // (k,) or nullptr
  const int64_t* sizes;
  int64_t nblocks, k, groups;
};

struct Strides {
  int64_t xr, xc, orow, oc;  // row and column strides of x and out (elements)
};

// |a| below this rounds to a finite X (float: FLT_MAX + half an ulp rounds to inf)
template <typename X> constexpr double kFinite = 0x1.ffffffp127;
template <> constexpr double kFinite<double> = 1.7976931348623157e308;

// One block of R outputs on n rows; input column j at in[j·is + t] (the input itself, or
// the float64 tile buffer), output i at o[i·os + t]:
//   o = round(Σ_j m[i][j] in[j][t] (+ b[i])): one FMA per j (ascending) from +0, then
// + b[i]. Returns whether any o is inf or NaN. Scalar form:
template <int R, bool SHIFT, typename In, typename X>
SPLATS_INLINE bool block_fixed(const double* __restrict m, int64_t k, const In* in, int64_t is,
                               const double* b, int64_t t0, int64_t n, X* o, int64_t os) {
  int64_t bad = 0;
  for (int64_t t = t0; t < n; ++t) {
    double v[R];
    for (int j = 0; j < R; ++j) v[j] = static_cast<double>(in[j * is + t]);
    for (int i = 0; i < R; ++i) {
      double a = std::fma(m[i * k], v[0], 0.0);
      for (int j = 1; j < R; ++j) a = std::fma(m[i * k + j], v[j], a);
      if (SHIFT) a += b[i];
      bad |= !(std::fabs(a) < kFinite<X>);
      o[i * os + t] = static_cast<X>(a);
    }
  }
  return bad;
}

#ifdef SPLATS_AVX2
// the same, four rows per step in AVX2 + FMA registers (identical IEEE operations)
__attribute__((target("avx2,fma"))) inline __m256d load4(const float* p) {
  return _mm256_cvtps_pd(_mm_loadu_ps(p));
}
__attribute__((target("avx2,fma"))) inline __m256d load4(const double* p) {
  return _mm256_loadu_pd(p);
}
__attribute__((target("avx2,fma"))) inline void store4(float* p, __m256d v) {
  _mm_storeu_ps(p, _mm256_cvtpd_ps(v));
}
__attribute__((target("avx2,fma"))) inline void store4(double* p, __m256d v) {
  _mm256_storeu_pd(p, v);
}

template <int R, bool SHIFT, typename In, typename X>
__attribute__((target("avx2,fma"))) inline bool block_avx2(const double* __restrict m,
                                                           int64_t k, const In* in,
                                                           int64_t is, const double* b,
                                                           int64_t n, X* o, int64_t os) {
  // check: Σ o² per output (two running sums) is >= lim² or NaN if any o is inf, NaN or
  // (float) beyond FLT_MAX once rounded; a false alarm only costs first_bad's exact scan
  const __m256d zero = _mm256_setzero_pd();
  __m256d q0 = zero, q1 = zero;
  int64_t t = 0;
  for (; t + 8 <= n; t += 8) {  // two vectors per step: each broadcast feeds two FMAs
    __m256d v[R], w[R];
    for (int j = 0; j < R; ++j) {
      v[j] = load4(in + j * is + t);
      w[j] = load4(in + j * is + t + 4);
    }
    for (int i = 0; i < R; ++i) {
      __m256d mij = _mm256_broadcast_sd(m + i * k);
      __m256d a = _mm256_fmadd_pd(mij, v[0], zero), c = _mm256_fmadd_pd(mij, w[0], zero);
      for (int j = 1; j < R; ++j) {
        mij = _mm256_broadcast_sd(m + i * k + j);
        a = _mm256_fmadd_pd(mij, v[j], a);
        c = _mm256_fmadd_pd(mij, w[j], c);
      }
      if (SHIFT) {
        const __m256d bi = _mm256_broadcast_sd(b + i);
        a = _mm256_add_pd(a, bi);
        c = _mm256_add_pd(c, bi);
      }
      q0 = _mm256_fmadd_pd(a, a, q0);
      q1 = _mm256_fmadd_pd(c, c, q1);
      store4(o + i * os + t, a);
      store4(o + i * os + t + 4, c);
    }
  }
  const __m256d lim = _mm256_set1_pd(kFinite<X> * kFinite<X>);
  const __m256d bad = _mm256_cmp_pd(_mm256_add_pd(q0, q1), lim, _CMP_NLT_UQ);
  return !_mm256_testz_pd(bad, bad) |
         block_fixed<R, SHIFT, In, X>(m, k, in, is, b, t, n, o, os);
}
#endif

// any block size: the same operations in the same order, one output row at a time
template <bool SHIFT, typename In, typename X>
SPLATS_INLINE bool block_any(int64_t r, const double* __restrict m, int64_t k, const In* in,
                             int64_t is, const double* b, int64_t n, X* o, int64_t os,
                             double* __restrict acc) {
  int64_t bad = 0;
  for (int64_t i = 0; i < r; ++i) {
    const double* mi = m + i * k;
    for (int64_t t = 0; t < n; ++t)
      acc[t] = std::fma(mi[0], static_cast<double>(in[t]), 0.0);
    for (int64_t j = 1; j < r; ++j) {
      const double mj = mi[j];
      const In* ij = in + j * is;
      for (int64_t t = 0; t < n; ++t) acc[t] = std::fma(mj, static_cast<double>(ij[t]), acc[t]);
    }
    const double bi = SHIFT ? b[i] : 0.0;
    X* oi = o + i * os;
    for (int64_t t = 0; t < n; ++t) {
      const double a = SHIFT ? acc[t] + bi : acc[t];
      bad |= !(std::fabs(a) < kFinite<X>);
      oi[t] = static_cast<X>(a);
    }
  }
  return bad;
}

// block sizes with a register kernel (block_any reads its input after writing some
// outputs, so it runs on the tile only)
constexpr bool fixed(int64_t r) { return r == 1 || r == 3 || r == 4 || r == 5 || r == 7 || r == 9; }

template <bool SHIFT, bool AVX, typename In, typename X>
SPLATS_INLINE bool block(int64_t r, const double* m, int64_t k, const In* in, int64_t is,
                         const double* b, int64_t n, X* o, int64_t os, double* acc) {
#ifdef SPLATS_AVX2
#define SPLATS_CASE(R)                                                          \
  case R:                                                                       \
    if constexpr (AVX) return block_avx2<R, SHIFT, In, X>(m, k, in, is, b, n, o, os); \
    return block_fixed<R, SHIFT, In, X>(m, k, in, is, b, 0, n, o, os);
#else
#define SPLATS_CASE(R) \
  case R: return block_fixed<R, SHIFT, In, X>(m, k, in, is, b, 0, n, o, os);
#endif
  switch (r) {
    SPLATS_CASE(1)
    SPLATS_CASE(3)
    SPLATS_CASE(4)
    SPLATS_CASE(5)
    SPLATS_CASE(7)
    SPLATS_CASE(9)
    default: return block_any<SHIFT, In, X>(r, m, k, in, is, b, n, o, os, acc);
  }
#undef SPLATS_CASE
}

// first row t < n of r columns o[c·os + t] with a non-finite value, or -1 (rare path)
template <typename X>
int64_t first_bad(const X* o, int64_t os, int64_t r, int64_t n) {
  for (int64_t t = 0; t < n; ++t)
    for (int64_t c = 0; c < r; ++c)
      if (!std::isfinite(o[c * os + t])) return t;
  return -1;
}

// columns [c0, c0 + r) of rows [r0, r0 + n) (n <= T) into the (r, TB) float64 buffer
template <typename X>
SPLATS_INLINE void load(const X* x, const Strides& st, int64_t r0, int64_t n, int64_t c0,
                        int64_t r, double* __restrict buf) {
  const X* xs = x + r0 * st.xr + c0 * st.xc;
  if (st.xr == 1) {                         // batch last: each column contiguous
    for (int64_t c = 0; c < r; ++c) {
      const X* p = xs + c * st.xc;
      for (int64_t t = 0; t < n; ++t) buf[c * TB + t] = static_cast<double>(p[t]);
    }
  } else if (st.xc == 1) {                  // rows contiguous
    for (int64_t t = 0; t < n; ++t)
      for (int64_t c = 0; c < r; ++c) buf[c * TB + t] = static_cast<double>(xs[t * st.xr + c]);
  } else {
    for (int64_t c = 0; c < r; ++c)
      for (int64_t t = 0; t < n; ++t)
        buf[c * TB + t] = static_cast<double>(xs[c * st.xc + t * st.xr]);
  }
}

// the (r, TO) tile ob into columns [c0, c0 + r) of rows [r0, r0 + n) of out
template <typename X>
SPLATS_INLINE void store(const X* __restrict ob, const Strides& st, int64_t r0, int64_t n,
                         int64_t c0, int64_t r, X* out) {
  X* os = out + r0 * st.orow + c0 * st.oc;
  if (st.orow == 1) {
    for (int64_t c = 0; c < r; ++c) std::memcpy(os + c * st.oc, ob + c * TO, sizeof(X) * n);
  } else if (st.oc == 1) {
    for (int64_t t = 0; t < n; ++t)
      for (int64_t c = 0; c < r; ++c) os[t * st.orow + c] = ob[c * TO + t];
  } else {
    for (int64_t c = 0; c < r; ++c)
      for (int64_t t = 0; t < n; ++t) os[c * st.oc + t * st.orow] = ob[c * TO + t];
  }
}

// rows [a, b) (at most C); first bad row or -1. Batch last in and out (`direct`): one
// block of one group at a time, straight from the input columns to the output columns (a
// few long column streams, not groups·k short ones; in place is safe: a row's r inputs are
// all read before its r outputs are written). Other layouts: a tile of T whole rows at a
// time through the float64 buffer (column by column) and the output tile ob.
template <bool SHIFT, bool AVX, typename X>
SPLATS_INLINE int64_t rows(const Map& mp, const X* x, X* out, const Strides& st, bool direct,
                           int64_t a, int64_t b, double* buf, X* ob, double* acc) {
  int64_t bad = -1;
  auto note = [&](const X* o, int64_t os, int64_t r, int64_t r0, int64_t n) {
    const int64_t e = first_bad(o, os, r, n);
    if (e >= 0 && (bad < 0 || r0 + e < bad)) bad = r0 + e;
  };
  const int64_t cols = mp.groups * mp.k;
  for (int64_t r0 = a; r0 < b; r0 += direct ? b - a : T) {
    const int64_t n = direct ? b - a : std::min(T, b - r0);
    if (!direct) load(x, st, r0, n, 0, cols, buf);
    for (int64_t g = 0; g < mp.groups; ++g) {
      for (int64_t q = 0, s = 0; q < mp.nblocks; s += mp.sizes[q++]) {
        const int64_t r = mp.sizes[q], c0 = g * mp.k + s;
        const double* m = mp.M + s * mp.k + s;
        const double* sh = SHIFT ? mp.b + s : nullptr;
        if (direct) {
          X* o = out + r0 + c0 * st.oc;
          if (block<SHIFT, AVX, X, X>(r, m, mp.k, x + r0 + c0 * st.xc, st.xc, sh, n, o, st.oc,
                                      acc))
            note(o, st.oc, r, r0, n);
        } else if (block<SHIFT, AVX, double, X>(r, m, mp.k, buf + c0 * TB, TB, sh, n,
                                                ob + c0 * TO, TO, acc)) {
          note(ob + c0 * TO, TO, r, r0, n);
        }
      }
    }
    if (!direct) store(ob, st, r0, n, 0, cols, out);
  }
  return bad;
}

// chunks [q0, q1) of `chunk` rows each (of N); first bad row or -1 (stops at the first
// chunk that has one)
template <bool SHIFT, bool AVX, typename X>
SPLATS_INLINE int64_t chunks(const Map& mp, const X* x, X* out, const Strides& st, bool direct,
                             int64_t N, int64_t chunk, int64_t q0, int64_t q1) {
  const size_t cols = direct ? 0 : static_cast<size_t>(mp.groups * mp.k);
  std::vector<double> buf(cols * TB + T);  // the tile + acc
  std::vector<X> ob(cols * TO);
  for (int64_t q = q0; q < q1; ++q) {
    const int64_t bad = rows<SHIFT, AVX, X>(mp, x, out, st, direct, q * chunk,
                                            std::min(N, (q + 1) * chunk), buf.data(),
                                            ob.data(), buf.data() + cols * TB);
    if (bad >= 0) return bad;
  }
  return -1;
}

template <typename X>
int64_t run_plain(const Map& mp, const X* x, X* out, const Strides& st, bool direct,
                  int64_t N, int64_t chunk, int64_t q0, int64_t q1) {
  return mp.b ? chunks<true, false, X>(mp, x, out, st, direct, N, chunk, q0, q1)
              : chunks<false, false, X>(mp, x, out, st, direct, N, chunk, q0, q1);
}
#ifdef SPLATS_AVX2
// AVX2 + FMA build of the same code: wider vectors, the same IEEE operations
template <typename X>
__attribute__((target("avx2,fma"))) int64_t run_avx2(const Map& mp, const X* x, X* out,
                                                     const Strides& st, bool direct,
                                                     int64_t N, int64_t chunk, int64_t q0,
                                                     int64_t q1) {
  return mp.b ? chunks<true, true, X>(mp, x, out, st, direct, N, chunk, q0, q1)
              : chunks<false, true, X>(mp, x, out, st, direct, N, chunk, q0, q1);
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
  static const bool avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#endif
  // batch last in and out, register kernels for every block: straight through, in chunks
  // of C rows; else tiles of T whole rows
  bool direct = st.xr == 1 && st.orow == 1;
  for (const int64_t r : sizes) direct = direct && fixed(r);
  const int64_t chunk = direct ? C : T;
  const int64_t nchunks = (N + chunk - 1) / chunk;
  // grain: about 2^16 values per task, so small inputs stay on the calling thread
  const int64_t grain = std::max<int64_t>(1, (int64_t(1) << 16) / (chunk * groups * k));
  std::atomic<int64_t> first{-1};
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "splats_affine", [&] {
    const scalar_t* xv = x.data_ptr<scalar_t>();
    scalar_t* ov = out.data_ptr<scalar_t>();
    at::parallel_for(0, nchunks, grain, [&](int64_t q0, int64_t q1) {
#ifdef SPLATS_AVX2
      const int64_t bad = avx2 ? run_avx2<scalar_t>(mp, xv, ov, st, direct, N, chunk, q0, q1)
                               : run_plain<scalar_t>(mp, xv, ov, st, direct, N, chunk, q0, q1);
#else
      const int64_t bad = run_plain<scalar_t>(mp, xv, ov, st, direct, N, chunk, q0, q1);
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
