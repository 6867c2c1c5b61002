// Input sizes the golden data does not cover: portrait frames, odd patch grids in both
// directions, a single patch row, long sequences. No reference exists for these, so the test
// checks what must hold for any input: the plan fits, outputs are finite and in their ranges,
// the state evolves, reset() restarts the sequence exactly, and the arena is bounded.
#include <doctest/doctest.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <random>
#include <string>
#include <vector>

#include "arena.h"
#include "huge_pages.h"
#include "kernels.h"
#include "model.h"
#include "mut3r/mut3r.h"
#include "test_util.h"
#include "weights.h"

namespace {

std::vector<float> synthetic_frame(int W, int H, int t) {
  std::vector<float> img(size_t(3) * W * H);
  for (int c = 0; c < 3; c++)
    for (int y = 0; y < H; y++)
      for (int x = 0; x < W; x++) {
        const float v = std::sin(0.17f * x + 0.11f * y * (c + 1) + 0.5f * t) * 0.8f;
        img[(size_t(c) * H + y) * W + x] = v;
      }
  return img;
}

struct Summary {
  std::vector<float> pts, pose;
};

Summary run_frames(const mut3r::Model& model, int W, int H, bool gated, int frames,
                   mut3r::Stream* stream_out = nullptr) {
  mut3r::StreamOptions opt;
  opt.width = W;
  opt.height = H;
  opt.gate.enabled = gated;
  mut3r::Stream local;
  mut3r::Stream& stream = stream_out ? *stream_out : local;
  std::string err;
  REQUIRE_MESSAGE(stream.create(model, opt, &err) == mut3r::Status::ok, err);
  Summary first;
  std::vector<float> prev_pose;
  for (int t = 0; t < frames; t++) {
    CAPTURE(t);
    const auto img = synthetic_frame(W, H, t);
    mut3r::FrameOutputs out;
    REQUIRE_MESSAGE(stream.step(img.data(), &out, &err) == mut3r::Status::ok, err);
    REQUIRE(out.width == W);
    REQUIRE(out.height == H);
    REQUIRE(out.grid_w == W / 16);
    REQUIRE(out.grid_h == H / 16);
    const size_t HW = size_t(W) * H;
    bool finite = true, conf_ok = true, rgb_ok = true;
    for (size_t i = 0; i < HW; i++) {
      for (int c = 0; c < 3; c++) {
        finite = finite && std::isfinite(out.pts3d_in_self_view[3 * i + c]) &&
                 std::isfinite(out.pts3d_in_other_view[3 * i + c]);
        rgb_ok = rgb_ok && out.rgb[3 * i + c] >= -1.0f && out.rgb[3 * i + c] <= 1.0f;
      }
      conf_ok = conf_ok && out.conf_self[i] >= 1.0f && out.conf[i] >= 1.0f;
    }
    CHECK(finite);
    CHECK(conf_ok);
    CHECK(rgb_ok);
    const float qn = std::sqrt(out.camera_pose[3] * out.camera_pose[3] + out.camera_pose[4] * out.camera_pose[4] +
                               out.camera_pose[5] * out.camera_pose[5] + out.camera_pose[6] * out.camera_pose[6]);
    CHECK(qn == doctest::Approx(1.0f).epsilon(1e-5));
    CHECK(out.camera_pose[3] >= 0.0f);
    CHECK(out.camera_c2w[15] == 1.0f);
    bool motion_ok = true;
    for (int i = 0; i < out.grid_w * out.grid_h; i++)
      motion_ok = motion_ok && out.motion[i] >= 0.0f && out.motion[i] < 1.0f && (gated || out.motion[i] == 0.0f);
    CHECK(motion_ok);
    std::vector<float> pose(out.camera_pose, out.camera_pose + 7);
    if (t > 0) CHECK(pose != prev_pose);  // the recurrent state moves the pose
    prev_pose = pose;
    if (t == 0) {
      first.pts.assign(out.pts3d_in_self_view, out.pts3d_in_self_view + 3 * HW);
      first.pose = pose;
    }
  }
  return first;
}

mut3r::Model& load(const char* name) {
  static mut3r::Model linear, dpt;
  mut3r::Model& m = std::string(name) == "tiny-linear" ? linear : dpt;
  if (!m.loaded()) {
    std::string err;
    REQUIRE_MESSAGE(m.load(test::out_dir() + "/" + name + ".gguf", &err) == mut3r::Status::ok, err);
  }
  return m;
}

}  // namespace

