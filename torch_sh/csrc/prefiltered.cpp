// Fused CPU forward of the prefiltered glossy paths of torch_sh.shading.prefiltered, no
// autograd (the Python side takes the eager path where a gradient is recorded):
//
//   * chain_sample: PrefilteredChain.sample — per direction the lat-long angles
//     (environment.latlong_coords), the fractional level (PrefilteredChain.level_position)
//     and a bilinear read of the two bracketing levels (grid_sample's align_corners=False
//     coordinate, border clamp, φ-padded levels), blended linearly; the split-sum path.
//   * fis_forward: split-sum (k = 0: the chain at the mirror direction) or filtered
//     importance sampling (prefiltered._lobe_samples, Křivánek &
//     Colbert 2008) — per pixel its k lobe samples in the local frame (GGX visible
//     normals, Heitz 2018; Blinn–Phong cosˢ θh; Phong cosˢ about the mirror), turned to
//     the world by Fᵀ, each read from the chain at the footprint α_f = √(bias/(4π k pdf)),
//     the BRDF-weighted ratio estimate normalised by the exact DFG, plus (optionally) the
//     sum over point lights Σ_m Φ_m f_p(ω_m, v) max(n·ω_m, 0) — exact for light_tol = 0,
//     else through a light cut (LightTree below); combined with the part weights:
//     out[b, n, c] = Σ_p W[n, c, p] (dfg[n, p] est[b, n, c, p] + lights).
//
// One pass per pixel, every sample and light in registers; the same expressions and order
// as the eager path, so float64 agrees to ~1e-13 and float32 to its rounding (sums over
// samples are accumulated in another order than the eager einsum); a light cut
// (light_tol > 0) departs from the exact sum by at most light_tol of the pixel per cluster.
// Levels arrive texel-major, (H_j, W_j + 2, B·C) contiguous: one texel's B·C values are
// one cache line or two. Threads take chunks of pixels from a shared counter (one fork/join
// per call; a descheduled thread takes fewer chunks instead of holding the join).
// Loaded by torch_sh/_fused.py (family "prefiltered").

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#include "common.h"

namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr int kMaxBC = 64;  // B·C values read per texel (checked)

template <typename T>
struct Level {
  const T* data;  // (H, Wp, BC)
  int64_t H, Wp;
};

template <typename T>
struct Chain {
  std::vector<Level<T>> levels;
  int64_t BC;
  T a1, top, inv_log_step, inv_log_top;
  int64_t n;
};

// float32 atan2 and log in a few multiply-adds (Cephes' atanf and logf: range reduction
// and a minimax polynomial, relative error < 2e-7, about float32's rounding): glibc's
// atan2f costs ~80 ns here, and a chain read needs two; float64 keeps the libm calls.
TSH_INLINE float fast_atan2(float y, float x) {
  const float ax = std::abs(x), ay = std::abs(y);
  const float hi = std::max(ax, ay), lo = std::min(ax, ay);
  float t = hi > 0.0f ? lo / hi : 0.0f;
  float base = 0.0f;
  if (t > 0.41421356237f) {  // tan(π/8): reduce to [−tan(π/8), tan(π/8)]
    base = 0.78539816340f;
    t = (t - 1.0f) / (t + 1.0f);
  }
  const float z = t * t;
  float a = base + ((((8.05374449538e-2f * z - 1.38776856032e-1f) * z + 1.99777106478e-1f) * z -
                     3.33329491539e-1f) * z * t + t);
  if (ay > ax) a = 1.57079632679f - a;
  if (x < 0.0f) a = 3.14159265359f - a;
  if (y < 0.0f) a = -a;
  return (x != x || y != y) ? x + y : a;  // NaN in, NaN out
}
TSH_INLINE double fast_atan2(double y, double x) { return std::atan2(y, x); }

TSH_INLINE float fast_log(float x) {  // x > 0 finite
  uint32_t u;
  std::memcpy(&u, &x, sizeof u);
  int e = static_cast<int>((u >> 23) & 0xff) - 126;  // x = m · 2^e, m in [0.5, 1)
  u = (u & 0x807fffffu) | 0x3f000000u;
  float m;
  std::memcpy(&m, &u, sizeof m);
  if (m < 0.70710678118f) {
    e -= 1;
    m = m + m - 1.0f;
  } else {
    m = m - 1.0f;
  }
  const float z = m * m;
  float y = ((((((((7.0376836292e-2f * m - 1.1514610310e-1f) * m + 1.1676998740e-1f) * m -
                  1.2420140846e-1f) * m + 1.4249322787e-1f) * m - 1.6668057665e-1f) * m +
               2.0000714765e-1f) * m - 2.4999993993e-1f) * m + 3.3333331174e-1f) * m * z;
  const float fe = static_cast<float>(e);
  y += -2.12194440e-4f * fe;
  y += -0.5f * z;
  return (m + y) + 0.693359375f * fe;
}
TSH_INLINE double fast_log(double x) { return std::log(x); }

