// Fused CPU forward of torch_sh.shade_diffuse's 9-term (l_max <= 2) path, no autograd:
// one pass over the pixels reading normals and albedo and writing albedo/π · nᵀMn.
//
// Same rounding steps as the eager reference (torch_sh/shading/diffuse.py, _quad_reference):
//   * normalisation as sh_basis: scale by the power of two of the largest |component|
//     (two exact factors), divide by the correctly rounded length; an infinite component
//     makes the row NaN, NaN stays NaN; a zero normal is background (output 0);
//   * E = (w0x + w1y + w2z + w3)x + (w4y + w5z + w6)y + (w7z + w8)z + w9, left to right,
//     no fused multiply-adds (built with -ffp-contract=off, as torch's separate ops);
//   * clamp: E < 0 → 0 (NaN kept, as clamp_min); out = valid ? E · albedo : 0.
// Layout: n (G, 3, N), albedo (G, C, N), out (max(G, B_l), C, N), each with unit pixel
// stride (other strides free); w (B_l, C, 10) contiguous; G and B_l broadcast (one is 1 or
// they are equal). One at::parallel_for over blocks of pixels (large grain).
// Loaded with sh_basis.cpp into one extension by torch_sh/_fused.py.

#include <ATen/ATen.h>
#include <ATen/MemoryOverlap.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>

#include "common.h"