TEST_CASE("shapes: portrait, odd grids, one patch row, long sequences; reset restarts exactly") {
  struct Case { const char* model; int W, H; };
  for (Case c : {Case{"tiny-dpt", 48, 80}, Case{"tiny-dpt", 112, 48}, Case{"tiny-dpt", 80, 16},
                 Case{"tiny-dpt", 16, 16}, Case{"tiny-linear", 48, 96}, Case{"tiny-linear", 112, 80}}) {
    CAPTURE(c.model); CAPTURE(c.W); CAPTURE(c.H);
    for (int gated = 0; gated < 2; gated++) {
      CAPTURE(gated);
      mut3r::Stream stream;
      const Summary s1 = run_frames(load(c.model), c.W, c.H, gated != 0, 4, &stream);
      // reset(): frame 0 of a new sequence gives frame 0's outputs again, bit for bit.
      stream.reset();
      const auto img = synthetic_frame(c.W, c.H, 0);
      mut3r::FrameOutputs out;
      REQUIRE(stream.step(img.data(), &out) == mut3r::Status::ok);
      CHECK(std::vector<float>(out.camera_pose, out.camera_pose + 7) == s1.pose);
      CHECK(std::vector<float>(out.pts3d_in_self_view, out.pts3d_in_self_view + s1.pts.size()) == s1.pts);
    }
  }
}

TEST_CASE("shapes: invalid sizes and a too small caller arena are refused") {
  mut3r::Model& m = load("tiny-dpt");
  std::string err;
  for (auto wh : {std::pair<int, int>{0, 48}, {80, 0}, {81, 48}, {80, 40}, {-16, 48}, {16384, 16}}) {
    mut3r::StreamOptions opt;
    opt.width = wh.first;
    opt.height = wh.second;
    mut3r::Stream s;
    CHECK(s.create(m, opt, &err) == mut3r::Status::invalid_argument);
    CHECK(!err.empty());
  }
  mut3r::StreamOptions opt;
  opt.width = 80;
  opt.height = 48;
  size_t bytes = 0;
  REQUIRE(mut3r::Stream::plan_arena_bytes(m, opt, &bytes, &err) == mut3r::Status::ok);
  std::vector<unsigned char> buf(bytes + 64);
  opt.arena = reinterpret_cast<void*>((reinterpret_cast<uintptr_t>(buf.data()) + 63) / 64 * 64);
  opt.arena_size = bytes - 64;
  mut3r::Stream s;
  CHECK(s.create(m, opt, &err) == mut3r::Status::out_of_memory);
  CHECK(err.find("needed") != std::string::npos);
  opt.arena_size = bytes;
  CHECK(s.create(m, opt, &err) == mut3r::Status::ok);
  CHECK(s.arena_bytes() == bytes);
  mut3r::Stream not_created;
  mut3r::FrameOutputs out;
  CHECK(not_created.step(nullptr, &out, &err) == mut3r::Status::invalid_argument);
  CHECK(s.step(nullptr, &out, &err) == mut3r::Status::invalid_argument);
  mut3r::Model unloaded;
  CHECK(mut3r::Stream().create(unloaded, opt, &err) == mut3r::Status::invalid_argument);
}

TEST_CASE("shapes: the arena grows with the input, not with the sequence") {
  mut3r::Model& m = load("tiny-dpt");
  size_t small = 0, big = 0;
  mut3r::StreamOptions opt;
  opt.width = 80;
  opt.height = 48;
  REQUIRE(mut3r::Stream::plan_arena_bytes(m, opt, &small) == mut3r::Status::ok);
  opt.width = 160;
  opt.height = 96;
  REQUIRE(mut3r::Stream::plan_arena_bytes(m, opt, &big) == mut3r::Status::ok);
  CHECK(big > small);
  CHECK(big < 8 * small);  // 4x the pixels: roughly linear, never the N^2 attention matrix
}

