// Every kernel against a plain double-precision re-statement of its definition, on every
// instruction-set variant this CPU runs (each test loops over kernels::isa_supported()), over
// edge shapes: M = 1 and M <= 4 (dot-product path), M not a multiple of the micro-tile, odd N
// and N not a multiple of the panel width, K not a multiple of any vector, block or K-block
// size, head dims 8..128, N and N + 1 tokens. Tolerances are normalised MSE (as ggml's
// test-backend-ops uses); the int8 path is checked exactly on inputs whose products and scales
// are exactly representable.
#include <doctest/doctest.h>

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <random>
#include <string>
#include <atomic>
#include <thread>
#include <vector>

#include "kernels.h"
#include "kernels_internal.h"

namespace k = mut3r::kernels;

namespace {

std::vector<float> randn(size_t n, uint32_t seed, float scale = 1.0f) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> d(0.0f, scale);
  std::vector<float> v(n);
  for (auto& x : v) x = d(rng);
  return v;
}

// Normalised mean squared error, as ggml's test-backend-ops uses.
double nmse(const float* a, const double* ref, size_t n) {
  double num = 0, den = 0;
  for (size_t i = 0; i < n; i++) {
    num += (a[i] - ref[i]) * (a[i] - ref[i]);
    den += ref[i] * ref[i];
  }
  return den > 0 ? num / den : num;
}

double gelu_ref(double x) { return 0.5 * x * (1.0 + std::erf(x / std::sqrt(2.0))); }

std::vector<std::string> isas() {
  std::vector<std::string> out;
  std::string s = k::isa_supported();
  size_t p = 0;
  while (p <= s.size()) {
    const size_t q = s.find(',', p);
    const std::string name = s.substr(p, q == std::string::npos ? std::string::npos : q - p);
    if (!name.empty()) out.push_back(name);
    if (q == std::string::npos) break;
    p = q + 1;
  }
  return out;
}

// Runs fn once per supported variant (restoring the variant in use afterwards).
void for_each_isa(const std::function<void()>& fn) {
  const std::string before = k::isa_name();
  for (const std::string& name : isas()) {
    REQUIRE(k::set_isa(name.c_str()));
    CAPTURE(name);
    fn();
  }
  REQUIRE(k::set_isa(before.c_str()));
}

}  // namespace

TEST_CASE("kernel variants: the one chosen, the ones this CPU runs") {
  std::printf("kernels: variant in use: %s (int8 path: %s)\n", k::isa_name(),
              k::active_isa().int8_path);
  std::printf("kernels: variants supported here: %s\n", k::isa_supported());
  std::printf("kernels: cpu features: %s\n", k::cpu_features());
  const char* env = std::getenv("MUT3R_ISA");
  if (env && *env && std::strcmp(env, "best") != 0) {
    // The override must have taken effect: a CI run per variant tests what it says.
    CHECK_MESSAGE(std::string(k::isa_name()) == env, "MUT3R_ISA=" << env << " but running "
                                                          << k::isa_name());
    CHECK(k::isa_override_error() == nullptr);
  }
  CHECK(!isas().empty());
  CHECK(isas().front() == "generic");
  // The bf16 dot product for AttentionArgs::bf16: AVX-512 BF16 in the avx512 variant, the BF16
  // extension in the aarch64 ones.
  std::printf("kernels: bf16 attention: %s\n", k::attention_bf16_path() ? k::attention_bf16_path() : "none");
  const std::string isa = k::isa_name();
  const bool aarch64_isa =
#if defined(__aarch64__)
      isa == "neon" || isa == "neon-dotprod";
#else
      false;
#endif
  CHECK((k::attention_bf16_path() != nullptr) ==
        ((isa == "avx512" && k::cpu().avx512bf16) || (aarch64_isa && k::cpu().bf16)));
  // Errors are reported, never a crash, and leave the variant in place.
  const std::string before = k::isa_name();
  const char* err = nullptr;
  CHECK_FALSE(k::set_isa("no-such-isa", &err));
  REQUIRE(err != nullptr);
  CHECK(std::string(err).find("unknown") != std::string::npos);
  CHECK(k::isa_name() == before);
  const char* foreign =
#if defined(__x86_64__)
      "neon";
#else
      "avx512";
#endif
  err = nullptr;
  CHECK_FALSE(k::set_isa(foreign, &err));
  REQUIRE(err != nullptr);
  CHECK(std::string(err).find("not available") != std::string::npos);
  CHECK(k::isa_name() == before);
  CHECK(k::set_isa("best"));
  CHECK(k::isa_name() == isas().back());
  CHECK(k::set_isa(before.c_str()));
}

TEST_CASE("fp16 rounding: round to nearest even, overflow, subnormals") {
  CHECK(k::fp16_round(1.0f) == 1.0f);
  CHECK(k::fp16_round(65504.0f) == 65504.0f);
  CHECK(std::isinf(k::fp16_round(65520.0f)));
  CHECK(k::fp16_round(65519.0f) == 65504.0f);
  CHECK(k::fp16_round(1.0f + 1.0f / 2048) == 1.0f);                   // tie -> even
  CHECK(k::fp16_round(1.0f + 3.0f / 2048) == 1.0f + 2.0f / 1024);     // tie -> even (up)
  CHECK(k::fp16_round(std::ldexp(1.0f, -24)) == std::ldexp(1.0f, -24));  // smallest subnormal
  CHECK(k::fp16_round(std::ldexp(1.0f, -25)) == 0.0f);                 // tie -> even (0)
  CHECK(k::fp16_round(std::ldexp(1.5f, -25)) == std::ldexp(1.0f, -24));
  CHECK(k::fp16_round(-2.5f) == -2.5f);
  CHECK(std::isnan(k::fp16_round(NAN)));
  // Every half value round-trips exactly.
  for (uint32_t h = 0; h < 0x10000; h++) {
    const float f = k::fp16_bits_to_fp32(uint16_t(h));
    if (std::isnan(f)) continue;
    REQUIRE(k::fp32_to_fp16_bits(f) == uint16_t(h));
  }
}

namespace {

// y reference in double; W given as float values (already rounded for f16 / q8 weights).
std::vector<double> linear_ref(const std::vector<float>& x, int M, int ldx, const std::vector<float>& w,
                               int N, int K, const float* b, int ldy, int ep, double init) {
  std::vector<double> ref(size_t(M) * ldy, init);
  for (int m = 0; m < M; m++)
    for (int n = 0; n < N; n++) {
      double acc = 0;
      for (int i = 0; i < K; i++) acc += double(x[size_t(m) * ldx + i]) * w[size_t(n) * K + i];
      if (b) acc += b[n];
      if (ep == 1) acc = gelu_ref(acc);
      if (ep == 2) acc += init;
      ref[size_t(m) * ldy + n] = acc;
    }
  return ref;
}

}  // namespace

TEST_CASE("linear: f32 weights, all epilogues, edge shapes, every variant") {
  struct S { int M, K, N; };
  std::vector<S> shapes;
  for (int M : {1, 2, 3, 4, 5, 7, 13, 17})
    for (int K : {1, 7, 33, 64, 129})
      for (int N : {1, 5, 31, 65}) shapes.push_back({M, K, N});
  // K above every K block (so partial sums carry over blocks), N over several panels.
  shapes.push_back({19, 1300, 70});
  shapes.push_back({64, 200, 129});
  // Enough panels for the shared counter (at least 4 a thread, K blocks in turn).
  shapes.push_back({20, 1200, 520});
  for_each_isa([&] {
    for (const S& s : shapes) {
      CAPTURE(s.M); CAPTURE(s.K); CAPTURE(s.N);
      const int ldx = s.K + 3, ldy = s.N + 1;
      const auto x = randn(size_t(s.M) * ldx, 1u + s.M + s.K);
      const auto w = randn(size_t(s.N) * s.K, 2u + s.N);
      const auto b = randn(size_t(s.N), 3u);
      k::Matrix W{k::WeightType::f32, w.data(), s.N, s.K};
      for (int ep = 0; ep < 3; ep++) {
        std::vector<float> y(size_t(s.M) * ldy, 0.5f);
        const auto ref = linear_ref(x, s.M, ldx, w, s.N, s.K, ep == 1 ? nullptr : b.data(), ldy, ep, 0.5);
        k::linear(x.data(), s.M, ldx, W, ep == 1 ? nullptr : b.data(), y.data(), ldy, k::Epilogue(ep));
        CHECK(nmse(y.data(), ref.data(), y.size()) < 1e-10);
        for (int m = 0; m < s.M; m++) CHECK(y[size_t(m) * ldy + s.N] == 0.5f);  // padding untouched
      }
    }
  });
}

TEST_CASE("linear: f16 weights (converted on the fly), every variant") {
  struct S { int M, K, N; };
  for_each_isa([&] {
    for (S s : {S{1, 70, 9}, S{3, 16, 4}, S{5, 70, 9}, S{17, 33, 65}, S{30, 1200, 40}}) {
      CAPTURE(s.M); CAPTURE(s.K); CAPTURE(s.N);
      const auto x = randn(size_t(s.M) * s.K, 11);
      auto w = randn(size_t(s.N) * s.K, 12);
      std::vector<uint16_t> wh(w.size());
      for (size_t i = 0; i < w.size(); i++) {
        wh[i] = k::fp32_to_fp16_bits(w[i]);
        w[i] = k::fp16_bits_to_fp32(wh[i]);
      }
      const auto b = randn(size_t(s.N), 13);
      std::vector<float> y(size_t(s.M) * s.N);
      k::linear(x.data(), s.M, s.K, k::Matrix{k::WeightType::f16, wh.data(), s.N, s.K}, b.data(), y.data(), s.N,
                k::Epilogue::gelu);
      const auto ref = linear_ref(x, s.M, s.K, w, s.N, s.K, b.data(), s.N, 1, 0.0);
      CHECK(nmse(y.data(), ref.data(), y.size()) < 1e-10);
    }
  });
}

