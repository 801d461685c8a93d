// Fused CPU kernels of torch_sh.rotation: real Wigner-D band blocks by the Ivanic–Ruedenberg
// recursion (real orthonormal SH, no Condon–Shortley phase, flat index l(l+1)+m, z up), and
// their application to coefficients (..., C, K) without storing them.
//
// Same algorithm and rounding steps as the eager low-l path (torch_sh/rotation.py):
//   * band 1: D_1[i, j] = R[p(i), p(j)], p = (y, z, x), in float64; checked (margin
//     min(atol − max|XᵀX − I|, det X), NaN propagating) and projected onto SO(3) by two Newton
//     polar steps X ← (X + cof(X)/det X)/2, then cast to the compute dtype;
//   * band l ≥ 2 from D_{l-1} (k = 2l−1 rows and columns) by the three row mixings
//       Q_0[m] = u D[m],  Q_1[m] = c1 D[m−1] + c2 D[m+1],  Q_{-1}[m] = c3 D[1−m] + c4 D[−1−m]
//     (_ir_table's constants, the reflected rows read from D_{l-1} reversed), then
//       D_l[:, n] = Σ_i D_1[i, 0] s(n) Q_i[:, n]              (|n| < l, i = −1, 0, 1)
//       D_l[:, −l] = Σ_i (ep_i Q_i[:, 1−l] + em_i Q_i[:, l−1])
//       D_l[:, +l] = Σ_i (ep_i Q_i[:, l−1] − em_i Q_i[:, 1−l]),  ep_i, em_i = D_1[i, ±1] s_edge;
//     where eager uses addcmul, torch's vectorised CPU kernels fuse a multiply-add, so this
//     file does too unless torch runs its DEFAULT (non-FMA) kernels;
//   * rotate: D(Rᵀ) by the same recursion, y[m] = Σ_m' D(Rᵀ)[m', m] x[m'] summed over m' in
//     order (eager's _rotate_fused), one rotation per output row.
// Rotations are processed in blocks of P lanes (structure of arrays, every step a vector
// operation over lanes), rows of D_{l-1} padded by two zero rows on each side so that every
// row takes the same five products. One at::parallel_for per call.
// Loaded by torch_sh/_fused.py (family "rotation").

#include <ATen/ATen.h>
#include <ATen/MemoryOverlap.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <vector>

#include "common.h"

#define ROT_INLINE TSH_INLINE
#ifdef TSH_AVX2_VARIANT
#define ROT_AVX2_VARIANT 1
#define ROT_AVX2 TSH_AVX2
#endif

namespace {

constexpr int P = 8;          // lanes (rotations) per block
constexpr int kMaxL = 64;     // the recursion serves l <= 48 (blocks) and 16 (rotate)
constexpr int kPerm[3] = {1, 2, 0};
#define LANES for (int p = 0; p < P; ++p)

template <bool F, typename T>
ROT_INLINE T madd(T a, T b, T c) {  // a·b + c, fused (one rounding) when F
  if constexpr (F) return std::fma(a, b, c);
  else return a * b + c;
}

// _ir_table(l) in double, cast to T: per row m = −l … l (index m + l) the five row
// coefficients, zero where eager's row slice leaves the product out; s per inner column.
template <typename T>
struct Band {
  std::vector<T> u, c1, c2, c3, c4, s;
  T edge;
};

template <typename T>
struct Tables {
  std::vector<Band<T>> band;  // index l (entries 0, 1 unused)