// PrefilteredChain.level_position: α/α₁ below α₁, 1 + log_√2(α/α₁) up to the last ladder
// step, linear in log α over the last step; clamped to [0, n − 1]
template <typename T>
TSH_INLINE T level_position(const Chain<T>& ch, T alpha) {
  const T a = std::min(std::max(alpha, T(0)), T(1));
  const T mid = T(1) + fast_log(std::max(a, ch.a1) / ch.a1) * ch.inv_log_step;
  T pos = a > ch.a1 ? mid : a / ch.a1;
  const T last = T(ch.n - 2) + fast_log(std::max(a, ch.top) / ch.top) * ch.inv_log_top;
  pos = a > ch.top ? last : pos;
  return std::min(std::max(pos, T(0)), T(ch.n - 1));
}

// bilinear read of one φ-padded level at (θ, φ), accumulated as acc += wt · value
template <typename T>
TSH_INLINE void read_level(const Level<T>& lv, int64_t BC, T theta, T phi, T wt, T* acc) {
  const T gx = (phi * T(double(lv.Wp - 2) / kPi) + T(2)) / T(lv.Wp) - T(1);
  const T gy = theta * T(2 / kPi) - T(1);
  T ix = ((gx + T(1)) * T(lv.Wp) - T(1)) / T(2);
  T iy = ((gy + T(1)) * T(lv.H) - T(1)) / T(2);
  ix = std::min(T(lv.Wp - 1), std::max(ix, T(0)));
  iy = std::min(T(lv.H - 1), std::max(iy, T(0)));
  const int64_t x0 = static_cast<int64_t>(std::floor(ix)), y0 = static_cast<int64_t>(std::floor(iy));
  const T fx = ix - T(x0), fy = iy - T(y0);
  const int64_t x1 = std::min(x0 + 1, lv.Wp - 1), y1 = std::min(y0 + 1, lv.H - 1);
  const T w00 = wt * (T(1) - fx) * (T(1) - fy), w01 = wt * fx * (T(1) - fy);
  const T w10 = wt * (T(1) - fx) * fy, w11 = wt * fx * fy;
  const T* p00 = lv.data + (y0 * lv.Wp + x0) * BC;
  const T* p01 = lv.data + (y0 * lv.Wp + x1) * BC;
  const T* p10 = lv.data + (y1 * lv.Wp + x0) * BC;
  const T* p11 = lv.data + (y1 * lv.Wp + x1) * BC;
  for (int64_t i = 0; i < BC; ++i)
    acc[i] += w00 * p00[i] + w01 * p01[i] + w10 * p10[i] + w11 * p11[i];
}

// environment.latlong_coords: θ = atan2(ρ, z), φ = atan2(y, x) mod 2π (φ = 0 at the poles)
template <typename T>
TSH_INLINE void latlong(T x, T y, T z, T& theta, T& phi) {
  const T rho2 = x * x + y * y;
  const bool ok = rho2 > T(1e-30);
  const T rho = ok ? std::sqrt(rho2) : T(0);
  theta = fast_atan2(rho, z);
  T p = fast_atan2(ok ? y : T(0), ok ? x : T(1));
  const T two_pi = T(2 * kPi);
  phi = p < T(0) ? p + two_pi : p;  // torch.remainder (fmod, then + 2π where negative)
}

// the chain at a unit direction and α: acc[BC] = lo + t (hi − lo), as PrefilteredChain.sample
template <typename T>
TSH_INLINE void chain_read(const Chain<T>& ch, T x, T y, T z, T alpha, T* out) {
  T theta, phi;
  latlong(x, y, z, theta, phi);
  if (theta != theta || phi != phi || alpha != alpha) {  // NaN in, NaN out
    for (int64_t i = 0; i < ch.BC; ++i) out[i] = std::numeric_limits<T>::quiet_NaN();
    return;
  }
  const T pos = level_position(ch, alpha);
  const int64_t j0 = std::min<int64_t>(std::max<int64_t>(static_cast<int64_t>(std::floor(pos)), 0),
                                       ch.n - 2);
  const T t = pos - T(j0);
  T lo[kMaxBC], hi[kMaxBC];
  for (int64_t i = 0; i < ch.BC; ++i) lo[i] = hi[i] = T(0);
  read_level(ch.levels[j0], ch.BC, theta, phi, T(1), lo);
  read_level(ch.levels[j0 + 1], ch.BC, theta, phi, T(1), hi);
  for (int64_t i = 0; i < ch.BC; ++i) out[i] = lo[i] + t * (hi[i] - lo[i]);
}

template <typename T>
Chain<T> make_chain(at::TensorList levels, double a1, double top, int64_t BC) {
  Chain<T> ch;
  ch.BC = BC;
  ch.n = static_cast<int64_t>(levels.size());
  ch.a1 = T(a1);
  ch.top = T(top);
  ch.inv_log_step = T(1) / T(std::log(std::sqrt(2.0)));
  ch.inv_log_top = T(1) / T(std::log(1.0 / top));
  for (const auto& l : levels) ch.levels.push_back({l.data_ptr<T>(), l.size(0), l.size(1)});
  return ch;
}

