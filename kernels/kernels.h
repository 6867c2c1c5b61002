// mut3r kernels: every piece of heavy math the engine does, behind one entry point each.
//
// Layout conventions:
//  - token matrices are row-major [rows, cols] with a leading dimension (ld, in elements);
//  - weight matrices are row-major [out, in] (PyTorch nn.Linear), so y = x * W^T + b;
//  - feature maps are [C, H, W].
// Every entry point has a plain scalar reference (`*_generic.cpp`); ISA versions sit behind
// the same entry point and are chosen at run time. Threads: OpenMP inside the kernels;
// results are deterministic for a fixed thread count.
#pragma once

#include <cstddef>
#include <cstdint>

namespace mut3r {
namespace kernels {

// --- weights ------------------------------------------------------------------------------

enum class WeightType : uint32_t { f32 = 0, f16 = 1, q8_0 = 8 };  // values = GGML type ids

// A read-only weight matrix [rows, cols] = [out, in], row-major, rows contiguous.
struct Matrix {
  WeightType type = WeightType::f32;
  const void* data = nullptr;
  int64_t rows = 0;
  int64_t cols = 0;
};

// Weight encodings, for the converter (offline, scalar). f16: IEEE half, round to nearest
// even. Q8_0 (GGUF's block layout): blocks of 32 values, each 2 bytes of fp16 scale
// d = max|x| / 127 then 32 int8 q = round(x / d) (half away from zero; d computed in float,
// stored rounded to fp16), so a row of n values is n / 32 * 34 bytes.
constexpr int kQ8_0BlockValues = 32;
constexpr int kQ8_0BlockBytes = 34;
void encode_f16(const float* x, int64_t n, uint16_t* out);
void encode_q8_0(const float* x, int64_t n, void* out);  // n must be a multiple of 32

// --- matmul -------------------------------------------------------------------------------

enum class Epilogue : int {
  none = 0,      // y = x W^T + b
  gelu = 1,      // y = GELU(x W^T + b)
  residual = 2,  // y = y + (x W^T + b): y holds the residual on entry
};

// y[M, W.rows] = x[M, W.cols] * W^T (+ bias) with the epilogue. bias may be null.
// x and y must not overlap (except that y is read for Epilogue::residual).
//
// f32 and f16 weights (f16 converted on the fly) need no scratch. Q8_0 weights take the int8
// path (activations quantized on the fly to blocks of 32 int8 with one scale, int8 products,
// int32 accumulation) when `scratch` holds linear_scratch_bytes(M, W) bytes (64-byte aligned
// is best, any alignment works); with scratch == nullptr they are dequantized on the fly and
// multiplied in f32 (slower, no quantization of the activations).
//
// x == nullptr: `scratch` already holds the quantized rows, written by layernorm_quantized()
// (only where layernorm_quantized_applies(W); ldx is then unused).
size_t linear_scratch_bytes(int64_t M, const Matrix& W);
void linear(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
            float* y, int64_t ldy, Epilogue ep = Epilogue::none, void* scratch = nullptr);

// Layernorm fused with the int8 path's quantizer, for the linears that read a layernorm's
// output: layernorm_quantized(x, rows, ...) into `scratch` (linear_scratch_bytes(rows, W)
// bytes), then linear(nullptr, rows, 0, W, ..., scratch) give the same bits as layernorm()
// into y then linear(y, rows, C, W, ..., scratch), without writing and reading y. For any
// linear whose weights have W.cols == C and for which layernorm_quantized_applies().
constexpr int64_t kLayerNormQ8MaxC = 8192;
bool layernorm_quantized_applies(const Matrix& W);  // Q8_0, cols a multiple of 32, <= the max
void layernorm_quantized(const float* x, int64_t rows, int64_t ldx, int64_t C, const float* w,
                         const float* b, float eps, void* scratch,
                         const float* mod_scale = nullptr, const float* mod_shift = nullptr);

// --- attention ----------------------------------------------------------------------------

// Multi-head attention out = softmax(q k^T * scale) v per head, fused: no [n_q, n_k] matrix
// is stored. Head h of q/k/v/out occupies columns [h*head_dim, (h+1)*head_dim).
// The gating options (all optional, null = off) are those of MUT3R:
//  key_bias[k]      additive logit bias per key;
//  pair_g           pairwise gate: logit(q,k) += pair_beta * ln(max(pair_eps, 1-(1-g[q]) g[k]))
//                   with g indexed like the queries and keys (self-attention only);
//  row_scale[q]     probabilities of query q multiplied by row_scale[q] before weighting v;
//  key_prob_sum[k]  += sum over heads and queries of the (final) probabilities of key k.
// bf16 = true: the two products take bfloat16 operands, fp32 accumulation. q, k and v are
// rounded to bf16 (nearest even), and so is each exponential before it weights v; scores,
// softmax, its sums, row scaling and the probe stay fp32. Where the CPU has a bf16 dot product
// (attention_bf16_path()) that is twice the multiply-adds per instruction; elsewhere the
// roundings are applied to fp32 operands, same values up to the order of the sums.
struct AttentionArgs {
  int n_q = 0, n_k = 0, n_heads = 0, head_dim = 0;
  const float* q = nullptr; int64_t ldq = 0;
  const float* k = nullptr; int64_t ldk = 0;
  const float* v = nullptr; int64_t ldv = 0;
  float* out = nullptr; int64_t ldo = 0;
  float scale = 1.0f;