  explicit Tables(int L) : band(L + 1) {
    for (int l = 2; l <= L; ++l) {
      const int r = 2 * l + 1, k = 2 * l - 1;
      std::vector<double> u(r, 0), c1(r, 0), c2(r, 0), c3(r, 0), c4(r, 0);
      for (int m = -l; m <= l; ++m) {
        const int am = std::abs(m), j = m + l;
        const double d0 = m == 0, d1 = am == 1;
        const double v = 0.5 * std::sqrt((1 + d0) * (l + am - 1) * (l + am)) * (1 - 2 * d0);
        const double w = -0.5 * std::sqrt(double(std::max(l - am - 1, 0)) * (l - am)) * (1 - d0);
        u[j] = std::sqrt(double(l + m) * (l - m));
        if (m == 0) {
          c2[j] = c4[j] = v;
        } else if (m > 0) {
          c1[j] = v * std::sqrt(1 + d1);
          c3[j] = -v * (1 - d1);
          c2[j] = c4[j] = w;
        } else {
          c2[j] = v * (1 - d1);
          c4[j] = v * std::sqrt(1 + d1);
          c1[j] = w;
          c3[j] = -w;
        }
      }
      Band<T>& b = band[l];
      b.u.assign(r, 0); b.c1.assign(r, 0); b.c2.assign(r, 0); b.c3.assign(r, 0);
      b.c4.assign(r, 0); b.s.assign(k, 0);
      for (int j = 0; j < r; ++j) {
        if (j >= 1 && j <= r - 2) b.u[j] = T(u[j]);
        if (j >= 2) { b.c1[j] = T(c1[j]); b.c3[j] = T(c3[j]); }
        if (j < k) { b.c2[j] = T(c2[j]); b.c4[j] = T(c4[j]); }
      }
      for (int c = 0; c < k; ++c) {
        const double n = c - (l - 1);
        b.s[c] = T(1.0 / std::sqrt((l + n) * (l - n)));
      }
      b.edge = T(1.0 / std::sqrt(2.0 * l * (2.0 * l - 1)));
    }
  }
};

template <typename T>
std::shared_ptr<const Tables<T>> tables(int L) {  // built once per (dtype, l_max)
  static std::mutex mutex;
  static std::map<int, std::shared_ptr<const Tables<T>>> cache;
  std::lock_guard<std::mutex> guard(mutex);
  auto& slot = cache[L];
  if (!slot) slot = std::make_shared<const Tables<T>>(L);
  return slot;
}

// Cofactor rows c[i] = X[i+1] × X[i+2] and det X = X[0]·c[0] of 3×3 lanes X[3i+j][p]
// (torch's cross kernel fuses a·b − c·d as fma(a, b, −c·d)).
template <bool F>
ROT_INLINE void cof_det(const double (*X)[P], double (*c)[P], double* det) {
  for (int i = 0; i < 3; ++i) {
    const double(*a)[P] = X + 3 * ((i + 1) % 3);
    const double(*b)[P] = X + 3 * ((i + 2) % 3);
    LANES {
      c[3 * i][p] = madd<F>(a[1][p], b[2][p], -(a[2][p] * b[1][p]));
      c[3 * i + 1][p] = madd<F>(a[2][p], b[0][p], -(a[0][p] * b[2][p]));
      c[3 * i + 2][p] = madd<F>(a[0][p], b[1][p], -(a[1][p] * b[0][p]));
    }
  }
  LANES det[p] = (X[0][p] * c[0][p] + X[1][p] * c[1][p]) + X[2][p] * c[2][p];
}

// Band 1 of the n <= P rotations at R (row-major 3×3 each): d1[3i+j][p] in T, of Rᵀ with
// `transpose`; returns the block's margin (min over its rotations, NaN if any is NaN).
template <bool F, typename TI, typename T>
ROT_INLINE double band1(const TI* R, int n, bool transpose, double atol, T (*d1)[P]) {
  double X[9][P], c[9][P], det[P];
  for (int e = 0; e < 9; ++e) {
    const int src = 3 * kPerm[e / 3] + kPerm[e % 3];
    for (int p = 0; p < n; ++p) X[e][p] = double(R[9 * p + src]);
    for (int p = n; p < P; ++p) X[e][p] = (e % 4 == 0) ? 1.0 : 0.0;  // identity
  }
  cof_det<F>(X, c, det);
  double margin = std::numeric_limits<double>::infinity();
  bool nan = false;
  for (int p = 0; p < n; ++p) {
    double err = 0;
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) {
        double g = (X[a][p] * X[b][p] + X[3 + a][p] * X[3 + b][p]) + X[6 + a][p] * X[6 + b][p];
        if (a == b) g -= 1;
        g = std::abs(g);
        if (g != g) nan = true;
        err = std::max(err, g);
      }
    const double e = atol - err, m = std::min(e, det[p]);
    if (e != e || det[p] != det[p]) nan = true;
    margin = std::min(margin, m);
  }
  for (int step = 0; step < 2; ++step) {
    if (step) cof_det<F>(X, c, det);
    for (int e = 0; e < 9; ++e) LANES X[e][p] = 0.5 * (X[e][p] + c[e][p] / det[p]);
  }
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) LANES d1[3 * i + j][p] = T(transpose ? X[3 * j + i][p] : X[3 * i + j][p]);
  return nan ? std::numeric_limits<double>::quiet_NaN() : margin;
}