void check_chain(at::TensorList levels, double a1, double top, at::ScalarType dt, int64_t& BC) {
  TORCH_CHECK(levels.size() >= 2, "prefiltered kernel: at least 2 chain levels, got ",
              levels.size());
  TORCH_CHECK(a1 > 0 && top >= a1 && top < 1, "prefiltered kernel: level alphas need "
              "0 < a1 <= top < 1, got a1 = ", a1, ", top = ", top);
  BC = levels[0].dim() == 3 ? levels[0].size(2) : -1;
  for (const auto& l : levels) {
    TORCH_CHECK(l.device().is_cpu() && l.scalar_type() == dt, "prefiltered kernel: levels must "
                "be CPU tensors of the inputs' dtype");
    TORCH_CHECK(l.dim() == 3 && l.size(0) >= 1 && l.size(1) >= 3 && l.size(2) == BC &&
                l.is_contiguous(), "prefiltered kernel: levels (H, W + 2, B*C) contiguous "
                "with one B*C, got ", l.sizes());
  }
  TORCH_CHECK(BC >= 1 && BC <= kMaxBC, "prefiltered kernel: B*C must be in [1, ", kMaxBC,
              "], got ", BC);
}

void check_rows(const at::Tensor& t, int64_t N, int64_t cols, at::ScalarType dt, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == dt, "prefiltered kernel: ", name,
              " must be a CPU tensor of the inputs' dtype");
  if (cols == 0) {
    TORCH_CHECK(t.dim() == 1 && t.size(0) == N && t.is_contiguous(), "prefiltered kernel: ",
                name, " must be (", N, ",) contiguous, got ", t.sizes());
  } else {
    TORCH_CHECK(t.dim() == 2 && t.size(0) == N && t.size(1) == cols && t.is_contiguous(),
                "prefiltered kernel: ", name, " must be (", N, ", ", cols, ") contiguous, got ",
                t.sizes());
  }
}

template <typename F>
void parallel_pixels(int64_t N, int64_t grain, const F& range) {
  const int64_t tasks = std::min<int64_t>(at::get_num_threads(), N / grain);
  if (tasks <= 1) {
    range(0, N);
    return;
  }
  const int64_t chunk = std::max<int64_t>(grain, N / (16 * tasks));
  std::atomic<int64_t> next{0};
  at::parallel_for(0, tasks, 1, [&](int64_t, int64_t) {
    for (int64_t i0; (i0 = next.fetch_add(chunk)) < N;) range(i0, std::min(N, i0 + chunk));
  });
}

// (B, N, C) out from texel-major (B·C) rows
template <typename T>
TSH_INLINE void store_bnc(T* out, const T* v, int64_t B, int64_t C, int64_t N, int64_t n) {
  for (int64_t b = 0; b < B; ++b)
    for (int64_t c = 0; c < C; ++c) out[(b * N + n) * C + c] = v[b * C + c];
}

at::Tensor chain_sample(const at::Tensor& dirs, const at::Tensor& alpha, at::TensorList levels,
                        double a1, double top, int64_t B) {
  const auto dt = dirs.scalar_type();
  TORCH_CHECK(dt == at::kFloat || dt == at::kDouble, "prefiltered kernel: float32 or float64, "
              "got ", dt);
  int64_t BC;
  check_chain(levels, a1, top, dt, BC);
  TORCH_CHECK(B >= 1 && BC % B == 0, "prefiltered kernel: B = ", B, " must divide B*C = ", BC);
  const int64_t N = dirs.dim() == 2 ? dirs.size(0) : -1;
  check_rows(dirs, N, 3, dt, "dirs");
  check_rows(alpha, N, 0, dt, "alpha");
  const int64_t C = BC / B;
  auto out = at::empty({B, N, C}, dirs.options());
  AT_DISPATCH_FLOATING_TYPES(dt, "chain_sample", [&] {
    using T = scalar_t;
    const Chain<T> ch = make_chain<T>(levels, a1, top, BC);
    const T* d = dirs.data_ptr<T>();
    const T* a = alpha.data_ptr<T>();
    T* o = out.data_ptr<T>();
    parallel_pixels(N, 4096, [&](int64_t i0, int64_t i1) {
      T v[kMaxBC];
      for (int64_t n = i0; n < i1; ++n) {
        chain_read(ch, d[3 * n], d[3 * n + 1], d[3 * n + 2], a[n], v);
        store_bnc(o, v, B, C, N, n);
      }
    });
  });
  return out;
}

// prefiltered._g1: separable Smith G1 = 2c / (c + √(α² + (1 − α²) c²)), 0 for c ≤ 0
template <typename T>
TSH_INLINE T g1(T c, T a2) {
  c = std::max(c, T(0));
  return T(2) * c / std::max(c + std::sqrt(a2 + (T(1) - a2) * c * c), T(1e-30));
}

enum Lobe : int64_t { kGGX = 0, kBlinnPhong = 1, kPhong = 2 };

