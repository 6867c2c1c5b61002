// x86 pieces shared by the AVX2 and AVX-512 variants: 8x8 transposes (f32 and fp16 source)
// for packing weight panels. static inline: each variant's source gets its own copy.
#pragma once

#include <immintrin.h>

#include <cstdint>

namespace mut3r {
namespace kernels {
namespace x86 {

// out[k] = column k of the 8 x 8 matrix whose rows are r[0..8).
static inline void transpose8(const __m256* r, __m256* out) {
  const __m256 t0 = _mm256_unpacklo_ps(r[0], r[1]), t1 = _mm256_unpackhi_ps(r[0], r[1]);
  const __m256 t2 = _mm256_unpacklo_ps(r[2], r[3]), t3 = _mm256_unpackhi_ps(r[2], r[3]);
  const __m256 t4 = _mm256_unpacklo_ps(r[4], r[5]), t5 = _mm256_unpackhi_ps(r[4], r[5]);
  const __m256 t6 = _mm256_unpacklo_ps(r[6], r[7]), t7 = _mm256_unpackhi_ps(r[6], r[7]);
  const __m256 u0 = _mm256_shuffle_ps(t0, t2, 0x44), u1 = _mm256_shuffle_ps(t0, t2, 0xee);
  const __m256 u2 = _mm256_shuffle_ps(t1, t3, 0x44), u3 = _mm256_shuffle_ps(t1, t3, 0xee);
  const __m256 u4 = _mm256_shuffle_ps(t4, t6, 0x44), u5 = _mm256_shuffle_ps(t4, t6, 0xee);
  const __m256 u6 = _mm256_shuffle_ps(t5, t7, 0x44), u7 = _mm256_shuffle_ps(t5, t7, 0xee);
  out[0] = _mm256_permute2f128_ps(u0, u4, 0x20);
  out[1] = _mm256_permute2f128_ps(u1, u5, 0x20);
  out[2] = _mm256_permute2f128_ps(u2, u6, 0x20);
  out[3] = _mm256_permute2f128_ps(u3, u7, 0x20);
  out[4] = _mm256_permute2f128_ps(u0, u4, 0x31);
  out[5] = _mm256_permute2f128_ps(u1, u5, 0x31);
  out[6] = _mm256_permute2f128_ps(u2, u6, 0x31);
  out[7] = _mm256_permute2f128_ps(u3, u7, 0x31);
}

static inline void transpose8_store(__m256 r0, __m256 r1, __m256 r2, __m256 r3, __m256 r4,
                                    __m256 r5, __m256 r6, __m256 r7, float* dst, int64_t ldd) {
  const __m256 r[8] = {r0, r1, r2, r3, r4, r5, r6, r7};
  __m256 c[8];
  transpose8(r, c);
  for (int k = 0; k < 8; k++) _mm256_storeu_ps(dst + k * ldd, c[k]);
}

// dst[k * ldd + j] = src[j * lds + k], j, k < 8; any alignment (the GEMM's panels are
// aligned, the planes of transpose() need not be).
static inline void transpose8_f32(const float* src, int64_t lds, float* dst, int64_t ldd) {
  transpose8_store(_mm256_loadu_ps(src), _mm256_loadu_ps(src + lds), _mm256_loadu_ps(src + 2 * lds),
                   _mm256_loadu_ps(src + 3 * lds), _mm256_loadu_ps(src + 4 * lds),
                   _mm256_loadu_ps(src + 5 * lds), _mm256_loadu_ps(src + 6 * lds),
                   _mm256_loadu_ps(src + 7 * lds), dst, ldd);
}

// Same, from 8 row pointers (rows of at least 8 floats, any alignment).
static inline void transpose8_f32_rows(const float* const* src, float* dst, int64_t ldd) {
  transpose8_store(_mm256_loadu_ps(src[0]), _mm256_loadu_ps(src[1]), _mm256_loadu_ps(src[2]),
                   _mm256_loadu_ps(src[3]), _mm256_loadu_ps(src[4]), _mm256_loadu_ps(src[5]),
                   _mm256_loadu_ps(src[6]), _mm256_loadu_ps(src[7]), dst, ldd);
}

static inline float hmax8(__m256 v) {
  __m128 m = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  m = _mm_max_ps(m, _mm_movehl_ps(m, m));
  m = _mm_max_ss(m, _mm_shuffle_ps(m, m, 1));
  return _mm_cvtss_f32(m);
}

// 4 floats rounded to fp16 and back (nearest even, exact in float).
static inline __m128 fp16_round4(__m128 v) {
  return _mm_cvtph_ps(_mm_cvtps_ph(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
}

static inline __m256 load8_f16(const uint16_t* p) {
  return _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p)));
}

static inline void transpose8_f16(const uint16_t* src, int64_t lds, float* dst, int64_t ldd) {
  transpose8_store(load8_f16(src), load8_f16(src + lds), load8_f16(src + 2 * lds),
                   load8_f16(src + 3 * lds), load8_f16(src + 4 * lds), load8_f16(src + 5 * lds),
                   load8_f16(src + 6 * lds), load8_f16(src + 7 * lds), dst, ldd);
}

}  // namespace x86
}  // namespace kernels
}  // namespace mut3r