// Per-thread scratch: two padded band buffers (rows −2 … r+1 of stride r·P) and W.
template <typename T>
struct Work {
  std::vector<T> buf[2], W;
  explicit Work(int L) {
    const size_t n = size_t(2 * L + 5) * (2 * L + 1) * P;
    buf[0].assign(n, T(0));
    buf[1].assign(n, T(0));
    W.assign(size_t(3) * (2 * L + 1) * P, T(0));
  }
  // row 0 of band l's block in buffer l % 2 (rows −2, −1, r, r+1 are zero pads)
  T* rows(int l) { return buf[l % 2].data() + 2 * size_t(2 * l + 1) * P; }
};

// Band 1 into its padded buffer.
template <typename T>
ROT_INLINE void put_band1(Work<T>& w, const T (*d1)[P]) {
  T* D = w.rows(1);
  std::fill(D - 2 * 3 * P, D, T(0));
  std::fill(D + 9 * P, D + 11 * P, T(0));
  for (int e = 0; e < 9; ++e) LANES D[e * P + p] = d1[e][p];
}

// One row of band l (GCC honours __restrict on parameters only): a_j = D_{l-1}[row − j],
// f_j = D_{l-1} reversed [row − j] (zero-padded rows), mixed into the three rows
//   Q_0 = u a_1,  Q_1 = c1 a_2 + c2 a_0,  Q_-1 = c3 f_2 + c4 f_0
// (Q_0[m] = u D[m], Q_1[m] = c1 D[m−1] + c2 D[m+1], Q_-1[m] = c3 D[1−m] + c4 D[−1−m]), then
// the inner columns D_l[row, 1 … r−2] = W_-1 Q_-1 + W_0 Q_0 + W_1 Q_1 (eager's mul, addcmul,
// addcmul) over the n = k·P values of the row, and the two boundary columns n = ∓l from the
// first and last columns of Q_i (eager's ep·first + em·last summed over i).
template <bool F, typename T>
ROT_INLINE T mix(T C, T x, T D, T y) { return madd<F>(C, x, D * y); }

template <bool F, typename T>
ROT_INLINE void band_row(const T* __restrict a0, const T* __restrict a1, const T* __restrict a2,
                         const T* __restrict f0, const T* __restrict f2, T U, T C1, T C2,
                         T C3, T C4, const T* __restrict W0, const T* __restrict W1,
                         const T* __restrict W2, const T* __restrict ep,
                         const T* __restrict em, int64_t n, T* __restrict d) {
  for (int64_t o = 0; o < n; ++o) {
    const T q1 = U * a1[o], q2 = mix<F>(C1, a2[o], C2, a0[o]), q0 = mix<F>(C3, f2[o], C4, f0[o]);
    d[P + o] = madd<F>(W2[o], q2, madd<F>(W1[o], q1, W0[o] * q0));
  }
  const int64_t z = n - P;
  LANES {
    const T fq1 = U * a1[p], fq2 = mix<F>(C1, a2[p], C2, a0[p]);
    const T fq0 = mix<F>(C3, f2[p], C4, f0[p]);
    const T lq1 = U * a1[z + p], lq2 = mix<F>(C1, a2[z + p], C2, a0[z + p]);
    const T lq0 = mix<F>(C3, f2[z + p], C4, f0[z + p]);
    d[p] = ((ep[p] * fq0 + em[p] * lq0) + (ep[P + p] * fq1 + em[P + p] * lq1)) +
           (ep[2 * P + p] * fq2 + em[2 * P + p] * lq2);
    d[n + P + p] = ((ep[p] * lq0 - em[p] * fq0) + (ep[P + p] * lq1 - em[P + p] * fq1)) +
                   (ep[2 * P + p] * lq2 - em[2 * P + p] * fq2);
  }
}

