// Declarations shared by the kernel implementations (not part of the public kernel API).
#pragma once

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>

#include "kernels.h"

#ifdef _OPENMP
#include <omp.h>
#endif

namespace mut3r {
namespace kernels {

float fp16_bits_to_fp32(uint16_t h);

// Q8_0: GGUF's block of 32 int8 values with one fp16 scale (34 bytes).
constexpr int kQ8Block = 32;
struct BlockQ8_0 {
  uint16_t d;  // fp16 scale
  int8_t qs[kQ8Block];
};
static_assert(sizeof(BlockQ8_0) == 34, "Q8_0 block is 34 bytes");

// Inline functions here that the ISA sources call are always inlined (MUT3R_ALWAYS_INLINE): an
// out-of-line copy would be a weak symbol, and the linker could keep the one compiled with
// AVX-512 or dotprod flags for every caller.
#define MUT3R_ALWAYS_INLINE inline __attribute__((always_inline))

// IEEE half, round to nearest even (inline: the int8 convolution's quantizer converts a scale
// per block).
MUT3R_ALWAYS_INLINE uint16_t fp32_to_fp16_bits(float f) {
  uint32_t x;
  std::memcpy(&x, &f, 4);
  const uint32_t sign = (x >> 16) & 0x8000u;
  const uint32_t ax = x & 0x7fffffffu;
  if (ax >= 0x7f800000u) {  // inf or nan
    return uint16_t(sign | 0x7c00u | (ax > 0x7f800000u ? 0x200u : 0u));
  }
  if (ax >= 0x477ff000u) return uint16_t(sign | 0x7c00u);  // rounds to >= 65520: inf
  if (ax < 0x38800000u) {                                    // subnormal half or zero
    if (ax < 0x33000000u) return uint16_t(sign);             // < 2^-25: rounds to 0
    const uint32_t e = ax >> 23;
    uint32_t m = (ax & 0x7fffffu) | 0x800000u;
    const uint32_t shift = 126 - e;  // 14..24 (value = m * 2^(e-150); half ulp 2^-24)
    uint32_t h = m >> shift;
    const uint32_t rem = m & ((1u << shift) - 1);
    const uint32_t half = 1u << (shift - 1);
    if (rem > half || (rem == half && (h & 1))) h++;
    return uint16_t(sign | h);
  }
  uint32_t h = ((ax >> 13) - (112u << 10));  // rebias exponent 127 -> 15
  const uint32_t rem = ax & 0x1fffu;
  if (rem > 0x1000u || (rem == 0x1000u && (h & 1))) h++;
  return uint16_t(sign | h);
}

// GELU with the exact erf, as the original (the scalar form every kernel's tail uses).
MUT3R_ALWAYS_INLINE float gelu_exact(float v) { return 0.5f * v * (1.0f + std::erf(v * 0.70710678118654752440f)); }

// What happens to a GEMM's C after the last K block: v = C + bias; relu; gelu; + res.
struct Epi {
  const float* bias_col = nullptr;  // per output column
  const float* bias_row = nullptr;  // per output row
  bool relu = false;
  bool gelu = false;
  const float* res = nullptr;  // same layout as C, leading dimension ldr
  int64_t ldr = 0;

