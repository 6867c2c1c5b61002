// Every kernel against a plain double-precision re-statement of its definition, over edge
// shapes (M = 1, odd N, K not a multiple of any vector or block width, head dims 8..128).
#include <doctest/doctest.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <random>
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

}  // namespace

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

TEST_CASE("linear: f32 weights, all epilogues, edge shapes") {
  for (int M : {1, 3, 17}) {
    for (int K : {1, 7, 33, 64}) {
      for (int N : {1, 5, 31}) {
        CAPTURE(M); CAPTURE(K); CAPTURE(N);
        const auto x = randn(size_t(M) * (K + 2), 1u + M + K);
        const auto w = randn(size_t(N) * K, 2u + N);
        const auto b = randn(size_t(N), 3u);
        k::Matrix W{k::WeightType::f32, w.data(), N, K};
        for (int ep = 0; ep < 3; ep++) {
          std::vector<float> y(size_t(M) * (N + 1), 0.5f);
          std::vector<double> ref(y.size());
          for (int m = 0; m < M; m++)
            for (int n = 0; n <= N; n++) {
              double acc = 0;
              if (n < N) {
                for (int i = 0; i < K; i++) acc += double(x[size_t(m) * (K + 2) + i]) * w[size_t(n) * K + i];
                acc += b[size_t(n)];
                if (ep == 1) acc = gelu_ref(acc);
                if (ep == 2) acc += 0.5;
              } else {
                acc = 0.5;  // padding column untouched
              }
              ref[size_t(m) * (N + 1) + n] = acc;
            }
          k::linear(x.data(), M, K + 2, W, b.data(), y.data(), N + 1, k::Epilogue(ep));
          CHECK(nmse(y.data(), ref.data(), y.size()) < 1e-10);
          for (int m = 0; m < M; m++) CHECK(y[size_t(m) * (N + 1) + N] == 0.5f);
        }
      }
    }
  }
}

TEST_CASE("linear: f16 weights equal f32 weights holding the same (rounded) values") {
  const int M = 5, K = 70, N = 9;
  const auto x = randn(size_t(M) * K, 11);
  auto w = randn(size_t(N) * K, 12);
  std::vector<uint16_t> wh(w.size());
  for (size_t i = 0; i < w.size(); i++) {
    wh[i] = k::fp32_to_fp16_bits(w[i]);
    w[i] = k::fp16_bits_to_fp32(wh[i]);
  }
  std::vector<float> y32(size_t(M) * N), y16(size_t(M) * N);
  k::linear(x.data(), M, K, k::Matrix{k::WeightType::f32, w.data(), N, K}, nullptr, y32.data(), N);
  k::linear(x.data(), M, K, k::Matrix{k::WeightType::f16, wh.data(), N, K}, nullptr, y16.data(), N);
  for (size_t i = 0; i < y32.size(); i++) CHECK(y16[i] == doctest::Approx(y32[i]).epsilon(1e-5));
}

namespace {

struct AttnRef {
  std::vector<double> out, psum;
};

// Plain definition: logits, optional biases/gates, softmax, optional row scaling, weighted sum.
AttnRef attention_ref(const k::AttentionArgs& a) {
  AttnRef r;
  const int hd = a.head_dim;
  r.out.assign(size_t(a.n_q) * a.ldo, 0.0);
  r.psum.assign(size_t(a.n_k), 0.0);
  std::vector<double> s(size_t(a.n_k));
  for (int h = 0; h < a.n_heads; h++)
    for (int q = 0; q < a.n_q; q++) {
      double mx = -1e300;
      for (int kk = 0; kk < a.n_k; kk++) {
        double dot = 0;
        for (int d = 0; d < hd; d++) dot += double(a.q[q * a.ldq + h * hd + d]) * a.k[kk * a.ldk + h * hd + d];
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
        const double ps = p * (a.row_scale ? a.row_scale[q] : 1.0f);
        for (int d = 0; d < hd; d++) r.out[size_t(q) * a.ldo + h * hd + d] += ps * a.v[kk * a.ldv + h * hd + d];
      }
    }
  return r;
}

}  // namespace