// Band l (>= 2) from band l−1 in the other buffer: D[row][col][p] with row stride r·P.
template <bool F, typename T>
ROT_INLINE void band_step(const Band<T>& b, int l, const T (*d1)[P], Work<T>& w) {
  const int r = 2 * l + 1, k = 2 * l - 1;
  const T* pv = w.rows(l - 1);
  T* D = w.rows(l);
  T* W = w.W.data();
  const int64_t ks = int64_t(k) * P, rs = int64_t(r) * P;
  std::fill(D - 2 * rs, D, T(0));
  std::fill(D + r * rs, D + (r + 2) * rs, T(0));
  for (int i = 0; i < 3; ++i)
    for (int c = 0; c < k; ++c) LANES W[(i * k + c) * P + p] = d1[3 * i + 1][p] * b.s[c];
  T ep[3 * P], em[3 * P];
  for (int i = 0; i < 3; ++i) LANES {
    ep[i * P + p] = d1[3 * i + 2][p] * b.edge;
    em[i * P + p] = d1[3 * i][p] * b.edge;
  }
  for (int row = 0; row < r; ++row)
    band_row<F, T>(pv + row * ks, pv + (row - 1) * ks, pv + (row - 2) * ks,
                   pv + (k - 1 - row) * ks, pv + (k + 1 - row) * ks, b.u[row], b.c1[row],
                   b.c2[row], b.c3[row], b.c4[row], W, W + ks, W + 2 * ks, ep, em, ks,
                   D + row * rs);
}

// Lanes ↔ rows: o[p·stride + e] = s[e·P + p] (e < width, p < n), and back (missing lanes
// zero). Full blocks on AVX2 go by 4×4 (double) or 8×8 (float) register tiles.
template <typename TI, typename T>
ROT_INLINE void lanes_to_rows(const T* __restrict s, int64_t width, TI* __restrict o,
                              int64_t stride, int n) {
  for (int p = 0; p < n; ++p)
    for (int64_t e = 0; e < width; ++e) o[p * stride + e] = TI(s[e * P + p]);
}

template <typename TI, typename T>
ROT_INLINE void rows_to_lanes(const TI* __restrict x, int64_t stride, int64_t width,
                              T* __restrict s, int n) {
  for (int64_t e = 0; e < width; ++e) {
    for (int p = 0; p < n; ++p) s[e * P + p] = T(x[p * stride + e]);
    for (int p = n; p < P; ++p) s[e * P + p] = T(0);
  }
}

#ifdef ROT_AVX2_VARIANT
using torch_sh_kernels::transpose4;
using torch_sh_kernels::transpose8;

ROT_AVX2 inline void put4(double* o, __m256d v) { _mm256_storeu_pd(o, v); }
ROT_AVX2 inline void put4(float* o, __m256d v) { _mm_storeu_ps(o, _mm256_cvtpd_ps(v)); }
ROT_AVX2 inline __m256d get4(const double* x) { return _mm256_loadu_pd(x); }
ROT_AVX2 inline __m256d get4(const float* x) { return _mm256_cvtps_pd(_mm_loadu_ps(x)); }

template <typename TI>
ROT_AVX2 inline void lanes_to_rows_avx2(const double* s, int64_t width, TI* o, int64_t stride) {
  int64_t e0 = 0;
  for (; e0 + 4 <= width; e0 += 4)
    for (int p0 = 0; p0 < P; p0 += 4) {
      __m256d r[4];
      for (int i = 0; i < 4; ++i) r[i] = _mm256_loadu_pd(s + (e0 + i) * P + p0);
      transpose4(r);
      for (int j = 0; j < 4; ++j) put4(o + (p0 + j) * stride + e0, r[j]);
    }
  for (int p = 0; p < P; ++p)
    for (int64_t e = e0; e < width; ++e) o[p * stride + e] = TI(s[e * P + p]);
}

ROT_AVX2 inline void lanes_to_rows_avx2(const float* s, int64_t width, float* o, int64_t stride) {
  static_assert(P == 8, "8×8 float tiles");
  int64_t e0 = 0;
  for (; e0 + 8 <= width; e0 += 8) {
    __m256 r[8];
    for (int i = 0; i < 8; ++i) r[i] = _mm256_loadu_ps(s + (e0 + i) * P);
    transpose8(r);
    for (int j = 0; j < 8; ++j) _mm256_storeu_ps(o + j * stride + e0, r[j]);
  }
  for (int p = 0; p < P; ++p)
    for (int64_t e = e0; e < width; ++e) o[p * stride + e] = s[e * P + p];
}

