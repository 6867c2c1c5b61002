// ARM pieces of the "neon" and "neon-dotprod" variants: 4x4 transposes for packing, fp16
// loads, the f32 traits, and the int8 dot-product policies for q8_body.h (SDOT with the
// dotprod extension, widening multiply vmull_s8 + pairwise accumulate without it). Works on
// aarch64 and on armv7 NEON (VFPv4).
#pragma once

#include <arm_neon.h>

#include <cstdint>
#include <cstring>

#include "kernels_internal.h"

namespace mut3r {
namespace kernels {
namespace {

#if defined(__aarch64__) || defined(__ARM_FP16_FORMAT_IEEE)
#define MUT3R_NEON_F16 1
#endif

inline void neon_transpose4_store(float32x4_t r0, float32x4_t r1, float32x4_t r2, float32x4_t r3,
                                  float* dst, int64_t ldd) {
  const float32x4x2_t t01 = vtrnq_f32(r0, r1), t23 = vtrnq_f32(r2, r3);
  vst1q_f32(dst + 0 * ldd, vcombine_f32(vget_low_f32(t01.val[0]), vget_low_f32(t23.val[0])));
  vst1q_f32(dst + 1 * ldd, vcombine_f32(vget_low_f32(t01.val[1]), vget_low_f32(t23.val[1])));
  vst1q_f32(dst + 2 * ldd, vcombine_f32(vget_high_f32(t01.val[0]), vget_high_f32(t23.val[0])));
  vst1q_f32(dst + 3 * ldd, vcombine_f32(vget_high_f32(t01.val[1]), vget_high_f32(t23.val[1])));
}

inline float32x4_t neon_load4_f16(const uint16_t* p) {
#ifdef MUT3R_NEON_F16
  return vcvt_f32_f16(vreinterpret_f16_u16(vld1_u16(p)));
#else
  const float v[4] = {fp16_bits_to_fp32(p[0]), fp16_bits_to_fp32(p[1]), fp16_bits_to_fp32(p[2]),
                      fp16_bits_to_fp32(p[3])};
  return vld1q_f32(v);
#endif
}

struct TraitsNeon {
#if defined(__aarch64__)
  using arch = xsimd::neon64;
  // f32 GEMM micro-tile 6 x 16 (gemm_f32_6x16_neon64), 32 q registers
  static constexpr int MR = 6, NRV = 4, KC = 256, TT = 4, KC_CONV = 256;
  static constexpr int ATT_BQ = 6, ATT_BKV = 4, ATT_DC = 4;
#else
  using arch = xsimd::neon;
  // f32 GEMM micro-tile 6 x 8 (gemm_f32_6x8_neon), 16 q registers
  static constexpr int MR = 6, NRV = 2, KC = 256, TT = 4, KC_CONV = 256;
  static constexpr int ATT_BQ = 4, ATT_BKV = 3, ATT_DC = 3;
#endif
  static void transpose_f32(const float* s, int64_t lds, float* d, int64_t ldd) {
    neon_transpose4_store(vld1q_f32(s), vld1q_f32(s + lds), vld1q_f32(s + 2 * lds), vld1q_f32(s + 3 * lds), d, ldd);
  }
  static void transpose_f16(const uint16_t* s, int64_t lds, float* d, int64_t ldd) {
    neon_transpose4_store(neon_load4_f16(s), neon_load4_f16(s + lds), neon_load4_f16(s + 2 * lds),
                          neon_load4_f16(s + 3 * lds), d, ldd);
  }
  static xsimd::batch<float, arch> load_f16(const uint16_t* p) { return neon_load4_f16(p); }
  static constexpr bool LANE_PERMUTE = false;  // no permute(): the upsampling's columns scalar
  static float hmax(xsimd::batch<float, arch> v) {
    const float32x4_t x = v;
    float32x2_t m = vpmax_f32(vget_low_f32(x), vget_high_f32(x));
    return vget_lane_f32(vpmax_f32(m, m), 0);
  }
  static xsimd::batch<float, arch> fp16_round(xsimd::batch<float, arch> v) {
#ifdef MUT3R_NEON_F16
    return vcvt_f32_f16(vcvt_f16_f32(v));
#else
    alignas(16) float t[4];
    v.store_aligned(t);
    for (float& e : t) e = kernels::fp16_round(e);
    return xsimd::batch<float, arch>::load_aligned(t);
#endif
  }
  static void (*const q8_linear)(const float*, int64_t, int64_t, const Matrix&, const float*, float*,
                                 int64_t, Epilogue, void*);
};

inline int32_t neon_load_i32(const int8_t* p) {
  int32_t v;
  std::memcpy(&v, p, 4);
  return v;
}

// Shared pieces of the int8 policies.
struct Q8NeonCommon {
  using VF = float32x4_t;
  static constexpr int LANES = 4, TG = 4;
  static constexpr bool OFFSET = false;
  static constexpr int32_t CVT_BIAS = 0;
  static VF zerof() { return vdupq_n_f32(0.0f); }
  static VF loadf(const float* p) { return vld1q_f32(p); }
  static void storef(float* p, VF v) { vst1q_f32(p, v); }
  static VF set1f(float v) { return vdupq_n_f32(v); }
  static VF mulf(VF a, VF b) { return vmulq_f32(a, b); }
  static VF fmaf(VF a, VF b, VF c) { return vfmaq_f32(c, a, b); }
  static void cvt_f16(const uint16_t* h, int n, float* d) {
    for (int i = 0; i < n; i += 4) vst1q_f32(d + i, neon_load4_f16(h + i));
  }
  // 4 columns: dst[g * ldd + t] = group g (bytes 4g..4g+3) of src[t], g < 8.
  static void transpose_groups(const uint8_t* const* src, int32_t* dst, int ldd, int32_t* colsum) {
    float* d = reinterpret_cast<float*>(dst);
    for (int h = 0; h < 2; h++) {
      float32x4_t r[4];
      for (int t = 0; t < 4; t++) {
        float tmp[4];
        std::memcpy(tmp, src[t] + 16 * h, 16);
        r[t] = vld1q_f32(tmp);
      }
      neon_transpose4_store(r[0], r[1], r[2], r[3], d + 4 * h * ldd, ldd);
    }
    for (int t = 0; t < 4; t++) colsum[t] = 0;
  }
  // The quantizer's pieces (see Q8Gemm::quantize_row): max |x| per block of 32 floats, and
  // q = trunc(|x * inv| + 0.5) * sign, the scalar rule, with inv = 1 / d per block.
  static void block_absmax(const float* x, int nb, float* amax) {
    for (int b = 0; b < nb; b++) {
      float32x4_t m = vabsq_f32(vld1q_f32(x + 32 * b));
      for (int i = 1; i < 8; i++) m = vmaxq_f32(m, vabsq_f32(vld1q_f32(x + 32 * b + 4 * i)));
      float32x2_t m2 = vpmax_f32(vget_low_f32(m), vget_high_f32(m));
      m2 = vpmax_f32(m2, m2);
      amax[b] = vget_lane_f32(m2, 0);
    }
  }
  // One-row products (Q8Gemm::gemv), one block at a time: acc += per lane the dot products of
  // 8 activation bytes a and 8 weight bytes w[0] (widening multiplies), times the block's
  // scale s[0].
  static constexpr int GV_BLOCKS = 1;
  static VF gv_dot(VF acc, const int8_t* a, const BlockQ8_0* w, const float* s) {
    int32x4_t sum = vdupq_n_s32(0);
    for (int h = 0; h < 2; h++) {
      const int8x16_t av = vld1q_s8(a + 16 * h), wv = vld1q_s8(w[0].qs + 16 * h);
      sum = vpadalq_s16(sum, vmull_s8(vget_low_s8(av), vget_low_s8(wv)));
      sum = vpadalq_s16(sum, vmull_s8(vget_high_s8(av), vget_high_s8(wv)));
    }
    return vfmaq_f32(acc, vcvtq_f32_s32(sum), vdupq_n_f32(s[0]));
  }
  static void quantize_blocks(const float* x, int nb, const float* inv, int8_t* q) {
    const float32x4_t half = vdupq_n_f32(0.5f), zero = vdupq_n_f32(0.0f);
    for (int b = 0; b < nb; b++) {
      const float32x4_t id = vdupq_n_f32(inv[b]);
      int16x4_t h[8];
      for (int i = 0; i < 8; i++) {
        const float32x4_t t = vmulq_f32(vld1q_f32(x + 32 * b + 4 * i), id);
        const int32x4_t u = vcvtq_s32_f32(vaddq_f32(vabsq_f32(t), half));
        h[i] = vmovn_s32(vbslq_s32(vcltq_f32(t, zero), vnegq_s32(u), u));
      }
      for (int i = 0; i < 4; i++)
        vst1_s8(q + 32 * b + 8 * i, vmovn_s16(vcombine_s16(h[2 * i], h[2 * i + 1])));
    }
  }
};

#if defined(__ARM_FEATURE_DOTPROD)
// int8_q8_4x12_neondot: s8 x s8 with SDOT (4-way dot products into int32 lanes).
struct Q8NeonDot : Q8NeonCommon {
  using VI = int32x4_t;
  using VB = int32x4_t;
  static constexpr int MR = 4, NRV = 3, KCB = 32;
  static VI zero() { return vdupq_n_s32(0); }
  static VI load(const int32_t* p) { return vld1q_s32(p); }
  static VB loadb(const int32_t* p) { return vld1q_s32(p); }
  static VI bcast(const int8_t* p) { return vdupq_n_s32(neon_load_i32(p)); }
  static VI prep(VI a) { return a; }
  static VI dot(VI acc, VI a, VI b) {
    return vdotq_s32(acc, vreinterpretq_s8_s32(b), vreinterpretq_s8_s32(a));
  }
  static float32x4_t tofloat(VI s) { return vcvtq_f32_s32(s); }
  // One-row products with SDOT (see Q8NeonCommon::gv_dot).
  static VF gv_dot(VF acc, const int8_t* a, const BlockQ8_0* w, const float* s) {
    int32x4_t sum = vdotq_s32(vdupq_n_s32(0), vld1q_s8(a), vld1q_s8(w[0].qs));
    sum = vdotq_s32(sum, vld1q_s8(a + 16), vld1q_s8(w[0].qs + 16));
    return vfmaq_f32(acc, vcvtq_f32_s32(sum), vdupq_n_f32(s[0]));
  }
};
#endif

// int8_q8_MRx8_neon: s8 x s8 by widening multiplies (vmull_s8) and pairwise accumulation into
// two int32 vectors per output vector, folded at the end of each block.
struct Q8NeonWiden : Q8NeonCommon {
  struct VI {
    int32x4_t lo, hi;
  };
#if defined(__aarch64__)
  static constexpr int MR = 4, NRV = 2, KCB = 32;
#else
  static constexpr int MR = 2, NRV = 2, KCB = 32;
#endif
  using VB = int8x16_t;
  static VI zero() { return {vdupq_n_s32(0), vdupq_n_s32(0)}; }
  static VI load(const int32_t*) { return zero(); }  // OFFSET is false: never used
  static VB loadb(const int32_t* p) { return vreinterpretq_s8_s32(vld1q_s32(p)); }
  static int8x16_t bcast(const int8_t* p) { return vreinterpretq_s8_s32(vdupq_n_s32(neon_load_i32(p))); }
  static int8x16_t prep(int8x16_t a) { return a; }
  static VI dot(VI acc, int8x16_t a, int8x16_t bb) {
    return {vpadalq_s16(acc.lo, vmull_s8(vget_low_s8(bb), vget_low_s8(a))),
            vpadalq_s16(acc.hi, vmull_s8(vget_high_s8(bb), vget_high_s8(a)))};
  }
  static float32x4_t tofloat(const VI& s) {
    const int32x4_t sum = vcombine_s32(vpadd_s32(vget_low_s32(s.lo), vget_high_s32(s.lo)),
                                       vpadd_s32(vget_low_s32(s.hi), vget_high_s32(s.hi)));
    return vcvtq_f32_s32(sum);
  }
};

}  // namespace
}  // namespace kernels
}  // namespace mut3r