  MUT3R_ALWAYS_INLINE bool empty() const { return !bias_col && !bias_row && !relu && !gelu && !res; }
  // One value of C (row m, column n) through it; the vector bodies do the same per vector.
  MUT3R_ALWAYS_INLINE float apply(float v, int64_t m, int64_t n) const {
    if (bias_row) v += bias_row[m];
    if (bias_col) v += bias_col[n];
    if (relu) v = std::max(v, 0.0f);
    if (gelu) v = gelu_exact(v);
    if (res) v += res[m * ldr + n];
    return v;
  }
  // linear(): the bias per output column, GELU if asked (a residual is C's start value).
  MUT3R_ALWAYS_INLINE static Epi of_linear(const float* bias, Epilogue ep) {
    Epi e;
    e.bias_col = bias;
    e.gelu = ep == Epilogue::gelu;
    return e;
  }
  // conv2d(): the bias per output channel (a row of C = [Cout, pixels]), ReLU, residual.
  MUT3R_ALWAYS_INLINE static Epi of_conv(const Conv2dArgs& a) {
    Epi e;
    e.bias_row = a.bias;
    e.relu = a.relu_output;
    e.res = a.residual;
    e.ldr = int64_t(a.h_out) * a.w_out;
    return e;
  }
};

// The vector attention's largest query block (traits ATT_BQ), which its scratch bound
// (attention_scratch_floats) assumes; key blocks hold 128 keys at most.
constexpr int kAttMaxQueryBlock = 16;
constexpr int kAttMaxKeyBlock = 128;
// The probe's per-key probability sums are kept per chunk of consecutive (head, query block)
// items, at least 32 chunks and 4 per thread, each chunk run whole by one thread; the chunks'
// sums are added in chunk order: the same bits whichever thread runs which chunk.
MUT3R_ALWAYS_INLINE int att_probe_chunks(int n_threads) { return std::max(32, 4 * n_threads); }

// Threads for a parallel region doing about `work` multiply-adds: tiny ops stay on one thread
// (waking a team costs more than they do).
MUT3R_ALWAYS_INLINE int threads_for(double work) { return work < 32768.0 ? 1 : max_threads(); }

// This thread's number in the current team, and the team's size (0 and 1 outside one).
// Internal linkage: every variant's source compiles its own copy with its own flags.
namespace {
inline int team_id() {
#ifdef _OPENMP
  return omp_get_thread_num();
#else
  return 0;
#endif
}
inline int team_size() {
#ifdef _OPENMP
  return omp_get_num_threads();
#else
  return 1;
#endif
}
// Dynamic units pay when each thread gets several of them; below that, the static split.
constexpr int kMinUnitsPerThread = 4;

// Units handed out in turn from a counter shared by the team (declared before the parallel
// region). Only the transposed convolution's panels: there contiguous ranges (StealRanges,
// below) and a static interleave both measured slower (bench_kernels --only conv, convT 192 ->
// 192 from 24 x 32).
struct WorkCounter {
  std::atomic<int64_t> next{0};
  MUT3R_ALWAYS_INLINE int64_t take() { return next.fetch_add(1, std::memory_order_relaxed); }
};

// The heavy loops' work sharing. Cores are often unequal (big and little cores; a core whose
// sibling or neighbour is busy with something else), and an even static split leaves the fast
// ones waiting for the slowest; a counter handing units out in turn scatters neighbouring
// units over the cores (and makes each unit an atomic on a line every core writes).
// Items 0..n-1 in contiguous ranges, one per thread (the static split); a thread takes runs
// of up to `batch` items from the front of its own range, and when that is empty from the back
// of the fullest other one if at least min_steal items are left there (up to `batch` of them,
// and at most half, so that large batches still end level). For loops whose
// consecutive items share set-up (attention: one K^T per head): an owner's items stay
// consecutive, and a thief pays the set-up of what it takes. Batches keep the atomic (a full
// fence on x86) rare. Inside a parallel region every thread calls share() (or start(), a
// barrier of its own, then drain(); or start_once() then drain(), with no barrier). A unit's
// arithmetic does not depend on the thread that runs it, so results do not change with the
// assignment.
struct StealRanges {
  static constexpr int kMax = 64;
  struct alignas(64) Range {  // one cache line each: owners do not disturb one another
    std::atomic<uint64_t> v;  // front << 32 | back, items below 2^32
  };
  Range r[kMax];
  std::atomic<int> once{0};  // start_once(): 0 not started, 1 being set up, 2 set up
  // Teams above kMax threads: nothing is stored, and drain() runs the plain static split.
  void start(int t, int nt, int64_t n) {
    if (nt > kMax) return;
    const uint64_t u0 = uint64_t(n * t / nt), u1 = uint64_t(n * (t + 1) / nt);
    r[t].v.store(u0 << 32 | u1, std::memory_order_relaxed);
  }
  // In place of start() and the barrier: the first thread to arrive sets up every range, the
  // others wait for those few stores only, so a thread that arrives late finds its range
  // already being taken from the back.
  void start_once(int nt, int64_t n) {
    if (nt > kMax) return;
    int expected = 0;
    if (once.compare_exchange_strong(expected, 1, std::memory_order_acquire)) {
      for (int t = 0; t < nt; t++) start(t, nt, n);
      once.store(2, std::memory_order_release);
    } else {
      while (once.load(std::memory_order_acquire) != 2) {
      }
    }
  }
  // f(lo, hi) for every run this thread takes; after start(n) and a barrier, or after
  // start_once(n) (n: the same).
  template <class F>
  void drain(int t, int nt, int64_t n, int64_t batch, int64_t min_steal, F&& f) {
    if (nt > kMax) {
      const int64_t lo = n * t / nt, hi = n * (t + 1) / nt;
      if (lo < hi) f(lo, hi);
      return;
    }
    for (int64_t lo, hi; take(t, nt, batch, min_steal, &lo, &hi);) f(lo, hi);
  }
  // The whole protocol for n items: start, a barrier (none for teams above kMax), drain.
  template <class F>
  void share(int t, int nt, int64_t n, int64_t batch, int64_t min_steal, F&& f) {
    if (nt <= kMax) {
      start(t, nt, n);
#pragma omp barrier
    }
    drain(t, nt, n, batch, min_steal, f);
  }
  bool take(int t, int nt, int64_t batch, int64_t min_steal, int64_t* lo, int64_t* hi) {
    uint64_t v = r[t].v.load(std::memory_order_relaxed);
    for (;;) {  // own front
      const uint64_t f = v >> 32, b = v & 0xffffffffu;
      if (f >= b) break;
      const uint64_t k = std::min<uint64_t>(uint64_t(batch), b - f);
      if (r[t].v.compare_exchange_weak(v, v + (k << 32), std::memory_order_relaxed)) {
        *lo = int64_t(f);
        *hi = int64_t(f + k);
        return true;
      }
    }
    for (;;) {  // the back of the fullest other range
      int best = -1;
      uint64_t most = 0, w = 0;
      for (int j = 0; j < nt; j++) {
        const uint64_t x = r[j].v.load(std::memory_order_relaxed), f = x >> 32, b = x & 0xffffffffu;
        if (b > f && b - f >= uint64_t(min_steal) && b - f > most) { most = b - f; best = j; w = x; }
      }
      if (best < 0) return false;
      // At most half of what is left: the owner, busy with its own run, keeps the other half.
      const uint64_t k = std::min<uint64_t>(uint64_t(batch), (most + 1) / 2);
      if (r[best].v.compare_exchange_weak(w, w - k, std::memory_order_relaxed)) {
        *lo = int64_t(w & 0xffffffffu) - int64_t(k);
        *hi = int64_t(w & 0xffffffffu);
        return true;
      }
    }
  }
};

// Contiguous share `t` of `n` items split over `nt` parts, aligned to `align`.
inline void split_range(int64_t n, int t, int nt, int64_t align, int64_t* lo, int64_t* hi) {
  const int64_t units = (n + align - 1) / align;
  const int64_t u0 = units * t / nt, u1 = units * (t + 1) / nt;
  *lo = std::min(n, u0 * align);
  *hi = std::min(n, u1 * align);
}
}  // namespace

// Converts row `r` of W to float (n = W.cols values).
void weight_row_to_f32(const Matrix& W, int64_t r, float* out);

// x rounded to bfloat16 (nearest, ties to even), as a float: the low 16 bits cleared. NaN
// stays NaN (the carry of the rounding could otherwise turn one into an infinity).
inline float bf16_round(float x) {
  if (x != x) return x;
  uint32_t b;
  std::memcpy(&b, &x, 4);
  b = (b + 0x7fffu + ((b >> 16) & 1u)) & 0xffff0000u;
  std::memcpy(&x, &b, 4);
  return x;
}

// --- scalar references (*_generic.cpp) -----------------------------------------------------

void linear_generic(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                    float* y, int64_t ldy, Epilogue ep, void* scratch);
void attention_generic(const AttentionArgs& a);
void layernorm_generic(const float* x, int64_t rows, int64_t ldx, int64_t C, const float* w,
                       const float* b, float eps, float* y, int64_t ldy, const float* mod_scale,
                       const float* mod_shift);
void layernorm_row_generic(const float* xr, int64_t C, const float* w, const float* b, float eps,
                           const float* mod_scale, const float* mod_shift, float* yr);
void gelu_generic(float* x, int64_t n);
void silu_generic(const float* x, float* y, int64_t n);
void rope2d_generic(float* x, int64_t rows, int64_t ldx, int n_heads, int head_dim,
                    const int32_t* pos, float base, float f0, bool fp16_round_io);
void conv2d_generic(const Conv2dArgs& a);
void conv_transpose_k_eq_s_generic(const float* in, int c_in, int h, int w, const float* weight,
                                   const float* bias, int c_out, int k, float* out);
void upsample2x_bilinear_ac_generic(const Upsample2xArgs& a);
void transpose_generic(const float* src, int64_t rows, int64_t cols, int64_t lds, float* dst,
                       int64_t ldd);

// --- Q8_0 activations ------------------------------------------------------------------------
//
// The int8 path quantizes each activation row to blocks of 32: d = max|x| / 127,
// q = round_half_away(x / d) (GGUF's Q8_0 rule), the scale kept as float. Layout in scratch:
// int8 q[M][Kp] then float d[M][Kp / 32], Kp = K rounded up to 32 (zero padded). Weights are
// Q8_0 rows of K / 32 blocks (K must be a multiple of 32, as GGUF requires).
struct Q8Act {
  int8_t* q = nullptr;
  float* d = nullptr;
  int64_t Kp = 0;  // padded row length (multiple of 32)
};
// The int8 GEMM's weight side: N rows of nbk Q8_0 blocks, each row made of `segs` runs of
// `run` contiguous blocks (segs * run = nbk). A matrix is one run per row (q8_rows_of); the
// convolution's row of an output pixel is the quantized input pixels under its taps, one run of
// Cin / 32 blocks per tap, read where they are instead of copied into a gathered matrix.
constexpr int kQ8MaxSegs = 64;
struct Q8Rows {
  int64_t n = 0, nbk = 0;
  int segs = 1, run = 0;
  // seg[0 .. segs): where row r's runs start.
  void (*row)(const Q8Rows& w, int64_t r, const BlockQ8_0** seg) = nullptr;
  const void* user = nullptr;  // what row() of a view other than a plain matrix reads
  // A plain matrix (q8_rows_of): row r at matrix + r * nbk (row() says so too), else null.
  const BlockQ8_0* matrix = nullptr;
};
Q8Rows q8_rows_of(const Matrix& W);  // W: Q8_0, W.cols a multiple of 32
size_t q8_act_bytes(int64_t M, int64_t K);
Q8Act q8_act_view(void* scratch, int64_t M, int64_t K);
// Scalar quantizer (the reference) and the scalar int8 GEMM: y = epilogue(dot(q_x, q_w)).
void q8_quantize_rows_generic(const float* x, int64_t M, int64_t ldx, int64_t K, const Q8Act& a);
void q8_linear_generic(const Q8Act& a, int64_t M, const Matrix& W, const float* bias, float* y,
                       int64_t ldy, Epilogue ep);
// The generic variant's IsaTable::q8_quantize_planes, q8_act_from_blocks and q8_gemm.
void q8_quantize_planes_generic(const float* x, int64_t plane, int64_t n_pix, int nbc, bool relu,
                                BlockQ8_0* out);
void q8_act_from_blocks_generic(const BlockQ8_0* w, int64_t M, int64_t nbk, const Q8Act& a);
void q8_gemm_generic(const Q8Act& a, int64_t M, const Q8Rows& w, const Epi& e, bool load_c,
                     float* c, int64_t ldc);
// The generic variant's IsaTable::layernorm_q8.
void layernorm_q8_generic(const float* x, int64_t rows, int64_t ldx, int64_t C, const float* w,
                          const float* b, float eps, const float* mod_scale, const float* mod_shift,
                          const Q8Act& a);

// --- dispatch --------------------------------------------------------------------------------

// One variant's implementations of the entry points.
struct IsaTable {
  const char* name;
  void (*linear)(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                 float* y, int64_t ldy, Epilogue ep, void* scratch);
  void (*attention)(const AttentionArgs& a);
  void (*conv2d)(const Conv2dArgs& a);
  void (*layernorm)(const float* x, int64_t rows, int64_t ldx, int64_t C, const float* w,
                    const float* b, float eps, float* y, int64_t ldy, const float* mod_scale,
                    const float* mod_shift);
  void (*gelu)(float* x, int64_t n);
  void (*silu)(const float* x, float* y, int64_t n);
  void (*rope2d)(float* x, int64_t rows, int64_t ldx, int n_heads, int head_dim,
                 const int32_t* pos, float base, float f0, bool fp16_round_io);
  void (*conv_transpose_k_eq_s)(const float* in, int c_in, int h, int w, const float* weight,
                                const float* bias, int c_out, int k, float* out);
  void (*upsample2x_bilinear_ac)(const Upsample2xArgs& a);
  void (*transpose)(const float* src, int64_t rows, int64_t cols, int64_t lds, float* dst,
                    int64_t ldd);
  // Name of the int8 dot-product path ("scalar", "avx512-vnni", "avx-vnni", "avx2-maddubs",
  // "neon-widening", "neon-sdot").
  const char* int8_path;
  // Register-resident loops of the variant's widest instructions, for the benchmark's
  // fraction-of-peak: f32 fused multiply-adds (GFLOP/s, 2 per FMA lane) and the int8 path's
  // dot-product instruction (GOP/s, 2 per multiply-add), over `threads` threads.
  double (*peak_f32_gflops)(int threads);
  double (*peak_int8_gops)(int threads);
  // The int8 path's pieces, for the convolution (conv_q8.cpp), which multiplies its Q8_0
  // weights as the activation side by the input pixels, quantized once and read per tap
  // (Q8Rows), as the weight side, so that the GEMM's output is already [Cout, pixels]:
  //  - q8_quantize_planes (one thread): n_pix pixels of nbc * 32 channel planes (channel c of
  //    pixel p at x[c * plane + p]), ReLU first if asked, to a row of nbc Q8_0 blocks per pixel
  //    (out[p * nbc + b]): the activations' rule, bit for bit, the scale stored as fp16 as in
  //    any Q8_0 tensor;
  //  - q8_act_from_blocks (one thread): Q8_0 rows as quantized activations, in this variant's
  //    representation (the VNNI paths store q + 128);
  //  - q8_gemm: C[M, w.n] = epilogue(a . w^T), C starting from its contents if load_c.
  void (*q8_quantize_planes)(const float* x, int64_t plane, int64_t n_pix, int nbc, bool relu,
                             BlockQ8_0* out);
  void (*q8_act_from_blocks)(const BlockQ8_0* w, int64_t M, int64_t nbk, const Q8Act& a);
  void (*q8_gemm)(const Q8Act& a, int64_t M, const Q8Rows& w, const Epi& e, bool load_c, float* c,
                  int64_t ldc);
  // layernorm() of rows of C <= kLayerNormQ8MaxC channels, each row quantized as the int8 path
  // of linear() quantizes an activation row (into a, its scratch): the same bytes as
  // layernorm() then linear()'s quantizer, without the rows in between.
  void (*layernorm_q8)(const float* x, int64_t rows, int64_t ldx, int64_t C, const float* w,
                       const float* b, float eps, const float* mod_scale, const float* mod_shift,
                       const Q8Act& a);
  // attention() with AttentionArgs::bf16 on the CPU's bf16 dot product, and its name; null
  // when the variant has none (its attention() then rounds fp32 operands).
  void (*attention_bf16)(const AttentionArgs& a);
  const char* attention_bf16_path;
};

const IsaTable& active_isa();

// The int8 convolution (conv_q8.cpp): whether it takes `a` (Q8_0 tap-major weights, input
// channels in whole blocks), and the convolution itself on `isa`'s pieces (a.scratch of
// conv2d_scratch_bytes(a) bytes).
bool conv2d_q8_applies(const Conv2dArgs& a);
void conv2d_q8(const Conv2dArgs& a, const IsaTable& isa);
const IsaTable& isa_table_generic();
// Defined by the ISA sources this build compiles (see CMakeLists.txt); each returns nullptr
// when the CPU lacks what the variant needs.
const IsaTable* isa_table_avx2();
const IsaTable* isa_table_avx512();
const IsaTable* isa_table_neon();
const IsaTable* isa_table_neon_dotprod();
// The avx512 variant's attention on AVX-512 BF16 (its own source, attention_x86_avx512bf16.cpp,
// compiled with -mavx512bf16), or nullptr when this build or CPU has none.
void (*attention_avx512bf16())(const AttentionArgs& a);
// The same for the aarch64 variants on the BF16 extension (attention_arm_neon_bf16.cpp,
// -march=armv8.2-a+bf16).
void (*attention_neon_bf16())(const AttentionArgs& a);

// CPU feature bits the dispatcher detected (x86: cpuid/xgetbv; Linux ARM: getauxval).
struct CpuFeatures {
  bool avx2 = false, fma = false, f16c = false, avx512f = false, avx512bw = false,
       avx512dq = false, avx512vl = false, avx512vnni = false, avx512bf16 = false,
       avxvnni = false;
  bool neon = false, vfpv4 = false, asimddp = false, bf16 = false;
};
const CpuFeatures& cpu();

}  // namespace kernels
}  // namespace mut3r
