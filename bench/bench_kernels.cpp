// Kernel benchmark at CUT3R's real shapes: linear (f32, f16, Q8_0), fused attention with and
// without MUT3R gating, the DPT head's convolutions, and the small ops. For each: time (best
// of the repetitions), GFLOP/s, the fraction of this machine's peak measured in the same run
// by a register-resident FMA (and int8 dot-product) loop of the same variant, and, when the
// build found OpenBLAS, the ratio to cblas_sgemm on the same matmul shapes in the same run.
// Prints figures only; never a pass/fail.
//
//   bench_kernels [--quick] [--reps N] [--isa NAME] [--only linear|f16|q8|mini|attention|conv|misc]
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <random>
#include <string>
#include <vector>

#include "convert.h"
#include "frame_macs.h"
#include "kernels.h"
#include "kernels_internal.h"

#ifdef MUT3R_HAVE_CBLAS
#include <cblas.h>
extern "C" char* openblas_get_corename(void);
extern "C" void openblas_set_num_threads(int);
#endif

namespace k = mut3r::kernels;
using clk = std::chrono::steady_clock;

namespace {

std::vector<float> randn(size_t n, unsigned seed, float scale = 1.0f) {
  std::mt19937 r(seed);
  std::normal_distribution<float> d(0.0f, scale);
  std::vector<float> v(n);
  for (auto& x : v) x = d(r);
  return v;
}

int g_reps = 5;

template <class F>
double best_seconds(F&& f) {
  f();  // warm-up (first touch of the outputs, thread start)
  double best = 1e30;
  for (int i = 0; i < g_reps; i++) {
    const auto t0 = clk::now();
    f();
    best = std::min(best, std::chrono::duration<double>(clk::now() - t0).count());
  }
  return best;
}

// Best times of f and g measured alternately, so that both see the same machine load: their
// ratio holds even when other work shares the cores.
template <class F, class G>
void best_seconds_interleaved(F&& f, G&& g, double* tf, double* tg) {
  f();
  g();
  *tf = *tg = 1e30;
  for (int i = 0; i < g_reps; i++) {
    auto t0 = clk::now();
    f();
    *tf = std::min(*tf, std::chrono::duration<double>(clk::now() - t0).count());
    t0 = clk::now();
    g();
    *tg = std::min(*tg, std::chrono::duration<double>(clk::now() - t0).count());
  }
}

double g_peak_f32 = 0, g_peak_int8 = 0;

bool want(const char* only, const char* what) { return !only || std::strcmp(only, what) == 0; }

// The converter's Q8_0 encoding of w.
std::vector<k::BlockQ8_0> to_q8(const std::vector<float>& w) {
  std::vector<k::BlockQ8_0> q(w.size() / 32);
  k::encode_q8_0(w.data(), int64_t(w.size()), q.data());
  return q;
}

// Copies of a weight buffer that together exceed the last-level cache, to be used in turn:
// each call then reads its weights from memory, as a model's layers do (bench_kernels' other
// figures reuse one copy, which stays in cache between repetitions).
std::vector<std::vector<unsigned char>> cold_copies(const void* data, size_t bytes) {
  constexpr size_t kBeyondCache = size_t(256) << 20;
  const size_t n = std::max<size_t>(2, (kBeyondCache + bytes - 1) / bytes);
  const auto* p = static_cast<const unsigned char*>(data);
  return std::vector<std::vector<unsigned char>>(n, std::vector<unsigned char>(p, p + bytes));
}

struct Lin { int M, K, N; const char* what; };

// Matmuls of the two CUT3R models: 224 (196 patch tokens, 197 with the pose token) and
// 512x384 (768 patch tokens, 769), encoder width 1024, decoder width 768; the pose retriever's
// memory (256 slots of 1536) and its one-token read.
const Lin kLinear[] = {
    {196, 1024, 3072, "224 enc qkv"},  {196, 1024, 4096, "224 enc fc1"},
    {196, 4096, 1024, "224 enc fc2"},  {197, 768, 2304, "224 dec qkv"},
    {197, 3072, 768, "224 dec fc2"},   {768, 1024, 3072, "512 enc qkv"},
    {768, 1024, 4096, "512 enc fc1"},  {768, 4096, 1024, "512 enc fc2"},
    {769, 768, 2304, "512 dec qkv"},   {769, 768, 768, "512 dec proj"},
    {769, 3072, 768, "512 dec fc2"},   {256, 1536, 4608, "memory qkv"},
    {1, 1536, 6144, "pose token"},
};

void bench_linear(const char* only) {
  if (want(only, "linear")) {
    std::printf("\nlinear f32 (M x K -> N)                 ms  GFLOP/s  %%peak");
#ifdef MUT3R_HAVE_CBLAS
    std::printf("  sgemm GFLOP/s  vs sgemm");
#endif
    std::printf("\n");
    for (const Lin& s : kLinear) {
      const auto x = randn(size_t(s.M) * s.K, 1), w = randn(size_t(s.N) * s.K, 2, 0.05f), b = randn(size_t(s.N), 3);
      std::vector<float> y(size_t(s.M) * s.N);
      const k::Matrix W{k::WeightType::f32, w.data(), s.N, s.K};
      const double t = best_seconds([&] { k::linear(x.data(), s.M, s.K, W, b.data(), y.data(), s.N); });
      const double gf = 2.0 * s.M * s.K * s.N / t * 1e-9;
      char name[64];
      std::snprintf(name, sizeof name, "%4d x %4d -> %4d %s", s.M, s.K, s.N, s.what);
      std::printf("%-36s %8.2f %8.1f %5.0f%%", name, t * 1e3, gf, 100.0 * gf / g_peak_f32);
#ifdef MUT3R_HAVE_CBLAS
      // Same product and layout: y[M, N] = x[M, K] * W[N, K]^T (+ bias, added in the copy).
      const double tb = best_seconds([&] {
        for (int m = 0; m < s.M; m++) std::memcpy(y.data() + size_t(m) * s.N, b.data(), sizeof(float) * s.N);
        cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, s.M, s.N, s.K, 1.0f, x.data(), s.K, w.data(), s.K,
                    1.0f, y.data(), s.N);
      });
      const double gb = 2.0 * s.M * s.K * s.N / tb * 1e-9;
      std::printf(" %14.1f %8.2fx", gb, tb / t);
#endif
      std::printf("\n");
    }
  }
  if (want(only, "f16")) {
    std::printf("\nlinear f16 weights (M x K -> N)         ms  GFLOP/s  %%peak\n");
    for (const Lin& s : kLinear) {
      if (s.M != 196 && s.M != 768 && s.M != 1) continue;
      const auto x = randn(size_t(s.M) * s.K, 1), w = randn(size_t(s.N) * s.K, 2, 0.05f);
      std::vector<uint16_t> wh(w.size());
      for (size_t i = 0; i < w.size(); i++) wh[i] = k::fp32_to_fp16_bits(w[i]);
      std::vector<float> y(size_t(s.M) * s.N);
      const k::Matrix W{k::WeightType::f16, wh.data(), s.N, s.K};
      const double t = best_seconds([&] { k::linear(x.data(), s.M, s.K, W, nullptr, y.data(), s.N); });
      const double gf = 2.0 * s.M * s.K * s.N / t * 1e-9;
      char name[64];
      std::snprintf(name, sizeof name, "%4d x %4d -> %4d %s", s.M, s.K, s.N, s.what);
      std::printf("%-36s %8.2f %8.1f %5.0f%%\n", name, t * 1e3, gf, 100.0 * gf / g_peak_f32);
    }
  }
  if (want(only, "q8")) {
    std::printf("\nlinear Q8_0 (int8 path, incl. quantizing x)  ms   GOP/s  x f32  %%int8 peak  with bias"
                "  cold W: ms  GOP/s\n");
    for (const Lin& s : kLinear) {
      const auto x = randn(size_t(s.M) * s.K, 1), w = randn(size_t(s.N) * s.K, 2, 0.05f);
      const auto wq = to_q8(w);
      std::vector<float> y(size_t(s.M) * s.N);
      const k::Matrix W{k::WeightType::q8_0, wq.data(), s.N, s.K};
      const k::Matrix Wf{k::WeightType::f32, w.data(), s.N, s.K};
      std::vector<unsigned char> scratch(k::linear_scratch_bytes(s.M, W));
      // Alternated with the f32 kernel on the same shape, so that "x f32" compares the two
      // under the same machine load.
      double t, tf;
      best_seconds_interleaved(
          [&] { k::linear(x.data(), s.M, s.K, W, nullptr, y.data(), s.N, k::Epilogue::none, scratch.data()); },
          [&] { k::linear(x.data(), s.M, s.K, Wf, nullptr, y.data(), s.N); }, &t, &tf);
      // The engine's layers all have a bias (applied in the tile epilogue): its cost, as a ratio.
      const auto b = randn(size_t(s.N), 3);
      const double tb = best_seconds([&] {
        k::linear(x.data(), s.M, s.K, W, b.data(), y.data(), s.N, k::Epilogue::none, scratch.data());
      });
      // The same with the weights not in cache (a different copy each call).
      const auto copies = cold_copies(wq.data(), wq.size() * sizeof(wq[0]));
      size_t next = 0;
      const double tc = best_seconds([&] {
        const k::Matrix Wc{k::WeightType::q8_0, copies[next++ % copies.size()].data(), s.N, s.K};
        k::linear(x.data(), s.M, s.K, Wc, nullptr, y.data(), s.N, k::Epilogue::none, scratch.data());
      });
      const double go = 2.0 * s.M * s.K * s.N / t * 1e-9;
      char name[64];
      std::snprintf(name, sizeof name, "%4d x %4d -> %4d %s", s.M, s.K, s.N, s.what);
      std::printf("%-40s %8.2f %7.1f %5.2fx %6.0f%%     %5.2fx   %8.2f %6.1f\n", name, t * 1e3, go,
                  tf / t, 100.0 * go / g_peak_int8, tb / t, tc * 1e3, 2.0 * s.M * s.K * s.N / tc * 1e-9);
    }
  }
}

