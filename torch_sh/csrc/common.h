// Shared by the fused kernels: compiler attributes, the AVX2 in-register transposes (8x8
// float, 4x4 double; sh_basis.cpp, rotation.cpp) and the scalar normalisation of a 3-vector
// (diffuse.cpp, glossy.cpp). Header-only; each extension compiles its own copy.
// torch_sh._fused hashes this file with the sources of every family.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>

#if defined(__GNUC__)
#define TSH_INLINE inline __attribute__((always_inline))
#else
#define TSH_INLINE inline
#endif
#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define TSH_AVX2_VARIANT 1
#define TSH_AVX2 __attribute__((target("avx2,fma")))
#include <immintrin.h>
#endif

namespace torch_sh_kernels {
#ifdef TSH_AVX2_VARIANT
TSH_AVX2 inline void transpose8(__m256 r[8]) {
  const __m256 t0 = _mm256_unpacklo_ps(r[0], r[1]), t1 = _mm256_unpackhi_ps(r[0], r[1]);
  const __m256 t2 = _mm256_unpacklo_ps(r[2], r[3]), t3 = _mm256_unpackhi_ps(r[2], r[3]);
  const __m256 t4 = _mm256_unpacklo_ps(r[4], r[5]), t5 = _mm256_unpackhi_ps(r[4], r[5]);
  const __m256 t6 = _mm256_unpacklo_ps(r[6], r[7]), t7 = _mm256_unpackhi_ps(r[6], r[7]);
  const __m256 s0 = _mm256_shuffle_ps(t0, t2, 0x44), s1 = _mm256_shuffle_ps(t0, t2, 0xEE);
  const __m256 s2 = _mm256_shuffle_ps(t1, t3, 0x44), s3 = _mm256_shuffle_ps(t1, t3, 0xEE);
  const __m256 s4 = _mm256_shuffle_ps(t4, t6, 0x44), s5 = _mm256_shuffle_ps(t4, t6, 0xEE);
  const __m256 s6 = _mm256_shuffle_ps(t5, t7, 0x44), s7 = _mm256_shuffle_ps(t5, t7, 0xEE);
  r[0] = _mm256_permute2f128_ps(s0, s4, 0x20);
  r[1] = _mm256_permute2f128_ps(s1, s5, 0x20);
  r[2] = _mm256_permute2f128_ps(s2, s6, 0x20);
  r[3] = _mm256_permute2f128_ps(s3, s7, 0x20);
  r[4] = _mm256_permute2f128_ps(s0, s4, 0x31);
  r[5] = _mm256_permute2f128_ps(s1, s5, 0x31);
  r[6] = _mm256_permute2f128_ps(s2, s6, 0x31);
  r[7] = _mm256_permute2f128_ps(s3, s7, 0x31);
}

TSH_AVX2 inline void transpose4(__m256d r[4]) {
  const __m256d t0 = _mm256_unpacklo_pd(r[0], r[1]), t1 = _mm256_unpackhi_pd(r[0], r[1]);
  const __m256d t2 = _mm256_unpacklo_pd(r[2], r[3]), t3 = _mm256_unpackhi_pd(r[2], r[3]);
  r[0] = _mm256_permute2f128_pd(t0, t2, 0x20);
  r[1] = _mm256_permute2f128_pd(t1, t3, 0x20);
  r[2] = _mm256_permute2f128_pd(t0, t2, 0x31);
  r[3] = _mm256_permute2f128_pd(t1, t3, 0x31);
}
#endif

// IEEE layout of T: unsigned/signed integers of its width, mantissa bits, exponent bias
template <typename T> struct DBits;
template <> struct DBits<float> {
  using U = uint32_t;
  using I = int32_t;
  static constexpr int kMant = 23, kBias = 127;
};
template <> struct DBits<double> {
  using U = uint64_t;
  using I = int64_t;
  static constexpr int kMant = 52, kBias = 1023;
};

// basis.normalize_dirs: scale by the power of two of the largest |component| (two exact
// factors), divide by the correctly rounded length; zero stays zero, inf/NaN → NaN
template <typename T>
TSH_INLINE void normalize3(T& x, T& y, T& z) {
  using B = DBits<T>;
  using U = typename B::U;
  using I = typename B::I;
  const T big = std::max(std::max(std::abs(x), std::abs(y)), std::abs(z));
  U u;
  std::memcpy(&u, &big, sizeof u);
  const I e = static_cast<I>(u >> B::kMant) - (B::kBias - 1);
  const I k1 = (-e) >> 1, k2 = -e - k1;
  const U b1 = static_cast<U>(k1 + B::kBias) << B::kMant;
  const U b2 = static_cast<U>(k2 + B::kBias) << B::kMant;
  T f1, f2;
  std::memcpy(&f1, &b1, sizeof f1);
  std::memcpy(&f2, &b2, sizeof f2);
  const T X = (x * f1) * f2, Y = (y * f1) * f2, Z = (z * f1) * f2;
  T n2 = X * X + Y * Y + Z * Z;
  n2 = n2 + (n2 - n2);  // an infinite component makes the row NaN
  const bool zero = n2 == 0;
  const T l = std::sqrt(zero ? T(1) : n2);
  x = zero ? T(0) : X / l;
  y = zero ? T(0) : Y / l;
  z = zero ? T(0) : Z / l;
}
}  // namespace torch_sh_kernels