template <typename TI>
ROT_AVX2 inline void rows_to_lanes_avx2(const TI* x, int64_t stride, int64_t width, double* s) {
  int64_t e0 = 0;
  for (; e0 + 4 <= width; e0 += 4)
    for (int p0 = 0; p0 < P; p0 += 4) {
      __m256d r[4];
      for (int j = 0; j < 4; ++j) r[j] = get4(x + (p0 + j) * stride + e0);
      transpose4(r);
      for (int i = 0; i < 4; ++i) _mm256_storeu_pd(s + (e0 + i) * P + p0, r[i]);
    }
  for (int64_t e = e0; e < width; ++e)
    for (int p = 0; p < P; ++p) s[e * P + p] = double(x[p * stride + e]);
}

ROT_AVX2 inline void rows_to_lanes_avx2(const float* x, int64_t stride, int64_t width, float* s) {
  int64_t e0 = 0;
  for (; e0 + 8 <= width; e0 += 8) {
    __m256 r[8];
    for (int j = 0; j < 8; ++j) r[j] = _mm256_loadu_ps(x + j * stride + e0);
    transpose8(r);
    for (int i = 0; i < 8; ++i) _mm256_storeu_ps(s + (e0 + i) * P, r[i]);
  }
  for (int64_t e = e0; e < width; ++e)
    for (int p = 0; p < P; ++p) s[e * P + p] = x[p * stride + e];
}
#endif

template <bool F, typename TI, typename T>
ROT_INLINE void store_lanes(const T* s, int64_t width, TI* o, int64_t stride, int n) {
#ifdef ROT_AVX2_VARIANT
  if constexpr (F) {
    if (n == P) return lanes_to_rows_avx2(s, width, o, stride);
  }
#endif
  lanes_to_rows(s, width, o, stride, n);
}

template <bool F, typename TI, typename T>
ROT_INLINE void load_lanes(const TI* x, int64_t stride, int64_t width, T* s, int n) {
#ifdef ROT_AVX2_VARIANT
  if constexpr (F) {
    if (n == P) return rows_to_lanes_avx2(x, stride, width, s);
  }
#endif
  rows_to_lanes(x, stride, width, s, n);
}

// Blocks of rotations [b0·P, b1·P) ∩ [0, N): out[l] (N, r, r) in TI.
template <bool F, typename TI, typename T>
ROT_INLINE double blocks_any(const Tables<T>& t, int L, const TI* R, int64_t N, bool transpose,
                  double atol, TI* const* out, int64_t b0, int64_t b1) {
  Work<T> w(std::max(L, 1));
  T d1[9][P];
  double margin = std::numeric_limits<double>::infinity();
  bool nan = false;
  for (int64_t blk = b0; blk < b1; ++blk) {
    const int64_t i0 = blk * P;
    const int n = int(std::min<int64_t>(P, N - i0));
    const double m = band1<F, TI, T>(R + 9 * i0, n, transpose, atol, d1);
    if (m != m) nan = true;
    else margin = std::min(margin, m);
    for (int p = 0; p < n; ++p) out[0][i0 + p] = TI(1);
    if (L == 0) continue;
    for (int p = 0; p < n; ++p)
      for (int e = 0; e < 9; ++e) out[1][9 * (i0 + p) + e] = TI(d1[e][p]);
    put_band1(w, d1);
    for (int l = 2; l <= L; ++l) {
      band_step<F, T>(t.band[l], l, d1, w);
      const int64_t rr = (2 * l + 1) * (2 * l + 1);
      store_lanes<F, TI, T>(w.rows(l), rr, out[l] + rr * i0, rr, n);
    }
  }
  return nan ? std::numeric_limits<double>::quiet_NaN() : margin;
}

