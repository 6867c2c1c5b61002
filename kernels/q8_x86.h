// x86 dot-product policies for the int8 path (q8_body.h): AVX-512 VNNI (zmm vpdpbusd),
// AVX-VNNI (ymm vpdpbusd) and plain AVX2 (vpmaddubsw + vpmaddwd with the sign trick). Each
// is compiled only in the source whose flags provide its instructions.
#pragma once

#include <immintrin.h>

#include <cstdint>
#include <cstring>

#include "x86_common.h"

namespace mut3r {
namespace kernels {
namespace {

inline int32_t load_i32(const int8_t* p) {
  int32_t v;
  std::memcpy(&v, p, 4);
  return v;
}

// Scalar part of the quantizer shared by the policies: d and 1/d of one block.
inline float q8_block_scale(float amax, float* id) {
  const float d = amax / 127.0f;
  *id = d > 0.0f ? 1.0f / d : 0.0f;
  return d;
}

#if defined(__AVX512F__) && defined(__AVX512VNNI__)
// int8_q8_4x48_avx512vnni: u8 (q + 128) activations x s8 weights, 4 rows x 48 columns.
struct Q8Avx512Vnni {
  using VI = __m512i;
  using VB = __m512i;
  using VF = __m512;
  static constexpr int LANES = 16, MR = 4, NRV = 3, KCB = 32, TG = 8;
  static constexpr bool OFFSET = true;
  static VI zero() { return _mm512_setzero_si512(); }
  static VI load(const int32_t* p) { return _mm512_load_si512(p); }
  static VB loadb(const int32_t* p) { return _mm512_load_si512(p); }
  static VI bcast(const int8_t* p) { return _mm512_set1_epi32(load_i32(p)); }
  static VI prep(VI a) { return a; }
  static VI dot(VI acc, VI a, VI b) { return _mm512_dpbusd_epi32(acc, a, b); }
  static VF tofloat(VI s) { return _mm512_cvtepi32_ps(s); }
  static VF zerof() { return _mm512_setzero_ps(); }
  static VF loadf(const float* p) { return _mm512_loadu_ps(p); }
  static void storef(float* p, VF v) { _mm512_storeu_ps(p, v); }
  static VF set1f(float v) { return _mm512_set1_ps(v); }
  static VF mulf(VF a, VF b) { return _mm512_mul_ps(a, b); }
  static VF fmaf(VF a, VF b, VF c) { return _mm512_fmadd_ps(a, b, c); }
  static void cvt_f16(const uint16_t* h, int n, float* d) {
    for (int i = 0; i < n; i += 16)
      _mm512_store_ps(d + i, _mm512_cvtph_ps(_mm256_load_si256(reinterpret_cast<const __m256i*>(h + i))));
  }
  // 8 columns: dst[g * ldd + t] = group g of src[t]; colsum[t] = -128 * sum of src[t]'s bytes.
  static void transpose_groups(const uint8_t* const* src, int32_t* dst, int ldd, int32_t* colsum) {
    x86::transpose8_f32_rows(reinterpret_cast<const float* const*>(src), reinterpret_cast<float*>(dst), ldd);
    __m256i s = _mm256_setzero_si256();
    const __m256i ones = _mm256_set1_epi8(1);
    for (int g = 0; g < 8; g++)
      s = _mm256_dpbusd_epi32(s, ones, _mm256_load_si256(reinterpret_cast<const __m256i*>(dst + g * ldd)));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(colsum), _mm256_slli_epi32(_mm256_sub_epi32(_mm256_setzero_si256(), s), 7));
  }
  static void quantize_row(const float* x, int64_t K, int8_t* q, float* d) {
    const __m512 half = _mm512_set1_ps(0.5f);
    const __m512i off = _mm512_set1_epi32(128);
    for (int64_t b = 0; b < K / 32; b++) {
      const __m512 v0 = _mm512_loadu_ps(x + 32 * b), v1 = _mm512_loadu_ps(x + 32 * b + 16);
      const float amax = _mm512_reduce_max_ps(_mm512_max_ps(_mm512_abs_ps(v0), _mm512_abs_ps(v1)));
      float id;
      d[b] = q8_block_scale(amax, &id);
      const __m512 vid = _mm512_set1_ps(id);
      __m512 t[2] = {_mm512_mul_ps(v0, vid), _mm512_mul_ps(v1, vid)};
      for (int h = 0; h < 2; h++) {
        __m512i r = _mm512_cvttps_epi32(_mm512_add_ps(_mm512_abs_ps(t[h]), half));
        const __mmask16 neg = _mm512_cmp_ps_mask(t[h], _mm512_setzero_ps(), _CMP_LT_OQ);
        r = _mm512_mask_sub_epi32(r, neg, _mm512_setzero_si512(), r);
        _mm_storeu_si128(reinterpret_cast<__m128i*>(q + 32 * b + 16 * h), _mm512_cvtepi32_epi8(_mm512_add_epi32(r, off)));
      }
    }
  }
};
#endif

#if defined(__AVX2__)
// Shared AVX2 quantizer: 32 floats -> 32 int8 (OFFSET: q + 128 as u8).
template <bool OFFSET>
inline void q8_quantize_row_avx2(const float* x, int64_t K, int8_t* q, float* d) {
  const __m256 half = _mm256_set1_ps(0.5f), sign = _mm256_set1_ps(-0.0f);
  for (int64_t b = 0; b < K / 32; b++) {
    __m256 v[4], a[4];
    for (int i = 0; i < 4; i++) {
      v[i] = _mm256_loadu_ps(x + 32 * b + 8 * i);
      a[i] = _mm256_andnot_ps(sign, v[i]);
    }
    __m256 m = _mm256_max_ps(_mm256_max_ps(a[0], a[1]), _mm256_max_ps(a[2], a[3]));
    __m128 m4 = _mm_max_ps(_mm256_castps256_ps128(m), _mm256_extractf128_ps(m, 1));
    m4 = _mm_max_ps(m4, _mm_movehl_ps(m4, m4));
    m4 = _mm_max_ss(m4, _mm_shuffle_ps(m4, m4, 1));
    float id;
    d[b] = q8_block_scale(_mm_cvtss_f32(m4), &id);
    const __m256 vid = _mm256_set1_ps(id);
    __m256i r[4];
    for (int i = 0; i < 4; i++) {
      const __m256 t = _mm256_mul_ps(v[i], vid);
      __m256i u = _mm256_cvttps_epi32(_mm256_add_ps(_mm256_andnot_ps(sign, t), half));
      u = _mm256_sign_epi32(u, _mm256_castps_si256(_mm256_or_ps(t, _mm256_set1_ps(1.0f))));  // sign of t (+0 -> +)
      r[i] = OFFSET ? _mm256_add_epi32(u, _mm256_set1_epi32(128)) : u;
    }
    const __m256i p01 = _mm256_packs_epi32(r[0], r[1]), p23 = _mm256_packs_epi32(r[2], r[3]);
    const __m256i p = OFFSET ? _mm256_packus_epi16(p01, p23) : _mm256_packs_epi16(p01, p23);
    const __m256i o = _mm256_permutevar8x32_epi32(p, _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(q + 32 * b), o);
  }
}

inline void q8_cvt_f16_avx2(const uint16_t* h, int n, float* d) {
  for (int i = 0; i < n; i += 8)
    _mm256_store_ps(d + i, _mm256_cvtph_ps(_mm_load_si128(reinterpret_cast<const __m128i*>(h + i))));
}

struct Q8Avx2Common {
  using VI = __m256i;
  using VB = __m256i;
  using VF = __m256;
  static constexpr int LANES = 8, TG = 8;
  static VI zero() { return _mm256_setzero_si256(); }
  static VI load(const int32_t* p) { return _mm256_load_si256(reinterpret_cast<const __m256i*>(p)); }
  static VB loadb(const int32_t* p) { return load(p); }
  static VI bcast(const int8_t* p) { return _mm256_set1_epi32(load_i32(p)); }
  static VF tofloat(VI s) { return _mm256_cvtepi32_ps(s); }
  static VF zerof() { return _mm256_setzero_ps(); }
  static VF loadf(const float* p) { return _mm256_loadu_ps(p); }
  static void storef(float* p, VF v) { _mm256_storeu_ps(p, v); }
  static VF set1f(float v) { return _mm256_set1_ps(v); }
  static VF mulf(VF a, VF b) { return _mm256_mul_ps(a, b); }
  static VF fmaf(VF a, VF b, VF c) { return _mm256_fmadd_ps(a, b, c); }
  static void cvt_f16(const uint16_t* h, int n, float* d) { q8_cvt_f16_avx2(h, n, d); }
};

#if defined(__AVXVNNI__)
// int8_q8_6x16_avxvnni: u8 (q + 128) x s8 with ymm vpdpbusd.
struct Q8AvxVnni : Q8Avx2Common {
  static constexpr int MR = 6, NRV = 2, KCB = 32;
  static constexpr bool OFFSET = true;
  static VI prep(VI a) { return a; }
  static VI dot(VI acc, VI a, VI b) { return _mm256_dpbusd_avx_epi32(acc, a, b); }
  static void transpose_groups(const uint8_t* const* src, int32_t* dst, int ldd, int32_t* colsum) {
    x86::transpose8_f32_rows(reinterpret_cast<const float* const*>(src), reinterpret_cast<float*>(dst), ldd);
    __m256i s = _mm256_setzero_si256();
    const __m256i ones = _mm256_set1_epi8(1);
    for (int g = 0; g < 8; g++)
      s = _mm256_dpbusd_avx_epi32(s, ones, _mm256_load_si256(reinterpret_cast<const __m256i*>(dst + g * ldd)));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(colsum), _mm256_slli_epi32(_mm256_sub_epi32(_mm256_setzero_si256(), s), 7));
  }
  static void quantize_row(const float* x, int64_t K, int8_t* q, float* d) { q8_quantize_row_avx2<true>(x, K, q, d); }
};
#endif

// int8_q8_4x16_avx2: s8 x s8 through vpmaddubsw(|a|, sign(b, a)) + vpmaddwd (no VNNI).
struct Q8Avx2Madd : Q8Avx2Common {
  static constexpr int MR = 4, NRV = 2, KCB = 32;
  static constexpr bool OFFSET = false;
  struct Prepped { __m256i abs, sgn; };
  static Prepped prep(VI a) { return {_mm256_abs_epi8(a), a}; }
  static VI dot(VI acc, const Prepped& a, VI b) {
    const __m256i p = _mm256_maddubs_epi16(a.abs, _mm256_sign_epi8(b, a.sgn));
    return _mm256_add_epi32(acc, _mm256_madd_epi16(p, _mm256_set1_epi16(1)));
  }
  static void transpose_groups(const uint8_t* const* src, int32_t* dst, int ldd, int32_t* colsum) {
    x86::transpose8_f32_rows(reinterpret_cast<const float* const*>(src), reinterpret_cast<float*>(dst), ldd);
    for (int t = 0; t < 8; t++) colsum[t] = 0;
  }
  static void quantize_row(const float* x, int64_t K, int8_t* q, float* d) { q8_quantize_row_avx2<false>(x, K, q, d); }
};
#endif

}  // namespace
}  // namespace kernels
}  // namespace mut3r
