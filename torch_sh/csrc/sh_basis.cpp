// Fused CPU kernels of torch_sh.sh_basis: real orthonormal SH (no Condon–Shortley phase,
// flat index l(l+1)+m), forward and analytic vector–Jacobian product.
//
// Same algorithm and rounding steps as the eager path (torch_sh/basis.py), so that values
// agree to the last bit or nearly:
//   * normalisation: scale by the power of two of the largest |component| (exact), divide
//     by the correctly rounded length; a zero vector gives Y00 only (r² = 0), an inf/NaN
//     component a NaN row in every l >= 1 entry;
//   * C_m + i S_m = (x + iy)^m;  Q̃_l^m = √2^[m≠0] Q̄_l^m with
//     Q̃_l^m = a_lm z Q̃_{l-1}^m − b_lm r² Q̃_{l-2}^m,  Q̃_l^l = e_l Q̃_{l-1}^{l-1};
//     Y_{l,m} = Q̃_l^m C_m, Y_{l,-m} = Q̃_l^m S_m, Y_{l,0} = Q̃_l^0;
//     where eager uses addcmul (the two subtractions above and the C/S recurrence), torch's
//     vectorised CPU kernels fuse a multiply-add, so this file does too unless torch runs
//     its DEFAULT (non-FMA) kernels;
//   * backward: ∂z Q̄_l^m = γ_lm Q̄_{l-1}^m, ∂x Q̄_l^m = −x β_lm Q̄_{l-1}^{m+1} (y alike),
//     ∂x C_m = m C_{m-1}, ∂y C_m = −m S_{m-1}, ∂x S_m = m S_{m-1}, ∂y S_m = m C_{m-1};
//     with normalisation ∂/∂v = (I − u uᵀ) ∂/∂u / |v| (0 for a zero vector).
// Points are processed in blocks of P lanes (structure of arrays, so every step is a
// vector operation over lanes); each block is then transposed into the row-major (N, K)
// output. One at::parallel_for per call (one fork/join), its threads sharing the blocks.
// Loaded by torch_sh/_fused.py (torch.utils.cpp_extension.load).

#include <ATen/ATen.h>
#include <ATen/MemoryOverlap.h>
#include <ATen/Parallel.h>
#include <ATen/Version.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <map>
#include <memory>
#include <mutex>
#include <vector>

#include "common.h"

#define SH_INLINE TSH_INLINE
#ifdef TSH_AVX2_VARIANT
#define SH_AVX2_VARIANT 1
#define SH_AVX2 TSH_AVX2
#endif

namespace {

constexpr int P = 16;  // lanes (points) per block
constexpr double kY00 = 0.28209479177387814;  // 1/√(4π)
#define LANES for (int p = 0; p < P; ++p)

// Recurrence constants, computed in double as in basis.py and cast: band l (1 … L) holds
// m = 0 … l−1 from row(l) (a triangle, L(L+1)/2 entries per table); gamma and beta (the
// backward's) only with grad. torch_sh.basis._fused_scratch_bytes counts these bytes.
template <typename T>
struct Tables {
  int L;
  std::vector<T> a, b, gamma, beta, edge;
  static size_t row(int l) { return static_cast<size_t>(l) * (l - 1) / 2; }

