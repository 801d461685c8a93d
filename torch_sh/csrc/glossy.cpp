// Fused CPU forward of torch_sh.shading.sh_specular.shade_specular for reduced (isotropic)
// BRDF textures, no autograd: per pixel the frame, the texture read, D(Fᵀ) b and the dot
// with the lighting, in one pass; writes out (B_l, N, C).
//
// The steps and conventions of the eager path (sh_specular._specular_in_charts,
// brdf.texture.reduced_factors, rotation.rotate_about_z), in the same order:
//   * n, v normalised as normalize_dirs (power-of-two prescale, correctly rounded length;
//     zero → zero, inf/NaN → NaN); the polar chart (|n_z| > |n_y|) maps v ↦ (x, −z, y);
//   * (cos α, sin α, cos β, sin β) of n and the standard tangent frame (e1, e2);
//     wo = (v·e1, v·e2, v·n), cos θo clamped at 0, a view below the horizon moved to the
//     horizon at its azimuth;
//   * the reduced texture read (reduced_factors): linear in u between nodes (grid_sample's
//     align_corners=False coordinate, clamped to the border), blended linearly over the
//     roughness nodes that bracket the pixel's roughness (end segments extrapolated), the
//     first cell's zonal lift, NaN in → NaN out; (cw, sw) = (wx, wy)/s unnormalised;
//   * D(Fᵀ) = Z(α) X₋ Z(β) X₊ Z(γ = φo): three turns about z (Chebyshev recurrence of the
//     unnormalised (cos, sin), as rotate_about_z) and two products with the constant
//     quarter-turn blocks D(Rx(±90°)), applied as sparse rows (entries below 1e-12 are
//     the rounding of exact zeros and are dropped: 247 of the 969 entries at l_max 8 are
//     non-zero, about (l + 1)/2 a row);
//   * out[b, n, c] = Σ_p W[n, c, p] Σ_k x[p, k] L'[b, c, k] with L' the lighting, or for
//     polar-chart pixels the lighting turned by D(Rx(+90°)) (= D(Q)ᵀ, once per call).
// Accumulation orders differ from the eager GEMMs: float64 agrees to ~1e-15, float32 to
// its rounding (tests/test_glossy_fused.py).
// Pixels are processed in tiles of W lanes (structure of arrays: every band product is a
// vector operation over lanes), each tile holding pixels of one chart (two queues per
// task). One at::parallel_for per call, its threads sharing chunks of pixels.
// Loaded by torch_sh/_fused.py (family "glossy").

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include "common.h"

#define GL_INLINE TSH_INLINE
#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define GL_AVX2_VARIANT 1
#endif