TEST_CASE("attention: head dims, token counts and every gating option") {
  struct Shape { int nq, nk, heads, hd; };
  for (Shape sh : {Shape{1, 1, 1, 8}, Shape{16, 16, 4, 8}, Shape{7, 16, 2, 16}, Shape{17, 5, 3, 48},
                   Shape{33, 33, 2, 64}, Shape{4, 9, 1, 128}}) {
    for (int opt = 0; opt < 6; opt++) {
      CAPTURE(sh.nq); CAPTURE(sh.nk); CAPTURE(sh.hd); CAPTURE(opt);
      const int C = sh.heads * sh.hd;
      const auto q = randn(size_t(sh.nq) * C, 21), kk = randn(size_t(sh.nk) * C, 22), v = randn(size_t(sh.nk) * C, 23);
      std::vector<float> g(size_t(std::max(sh.nq, sh.nk))), bias(size_t(sh.nk)), rs(size_t(sh.nq));
      std::mt19937 rng(5);
      std::uniform_real_distribution<float> U(0.0f, 0.999f);
      for (auto& x : g) x = U(rng);
      for (auto& x : bias) x = std::log(std::max(1e-6f, 1.0f - U(rng)));
      for (auto& x : rs) x = 1.0f - U(rng);
      k::AttentionArgs a;
      a.n_q = sh.nq; a.n_k = sh.nk; a.n_heads = sh.heads; a.head_dim = sh.hd;
      a.q = q.data(); a.ldq = C; a.k = kk.data(); a.ldk = C; a.v = v.data(); a.ldv = C;
      std::vector<float> out(size_t(sh.nq) * C);
      a.out = out.data(); a.ldo = C;
      a.scale = 1.0f / std::sqrt(float(sh.hd));
      std::vector<float> psum(size_t(sh.nk), 0.0f);
      if (opt == 1) a.key_bias = bias.data();
      if (opt == 2 && sh.nq == sh.nk) { a.pair_g = g.data(); a.pair_beta = 1.0f; }
      if (opt == 3 && sh.nq == sh.nk) { a.pair_g = g.data(); a.pair_beta = 2.0f; }
      if (opt == 4) a.row_scale = rs.data();
      if (opt == 5) { a.key_bias = bias.data(); a.row_scale = rs.data(); }
      a.key_prob_sum = psum.data();
      std::vector<float> scratch(k::attention_scratch_floats(sh.nq, sh.nk, sh.heads, sh.hd, k::max_threads()));
      a.scratch = scratch.data();
      k::attention(a);
      const AttnRef r = attention_ref(a);
      CHECK(nmse(out.data(), r.out.data(), out.size()) < 1e-10);
      CHECK(nmse(psum.data(), r.psum.data(), psum.size()) < 1e-10);
      double total = 0;
      for (float p : psum) total += p;
      CHECK(total == doctest::Approx(double(sh.heads) * sh.nq).epsilon(1e-5));
    }
  }
}