// f_p(wi, wo) of brdf.models (GGX.with_alpha, BlinnPhong, Phong), 0 below either horizon;
// wo = (so, 0, co)
template <typename T>
TSH_INLINE void brdf_eval(int64_t lobe, T s_exp, T a2, T wx, T wy, T wz, T so, T co, T* f) {
  f[0] = f[1] = T(0);
  if (!(wz > T(0) && co > T(0))) return;
  if (lobe == kPhong) {
    const T c = co * wz - so * wx - T(0) * wy;
    f[0] = (s_exp + T(2)) / T(2 * kPi) * std::pow(std::max(c, T(0)), s_exp);
    return;
  }
  T hx = wx + so, hy = wy, hz = wz + co;
  const T n2 = hx * hx + hy * hy + hz * hz;
  const T il = std::sqrt(n2 > T(0) ? n2 : T(1));
  hx /= il;
  hy /= il;
  hz /= il;
  if (lobe == kBlinnPhong) {
    f[0] = (s_exp + T(8)) / T(8 * kPi) * std::pow(std::max(hz, T(0)), s_exp);
    return;
  }
  const T ci = std::max(wz, T(0));
  const T nh = std::max(hz, T(0));
  const T q = hx * hx + hy * hy + a2 * nh * nh;
  const T D = a2 / (T(kPi) * (q * q));
  const T gi = ci + std::sqrt(a2 + (T(1) - a2) * ci * ci);
  const T go = co + std::sqrt(a2 + (T(1) - a2) * co * co);
  const T base = D / (gi * go);
  const T wh = std::min(std::max(wx * hx + wy * hy + wz * hz, T(0)), T(1));
  const T s1 = T(1) - wh;
  const T s = s1 * s1 * s1 * s1 * s1;
  f[0] = base * (T(1) - s);
  f[1] = base * s;
}

// ---------------------------------------------------------------------------- light tree
// Lightcuts (Walter et al. 2005) over the point lights of one map, for light_tol > 0: a
// binary tree of cones (median splits of the directions along their widest axis), each
// node holding its lights' summed power, a representative (its brightest light) and a
// bounding cone. Per pixel, a cut of the tree is refined, largest bound first, until every
// node's bound on its share of the pixel is at most light_tol × the pixel's running value;
// each node of the cut adds its power at its representative's direction. A node's error
// is at most its bound (the exact sum and the approximation both lie in [0, bound]).
template <typename T>
struct LightTree {
  std::vector<T> axis, cos_g, sin_g, power, phi;  // per node: cone, Σ_c |Φ_c|, Φ (C)
  std::vector<int64_t> rep, left;                 // left child (right = left + 1), −1: leaf
  int64_t C = 0;
};

template <typename T>
void tree_node(LightTree<T>& t, int64_t id, const T* d, const T* ph, int64_t* idx, int64_t cnt,
               int64_t& next) {
  const int64_t C = t.C;
  T ax = 0, ay = 0, az = 0, best = -1, total = 0;
  for (int64_t c = 0; c < C; ++c) t.phi[id * C + c] = T(0);
  for (int64_t i = 0; i < cnt; ++i) {
    const int64_t m = idx[i];
    T I = 0;
    for (int64_t c = 0; c < C; ++c) {
      t.phi[id * C + c] += ph[m * C + c];
      I += std::abs(ph[m * C + c]);
    }
    ax += I * d[3 * m];
    ay += I * d[3 * m + 1];
    az += I * d[3 * m + 2];
    total += I;
    if (I > best) {
      best = I;
      t.rep[id] = m;
    }
  }
  const T len = std::sqrt(ax * ax + ay * ay + az * az);
  if (!(len > T(1e-6) * total)) {  // no mean direction: the representative's
    const int64_t m = t.rep[id];
    ax = d[3 * m], ay = d[3 * m + 1], az = d[3 * m + 2];
  } else {
    ax /= len, ay /= len, az /= len;
  }
  T cg = 1;
  for (int64_t i = 0; i < cnt; ++i) {
    const int64_t m = idx[i];
    cg = std::min(cg, ax * d[3 * m] + ay * d[3 * m + 1] + az * d[3 * m + 2]);
  }
  cg = std::max(cg - T(1e-6), T(-1));  // a little wider: rounding of the directions
  t.axis[3 * id] = ax, t.axis[3 * id + 1] = ay, t.axis[3 * id + 2] = az;
  t.cos_g[id] = cg;
  t.sin_g[id] = std::sqrt(std::max(T(1) - cg * cg, T(0)));
  t.power[id] = total;
  t.left[id] = -1;
  if (cnt == 1) return;
  T lo[3] = {T(2), T(2), T(2)}, hi[3] = {T(-2), T(-2), T(-2)};
  for (int64_t i = 0; i < cnt; ++i)
    for (int k = 0; k < 3; ++k) {
      lo[k] = std::min(lo[k], d[3 * idx[i] + k]);
      hi[k] = std::max(hi[k], d[3 * idx[i] + k]);
    }
  int k = 0;
  for (int j = 1; j < 3; ++j)
    if (hi[j] - lo[j] > hi[k] - lo[k]) k = j;
  const int64_t half = cnt / 2;
  std::nth_element(idx, idx + half, idx + cnt,
                   [&](int64_t a, int64_t b) { return d[3 * a + k] < d[3 * b + k]; });
  const int64_t l = next;
  next += 2;
  t.left[id] = l;
  tree_node(t, l, d, ph, idx, half, next);
  tree_node(t, l + 1, d, ph, idx + half, cnt - half, next);
}

