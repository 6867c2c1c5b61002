// x86 dot-product policies for the int8 path (q8_body.h): AVX-512 VNNI (zmm vpdpbusd),
// AVX-VNNI (ymm vpdpbusd) and plain AVX2 (vpmaddubsw + vpmaddwd with the sign trick). Each
// is compiled only in the source whose flags provide its instructions.
#pragma once

#include <immintrin.h>

#include <algorithm>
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

// int32 accumulators of the VNNI policies start at the bit pattern of 1.5 * 2^23 (CVT_BIAS): a
// block's sum s has |s| <= 32 * 127 * 128 < 2^22, so the accumulator then holds the bits of the
// float 1.5 * 2^23 + s, and one subtraction gives float(s) exactly. The subtraction runs on
// the FP adders; the conversion (vcvtdq2ps) competes with vpdpbusd for its ports (Zen 5, zmm).
constexpr int32_t kQ8CvtBias = 0x4B400000;
constexpr float kQ8CvtBiasF = 12582912.0f;  // 1.5 * 2^23

#if defined(__AVX2__)
// The VNNI policies' transpose_groups: 8 columns of a block into the panel (dst[g * ldd + t] =
// group g of src[t]) and colsum[t] = -128 * the sum of src[t]'s bytes, with `dot` a 256-bit
// vpdpbusd. The sums run as four independent pairs of dot products: one chain of eight was
// what packing waited on.
template <class Dot>
inline void q8_transpose_groups_vnni(const uint8_t* const* src, int32_t* dst, int ldd, int32_t* colsum,
                                     Dot dot) {
  __m256 r[8], c[8];
  for (int t = 0; t < 8; t++) r[t] = _mm256_loadu_ps(reinterpret_cast<const float*>(src[t]));
  x86::transpose8(r, c);
  const __m256i ones = _mm256_set1_epi8(1), zero = _mm256_setzero_si256();
  __m256i s[4];
  for (int g = 0; g < 4; g++)
    s[g] = dot(dot(zero, ones, _mm256_castps_si256(c[g])), ones, _mm256_castps_si256(c[g + 4]));
  for (int g = 0; g < 8; g++) _mm256_storeu_ps(reinterpret_cast<float*>(dst + g * ldd), c[g]);
  const __m256i sum = _mm256_add_epi32(_mm256_add_epi32(s[0], s[1]), _mm256_add_epi32(s[2], s[3]));
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(colsum), _mm256_slli_epi32(_mm256_sub_epi32(zero, sum), 7));
}
#endif