  const float* key_bias = nullptr;
  const float* pair_g = nullptr;
  float pair_beta = 1.0f;
  float pair_eps = 1e-6f;
  const float* row_scale = nullptr;
  float* key_prob_sum = nullptr;
  bool bf16 = false;

  // Caller-provided scratch of attention_scratch_floats(...) floats.
  float* scratch = nullptr;
};
size_t attention_scratch_floats(int n_q, int n_k, int n_heads, int head_dim, int n_threads);
void attention(const AttentionArgs& a);
// The active variant's bf16 dot product for AttentionArgs::bf16 ("avx512-bf16", "neon-bf16"),
// or nullptr when it has none (bf16 then runs as roundings of fp32 operands: no faster).
const char* attention_bf16_path();

// --- normalisation and activations --------------------------------------------------------

// y = LN(x) * w + b over rows of C, eps as given. With mod_scale/mod_shift (both non-null),
// y = (LN(x) * w + b) * (1 + mod_scale) + mod_shift (CUT3R's ModLN). In place allowed.
void layernorm(const float* x, int64_t rows, int64_t ldx, int64_t C, const float* w,
               const float* b, float eps, float* y, int64_t ldy,
               const float* mod_scale = nullptr, const float* mod_shift = nullptr);

void gelu(float* x, int64_t n);           // exact erf form, in place
void silu(const float* x, float* y, int64_t n);

// RoPE2D (CUT3R cuRoPE semantics) in place on `rows` token vectors of n_heads * head_dim,
// positions pos[2*r] = y, pos[2*r+1] = x (may be negative). First half of each head rotates
// with y, second with x; pairs (j, j+head_dim/4); theta_j = base^(-j/(head_dim/4)) * f0.
// With fp16_round, values are rounded to fp16 before and after (CroCo encoder quirk).
void rope2d(float* x, int64_t rows, int64_t ldx, int n_heads, int head_dim, const int32_t* pos,
            float base, float f0, bool fp16_round);

// --- convolutions (feature maps [C, H, W]) ------------------------------------------------

// 2-D convolution, square kernel k, stride s, zero padding p. Weight [Cout, Cin*k*k]: f32 and
// f16 as PyTorch's [Cout, Cin, k, k] flattened; Q8_0 tap-major, [Cout, k, k, Cin] flattened
// (Cin a multiple of 32), so that each block of 32 is 32 input channels at one tap. Optional:
// relu_input applies ReLU to the input on the fly; residual (dense [Cout, h_out, w_out]) is
// added at the end. bias may be null.
//
// Q8_0 weights take the int8 path of linear() when `scratch` holds conv2d_scratch_bytes(a)
// bytes (64-byte aligned): each input pixel's channels are quantized to Q8_0 blocks once, an
// output pixel's row is the quantized pixels under its taps (zero blocks in the padding), and
// the products are int8 with int32 sums, as in linear(). Without scratch, the scalar path
// (float inputs against the dequantized weights).
//
// Bands of rows (to run a convolution over a tall map a few rows at a time): `in` may hold
// rows [in_row0, in_row0 + h_in) of the input map and `out` get rows [out_row0, out_row0 +
// h_out) of the output map, channel c of each at c * in_plane / c * out_plane floats (0:
// dense, h_in * w_in and h_out * w_out). Output map row y reads input map rows
// y * stride - pad + ky; those outside the band read as zeros, so the band must hold every
// such row the map has. Each output value is then the same, bit for bit, as in one call over
// the whole map.
struct Conv2dArgs {
  const float* in = nullptr; int c_in = 0, h_in = 0, w_in = 0;
  Matrix weight; const float* bias = nullptr;
  int k = 1, stride = 1, pad = 0;
  float* out = nullptr; int c_out = 0, h_out = 0, w_out = 0;
  bool relu_input = false;
  bool relu_output = false;
  const float* residual = nullptr;
  int in_row0 = 0, out_row0 = 0;
  int64_t in_plane = 0, out_plane = 0;
  void* scratch = nullptr;  // Q8_0 weights: conv2d_scratch_bytes(*this) bytes, or null
};
void conv2d(const Conv2dArgs& a);
size_t conv2d_scratch_bytes(const Conv2dArgs& a);  // 0 unless the int8 path applies

// Transposed convolution with kernel == stride, no padding (non-overlapping outputs).
// Weight stored PyTorch-style [Cin, Cout, k, k]. out is [Cout, h*k, w*k].
void conv_transpose_k_eq_s(const float* in, int c_in, int h, int w, const float* weight,
                           const float* bias, int c_out, int k, float* out);

// Bilinear x2 upsampling, align_corners=True, [C, h, w] -> [C, 2h, 2w].
void upsample2x_bilinear_ac(const float* in, int C, int h, int w, float* out);

// The same upsampling, output rows [out_row0, out_row1) only, from and to row bands of the
// maps: `in` holds input rows from in_row0 on (channel c at c * in_plane floats; it must hold
// the rows upsample2x_ac_input_rows() names), `out` gets the output rows (channel c at
// c * out_plane). Values are the same, bit for bit, as those rows of the whole-map call.
struct Upsample2xArgs {
  const float* in = nullptr; int C = 0, h = 0, w = 0;  // the whole input map is [C, h, w]
  int in_row0 = 0; int64_t in_plane = 0;               // 0: h * w
  float* out = nullptr;
  int out_row0 = 0, out_row1 = -1;                      // -1: 2h
  int64_t out_plane = 0;                                // 0: (out_row1 - out_row0) * 2w
};
void upsample2x_bilinear_ac(const Upsample2xArgs& a);

// Input rows [*lo, *hi) that output rows [out_row0, out_row1) of the x2 upsampling of an
// h-row map read.
void upsample2x_ac_input_rows(int h, int out_row0, int out_row1, int* lo, int* hi);

// --- misc ---------------------------------------------------------------------------------

// dst[c * ldd + r] = src[r * lds + c] for r < rows, c < cols (not in place): token rows to
// channel planes and back.
void transpose(const float* src, int64_t rows, int64_t cols, int64_t lds, float* dst,
               int64_t ldd);

float fp16_round(float x);   // float -> IEEE half (round to nearest even) -> float
int max_threads();           // threads the kernels use, for the calling thread
void set_threads(int n);     // for the calling thread; 0 = OpenMP default

// fn(ctx, lo, hi) over [0, n) in contiguous ranges, one per thread of the kernels' team
// (max_threads()), or all of it on the calling thread when n * cost_per_item (about the
// multiply-adds or bytes an item costs) is too small to wake the team. For the library's own
// loops: each item must be independent of the others. No allocation.
void parallel_for(int64_t n, double cost_per_item, void (*fn)(void* ctx, int64_t lo, int64_t hi),
                  void* ctx);
template <class F>
void parallel_for(int64_t n, double cost_per_item, F&& f) {
  parallel_for(n, cost_per_item,
               [](void* ctx, int64_t lo, int64_t hi) { (*static_cast<F*>(ctx))(lo, hi); }, &f);
}
// dst[0, n) = src[0, n), shared over the team (a few MiB at a time: the decoder's state).
void copy_floats(float* dst, const float* src, size_t n);

// --- instruction-set variants -------------------------------------------------------------
//
// Every entry point above has one implementation per instruction-set variant; the best one
// this CPU supports is chosen at start-up. Names: "generic" (portable C++), "avx2" (AVX2 +
// FMA + F16C; int8 products with AVX-VNNI where the CPU has it), "avx512" (AVX-512 F/BW/DQ/VL
// + VNNI), "neon" (aarch64 ASIMD, or armv7 NEON with VFPv4), "neon-dotprod" (aarch64 with
// the SDOT instructions). The environment variable MUT3R_ISA=<name> overrides the choice at
// start-up (an unknown or unsupported name leaves the best variant in place, prints one line
// on stderr and is reported by isa_override_error()).

const char* isa_name();        // the variant in use
// The variants this build has and this CPU runs, best last, comma separated ("generic,avx2").
const char* isa_supported();
// CPU features the dispatcher looked at, space separated (e.g. "avx2 fma f16c avx512f ...").
const char* cpu_features();
// Selects a variant by name ("best" = the default choice). Returns false, leaving the current
// variant in place, when the name is unknown or this CPU / build lacks it; *error (if given)
// then points to a static message saying which. Not to be called while kernels run.
bool set_isa(const char* name, const char** error = nullptr);
// Message about an ignored MUT3R_ISA value, or nullptr.
const char* isa_override_error();

}  // namespace kernels
}  // namespace mut3r
