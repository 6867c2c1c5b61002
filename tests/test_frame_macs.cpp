// The benchmarks' model of a frame (bench/frame_macs.*): the analytic MAC counts bench_stream
// divides by, and the attention shapes bench_kernels times, against the architecture
// reference's figures for the released configurations (section 11.2 and the RoPE table: heads
// x head width of every attention).
#include <doctest/doctest.h>

#include <cmath>
#include <cstdint>
#include <string>
#include <vector>

#include "frame_macs.h"
#include "mut3r/model_config.h"

namespace {

const bench::AttentionCall* find(const std::vector<bench::AttentionCall>& v, const std::string& what) {
  for (const bench::AttentionCall& a : v)
    if (what == a.what) return &a;
  return nullptr;
}

double gmac(uint64_t m) { return double(m) * 1e-9; }

// The reference's figures are rounded: to 0.1 GMAC for totals, 0.01 for the parts.
bool rounds_to(double g, double ref, double unit) { return std::fabs(g - ref) <= unit / 2 + 1e-9; }

}  // namespace

TEST_CASE("frame MACs of the released models match the reference's table") {
  struct Row {
    mut3r::HeadType head;
    int H, W;
    double total, enc_att, image_att, state_att, write, read, final_transform;
  } rows[] = {
      {mut3r::HeadType::linear, 224, 224, 213.6, 1.89, 3.50, 13.66, 17.33, 2.48, 2.90},
      {mut3r::HeadType::dpt, 384, 512, 792.3, 28.99, 21.79, 21.76, 17.33, 2.48, 12.69},
      {mut3r::HeadType::dpt, 288, 512, 615.8, 16.31, 14.30, 19.04, 17.33, 2.48, 9.18},
  };
  for (const Row& r : rows) {
    CAPTURE(r.H);
    CAPTURE(r.W);
    const mut3r::ModelConfig c = mut3r::released_model_config(r.head);
    const bench::FrameMacs m = bench::frame_mac_breakdown(c, r.H, r.W, false);
    CHECK(rounds_to(gmac(m.total()), r.total, 0.1));
    CHECK(rounds_to(gmac(m.final_transform), r.final_transform, 0.01));
    // Attention per stage from the listed calls (the reference splits linear + attention).
    const auto att = bench::attention_calls(c, r.H, r.W);
    double enc = 0, image = 0, state = 0;
    for (const bench::AttentionCall& a : att) {
      const double g = gmac(uint64_t(a.calls) * a.macs());
      if (a.stage == bench::Stage::encoder) enc += g;
      if (a.stage == bench::Stage::image_stream) image += g;
      if (a.stage == bench::Stage::state_stream) state += g;
    }
    CHECK(rounds_to(enc, r.enc_att, 0.01));
    CHECK(rounds_to(image, r.image_att, 0.01));
    CHECK(rounds_to(state, r.state_att, 0.01));
    // Frame 0 has no read; the write stays.
    const bench::FrameMacs m0 = bench::frame_mac_breakdown(c, r.H, r.W, false, true);
    CHECK(rounds_to(gmac(m.retriever - m0.retriever), r.read, 0.01));
    CHECK(rounds_to(gmac(m0.retriever), r.write, 0.01));
    // The probe pass repeats decoder_embed and both streams.
    CHECK(bench::frame_macs(c, r.H, r.W, true) - m.total() ==
          m.decoder_embed + m.image_stream + m.state_stream);
  }
}

TEST_CASE("attention shapes of the released models: tokens, heads and head widths") {
  struct Want {
    const char* what;
    int n_q, n_k, heads, head_dim, calls;
  };
  const Want w224[] = {{"enc self", 196, 196, 16, 64, 24},
                       {"image self", 197, 197, 12, 64, 12},
                       {"image x state", 197, 768, 12, 64, 12},
                       {"state self", 768, 768, 16, 48, 12},
                       {"state x image", 768, 197, 16, 48, 12},
                       {"memory self", 256, 256, 12, 128, 2},
                       {"memory x pose token", 256, 1, 12, 128, 2},
                       {"pose token self", 1, 1, 12, 128, 2},
                       {"pose token x memory", 1, 256, 12, 128, 2},
                       {"final_transform self", 196, 196, 12, 64, 2}};
  const Want w512[] = {{"enc self", 768, 768, 16, 64, 24},
                       {"image self", 769, 769, 12, 64, 12},
                       {"image x state", 769, 768, 12, 64, 12},
                       {"state self", 768, 768, 16, 48, 12},
                       {"state x image", 768, 769, 16, 48, 12},
                       {"final_transform self", 768, 768, 12, 64, 2}};
  auto check = [](mut3r::HeadType head, int H, int W, const Want* want, size_t n, size_t total) {
    const auto att = bench::attention_calls(mut3r::released_model_config(head), H, W);
    CHECK(att.size() == total);
    for (size_t i = 0; i < n; i++) {
      CAPTURE(want[i].what);
      const bench::AttentionCall* a = find(att, want[i].what);
      REQUIRE(a != nullptr);
      CHECK(a->n_q == want[i].n_q);
      CHECK(a->n_k == want[i].n_k);
      CHECK(a->heads == want[i].heads);
      CHECK(a->head_dim == want[i].head_dim);
      CHECK(a->calls == want[i].calls);
    }
  };
  check(mut3r::HeadType::linear, 224, 224, w224, sizeof w224 / sizeof w224[0], 10);
  check(mut3r::HeadType::dpt, 384, 512, w512, sizeof w512 / sizeof w512[0], 10);
  // Frame 0: no read.
  CHECK(bench::attention_calls(mut3r::released_model_config(mut3r::HeadType::linear), 224, 224, true)
            .size() == 8);
}