namespace {

constexpr int64_t Q = 256;  // pixels per block (structure of arrays on the stack)

using torch_sh_kernels::normalize3;

struct Args {
  int64_t G, Bl, Bout, C, N;
  int64_t n0, n1, a0, a1, o0, o1;  // batch and channel strides of n, albedo, out
  bool clamp;
};

#define DIFFUSE_INLINE TSH_INLINE

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define DIFFUSE_AVX2 1
#include <immintrin.h>
// streaming (non-temporal) stores of one full block: the output is written once and not
// read back, so it bypasses the cache (no read for ownership), as a large memcpy does
__attribute__((target("avx2"))) void stream(float* o, const float* r) {
  for (int64_t i = 0; i < Q; i += 8) _mm256_stream_ps(o + i, _mm256_loadu_ps(r + i));
}
__attribute__((target("avx2"))) void stream(double* o, const double* r) {
  for (int64_t i = 0; i < Q; i += 4) _mm256_stream_pd(o + i, _mm256_loadu_pd(r + i));
}
#endif

template <bool CLAMP, bool NT, typename T>
DIFFUSE_INLINE void block(const Args& A, const T* __restrict nv, const T* __restrict av,
                  const T* __restrict wv, T* __restrict ov, int64_t i0, int64_t len) {
  alignas(32) T x[Q], y[Q], z[Q], valid[Q], res[Q];
  for (int64_t g = 0; g < A.G; ++g) {
    const T* px = nv + g * A.n0 + i0;
    const T* py = px + A.n1;
    const T* pz = py + A.n1;
    for (int64_t p = 0; p < len; ++p) {
      const T vx = px[p], vy = py[p], vz = pz[p];
      T X = vx, Y = vy, Z = vz;
      normalize3(X, Y, Z);
      x[p] = X;
      y[p] = Y;
      z[p] = Z;
      valid[p] = (vx != 0) | (vy != 0) | (vz != 0) ? T(1) : T(0);  // NaN ≠ 0: stays NaN
    }
    // output batches served by normals g: all of them when G == 1, else g itself
    const int64_t b0 = A.G == 1 ? 0 : g, b1 = A.G == 1 ? A.Bout : g + 1;
    for (int64_t b = b0; b < b1; ++b) {
      const int64_t bl = A.Bl == 1 ? 0 : b;
      for (int64_t c = 0; c < A.C; ++c) {
        const T* w = wv + (bl * A.C + c) * 10;
        const T w0 = w[0], w1 = w[1], w2 = w[2], w3 = w[3], w4 = w[4], w5 = w[5], w6 = w[6],
                w7 = w[7], w8 = w[8], w9 = w[9];
        const T* al = av + g * A.a0 + c * A.a1 + i0;
        T* o = ov + b * A.o0 + c * A.o1 + i0;
        for (int64_t p = 0; p < len; ++p) {
          const T X = x[p], Y = y[p], Z = z[p];
          T E = ((((w0 * X + w1 * Y) + w2 * Z) + w3) * X + ((w4 * Y + w5 * Z) + w6) * Y) +
                (w7 * Z + w8) * Z;
          E = E + w9;
          if constexpr (CLAMP) E = E < 0 ? T(0) : E;
          const T r = E * al[p];
          res[p] = valid[p] != 0 ? r : T(0);
        }
#ifdef DIFFUSE_AVX2
        if constexpr (NT) {
          if (len == Q && reinterpret_cast<uintptr_t>(o) % 32 == 0) {
            stream(o, res);
            continue;
          }
        }
#endif
        std::memcpy(o, res, sizeof(T) * len);
      }
    }
  }
}

template <typename T>
void run_plain(const Args& A, const T* n, const T* a, const T* w, T* o, int64_t i0, int64_t len) {
  if (A.clamp) return block<true, false, T>(A, n, a, w, o, i0, len);
  block<false, false, T>(A, n, a, w, o, i0, len);
}
#ifdef DIFFUSE_AVX2
// AVX2 build of the same code: wider vectors, identical IEEE operations (no FMA)
template <typename T>
__attribute__((target("avx2"))) void run_avx2(const Args& A, const T* n, const T* a,
                                              const T* w, T* o, int64_t i0, int64_t len) {
  if (A.clamp) block<true, true, T>(A, n, a, w, o, i0, len);
  else block<false, true, T>(A, n, a, w, o, i0, len);
  _mm_sfence();  // streamed stores visible before the task ends
}
#endif

void diffuse_quad(const at::Tensor& n, const at::Tensor& alb, const at::Tensor& w_in,
                  bool clamp, at::Tensor out) {
  TORCH_CHECK(n.device().is_cpu() && alb.device().is_cpu() && w_in.device().is_cpu() &&
                  out.device().is_cpu(),
              "diffuse fused kernel: expected CPU tensors");
  TORCH_CHECK(n.scalar_type() == at::kFloat || n.scalar_type() == at::kDouble,
              "diffuse fused kernel: expected float32 or float64, got ", n.scalar_type());
  TORCH_CHECK(alb.scalar_type() == n.scalar_type() && w_in.scalar_type() == n.scalar_type() &&
                  out.scalar_type() == n.scalar_type(),
              "diffuse fused kernel: expected one dtype for n, albedo, w and out");
  TORCH_CHECK(n.dim() == 3 && n.size(1) == 3, "diffuse fused kernel: expected n (G, 3, N), got ",
              n.sizes());
  const int64_t G = n.size(0), N = n.size(2);
  TORCH_CHECK(alb.dim() == 3 && alb.size(0) == G && alb.size(2) == N,
              "diffuse fused kernel: expected albedo (", G, ", C, ", N, "), got ", alb.sizes());
  const int64_t C = alb.size(1);
  TORCH_CHECK(w_in.dim() == 3 && w_in.size(1) == C && w_in.size(2) == 10,
              "diffuse fused kernel: expected w (B_l, ", C, ", 10), got ", w_in.sizes());
  const int64_t Bl = w_in.size(0);
  TORCH_CHECK(G == Bl || G == 1 || Bl == 1, "diffuse fused kernel: batches ", G, " and ", Bl,
              " do not broadcast");
  const int64_t Bout = Bl == 1 ? G : Bl;
  TORCH_CHECK(out.dim() == 3 && out.size(0) == Bout && out.size(1) == C && out.size(2) == N,
              "diffuse fused kernel: expected out (", Bout, ", ", C, ", ", N, "), got ",
              out.sizes());
  TORCH_CHECK((N <= 1 || (n.stride(2) == 1 && alb.stride(2) == 1 && out.stride(2) == 1)),
              "diffuse fused kernel: expected unit pixel strides");
  at::assert_no_internal_overlap(out);  // an expanded out: one value written twice
  at::assert_no_partial_overlap(out, n);
  at::assert_no_partial_overlap(out, alb);
  if (N == 0 || C == 0 || Bout == 0) return;
  const at::Tensor w = w_in.contiguous();
  const Args A{G, Bl, Bout, C, N, n.stride(0), n.stride(1), alb.stride(0), alb.stride(1),
               out.stride(0), out.stride(1), clamp};
#ifdef DIFFUSE_AVX2
  static const bool avx2 = __builtin_cpu_supports("avx2");
#endif
  AT_DISPATCH_FLOATING_TYPES(n.scalar_type(), "diffuse_quad", [&] {
    const scalar_t* nv = n.data_ptr<scalar_t>();
    const scalar_t* av = alb.data_ptr<scalar_t>();
    const scalar_t* wv = w.data_ptr<scalar_t>();
    scalar_t* ov = out.data_ptr<scalar_t>();
    const int64_t nblocks = (N + Q - 1) / Q;
    // grain: about 2^15 pixels per task, so small inputs stay on the calling thread
    at::parallel_for(0, nblocks, std::max<int64_t>(1, (int64_t(1) << 15) / Q),
                     [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k) {
        const int64_t i0 = k * Q, len = std::min(Q, N - i0);
#ifdef DIFFUSE_AVX2
        if (avx2) {
          run_avx2<scalar_t>(A, nv, av, wv, ov, i0, len);
          continue;
        }
#endif
        run_plain<scalar_t>(A, nv, av, wv, ov, i0, len);
      }
    });
  });
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(torch_sh, m) {
  m.def("diffuse_quad(Tensor n, Tensor albedo, Tensor w, bool clamp, Tensor(a!) out) -> ()");
}

TORCH_LIBRARY_IMPL(torch_sh, CPU, m) {
  m.impl("diffuse_quad", &diffuse_quad);
}