// The f32 matmuls of the mini models (encoder width 256, decoder 192, 196 / 197 image and 256
// state tokens, memory 64 x 384): small enough that the split over threads decides the time.
// Each shape on one thread and on all, interleaved.
void bench_mini(const char* only) {
  if (!want(only, "mini")) return;
  const Lin shapes[] = {
      {196, 256, 768, "enc qkv"},    {196, 256, 256, "enc proj"},   {196, 256, 1024, "enc fc1"},
      {196, 1024, 256, "enc fc2"},   {197, 192, 576, "dec qkv"},    {197, 192, 192, "dec proj"},
      {197, 192, 768, "dec fc1"},    {197, 768, 192, "dec fc2"},    {256, 192, 576, "state qkv"},
      {256, 192, 192, "state proj"}, {256, 768, 192, "state fc2"},  {64, 384, 384, "memory"},
  };
  const int T = k::max_threads();
  std::printf("\nlinear f32, mini-model shapes (M x K -> N)   1 thread ms  %d threads ms  speed-up\n", T);
  for (const Lin& s : shapes) {
    const auto x = randn(size_t(s.M) * s.K, 1), w = randn(size_t(s.N) * s.K, 2, 0.05f), b = randn(size_t(s.N), 3);
    std::vector<float> y(size_t(s.M) * s.N);
    const k::Matrix W{k::WeightType::f32, w.data(), s.N, s.K};
    double best[2] = {1e30, 1e30};
    for (int rep = 0; rep < 20 * g_reps; rep++)
      for (int i = 0; i < 2; i++) {
        k::set_threads(i == 0 ? 1 : T);
        const auto t0 = clk::now();
        k::linear(x.data(), s.M, s.K, W, b.data(), y.data(), s.N);
        best[i] = std::min(best[i], std::chrono::duration<double>(clk::now() - t0).count());
      }
    k::set_threads(T);
    char name[64];
    std::snprintf(name, sizeof name, "%4d x %4d -> %4d %s", s.M, s.K, s.N, s.what);
    std::printf("%-42s %10.3f %13.3f %8.2fx\n", name, best[0] * 1e3, best[1] * 1e3, best[0] / best[1]);
  }
}