namespace {

// Q8_0 weights of w (the converter's encoding, GGUF's rule); w is overwritten with the
// dequantized values.
std::vector<k::BlockQ8_0> quantize_weights(std::vector<float>& w) {
  std::vector<k::BlockQ8_0> q(w.size() / 32);
  k::encode_q8_0(w.data(), int64_t(w.size()), q.data());
  for (size_t b = 0; b < q.size(); b++)
    for (int j = 0; j < 32; j++) w[b * 32 + j] = k::fp16_bits_to_fp32(q[b].d) * q[b].qs[j];
  return q;
}

// Q8_0 blocks with integer values in [-127, 127] and power-of-two scales (exact in fp16), and
// their values as doubles.
void exact_q8_weights(std::mt19937& rng, std::vector<k::BlockQ8_0>* wq, std::vector<double>* wd) {
  std::uniform_int_distribution<int> U(-127, 127);
  for (size_t b = 0; b < wq->size(); b++) {
    const float d = std::ldexp(1.0f, -int(b % 5) - 3);
    (*wq)[b].d = k::fp32_to_fp16_bits(d);
    for (int j = 0; j < 32; j++) {
      (*wq)[b].qs[j] = int8_t(U(rng));
      (*wd)[b * 32 + j] = double(d) * (*wq)[b].qs[j];
    }
  }
}

}  // namespace

TEST_CASE("linear: Q8_0 weights, int8 path exact on representable inputs, every variant") {
  struct S { int M, K, N; };
  for_each_isa([&] {
    for (S s : {S{1, 32, 1}, S{3, 64, 7}, S{5, 96, 33}, S{17, 1056, 49}, S{13, 64, 100}}) {
      CAPTURE(s.M); CAPTURE(s.K); CAPTURE(s.N);
      // Activations: integers with |x| <= 127 and 127 present in every block (scale 1, exact
      // quantization); weights: integers times a power of two per block (exact fp16 scale).
      std::mt19937 rng(7u + s.K);
      std::uniform_int_distribution<int> U(-127, 127);
      std::vector<float> x(size_t(s.M) * s.K);
      for (size_t i = 0; i < x.size(); i++) x[i] = i % 32 == 5 ? 127.0f : float(U(rng));
      std::vector<k::BlockQ8_0> wq(size_t(s.N) * s.K / 32);
      std::vector<double> wd(size_t(s.N) * s.K);
      exact_q8_weights(rng, &wq, &wd);
      k::Matrix W{k::WeightType::q8_0, wq.data(), s.N, s.K};
      std::vector<unsigned char> scratch(k::linear_scratch_bytes(s.M, W) + 1);
      std::vector<float> y(size_t(s.M) * s.N);
      // Misaligned scratch on purpose: any alignment works.
      k::linear(x.data(), s.M, s.K, W, nullptr, y.data(), s.N, k::Epilogue::none, scratch.data() + 1);
      for (int m = 0; m < s.M; m++)
        for (int n = 0; n < s.N; n++) {
          double acc = 0;
          for (int i = 0; i < s.K; i++) acc += double(x[size_t(m) * s.K + i]) * wd[size_t(n) * s.K + i];
          REQUIRE(y[size_t(m) * s.N + n] == float(acc));
        }
    }
  });
}

TEST_CASE("linear: Q8_0 int8 path quantizes the activations exactly as the scalar rule, every variant") {
  // Weight row n is the unit vector e_n (one 1 in block n / 32, scale 1), so y[m][n] is
  // q[m][n] * d[m][n / 32] rounded once: the vector quantizers must reproduce
  // q8_quantize_rows_generic's q and d bit for bit. 67 blocks: more than one chunk of scales,
  // and a partial group of 16 blocks.
  const int M = 3, K = 67 * 32, N = K;
  std::vector<float> x(size_t(M) * K);
  std::mt19937 rng(5);
  std::normal_distribution<float> nd(0.0f, 1.0f);
  for (int m = 0; m < M; m++)
    for (int b = 0; b < K / 32; b++) {
      float* xb = x.data() + size_t(m) * K + 32 * b;
      const int kind = (b + m) % 6;
      for (int j = 0; j < 32; j++) {
        switch (kind) {
          case 0: xb[j] = 0.0f; break;                                   // all zero: d = 0
          case 1: xb[j] = j == 3 ? 127.0f : float(j % 9) - 4.5f; break;  // x / d = k + 0.5
          case 2: xb[j] = j % 2 ? -0.0f : (j == 0 ? -1e-30f : 0.0f); break;
          case 3: xb[j] = nd(rng) * 1e3f; break;
          case 4: xb[j] = nd(rng) * 1e-3f; break;
          default: xb[j] = j == 7 ? 1e6f : nd(rng); break;
        }
      }
    }
  std::vector<k::BlockQ8_0> wq(size_t(N) * K / 32);
  for (int n = 0; n < N; n++)
    for (int b = 0; b < K / 32; b++) {
      k::BlockQ8_0& blk = wq[size_t(n) * (K / 32) + b];
      blk.d = k::fp32_to_fp16_bits(1.0f);
      for (int j = 0; j < 32; j++) blk.qs[j] = int8_t(32 * b + j == n ? 1 : 0);
    }
  const k::Matrix W{k::WeightType::q8_0, wq.data(), N, K};
  std::vector<unsigned char> ref_scratch(k::linear_scratch_bytes(M, W));
  const k::Q8Act qa = k::q8_act_view(ref_scratch.data(), M, K);
  k::q8_quantize_rows_generic(x.data(), M, K, K, qa);
  for_each_isa([&] {
    std::vector<unsigned char> scratch(k::linear_scratch_bytes(M, W));
    std::vector<float> y(size_t(M) * N);
    k::linear(x.data(), M, K, W, nullptr, y.data(), N, k::Epilogue::none, scratch.data());
    for (int m = 0; m < M; m++)
      for (int n = 0; n < N; n++) {
        CAPTURE(m); CAPTURE(n);
        const float want = float(qa.q[size_t(m) * qa.Kp + n]) * qa.d[size_t(m) * (K / 32) + n / 32];
        REQUIRE(y[size_t(m) * N + n] == want);
      }
  });
}

TEST_CASE("conv2d: the int8 path's input quantizer (channel planes to pixel blocks) is the activations' rule bit for bit, every variant") {
  // Each pixel's blocks of 32 channels quantized as q8_quantize_rows_generic quantizes a row
  // (ReLU first when asked), the scale stored as fp16. 300 pixels: groups of whole cache lines
  // and a partial one; plane strides with and without a 4 KiB multiple.
  const int nbc = 3, C = nbc * 32;
  const int64_t n_pix = 300;
  std::mt19937 rng(9);
  std::normal_distribution<float> nd(0.0f, 1.0f);
  for (const int64_t plane : {int64_t(337), int64_t(1024)}) {
    std::vector<float> x(size_t(C) * plane, std::nanf(""));  // past n_pix: never read
    for (int64_t p = 0; p < n_pix; p++)
      for (int b = 0; b < nbc; b++) {
        const int kind = int((p + b) % 7);
        for (int j = 0; j < 32; j++) {
          float v;
          switch (kind) {
            case 0: v = 0.0f; break;                                   // all zero: d = 0
            case 1: v = j == 3 ? 127.0f : float(j % 9) - 4.5f; break;  // x / d = k + 0.5
            case 2: v = j % 2 ? -0.0f : (j == 0 ? -1e-30f : 0.0f); break;
            case 3: v = nd(rng) * 1e3f; break;
            case 4: v = nd(rng) * 1e-3f; break;
            case 5: v = -std::fabs(nd(rng)); break;                   // all negative: 0 after ReLU
            default: v = j == 7 ? 1e6f : nd(rng); break;
          }
          x[size_t(b * 32 + j) * plane + p] = v;
        }
      }
    for (const bool relu : {false, true}) {
      CAPTURE(plane); CAPTURE(relu);
      std::vector<k::BlockQ8_0> want(size_t(n_pix) * nbc);
      for (int64_t p = 0; p < n_pix; p++)
        for (int b = 0; b < nbc; b++) {
          float v[32], d;
          int8_t q[32];
          for (int j = 0; j < 32; j++) {
            const float xv = x[size_t(b * 32 + j) * plane + p];
            v[j] = relu && !(xv > 0.0f) ? 0.0f : xv;
          }
          k::q8_quantize_rows_generic(v, 1, 0, 32, k::Q8Act{q, &d, 32});
          want[size_t(p) * nbc + b].d = k::fp32_to_fp16_bits(d);
          std::memcpy(want[size_t(p) * nbc + b].qs, q, 32);
        }
      for_each_isa([&] {
        std::vector<k::BlockQ8_0> got(want.size());
        k::active_isa().q8_quantize_planes(x.data(), plane, n_pix, nbc, relu, got.data());
        for (size_t i = 0; i < want.size(); i++) {
          CAPTURE(i);
          REQUIRE(got[i].d == want[i].d);
          REQUIRE(std::memcmp(got[i].qs, want[i].qs, 32) == 0);
        }
      });
    }
  }
}

TEST_CASE("linear: Q8_0 int8 path gives the same bits on any thread count, every variant") {
  // Every output comes from one tile whatever the split of columns and rows over threads.
  struct S { int M, K, N; };
  for_each_isa([&] {
    for (S s : {S{37, 4160, 81}, S{200, 256, 48}, S{5, 96, 1000}, S{1, 2080, 301}}) {
      CAPTURE(s.M); CAPTURE(s.K); CAPTURE(s.N);
      const auto x = randn(size_t(s.M) * s.K, 31u + s.N);
      auto w = randn(size_t(s.N) * s.K, 32u + s.N);
      const auto wq = quantize_weights(w);
      const auto b = randn(size_t(s.N), 33);
      const k::Matrix W{k::WeightType::q8_0, wq.data(), s.N, s.K};
      std::vector<unsigned char> scratch(k::linear_scratch_bytes(s.M, W));
      const int before = k::max_threads();
      std::vector<float> y1;
      for (int t : {1, 2, 3}) {
        CAPTURE(t);
        k::set_threads(t);
        std::vector<float> y(size_t(s.M) * s.N);
        k::linear(x.data(), s.M, s.K, W, b.data(), y.data(), s.N, k::Epilogue::gelu, scratch.data());
        if (y1.empty()) y1 = y;
        CHECK(std::memcmp(y.data(), y1.data(), y.size() * sizeof(float)) == 0);
      }
      k::set_threads(before);
    }
  });
}

