// The int8 path of the "avx2" variant on CPUs with AVX-VNNI (ymm vpdpbusd). Compiled with
// -mavx2 -mfma -mf16c -mavxvnni; called only when cpuid reports AVX-VNNI.
#include "simd_body.h"
#include "q8_body.h"
#include "q8_x86.h"
#include "x86_common.h"

namespace mut3r {
namespace kernels {
namespace {

struct TraitsAvxVnni {  // only the epilogue of the body is used here (the rest: unused)
  using arch = xsimd::fma3<xsimd::avx2>;
  [[maybe_unused]] static constexpr int MR = 6, NRV = 2, KC = 384, TT = 8;
  [[maybe_unused]] static constexpr int KC_CONV = KC;  // conv: same K block, panel-outer order
  [[maybe_unused]] static constexpr int ATT_BQ = 4, ATT_BKV = 3, ATT_DC = 3;
  static void transpose_f32(const float* s, int64_t lds, float* d, int64_t ldd) { x86::transpose8_f32(s, lds, d, ldd); }
  static void transpose_f16(const uint16_t* s, int64_t lds, float* d, int64_t ldd) { x86::transpose8_f16(s, lds, d, ldd); }
  static xsimd::batch<float, arch> load_f16(const uint16_t* p) { return x86::load8_f16(p); }
  static float hmax(xsimd::batch<float, arch> v) { return x86::hmax8(v); }
  static xsimd::batch<float, arch> fp16_round(xsimd::batch<float, arch> v) {
    return _mm256_cvtph_ps(_mm256_cvtps_ph(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
  }
  [[maybe_unused]] static constexpr void (*q8_linear)(const float*, int64_t, int64_t, const Matrix&, const float*,
                                     float*, int64_t, Epilogue, void*) = nullptr;
};

}  // namespace

void q8_linear_avxvnni(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                       float* y, int64_t ldy, Epilogue ep, void* scratch) {
  Q8Gemm<Q8AvxVnni, Body<TraitsAvxVnni>>::linear(x, M, ldx, W, bias, y, ldy, ep, scratch);
}

void q8_install_avxvnni(IsaTable& t) { Q8Gemm<Q8AvxVnni, Body<TraitsAvxVnni>>::install(t); }

}  // namespace kernels
}  // namespace mut3r