TEST_CASE("layernorm, ModLN, GELU, SiLU") {
  for (int C : {1, 8, 33, 768}) {
    CAPTURE(C);
    const int rows = 5;
    auto x = randn(size_t(rows) * C, 31, 3.0f);
    for (int i = 0; i < C; i++) x[size_t(i)] += 10.0f;  // a large mean in row 0
    const auto w = randn(size_t(C), 32), b = randn(size_t(C), 33), sc = randn(size_t(C), 34), sh = randn(size_t(C), 35);
    for (int mod = 0; mod < 2; mod++) {
      std::vector<float> y(x.size());
      k::layernorm(x.data(), rows, C, C, w.data(), b.data(), 1e-6f, y.data(), C, mod ? sc.data() : nullptr,
                   mod ? sh.data() : nullptr);
      std::vector<double> ref(x.size());
      for (int r = 0; r < rows; r++) {
        double m = 0, v = 0;
        for (int c = 0; c < C; c++) m += x[size_t(r) * C + c];
        m /= C;
        for (int c = 0; c < C; c++) v += (x[size_t(r) * C + c] - m) * (x[size_t(r) * C + c] - m);
        v /= C;
        for (int c = 0; c < C; c++) {
          double o = (x[size_t(r) * C + c] - m) / std::sqrt(v + 1e-6) * w[size_t(c)] + b[size_t(c)];
          if (mod) o = o * (1.0 + sc[size_t(c)]) + sh[size_t(c)];
          ref[size_t(r) * C + c] = o;
        }
      }
      CHECK(nmse(y.data(), ref.data(), y.size()) < 1e-10);
    }
  }
  auto x = randn(1001, 36, 4.0f);
  std::vector<float> y = x;
  k::gelu(y.data(), int64_t(y.size()));
  std::vector<float> s(x.size());
  k::silu(x.data(), s.data(), int64_t(x.size()));
  for (size_t i = 0; i < x.size(); i++) {
    CHECK(y[i] == doctest::Approx(gelu_ref(x[i])).epsilon(1e-5).scale(0.1));
    CHECK(s[i] == doctest::Approx(x[i] / (1.0 + std::exp(-double(x[i])))).epsilon(1e-5).scale(0.1));
  }
  CHECK(k::max_threads() >= 1);
}

TEST_CASE("rope2d: rotate-half pairs, y then x, negative positions, fp16 rounding") {
  for (int hd : {8, 16, 48, 64}) {
    CAPTURE(hd);
    const int heads = 3, rows = 6, ld = heads * hd + 5;
    const auto x0 = randn(size_t(rows) * ld, 41);
    std::vector<int32_t> pos = {-1, -1, 0, 0, 0, 3, 2, 1, 27, 11, 5, 0};
    for (int fp16 = 0; fp16 < 2; fp16++) {
      std::vector<float> x = x0;
      k::rope2d(x.data(), rows, ld, heads, hd, pos.data(), 100.0f, 1.0f, fp16 != 0);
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
}

TEST_CASE("conv2d: kernel 1/3, stride 1/2, padding, fused ReLU and residual") {
  struct S { int cin, cout, h, w, kk, stride; };
  for (S s : {S{1, 1, 1, 1, 1, 1}, S{3, 5, 4, 7, 3, 1}, S{4, 2, 5, 5, 3, 2}, S{2, 3, 6, 3, 1, 1}, S{3, 4, 3, 4, 3, 2}}) {
    CAPTURE(s.cin); CAPTURE(s.h); CAPTURE(s.w); CAPTURE(s.kk); CAPTURE(s.stride);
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
      a.relu_output = variant == 2;
      a.residual = variant == 1 ? res.data() : nullptr;
      k::conv2d(a);
      std::vector<double> ref(out.size());
      for (int co = 0; co < s.cout; co++)
        for (int y = 0; y < ho; y++)
          for (int x = 0; x < wo; x++) {
            double acc = a.bias ? b[size_t(co)] : 0.0;
            for (int ci = 0; ci < s.cin; ci++)
              for (int ky = 0; ky < s.kk; ky++)
                for (int kx = 0; kx < s.kk; kx++) {
                  const int iy = y * s.stride - pad + ky, ix = x * s.stride - pad + kx;
                  if (iy < 0 || ix < 0 || iy >= s.h || ix >= s.w) continue;
                  double v = in[(size_t(ci) * s.h + iy) * s.w + ix];
                  if (a.relu_input) v = std::max(v, 0.0);
                  acc += v * w[((size_t(co) * s.cin + ci) * s.kk + ky) * s.kk + kx];
                }
            if (a.relu_output) acc = std::max(acc, 0.0);
            if (a.residual) acc += res[(size_t(co) * ho + y) * wo + x];
            ref[(size_t(co) * ho + y) * wo + x] = acc;
          }
      CHECK(nmse(out.data(), ref.data(), out.size()) < 1e-10);
    }
  }
}

TEST_CASE("conv_transpose (kernel == stride) and bilinear x2 with align_corners") {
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
    for (int w : {1, 4, 5}) {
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
}
