// The "avx2" variant: AVX2 + FMA + F16C. Compiled with -mavx2 -mfma -mf16c.
#include "simd_body.h"
#include "q8_body.h"
#include "q8_x86.h"
#include "x86_common.h"

namespace mut3r {
namespace kernels {

// AVX-VNNI int8 path, compiled separately with -mavxvnni (q8_x86_avxvnni.cpp), used when the
// CPU has it.
void q8_linear_avxvnni(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                       float* y, int64_t ldy, Epilogue ep, void* scratch);
void q8_install_avxvnni(IsaTable& t);  // Q8Gemm::install of that path

namespace {

void q8_linear_avx2(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                    float* y, int64_t ldy, Epilogue ep, void* scratch);

struct TraitsAvx2 {
  using arch = xsimd::fma3<xsimd::avx2>;
  // f32 GEMM micro-tile 6 x 16 (gemm_f32_6x16_avx2)
  static constexpr int MR = 6, NRV = 2, KC = 384, TT = 8;
  static constexpr int KC_CONV = KC;  // conv: same K block, panel-outer order
  static constexpr int ATT_BQ = 4, ATT_BKV = 3, ATT_DC = 3;
  static void transpose_f32(const float* s, int64_t lds, float* d, int64_t ldd) { x86::transpose8_f32(s, lds, d, ldd); }
  static void transpose_f16(const uint16_t* s, int64_t lds, float* d, int64_t ldd) { x86::transpose8_f16(s, lds, d, ldd); }
  static xsimd::batch<float, arch> load_f16(const uint16_t* p) { return x86::load8_f16(p); }
  static float hmax(xsimd::batch<float, arch> v) { return x86::hmax8(v); }
  // lane i of the result = t[idx[i]] (idx: 8 aligned int32 in 0..7)
  static constexpr bool LANE_PERMUTE = true;
  static xsimd::batch<float, arch> permute(xsimd::batch<float, arch> t, const int32_t* idx) {
    return _mm256_permutevar8x32_ps(t, _mm256_load_si256(reinterpret_cast<const __m256i*>(idx)));
  }
  static xsimd::batch<float, arch> fp16_round(xsimd::batch<float, arch> v) {
    return _mm256_cvtph_ps(_mm256_cvtps_ph(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
  }
  // rope2d's pairs when Q is not a multiple of 8
  using V4 = xsimd::batch<float, xsimd::sse4_2>;
  static V4 fp16_round(V4 v) { return x86::fp16_round4(v); }
  static constexpr auto q8_linear = &q8_linear_avx2;
};

using BodyAvx2 = Body<TraitsAvx2>;

void q8_linear_avx2(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                    float* y, int64_t ldy, Epilogue ep, void* scratch) {
  if (cpu().avxvnni) return q8_linear_avxvnni(x, M, ldx, W, bias, y, ldy, ep, scratch);
  Q8Gemm<Q8Avx2Madd, BodyAvx2>::linear(x, M, ldx, W, bias, y, ldy, ep, scratch);
}

}  // namespace

const IsaTable* isa_table_avx2() {
  const CpuFeatures& f = cpu();
  if (!(f.avx2 && f.fma && f.f16c)) return nullptr;
  static const IsaTable t = [&f] {
    IsaTable r = BodyAvx2::table("avx2", f.avxvnni ? "avx-vnni" : "avx2-maddubs");
    if (f.avxvnni)
      q8_install_avxvnni(r);
    else
      Q8Gemm<Q8Avx2Madd, BodyAvx2>::install(r);
    return r;
  }();
  return &t;
}

}  // namespace kernels
}  // namespace mut3r