TEST_CASE("layernorm_quantized then linear(nullptr): the bits of layernorm then linear, Q8_0, every variant") {
  // The fused path quantizes the normalised rows in place of linear(): the outputs must be
  // the unfused ones exactly, for the gemv (M = 1) and the GEMM, with ModLN, every epilogue,
  // and one scratch read by two linears (K and V of a cross-attention).
  struct S { int M, C, N; };
  for_each_isa([&] {
    for (S s : {S{1, 64, 7}, S{7, 1056, 40}, S{13, 768, 33}, S{40, 96, 65}}) {
      for (int mod = 0; mod < 2; mod++) {
        CAPTURE(s.M); CAPTURE(s.C); CAPTURE(s.N); CAPTURE(mod);
        const int ldx = s.C + 5;
        auto x = randn(size_t(s.M) * ldx, 51u + s.C, 2.0f);
        for (int i = 0; i < s.C; i++) x[size_t(i)] += 8.0f;  // a large mean in row 0
        const auto g = randn(size_t(s.C), 52), be = randn(size_t(s.C), 53);
        const auto ms = randn(size_t(s.C), 54), mh = randn(size_t(s.C), 55);
        const float* msp = mod ? ms.data() : nullptr;
        const float* mhp = mod ? mh.data() : nullptr;
        auto w1 = randn(size_t(s.N) * s.C, 56u + s.N), w2 = randn(size_t(s.N) * s.C, 57u + s.N);
        const auto wq1 = quantize_weights(w1), wq2 = quantize_weights(w2);
        const auto b = randn(size_t(s.N), 58);
        const k::Matrix W1{k::WeightType::q8_0, wq1.data(), s.N, s.C}, W2{k::WeightType::q8_0, wq2.data(), s.N, s.C};
        REQUIRE(k::layernorm_quantized_applies(W1));
        std::vector<float> xn(size_t(s.M) * s.C);
        k::layernorm(x.data(), s.M, ldx, s.C, g.data(), be.data(), 1e-6f, xn.data(), s.C, msp, mhp);
        std::vector<unsigned char> scratch(k::linear_scratch_bytes(s.M, W1)), fused(scratch.size());
        k::layernorm_quantized(x.data(), s.M, ldx, s.C, g.data(), be.data(), 1e-6f, fused.data(), msp, mhp);
        for (int ep = 0; ep < 3; ep++) {
          CAPTURE(ep);
          for (const k::Matrix* W : {&W1, &W2}) {
            std::vector<float> y(size_t(s.M) * s.N, 0.5f), yf(y);
            k::linear(xn.data(), s.M, s.C, *W, b.data(), y.data(), s.N, k::Epilogue(ep), scratch.data());
            k::linear(nullptr, s.M, 0, *W, b.data(), yf.data(), s.N, k::Epilogue(ep), fused.data());
            CHECK(std::memcmp(y.data(), yf.data(), y.size() * sizeof(float)) == 0);
          }
        }
      }
    }
    // Where the int8 path does not apply, the fused one does not either.
    const std::vector<float> wf(size_t(4) * 64, 0.5f);
    CHECK_FALSE(k::layernorm_quantized_applies(k::Matrix{k::WeightType::f32, wf.data(), 4, 64}));
    CHECK_FALSE(k::layernorm_quantized_applies(k::Matrix{k::WeightType::q8_0, wf.data(), 4, 48}));
    CHECK_FALSE(k::layernorm_quantized_applies(k::Matrix{k::WeightType::q8_0, wf.data(), 4, k::kLayerNormQ8MaxC + 32}));
  });
}

TEST_CASE("linear: Q8_0 weights on random activations, with and without scratch, every variant") {
  struct S { int M, K, N; };
  for_each_isa([&] {
    // K = 4160: more than one K block on every variant (the partial sums go through y). M = 1
    // takes the one-row path: an odd block count (a short last step on two-block variants),
    // more than one chunk of 64 scales (65 and 130 blocks).
    for (S s : {S{1, 64, 5}, S{4, 96, 17}, S{7, 1088, 33}, S{33, 256, 65}, S{9, 4160, 40},
                S{1, 2080, 9}, S{1, 4160, 70}, S{1, 96, 3}}) {
      CAPTURE(s.M); CAPTURE(s.K); CAPTURE(s.N);
      const int ldx = s.K + 8;
      const auto x = randn(size_t(s.M) * ldx, 21u + s.M);
      auto w = randn(size_t(s.N) * s.K, 22u + s.N);
      const auto wq = quantize_weights(w);
      const auto b = randn(size_t(s.N), 23);
      k::Matrix W{k::WeightType::q8_0, wq.data(), s.N, s.K};
      // Reference of the int8 path: activations quantized by the scalar rule, exact products.
      std::vector<unsigned char> scratch(k::linear_scratch_bytes(s.M, W));
      const k::Q8Act qa = k::q8_act_view(scratch.data(), s.M, s.K);
      k::q8_quantize_rows_generic(x.data(), s.M, ldx, s.K, qa);
      std::vector<float> xq(size_t(s.M) * ldx, 0.0f);
      for (int m = 0; m < s.M; m++)
        for (int i = 0; i < s.K; i++)
          xq[size_t(m) * ldx + i] = qa.q[size_t(m) * qa.Kp + i] * qa.d[size_t(m) * (qa.Kp / 32) + i / 32];
      for (int ep = 0; ep < 3; ep++) {
        CAPTURE(ep);
        std::vector<float> y(size_t(s.M) * s.N, 0.25f), y0(size_t(s.M) * s.N, 0.25f);
        k::linear(x.data(), s.M, ldx, W, b.data(), y.data(), s.N, k::Epilogue(ep), scratch.data());
        const auto ref = linear_ref(xq, s.M, ldx, w, s.N, s.K, b.data(), s.N, ep, 0.25);
        CHECK(nmse(y.data(), ref.data(), y.size()) < 1e-10);
        // Without scratch: dequantized weights, f32 activations.
        k::linear(x.data(), s.M, ldx, W, b.data(), y0.data(), s.N, k::Epilogue(ep));
        const auto ref0 = linear_ref(x, s.M, ldx, w, s.N, s.K, b.data(), s.N, ep, 0.25);
        CHECK(nmse(y0.data(), ref0.data(), y0.size()) < 1e-10);
        // And the int8 path stays close to it (activation quantization error only).
        CHECK(nmse(y.data(), ref0.data(), y.size()) < 2e-2);
      }
    }
  });
}

TEST_CASE("linear f32 / f16: the same bits on any thread count, every variant") {
  // Threads split the columns in whole vectors; each output is computed the same way whatever
  // the split (narrow panels at the ends of the ranges included).
  struct S { int M, K, N; };
  for_each_isa([&] {
    for (S s : {S{197, 192, 192}, S{37, 300, 70}, S{64, 1200, 1000}, S{6, 40, 17}}) {
      CAPTURE(s.M); CAPTURE(s.K); CAPTURE(s.N);
      const auto x = randn(size_t(s.M) * s.K, 41u + s.N), w = randn(size_t(s.N) * s.K, 42u + s.N);
      const auto b = randn(size_t(s.N), 43);
      std::vector<uint16_t> wh(w.size());
      for (size_t i = 0; i < w.size(); i++) wh[i] = k::fp32_to_fp16_bits(w[i]);
      const k::Matrix Ws[2] = {{k::WeightType::f32, w.data(), s.N, s.K}, {k::WeightType::f16, wh.data(), s.N, s.K}};
      const int before = k::max_threads();
      for (const k::Matrix& W : Ws) {
        CAPTURE(int(W.type));
        std::vector<float> y1;
        for (int t : {1, 2, 3}) {
          CAPTURE(t);
          k::set_threads(t);
          std::vector<float> y(size_t(s.M) * s.N);
          k::linear(x.data(), s.M, s.K, W, b.data(), y.data(), s.N, k::Epilogue::gelu);
          if (y1.empty()) y1 = y;
          CHECK(std::memcmp(y.data(), y1.data(), y.size() * sizeof(float)) == 0);
        }
      }
      k::set_threads(before);
    }
  });
}

TEST_CASE("parallel_for runs every item once, in ranges; copy_floats copies exactly n floats") {
  const int before = k::max_threads();
  for (int t : {1, 2, 3}) {
    CAPTURE(t);
    k::set_threads(t);
    for (int64_t n : {0, 1, 2, 7, 1000}) {
      for (double cost : {1.0, 1e6}) {  // one thread (small work), then the whole team
        CAPTURE(n); CAPTURE(cost);
        std::vector<std::atomic<int>> seen(size_t(n) + 1);
        for (auto& v : seen) v = 0;
        std::atomic<int> calls{0};
        k::parallel_for(n, cost, [&](int64_t lo, int64_t hi) {
          CHECK(lo < hi);
          calls++;
          for (int64_t i = lo; i < hi; i++) seen[size_t(i)]++;
        });
        for (int64_t i = 0; i < n; i++) CHECK_MESSAGE(seen[size_t(i)] == 1, "item " << i);
        CHECK(seen[size_t(n)] == 0);
        // Small work on the calling thread alone; large work on the whole team, a range each.
        CHECK(calls == std::min<int64_t>(cost > 1.0 ? k::max_threads() : 1, n));
      }
    }
    for (size_t n : {size_t(0), size_t(1), size_t(4095), size_t(4097), size_t(100003)}) {
      CAPTURE(n);
      const size_t guard = 8192;  // more than a copy unit: an overrun shows as values, not a crash
      const auto src = randn(n + guard, 61);
      std::vector<float> dst(n + guard, -7.0f);
      k::copy_floats(dst.data(), src.data(), n);
      CHECK(std::memcmp(dst.data(), src.data(), n * sizeof(float)) == 0);
      size_t touched = 0;  // nothing past n
      for (size_t i = n; i < n + guard; i++) touched += dst[i] != -7.0f;
      CHECK(touched == 0);
    }
  }
  k::set_threads(before);
}

TEST_CASE("set_threads is the calling thread's: another thread's setting leaves it alone") {
  // Streams stepped from two threads each set their count; a stream's attention scratch is
  // planned for its own, so one thread's setting must not reach the other.
  const int before = k::max_threads();
  k::set_threads(1);
  int seen = -1;
  std::thread other([&] {
    k::set_threads(3);
    seen = k::max_threads();
  });
  other.join();
  CHECK(seen == 3);
  CHECK(k::max_threads() == 1);
  k::set_threads(before);
}

