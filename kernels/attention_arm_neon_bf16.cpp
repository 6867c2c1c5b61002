// The aarch64 variants' attention with AttentionArgs::bf16 on the BF16 extension (Armv8.6,
// optional from Armv8.2): BFDOT adds two bf16 products to each fp32 lane, twice the
// multiply-adds of an FMA per instruction. The same attention body as every variant
// (simd_body.h) with the NEON traits and the bf16 pieces below; compiled with
// -march=armv8.2-a+bf16 and chosen at run time only where the kernel reports HWCAP2_BF16 (the
// neon and neon-dotprod variants do not need it).
#include "simd_body.h"
#include "arm_common.h"

namespace mut3r {
namespace kernels {
namespace {

struct TraitsNeonBf16 : TraitsNeon {
  using VF = xsimd::batch<float, arch>;
  static constexpr bool BF16_DOT = true;
  // acc + the products of the bf16 pairs in each 32-bit lane of a and b (their bits).
  static VF dot_bf16(VF acc, VF a, VF b) {
    return vbfdotq_f32(acc, vreinterpretq_bf16_f32(a), vreinterpretq_bf16_f32(b));
  }
  // 4 floats to bf16 (BFCVTN: nearest even), stored in order: 2 pairs at dst.
  static void store_bf16(VF x, float* dst) { vst1_bf16(reinterpret_cast<bfloat16_t*>(dst), vcvt_bf16_f32(x)); }
  // dst[d] = the pair (bf16 r0[d], bf16 r1[d]) for 4 d (r1 null: zeros).
  static void interleave_bf16(const float* r0, const float* r1, float* dst) {
    const uint16x4_t a = vreinterpret_u16_bf16(vcvt_bf16_f32(vld1q_f32(r0)));
    const uint16x4_t b = r1 ? vreinterpret_u16_bf16(vcvt_bf16_f32(vld1q_f32(r1))) : vdup_n_u16(0);
    vst1q_u16(reinterpret_cast<uint16_t*>(dst), vcombine_u16(vzip1_u16(a, b), vzip2_u16(a, b)));
  }
};

}  // namespace

void (*attention_neon_bf16())(const AttentionArgs& a) {
  return cpu().bf16 ? &Body<TraitsNeonBf16>::attention_bf16 : nullptr;
}

}  // namespace kernels
}  // namespace mut3r