// y[c][j0 + m][p] = Σ_m' Dt[m'][m][p] x[c][j0 + m'][p] for band l (Dt = D(Rᵀ), row stride
// r·P), summed over m' in order as eager's torch.sum (products not fused).
template <typename T>
ROT_INLINE void apply_band(const T* __restrict Dt, int r, int C, int K, int j0,
                           const T* __restrict x, T* __restrict y) {
  const int64_t rs = int64_t(r) * P;
  for (int c = 0; c < C; ++c) {
    const T* __restrict xc = x + (int64_t(c) * K + j0) * P;
    T* __restrict yc = y + (int64_t(c) * K + j0) * P;
    for (int m = 0; m < r; ++m) {
      const T* __restrict d = Dt + int64_t(m) * P;
      T acc[P];
      LANES acc[p] = d[p] * xc[p];
      for (int mp = 1; mp < r; ++mp) LANES acc[p] = acc[p] + d[mp * rs + p] * xc[mp * P + p];
      LANES yc[m * P + p] = acc[p];
    }
  }
}

// rotate for blocks [b0, b1): coeffs x (Nc, C, K) with Nc ∈ {1, N}, out (N, C, K), in TI.
template <bool F, typename TI, typename T>
ROT_INLINE double rotate_any(const Tables<T>& t, int L, const TI* R, int64_t N, const TI* x, bool shared,
                  int C, double atol, TI* out, int64_t b0, int64_t b1) {
  const int K = (L + 1) * (L + 1);
  Work<T> w(std::max(L, 1));
  std::vector<T> xs(size_t(C) * K * P), ys(size_t(C) * K * P);
  T d1[9][P];
  double margin = std::numeric_limits<double>::infinity();
  bool nan = false;
  const int64_t CK = int64_t(C) * K;
  if (shared)
    for (int64_t e = 0; e < CK; ++e) LANES xs[e * P + p] = T(x[e]);
  for (int64_t blk = b0; blk < b1; ++blk) {
    const int64_t i0 = blk * P;
    const int n = int(std::min<int64_t>(P, N - i0));
    const double m = band1<F, TI, T>(R + 9 * i0, n, true, atol, d1);
    if (m != m) nan = true;
    else margin = std::min(margin, m);
    if (!shared) load_lanes<F, TI, T>(x + CK * i0, CK, CK, xs.data(), n);
    T one[P];
    LANES one[p] = T(1);
    apply_band(one, 1, C, K, 0, xs.data(), ys.data());
    if (L >= 1) {
      put_band1(w, d1);
      apply_band(w.rows(1), 3, C, K, 1, xs.data(), ys.data());
    }
    for (int l = 2; l <= L; ++l) {
      band_step<F, T>(t.band[l], l, d1, w);
      apply_band(w.rows(l), 2 * l + 1, C, K, l * l, xs.data(), ys.data());
    }
    store_lanes<F, TI, T>(ys.data(), CK, out + CK * i0, CK, n);
  }
  return nan ? std::numeric_limits<double>::quiet_NaN() : margin;
}

// Two builds of each kernel: with fused multiply-adds on AVX2+FMA CPUs where torch's own
// vectorised kernels use them (so values match the eager path), plain otherwise.
#ifdef ROT_AVX2_VARIANT
template <typename TI, typename T>
ROT_AVX2 double blocks_fma(const Tables<T>& t, int L, const TI* R, int64_t N, bool tr,
                           double atol, TI* const* out, int64_t b0, int64_t b1) {
  return blocks_any<true, TI, T>(t, L, R, N, tr, atol, out, b0, b1);
}
template <typename TI, typename T>
ROT_AVX2 double rotate_fma(const Tables<T>& t, int L, const TI* R, int64_t N, const TI* x,
                           bool shared, int C, double atol, TI* out, int64_t b0, int64_t b1) {
  return rotate_any<true, TI, T>(t, L, R, N, x, shared, C, atol, out, b0, b1);
}
#endif
template <typename TI, typename T>
double blocks_plain(const Tables<T>& t, int L, const TI* R, int64_t N, bool tr, double atol,
                    TI* const* out, int64_t b0, int64_t b1) {
  return blocks_any<false, TI, T>(t, L, R, N, tr, atol, out, b0, b1);
}
template <typename TI, typename T>
double rotate_plain(const Tables<T>& t, int L, const TI* R, int64_t N, const TI* x,
                    bool shared, int C, double atol, TI* out, int64_t b0, int64_t b1) {
  return rotate_any<false, TI, T>(t, L, R, N, x, shared, C, atol, out, b0, b1);
}

bool use_fma() {
  static const bool fma = [] {
#ifdef ROT_AVX2_VARIANT
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
           at::get_cpu_capability() != "DEFAULT";
#else
    return false;
#endif
  }();
  return fma;
}