TEST_CASE("work sharing: stolen ranges hand out every item once, owners front to back, thieves from the back") {
  // Three threads' ranges over 50 items (16, 17, 17), driven from one thread: thread 0 drains
  // its own range in batches of 4, then steals from the back of the fullest other range while
  // at least 8 items are left there; threads 2 and 1 then take what is left of theirs.
  k::StealRanges sr;
  const int nt = 3;
  const int64_t n = 50;
  for (int t = 0; t < nt; t++) sr.start(t, nt, n);
  std::vector<int> seen(n, 0);
  std::vector<std::pair<int64_t, int64_t>> runs0;
  int64_t lo, hi;
  while (sr.take(0, nt, 4, 8, &lo, &hi)) {
    REQUIRE(lo < hi);
    CHECK(hi - lo <= 4);
    runs0.push_back({lo, hi});
    for (int64_t i = lo; i < hi; i++) seen[size_t(i)]++;
  }
  // Own range: 0-4, 4-8, 8-12, 12-16. Then the backs of threads 1 (16..33) and 2 (33..50),
  // whichever is fuller (the first on a tie), until both have fewer than 8 left.
  REQUIRE(runs0.size() >= 4);
  CHECK(runs0[0] == std::make_pair(int64_t(0), int64_t(4)));
  CHECK(runs0[3] == std::make_pair(int64_t(12), int64_t(16)));
  CHECK(runs0[4] == std::make_pair(int64_t(29), int64_t(33)));  // thread 1's back (17 = 17)
  CHECK(runs0[5] == std::make_pair(int64_t(46), int64_t(50)));  // then thread 2's (13 < 17)
  for (int t : {2, 1}) {
    int64_t prev = -1;
    int left = 0;
    while (sr.take(t, nt, 4, 1 << 30, &lo, &hi)) {  // no stealing: only its own front
      CHECK(lo >= prev);
      prev = hi;
      for (int64_t i = lo; i < hi; i++) seen[size_t(i)]++, left++;
    }
    CHECK(left < 8);  // the thief left fewer than min_steal
    CHECK(left > 0);
  }
  for (int64_t i = 0; i < n; i++) CHECK_MESSAGE(seen[size_t(i)] == 1, "item " << i);

  // Batches larger than half a range: a thief takes at most half of what is left (rounded
  // up), so the owner's share and the thief's end about together. Two threads over 40 items.
  {
    k::StealRanges s2;
    for (int t = 0; t < 2; t++) s2.start(t, 2, 40);
    std::vector<std::pair<int64_t, int64_t>> runs;
    while (s2.take(0, 2, 16, 8, &lo, &hi)) runs.push_back({lo, hi});
    const std::vector<std::pair<int64_t, int64_t>> expect = {{0, 16}, {16, 20}, {30, 40}, {25, 30}};
    CHECK(runs == expect);
    REQUIRE(s2.take(1, 2, 16, 8, &lo, &hi));  // the owner's 5 left
    CHECK(lo == 20);
    CHECK(hi == 25);
    CHECK_FALSE(s2.take(1, 2, 16, 8, &lo, &hi));
  }

  // Teams larger than kMax: share() gives each thread its static range (no barrier, nothing
  // stolen), so it can be driven from one thread too.
  // The same split from start() then drain(), as the int8 GEMM calls them around its own
  // barrier.
  const int big = k::StealRanges::kMax + 6;
  for (const bool via_start : {false, true}) {
    CAPTURE(via_start);
    std::vector<int> seen_big(300, 0);
    if (via_start)
      for (int t = 0; t < big; t++) sr.start(t, big, 300);
    for (int t = 0; t < big; t++) {
      auto f = [&](int64_t a, int64_t b) {
        CHECK(a == 300 * int64_t(t) / big);
        CHECK(b == 300 * int64_t(t + 1) / big);
        for (int64_t i = a; i < b; i++) seen_big[size_t(i)]++;
      };
      if (via_start)
        sr.drain(t, big, 300, 4, 8, f);
      else
        sr.share(t, big, 300, 4, 8, f);
    }
    for (int i = 0; i < 300; i++) CHECK_MESSAGE(seen_big[size_t(i)] == 1, "item " << i);
  }
}

TEST_CASE("work sharing: start_once sets up every range, so a late thread's items are taken by the others") {
  // One thread of three arrives: start_once() gives it the whole setup, and draining with
  // min_steal 1 it takes its own items, then every other range's from the back.
  {
    k::StealRanges sr;
    const int nt = 3;
    const int64_t n = 20;
    sr.start_once(nt, n);
    std::vector<int> seen(n, 0);
    sr.drain(0, nt, n, 2, 1, [&](int64_t lo, int64_t hi) {
      for (int64_t i = lo; i < hi; i++) seen[size_t(i)]++;
    });
    for (int64_t i = 0; i < n; i++) CHECK_MESSAGE(seen[size_t(i)] == 1, "item " << i);
    for (int t : {1, 2}) {  // the late ones: start_once() returns (set up already), nothing left
      sr.start_once(nt, n);
      int64_t lo, hi;
      CHECK_FALSE(sr.take(t, nt, 2, 1, &lo, &hi));
    }
  }
  // Four real threads, each start_once() then drain(): every item exactly once.
  for (int rep = 0; rep < 20; rep++) {
    k::StealRanges sr;
    const int nt = 4;
    const int64_t n = 1000;
    std::vector<std::atomic<int>> seen(n);
    for (auto& s : seen) s = 0;
    std::vector<std::thread> team;
    for (int t = 0; t < nt; t++)
      team.emplace_back([&, t] {
        sr.start_once(nt, n);
        sr.drain(t, nt, n, 3, 1, [&](int64_t lo, int64_t hi) {
          for (int64_t i = lo; i < hi; i++) seen[size_t(i)]++;
        });
      });
    for (auto& th : team) th.join();
    int wrong = 0;
    for (int64_t i = 0; i < n; i++) wrong += seen[size_t(i)] != 1;
    CHECK(wrong == 0);
  }
}

namespace {
// Self-attention of n tokens over a packed [n, 3C] qkv buffer (q, k, v side by side), with the
// probe's per-key sums into key_prob_sum.
k::AttentionArgs packed_self_attention(const std::vector<float>& qkv, int n, int heads, int hd, float scale,
                                       float* scratch, float* out, float* key_prob_sum) {
  const int C = heads * hd;
  k::AttentionArgs a;
  a.n_q = a.n_k = n; a.n_heads = heads; a.head_dim = hd;
  a.q = qkv.data(); a.k = qkv.data() + C; a.v = qkv.data() + 2 * C;
  a.ldq = a.ldk = a.ldv = 3 * C; a.ldo = C; a.scale = scale; a.scratch = scratch;
  a.out = out; a.key_prob_sum = key_prob_sum;
  return a;
}
}  // namespace

TEST_CASE("attention: the same bits on 1, 2 and 3 threads, with the probe's per-key sums, every variant, f32 and bf16 products") {
  // Each query row is computed the same way whoever runs it, and the probe's sums are kept per
  // fixed chunk of items and added in chunk order (at least 32 chunks): no bit depends on the
  // thread count or on which thread ran what. 197 queries and 4 heads: 132 items on AVX-512.
  for_each_isa([&] {
    const int n = 197, heads = 4, hd = 64, C = heads * hd;
    const auto qkv = randn(size_t(n) * 3 * C, 95);
    const int before = k::max_threads();
    for (bool bf16 : {false, true}) {
      CAPTURE(bf16);
      std::vector<float> o1, p1;
      for (int t : {1, 2, 3}) {
        CAPTURE(t);
        k::set_threads(t);
        std::vector<float> o(size_t(n) * C), p(size_t(n), 0.0f);
        std::vector<float> scratch(k::attention_scratch_floats(n, n, heads, hd, k::max_threads()));
        k::AttentionArgs a = packed_self_attention(qkv, n, heads, hd, 0.125f, scratch.data(), o.data(), p.data());
        a.bf16 = bf16;
        k::attention(a);
        if (o1.empty()) { o1 = o; p1 = p; }
        CHECK(std::memcmp(o.data(), o1.data(), o.size() * 4) == 0);
        CHECK(std::memcmp(p.data(), p1.data(), p.size() * 4) == 0);
      }
    }
    k::set_threads(before);
  });
}

TEST_CASE("linear and attention: bitwise deterministic for a fixed thread count") {
  for_each_isa([&] {
    const int M = 37, K = 300, N = 70;
    const auto x = randn(size_t(M) * K, 91), w = randn(size_t(N) * K, 92);
    k::Matrix W{k::WeightType::f32, w.data(), N, K};
    std::vector<float> y1(size_t(M) * N), y2(size_t(M) * N);
    k::linear(x.data(), M, K, W, nullptr, y1.data(), N);
    k::linear(x.data(), M, K, W, nullptr, y2.data(), N);
    CHECK(std::memcmp(y1.data(), y2.data(), y1.size() * 4) == 0);
    const int n = 70, heads = 3, hd = 16, C = heads * hd;
    const auto qkv = randn(size_t(n) * 3 * C, 93);
    std::vector<float> o1(size_t(n) * C), o2(size_t(n) * C), p1(size_t(n), 0.0f), p2(size_t(n), 0.0f);
    std::vector<float> scratch(k::attention_scratch_floats(n, n, heads, hd, k::max_threads()));
    k::attention(packed_self_attention(qkv, n, heads, hd, 0.25f, scratch.data(), o1.data(), p1.data()));
    k::attention(packed_self_attention(qkv, n, heads, hd, 0.25f, scratch.data(), o2.data(), p2.data()));
    CHECK(std::memcmp(o1.data(), o2.data(), o1.size() * 4) == 0);
    CHECK(std::memcmp(p1.data(), p2.data(), p1.size() * 4) == 0);
  });
}

