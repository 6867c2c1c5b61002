// Kernel benchmark at CUT3R's shapes: GFLOP/s of linear() and attention(), and the ratio to
// a naive triple loop measured in the same run. Prints figures only; never a pass/fail.
//
//   bench_kernels [--quick]
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <random>
#include <vector>

#include "kernels.h"

namespace k = mut3r::kernels;
using clk = std::chrono::steady_clock;

namespace {

std::vector<float> randn(size_t n, unsigned seed) {
  std::mt19937 r(seed);
  std::normal_distribution<float> d;
  std::vector<float> v(n);
  for (auto& x : v) x = d(r);
  return v;
}

template <class F>
double best_seconds(F&& f, int reps) {
  double best = 1e30;
  for (int i = 0; i < reps; i++) {
    auto t0 = clk::now();
    f();
    best = std::min(best, std::chrono::duration<double>(clk::now() - t0).count());
  }
  return best;
}

}  // namespace

int main(int argc, char** argv) {
  const bool quick = argc > 1 && std::strcmp(argv[1], "--quick") == 0;
  const int reps = quick ? 1 : 3;
  std::printf("threads: %d\n", k::max_threads());
  std::printf("%-34s %10s %10s %10s\n", "linear (M x K -> N)", "ms", "GFLOP/s", "vs naive");
  struct S { int M, K, N; };
  for (S s : {S{196, 768, 3072}, S{197, 768, 2304}, S{768, 1024, 3072}, S{769, 768, 768}}) {
    const auto x = randn(size_t(s.M) * s.K, 1), w = randn(size_t(s.N) * s.K, 2), b = randn(size_t(s.N), 3);
    std::vector<float> y(size_t(s.M) * s.N);
    k::Matrix W{k::WeightType::f32, w.data(), s.N, s.K};
    const double t = best_seconds([&] { k::linear(x.data(), s.M, s.K, W, b.data(), y.data(), s.N); }, reps);
    // Naive baseline on a slice of the rows (scaled), single thread, same run.
    const int Mn = std::max(1, s.M / 16);
    const double tn = best_seconds([&] {
      for (int m = 0; m < Mn; m++)
        for (int n = 0; n < s.N; n++) {
          float acc = 0;
          for (int i = 0; i < s.K; i++) acc += x[size_t(m) * s.K + i] * w[size_t(n) * s.K + i];
          y[size_t(m) * s.N + n] = acc + b[size_t(n)];
        }
    }, 1) * double(s.M) / Mn;
    const double flop = 2.0 * s.M * s.K * s.N;
    char name[64];
    std::snprintf(name, sizeof name, "%d x %d -> %d", s.M, s.K, s.N);
    std::printf("%-34s %10.2f %10.2f %10.2f\n", name, t * 1e3, flop / t * 1e-9, tn / t);
  }
  std::printf("%-34s %10s %10s\n", "attention (N, heads x d)", "ms", "GFLOP/s");
  struct A { int n, heads, hd; };
  for (A a : {A{197, 12, 64}, A{769, 12, 64}, A{768, 16, 48}}) {
    const int C = a.heads * a.hd;
    const auto q = randn(size_t(a.n) * C, 4), kk = randn(size_t(a.n) * C, 5), v = randn(size_t(a.n) * C, 6);
    std::vector<float> o(size_t(a.n) * C);
    std::vector<float> scratch(k::attention_scratch_floats(a.n, a.n, a.heads, a.hd, k::max_threads()));
    k::AttentionArgs args;
    args.n_q = args.n_k = a.n; args.n_heads = a.heads; args.head_dim = a.hd;
    args.q = q.data(); args.k = kk.data(); args.v = v.data(); args.out = o.data();
    args.ldq = args.ldk = args.ldv = args.ldo = C;
    args.scale = 1.0f / std::sqrt(float(a.hd));
    args.scratch = scratch.data();
    const double t = best_seconds([&] { k::attention(args); }, reps);
    const double flop = 4.0 * a.n * a.n * a.hd * a.heads;
    char name[64];
    std::snprintf(name, sizeof name, "%d, %d x %d", a.n, a.heads, a.hd);
    std::printf("%-34s %10.2f %10.2f\n", name, t * 1e3, flop / t * 1e-9);
  }
  return 0;
}