namespace {

constexpr int W = 16;  // lanes (pixels) per tile
#define LANES for (int p = 0; p < W; ++p)

using torch_sh_kernels::normalize3;

// one quarter-turn matrix as sparse rows, padded per band to the band's longest row
// (value 0): band l's rows hold cnt[l] entries each, from off[l] (a fixed trip count per
// band, unrolled by rows<N>)
template <typename T>
struct Sparse {
  std::vector<int32_t> cnt, off, col;
  std::vector<T> val;
};

template <typename T>
struct Ctx {
  int64_t N, C, Cp, NB, P, Bl, K, L, R, nr;  // NB = min(C, CB) per pass; Cp: C padded to NB
  const T *nv, *vv, *rv, *wv;
  int64_t ns0, ns1, vs0, vs1, rs0, ws0, ws1, ws2;
  std::vector<T> tab;     // (nr, R, P, K): one node's P·K entries contiguous
  std::vector<T> vals;    // roughness nodes (nr), empty without a roughness axis
  std::vector<T> light;   // (Bl, Cp, K), zero rows for the padding channels
  std::vector<T> lightq;  // (Bl, Cp, K): the lighting turned by D(Rx(+90°)) per band
  Sparse<T> plus, minus;
  T* out;                 // (Bl, N, C) contiguous
};

// W lanes of T as one GCC/Clang vector (lowered to 2 AVX2 or 4 SSE registers of floats):
// every per-lane step is written as a vector operation, so no loop has to be vectorised
template <typename T> struct Lanes;
// (aligned to 64 bytes explicitly: a default-target translation unit would give the type
// SSE's 16 while the AVX2 clone assumes 32)
template <> struct Lanes<float> {
  typedef float V __attribute__((vector_size(sizeof(float) * W), aligned(64)));
};
template <> struct Lanes<double> {
  typedef double V __attribute__((vector_size(sizeof(double) * W), aligned(64)));
};
constexpr int64_t CB = 4;  // at most this many colour channels per pass of the lighting dot

// a tile's per-lane inputs (structure of arrays)
template <typename T>
struct Tile {
  using V = typename Lanes<T>::V;
  int n = 0;
  int64_t pix[W];
  V ca, sa, cb, sb, cw, sw;
  T fu[W], tr[W], lift[W], guard[W];
  int32_t ju[W], ir[W];
};

// the frame, the view in it and the texture coordinates of pixel i, into the next lane of
// the tile of its chart; returns the chart (true: polar)
template <typename T>
GL_INLINE bool geometry(const Ctx<T>& A, int64_t i, Tile<T>* tiles) {
  T nx = A.nv[i * A.ns0], ny = A.nv[i * A.ns0 + A.ns1], nz = A.nv[i * A.ns0 + 2 * A.ns1];
  T vx = A.vv[i * A.vs0], vy = A.vv[i * A.vs0 + A.vs1], vz = A.vv[i * A.vs0 + 2 * A.vs1];
  normalize3(nx, ny, nz);
  normalize3(vx, vy, vz);
  const bool polar = std::abs(nz) > std::abs(ny);
  if (polar) {  // Qᵀ v = (x, −z, y)
    T t = ny;
    ny = -nz;
    nz = t;
    t = vy;
    vy = -vz;
    vz = t;
  }
  Tile<T>& tl = tiles[polar ? 1 : 0];
  const int q = tl.n++;
  tl.pix[q] = i;
  // _euler
  const T rho2 = nx * nx + ny * ny;
  const bool ok = rho2 > 0;
  const T rho = std::sqrt(ok ? rho2 : T(1));
  const T ca = ok ? nx / rho : T(1), sa = ok ? ny / rho : T(0);
  const T cb = nz, sb = ok ? rho : T(0);
  const T e10 = ca * cb, e11 = sa * cb, e12 = -sb;
  T wx = (vx * e10 + vy * e11) + vz * e12;
  T wy = (vx * -sa + vy * ca) + vz * T(0);
  const T z = (vx * nx + vy * ny) + vz * nz;
  const T c = z < 0 ? T(0) : z;  // clamp(min=0): NaN stays NaN
  if (z < 0) {  // below the surface: the horizon direction at its azimuth
    const T w2 = wx * wx + wy * wy;
    const bool okw = w2 > 0;
    const T r = std::sqrt(okw ? w2 : T(1));
    wx = okw ? wx / r : T(1);
    wy = okw ? wy / r : T(0);
  }
  // reduced_factors
  const int64_t R = A.R;
  const T u1 = T(1.0 / double(R - 1));
  const T w2 = wx * wx + wy * wy;
  const T rw = w2 > 0 ? std::sqrt(w2 > 0 ? w2 : T(1)) : T(0);
  const T edge = u1 * (1 + c);
  const bool first = rw < edge;
  const T s = first ? edge : rw;
  const T gu = (2 * (s / (1 + c)) * T(R - 1) + 1) / T(R) - 1;
  T ix = ((gu + 1) * T(R) - 1) / 2;  // grid_sample, align_corners=False, border
  ix = ix > 0 ? ix : T(0);           // NaN → 0 (the guard below makes the pixel NaN)
  ix = ix < T(R - 1) ? ix : T(R - 1);
  int32_t j0 = static_cast<int32_t>(std::floor(ix));
  j0 = std::min<int32_t>(j0, static_cast<int32_t>(R - 2));
  tl.ju[q] = j0;
  tl.fu[q] = ix - T(j0);
  tl.lift[q] = first ? 1 - w2 / (s * s) : T(0);
  tl.guard[q] = 0 * (c + w2);
  tl.cw[q] = wx / s;
  tl.sw[q] = wy / s;
  tl.ca[q] = ca;
  tl.sa[q] = sa;
  tl.cb[q] = cb;
  tl.sb[q] = sb;
  if (A.nr > 1) {  // _roughness_bracket: i = searchsorted(right) − 1 in [0, n_r − 2]
    const T r = A.rv[i * A.rs0];
    int32_t k = 0;
    while (k < A.nr && A.vals[k] <= r) ++k;
    k = std::min<int32_t>(std::max<int32_t>(k - 1, 0), static_cast<int32_t>(A.nr - 2));
    tl.ir[q] = k;
    tl.tr[q] = (r - A.vals[k]) / (A.vals[k + 1] - A.vals[k]);
  } else {
    tl.ir[q] = 0;
    tl.tr[q] = 0;
  }
  return polar;
}

// x[p·K + k][lane] ← the texture factors A of each lane (without the NaN guard, which
// tile_body adds to the result: 0 for finite inputs, so exact, NaN otherwise)
template <typename T>
GL_INLINE void read_texture(const Ctx<T>& A, const Tile<T>& tl, typename Lanes<T>::V* x) {
  const int64_t P = A.P, K = A.K, R = A.R, PK = P * K;
  if (tl.n < W)
    for (int64_t pk = 0; pk < PK; ++pk) x[pk] = typename Lanes<T>::V{};  // idle lanes: 0
  for (int p = 0; p < tl.n; ++p) {
    const T f = tl.fu[p], t = tl.tr[p], lift = tl.lift[p];
    const T* a0 = A.tab.data() + (int64_t(tl.ir[p]) * R + tl.ju[p]) * PK;  // node (i, j)
    const T* a1 = a0 + PK;                                               // (i, j + 1)
    if (A.nr > 1) {
      const T* b0 = a0 + R * PK;  // roughness node i + 1
      const T* b1 = b0 + PK;
      const T* z0 = A.tab.data() + int64_t(tl.ir[p]) * R * PK;  // u nodes 0 and 1
      const T* y0 = z0 + R * PK;
      for (int64_t pk = 0; pk < PK; ++pk) {
        const T lo = a0[pk] * (1 - f) + a1[pk] * f;
        const T hi = b0[pk] * (1 - f) + b1[pk] * f;
        x[pk][p] = lo + (hi - lo) * t;
      }
      for (int64_t q = 0; q < P; ++q)
        for (int64_t l = 0; l <= A.L; ++l) {
          const int64_t k = q * K + l * (l + 1);
          const T d0 = (z0[k] * (1 - t) + y0[k] * t) - (z0[PK + k] * (1 - t) + y0[PK + k] * t);
          x[k][p] = x[k][p] + d0 * lift;
        }
    } else {
      const T* z0 = A.tab.data();
      for (int64_t pk = 0; pk < PK; ++pk) x[pk][p] = a0[pk] * (1 - f) + a1[pk] * f;
      for (int64_t q = 0; q < P; ++q)
        for (int64_t l = 0; l <= A.L; ++l) {
          const int64_t k = q * K + l * (l + 1);
          x[k][p] = x[k][p] + (z0[k] - z0[PK + k]) * lift;
        }
    }
  }
}

// rotate_about_z of every part, in place: c'_m = C_m c_m − S_m c_−m, c'_−m = C_m c_−m + S_m c_m
template <typename T, typename V>
GL_INLINE void zturn(V* x, int64_t P, int64_t K, int64_t L, V c, V s) {
  V cm = V{} + T(1), sm = V{};
  for (int64_t m = 1; m <= L; ++m) {
    const V a = cm * c - sm * s, b = sm * c + cm * s;
    cm = a;
    sm = b;
    for (int64_t q = 0; q < P; ++q)
      for (int64_t l = m; l <= L; ++l) {
        V* xp = x + q * K + l * (l + 1) + m;
        V* xm = x + q * K + l * (l + 1) - m;
        const V bp = *xp, bm = *xm;
        *xp = bp * cm - bm * sm;
        *xm = bm * cm + bp * sm;
      }
  }
}

// rows [r0, r1) of y = D x, N entries per row from col/val
template <int N, typename T, typename V>
GL_INLINE void rows(const V* x, V* y, const int32_t* col, const T* val, int64_t r0, int64_t r1) {
  for (int64_t i = r0; i < r1; ++i, col += N, val += N) {
    V acc = val[0] * x[col[0]];
    for (int e = 1; e < N; ++e) acc += val[e] * x[col[e]];
    y[i] = acc;
  }
}

// y = D x per band for every part (D a quarter-turn matrix, as padded sparse rows)
template <typename T, typename V>
GL_INLINE void quarter(const V* x, V* y, const Sparse<T>& S, int64_t P, int64_t K, int64_t L) {
  for (int64_t q = 0; q < P; ++q) {
    const V* xq = x + q * K;
    V* yq = y + q * K;
    for (int64_t l = 0; l <= L; ++l) {
      const int32_t* col = S.col.data() + S.off[l];
      const T* val = S.val.data() + S.off[l];
      const int64_t r0 = l * l, r1 = (l + 1) * (l + 1);
      switch (S.cnt[l]) {
        case 1: rows<1>(xq, yq, col, val, r0, r1); break;
        case 2: rows<2>(xq, yq, col, val, r0, r1); break;
        case 3: rows<3>(xq, yq, col, val, r0, r1); break;
        case 4: rows<4>(xq, yq, col, val, r0, r1); break;
        case 5: rows<5>(xq, yq, col, val, r0, r1); break;
        case 6: rows<6>(xq, yq, col, val, r0, r1); break;
        case 7: rows<7>(xq, yq, col, val, r0, r1); break;
        case 8: rows<8>(xq, yq, col, val, r0, r1); break;
        case 9: rows<9>(xq, yq, col, val, r0, r1); break;
        default:
          for (int64_t i = r0; i < r1; ++i) {
            const int64_t n = S.cnt[l], o = (i - r0) * n;
            V acc = val[o] * xq[col[o]];
            for (int64_t e = 1; e < n; ++e) acc += val[o + e] * xq[col[o + e]];
            yq[i] = acc;
          }
      }
    }
  }
}

// r[j] = Σ_p W[c0 + j, p] Σ_k x[p, k] L[c0 + j, k] for NB channels at once (NB independent
// accumulators share each load of x)
template <int NB, typename T, typename V>
GL_INLINE void dot_block(const V* x, const T* Lb, const V* wb, int64_t P, int64_t K, V* r) {
  for (int j = 0; j < NB; ++j) r[j] = V{};
  for (int64_t q = 0; q < P; ++q) {
    const V* xq = x + q * K;
    V a[NB];
    for (int j = 0; j < NB; ++j) a[j] = V{};
    for (int64_t k = 0; k < K; ++k) {
      const V xk = xq[k];
      for (int j = 0; j < NB; ++j) a[j] += xk * Lb[j * K + k];
    }
    for (int j = 0; j < NB; ++j) r[j] += a[j] * wb[j * P + q];
  }
}

// one tile: texture, D(Fᵀ), and Σ_p W Σ_k x L' into out; x, y: P·K lanes, wb: Cp·P lanes
template <typename T>
GL_INLINE void tile_body(const Ctx<T>& A, const Tile<T>& tl, bool polar,
                         typename Lanes<T>::V* x, typename Lanes<T>::V* y,
                         typename Lanes<T>::V* wb) {
  using V = typename Lanes<T>::V;
  const int64_t P = A.P, K = A.K, L = A.L, C = A.C, Cp = A.Cp;
  for (int64_t j = 0; j < Cp * P; ++j) wb[j] = V{};
  for (int p = 0; p < tl.n; ++p)  // part weights W[n, c, p] of each lane
    for (int64_t c = 0; c < C; ++c)
      for (int64_t q = 0; q < P; ++q)
        wb[c * P + q][p] = A.wv[tl.pix[p] * A.ws0 + c * A.ws1 + q * A.ws2];
  read_texture(A, tl, x);
  if (L > 0) {
    zturn<T>(x, P, K, L, tl.cw, tl.sw);
    quarter(x, y, A.plus, P, K, L);
    zturn<T>(y, P, K, L, tl.cb, tl.sb);
    quarter(y, x, A.minus, P, K, L);
    zturn<T>(x, P, K, L, tl.ca, tl.sa);
  }
  const T* light = polar ? A.lightq.data() : A.light.data();  // (Bl, Cp, K), zero-padded
  for (int64_t b = 0; b < A.Bl; ++b)
    for (int64_t c0 = 0; c0 < Cp; c0 += A.NB) {
      const T* Lb = light + (b * Cp + c0) * K;
      alignas(64) V r[CB];
      switch (A.NB) {
        case 1: dot_block<1>(x, Lb, wb + c0 * P, P, K, r); break;
        case 2: dot_block<2>(x, Lb, wb + c0 * P, P, K, r); break;
        case 3: dot_block<3>(x, Lb, wb + c0 * P, P, K, r); break;
        default: dot_block<4>(x, Lb, wb + c0 * P, P, K, r);
      }
      for (int64_t j = 0; j < A.NB && c0 + j < C; ++j) {
        T* o = A.out + b * A.N * C + c0 + j;
        for (int p = 0; p < tl.n; ++p) o[tl.pix[p] * C] = r[j][p] + tl.guard[p];
      }
    }
}

// pixels [i0, i1): queue each into the tile of its chart, shade a tile when full
template <typename T>
GL_INLINE void run_range(const Ctx<T>& A, int64_t i0, int64_t i1) {
  using V = typename Lanes<T>::V;
  // aligned by hand (std::vector<V> need not honour alignof(V))
  const size_t n = static_cast<size_t>(2 * A.P * A.K + A.Cp * A.P);
  std::vector<unsigned char> raw(n * sizeof(V) + alignof(V));
  void* ptr = raw.data();
  size_t space = raw.size();
  V* x = static_cast<V*>(std::align(alignof(V), n * sizeof(V), ptr, space));
  V* y = x + A.P * A.K;
  V* wb = y + A.P * A.K;
  Tile<T> tiles[2];
  for (int64_t i = i0; i < i1; ++i) {
    const bool polar = geometry(A, i, tiles);
    Tile<T>& tl = tiles[polar ? 1 : 0];
    if (tl.n == W) {
      tile_body(A, tl, polar, x, y, wb);
      tl.n = 0;
    }
  }
  for (int h = 0; h < 2; ++h)
    if (tiles[h].n) {
      Tile<T>& tl = tiles[h];
      for (int p = tl.n; p < W; ++p) {  // idle lanes: a harmless frame
        tl.ca[p] = tl.cb[p] = tl.cw[p] = 1;
        tl.sa[p] = tl.sb[p] = tl.sw[p] = 0;
      }
      tile_body(A, tl, h == 1, x, y, wb);
    }
}

template <typename T>
void run_range_plain(const Ctx<T>& A, int64_t i0, int64_t i1) { run_range(A, i0, i1); }

#ifdef GL_AVX2_VARIANT
// AVX2 build of the same code: wider vectors, the same IEEE operations (no FMA)
template <typename T>
__attribute__((target("avx2"))) void run_range_avx2(const Ctx<T>& A, int64_t i0, int64_t i1) {
  run_range(A, i0, i1);
}
#endif

template <typename T>
Sparse<T> sparse_of(const double* d, int64_t L) {
  Sparse<T> S;
  int64_t off = 0;
  for (int64_t l = 0; l <= L; ++l) {
    const int64_t n = 2 * l + 1;
    int32_t most = 1;
    for (int64_t i = 0; i < n; ++i) {
      int32_t c = 0;
      for (int64_t j = 0; j < n; ++j) c += std::abs(d[off + i * n + j]) > 1e-12;
      most = std::max(most, c);
    }
    S.cnt.push_back(most);
    S.off.push_back(static_cast<int32_t>(S.val.size()));
    for (int64_t i = 0; i < n; ++i) {
      int32_t c = 0;
      for (int64_t j = 0; j < n; ++j) {
        const double v = d[off + i * n + j];
        if (std::abs(v) > 1e-12) {
          S.col.push_back(static_cast<int32_t>(l * l + j));
          S.val.push_back(static_cast<T>(v));
          ++c;
        }
      }
      for (; c < most; ++c) {  // padding: 0 times this band's first entry
        S.col.push_back(static_cast<int32_t>(l * l));
        S.val.push_back(T(0));
      }
    }
    off += n * n;
  }
  return S;
}

at::Tensor glossy_forward(const at::Tensor& normal, const at::Tensor& view,
                          const at::Tensor& roughness, const at::Tensor& weights,
                          const at::Tensor& table, const at::Tensor& rvalues,
                          const at::Tensor& light_in, const at::Tensor& blocks_in) {
  const auto dt = normal.scalar_type();
  TORCH_CHECK(dt == at::kFloat || dt == at::kDouble,
              "glossy fused kernel: expected float32 or float64, got ", dt);
  for (const at::Tensor* t : {&normal, &view, &roughness, &weights, &table, &rvalues,
                              &light_in, &blocks_in})
    TORCH_CHECK(t->device().is_cpu(), "glossy fused kernel: expected CPU tensors");
  TORCH_CHECK(view.scalar_type() == dt && roughness.scalar_type() == dt &&
                  weights.scalar_type() == dt && table.scalar_type() == dt &&
                  rvalues.scalar_type() == dt && light_in.scalar_type() == dt,
              "glossy fused kernel: expected one dtype for every input but the blocks");
  TORCH_CHECK(blocks_in.scalar_type() == at::kDouble, "glossy fused kernel: blocks float64");
  TORCH_CHECK(normal.dim() == 2 && normal.size(1) == 3, "glossy fused kernel: normal (N, 3), got ",
              normal.sizes());
  const int64_t N = normal.size(0);
  TORCH_CHECK(view.dim() == 2 && view.size(0) == N && view.size(1) == 3,
              "glossy fused kernel: view (", N, ", 3), got ", view.sizes());
  TORCH_CHECK(light_in.dim() == 3, "glossy fused kernel: light (B_l, C, K), got ",
              light_in.sizes());
  const int64_t Bl = light_in.size(0), C = light_in.size(1), K = light_in.size(2);
  int64_t L = 0;
  while ((L + 1) * (L + 1) < K) ++L;
  TORCH_CHECK((L + 1) * (L + 1) == K, "glossy fused kernel: K must be (l_max + 1)^2, got ", K);
  TORCH_CHECK(table.dim() == 4 && table.size(1) >= K && table.size(3) >= 2,
              "glossy fused kernel: table (P, >= ", K, ", n_r, R >= 2), got ", table.sizes());
  const int64_t P = table.size(0), nr = table.size(2), R = table.size(3);
  TORCH_CHECK(nr >= 1, "glossy fused kernel: table (P, K, n_r, R) needs n_r >= 1 roughness "
              "nodes, got ", table.sizes());
  TORCH_CHECK(weights.dim() == 3 && weights.size(0) == N && weights.size(1) == C &&
                  weights.size(2) == P,
              "glossy fused kernel: weights (", N, ", ", C, ", ", P, "), got ", weights.sizes());
  TORCH_CHECK(nr == 1 ? rvalues.numel() == 0 : (rvalues.dim() == 1 && rvalues.size(0) == nr &&
                                                  roughness.dim() == 1 && roughness.size(0) == N),
              "glossy fused kernel: roughness (N,) and values (n_r,) exactly with n_r > 1");
  int64_t S = 0;
  for (int64_t l = 0; l <= L; ++l) S += (2 * l + 1) * (2 * l + 1);
  TORCH_CHECK(blocks_in.dim() == 2 && blocks_in.size(0) == 2 && blocks_in.size(1) == S,
              "glossy fused kernel: blocks (2, ", S, "), got ", blocks_in.sizes());
  at::Tensor out = at::empty({Bl, N, C}, normal.options());
  if (N == 0 || Bl == 0 || C == 0) return out;
  const at::Tensor blocks = blocks_in.contiguous();
  const double* bp = blocks.data_ptr<double>();
  AT_DISPATCH_FLOATING_TYPES(dt, "glossy_forward", [&] {
    using T = scalar_t;
    Ctx<T> A;
    A.N = N; A.C = C; A.P = P; A.Bl = Bl; A.K = K; A.L = L; A.R = R; A.nr = nr;
    A.nv = normal.data_ptr<T>(); A.ns0 = normal.stride(0); A.ns1 = normal.stride(1);
    A.vv = view.data_ptr<T>(); A.vs0 = view.stride(0); A.vs1 = view.stride(1);
    A.rv = nr > 1 ? roughness.data_ptr<T>() : nullptr;
    A.rs0 = nr > 1 ? roughness.stride(0) : 0;
    A.wv = weights.data_ptr<T>();
    A.ws0 = weights.stride(0); A.ws1 = weights.stride(1); A.ws2 = weights.stride(2);
    // the table's first K rows, node-major (n_r, R, P, K)
    const at::Tensor tabc = table.narrow(1, 0, K).permute({2, 3, 0, 1}).contiguous();
    A.tab.assign(tabc.data_ptr<T>(), tabc.data_ptr<T>() + tabc.numel());
    if (nr > 1) {
      const at::Tensor rvc = rvalues.contiguous();
      A.vals.assign(rvc.data_ptr<T>(), rvc.data_ptr<T>() + nr);
    }
    A.NB = std::min<int64_t>(C, CB);
    A.Cp = (C + A.NB - 1) / A.NB * A.NB;
    const at::Tensor lc = light_in.contiguous();
    const T* lp = lc.data_ptr<T>();
    A.light.assign(static_cast<size_t>(Bl * A.Cp * K), T(0));
    A.lightq.assign(A.light.size(), T(0));
    for (int64_t b = 0; b < Bl; ++b)
      for (int64_t c = 0; c < C; ++c) {
        const T* src = lp + (b * C + c) * K;
        T* dst = A.light.data() + (b * A.Cp + c) * K;
        T* dq = A.lightq.data() + (b * A.Cp + c) * K;
        std::copy(src, src + K, dst);
        // L'q = L D(Rx(+90°))ᵀ per band, as sh_specular._apply_blocks(light, plus)
        int64_t off = 0;
        for (int64_t l = 0; l <= L; ++l) {
          const int64_t n = 2 * l + 1;
          for (int64_t i = 0; i < n; ++i) {
            T acc = 0;
            for (int64_t j = 0; j < n; ++j)
              acc += src[l * l + j] * static_cast<T>(bp[off + i * n + j]);
            dq[l * l + i] = acc;
          }
          off += n * n;
        }
      }
    A.plus = sparse_of<T>(bp, L);
    A.minus = sparse_of<T>(bp + S, L);
    A.out = out.data_ptr<T>();
#ifdef GL_AVX2_VARIANT
    static const bool avx2 = __builtin_cpu_supports("avx2");
#endif
    // one fork/join: as many tasks as threads (one for small inputs), each taking chunks
    // of pixels from a shared counter until none is left, so that a thread slowed by a
    // competing process takes fewer chunks instead of holding the others at the join
    // (as sh_basis.cpp's parallel_blocks)
    constexpr int64_t grain = 2048;
    const int64_t tasks = std::min<int64_t>(at::get_num_threads(), N / grain);
    auto range = [&](int64_t i0, int64_t i1) {
#ifdef GL_AVX2_VARIANT
      if (avx2) return run_range_avx2<T>(A, i0, i1);
#endif
      run_range_plain<T>(A, i0, i1);
    };
    if (tasks <= 1) {
      range(0, N);
    } else {
      const int64_t chunk = std::max<int64_t>(grain, N / (16 * tasks));
      std::atomic<int64_t> next{0};
      at::parallel_for(0, tasks, 1, [&](int64_t, int64_t) {
        for (int64_t i0; (i0 = next.fetch_add(chunk)) < N;) range(i0, std::min(N, i0 + chunk));
      });
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(torch_sh_glossy, m) {
  m.def("glossy_forward(Tensor normal, Tensor view, Tensor roughness, Tensor weights, "
        "Tensor table, Tensor rvalues, Tensor light, Tensor blocks) -> Tensor");
}

TORCH_LIBRARY_IMPL(torch_sh_glossy, CPU, m) {
  m.impl("glossy_forward", &glossy_forward);
}
