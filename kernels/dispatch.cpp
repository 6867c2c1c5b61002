// Run-time choice of the instruction-set variant and the public entry points, each a jump
// through the active variant's table. CPU features: cpuid/xgetbv on x86-64, getauxval on
// Linux ARM. Nothing here allocates (the choice is made before any frame runs).
#include <algorithm>
#include <atomic>
#include <ctime>
#include <cstdio>
#include <cstdlib>
#include <cstring>

#include "kernels.h"
#include "kernels_internal.h"

#ifdef _OPENMP
#include <omp.h>
#endif

#if defined(__x86_64__) || defined(__i386__)
#include <cpuid.h>
#define MUT3R_X86 1
#endif
#if (defined(__aarch64__) || defined(__arm__)) && defined(__linux__)
#include <sys/auxv.h>
#define MUT3R_LINUX_ARM 1
#endif

namespace mut3r {
namespace kernels {

// Variants this build does not compile (the build defines MUT3R_HAVE_<ISA> for those it does).
#ifndef MUT3R_HAVE_AVX2
const IsaTable* isa_table_avx2() { return nullptr; }
#endif
#ifndef MUT3R_HAVE_AVX512
const IsaTable* isa_table_avx512() { return nullptr; }
#endif
#ifndef MUT3R_HAVE_AVX512BF16
void (*attention_avx512bf16())(const AttentionArgs& a) { return nullptr; }
#endif
#ifndef MUT3R_HAVE_NEON_BF16
void (*attention_neon_bf16())(const AttentionArgs& a) { return nullptr; }
#endif
#ifndef MUT3R_HAVE_NEON
const IsaTable* isa_table_neon() { return nullptr; }
#endif
#ifndef MUT3R_HAVE_NEON_DOTPROD
const IsaTable* isa_table_neon_dotprod() { return nullptr; }
#endif

namespace {

// Scalar peak loops of the generic variant (12 independent chains).
double generic_clock() {
#ifdef _OPENMP
  return omp_get_wtime();
#else
  return double(std::clock()) / CLOCKS_PER_SEC;
#endif
}

double peak_f32_generic(int threads) {
  const long iters = 20000000;
  double best = 0;
  for (int rep = 0; rep < 3; rep++) {
    const double t0 = generic_clock();
    float sink = 0;
#pragma omp parallel num_threads(threads) reduction(+ : sink)
    {
      float a[12];
      for (int i = 0; i < 12; i++) a[i] = float(i) * 1e-3f;
      volatile float bv = 0.999f, cv = 1e-4f;
      const float b = bv, c = cv;
      for (long it = 0; it < iters; it++)
        for (int i = 0; i < 12; i++) a[i] = a[i] * b + c;
      for (int i = 0; i < 12; i++) sink += a[i];
    }
    const double t = generic_clock() - t0;
    best = std::max(best, double(iters) * 12 * 2 * threads / t * 1e-9 + 0 * double(sink));
  }
  return best;
}

double peak_int8_generic(int threads) {
  const long iters = 20000000;
  double best = 0;
  for (int rep = 0; rep < 3; rep++) {
    const double t0 = generic_clock();
    int32_t sink = 0;
#pragma omp parallel num_threads(threads) reduction(+ : sink)
    {
      int32_t a[12];
      for (int i = 0; i < 12; i++) a[i] = i;
      volatile int32_t bv = 3, cv = 5;
      const int32_t b = bv, c = cv;
      for (long it = 0; it < iters; it++)  // dependent multiply-add chains: nothing to fold
        for (int i = 0; i < 12; i++) a[i] = a[i] * b + c;
      for (int i = 0; i < 12; i++) sink += a[i];
    }
    const double t = generic_clock() - t0;
    best = std::max(best, double(iters) * 12 * 2 * threads / t * 1e-9 + 0 * double(sink));
  }
  return best;
}

}  // namespace

const IsaTable& isa_table_generic() {
  static const IsaTable t = {
      "generic",          linear_generic,
      attention_generic,  conv2d_generic,
      layernorm_generic,  gelu_generic,
      silu_generic,       rope2d_generic,
      conv_transpose_k_eq_s_generic, upsample2x_bilinear_ac_generic,
      transpose_generic,
      "scalar",           peak_f32_generic,
      peak_int8_generic,  q8_quantize_planes_generic,
      q8_act_from_blocks_generic, q8_gemm_generic,
      layernorm_q8_generic,
      nullptr,            nullptr,
  };
  return t;
}

namespace {

CpuFeatures detect() {
  CpuFeatures f;
#ifdef MUT3R_X86
  unsigned a, b, c, d;
  if (__get_cpuid_max(0, nullptr) >= 7) {
    __cpuid(1, a, b, c, d);
    const bool osxsave = (c >> 27) & 1, avx = (c >> 28) & 1;
    f.fma = (c >> 12) & 1;
    f.f16c = (c >> 29) & 1;
    unsigned long long xcr0 = 0;
    if (osxsave) {
      unsigned lo, hi;
      __asm__ volatile("xgetbv" : "=a"(lo), "=d"(hi) : "c"(0));
      xcr0 = (static_cast<unsigned long long>(hi) << 32) | lo;
    }
    const bool ymm_os = avx && (xcr0 & 0x6) == 0x6;
    const bool zmm_os = ymm_os && (xcr0 & 0xe0) == 0xe0;
    __cpuid_count(7, 0, a, b, c, d);
    f.avx2 = ymm_os && ((b >> 5) & 1);
    f.avx512f = zmm_os && ((b >> 16) & 1);
    f.avx512dq = zmm_os && ((b >> 17) & 1);
    f.avx512bw = zmm_os && ((b >> 30) & 1);
    f.avx512vl = zmm_os && ((b >> 31) & 1);
    f.avx512vnni = zmm_os && ((c >> 11) & 1);
    __cpuid_count(7, 1, a, b, c, d);
    f.avxvnni = ymm_os && ((a >> 4) & 1);
    f.avx512bf16 = zmm_os && ((a >> 5) & 1);
    if (!ymm_os) f.fma = f.f16c = false;
  }
#endif
#ifdef MUT3R_LINUX_ARM
  const unsigned long hw = getauxval(AT_HWCAP);
#if defined(__aarch64__)
  f.neon = (hw >> 1) & 1;      // HWCAP_ASIMD
  f.vfpv4 = f.neon;
  f.asimddp = (hw >> 20) & 1;  // HWCAP_ASIMDDP
  f.bf16 = (getauxval(AT_HWCAP2) >> 14) & 1;  // HWCAP2_BF16
#else
  f.neon = (hw >> 12) & 1;   // HWCAP_NEON
  f.vfpv4 = (hw >> 16) & 1;  // HWCAP_VFPv4 (fused multiply-add, half conversions)
#endif
#elif defined(__aarch64__)
  f.neon = f.vfpv4 = true;  // ASIMD is part of the aarch64 base
#endif
  return f;
}

// Candidates, worst first.
struct Candidate {
  const char* name;
  const IsaTable* (*table)();
};
const IsaTable* generic_ptr() { return &isa_table_generic(); }
const Candidate kCandidates[] = {
    {"generic", generic_ptr},        {"avx2", isa_table_avx2},
    {"avx512", isa_table_avx512},    {"neon", isa_table_neon},
    {"neon-dotprod", isa_table_neon_dotprod},
};

const IsaTable* best_table() {
  const IsaTable* best = &isa_table_generic();
  for (const Candidate& c : kCandidates)
    if (const IsaTable* t = c.table()) best = t;
  return best;
}

char g_override_error[256] = {0};
char g_error[256] = {0};

// The table named `name`, or nullptr with *msg saying why.
const IsaTable* find_table(const char* name, const char** msg) {
  if (!name) {
    *msg = "no variant named";
    return nullptr;
  }
  if (std::strcmp(name, "best") == 0) return best_table();
  for (const Candidate& c : kCandidates) {
    if (std::strcmp(name, c.name) != 0) continue;
    if (const IsaTable* t = c.table()) return t;
    std::snprintf(g_error, sizeof g_error,
                  "variant '%s' is not available: this CPU or build lacks it (available: %s)",
                  name, isa_supported());
    *msg = g_error;
    return nullptr;
  }
  std::snprintf(g_error, sizeof g_error,
                "unknown instruction-set variant '%s' (known: generic, avx2, avx512, neon, "
                "neon-dotprod; available here: %s)", name, isa_supported());
  *msg = g_error;
  return nullptr;
}

const IsaTable* initial_table() {
  const char* env = std::getenv("MUT3R_ISA");
  if (env && *env) {
    const char* err = nullptr;
    if (const IsaTable* t = find_table(env, &err)) return t;
    std::snprintf(g_override_error, sizeof g_override_error, "MUT3R_ISA=%s ignored: %s", env, err);
    std::fprintf(stderr, "mut3r: %s\n", g_override_error);
  }
  return best_table();
}

std::atomic<const IsaTable*> g_active{nullptr};

}  // namespace

const CpuFeatures& cpu() {
  static const CpuFeatures f = detect();
  return f;
}

const IsaTable& active_isa() {
  const IsaTable* t = g_active.load(std::memory_order_acquire);
  if (!t) {
    static const IsaTable* init = initial_table();  // thread-safe, once
    const IsaTable* expected = nullptr;
    g_active.compare_exchange_strong(expected, init);
    t = g_active.load(std::memory_order_acquire);
  }
  return *t;
}

bool set_isa(const char* name, const char** error) {
  active_isa();  // the start-up choice first, so that it cannot override this one later
  const char* msg = nullptr;
  const IsaTable* pick = find_table(name, &msg);
  if (!pick) {
    if (error) *error = msg;
    return false;
  }
  g_active.store(pick, std::memory_order_release);
  return true;
}

const char* isa_name() { return active_isa().name; }

const char* isa_supported() {
  static char buf[128];
  static const bool done = [] {
    buf[0] = 0;
    for (const Candidate& c : kCandidates) {
      if (!c.table()) continue;
      if (buf[0]) std::strncat(buf, ",", sizeof buf - std::strlen(buf) - 1);
      std::strncat(buf, c.name, sizeof buf - std::strlen(buf) - 1);
    }
    return true;
  }();
  (void)done;
  return buf;
}

const char* cpu_features() {
  static char buf[256];
  static const bool done = [] {
    const CpuFeatures& f = cpu();
    const struct { bool on; const char* name; } all[] = {
        {f.avx2, "avx2"},         {f.fma, "fma"},           {f.f16c, "f16c"},
        {f.avx512f, "avx512f"},   {f.avx512bw, "avx512bw"}, {f.avx512dq, "avx512dq"},
        {f.avx512vl, "avx512vl"}, {f.avx512vnni, "avx512vnni"}, {f.avx512bf16, "avx512bf16"}, {f.avxvnni, "avxvnni"},
        {f.neon, "neon"},         {f.vfpv4, "vfpv4"},       {f.asimddp, "asimddp"}, {f.bf16, "bf16"},
    };
    buf[0] = 0;
    for (const auto& e : all) {
      if (!e.on) continue;
      if (buf[0]) std::strncat(buf, " ", sizeof buf - std::strlen(buf) - 1);
      std::strncat(buf, e.name, sizeof buf - std::strlen(buf) - 1);
    }
    return true;
  }();
  (void)done;
  return buf;
}

const char* isa_override_error() {
  active_isa();
  return g_override_error[0] ? g_override_error : nullptr;
}

// --- entry points ------------------------------------------------------------------------

void linear(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias, float* y,
            int64_t ldy, Epilogue ep, void* scratch) {
  if (M <= 0 || W.rows <= 0) return;
  if (!x && !(scratch && layernorm_quantized_applies(W))) return;  // nothing to multiply
  active_isa().linear(x, M, ldx, W, bias, y, ldy, ep, scratch);
}

namespace {
// Rows of C channels that layernorm_quantized takes: whole Q8 blocks, within its row buffer.
bool layernorm_q8_width(int64_t C) { return C > 0 && C % kQ8Block == 0 && C <= kLayerNormQ8MaxC; }
}  // namespace

bool layernorm_quantized_applies(const Matrix& W) {
  return W.type == WeightType::q8_0 && layernorm_q8_width(W.cols);
}

void layernorm_quantized(const float* x, int64_t rows, int64_t ldx, int64_t C, const float* w,
                         const float* b, float eps, void* scratch, const float* mod_scale,
                         const float* mod_shift) {
  if (rows <= 0 || !layernorm_q8_width(C) || !scratch) return;
  active_isa().layernorm_q8(x, rows, ldx, C, w, b, eps, mod_scale, mod_shift,
                            q8_act_view(scratch, rows, C));
}

void attention(const AttentionArgs& a) {
  const IsaTable& t = active_isa();
  if (a.bf16 && t.attention_bf16) return t.attention_bf16(a);
  t.attention(a);
}

const char* attention_bf16_path() { return active_isa().attention_bf16_path; }

void layernorm(const float* x, int64_t rows, int64_t ldx, int64_t C, const float* w,
               const float* b, float eps, float* y, int64_t ldy, const float* mod_scale,
               const float* mod_shift) {
  active_isa().layernorm(x, rows, ldx, C, w, b, eps, y, ldy, mod_scale, mod_shift);
}

void gelu(float* x, int64_t n) { active_isa().gelu(x, n); }
void silu(const float* x, float* y, int64_t n) { active_isa().silu(x, y, n); }

void rope2d(float* x, int64_t rows, int64_t ldx, int n_heads, int head_dim, const int32_t* pos,
            float base, float f0, bool fp16_round_io) {
  active_isa().rope2d(x, rows, ldx, n_heads, head_dim, pos, base, f0, fp16_round_io);
}

void conv_transpose_k_eq_s(const float* in, int c_in, int h, int w, const float* weight,
                           const float* bias, int c_out, int k, float* out) {
  active_isa().conv_transpose_k_eq_s(in, c_in, h, w, weight, bias, c_out, k, out);
}

// Q8_0 weights with scratch: the int8 convolution (conv_q8.cpp), built from the active
// variant's int8 pieces; everything else: the variant's own conv2d.
void conv2d(const Conv2dArgs& a) {
  if (a.scratch && conv2d_q8_applies(a)) return conv2d_q8(a, active_isa());
  active_isa().conv2d(a);
}

void upsample2x_bilinear_ac(const Upsample2xArgs& a) { active_isa().upsample2x_bilinear_ac(a); }

void transpose(const float* src, int64_t rows, int64_t cols, int64_t lds, float* dst, int64_t ldd) {
  active_isa().transpose(src, rows, cols, lds, dst, ldd);
}

void upsample2x_bilinear_ac(const float* in, int C, int h, int w, float* out) {
  Upsample2xArgs a;
  a.in = in; a.C = C; a.h = h; a.w = w;
  a.out = out;
  upsample2x_bilinear_ac(a);
}

}  // namespace kernels
}  // namespace mut3r