#if defined(__AVX512F__) && defined(__AVX512VNNI__)
// int8_q8_6x32_avx512vnni: u8 (q + 128) activations x s8 weights, 6 rows x 32 columns.
struct Q8Avx512Vnni {
  using VI = __m512i;
  using VB = __m512i;
  using VF = __m512;
  static constexpr int LANES = 16, MR = 6, NRV = 2, KCB = 128, TG = 8;
  static constexpr bool OFFSET = true;
  static constexpr int32_t CVT_BIAS = kQ8CvtBias;
  static VI zero() { return _mm512_setzero_si512(); }
  static VI load(const int32_t* p) { return _mm512_load_si512(p); }
  static VB loadb(const int32_t* p) { return _mm512_load_si512(p); }
  static VI bcast(const int8_t* p) { return _mm512_set1_epi32(load_i32(p)); }
  static VI prep(VI a) { return a; }
  static VI dot(VI acc, VI a, VI b) { return _mm512_dpbusd_epi32(acc, a, b); }
  static VF tofloat(VI s) { return _mm512_sub_ps(_mm512_castsi512_ps(s), _mm512_set1_ps(kQ8CvtBiasF)); }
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
  static void transpose_groups(const uint8_t* const* src, int32_t* dst, int ldd, int32_t* colsum) {
    q8_transpose_groups_vnni(src, dst, ldd, colsum,
                             [](__m256i a, __m256i u, __m256i b) { return _mm256_dpbusd_epi32(a, u, b); });
  }
  // One-row products (Q8Gemm::gemv), two blocks at a time: acc += per lane (8 of each block)
  // the 4-byte dot products of the activation bytes (q + 128) a and the weights w[i], less
  // 128 times the weights' sum, times the block's scale s[i].
  static constexpr int GV_BLOCKS = 2;
  static VF gv_dot(VF acc, const int8_t* a, const BlockQ8_0* w, const float* s) {
    const __m512i wv = _mm512_inserti64x4(
        _mm512_castsi256_si512(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(w[0].qs))),
        _mm256_loadu_si256(reinterpret_cast<const __m256i*>(w[1].qs)), 1);
    const __m512i su = _mm512_dpbusd_epi32(_mm512_setzero_si512(), _mm512_loadu_si512(a), wv);
    const __m512i sw = _mm512_dpbusd_epi32(_mm512_setzero_si512(), _mm512_set1_epi8(1), wv);
    const __m512 sc = _mm512_mask_blend_ps(__mmask16(0xFF00), _mm512_set1_ps(s[0]), _mm512_set1_ps(s[1]));
    return _mm512_fmadd_ps(_mm512_cvtepi32_ps(_mm512_sub_epi32(su, _mm512_slli_epi32(sw, 7))), sc, acc);
  }
  // max |x| of 16 blocks of 32 floats (the first n; the rest read as 0), reduced together:
  // four levels of shuffles for the 16 instead of a full horizontal reduction each.
  static __m512 absmax16(const float* x, int n) {
    __m512 m[16];
    for (int i = 0; i < 16; i++)
      m[i] = i < n ? _mm512_max_ps(_mm512_abs_ps(_mm512_loadu_ps(x + 32 * i)),
                                   _mm512_abs_ps(_mm512_loadu_ps(x + 32 * i + 16)))
                   : _mm512_setzero_ps();
    for (int i = 0; i < 8; i++)  // 128-bit quarters: [a0|a2, a1|a3, b0|b2, b1|b3]
      m[i] = _mm512_max_ps(_mm512_shuffle_f32x4(m[2 * i], m[2 * i + 1], 0x44),
                           _mm512_shuffle_f32x4(m[2 * i], m[2 * i + 1], 0xee));
    for (int i = 0; i < 4; i++)  // quarter j: 4 partial maxima of block 4i + j
      m[i] = _mm512_max_ps(_mm512_shuffle_f32x4(m[2 * i], m[2 * i + 1], 0x88),
                           _mm512_shuffle_f32x4(m[2 * i], m[2 * i + 1], 0xdd));
    for (int i = 0; i < 2; i++)  // quarter j: 2 partials of blocks 8i + j, then 8i + 4 + j
      m[i] = _mm512_max_ps(_mm512_shuffle_ps(m[2 * i], m[2 * i + 1], 0x44),
                           _mm512_shuffle_ps(m[2 * i], m[2 * i + 1], 0xee));
    // element 4j + k: block 4k + j
    const __m512 r = _mm512_max_ps(_mm512_shuffle_ps(m[0], m[1], 0x88), _mm512_shuffle_ps(m[0], m[1], 0xdd));
    return _mm512_permutexvar_ps(_mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15), r);
  }
  static void block_absmax(const float* x, int nb, float* amax) {
    for (int b = 0; b < nb; b += 16) {
      const int n = std::min(16, nb - b);
      _mm512_mask_storeu_ps(amax + b, __mmask16((1u << n) - 1), absmax16(x + 32 * b, n));
    }
  }
  // q + 128 (u8) of each block with inv[b] = 1 / d: trunc(t + 0.5 with the sign of t), t = x / d,
  // which is the scalar rule trunc(|t| + 0.5) * sign(t) (rounding is symmetric).
  // Two blocks at a time go to bytes through the saturating packs (the values are within
  // +-127) and one dword permute: fewer operations than a vpmovdb per 16 values.
  static void quantize_blocks(const float* x, int nb, const float* inv, int8_t* q) {
    const __m512i sign = _mm512_set1_epi32(int32_t(0x80000000u)), half = _mm512_set1_epi32(0x3f000000);
    // packs leave dword 4L + k = values 4L..4L+3 of vector k; dword j takes dword 4 (j % 4) + j / 4
    const __m512i order = _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15);
    for (int b = 0; b < nb; b += 2) {
      const int n = std::min(2, nb - b);  // blocks this step (an odd last one: zeros after it)
      __m512i r[4];
      for (int k = 0; k < 4; k++) {
        if (k >= 2 * n) { r[k] = _mm512_setzero_si512(); continue; }
        const __m512 t = _mm512_mul_ps(_mm512_loadu_ps(x + 32 * b + 16 * k), _mm512_set1_ps(inv[b + k / 2]));
        const __m512i h = _mm512_ternarylogic_epi32(_mm512_castps_si512(t), sign, half, 0xea);  // (t & sign) | 0.5
        r[k] = _mm512_cvttps_epi32(_mm512_add_ps(t, _mm512_castsi512_ps(h)));
      }
      const __m512i p = _mm512_packs_epi16(_mm512_packs_epi32(r[0], r[1]), _mm512_packs_epi32(r[2], r[3]));
      const __m512i u = _mm512_xor_si512(_mm512_permutexvar_epi32(order, p), _mm512_set1_epi8(char(0x80)));
      if (n == 2)
        _mm512_storeu_si512(q + 32 * b, u);
      else
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(q + 32 * b), _mm512_castsi512_si256(u));
    }
  }
};
#endif