TEST_CASE("shapes: the arena planned from the config alone bounds the loaded models'") {
  for (const char* name : {"tiny-dpt", "tiny-linear"}) {
    CAPTURE(name);
    mut3r::Model& m = load(name);
    // The Q8_0 conversion: its int8 paths take scratch, which the config-only plan counts.
    mut3r::Model q8;
    std::string err;
    REQUIRE_MESSAGE(q8.load(test::out_dir() + "/" + name + "-q8_0.gguf", &err) == mut3r::Status::ok, err);
    for (auto wh : {std::pair<int, int>{80, 48}, {48, 96}, {112, 16}}) {
      for (int gated = 0; gated < 2; gated++) {
        CAPTURE(wh.first); CAPTURE(wh.second); CAPTURE(gated);
        mut3r::StreamOptions opt;
        opt.width = wh.first;
        opt.height = wh.second;
        opt.gate.enabled = gated != 0;
        size_t with_weights = 0, with_q8 = 0, from_config = 0;
        REQUIRE_MESSAGE(mut3r::Stream::plan_arena_bytes(m, opt, &with_weights, &err) == mut3r::Status::ok, err);
        REQUIRE_MESSAGE(mut3r::Stream::plan_arena_bytes(q8, opt, &with_q8, &err) == mut3r::Status::ok, err);
        REQUIRE_MESSAGE(mut3r::Stream::plan_arena_bytes(m.config(), opt, &from_config, &err) == mut3r::Status::ok,
                        err);
        CHECK(with_weights > 0);
        CHECK(with_q8 >= with_weights);
        CHECK(from_config >= with_q8);
        if (std::string(name) == "tiny-dpt") CHECK(with_q8 > with_weights);  // the convolutions' scratch
        // A caller arena of the config-only size runs the Q8_0 model.
        std::vector<uint64_t> buf(from_config / 8 + 16);
        opt.arena = reinterpret_cast<void*>((reinterpret_cast<uintptr_t>(buf.data()) + 63) / 64 * 64);
        opt.arena_size = from_config;
        mut3r::Stream st;
        REQUIRE_MESSAGE(st.create(q8, opt, &err) == mut3r::Status::ok, err);
        std::vector<float> img(size_t(3) * wh.first * wh.second, 0.25f);
        mut3r::FrameOutputs out;
        REQUIRE_MESSAGE(st.step(img.data(), &out, &err) == mut3r::Status::ok, err);
      }
    }
  }
  // A config that is not a model, and sizes the model cannot take, are refused.
  mut3r::StreamOptions opt;
  opt.width = 80;
  opt.height = 48;
  size_t bytes = 0;
  std::string err;
  CHECK(mut3r::Stream::plan_arena_bytes(mut3r::ModelConfig(), opt, &bytes, &err) == mut3r::Status::invalid_argument);
  CHECK(err.find("config") != std::string::npos);
  opt.width = 81;
  CHECK(mut3r::Stream::plan_arena_bytes(load("tiny-dpt").config(), opt, &bytes, &err) ==
        mut3r::Status::invalid_argument);
}

namespace {

// The DPT head's end (refinenet1's upsampling and out_conv, head0, upsampling, head2, head4)
// over whole maps, one kernel call per step: what dpt_tail_forward computes by bands.
std::vector<float> dpt_tail_whole_maps(const mut3r::DptW& W, const std::vector<float>& t, int h,
                                       int w) {
  namespace k = mut3r::kernels;
  auto conv = [](const mut3r::ConvW& cw, const float* in, int hh, int ww, float* out, bool relu) {
    k::Conv2dArgs a;
    a.in = in; a.c_in = cw.c_in; a.h_in = hh; a.w_in = ww;
    a.weight = cw.w; a.bias = cw.b; a.k = cw.k; a.stride = 1; a.pad = cw.k / 2;
    a.out = out; a.c_out = cw.c_out; a.h_out = hh; a.w_out = ww;
    a.relu_output = relu;
    k::conv2d(a);
  };
  const int F = W.refine[0].out_conv.c_in, F2 = W.head0.c_out, L = W.head2.c_out;
  std::vector<float> up(size_t(F) * 4 * h * w), p1(up.size()), z(size_t(F2) * 4 * h * w),
      zu(size_t(F2) * 16 * h * w), z2(size_t(L) * 16 * h * w), out(size_t(W.head4.c_out) * 16 * h * w);
  k::upsample2x_bilinear_ac(t.data(), F, h, w, up.data());
  conv(W.refine[0].out_conv, up.data(), 2 * h, 2 * w, p1.data(), false);
  conv(W.head0, p1.data(), 2 * h, 2 * w, z.data(), false);
  k::upsample2x_bilinear_ac(z.data(), F2, 2 * h, 2 * w, zu.data());
  conv(W.head2, zu.data(), 4 * h, 4 * w, z2.data(), true);
  conv(W.head4, z2.data(), 4 * h, 4 * w, out.data(), false);
  return out;
}

std::vector<float> dpt_tail_by_bands(const mut3r::Model& m, const mut3r::DptW& W,
                                     const std::vector<float>& t, int h, int w, int band) {
  mut3r::Arena arena;
  mut3r::Ctx c{arena, m.config(), m.weights(), mut3r::GateParams()};
  std::vector<float> out(size_t(W.head4.c_out) * 16 * h * w, NAN);
  arena.begin_plan();  // the same pointers, not touched
  mut3r::dpt_tail_forward(c, W, t.data(), h, w, band, out.data());
  std::vector<float> buf(arena.peak() / sizeof(float) + 16);
  void* base = reinterpret_cast<void*>((reinterpret_cast<uintptr_t>(buf.data()) + 63) / 64 * 64);
  arena.begin_run(base, arena.peak());
  mut3r::dpt_tail_forward(c, W, t.data(), h, w, band, out.data());
  REQUIRE(!arena.overflowed());
  return out;
}

bool same_bits(const std::vector<float>& a, const std::vector<float>& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), sizeof(float) * a.size()) == 0;
}

}  // namespace

