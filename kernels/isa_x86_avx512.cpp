// The "avx512" variant: AVX-512 F/BW/DQ/VL (+ VNNI for the int8 path). Compiled with
// -mavx512f -mavx512bw -mavx512dq -mavx512vl -mavx512vnni -mfma -mf16c (kernels/CMakeLists.txt).
#include "simd_body.h"
#include "q8_body.h"
#include "q8_x86.h"
#include "x86_avx512.h"

namespace mut3r {
namespace kernels {
namespace {

using BodyAvx512 = Body<TraitsAvx512>;

void q8_linear_avx512(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                      float* y, int64_t ldy, Epilogue ep, void* scratch) {
  Q8Gemm<Q8Avx512Vnni, BodyAvx512>::linear(x, M, ldx, W, bias, y, ldy, ep, scratch);
}

}  // namespace

void (*const TraitsAvx512::q8_linear)(const float*, int64_t, int64_t, const Matrix&, const float*,
                                      float*, int64_t, Epilogue, void*) = &q8_linear_avx512;

const IsaTable* isa_table_avx512() {
  const CpuFeatures& f = cpu();
  if (!(f.avx512f && f.avx512bw && f.avx512dq && f.avx512vl && f.avx512vnni && f.fma && f.f16c))
    return nullptr;
  static const IsaTable t = [] {
    IsaTable r = BodyAvx512::table("avx512", "avx512-vnni");
    Q8Gemm<Q8Avx512Vnni, BodyAvx512>::install(r);
    r.attention_bf16 = attention_avx512bf16();
    r.attention_bf16_path = r.attention_bf16 ? "avx512-bf16" : nullptr;
    return r;
  }();
  return &t;
}

}  // namespace kernels
}  // namespace mut3r