void bench_attention(const char* only) {
  if (!want(only, "attention")) return;
  const char* bf16_path = k::attention_bf16_path();
  std::printf("\nattention (n_q x n_k, heads x d)                    ms  GFLOP/s  %%peak  bf16 ms  x f32   (4 n_q n_k d per "
              "head; bf16 products: %s)\n", bf16_path ? bf16_path : "fp32 operands rounded, no bf16 dot product");
  enum Gating { kNone, kGates, kGatesProbe };
  // Every attention shape of the released models' frames (bench/frame_macs.h: the models'
  // configurations, not a list written here), each once (the state stream's self-attention is
  // the same call in both), without those over a single query or key (the engine computes a
  // single key's output without q and k; one query is negligible); after the 512 model's image
  // self-attention the same call with MUT3R's gates. calls[m]: per frame of model m.
  struct A {
    int nq, nk, heads, hd;
    Gating gating;
    std::string what;
    int calls[2];
  };
  std::vector<A> shapes;
  const struct { const char* name; mut3r::HeadType head; int H, W; } models[2] = {
      {"224", mut3r::HeadType::linear, 224, 224}, {"512", mut3r::HeadType::dpt, 384, 512}};
  for (int m = 0; m < 2; m++) {
    const mut3r::ModelConfig cfg = mut3r::released_model_config(models[m].head);
    for (const bench::AttentionCall& c : bench::attention_calls(cfg, models[m].H, models[m].W)) {
      if (c.n_q == 1 || c.n_k == 1) continue;
      A* same = nullptr;
      for (A& a : shapes)
        if (a.gating == kNone && a.nq == c.n_q && a.nk == c.n_k && a.heads == c.heads && a.hd == c.head_dim)
          same = &a;
      if (same) {
        same->calls[m] += c.calls;
        if (m == 1 && same->calls[0] > 0 && same->what.rfind("224 ", 0) == 0) same->what.insert(3, "+512");
        continue;
      }
      A a{c.n_q, c.n_k, c.heads, c.head_dim, kNone, std::string(models[m].name) + " " + c.what, {0, 0}};
      a.calls[m] = c.calls;
      shapes.push_back(a);
      if (m == 1 && std::string(c.what) == "image self") {
        shapes.push_back({c.n_q, c.n_k, c.heads, c.head_dim, kGates, a.what + ", 3 gates", {0, 0}});
        shapes.push_back({c.n_q, c.n_k, c.heads, c.head_dim, kGatesProbe, a.what + ", 3 gates+probe", {0, 0}});
      }
    }
  }
  double frame_ms[2][2] = {};  // [model][f32, bf16]: the ungated calls of a frame
  for (const A& a : shapes) {
    const int C = a.heads * a.hd, n = std::max(a.nq, a.nk);
    const auto qkv = randn(size_t(n) * 3 * C, 4);
    std::vector<float> o(size_t(a.nq) * C), psum(size_t(a.nk)), g(static_cast<size_t>(n)), bias(size_t(a.nk)), rs(size_t(a.nq));
    std::mt19937 rng(9);
    std::uniform_real_distribution<float> U(0.0f, 0.99f);
    for (auto& v : g) v = U(rng);
    for (auto& v : bias) v = std::log(1.0f - U(rng));
    for (auto& v : rs) v = 1.0f - U(rng);
    std::vector<float> scratch(k::attention_scratch_floats(a.nq, a.nk, a.heads, a.hd, k::max_threads()));
    k::AttentionArgs args;
    args.n_q = a.nq; args.n_k = a.nk; args.n_heads = a.heads; args.head_dim = a.hd;
    args.q = qkv.data(); args.k = qkv.data() + C; args.v = qkv.data() + 2 * C;
    args.ldq = args.ldk = args.ldv = 3 * C;
    args.out = o.data(); args.ldo = C;
    args.scale = 1.0f / std::sqrt(float(a.hd));
    args.scratch = scratch.data();
    if (a.gating != kNone) {  // every MUT3R gate at once: key bias, pairwise gate, row scale
      args.key_bias = bias.data();
      args.pair_g = g.data();
      args.pair_beta = 1.0f;
      args.row_scale = rs.data();
    }
    if (a.gating == kGatesProbe) args.key_prob_sum = psum.data();  // streaming mode's combination
    double t = 0, t_plain = 0;
    if (a.gating == kNone) {
      t = best_seconds([&] { k::attention(args); });
    } else {  // the same shape without gating, interleaved: the cost of the gates as a ratio
      k::AttentionArgs plain = args;
      plain.key_bias = plain.pair_g = plain.row_scale = nullptr;
      plain.key_prob_sum = nullptr;
      best_seconds_interleaved([&] { k::attention(plain); }, [&] { k::attention(args); }, &t_plain, &t);
    }
    const double gf = 4.0 * a.nq * a.nk * a.hd * a.heads / t * 1e-9;
    char name[80];
    std::snprintf(name, sizeof name, "%3d x %3d, %2d x %3d %s", a.nq, a.nk, a.heads, a.hd, a.what.c_str());
    k::AttentionArgs bf = args;  // AttentionArgs::bf16, the same call otherwise
    bf.bf16 = true;
    const double t_bf = best_seconds([&] { k::attention(bf); });
    std::printf("%-48s %8.2f %8.1f %5.0f%% %8.2f %5.2fx", name, t * 1e3, gf, 100.0 * gf / g_peak_f32,
                t_bf * 1e3, t / t_bf);
    if (a.gating != kNone) std::printf("   %.3fx ungated (%.2f ms, interleaved)", t / t_plain, t_plain * 1e3);
    std::printf("\n");
    for (int m = 0; m < 2; m++) {
      frame_ms[m][0] += a.calls[m] * t * 1e3;
      frame_ms[m][1] += a.calls[m] * t_bf * 1e3;
    }
  }
  std::printf("attention of a frame (the calls above times their count; single-query and single-key ones "
              "left out), ungated: 224 %.1f ms f32 / %.1f ms bf16, 512x384 %.1f / %.1f ms\n",
              frame_ms[0][0], frame_ms[0][1], frame_ms[1][0], frame_ms[1][1]);
}