#if defined(__AVX2__)
// Shared AVX2 quantizer pieces (see Q8Gemm::quantize_row): max |x| per block of 32 floats, and
// 32 floats -> 32 int8 with inv = 1 / d (OFFSET: q + 128 as u8).
inline void q8_block_absmax_avx2(const float* x, int nb, float* amax) {
  const __m256 sign = _mm256_set1_ps(-0.0f);
  for (int b = 0; b < nb; b++) {
    __m256 m = _mm256_andnot_ps(sign, _mm256_loadu_ps(x + 32 * b));
    for (int i = 1; i < 4; i++) m = _mm256_max_ps(m, _mm256_andnot_ps(sign, _mm256_loadu_ps(x + 32 * b + 8 * i)));
    amax[b] = x86::hmax8(m);
  }
}

template <bool OFFSET>
inline void q8_quantize_blocks_avx2(const float* x, int nb, const float* inv, int8_t* q) {
  const __m256 half = _mm256_set1_ps(0.5f), sign = _mm256_set1_ps(-0.0f);
  for (int b = 0; b < nb; b++) {
    const __m256 vid = _mm256_set1_ps(inv[b]);
    __m256i r[4];
    for (int i = 0; i < 4; i++) {
      const __m256 t = _mm256_mul_ps(_mm256_loadu_ps(x + 32 * b + 8 * i), vid);
      // trunc(t + 0.5 with the sign of t) = trunc(|t| + 0.5) * sign(t), the scalar rule
      const __m256i u = _mm256_cvttps_epi32(_mm256_add_ps(t, _mm256_or_ps(_mm256_and_ps(t, sign), half)));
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
  static constexpr int MR = 6, NRV = 2, KCB = 128;
  static constexpr bool OFFSET = true;
  static constexpr int32_t CVT_BIAS = kQ8CvtBias;
  static VF tofloat(VI s) { return _mm256_sub_ps(_mm256_castsi256_ps(s), _mm256_set1_ps(kQ8CvtBiasF)); }
  static VI prep(VI a) { return a; }
  static VI dot(VI acc, VI a, VI b) { return _mm256_dpbusd_avx_epi32(acc, a, b); }
  static void transpose_groups(const uint8_t* const* src, int32_t* dst, int ldd, int32_t* colsum) {
    q8_transpose_groups_vnni(src, dst, ldd, colsum,
                             [](__m256i a, __m256i u, __m256i b) { return _mm256_dpbusd_avx_epi32(a, u, b); });
  }
  static void block_absmax(const float* x, int nb, float* amax) { q8_block_absmax_avx2(x, nb, amax); }
  static void quantize_blocks(const float* x, int nb, const float* inv, int8_t* q) { q8_quantize_blocks_avx2<true>(x, nb, inv, q); }
  // One-row products, one block at a time (see Q8Avx512Vnni::gv_dot).
  static constexpr int GV_BLOCKS = 1;
  static VF gv_dot(VF acc, const int8_t* a, const BlockQ8_0* w, const float* s) {
    const __m256i wv = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(w[0].qs));
    const __m256i su = _mm256_dpbusd_avx_epi32(_mm256_setzero_si256(), _mm256_loadu_si256(reinterpret_cast<const __m256i*>(a)), wv);
    const __m256i sw = _mm256_dpbusd_avx_epi32(_mm256_setzero_si256(), _mm256_set1_epi8(1), wv);
    return _mm256_fmadd_ps(_mm256_cvtepi32_ps(_mm256_sub_epi32(su, _mm256_slli_epi32(sw, 7))), _mm256_set1_ps(s[0]), acc);
  }
};
#endif

// int8_q8_4x16_avx2: s8 x s8 through vpmaddubsw(|a|, sign(b, a)) + vpmaddwd (no VNNI).
struct Q8Avx2Madd : Q8Avx2Common {
  static constexpr int MR = 4, NRV = 2, KCB = 32;
  static constexpr bool OFFSET = false;
  static constexpr int32_t CVT_BIAS = 0;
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
  static void block_absmax(const float* x, int nb, float* amax) { q8_block_absmax_avx2(x, nb, amax); }
  static void quantize_blocks(const float* x, int nb, const float* inv, int8_t* q) { q8_quantize_blocks_avx2<false>(x, nb, inv, q); }
  // One-row products, one block at a time: acc += per lane the dot products of 4 activation
  // bytes a and 4 weight bytes w[0] (the sign trick, as dot()), times the block's scale s[0].
  static constexpr int GV_BLOCKS = 1;
  static VF gv_dot(VF acc, const int8_t* a, const BlockQ8_0* w, const float* s) {
    const __m256i av = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(a));
    const __m256i wv = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(w[0].qs));
    const __m256i p = _mm256_maddubs_epi16(_mm256_abs_epi8(av), _mm256_sign_epi8(wv, av));
    return _mm256_fmadd_ps(_mm256_cvtepi32_ps(_mm256_madd_epi16(p, _mm256_set1_epi16(1))), _mm256_set1_ps(s[0]), acc);
  }
};
#endif

}  // namespace
}  // namespace kernels
}  // namespace mut3r