  Tables(int L_, bool grad) : L(L_) {
    const size_t n = row(L + 1);
    a.assign(n, 0); b.assign(n, 0); edge.assign(L + 1, 0);
    if (grad) { gamma.assign(n, 0); beta.assign(n, 0); }
    for (int l = 1; l <= L; ++l) {
      const double c = (2.0 * l + 1) / (2.0 * l - 1), l2 = double(l) * l;
      const size_t r = row(l);
      for (int m = 0; m < l; ++m) {
        const double m2 = double(m) * m;
        a[r + m] = T(std::sqrt((4.0 * l2 - 1) / (l2 - m2)));
        if (m <= l - 2) {
          const double num = ((l - 1.0) * (l - 1.0) - m2) * (2.0 * l + 1);
          b[r + m] = T(std::sqrt(num / ((2.0 * l - 3) * (l2 - m2))));
        }
        if (!grad) continue;
        if (m <= l - 2) {
          const double bt = std::sqrt(c * (l - m) * (l - m - 1));
          beta[r + m] = T(m == 0 ? bt / std::sqrt(2.0) : bt);  // Q̃_{l-1}^1 holds a √2
        }
        gamma[r + m] = T(std::sqrt(c * (l - m) * (l + m)));
      }
      const double e = std::sqrt((2.0 * l + 1) / (2.0 * l));
      edge[l] = T(l == 1 ? e * std::sqrt(2.0) : e);  // band 0 → 1 gains the √2 of m ≠ 0
    }
  }
  size_t bytes() const {
    return sizeof(T) * (a.size() + b.size() + gamma.size() + beta.size() + edge.size());
  }
};

// Tables of recent orders, kCacheBytes in all (all dropped when a new one would pass it, so
// a sweep over orders keeps a bounded set); larger tables are built per call (≈ 30 ms at
// l_max = 3000) and freed with it.
constexpr size_t kCacheBytes = size_t(32) << 20;

template <typename T>
std::shared_ptr<const Tables<T>> tables(int L, bool grad) {
  static std::mutex mutex;
  static std::map<std::pair<int, bool>, std::shared_ptr<const Tables<T>>> cache;
  static size_t total = 0;
  const std::pair<int, bool> key{L, grad};
  {
    std::lock_guard<std::mutex> guard(mutex);
    const auto it = cache.find(key);
    if (it != cache.end()) return it->second;
  }
  auto t = std::make_shared<const Tables<T>>(L, grad);
  const size_t nb = t->bytes();
  if (nb <= kCacheBytes) {
    std::lock_guard<std::mutex> guard(mutex);
    if (total + nb > kCacheBytes) {
      cache.clear();
      total = 0;
    }
    if (cache.emplace(key, t).second) total += nb;
  }
  return t;
}

template <typename T> struct Bits;
template <> struct Bits<float> {
  using U = uint32_t;
  using I = int32_t;
  static constexpr int kMant = 23, kBias = 127;
};
template <> struct Bits<double> {
  using U = uint64_t;
  using I = int64_t;
  static constexpr int kMant = 52, kBias = 1023;
};

template <bool F, typename T>
SH_INLINE T madd(T a, T b, T c) {  // a·b + c, fused (one rounding) when F
  if constexpr (F) return std::fma(a, b, c);
  else return a * b + c;
}

// Lanes of the n <= P points at v (missing lanes are zero vectors).
template <typename T>
SH_INLINE void load_points(const T* __restrict v, int n, T* __restrict x, T* __restrict y,
                           T* __restrict z) {
  if (n == P) {
    LANES { x[p] = v[3 * p]; y[p] = v[3 * p + 1]; z[p] = v[3 * p + 2]; }
  } else {
    LANES { x[p] = 0; y[p] = 0; z[p] = 0; }
    for (int p = 0; p < n; ++p) { x[p] = v[3 * p]; y[p] = v[3 * p + 1]; z[p] = v[3 * p + 2]; }
  }
}

// Unit vectors by the rule above (r² = 0 marks a zero vector, else 1), and the pieces of
// 1/|v| = s1·s2/len. The exponent comes from the bits of the largest component: for a
// normal number it is frexp's; a subnormal one is scaled by 2^(bias-1) instead, which is
// exact and gives bit-identical unit vectors (every step is scale-equivariant).
template <typename T>
SH_INLINE void normalize_block(T* __restrict x, T* __restrict y, T* __restrict z,
                               T* __restrict r2, T* __restrict len, T* __restrict s1,
                               T* __restrict s2) {
  using B = Bits<T>;
  using U = typename B::U;
  using I = typename B::I;
  LANES {
    const T big = std::max(std::max(std::abs(x[p]), std::abs(y[p])), std::abs(z[p]));
    U u;
    std::memcpy(&u, &big, sizeof u);
    const I e = static_cast<I>(u >> B::kMant) - (B::kBias - 1);  // big = f·2^e, f ∈ [½, 1)
    const I k1 = (-e) >> 1, k2 = -e - k1;  // 2^-e = 2^k1 · 2^k2, both normal
    const U b1 = static_cast<U>(k1 + B::kBias) << B::kMant;
    const U b2 = static_cast<U>(k2 + B::kBias) << B::kMant;
    T f1, f2;
    std::memcpy(&f1, &b1, sizeof f1);
    std::memcpy(&f2, &b2, sizeof f2);
    const T X = (x[p] * f1) * f2, Y = (y[p] * f1) * f2, Z = (z[p] * f1) * f2;
    T n2 = X * X + Y * Y + Z * Z;
    n2 = n2 + (n2 - n2);  // an infinite component makes the whole row NaN
    const bool zero = n2 == 0;  // NaN compares unequal: NaN rows stay NaN
    const T l = std::sqrt(zero ? T(1) : n2);
    x[p] = X / l;
    y[p] = Y / l;
    z[p] = Z / l;
    r2[p] = zero ? T(0) : T(1);
    len[p] = l;
    s1[p] = f1;
    s2[p] = f2;
  }
}

template <typename T>
SH_INLINE void solid_r2(const T* __restrict x, const T* __restrict y, const T* __restrict z,
                        T* __restrict r2) {
  LANES r2[p] = x[p] * x[p] + y[p] * y[p] + z[p] * z[p];
}

template <bool F, typename T>
SH_INLINE void phases(int L, const T* __restrict x, const T* __restrict y, T* __restrict C,
                      T* __restrict S) {
  LANES { C[p] = 1; S[p] = 0; }
  if (L >= 1) LANES { C[P + p] = x[p]; S[P + p] = y[p]; }
  for (int m = 2; m <= L; ++m) {
    const T* c = C + (m - 1) * P;
    const T* s = S + (m - 1) * P;
    LANES {
      C[m * P + p] = madd<F>(-y[p], s[p], x[p] * c[p]);  // addcmul(x·C, y, S, value=-1)
      S[m * P + p] = madd<F>(y[p], c[p], x[p] * s[p]);   // addcmul(x·S, y, C)
    }
  }
}

// Band l of Q̃ from bands l-1 (p1) and l-2 (p2): q rows m = 0 … l.
template <bool F, typename T>
SH_INLINE void legendre_band(const Tables<T>& t, int l, const T* __restrict z,
                             const T* __restrict r2, const T* __restrict p2,
                             const T* __restrict p1, T* __restrict q) {
  const T* A = t.a.data() + Tables<T>::row(l);
  const T* B = t.b.data() + Tables<T>::row(l);
  for (int m = 0; m <= l - 2; ++m) {
    const T am = A[m], bm = B[m];
    LANES q[m * P + p] = madd<F>(-(p2[m * P + p] * r2[p]), bm, (p1[m * P + p] * z[p]) * am);
  }
  const T al = A[l - 1], e = t.edge[l];
  LANES q[(l - 1) * P + p] = (p1[(l - 1) * P + p] * z[p]) * al;
  LANES q[l * P + p] = p1[(l - 1) * P + p] * e;
}

// Y rows j = l + m (m = -l … l) of band l.
template <typename T>
SH_INLINE void band_values(int l, const T* __restrict q, const T* __restrict C,
                           const T* __restrict S, T* __restrict yb) {
  LANES yb[l * P + p] = q[p];
  for (int m = 1; m <= l; ++m) {
    LANES {
      yb[(l + m) * P + p] = q[m * P + p] * C[m * P + p];
      yb[(l - m) * P + p] = q[m * P + p] * S[m * P + p];
    }
  }
}

// Transpose `width` rows of P lanes into the n output rows o[p·K + j] (and back, for
// grads). Full blocks on AVX2 go by 8×8 (float) or 4×4 (double) register tiles.
template <typename T>
SH_INLINE void rows_to_points(const T* __restrict y, int width, T* __restrict o, int n,
                              int64_t K, int j0 = 0) {
  for (int p = 0; p < n; ++p)
    for (int j = j0; j < width; ++j) o[p * K + j] = y[j * P + p];
}

template <typename T>
SH_INLINE void points_to_rows(const T* __restrict g, int64_t g0, int width, T* __restrict y,
                              int n, int j0 = 0) {
  for (int p = 0; p < n; ++p)
    for (int j = j0; j < width; ++j) y[j * P + p] = g[p * g0 + j];
}

#ifdef SH_AVX2_VARIANT
using torch_sh_kernels::transpose4;
using torch_sh_kernels::transpose8;

// Full block (n = P): tiles of 8 rows × 8 lanes, the remaining rows one by one.
SH_AVX2 inline void rows_to_points_avx2(const float* y, int width, float* o, int64_t K) {
  int j0 = 0;
  for (; j0 + 8 <= width; j0 += 8)
    for (int p0 = 0; p0 < P; p0 += 8) {
      __m256 r[8];
      for (int i = 0; i < 8; ++i) r[i] = _mm256_loadu_ps(y + (j0 + i) * P + p0);
      transpose8(r);
      for (int i = 0; i < 8; ++i) _mm256_storeu_ps(o + (p0 + i) * K + j0, r[i]);
    }
  for (; j0 + 4 <= width; j0 += 4)
    for (int p0 = 0; p0 < P; p0 += 4) {
      __m128 r0 = _mm_loadu_ps(y + j0 * P + p0), r1 = _mm_loadu_ps(y + (j0 + 1) * P + p0);
      __m128 r2 = _mm_loadu_ps(y + (j0 + 2) * P + p0), r3 = _mm_loadu_ps(y + (j0 + 3) * P + p0);
      _MM_TRANSPOSE4_PS(r0, r1, r2, r3);
      _mm_storeu_ps(o + p0 * K + j0, r0);
      _mm_storeu_ps(o + (p0 + 1) * K + j0, r1);
      _mm_storeu_ps(o + (p0 + 2) * K + j0, r2);
      _mm_storeu_ps(o + (p0 + 3) * K + j0, r3);
    }
  rows_to_points(y, width, o, P, K, j0);
}
SH_AVX2 inline void rows_to_points_avx2(const double* y, int width, double* o, int64_t K) {
  int j0 = 0;
  for (; j0 + 4 <= width; j0 += 4)
    for (int p0 = 0; p0 < P; p0 += 4) {
      __m256d r[4];
      for (int i = 0; i < 4; ++i) r[i] = _mm256_loadu_pd(y + (j0 + i) * P + p0);
      transpose4(r);
      for (int i = 0; i < 4; ++i) _mm256_storeu_pd(o + (p0 + i) * K + j0, r[i]);
    }
  rows_to_points(y, width, o, P, K, j0);
}
SH_AVX2 inline void points_to_rows_avx2(const float* g, int64_t g0, int width, float* y) {
  int j0 = 0;
  for (; j0 + 8 <= width; j0 += 8)
    for (int p0 = 0; p0 < P; p0 += 8) {
      __m256 r[8];
      for (int i = 0; i < 8; ++i) r[i] = _mm256_loadu_ps(g + (p0 + i) * g0 + j0);
      transpose8(r);
      for (int i = 0; i < 8; ++i) _mm256_storeu_ps(y + (j0 + i) * P + p0, r[i]);
    }
  for (; j0 + 4 <= width; j0 += 4)
    for (int p0 = 0; p0 < P; p0 += 4) {
      __m128 r0 = _mm_loadu_ps(g + p0 * g0 + j0), r1 = _mm_loadu_ps(g + (p0 + 1) * g0 + j0);
      __m128 r2 = _mm_loadu_ps(g + (p0 + 2) * g0 + j0), r3 = _mm_loadu_ps(g + (p0 + 3) * g0 + j0);
      _MM_TRANSPOSE4_PS(r0, r1, r2, r3);
      _mm_storeu_ps(y + j0 * P + p0, r0);
      _mm_storeu_ps(y + (j0 + 1) * P + p0, r1);
      _mm_storeu_ps(y + (j0 + 2) * P + p0, r2);
      _mm_storeu_ps(y + (j0 + 3) * P + p0, r3);
    }
  points_to_rows(g, g0, width, y, P, j0);
}
SH_AVX2 inline void points_to_rows_avx2(const double* g, int64_t g0, int width, double* y) {
  int j0 = 0;
  for (; j0 + 4 <= width; j0 += 4)
    for (int p0 = 0; p0 < P; p0 += 4) {
      __m256d r[4];
      for (int i = 0; i < 4; ++i) r[i] = _mm256_loadu_pd(g + (p0 + i) * g0 + j0);
      transpose4(r);
      for (int i = 0; i < 4; ++i) _mm256_storeu_pd(y + (j0 + i) * P + p0, r[i]);
    }
  points_to_rows(g, g0, width, y, P, j0);
}

// Full block: deinterleave 3·P components (x y z x y z …) into rows x, y, z.
SH_AVX2 inline void load_block_avx2(const float* v, float* x, float* y, float* z) {
  const __m256i ix = _mm256_setr_epi32(0, 3, 6, 1, 4, 7, 2, 5);
  const __m256i iy = _mm256_setr_epi32(1, 4, 7, 2, 5, 0, 3, 6);
  const __m256i iz = _mm256_setr_epi32(2, 5, 0, 3, 6, 1, 4, 7);
  for (int p0 = 0; p0 < P; p0 += 8) {
    const __m256 a = _mm256_loadu_ps(v + 3 * p0), b = _mm256_loadu_ps(v + 3 * p0 + 8);
    const __m256 c = _mm256_loadu_ps(v + 3 * p0 + 16);
    const __m256 bx = _mm256_blend_ps(_mm256_blend_ps(a, b, 0x92), c, 0x24);
    const __m256 by = _mm256_blend_ps(_mm256_blend_ps(a, b, 0x24), c, 0x49);
    const __m256 bz = _mm256_blend_ps(_mm256_blend_ps(a, b, 0x49), c, 0x92);
    _mm256_storeu_ps(x + p0, _mm256_permutevar8x32_ps(bx, ix));
    _mm256_storeu_ps(y + p0, _mm256_permutevar8x32_ps(by, iy));
    _mm256_storeu_ps(z + p0, _mm256_permutevar8x32_ps(bz, iz));
  }
}
SH_AVX2 inline void load_block_avx2(const double* v, double* x, double* y, double* z) {
  for (int p0 = 0; p0 < P; p0 += 4) {
    const __m256d a = _mm256_loadu_pd(v + 3 * p0), b = _mm256_loadu_pd(v + 3 * p0 + 4);
    const __m256d c = _mm256_loadu_pd(v + 3 * p0 + 8);
    const __m256d bx = _mm256_blend_pd(_mm256_blend_pd(a, b, 0x4), c, 0x2);  // x0 x3 x2 x1
    const __m256d by = _mm256_blend_pd(_mm256_blend_pd(a, b, 0x9), c, 0x4);  // y1 y0 y3 y2
    const __m256d bz = _mm256_blend_pd(_mm256_blend_pd(a, b, 0x2), c, 0x9);  // z2 z1 z0 z3
    _mm256_storeu_pd(x + p0, _mm256_permute4x64_pd(bx, 0x6C));
    _mm256_storeu_pd(y + p0, _mm256_permute4x64_pd(by, 0xB1));
    _mm256_storeu_pd(z + p0, _mm256_permute4x64_pd(bz, 0xC6));
  }
}
#endif

template <bool F, typename T>
SH_INLINE void load_block(const T* __restrict v, int n, T* __restrict x, T* __restrict y,
                          T* __restrict z) {
#ifdef SH_AVX2_VARIANT
  if constexpr (F) {
    if (n == P) return load_block_avx2(v, x, y, z);
  }
#endif
  load_points(v, n, x, y, z);
}

template <bool F, typename T>
SH_INLINE void store_rows(const T* __restrict y, int width, T* __restrict o, int n, int64_t K) {
#ifdef SH_AVX2_VARIANT
  if constexpr (F) {
    if (n == P) return rows_to_points_avx2(y, width, o, K);
  }
#endif
  rows_to_points(y, width, o, n, K);
}

// Per-thread scratch: rows of P lanes; the per-point rows (x … s2) hold SB blocks, which
// are normalised in one go so that the divisions pipeline. (GCC honours __restrict on
// function parameters only, so the helpers below take their rows as parameters.)
// torch_sh.basis._fused_scratch_bytes counts its size: keep the two in step.
constexpr int SB = 16;
// The forward keeps a block's K rows and stores them at once where K <= kWholeRows, else
// each band's 2l+1 rows as soon as they are made: the scratch is O(l_max), not O(K) (at
// l_max = 3000 the K rows were 1.15 GB of float64 per thread for any N).
constexpr int64_t kWholeRows = 1024;

template <typename T>
struct Work {
  std::vector<T> buf;
  T *x, *y, *z, *r2, *len, *s1, *s2;  // SB·P each
  T *gx, *gy, *gz, *t1;               // one row each
  T *C, *S, *q0, *q1, *q2;            // (L+1) rows each
  T* band;                            // band_rows rows
  Work(int L, int64_t band_rows)
      : buf(static_cast<size_t>(P) * (7 * SB + 4 + 5 * (L + 1) + band_rows), T(0)) {
    T* p = buf.data();
    for (T** r : {&x, &y, &z, &r2, &len, &s1, &s2}) { *r = p; p += SB * P; }
    for (T** r : {&gx, &gy, &gz, &t1}) { *r = p; p += P; }
    for (T** r : {&C, &S, &q0, &q1, &q2}) { *r = p; p += P * (L + 1); }
    band = p;
  }

