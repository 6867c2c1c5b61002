// The f32 traits of the "avx512" variant, shared by its two sources: isa_x86_avx512.cpp (every
// kernel) and attention_x86_avx512bf16.cpp (the bf16 attention, which needs -mavx512bf16).
#pragma once

#include <immintrin.h>

#include <xsimd/xsimd.hpp>

#include "kernels.h"
#include "x86_common.h"

namespace mut3r {
namespace kernels {
namespace {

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
  // rope2d's pairs when Q is not a multiple of 16 (16 heads of 48: Q = 12)
  using V4 = xsimd::batch<float, xsimd::sse4_2>;
  static V4 fp16_round(V4 v) { return x86::fp16_round4(v); }
  // The int8 path, defined in isa_x86_avx512.cpp (the bf16 source never multiplies matrices).
  static void (*const q8_linear)(const float*, int64_t, int64_t, const Matrix&, const float*, float*,
                                 int64_t, Epilogue, void*);
};

}  // namespace
}  // namespace kernels
}  // namespace mut3r