template <typename T>
LightTree<T> light_tree(const T* d, const T* ph, int64_t M, int64_t C) {
  LightTree<T> t;
  t.C = C;
  const int64_t nodes = std::max<int64_t>(2 * M - 1, 1);
  t.axis.resize(3 * nodes);
  t.cos_g.resize(nodes);
  t.sin_g.resize(nodes);
  t.power.resize(nodes);
  t.phi.resize(nodes * C);
  t.rep.resize(nodes);
  t.left.resize(nodes);
  std::vector<int64_t> idx(M);
  for (int64_t m = 0; m < M; ++m) idx[m] = m;
  int64_t next = 1;
  if (M > 0) tree_node(t, 0, d, ph, idx.data(), M, next);
  return t;
}

// Upper bound of W_p-weighted Σ_p f_p(ω, v) max(n·ω, 0) over the directions ω of a cone
// (axis, γ): the half vector's angle to n is at least half ω's angle ψ to the mirror
// direction r (spherical midpoints), and D and cosˢ fall with their angles; for GGX
// G wz/(gi go) ≤ 1/(2 go), part 0's (1 − s) ≤ 1 and part 1's Schlick s = (1 − ω·h)⁵ is
// largest at ω's widest angle to v. wmax[p] = max_c |W_pc|. 0 where the whole cone lies
// below the horizon.
template <typename T>
TSH_INLINE T cone_bound(int64_t lobe, T e, T la2, T go, const T* axis, T cg, T sg, const T* n,
                        const T* r, const T* v, const T* wmax) {
  const T cn = axis[0] * n[0] + axis[1] * n[1] + axis[2] * n[2];
  if (cg >= T(0) && cn <= -sg) return T(0);
  const T ca = axis[0] * r[0] + axis[1] * r[1] + axis[2] * r[2];
  const T cpsi = ca >= cg ? T(1) : ca * cg + std::sqrt(std::max(T(1) - ca * ca, T(0))) * sg;
  if (lobe == kPhong)
    return wmax[0] * (e + T(2)) / T(2 * kPi) * std::pow(std::max(cpsi, T(0)), e);
  const T c2 = std::max(T(0.5) * (T(1) + cpsi), T(0));  // cos² of the half vector's angle
  if (lobe == kBlinnPhong) return wmax[0] * (e + T(8)) / T(8 * kPi) * std::pow(c2, T(0.5) * e);
  const T q = T(1) + (la2 - T(1)) * c2;
  const T cv = axis[0] * v[0] + axis[1] * v[1] + axis[2] * v[2];
  const T cw = cv <= -cg ? T(-1) : cv * cg - std::sqrt(std::max(T(1) - cv * cv, T(0))) * sg;
  const T s1 = T(1) - std::sqrt(std::max(T(0.5) * (T(1) + cw), T(0)));
  const T smax = s1 * s1 * s1 * s1 * s1;
  return la2 / (T(kPi) * q * q) / (T(2) * go) * (wmax[0] + wmax[1] * smax);
}

// f_p(ω, v) max(n·ω, 0) per part of a light at world direction d, in the pixel's frame F
// (rows t, b, n); false, with f = 0, where the light lies on or below the horizon
template <typename T>
TSH_INLINE bool light_response(int64_t lobe, T e, T la2, const T* F, const T* d, T so, T co,
                               T* f) {
  f[0] = f[1] = T(0);
  const T wz = F[6] * d[0] + F[7] * d[1] + F[8] * d[2];
  if (!(wz > T(0))) return false;
  const T wx = F[0] * d[0] + F[1] * d[1] + F[2] * d[2];
  const T wy = F[3] * d[0] + F[4] * d[1] + F[5] * d[2];
  brdf_eval(lobe, e, la2, wx, wy, wz, so, co, f);
  f[0] *= wz;
  f[1] *= wz;
  return true;
}