namespace {

struct AttnRef {
  std::vector<double> out, psum;
};

// Plain definition: logits, optional biases/gates, softmax, optional row scaling, weighted sum.
// a.bf16: q, k, v rounded to bf16, and each exponential exp(l - the row's max) before it
// weights v (the sum that normalises them is of the exponentials as computed).
AttnRef attention_ref(const k::AttentionArgs& a) {
  AttnRef r;
  const int hd = a.head_dim;
  auto op = [&](float x) { return double(a.bf16 ? k::bf16_round(x) : x); };
  r.out.assign(size_t(a.n_q) * a.ldo, 0.0);
  r.psum.assign(size_t(a.n_k), 0.0);
  std::vector<double> s(size_t(a.n_k));
  for (int h = 0; h < a.n_heads; h++)
    for (int q = 0; q < a.n_q; q++) {
      double mx = -1e300;
      for (int kk = 0; kk < a.n_k; kk++) {
        double dot = 0;
        for (int d = 0; d < hd; d++) dot += op(a.q[q * a.ldq + h * hd + d]) * op(a.k[kk * a.ldk + h * hd + d]);
        double l = dot * a.scale;
        if (a.key_bias) l += a.key_bias[kk];
        if (a.pair_g)
          l += a.pair_beta * std::log(std::max(double(a.pair_eps), 1.0 - (1.0 - a.pair_g[q]) * a.pair_g[kk]));
        s[size_t(kk)] = l;
        mx = std::max(mx, l);
      }
      double sum = 0;
      for (auto& v : s) sum += (v = std::exp(v - mx));
      for (int kk = 0; kk < a.n_k; kk++) {
        const double p = s[size_t(kk)] / sum;
        r.psum[size_t(kk)] += p;
        const double pw = a.bf16 ? op(float(s[size_t(kk)])) / sum : p;
        const double ps = pw * (a.row_scale ? a.row_scale[q] : 1.0f);
        for (int d = 0; d < hd; d++) r.out[size_t(q) * a.ldo + h * hd + d] += ps * op(a.v[kk * a.ldv + h * hd + d]);
      }
    }
  return r;
}

// Random inputs of an attention case: q, k, v as column slices of one fused buffer (leading
// dimension 3C, like the engine), gate values g in [0, 1), log-domain key biases and row
// scales in (0, 1]; args points into them (shapes, q / k / v, scale 1/sqrt(hd); no output).
struct AttnInputs {
  std::vector<float> qkv, g, bias, rs;
  k::AttentionArgs args;
};
AttnInputs attn_inputs(int nq, int nk, int heads, int hd, uint32_t seed, uint32_t gate_seed) {
  const int C = heads * hd, n = std::max(nq, nk);
  AttnInputs in;
  in.qkv = randn(size_t(n) * 3 * C, seed);
  in.g.resize(size_t(n));
  in.bias.resize(size_t(nk));
  in.rs.resize(size_t(nq));
  std::mt19937 rng(gate_seed);
  std::uniform_real_distribution<float> U(0.0f, 0.999f);
  for (auto& x : in.g) x = U(rng);
  for (auto& x : in.bias) x = std::log(std::max(1e-6f, 1.0f - U(rng)));
  for (auto& x : in.rs) x = 1.0f - U(rng);
  k::AttentionArgs& a = in.args;
  a.n_q = nq; a.n_k = nk; a.n_heads = heads; a.head_dim = hd;
  a.q = in.qkv.data(); a.k = in.qkv.data() + C; a.v = in.qkv.data() + 2 * C;
  a.ldq = a.ldk = a.ldv = 3 * C;
  a.scale = 1.0f / std::sqrt(float(hd));
  return in;
}

}  // namespace

TEST_CASE("attention: head dims 8..128, N and N + 1 tokens, cross, every gating option, every variant") {
  struct Shape { int nq, nk, heads, hd; };
  const Shape shapes[] = {{1, 1, 1, 8},   {16, 16, 4, 8},  {7, 16, 2, 16}, {17, 5, 3, 48},
                          {33, 33, 2, 64}, {4, 9, 1, 128}, {64, 64, 2, 16}, {65, 65, 2, 48},
                          {20, 97, 1, 64}, {97, 97, 1, 128}, {1, 70, 3, 64}, {13, 1, 2, 32},
                          {9, 96, 2, 64},  {6, 120, 1, 16},   // last key block: 2 whole vectors, 3.5
                          {200, 200, 1, 64},   // several key blocks, the last one short
                          {20, 600, 1, 64},    // more key blocks
                          {12, 300, 2, 64},    // f32: v copied contiguous (n_k x d > 16K)
                          {10, 40, 16, 64}};   // f32: v copied (rows 12 KB apart, 4K-aliased)
  for_each_isa([&] {
    for (Shape sh : shapes) {
      for (int opt = 0; opt < 7; opt++) {
        CAPTURE(sh.nq); CAPTURE(sh.nk); CAPTURE(sh.heads); CAPTURE(sh.hd); CAPTURE(opt);
        const int C = sh.heads * sh.hd;
        const AttnInputs in = attn_inputs(sh.nq, sh.nk, sh.heads, sh.hd, 21u + sh.hd + sh.nk, 5);
        const std::vector<float>&g = in.g, &bias = in.bias, &rs = in.rs;
        k::AttentionArgs a = in.args;
        std::vector<float> out(size_t(sh.nq) * (C + 2), 7.0f);
        a.out = out.data(); a.ldo = C + 2;
        std::vector<float> psum(size_t(sh.nk), 0.5f);
        const bool self = sh.nq == sh.nk;
        if (opt == 1) a.key_bias = bias.data();
        if (opt == 2 && self) { a.pair_g = g.data(); a.pair_beta = 1.0f; }
        if (opt == 3 && self) { a.pair_g = g.data(); a.pair_beta = 2.0f; }
        if (opt == 4) a.row_scale = rs.data();
        if (opt == 5) { a.key_bias = bias.data(); a.row_scale = rs.data(); if (self) a.pair_g = g.data(); }
        if (opt != 6) a.key_prob_sum = psum.data();  // opt 6: the plain path, no probe
        std::vector<float> scratch(k::attention_scratch_floats(sh.nq, sh.nk, sh.heads, sh.hd, k::max_threads()));
        a.scratch = scratch.data();
        k::attention(a);
        const AttnRef r = attention_ref(a);
        std::vector<float> o(size_t(sh.nq) * C);
        std::vector<double> ro(o.size());
        for (int q = 0; q < sh.nq; q++)
          for (int c = 0; c < C; c++) {
            o[size_t(q) * C + c] = out[size_t(q) * (C + 2) + c];
            ro[size_t(q) * C + c] = r.out[size_t(q) * (C + 2) + c];
          }
        CHECK(nmse(o.data(), ro.data(), o.size()) < 1e-10);
        for (int q = 0; q < sh.nq; q++) CHECK(out[size_t(q) * (C + 2) + C] == 7.0f);  // padding untouched
        if (a.key_prob_sum) {
          for (auto& p : psum) p -= 0.5f;  // it accumulates (+=)
          CHECK(nmse(psum.data(), r.psum.data(), psum.size()) < 1e-10);
          double total = 0;
          for (float p : psum) total += p;
          CHECK(total == doctest::Approx(double(sh.heads) * sh.nq).epsilon(1e-5));
        }
      }
    }
  });
}

TEST_CASE("attention: keys masked by a -inf key bias get probability exactly 0, every variant") {
  // Their values never reach the output, however large, and the probe gives them 0: the
  // exponential of -inf is 0, not a tiny number (230 keys: a partial last key block; the
  // first 128 keys masked, at least one whole key block on every variant, so that a row's
  // running max is still -inf when its first keys come; then whole masked vectors and
  // scattered keys).
  static_assert(k::kAttMaxKeyBlock <= 128, "the masked front covers a whole key block");
  for_each_isa([&] {
    const int nq = 37, nk = 230, heads = 2, hd = 64, C = heads * hd;
    const auto q = randn(size_t(nq) * C, 61), kv = randn(size_t(nk) * 2 * C, 62);
    std::vector<float> bias(size_t(nk), 0.0f);
    for (int kk = 0; kk < nk; kk++)
      if (kk < 128 || kk % 3 == 1 || (kk >= 160 && kk < 176) || kk == nk - 1) bias[size_t(kk)] = -INFINITY;
    std::vector<float> out[2], psum[2];
    for (int big = 0; big < 2; big++) {
      std::vector<float> v = kv;  // [nk][2C]: k then v
      for (int kk = 0; kk < nk; kk++)
        if (bias[size_t(kk)] == -INFINITY)
          for (int c = 0; c < C; c++) v[size_t(kk) * 2 * C + C + c] = big ? 1e38f : 0.0f;
      out[big].assign(size_t(nq) * C, 0.0f);
      psum[big].assign(size_t(nk), 0.0f);
      std::vector<float> scratch(k::attention_scratch_floats(nq, nk, heads, hd, k::max_threads()));
      k::AttentionArgs a;
      a.n_q = nq; a.n_k = nk; a.n_heads = heads; a.head_dim = hd;
      a.q = q.data(); a.ldq = C; a.k = v.data(); a.ldk = 2 * C; a.v = v.data() + C; a.ldv = 2 * C;
      a.out = out[big].data(); a.ldo = C; a.scale = 0.125f; a.key_bias = bias.data();
      a.key_prob_sum = psum[big].data(); a.scratch = scratch.data();
      k::attention(a);
      if (big == 0) {  // against the plain definition, where the masked keys simply drop out
        const AttnRef r = attention_ref(a);
        for (float x : out[0]) CHECK(std::isfinite(x));
        CHECK(nmse(out[0].data(), r.out.data(), out[0].size()) < 1e-10);
      }
    }
    CHECK(std::memcmp(out[0].data(), out[1].data(), out[0].size() * 4) == 0);
    for (int kk = 0; kk < nk; kk++)
      if (bias[size_t(kk)] == -INFINITY) CHECK(psum[1][size_t(kk)] == 0.0f);
    double total = 0;
    for (float p : psum[1]) total += p;
    CHECK(total == doctest::Approx(double(heads) * nq).epsilon(1e-5));
  });
}