void bench_conv(const char* only) {
  if (!want(only, "conv")) return;
  std::printf("\nconv2d [Cin -> Cout, k, H x W] (512x384 DPT)   ms  GFLOP/s  %%peak   Q8_0 ms   GOP/s  x f32\n");
  struct Cv { int cin, cout, k, h, w; bool relu_in; const char* what; };
  const Cv shapes[] = {
      {256, 256, 3, 96, 128, true, "refinenet 1/4"}, {256, 256, 3, 192, 256, true, "refinenet 1/2"},
      {256, 128, 3, 192, 256, false, "head.0"},       {128, 128, 3, 384, 512, false, "head.2"},
      {1024, 256, 3, 24, 32, false, "layer_rn 1/16"}, {1024, 256, 1, 24, 32, false, "1x1 project"},
      {256, 256, 1, 96, 128, false, "1x1 out_conv"},   {128, 4, 1, 384, 512, false, "head.4 (4 out)"},
  };
  for (const Cv& c : shapes) {
    const auto in = randn(size_t(c.cin) * c.h * c.w, 5), w = randn(size_t(c.cout) * c.cin * c.k * c.k, 6, 0.05f);
    const auto b = randn(size_t(c.cout), 7);
    std::vector<float> out(size_t(c.cout) * c.h * c.w);
    k::Conv2dArgs a;
    a.in = in.data(); a.c_in = c.cin; a.h_in = c.h; a.w_in = c.w;
    a.weight = k::Matrix{k::WeightType::f32, w.data(), c.cout, int64_t(c.cin) * c.k * c.k};
    a.bias = b.data(); a.k = c.k; a.stride = 1; a.pad = c.k / 2;
    a.out = out.data(); a.c_out = c.cout; a.h_out = c.h; a.w_out = c.w;
    a.relu_input = c.relu_in;
    const double t = best_seconds([&] { k::conv2d(a); });
    const double gf = 2.0 * c.cout * c.cin * c.k * c.k * double(c.h) * c.w / t * 1e-9;
    // The same weights as the converter stores them for --type q8_0 (tap-major Q8_0 blocks).
    const int64_t K = int64_t(c.cin) * c.k * c.k;
    const mut3r::TensorSpec spec{"conv.weight", {c.cout, c.cin, c.k, c.k}, mut3r::TensorUse::conv};
    std::vector<uint8_t> wq;
    mut3r::encode_tensor(w.data(), spec, mut3r::GgmlType::q8_0, &wq);
    k::Conv2dArgs aq = a;
    aq.weight = k::Matrix{k::WeightType::q8_0, wq.data(), c.cout, K};
    std::vector<unsigned char> scratch(k::conv2d_scratch_bytes(aq));
    aq.scratch = scratch.data();
    const double tq = best_seconds([&] { k::conv2d(aq); });
    char name[80];
    std::snprintf(name, sizeof name, "%4d -> %3d, %dx%d, %3d x %3d %s", c.cin, c.cout, c.k, c.k, c.h, c.w, c.what);
    std::printf("%-44s %8.2f %8.1f %5.0f%% %9.2f %7.1f %5.2fx\n", name, t * 1e3, gf, 100.0 * gf / g_peak_f32,
                tq * 1e3, gf * t / tq, t / tq);
  }
  std::printf("\nconv_transpose k = s, upsample x2 (align_corners)  ms  GFLOP/s\n");
  for (int kk : {4, 2}) {
    const int c = kk == 4 ? 96 : 192, h = 24, w = 32;
    const auto in = randn(size_t(c) * h * w, 8), wt = randn(size_t(c) * c * kk * kk, 9), b = randn(size_t(c), 10);
    std::vector<float> out(size_t(c) * h * kk * w * kk);
    const double t = best_seconds([&] { k::conv_transpose_k_eq_s(in.data(), c, h, w, wt.data(), b.data(), c, kk, out.data()); });
    std::printf("convT %3d -> %3d k=s=%d from %d x %d             %8.2f %8.1f\n", c, c, kk, h, w, t * 1e3,
                2.0 * c * c * kk * kk * h * w / t * 1e-9);
  }
  {
    const int C = 256, h = 96, w = 128;
    const auto in = randn(size_t(C) * h * w, 11);
    std::vector<float> out(size_t(C) * 4 * h * w);
    const double t = best_seconds([&] { k::upsample2x_bilinear_ac(in.data(), C, h, w, out.data()); });
    std::printf("upsample %d ch %d x %d -> %d x %d           %8.2f %8.1f\n", C, h, w, 2 * h, 2 * w, t * 1e3,
                8.0 * C * 4 * h * w / t * 1e-9);
  }
}