at::Tensor fis_forward(const at::Tensor& frames, const at::Tensor& sin_o, const at::Tensor& cos_o,
                       const at::Tensor& alpha, const at::Tensor& weights, const at::Tensor& dfg,
                       const at::Tensor& u, at::TensorList levels, double a1, double top,
                       int64_t B, int64_t lobe, double exponent, double bias,
                       const at::Tensor& light_dirs, const at::Tensor& light_phi,
                       double light_tol) {
  const auto dt = frames.scalar_type();
  TORCH_CHECK(dt == at::kFloat || dt == at::kDouble, "prefiltered kernel: float32 or float64, "
              "got ", dt);
  TORCH_CHECK(lobe >= 0 && lobe <= 2, "prefiltered kernel: lobe 0 (GGX), 1 (Blinn-Phong) or "
              "2 (Phong), got ", lobe);
  int64_t BC;
  check_chain(levels, a1, top, dt, BC);
  TORCH_CHECK(B >= 1 && BC % B == 0, "prefiltered kernel: B = ", B, " must divide B*C = ", BC);
  const int64_t C = BC / B;
  const int64_t P = lobe == kGGX ? 2 : 1;
  TORCH_CHECK(frames.device().is_cpu() && frames.dim() == 3 && frames.size(1) == 3 &&
              frames.size(2) == 3 && frames.is_contiguous(), "prefiltered kernel: frames "
              "(N, 3, 3) contiguous CPU, got ", frames.sizes());
  const int64_t N = frames.size(0);
  check_rows(sin_o, N, 0, dt, "sin_o");
  check_rows(cos_o, N, 0, dt, "cos_o");
  check_rows(alpha, N, 0, dt, "alpha");
  check_rows(dfg, N, P, dt, "dfg");
  TORCH_CHECK(weights.device().is_cpu() && weights.scalar_type() == dt && weights.dim() == 3 &&
              weights.size(0) == N && weights.size(1) == C && weights.size(2) == P &&
              weights.is_contiguous(), "prefiltered kernel: weights (", N, ", ", C, ", ", P,
              ") contiguous, got ", weights.sizes());
  TORCH_CHECK(u.device().is_cpu() && u.scalar_type() == dt && u.dim() == 2 && u.size(1) == 2 &&
              u.is_contiguous(), "prefiltered kernel: samples u (k, 2) contiguous (k = 0: "
              "split-sum), got ", u.sizes());
  const int64_t K = u.size(0);
  TORCH_CHECK(light_dirs.device().is_cpu() && light_phi.device().is_cpu() &&
              light_dirs.scalar_type() == dt && light_phi.scalar_type() == dt &&
              light_dirs.dim() == 3 && light_dirs.size(0) == B && light_dirs.size(2) == 3 &&
              light_phi.dim() == 3 && light_phi.size(0) == B &&
              light_phi.size(1) == light_dirs.size(1) && light_phi.size(2) == C &&
              light_dirs.is_contiguous() && light_phi.is_contiguous(),
              "prefiltered kernel: lights (B, M, 3) and (B, M, C) contiguous, got ",
              light_dirs.sizes(), " and ", light_phi.sizes());
  const int64_t M = light_dirs.size(1);
  TORCH_CHECK(light_tol >= 0 && std::isfinite(light_tol), "prefiltered kernel: light_tol "
              "must be finite and >= 0 (0: every light exactly), got ", light_tol);
  auto out = at::empty({B, N, C}, frames.options());
  AT_DISPATCH_FLOATING_TYPES(dt, "fis_forward", [&] {
    using T = scalar_t;
    const Chain<T> ch = make_chain<T>(levels, a1, top, BC);
    const T *Fp = frames.data_ptr<T>(), *so_p = sin_o.data_ptr<T>(), *co_p = cos_o.data_ptr<T>();
    const T *ap = alpha.data_ptr<T>(), *wp = weights.data_ptr<T>(), *dp = dfg.data_ptr<T>();
    const T *ldp = light_dirs.data_ptr<T>(), *lpp = light_phi.data_ptr<T>();
    T* o = out.data_ptr<T>();
    // per-sample constants: cos/sin 2πu₂, √u₁ (GGX) or cos θ, sin θ and pdf (cosˢ lobes)
    const T* up = u.data_ptr<T>();
    std::vector<T> cph(K), sph(K), r1(K), ct(K), st(K), pdf_c(K);
    const T e = T(std::max(exponent, 0.0));
    for (int64_t k = 0; k < K; ++k) {
      const T u1 = up[2 * k], u2 = up[2 * k + 1];
      cph[k] = std::cos(T(2 * kPi) * u2);
      sph[k] = std::sin(T(2 * kPi) * u2);
      r1[k] = std::sqrt(u1);
      ct[k] = std::pow(u1, T(1) / (e + T(1)));
      st[k] = std::sqrt(std::max(T(1) - ct[k] * ct[k], T(0)));
      pdf_c[k] = (e + T(1)) / T(2 * kPi) * std::pow(ct[k], e);
    }
    const T fp_scale = T(4 * kPi * double(K));
    const T fbias = T(bias);
    std::vector<LightTree<T>> trees;
    if (M > 0 && light_tol > 0)
      for (int64_t b = 0; b < B; ++b)
        trees.push_back(light_tree<T>(ldp + b * M * 3, lpp + b * M * C, M, C));
    struct Cut {
      T bound, val, fc[2];
      int64_t node;
    };
    const auto by_bound = [](const Cut& x, const Cut& y) { return x.bound < y.bound; };
    parallel_pixels(N, 256, [&](int64_t i0, int64_t i1) {
      T num[2][kMaxBC], L[kMaxBC], est[2][kMaxBC];
      std::vector<Cut> heap;
      if (!trees.empty()) heap.reserve(M);
      for (int64_t n = i0; n < i1; ++n) {
        const T* F = Fp + 9 * n;  // rows t, b, n
        const T so = so_p[n], co = co_p[n], a = ap[n];
        for (int64_t p = 0; p < P; ++p)
          for (int64_t i = 0; i < BC; ++i) num[p][i] = T(0);
        T den[2] = {T(0), T(0)};
        // GGX per pixel: the stretched view Vh = (vx, 0, vz)
        const T a2 = a * a;
        T vx = a * so, vz = co;
        const T vn = std::sqrt(vx * vx + vz * vz);
        vx = vx / vn;
        vz = vz / vn;
        const T s_mix = T(0.5) * (T(1) + vz);
        const T g1o = g1(co, a2);
        for (int64_t k = 0; k < K; ++k) {
          T lx, ly, lz, pdf, w0, w1 = T(0);
          if (lobe == kGGX) {
            const T t1 = r1[k] * cph[k];
            T t2 = r1[k] * sph[k];
            t2 = (T(1) - s_mix) * std::sqrt(std::max(T(1) - t1 * t1, T(0))) + s_mix * t2;
            const T tz = std::sqrt(std::max(T(1) - t1 * t1 - t2 * t2, T(0)));
            const T nx = -t2 * vz + tz * vx, ny = t1 + T(0) * vx, nz = t2 * vx + tz * vz;
            T hx = a * nx, hy = a * ny, hz = std::max(nz, T(0));
            const T hn = std::max(std::sqrt(hx * hx + hy * hy + hz * hz), T(1e-30));
            hx /= hn;
            hy /= hn;
            hz /= hn;
            const T vh = std::max(so * hx + co * hz, T(0));
            lx = T(2) * vh * hx - so;
            ly = T(2) * vh * hy - T(0);
            lz = T(2) * vh * hz - co;
            const T hz2 = hz * hz;
            const T q = hz2 * (a2 - T(1)) + T(1);
            const T D = a2 / (T(kPi) * (q * q));
            pdf = g1o * D / (T(4) * co);
            const T g = g1(lz, a2);
            const T s1 = T(1) - vh;
            const T sf = s1 * s1 * s1 * s1 * s1;
            w0 = g * (T(1) - sf);
            w1 = g * sf;
          } else if (lobe == kBlinnPhong) {
            const T hx = st[k] * cph[k], hy = st[k] * sph[k], hz = ct[k];
            const T vh = so * hx + co * hz;
            lx = T(2) * vh * hx - so;
            ly = T(2) * vh * hy - T(0);
            lz = T(2) * vh * hz - co;
            pdf = pdf_c[k] / (T(4) * std::max(vh, T(1e-30)));
            w0 = std::max(lz, T(0)) * std::max(vh, T(0));
          } else {
            lx = st[k] * cph[k] * co - ct[k] * so;
            ly = st[k] * sph[k] + T(0) * so;
            lz = st[k] * cph[k] * so + ct[k] * co;
            pdf = pdf_c[k];
            w0 = std::max(lz, T(0));
          }
          if (w0 == T(0) && w1 == T(0)) continue;  // adds nothing to num or den
          // local → world: Fᵀ l, normalised
          T x = lx * F[0] + ly * F[3] + lz * F[6];
          T y = lx * F[1] + ly * F[4] + lz * F[7];
          T z = lx * F[2] + ly * F[5] + lz * F[8];
          const T ln = std::max(std::sqrt(x * x + y * y + z * z), T(1e-30));
          x /= ln;
          y /= ln;
          z /= ln;
          const T af = std::min(std::sqrt(fbias / (fp_scale * std::max(pdf, T(1e-30)))), T(1));
          chain_read(ch, x, y, z, af, L);
          for (int64_t i = 0; i < BC; ++i) num[0][i] += L[i] * w0;
          den[0] += w0;
          if (P == 2) {
            for (int64_t i = 0; i < BC; ++i) num[1][i] += L[i] * w1;
            den[1] += w1;
          }
        }
        // ratio estimate; where a part's weights vanish (and for split-sum, k = 0, every
        // pixel), the chain at the mirror direction and the lobe's own α
        bool fallback = K == 0;
        for (int64_t p = 0; p < P; ++p) fallback |= !(den[p] > T(0));
        if (fallback) {
          const T rx = T(2) * co * F[6] - (co * F[6] + so * F[0]);
          const T ry = T(2) * co * F[7] - (co * F[7] + so * F[1]);
          const T rz = T(2) * co * F[8] - (co * F[8] + so * F[2]);
          chain_read(ch, rx, ry, rz, a, L);
        }
        for (int64_t p = 0; p < P; ++p)
          for (int64_t i = 0; i < BC; ++i)
            est[p][i] = den[p] > T(0) ? num[p][i] / den[p] : L[i];
        for (int64_t p = 0; p < P; ++p) {
          const T dv = dp[n * P + p];
          for (int64_t i = 0; i < BC; ++i) est[p][i] = dv * est[p][i];
        }
        const T la = lobe == kGGX ? std::max(a, T(0.02 * 0.02)) : a;  // the lights' lobe
        const T la2 = la * la;
        if (!trees.empty()) {  // a light cut per map (LightTree)
          const T go = co + std::sqrt(la2 + (T(1) - la2) * co * co);
          const T nw[3] = {F[6], F[7], F[8]};
          const T rw[3] = {co * F[6] - so * F[0], co * F[7] - so * F[1], co * F[8] - so * F[2]};
          const T vw[3] = {so * F[0] + co * F[6], so * F[1] + co * F[7], so * F[2] + co * F[8]};
          const T* Wn = wp + n * C * P;
          T wmax[2] = {T(0), T(0)};  // max_c |W_pc|: a node's bound in the pixel's units
          for (int64_t p = 0; p < P; ++p)
            for (int64_t c = 0; c < C; ++c) wmax[p] = std::max(wmax[p], std::abs(Wn[c * P + p]));
          for (int64_t b = 0; b < B; ++b) {
            const LightTree<T>& tr = trees[b];
            const T* db = ldp + b * M * 3;
            // the pixel's running value: the residual's part, then the cut's (float64: nodes
            // are taken out again)
            double S = 0;
            for (int64_t c = 0; c < C; ++c)
              for (int64_t p = 0; p < P; ++p) S += Wn[c * P + p] * est[p][b * C + c];
            heap.clear();
            const auto visit = [&](int64_t id) {
              T f[2];
              light_response(lobe, e, la2, F, db + 3 * tr.rep[id], so, co, f);
              const T* ph = tr.phi.data() + id * C;
              T val = T(0);
              for (int64_t c = 0; c < C; ++c)
                for (int64_t p = 0; p < P; ++p) val += f[p] * Wn[c * P + p] * ph[c];
              if (tr.left[id] < 0) {  // one light: exact
                for (int64_t p = 0; p < P; ++p)
                  if (f[p] != T(0))
                    for (int64_t c = 0; c < C; ++c) est[p][b * C + c] += f[p] * ph[c];
                S += val;
                return;
              }
              const T bound = tr.power[id] * cone_bound(lobe, e, la2, go, &tr.axis[3 * id],
                                                        tr.cos_g[id], tr.sin_g[id], nw, rw,
                                                        vw, wmax);
              if (!(bound > T(0))) return;  // the whole cone below the horizon
              S += val;
              heap.push_back({bound, val, {f[0], f[1]}, id});
              std::push_heap(heap.begin(), heap.end(), by_bound);
            };
            visit(0);
            while (!heap.empty() && heap.front().bound > light_tol * std::abs(S)) {
              std::pop_heap(heap.begin(), heap.end(), by_bound);
              const Cut top = heap.back();
              heap.pop_back();
              S -= top.val;
              visit(tr.left[top.node]);
              visit(tr.left[top.node] + 1);
            }
            for (const Cut& cut : heap) {
              const T* ph = tr.phi.data() + cut.node * C;
              for (int64_t p = 0; p < P; ++p)
                if (cut.fc[p] != T(0))
                  for (int64_t c = 0; c < C; ++c) est[p][b * C + c] += cut.fc[p] * ph[c];
            }
          }
        } else if (M > 0) {  // exact point lights, in the pixel's frame
          for (int64_t b = 0; b < B; ++b) {
            const T* db = ldp + b * M * 3;
            const T* pb = lpp + b * M * C;
            for (int64_t m = 0; m < M; ++m) {
              T f[2];
              if (!light_response(lobe, e, la2, F, db + 3 * m, so, co, f)) continue;
              for (int64_t p = 0; p < P; ++p) {
                if (f[p] == T(0)) continue;
                for (int64_t c = 0; c < C; ++c) est[p][b * C + c] += f[p] * pb[m * C + c];
              }
            }
          }
        }
        for (int64_t b = 0; b < B; ++b)
          for (int64_t c = 0; c < C; ++c) {
            T acc = T(0);
            for (int64_t p = 0; p < P; ++p) acc += wp[(n * C + c) * P + p] * est[p][b * C + c];
            o[(b * N + n) * C + c] = acc;
          }
      }
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(torch_sh_prefiltered, m) {
  m.def("chain_sample(Tensor dirs, Tensor alpha, Tensor[] levels, float a1, float top, "
        "int batch) -> Tensor");
  m.def("fis_forward(Tensor frames, Tensor sin_o, Tensor cos_o, Tensor alpha, Tensor weights, "
        "Tensor dfg, Tensor u, Tensor[] levels, float a1, float top, int batch, int lobe, "
        "float exponent, float bias, Tensor light_dirs, Tensor light_phi, float light_tol) "
        "-> Tensor");
}

TORCH_LIBRARY_IMPL(torch_sh_prefiltered, CPU, m) {
  m.impl("chain_sample", &chain_sample);
  m.impl("fis_forward", &fis_forward);
}