TEST_CASE("attention, bf16 products: the documented roundings, every variant (bf16 dot product where the CPU has one)") {
  // Against the reference with the same roundings: q, k, v to bf16, each exponential of a
  // row (relative to its max) to bf16 before it weights v. With at most 24 keys (one key block
  // on every variant; armv7's are the smallest) the kernels round the very same exponentials as the reference, so only
  // fp32 sums separate them, and leaving out any one rounding shows (the f32 products are 30
  // times further off). With more keys the online softmax's running max can move between
  // blocks, and so can the point an exponential is rounded at: errors of bf16's size, still
  // well under those of the f32 products. So does the multiplicative gate (pair_beta = 1),
  // which scales the exponentials after they are taken.
  std::printf("kernels: bf16 attention path of the best variant: %s\n", [] {
    const std::string before = k::isa_name();
    k::set_isa("best");
    const char* p = k::attention_bf16_path();
    k::set_isa(before.c_str());
    return p ? p : "none (fp32 operands rounded)";
  }());
  struct Shape { int nq, nk, heads, hd; double tol; };
  const Shape shapes[] = {{1, 1, 1, 16, 1e-9},   {7, 24, 2, 16, 1e-9},  {17, 5, 3, 48, 1e-9},
                          {33, 23, 2, 64, 1e-9}, {4, 9, 1, 128, 1e-9},  {13, 1, 2, 32, 1e-9},
                          {32, 32, 2, 16, 3e-6}, {65, 65, 2, 48, 3e-6}, {200, 201, 1, 64, 3e-6}, {40, 769, 2, 64, 3e-6}};
  for_each_isa([&] {
    for (Shape sh : shapes) {
      for (int opt = 0; opt < 5; opt++) {
        CAPTURE(sh.nq); CAPTURE(sh.nk); CAPTURE(sh.heads); CAPTURE(sh.hd); CAPTURE(opt);
        const int C = sh.heads * sh.hd;
        const AttnInputs in = attn_inputs(sh.nq, sh.nk, sh.heads, sh.hd, 41u + sh.hd + sh.nk, 6);
        const std::vector<float>&g = in.g, &bias = in.bias, &rs = in.rs;
        k::AttentionArgs a = in.args;
        a.ldo = C; a.bf16 = true;
        const bool self = sh.nq == sh.nk;
        if (opt == 1) a.key_bias = bias.data();
        if ((opt == 2 || opt == 3) && self) { a.pair_g = g.data(); a.pair_beta = 2.0f; }
        if (opt == 3) { a.key_bias = bias.data(); a.row_scale = rs.data(); }
        if (opt == 4 && self) { a.pair_g = g.data(); a.pair_beta = 1.0f; }
        const bool one_block = sh.tol < 1e-6, mul_gate = a.pair_g && a.pair_beta == 1.0f;
        std::vector<float> out(size_t(sh.nq) * C), psum(size_t(sh.nk), 0.0f);
        a.out = out.data(); a.key_prob_sum = psum.data();
        std::vector<float> scratch(k::attention_scratch_floats(sh.nq, sh.nk, sh.heads, sh.hd, k::max_threads()));
        a.scratch = scratch.data();
        k::attention(a);
        const AttnRef r = attention_ref(a);
        CHECK(nmse(out.data(), r.out.data(), out.size()) < (mul_gate ? 1e-5 : sh.tol));
        CHECK(nmse(psum.data(), r.psum.data(), psum.size()) < 1e-9);  // the probe: fp32 softmax
        if (sh.nk > 1 && !mul_gate) {  // the roundings are there: f32 products are further off
          k::AttentionArgs f = a;
          std::vector<float> out32(out.size()), p32(psum.size(), 0.0f);
          f.bf16 = false; f.out = out32.data(); f.key_prob_sum = p32.data();
          k::attention(f);
          CHECK(nmse(out32.data(), r.out.data(), out.size()) >
                (one_block ? 30 : 3) * nmse(out.data(), r.out.data(), out.size()));
        }
      }
    }
  });
}

TEST_CASE("layernorm, ModLN, GELU, SiLU, every variant") {
  for_each_isa([&] {
    for (int C : {1, 8, 33, 768, 1027}) {
      CAPTURE(C);
      const int rows = 5, ld = C + 3;
      auto x = randn(size_t(rows) * ld, 31, 3.0f);
      for (int i = 0; i < C; i++) x[size_t(i)] += 10.0f;  // a large mean in row 0
      const auto w = randn(size_t(C), 32), b = randn(size_t(C), 33), sc = randn(size_t(C), 34), sh = randn(size_t(C), 35);
      for (int mod = 0; mod < 2; mod++) {
        std::vector<float> y(size_t(rows) * C);
        k::layernorm(x.data(), rows, ld, C, w.data(), b.data(), 1e-6f, y.data(), C, mod ? sc.data() : nullptr,
                     mod ? sh.data() : nullptr);
        std::vector<double> ref(y.size());
        for (int r = 0; r < rows; r++) {
          double m = 0, v = 0;
          for (int c = 0; c < C; c++) m += x[size_t(r) * ld + c];
          m /= C;
          for (int c = 0; c < C; c++) v += (x[size_t(r) * ld + c] - m) * (x[size_t(r) * ld + c] - m);
          v /= C;
          for (int c = 0; c < C; c++) {
            double o = (x[size_t(r) * ld + c] - m) / std::sqrt(v + 1e-6) * w[size_t(c)] + b[size_t(c)];
            if (mod) o = o * (1.0 + sc[size_t(c)]) + sh[size_t(c)];
            ref[size_t(r) * C + c] = o;
          }
        }
        CHECK(nmse(y.data(), ref.data(), y.size()) < 1e-10);
      }
    }
    for (int n : {1, 7, 1001, 40000}) {
      CAPTURE(n);
      auto x = randn(size_t(n), 36, 4.0f);
      std::vector<float> y = x;
      k::gelu(y.data(), int64_t(y.size()));
      std::vector<float> s(x.size());
      k::silu(x.data(), s.data(), int64_t(x.size()));
      std::vector<double> gr(x.size()), sr(x.size());
      for (size_t i = 0; i < x.size(); i++) {
        gr[i] = gelu_ref(x[i]);
        sr[i] = x[i] / (1.0 + std::exp(-double(x[i])));
        CHECK(y[i] == doctest::Approx(gr[i]).epsilon(1e-5).scale(0.1));
      }
      CHECK(nmse(y.data(), gr.data(), y.size()) < 1e-12);
      CHECK(nmse(s.data(), sr.data(), s.size()) < 1e-12);
    }
    CHECK(k::max_threads() >= 1);
  });
}

TEST_CASE("rope2d: rotate-half pairs, y then x, negative positions, fp16 rounding") {
  for_each_isa([&] {
  for (int hd : {8, 16, 48, 64, 128}) {
    CAPTURE(hd);
    const int heads = 3, rows = 6, ld = heads * hd + 5;
    const auto x0 = randn(size_t(rows) * ld, 41);
    // Few distinct positions (the cos/sin table), then a range too wide for it.
    for (const std::vector<int32_t>& pos : {std::vector<int32_t>{-1, -1, 0, 0, 0, 3, 2, 1, 3, 1, 2, 0},
                                            std::vector<int32_t>{-1, -1, 0, 0, 0, 3, 2, 1, 27, 11, 5, 0},
                                            std::vector<int32_t>{-70, 4, 0, 0, 71, 3, 2, 1, 27, 11, 5, 0}})
    for (int fp16 = 0; fp16 < 2; fp16++) {
      std::vector<float> x = x0, xg = x0;
      k::rope2d(x.data(), rows, ld, heads, hd, pos.data(), 100.0f, 1.0f, fp16 != 0);
      // Every variant does the reference's float arithmetic: bit-identical results.
      k::rope2d_generic(xg.data(), rows, ld, heads, hd, pos.data(), 100.0f, 1.0f, fp16 != 0);
      CHECK(std::memcmp(x.data(), xg.data(), x.size() * sizeof(float)) == 0);
      const int Q = hd / 4;
      for (int r = 0; r < rows; r++) {
        for (int i = heads * hd; i < ld; i++) CHECK(x[size_t(r) * ld + i] == x0[size_t(r) * ld + i]);
        for (int h = 0; h < heads; h++)
          for (int half = 0; half < 2; half++)
            for (int j = 0; j < Q; j++) {
              const size_t ia = size_t(r) * ld + h * hd + half * 2 * Q + j, ib = ia + Q;
              double a = x0[ia], b = x0[ib];
              if (fp16) { a = k::fp16_round(float(a)); b = k::fp16_round(float(b)); }
              const double ang = pos[size_t(2 * r + half)] * std::pow(100.0, -double(j) / Q);
              const double ra = a * std::cos(ang) - b * std::sin(ang), rb = b * std::cos(ang) + a * std::sin(ang);
              const double tol = fp16 ? 2e-3 * (std::fabs(ra) + std::fabs(rb)) + 1e-6 : 1e-5 * (1 + std::fabs(a) + std::fabs(b));
              CHECK(std::fabs(x[ia] - ra) <= tol);
              CHECK(std::fabs(x[ib] - rb) <= tol);
              if (fp16) {
                CHECK(k::fp16_round(x[ia]) == x[ia]);  // results are half values
              }
            }
      }
    }
  }
  });
}

namespace {

// A row band of a [C, h, w] map, rows [r0, r1), in a buffer whose channels are `gap` rows of
// NaN apart, with NaN rows before the first and after the last: a kernel reading any row the
// band does not hold produces NaN.
struct GuardedBand {
  std::vector<float> buf;
  int64_t plane = 0;
  const float* data = nullptr;
  GuardedBand(const std::vector<float>& map, int C, int w, int h, int r0, int r1, int gap = 2) {
    const int rows = r1 - r0;
    plane = int64_t(rows + gap) * w;
    buf.assign(size_t(C * plane + 2 * gap * w), NAN);
    float* base = buf.data() + gap * w;
    for (int c = 0; c < C; c++)
      for (int y = r0; y < r1; y++)
        std::memcpy(base + c * plane + int64_t(y - r0) * w, map.data() + (size_t(c) * h + y) * w,
                    sizeof(float) * size_t(w));
    data = base;
  }
};

bool same_bits(const std::vector<float>& a, const std::vector<float>& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), sizeof(float) * a.size()) == 0;
}

