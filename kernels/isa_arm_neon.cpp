// The "neon" variant: aarch64 ASIMD, or armv7 NEON with VFPv4 (fused multiply-add, fp16
// conversions). Compiled with -march=armv8-a (aarch64) or -mfpu=neon-vfpv4 (armv7). Its int8
// path multiplies with vmull_s8 (no dot-product instructions needed).
#include "simd_body.h"
#include "q8_body.h"
#include "arm_common.h"

namespace mut3r {
namespace kernels {
namespace {

void q8_linear_neon(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                    float* y, int64_t ldy, Epilogue ep, void* scratch) {
  Q8Gemm<Q8NeonWiden, Body<TraitsNeon>>::linear(x, M, ldx, W, bias, y, ldy, ep, scratch);
}

}  // namespace

void (*const TraitsNeon::q8_linear)(const float*, int64_t, int64_t, const Matrix&, const float*,
                                    float*, int64_t, Epilogue, void*) = &q8_linear_neon;

const IsaTable* isa_table_neon() {
  const CpuFeatures& f = cpu();
  if (!(f.neon && f.vfpv4)) return nullptr;
  static const IsaTable t = [] {
    IsaTable r = Body<TraitsNeon>::table("neon", "neon-widening");
    Q8Gemm<Q8NeonWiden, Body<TraitsNeon>>::install(r);
    r.attention_bf16 = attention_neon_bf16();
    r.attention_bf16_path = r.attention_bf16 ? "neon-bf16" : nullptr;
    return r;
  }();
  return &t;
}

}  // namespace kernels
}  // namespace mut3r
