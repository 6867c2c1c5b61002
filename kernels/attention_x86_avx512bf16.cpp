// The avx512 variant's attention with AttentionArgs::bf16 on AVX-512 BF16: vdpbf16ps adds two
// bf16 products to each fp32 lane, twice the multiply-adds of an FMA per instruction. The
// same attention body as every variant (simd_body.h), with the avx512 traits and the bf16
// pieces below; compiled with the avx512 flags plus -mavx512bf16 and chosen at run time only
// on CPUs that report AVX512_BF16 (the variant itself does not need it).
#include "simd_body.h"
#include "x86_avx512.h"

namespace mut3r {
namespace kernels {
namespace {

struct TraitsAvx512Bf16 : TraitsAvx512 {
  using VF = xsimd::batch<float, arch>;
  static constexpr bool BF16_DOT = true;
  // acc + the products of the bf16 pairs in each 32-bit lane of a and b (their bits).
  static VF dot_bf16(VF acc, VF a, VF b) {
    return _mm512_dpbf16_ps(acc, (__m512bh)_mm512_castps_si512(a), (__m512bh)_mm512_castps_si512(b));
  }
  // 16 floats to bf16 (nearest even), stored in order: 8 pairs at dst (any alignment).
  static void store_bf16(VF x, float* dst) {
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(dst), (__m256i)_mm512_cvtneps_pbh(x));
  }
  // dst[d] = the pair (bf16 r0[d], bf16 r1[d]) for 16 d (r1 null: zeros); dst 64-byte aligned.
  static void interleave_bf16(const float* r0, const float* r1, float* dst) {
    const __m512 hi = r1 ? _mm512_loadu_ps(r1) : _mm512_setzero_ps();
    // words 0..15: r0, 16..31: r1; then word 2i = r0[i], 2i + 1 = r1[i]
    const __m512i both = (__m512i)_mm512_cvtne2ps_pbh(hi, _mm512_loadu_ps(r0));
    const __m512i idx = _mm512_set_epi16(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8,
                                         23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
    _mm512_store_si512(dst, _mm512_permutexvar_epi16(idx, both));
  }
};

}  // namespace

void (*attention_avx512bf16())(const AttentionArgs& a) {
  return cpu().avx512bf16 ? &Body<TraitsAvx512Bf16>::attention_bf16 : nullptr;
}

}  // namespace kernels
}  // namespace mut3r