void bench_misc(const char* only) {
  if (!want(only, "misc")) return;
  std::printf("\nnorm / activations                       ms   GB/s\n");
  const int rows = 769, C = 1024;
  const auto x = randn(size_t(rows) * C, 12), w = randn(size_t(C), 13), b = randn(size_t(C), 14);
  std::vector<float> y(x.size());
  double t = best_seconds([&] { k::layernorm(x.data(), rows, C, C, w.data(), b.data(), 1e-6f, y.data(), C); });
  std::printf("layernorm %d x %d                     %8.3f %6.1f\n", rows, C, t * 1e3, 8.0 * rows * C / t * 1e-9);
  // The decoder's width.
  t = best_seconds([&] { k::layernorm(x.data(), rows, 768, 768, w.data(), b.data(), 1e-6f, y.data(), 768); });
  std::printf("layernorm %d x 768 decoder              %8.3f %6.1f\n", rows, t * 1e3, 8.0 * rows * 768 / t * 1e-9);
  std::vector<float> g = randn(size_t(rows) * 4096, 15);
  t = best_seconds([&] { k::gelu(g.data(), int64_t(g.size())); });
  std::printf("gelu (erf) %d x 4096                  %8.3f %6.1f\n", rows, t * 1e3, 8.0 * g.size() / t * 1e-9);
  std::vector<int32_t> pos(size_t(rows) * 2);
  for (int r = 0; r < rows; r++) { pos[size_t(2 * r)] = r / 32; pos[size_t(2 * r + 1)] = r % 32; }
  std::vector<float> qk = randn(size_t(rows) * 3 * C, 16);
  t = best_seconds([&] { k::rope2d(qk.data(), rows, 3 * C, 16, 64, pos.data(), 100.0f, 1.0f, true); });
  std::printf("rope2d fp16 quirk %d x 16 x 64            %8.3f %6.1f\n", rows, t * 1e3, 8.0 * rows * C / t * 1e-9);
  // The decoder's state stream: 16 heads of 48 (Q = 12, less than an AVX-512 vector).
  t = best_seconds([&] { k::rope2d(qk.data(), rows, 3 * C, 16, 48, pos.data(), 100.0f, 1.0f, false); });
  std::printf("rope2d %d x 16 x 48 state stream         %8.3f %6.1f\n", rows, t * 1e3, 8.0 * rows * 768 / t * 1e-9);
}

}  // namespace

