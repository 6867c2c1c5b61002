// The "neon-dotprod" variant (aarch64 with the dot-product extension, e.g. Cortex-A55/A76 and
// later): the f32 body of "neon" compiled with -march=armv8.2-a+dotprod, and an int8 path on
// SDOT (vdotq_s32).
#include "simd_body.h"
#include "q8_body.h"
#include "arm_common.h"

namespace mut3r {
namespace kernels {
namespace {

void q8_linear_neon_dotprod(const float* x, int64_t M, int64_t ldx, const Matrix& W,
                            const float* bias, float* y, int64_t ldy, Epilogue ep, void* scratch) {
  Q8Gemm<Q8NeonDot, Body<TraitsNeon>>::linear(x, M, ldx, W, bias, y, ldy, ep, scratch);
}

}  // namespace

void (*const TraitsNeon::q8_linear)(const float*, int64_t, int64_t, const Matrix&, const float*,
                                    float*, int64_t, Epilogue, void*) = &q8_linear_neon_dotprod;

const IsaTable* isa_table_neon_dotprod() {
  const CpuFeatures& f = cpu();
  if (!(f.neon && f.asimddp)) return nullptr;
  static const IsaTable t = [] {
    IsaTable r = Body<TraitsNeon>::table("neon-dotprod", "neon-sdot");
    Q8Gemm<Q8NeonDot, Body<TraitsNeon>>::install(r);
    r.attention_bf16 = attention_neon_bf16();
    r.attention_bf16_path = r.attention_bf16 ? "neon-bf16" : nullptr;
    return r;
  }();
  return &t;
}

}  // namespace kernels
}  // namespace mut3r