TEST_CASE("shapes: the DPT head's end by row bands equals the whole-map computation bit for bit") {
  mut3r::Model& m = load("tiny-dpt");
  const mut3r::ModelWeights& mw = m.weights();
  for (const mut3r::DptW* W : {&mw.dpt_self, &mw.dpt_cross, &mw.dpt_rgb}) {
    // h, w: refinenet1's grid, a quarter of the output (odd, even, one row).
    for (auto hw : {std::pair<int, int>{3, 5}, {7, 3}, {5, 9}, {1, 4}, {6, 2}}) {
      const int h = hw.first, w = hw.second;
      CAPTURE(h); CAPTURE(w);
      std::mt19937 rng(uint32_t(h * 31 + w));
      std::normal_distribution<float> nd(0.0f, 1.0f);
      std::vector<float> t(size_t(W->refine[0].out_conv.c_in) * h * w);
      for (float& v : t) v = nd(rng);
      const std::vector<float> whole = dpt_tail_whole_maps(*W, t, h, w);
      CHECK(same_bits(dpt_tail_by_bands(m, *W, t, h, w, 4 * h), whole));
      for (int band : {1, 2, 3, 5, 7, 16}) {
        CAPTURE(band);
        CHECK(same_bits(dpt_tail_by_bands(m, *W, t, h, w, band), whole));
      }
    }
  }
}

TEST_CASE("shapes: the released 512 DPT architecture at 512x384 plans at most 128 MiB of arena") {
  const mut3r::ModelConfig cfg = mut3r::released_model_config(mut3r::HeadType::dpt);
  for (int gated = 0; gated < 2; gated++) {
    CAPTURE(gated);
    mut3r::StreamOptions opt;
    opt.width = 512;
    opt.height = 384;
    opt.gate.enabled = gated != 0;
    size_t bytes = 0;
    std::string err;
    REQUIRE_MESSAGE(mut3r::Stream::plan_arena_bytes(cfg, opt, &bytes, &err) == mut3r::Status::ok, err);
    // The outputs alone: 11 floats per pixel; the whole-map DPT end took about 330 MiB.
    CHECK(bytes > size_t(512) * 384 * 11 * sizeof(float));
    CHECK(bytes <= size_t(128) << 20);
  }
}

TEST_CASE("arena memory: whole 2 MiB pages on a 2 MiB boundary, zeroed, writable, released") {
  constexpr size_t kPage = size_t(2) << 20;
  mut3r::HugePageBuffer b;
  CHECK_FALSE(b.allocate(0));
  CHECK(b.data() == nullptr);
  for (size_t bytes : {size_t(1), kPage, kPage + 1, 5 * kPage - 3}) {
    CAPTURE(bytes);
    REQUIRE(b.allocate(bytes));
    CHECK(reinterpret_cast<uintptr_t>(b.data()) % kPage == 0);
    CHECK(b.size() == (bytes + kPage - 1) / kPage * kPage);
    auto* p = static_cast<unsigned char*>(b.data());
    bool zero = true;
    for (size_t i = 0; i < b.size(); i += 4093) zero = zero && p[i] == 0;
    CHECK(zero);
    p[0] = 1;
    p[b.size() - 1] = 2;  // the last byte is ours
    CHECK(p[b.size() - 1] == 2);
  }
  b.release();
  CHECK(b.data() == nullptr);
  CHECK(b.size() == 0);
}