// One fork/join per call: as many tasks as threads (fewer for small inputs), each taking
// chunks of blocks from a shared counter until none is left, so that a thread slowed by a
// competing process takes fewer chunks instead of holding the others at the join. A task
// is worth about 2^18 output values (≈ 0.2 ms): below that one thread does it all, since
// on a busy machine a fork/join can wait milliseconds for a descheduled thread. Returns
// the smallest margin of all chunks (NaN if any is NaN).
template <typename Fn>
double parallel_blocks(int64_t nblocks, int64_t values_per_rotation, const Fn& fn) {
  const int64_t grain = std::max<int64_t>(1, (int64_t(1) << 18) / (P * values_per_rotation));
  const int64_t tasks = std::min<int64_t>(at::get_num_threads(), nblocks / grain);
  if (tasks <= 1) return fn(0, nblocks);
  const int64_t chunk = std::max<int64_t>(grain, nblocks / (16 * tasks));
  std::atomic<int64_t> next{0};
  std::mutex mutex;
  double margin = std::numeric_limits<double>::infinity();
  at::parallel_for(0, tasks, 1, [&](int64_t, int64_t) {
    for (int64_t b0; (b0 = next.fetch_add(chunk)) < nblocks;) {
      const double m = fn(b0, std::min(nblocks, b0 + chunk));
      std::lock_guard<std::mutex> guard(mutex);
      if (m != m || margin != margin) margin = std::numeric_limits<double>::quiet_NaN();
      else margin = std::min(margin, m);
    }
  });
  return margin;
}

void check_R(const at::Tensor& R, int64_t L, const char* op) {
  TORCH_CHECK(R.device().is_cpu() && R.dim() == 3 && R.size(1) == 3 && R.size(2) == 3 &&
                  R.is_contiguous(),
              op, ": expected contiguous CPU rotations of shape (N, 3, 3), got ", R.sizes());
  TORCH_CHECK(R.scalar_type() == at::kFloat || R.scalar_type() == at::kDouble, op,
              ": expected float32 or float64, got ", R.scalar_type());
  TORCH_CHECK(L >= 0 && L <= kMaxL, op, ": expected 0 <= l_max <= ", kMaxL, ", got ", L);
}

// Dispatch on (input, compute) dtype: (f32, f32), (f32, f64), (f64, f64).
template <typename Fn>
double dispatch(at::ScalarType in, at::ScalarType cdt, const char* op, const Fn& fn) {
  if (in == at::kFloat && cdt == at::kFloat) return fn(float(), float());
  if (in == at::kFloat && cdt == at::kDouble) return fn(float(), double());
  if (in == at::kDouble && cdt == at::kDouble) return fn(double(), double());
  TORCH_CHECK(false, op, ": expected (input, compute) dtypes (float32, float32), (float32, "
              "float64) or (float64, float64), got (", in, ", ", cdt, ")");
}

double rotation_blocks(const at::Tensor& R, int64_t l_max, bool transpose, double atol,
                       at::ScalarType cdt, at::TensorList out) {
  check_R(R, l_max, "rotation_blocks");
  const int64_t N = R.size(0);
  TORCH_CHECK(int64_t(out.size()) == l_max + 1, "rotation_blocks: expected ", l_max + 1,
              " output blocks, got ", out.size());
  int64_t E = 0;
  for (int64_t l = 0; l <= l_max; ++l) {
    const int64_t r = 2 * l + 1;
    E += r * r;
    TORCH_CHECK(out[l].device().is_cpu() && out[l].scalar_type() == R.scalar_type() &&
                    out[l].dim() == 3 && out[l].size(0) == N && out[l].size(1) == r &&
                    out[l].size(2) == r && out[l].is_contiguous(),
                "rotation_blocks: expected out[", l, "] to be a contiguous ", R.scalar_type(),
                " tensor of shape (", N, ", ", r, ", ", r, "), got ", out[l].scalar_type(), " ",
                out[l].sizes());
    at::assert_no_overlap(out[l], R);
  }
  if (N == 0) return std::numeric_limits<double>::infinity();
  const bool fma = use_fma();
  const int L = int(l_max);
  return dispatch(R.scalar_type(), cdt, "rotation_blocks", [&](auto ti, auto tc) {
    using TI = decltype(ti);
    using T = decltype(tc);
    const auto t = tables<T>(L);
    const TI* Rp = R.data_ptr<TI>();
    std::vector<TI*> o(L + 1);
    for (int l = 0; l <= L; ++l) o[l] = out[l].data_ptr<TI>();
    return parallel_blocks((N + P - 1) / P, E, [&](int64_t b0, int64_t b1) {
#ifdef ROT_AVX2_VARIANT
      if (fma) return blocks_fma<TI, T>(*t, L, Rp, N, transpose, atol, o.data(), b0, b1);
#endif
      return blocks_plain<TI, T>(*t, L, Rp, N, transpose, atol, o.data(), b0, b1);
    });
  });
}