int main(int argc, char** argv) {
  const char* only = nullptr;
  for (int i = 1; i < argc; i++) {
    if (std::strcmp(argv[i], "--quick") == 0) g_reps = 1;
    else if (std::strcmp(argv[i], "--reps") == 0 && i + 1 < argc) g_reps = std::max(1, std::atoi(argv[++i]));
    else if (std::strcmp(argv[i], "--only") == 0 && i + 1 < argc) only = argv[++i];
    else if (std::strcmp(argv[i], "--isa") == 0 && i + 1 < argc) {
      const char* err = nullptr;
      if (!k::set_isa(argv[++i], &err)) {
        std::fprintf(stderr, "bench_kernels: %s\n", err);
        return 2;
      }
    } else {
      std::fprintf(stderr, "usage: bench_kernels [--quick] [--reps N] [--isa NAME] [--only linear|f16|q8|mini|attention|conv|misc]\n");
      return 2;
    }
  }
  const int T = k::max_threads();
  std::printf("variant: %s (int8 path: %s), supported: %s\n", k::isa_name(), k::active_isa().int8_path,
              k::isa_supported());
  std::printf("cpu features: %s\n", k::cpu_features());
  // Warm-up (thread team, clocks), then the best of two measurements of each peak.
  k::active_isa().peak_f32_gflops(T);
  g_peak_f32 = std::max(k::active_isa().peak_f32_gflops(T), k::active_isa().peak_f32_gflops(T));
  g_peak_int8 = std::max(k::active_isa().peak_int8_gops(T), k::active_isa().peak_int8_gops(T));
  std::printf("threads: %d, measured peak: f32 FMA %.1f GFLOP/s, int8 dot %.1f GOP/s\n", T, g_peak_f32, g_peak_int8);
#ifdef MUT3R_HAVE_CBLAS
  openblas_set_num_threads(T);
  std::printf("OpenBLAS core: %s\n", openblas_get_corename());
#else
  std::printf("OpenBLAS: not found at build time (no sgemm comparison)\n");
#endif
  bench_linear(only);
  bench_mini(only);
  bench_attention(only);
  bench_conv(only);
  bench_misc(only);
  // Peak again at the end: a busy machine shows up as a drift between the two.
  const double end_peak = k::active_isa().peak_f32_gflops(T);
  std::printf("\nmeasured peak at the end: f32 FMA %.1f GFLOP/s%s\n", end_peak,
              end_peak < 0.9 * g_peak_f32 ? "  (dropped: the machine was busy, figures are low)" : "");
  return 0;
}
