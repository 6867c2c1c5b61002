// The "neon" variant: aarch64 ASIMD, or armv7 NEON with VFPv4 (fused multiply-add, fp16
// conversions). Compiled with -march=armv8-a (aarch64) or -mfpu=neon-vfpv4 (armv7). Its int8
// path multiplies with vmull_s8 (no dot-product instructions needed).
//
// isa_arm_neon_dotprod.cpp compiles this same source for "neon-dotprod" (MUT3R_NEON_DOTPROD
// defined): the same f32 body, the int8 path on SDOT.
#include "simd_body.h"
#include "q8_body.h"
#include "arm_common.h"

namespace mut3r {
namespace kernels {
namespace {

#ifdef MUT3R_NEON_DOTPROD
using Q8Neon = Q8NeonDot;
constexpr const char* kVariant = "neon-dotprod";
constexpr const char* kInt8Path = "neon-sdot";
inline bool cpu_has_variant(const CpuFeatures& f) { return f.neon && f.asimddp; }
#else
using Q8Neon = Q8NeonWiden;
constexpr const char* kVariant = "neon";
constexpr const char* kInt8Path = "neon-widening";
inline bool cpu_has_variant(const CpuFeatures& f) { return f.neon && f.vfpv4; }
#endif
using Q8GemmNeon = Q8Gemm<Q8Neon, Body<TraitsNeon>>;

}  // namespace

void (*const TraitsNeon::q8_linear)(const float*, int64_t, int64_t, const Matrix&, const float*,
                                    float*, int64_t, Epilogue, void*) = &Q8GemmNeon::linear;

#ifdef MUT3R_NEON_DOTPROD
const IsaTable* isa_table_neon_dotprod() {
#else
const IsaTable* isa_table_neon() {
#endif
  if (!cpu_has_variant(cpu())) return nullptr;
  static const IsaTable t = [] {
    IsaTable r = Body<TraitsNeon>::table(kVariant, kInt8Path);
    Q8GemmNeon::install(r);
    r.attention_bf16 = attention_neon_bf16();
    r.attention_bf16_path = r.attention_bf16 ? "neon-bf16" : nullptr;
    return r;
  }();
  return &t;
}

}  // namespace kernels
}  // namespace mut3r