  // Load and normalise (or just r²) blocks blk0 … blk0 + nb - 1 of the N points at v.
  template <bool F>
  SH_INLINE void prepare(const T* v, int64_t N, int64_t blk0, int nb, bool normalize) {
    for (int b = 0; b < nb; ++b) {
      const int64_t i0 = (blk0 + b) * P;
      const int n = static_cast<int>(std::min<int64_t>(P, N - i0));
      const int o = b * P;
      load_block<F>(v + 3 * i0, n, x + o, y + o, z + o);
      if (normalize) normalize_block(x + o, y + o, z + o, r2 + o, len + o, s1 + o, s2 + o);
      else solid_r2(x + o, y + o, z + o, r2 + o);
    }
  }
};

// l_max up to which the forward kernel is also compiled with l_max known: loops unrolled,
// and each block's K rows transposed at once.
constexpr int kUnrolled = 6;

template <bool F, int LC, typename T>
SH_INLINE void forward_blocks(const Tables<T>& t, const T* v, int64_t N, bool normalize,
                              T* out, int64_t blk0, int64_t blk1) {
  const int L = LC >= 0 ? LC : t.L;
  const int64_t K = int64_t(L + 1) * (L + 1);
  if (L == 0) {
    for (int64_t i = blk0 * P; i < std::min(N, blk1 * P); ++i) out[i] = T(kY00);
    return;
  }
  const bool whole = K <= kWholeRows;  // known at compile time for the unrolled orders
  Work<T> w(L, whole ? K : 2 * L + 1);
  for (int64_t sb = blk0; sb < blk1; sb += SB) {
    const int nb = static_cast<int>(std::min<int64_t>(SB, blk1 - sb));
    w.template prepare<F>(v, N, sb, nb, normalize);
    for (int b = 0; b < nb; ++b) {
      const int64_t i0 = (sb + b) * P;
      const int n = static_cast<int>(std::min<int64_t>(P, N - i0));
      const T *x = w.x + b * P, *y = w.y + b * P, *z = w.z + b * P, *r2 = w.r2 + b * P;
      phases<F>(L, x, y, w.C, w.S);
      T *p2 = w.q0, *p1 = w.q1, *q = w.q2;
      LANES p1[p] = T(kY00);
      if (whole) LANES w.band[p] = T(kY00);
      else for (int p = 0; p < n; ++p) out[(i0 + p) * K] = T(kY00);
      for (int l = 1; l <= L; ++l) {
        legendre_band<F>(t, l, z, r2, p2, p1, q);
        if (whole) {
          band_values(l, q, w.C, w.S, w.band + l * l * P);
        } else {
          band_values(l, q, w.C, w.S, w.band);  // rows 0 … 2l
          store_rows<F>(w.band, 2 * l + 1, out + i0 * K + l * l, n, K);
        }
        T* tmp = p2;
        p2 = p1;
        p1 = q;
        q = tmp;
      }
      if (whole) store_rows<F>(w.band, int(K), out + i0 * K, n, K);
    }
  }
}

template <bool F, typename T>
SH_INLINE void forward_any(const Tables<T>& t, const T* v, int64_t N, bool nz, T* out,
                           int64_t b0, int64_t b1) {
  switch (t.L) {
#define SH_CASE(LC) \
  case LC: return forward_blocks<F, LC, T>(t, v, N, nz, out, b0, b1);
    SH_CASE(0) SH_CASE(1) SH_CASE(2) SH_CASE(3) SH_CASE(4) SH_CASE(5) SH_CASE(6)
#undef SH_CASE
    default: return forward_blocks<F, -1, T>(t, v, N, nz, out, b0, b1);
  }
}
static_assert(kUnrolled == 6, "forward_any lists the unrolled cases");

// Grad rows j = l + m of band l of the n points at g (strides g0, g1), zero-padded.
template <bool F, typename T>
SH_INLINE void load_grad_band(int l, const T* __restrict g, int64_t g0, int64_t g1, int n,
                              T* __restrict gb) {
  const int width = 2 * l + 1;
  if (n < P)
    for (int j = 0; j < width; ++j) LANES gb[j * P + p] = 0;
  if (g1 == 1) {
#ifdef SH_AVX2_VARIANT
    if constexpr (F) {
      if (n == P) return points_to_rows_avx2(g, g0, width, gb);
    }
#endif
    points_to_rows(g, g0, width, gb, n);
  } else {
    for (int p = 0; p < n; ++p)
      for (int j = 0; j < width; ++j) gb[j * P + p] = g[p * g0 + j * g1];
  }
}

// Accumulate band l's part of ∂/∂(x, y, z) (before the −x·t1 term).
template <bool F, typename T>
SH_INLINE void backward_band(const Tables<T>& t, int l, const T* __restrict gb,
                             const T* __restrict C, const T* __restrict S,
                             const T* __restrict p1, const T* __restrict q,
                             T* __restrict gx, T* __restrict gy, T* __restrict gz,
                             T* __restrict t1) {
  const T* G = t.gamma.data() + Tables<T>::row(l);
  const T* Bt = t.beta.data() + Tables<T>::row(l);  // 0 at m = l - 1
  // through Q̃_l^m, whose grad is h_m = g_{l,m} C_m + g_{l,-m} S_m (h_0 = g_{l,0})
  {
    const T gm = G[0], bm = Bt[0];
    LANES {
      const T h = gb[l * P + p];
      gz[p] = madd<F>(gm * p1[p], h, gz[p]);
      t1[p] = madd<F>(bm * p1[P + p], h, t1[p]);  // p1[P + p] is 0 at l = 1
    }
  }
  for (int m = 1; m <= l - 1; ++m) {
    const T gm = G[m], bm = Bt[m];
    LANES {
      const T h = madd<F>(gb[(l + m) * P + p], C[m * P + p], gb[(l - m) * P + p] * S[m * P + p]);
      gz[p] = madd<F>(gm * p1[m * P + p], h, gz[p]);
      t1[p] = madd<F>(bm * p1[(m + 1) * P + p], h, t1[p]);  // p1 row l is 0
    }
  }
  // the phases' own derivatives, with Q̃_l^m
  for (int m = 1; m <= l; ++m) {
    const T fm = T(m);
    LANES {
      const T gp = gb[(l + m) * P + p], gn = gb[(l - m) * P + p];
      const T c = C[(m - 1) * P + p], s = S[(m - 1) * P + p];
      const T mq = fm * q[m * P + p];
      gx[p] = madd<F>(mq, madd<F>(gp, c, gn * s), gx[p]);
      gy[p] = madd<F>(mq, madd<F>(gn, c, -(gp * s)), gy[p]);
    }
  }
}

template <typename T>
SH_INLINE void finish_grad(bool normalize, const T* __restrict x, const T* __restrict y,
                           const T* __restrict z, const T* __restrict r2,
                           const T* __restrict len, const T* __restrict s1,
                           const T* __restrict s2, T* __restrict gx, T* __restrict gy,
                           T* __restrict gz, const T* __restrict t1, T* __restrict res, int n) {
  LANES {
    gx[p] = gx[p] - x[p] * t1[p];
    gy[p] = gy[p] - y[p] * t1[p];
  }
  if (normalize) {
    LANES {
      const T radial = gx[p] * x[p] + gy[p] * y[p] + gz[p] * z[p];
      const bool zero = r2[p] == 0;
      gx[p] = zero ? T(0) : (((gx[p] - radial * x[p]) / len[p]) * s1[p]) * s2[p];
      gy[p] = zero ? T(0) : (((gy[p] - radial * y[p]) / len[p]) * s1[p]) * s2[p];
      gz[p] = zero ? T(0) : (((gz[p] - radial * z[p]) / len[p]) * s1[p]) * s2[p];
    }
  }
  for (int p = 0; p < n; ++p) {
    res[3 * p] = gx[p];
    res[3 * p + 1] = gy[p];
    res[3 * p + 2] = gz[p];
  }
}

// Block-wise vector–Jacobian product: grad rows read with strides (g0, g1).
template <bool F, typename T>
SH_INLINE void backward_blocks(const Tables<T>& t, const T* v, int64_t N, bool normalize,
                               const T* g, int64_t g0, int64_t g1, T* res, int64_t blk0,
                               int64_t blk1) {
  const int L = t.L;
  Work<T> w(L, 2 * L + 1);  // one band of grads at a time
  for (int64_t sb = blk0; sb < blk1; sb += SB) {
    const int nb = static_cast<int>(std::min<int64_t>(SB, blk1 - sb));
    w.template prepare<F>(v, N, sb, nb, normalize);
    for (int b = 0; b < nb; ++b) {
      const int64_t i0 = (sb + b) * P;
      const int n = static_cast<int>(std::min<int64_t>(P, N - i0));
      const int o = b * P;
      phases<F>(L, w.x + o, w.y + o, w.C, w.S);
      LANES { w.gx[p] = 0; w.gy[p] = 0; w.gz[p] = 0; w.t1[p] = 0; }
      T *p2 = w.q0, *p1 = w.q1, *q = w.q2;
      LANES { p1[p] = T(kY00); p1[P + p] = 0; }
      for (int l = 1; l <= L; ++l) {
        legendre_band<F>(t, l, w.z + o, w.r2 + o, p2, p1, q);
        if (l < L) LANES q[(l + 1) * P + p] = 0;  // read as Q̃_l^{l+1} = 0 by band l + 1
        load_grad_band<F>(l, g + i0 * g0 + int64_t(l) * l * g1, g0, g1, n, w.band);
        backward_band<F>(t, l, w.band, w.C, w.S, p1, q, w.gx, w.gy, w.gz, w.t1);
        T* tmp = p2;
        p2 = p1;
        p1 = q;
        q = tmp;
      }
      finish_grad(normalize, w.x + o, w.y + o, w.z + o, w.r2 + o, w.len + o, w.s1 + o,
                  w.s2 + o, w.gx, w.gy, w.gz, w.t1, res + 3 * i0, n);
    }
  }
}

// Two builds of each kernel: with fused multiply-adds on AVX2+FMA CPUs where torch's own
// vectorised kernels use them (so values match the eager path), plain otherwise.
#ifdef SH_AVX2_VARIANT
template <typename T>
SH_AVX2 void forward_fma(const Tables<T>& t, const T* v, int64_t N, bool nz, T* out,
                         int64_t b0, int64_t b1) {
  forward_any<true, T>(t, v, N, nz, out, b0, b1);
}
template <typename T>
SH_AVX2 void backward_fma(const Tables<T>& t, const T* v, int64_t N, bool nz, const T* g,
                          int64_t g0, int64_t g1, T* res, int64_t b0, int64_t b1) {
  backward_blocks<true, T>(t, v, N, nz, g, g0, g1, res, b0, b1);
}
#endif
template <typename T>
void forward_plain(const Tables<T>& t, const T* v, int64_t N, bool nz, T* out, int64_t b0,
                   int64_t b1) {
  forward_any<false, T>(t, v, N, nz, out, b0, b1);
}
template <typename T>
void backward_plain(const Tables<T>& t, const T* v, int64_t N, bool nz, const T* g,
                    int64_t g0, int64_t g1, T* res, int64_t b0, int64_t b1) {
  backward_blocks<false, T>(t, v, N, nz, g, g0, g1, res, b0, b1);
}

bool use_fma() {
  static const bool fma = [] {
#ifdef SH_AVX2_VARIANT
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
           at::get_cpu_capability() != "DEFAULT";
#else
    return false;
#endif
  }();
  return fma;
}

// Blocks per chunk of work: about 2^16 output values each, so small inputs stay on one
// thread and a chunk is worth taking.
int64_t grain_for(int64_t values_per_point) {
  return std::max<int64_t>(1, (int64_t(1) << 16) / (P * values_per_point));
}

// One fork/join per call: as many tasks as threads (fewer for small inputs), each taking
// chunks of blocks from a shared counter until none is left, so that a thread slowed by a
// competing process takes fewer chunks instead of holding the others at the join.
template <typename Fn>
void parallel_blocks(int64_t nblocks, int64_t grain, const Fn& fn) {
  const int64_t tasks = std::min<int64_t>(at::get_num_threads(), nblocks / grain);
  if (tasks <= 1) return fn(0, nblocks);
  const int64_t chunk = std::max<int64_t>(grain, nblocks / (16 * tasks));
  std::atomic<int64_t> next{0};
  at::parallel_for(0, tasks, 1, [&](int64_t, int64_t) {
    for (int64_t b0; (b0 = next.fetch_add(chunk)) < nblocks;)
      fn(b0, std::min(nblocks, b0 + chunk));
  });
}

void check_xyz(const at::Tensor& xyz, int64_t L) {
  TORCH_CHECK(xyz.device().is_cpu(), "sh_basis fused kernel: expected a CPU tensor, got ",
              xyz.device());
  TORCH_CHECK(xyz.dim() == 2 && xyz.size(1) == 3,
              "sh_basis fused kernel: expected xyz of shape (N, 3), got ", xyz.sizes());
  TORCH_CHECK(xyz.scalar_type() == at::kFloat || xyz.scalar_type() == at::kDouble,
              "sh_basis fused kernel: expected float32 or float64, got ", xyz.scalar_type());
  TORCH_CHECK(L >= 0 && L <= 4096, "sh_basis fused kernel: expected 0 <= l_max <= 4096, got ",
              L);
}

void sh_forward(const at::Tensor& xyz_in, int64_t l_max, bool normalize, at::Tensor out) {
  check_xyz(xyz_in, l_max);
  const int64_t N = xyz_in.size(0), K = (l_max + 1) * (l_max + 1);
  TORCH_CHECK(out.device().is_cpu() && out.scalar_type() == xyz_in.scalar_type() &&
                  out.dim() == 2 && out.size(0) == N && out.size(1) == K && out.is_contiguous(),
              "sh_basis fused kernel: expected out to be a contiguous ", xyz_in.scalar_type(),
              " CPU tensor of shape (", N, ", ", K, "), got ", out.scalar_type(), " ",
              out.sizes());
  if (N == 0) return;
  // out may share memory with xyz (sh_basis(x, L, out=buf), x a view of buf): the blocks
  // are written while later ones are still to be read, so read a copy
  const at::Tensor xyz = at::get_overlap_status(xyz_in, out) == at::MemOverlapStatus::No
                             ? xyz_in.contiguous()
                             : xyz_in.clone(at::MemoryFormat::Contiguous);
  AT_DISPATCH_FLOATING_TYPES(xyz.scalar_type(), "sh_forward", [&] {
    const auto t = tables<scalar_t>(static_cast<int>(l_max), false);
    const scalar_t* v = xyz.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    const bool fma = use_fma();
    parallel_blocks((N + P - 1) / P, grain_for(K), [&](int64_t b0, int64_t b1) {
#ifdef SH_AVX2_VARIANT
      if (fma) return forward_fma<scalar_t>(*t, v, N, normalize, o, b0, b1);
#endif
      forward_plain<scalar_t>(*t, v, N, normalize, o, b0, b1);
    });
  });
}

at::Tensor sh_backward(const at::Tensor& xyz_in, int64_t l_max, bool normalize,
                       const at::Tensor& grad_in) {
  check_xyz(xyz_in, l_max);
  const int64_t N = xyz_in.size(0), K = (l_max + 1) * (l_max + 1);
  TORCH_CHECK(grad_in.device().is_cpu() && grad_in.scalar_type() == xyz_in.scalar_type() &&
                  grad_in.dim() == 2 && grad_in.size(0) == N && grad_in.size(1) == K,
              "sh_basis fused kernel: expected grad of shape (", N, ", ", K, ") and dtype ",
              xyz_in.scalar_type(), ", got ", grad_in.scalar_type(), " ", grad_in.sizes());
  at::Tensor res = at::zeros({N, 3}, xyz_in.options());
  if (N == 0 || l_max == 0) return res;
  const at::Tensor xyz = xyz_in.contiguous();
  // rows are read with their strides, so an expanded grad (y.sum().backward()) stays so
  const at::Tensor grad = grad_in.stride(1) >= 0 && grad_in.stride(0) >= 0 ? grad_in
                                                                            : grad_in.contiguous();
  AT_DISPATCH_FLOATING_TYPES(xyz.scalar_type(), "sh_backward", [&] {
    const auto t = tables<scalar_t>(static_cast<int>(l_max), true);
    const scalar_t* v = xyz.data_ptr<scalar_t>();
    const scalar_t* g = grad.data_ptr<scalar_t>();
    const int64_t g0 = grad.stride(0), g1 = grad.stride(1);
    scalar_t* r = res.data_ptr<scalar_t>();
    const bool fma = use_fma();
    parallel_blocks((N + P - 1) / P, grain_for(4 * K), [&](int64_t b0, int64_t b1) {
#ifdef SH_AVX2_VARIANT
      if (fma) return backward_fma<scalar_t>(*t, v, N, normalize, g, g0, g1, r, b0, b1);
#endif
      backward_plain<scalar_t>(*t, v, N, normalize, g, g0, g1, r, b0, b1);
    });
  });
  return res;
}

}  // namespace

TORCH_LIBRARY(torch_sh, m) {
  m.def("sh_forward(Tensor xyz, int l_max, bool normalize, Tensor(a!) out) -> ()");
  m.def("sh_backward(Tensor xyz, int l_max, bool normalize, Tensor grad) -> Tensor");
}

TORCH_LIBRARY_IMPL(torch_sh, CPU, m) {
  m.impl("sh_forward", &sh_forward);
  m.impl("sh_backward", &sh_backward);
}
