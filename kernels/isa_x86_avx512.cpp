// The "avx512" variant: AVX-512 F/BW/DQ/VL (+ VNNI for the int8 path). Compiled with
// -mavx512f -mavx512bw -mavx512dq -mavx512vl -mavx512vnni -mfma -mf16c (kernels/CMakeLists.txt).
#include "simd_body.h"
#include "q8_body.h"
#include "q8_x86.h"
#include "x86_common.h"

namespace mut3r {
namespace kernels {
namespace {

void q8_linear_avx512(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                      float* y, int64_t ldy, Epilogue ep, void* scratch);

struct TraitsAvx512 {
  using arch = xsimd::avx512bw;
  // f32 GEMM micro-tile: MR rows x NRV zmm columns (gemm_f32_MRx(16*NRV)_avx512)
  static constexpr int MR = 6, NRV = 4, KC = 1152, TT = 8;
  static constexpr int KC_CONV = KC;  // conv: same K block, panel-outer order
  static constexpr int ATT_BQ = 6, ATT_BKV = 4, ATT_DC = 4;
  static void transpose_f32(const float* s, int64_t lds, float* d, int64_t ldd) { x86::transpose8_f32(s, lds, d, ldd); }
  static void transpose_f16(const uint16_t* s, int64_t lds, float* d, int64_t ldd) { x86::transpose8_f16(s, lds, d, ldd); }
  static xsimd::batch<float, arch> load_f16(const uint16_t* p) {
    return _mm512_cvtph_ps(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p)));
  }
  static float hmax(xsimd::batch<float, arch> v) { return _mm512_reduce_max_ps(v); }
  // lane i of the result = t[idx[i]] (idx: 16 aligned int32 in 0..15)
  static constexpr bool LANE_PERMUTE = true;
  static xsimd::batch<float, arch> permute(xsimd::batch<float, arch> t, const int32_t* idx) {
    return _mm512_permutexvar_ps(_mm512_load_si512(idx), t);
  }
  static xsimd::batch<float, arch> fp16_round(xsimd::batch<float, arch> v) {
    return _mm512_cvtph_ps(_mm512_cvtps_ph(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
  }
  static constexpr auto q8_linear = &q8_linear_avx512;
};

using BodyAvx512 = Body<TraitsAvx512>;

void q8_linear_avx512(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                      float* y, int64_t ldy, Epilogue ep, void* scratch) {
  Q8Gemm<Q8Avx512Vnni, BodyAvx512>::linear(x, M, ldx, W, bias, y, ldy, ep, scratch);
}

}  // namespace

const IsaTable* isa_table_avx512() {
  const CpuFeatures& f = cpu();
  if (!(f.avx512f && f.avx512bw && f.avx512dq && f.avx512vl && f.avx512vnni && f.fma && f.f16c))
    return nullptr;
  static const IsaTable t = [] {
    IsaTable r = BodyAvx512::table("avx512", "avx512-vnni");
    using G = Q8Gemm<Q8Avx512Vnni, BodyAvx512>;
    r.peak_int8_gops = &G::peak;
    r.q8_quantize_planes = &G::quantize_planes;
    r.q8_act_from_blocks = &G::act_from_blocks;
    r.q8_gemm = &G::gemm;
    return r;
  }();
  return &t;
}

}  // namespace kernels
}  // namespace mut3r