// conv2d's reference in double over a whole [cin, h, w] map (padding k/2): w(co, ci, ky, kx)
// gives the weight, so that either layout can be read; bias and residual may be null.
template <class Weight>
std::vector<double> conv2d_reference(const std::vector<float>& in, int cin, int h, int w, int cout,
                                     int kk, int stride, const Weight& wt, const float* bias,
                                     bool relu_in, bool relu_out, const float* res) {
  const int pad = kk / 2, ho = (h + 2 * pad - kk) / stride + 1, wo = (w + 2 * pad - kk) / stride + 1;
  std::vector<double> ref(size_t(cout) * ho * wo);
  for (int co = 0; co < cout; co++)
    for (int y = 0; y < ho; y++)
      for (int x = 0; x < wo; x++) {
        double acc = bias ? bias[co] : 0.0;
        for (int ci = 0; ci < cin; ci++)
          for (int ky = 0; ky < kk; ky++)
            for (int kx = 0; kx < kk; kx++) {
              const int iy = y * stride - pad + ky, ix = x * stride - pad + kx;
              if (iy < 0 || ix < 0 || iy >= h || ix >= w) continue;
              double v = in[(size_t(ci) * h + iy) * w + ix];
              if (relu_in) v = std::max(v, 0.0);
              acc += v * wt(co, ci, ky, kx);
            }
        if (relu_out) acc = std::max(acc, 0.0);
        if (res) acc += res[(size_t(co) * ho + y) * wo + x];
        ref[(size_t(co) * ho + y) * wo + x] = acc;
      }
  return ref;
}

}  // namespace

TEST_CASE("conv2d: kernel 1/3, stride 1/2, padding, fused ReLU and residual, every variant") {
  struct S { int cin, cout, h, w, kk, stride; };
  const S shapes[] = {{1, 1, 1, 1, 1, 1},  {3, 5, 4, 7, 3, 1},   {4, 2, 5, 5, 3, 2},  {2, 3, 6, 3, 1, 1},
                      {3, 4, 3, 4, 3, 2},  {8, 13, 9, 70, 3, 1}, {5, 7, 4, 64, 3, 1}, {16, 19, 6, 33, 1, 1},
                      {130, 9, 3, 5, 3, 1}, {6, 8, 11, 13, 3, 2},
                      // wide rows: full panels read straight from the input (indirect path)
                      {4, 9, 4, 130, 3, 1}, {8, 5, 3, 200, 1, 1},
                      // 1x1 to fewer channels than a row tile, 500 pixels: vector chunks and tails
                      {40, 4, 5, 100, 1, 1}};
  for_each_isa([&] {
    for (S s : shapes) {
      CAPTURE(s.cin); CAPTURE(s.cout); CAPTURE(s.h); CAPTURE(s.w); CAPTURE(s.kk); CAPTURE(s.stride);
      const int pad = s.kk / 2;
      const int ho = (s.h + 2 * pad - s.kk) / s.stride + 1, wo = (s.w + 2 * pad - s.kk) / s.stride + 1;
      const auto in = randn(size_t(s.cin) * s.h * s.w, 51);
      const auto w = randn(size_t(s.cout) * s.cin * s.kk * s.kk, 52);
      const auto b = randn(size_t(s.cout), 53);
      const auto res = randn(size_t(s.cout) * ho * wo, 54);
      for (int variant = 0; variant < 3; variant++) {
        std::vector<float> out(size_t(s.cout) * ho * wo);
        k::Conv2dArgs a;
        a.in = in.data(); a.c_in = s.cin; a.h_in = s.h; a.w_in = s.w;
        a.weight = k::Matrix{k::WeightType::f32, w.data(), s.cout, int64_t(s.cin) * s.kk * s.kk};
        a.bias = variant == 2 ? nullptr : b.data();
        a.k = s.kk; a.stride = s.stride; a.pad = pad;
        a.out = out.data(); a.c_out = s.cout; a.h_out = ho; a.w_out = wo;
        a.relu_input = variant == 1;
        a.relu_output = variant != 0;
        a.residual = variant == 1 ? res.data() : nullptr;
        k::conv2d(a);
        const auto ref = conv2d_reference(
            in, s.cin, s.h, s.w, s.cout, s.kk, s.stride,
            [&](int co, int ci, int ky, int kx) { return double(w[((size_t(co) * s.cin + ci) * s.kk + ky) * s.kk + kx]); },
            a.bias, a.relu_input, a.relu_output, a.residual);
        CHECK(nmse(out.data(), ref.data(), out.size()) < 1e-10);
      }
    }
  });
}

TEST_CASE("conv2d: a 1x1 to fewer channels than a row tile gives the GEMM path's bits, every variant") {
  // 4 output channels take the direct path; the same 4 weight rows among 8 channels take the
  // GEMM: the same fused multiply-adds in the same order, so the same values bit for bit.
  const int cin = 37, h = 5, w = 29, hw = h * w;
  const auto in = randn(size_t(cin) * hw, 81);
  const auto wt = randn(size_t(8) * cin, 82);
  const auto b = randn(8, 83);
  const auto res = randn(size_t(8) * hw, 84);
  for_each_isa([&] {
    for (int variant = 0; variant < 2; variant++) {
      CAPTURE(variant);
      std::vector<float> few(size_t(4) * hw), all(size_t(8) * hw);
      k::Conv2dArgs a;
      a.in = in.data(); a.c_in = cin; a.h_in = h; a.w_in = w;
      a.bias = b.data();
      a.h_out = h; a.w_out = w;
      a.relu_input = a.relu_output = variant == 1;
      a.residual = variant == 1 ? res.data() : nullptr;
      k::Conv2dArgs a8 = a;
      a.weight = k::Matrix{k::WeightType::f32, wt.data(), 4, cin};
      a.c_out = 4; a.out = few.data();
      a8.weight = k::Matrix{k::WeightType::f32, wt.data(), 8, cin};
      a8.c_out = 8; a8.out = all.data();
      k::conv2d(a);
      k::conv2d(a8);
      CHECK(same_bits(few, std::vector<float>(all.begin(), all.begin() + 4 * hw)));
    }
  });
}

TEST_CASE("conv2d: Q8_0 weights with more taps than the int8 path reads per row take the reference") {
  // 9x9 = 81 taps > kQ8MaxSegs runs per row: no scratch asked, the float path gives the result.
  const int cin = 32, cout = 3, h = 5, w = 6, kk = 9, pad = 4;
  const int64_t K = int64_t(kk) * kk * cin;
  std::mt19937 rng(3);
  std::vector<k::BlockQ8_0> wq(size_t(cout) * K / 32);
  std::vector<double> wd(size_t(cout) * K);
  exact_q8_weights(rng, &wq, &wd);
  const auto in = randn(size_t(cin) * h * w, 57);
  k::Conv2dArgs a;
  a.in = in.data(); a.c_in = cin; a.h_in = h; a.w_in = w;
  a.weight = k::Matrix{k::WeightType::q8_0, wq.data(), cout, K};
  a.k = kk; a.stride = 1; a.pad = pad;
  a.c_out = cout; a.h_out = h; a.w_out = w;
  CHECK(k::conv2d_scratch_bytes(a) == 0);
  const auto ref = conv2d_reference(
      in, cin, h, w, cout, kk, 1,
      [&](int co, int ci, int ky, int kx) { return wd[size_t(co) * K + (ky * kk + kx) * cin + ci]; },
      nullptr, false, false, nullptr);
  std::vector<float> out(ref.size());
  a.out = out.data();
  k::conv2d(a);
  CHECK(nmse(out.data(), ref.data(), ref.size()) < 1e-12);
}

TEST_CASE("conv2d: Q8_0 tap-major weights, int8 path with scratch, bands, every variant") {
  struct S { int cin, cout, h, w, kk, stride; };
  // Cin in whole blocks; 630 output pixels (many panels per thread); stride 2; 1x1.
  const S shapes[] = {{32, 5, 4, 7, 3, 1}, {64, 33, 5, 9, 3, 2}, {32, 3, 6, 3, 1, 1},
                      {96, 17, 3, 40, 3, 1}, {32, 7, 9, 70, 3, 1}};
  for_each_isa([&] {
    for (S s : shapes) {
      CAPTURE(s.cin); CAPTURE(s.cout); CAPTURE(s.h); CAPTURE(s.w); CAPTURE(s.kk); CAPTURE(s.stride);
      const int pad = s.kk / 2, KK = s.kk * s.kk;
      const int ho = (s.h + 2 * pad - s.kk) / s.stride + 1, wo = (s.w + 2 * pad - s.kk) / s.stride + 1;
      const int64_t K = int64_t(KK) * s.cin;
      // Inputs: integers |x| <= 127 with +127 in every 32-channel block of every pixel (each
      // pixel's blocks quantize with scale 1, exactly, also after a ReLU); weights: integers
      // times a power of two per block (exact fp16 scales). The int8 path is then exact.
      std::mt19937 rng(11u + s.cin + s.w);
      std::uniform_int_distribution<int> U(-127, 127);
      std::vector<float> in(size_t(s.cin) * s.h * s.w);
      for (int ci = 0; ci < s.cin; ci++)
        for (int p = 0; p < s.h * s.w; p++) in[size_t(ci) * s.h * s.w + p] = ci % 32 == 5 ? 127.0f : float(U(rng));
      std::vector<k::BlockQ8_0> wq(size_t(s.cout) * K / 32);
      std::vector<double> wd(size_t(s.cout) * K);  // tap-major, dequantized
      exact_q8_weights(rng, &wq, &wd);
      const auto bias = randn(size_t(s.cout), 55);
      const auto res = randn(size_t(s.cout) * ho * wo, 56);
      for (int variant = 0; variant < 2; variant++) {
        k::Conv2dArgs a;
        a.in = in.data(); a.c_in = s.cin; a.h_in = s.h; a.w_in = s.w;
        a.weight = k::Matrix{k::WeightType::q8_0, wq.data(), s.cout, K};
        a.bias = bias.data();
        a.k = s.kk; a.stride = s.stride; a.pad = pad;
        a.c_out = s.cout; a.h_out = ho; a.w_out = wo;
        a.relu_input = variant == 1;
        a.relu_output = variant == 1;
        a.residual = variant == 1 ? res.data() : nullptr;
        const auto ref = conv2d_reference(
            in, s.cin, s.h, s.w, s.cout, s.kk, s.stride,
            [&](int co, int ci, int ky, int kx) { return wd[size_t(co) * K + (ky * s.kk + kx) * s.cin + ci]; },
            a.bias, a.relu_input, a.relu_output, a.residual);
        // Without scratch: the scalar path (float inputs, dequantized weights).
        std::vector<float> plain(ref.size());
        a.out = plain.data();
        k::conv2d(a);
        CHECK(nmse(plain.data(), ref.data(), ref.size()) < 1e-12);
        // With scratch: the int8 path.
        const size_t bytes = k::conv2d_scratch_bytes(a);
        REQUIRE(bytes > 0);
        std::vector<uint64_t> scratch(bytes / 8 + 16);
        a.scratch = reinterpret_cast<void*>((reinterpret_cast<uintptr_t>(scratch.data()) + 63) / 64 * 64);
        std::vector<float> out(ref.size());
        a.out = out.data();
        k::conv2d(a);
        CHECK(nmse(out.data(), ref.data(), ref.size()) < 1e-12);
        // By row bands of two output rows, each from only the input rows it reads (NaN
        // around them): the whole map's values, bit for bit.
        std::vector<float> banded(ref.size(), -1.0f);
        for (int y0 = 0; y0 < ho; y0 += 2) {
          const int y1 = std::min(ho, y0 + 2);
          const int lo = std::max(0, y0 * s.stride - pad), hi = std::min(s.h, (y1 - 1) * s.stride - pad + s.kk);
          const GuardedBand g(in, s.cin, s.w, s.h, lo, hi);
          k::Conv2dArgs b = a;
          b.in = g.data; b.h_in = hi - lo; b.in_row0 = lo; b.in_plane = g.plane;
          b.out = banded.data() + size_t(y0) * wo; b.h_out = y1 - y0; b.out_row0 = y0;
          b.out_plane = int64_t(ho) * wo;
          std::vector<float> band_res;  // the residual is dense over the band's rows
          if (a.residual) {
            for (int co = 0; co < s.cout; co++)
              band_res.insert(band_res.end(), a.residual + (size_t(co) * ho + y0) * wo,
                              a.residual + (size_t(co) * ho + y1) * wo);
            b.residual = band_res.data();
          }
          std::vector<uint64_t> sb(k::conv2d_scratch_bytes(b) / 8 + 16);
          b.scratch = reinterpret_cast<void*>((reinterpret_cast<uintptr_t>(sb.data()) + 63) / 64 * 64);
          k::conv2d(b);
        }
        CHECK(same_bits(banded, out));
      }
    }
  });
}