double rotation_rotate(const at::Tensor& coeffs, const at::Tensor& R, double atol,
                       at::ScalarType cdt, at::Tensor out) {
  TORCH_CHECK(coeffs.dim() == 3, "rotation_rotate: expected coeffs of shape (N or 1, C, K), "
              "got ", coeffs.sizes());
  const int64_t C = coeffs.size(1), K = coeffs.size(2);
  const int64_t L = int64_t(std::lround(std::sqrt(double(K)))) - 1;
  TORCH_CHECK(K >= 1 && (L + 1) * (L + 1) == K, "rotation_rotate: expected K = (l_max+1)^2 "
              "coefficients, got K = ", K);
  check_R(R, L, "rotation_rotate");
  const int64_t N = R.size(0);
  TORCH_CHECK(coeffs.device().is_cpu() && coeffs.scalar_type() == R.scalar_type() &&
                  coeffs.is_contiguous() && (coeffs.size(0) == 1 || coeffs.size(0) == N),
              "rotation_rotate: expected contiguous ", R.scalar_type(), " coeffs of shape (1 "
              "or ", N, ", C, K), got ", coeffs.scalar_type(), " ", coeffs.sizes());
  TORCH_CHECK(out.device().is_cpu() && out.scalar_type() == R.scalar_type() && out.dim() == 3 &&
                  out.size(0) == N && out.size(1) == C && out.size(2) == K && out.is_contiguous(),
              "rotation_rotate: expected out to be a contiguous ", R.scalar_type(),
              " tensor of shape (", N, ", ", C, ", ", K, "), got ", out.scalar_type(), " ",
              out.sizes());
  at::assert_no_overlap(out, coeffs);  // blocks of out are written while coeffs is read
  at::assert_no_overlap(out, R);
  if (N == 0) return std::numeric_limits<double>::infinity();
  const bool fma = use_fma();
  const bool shared = coeffs.size(0) == 1;
  const int Li = int(L), Ci = int(C);
  int64_t E = 0;
  for (int64_t l = 0; l <= L; ++l) E += (2 * l + 1) * (2 * l + 1);
  return dispatch(R.scalar_type(), cdt, "rotation_rotate", [&](auto ti, auto tc) {
    using TI = decltype(ti);
    using T = decltype(tc);
    const auto t = tables<T>(Li);
    const TI* Rp = R.data_ptr<TI>();
    const TI* xp = coeffs.data_ptr<TI>();
    TI* op = out.data_ptr<TI>();
    return parallel_blocks((N + P - 1) / P, E + 2 * C * K, [&](int64_t b0, int64_t b1) {
#ifdef ROT_AVX2_VARIANT
      if (fma) return rotate_fma<TI, T>(*t, Li, Rp, N, xp, shared, Ci, atol, op, b0, b1);
#endif
      return rotate_plain<TI, T>(*t, Li, Rp, N, xp, shared, Ci, atol, op, b0, b1);
    });
  });
}

}  // namespace

TORCH_LIBRARY(torch_sh_rotation, m) {
  m.def("rotation_blocks(Tensor R, int l_max, bool transpose, float atol, "
        "ScalarType compute_dtype, Tensor(a!)[] out) -> float");
  m.def("rotation_rotate(Tensor coeffs, Tensor R, float atol, ScalarType compute_dtype, "
        "Tensor(a!) out) -> float");
}

TORCH_LIBRARY_IMPL(torch_sh_rotation, CPU, m) {
  m.impl("rotation_blocks", &rotation_blocks);
  m.impl("rotation_rotate", &rotation_rotate);
}