TEST_CASE("transpose: edge shapes and strides, exact, every variant") {
  for_each_isa([&] {
    for (auto rc : {std::pair<int, int>{1, 1}, {3, 5}, {8, 8}, {9, 17}, {16, 4}, {33, 130}, {128, 16}}) {
      CAPTURE(rc.first); CAPTURE(rc.second);
      const int rows = rc.first, cols = rc.second, lds = cols + 3, ldd = rows + 1;
      const auto src = randn(size_t(rows) * lds, 61);
      std::vector<float> dst(size_t(cols) * ldd + 1, -7.0f);
      k::transpose(src.data(), rows, cols, lds, dst.data() + 1, ldd);  // dst + 1: unaligned
      bool ok = dst[0] == -7.0f;
      for (int c = 0; c < cols; c++)
        for (int r = 0; r < ldd; r++)
          ok = ok && dst[1 + size_t(c) * ldd + r] == (r < rows ? src[size_t(r) * lds + c] : -7.0f);
      CHECK(ok);
    }
  });
}

TEST_CASE("conv_transpose (kernel == stride) and bilinear x2 with align_corners, every variant") {
  for_each_isa([&] {
    for (int kk : {2, 4}) {
      const int cin = 3, cout = 2, h = 3, w = 5;
      const auto in = randn(size_t(cin) * h * w, 61), wt = randn(size_t(cin) * cout * kk * kk, 62), b = randn(size_t(cout), 63);
      std::vector<float> out(size_t(cout) * h * kk * w * kk);
      k::conv_transpose_k_eq_s(in.data(), cin, h, w, wt.data(), b.data(), cout, kk, out.data());
      std::vector<double> ref(out.size());
      for (int co = 0; co < cout; co++)
        for (int y = 0; y < h; y++)
          for (int x = 0; x < w; x++)
            for (int i = 0; i < kk; i++)
              for (int j = 0; j < kk; j++) {
                double acc = b[size_t(co)];
                for (int ci = 0; ci < cin; ci++)
                  acc += double(in[(size_t(ci) * h + y) * w + x]) * wt[((size_t(ci) * cout + co) * kk + i) * kk + j];
                ref[(size_t(co) * h * kk + y * kk + i) * w * kk + x * kk + j] = acc;
              }
      CHECK(nmse(out.data(), ref.data(), out.size()) < 1e-10);
    }
    for (int h : {1, 2, 3}) {
      for (int w : {1, 4, 5, 17, 40, 129}) {  // 17..129: whole vectors of output columns and a tail
        CAPTURE(h); CAPTURE(w);
        const int C = 2;
        const auto in = randn(size_t(C) * h * w, 64);
        std::vector<float> out(size_t(C) * 4 * h * w);
        k::upsample2x_bilinear_ac(in.data(), C, h, w, out.data());
        for (int c = 0; c < C; c++)
          for (int oy = 0; oy < 2 * h; oy++)
            for (int ox = 0; ox < 2 * w; ox++) {
              const double sy = h > 1 ? oy * double(h - 1) / (2 * h - 1) : 0, sx = w > 1 ? ox * double(w - 1) / (2 * w - 1) : 0;
              const int y0 = int(sy), x0 = int(sx), y1 = std::min(y0 + 1, h - 1), x1 = std::min(x0 + 1, w - 1);
              const double ly = sy - y0, lx = sx - x0;
              auto I = [&](int y, int x) { return double(in[(size_t(c) * h + y) * w + x]); };
              const double ref = (1 - ly) * ((1 - lx) * I(y0, x0) + lx * I(y0, x1)) + ly * ((1 - lx) * I(y1, x0) + lx * I(y1, x1));
              CHECK(out[(size_t(c) * 2 * h + oy) * 2 * w + ox] == doctest::Approx(ref).epsilon(1e-5).scale(1.0));
            }
        // Corners are copied exactly (align_corners=True).
        CHECK(out[0] == in[0]);
        CHECK(out[size_t(2 * h * 2 * w - 1)] == in[size_t(h * w - 1)]);
      }
    }
  });
}

TEST_CASE("conv2d and bilinear x2 by row bands: the whole map's values bit for bit, every variant") {
  struct S { int cin, cout, h, w, kk, stride; };
  const S shapes[] = {{5, 7, 11, 13, 3, 1}, {4, 6, 9, 70, 3, 1}, {6, 5, 12, 9, 3, 2}, {9, 3, 7, 33, 1, 1}};
  for_each_isa([&] {
    for (S s : shapes) {
      CAPTURE(s.cin); CAPTURE(s.cout); CAPTURE(s.h); CAPTURE(s.w); CAPTURE(s.kk); CAPTURE(s.stride);
      const int pad = s.kk / 2;
      const int ho = (s.h + 2 * pad - s.kk) / s.stride + 1, wo = (s.w + 2 * pad - s.kk) / s.stride + 1;
      const auto in = randn(size_t(s.cin) * s.h * s.w, 71);
      const auto w = randn(size_t(s.cout) * s.cin * s.kk * s.kk, 72);
      const auto b = randn(size_t(s.cout), 73);
      k::Conv2dArgs a;
      a.c_in = s.cin; a.w_in = s.w;
      a.weight = k::Matrix{k::WeightType::f32, w.data(), s.cout, int64_t(s.cin) * s.kk * s.kk};
      a.bias = b.data();
      a.k = s.kk; a.stride = s.stride; a.pad = pad;
      a.c_out = s.cout; a.w_out = wo;
      a.relu_input = true;
      a.relu_output = true;
      std::vector<float> whole(size_t(s.cout) * ho * wo);
      k::Conv2dArgs full = a;
      full.in = in.data(); full.h_in = s.h;
      full.out = whole.data(); full.h_out = ho;
      k::conv2d(full);
      for (int band : {1, 2, 3, 5}) {
        for (int extra_above = 0; extra_above < 2; extra_above++) {
          CAPTURE(band); CAPTURE(extra_above);
          std::vector<float> banded(whole.size(), -1.0f);
          for (int o0 = 0; o0 < ho; o0 += band) {
            const int o1 = std::min(ho, o0 + band);
            // The input rows these output rows read, clipped to the map (and one more above).
            const int i0 = std::max(0, o0 * s.stride - pad - extra_above);
            const int i1 = std::min(s.h, (o1 - 1) * s.stride - pad + s.kk);
            GuardedBand g(in, s.cin, s.w, s.h, i0, i1);
            k::Conv2dArgs c = a;
            c.in = g.data; c.h_in = i1 - i0; c.in_row0 = i0; c.in_plane = g.plane;
            c.out = banded.data() + int64_t(o0) * wo; c.h_out = o1 - o0; c.out_row0 = o0;
            c.out_plane = int64_t(ho) * wo;
            k::conv2d(c);
          }
          CHECK(same_bits(banded, whole));
        }
      }
    }
    for (int h : {1, 2, 3, 7, 12}) {
      for (int w : {1, 5, 9}) {
        CAPTURE(h); CAPTURE(w);
        const int C = 3, Ho = 2 * h, Wo = 2 * w;
        const auto in = randn(size_t(C) * h * w, 74);
        std::vector<float> whole(size_t(C) * Ho * Wo);
        k::upsample2x_bilinear_ac(in.data(), C, h, w, whole.data());
        for (int band : {1, 2, 3, 4, 7}) {
          CAPTURE(band);
          std::vector<float> banded(whole.size(), -1.0f);
          for (int o0 = 0; o0 < Ho; o0 += band) {
            const int o1 = std::min(Ho, o0 + band);
            int lo = -1, hi = -1;
            k::upsample2x_ac_input_rows(h, o0, o1, &lo, &hi);
            REQUIRE(0 <= lo);
            REQUIRE(lo < hi);
            REQUIRE(hi <= h);
            CHECK(hi - lo <= (o1 - o0) / 2 + 2);  // a band needs about half its rows, plus one
            GuardedBand g(in, C, w, h, lo, hi);
            k::Upsample2xArgs u;
            u.in = g.data; u.C = C; u.h = h; u.w = w; u.in_row0 = lo; u.in_plane = g.plane;
            u.out = banded.data() + int64_t(o0) * Wo; u.out_row0 = o0; u.out_row1 = o1;
            u.out_plane = int64_t(Ho) * Wo;
            k::upsample2x_bilinear_ac(u);
          }
          CHECK(same_bits(banded, whole));
        }
      }
    }
  });
}
