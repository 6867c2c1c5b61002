// StreamOptions::outputs: a stream computes only the maps asked for. Those come out
// bit-identical to a run with every output, frame after frame (so the recurrent state does not
// depend on the selection); the others are null; the arena shrinks with what is left out.
#include <doctest/doctest.h>

#include <string>
#include <vector>

#include "mut3r/mut3r.h"
#include "test_util.h"

namespace {

using mut3r::output_all;
using mut3r::output_motion;
using mut3r::output_rgb;
using mut3r::output_self;
using mut3r::output_world;

// Copies of one frame's outputs (empty: null in FrameOutputs).
struct Frame {
  std::vector<float> pts_self, conf_self, pts_world, conf_world, rgb, motion, pose, c2w;
};

std::vector<float> copy_of(const float* p, size_t n) {
  return p ? std::vector<float>(p, p + n) : std::vector<float>();
}

std::vector<Frame> run(const mut3r::Model& model, const std::vector<mut3r::NpyArray>& inputs,
                       mut3r::StreamOptions opt) {
  mut3r::Stream stream;
  std::string err;
  REQUIRE_MESSAGE(stream.create(model, opt, &err) == mut3r::Status::ok, err);
  std::vector<Frame> frames;
  for (const mut3r::NpyArray& img : inputs) {
    mut3r::FrameOutputs out;
    REQUIRE_MESSAGE(stream.step(img.data.data(), &out, &err) == mut3r::Status::ok, err);
    const size_t HW = size_t(out.width) * out.height, n = size_t(out.grid_w) * out.grid_h;
    Frame f;
    f.pts_self = copy_of(out.pts3d_in_self_view, 3 * HW);
    f.conf_self = copy_of(out.conf_self, HW);
    f.pts_world = copy_of(out.pts3d_in_other_view, 3 * HW);
    f.conf_world = copy_of(out.conf, HW);
    f.rgb = copy_of(out.rgb, 3 * HW);
    f.motion = copy_of(out.motion, n);
    f.pose = copy_of(out.camera_pose, 7);
    f.c2w = copy_of(out.camera_c2w, 16);
    frames.push_back(f);
  }
  return frames;
}

// `got` equals `all` where asked (bitwise), is empty (null) where not.
void check_selected(const std::vector<float>& got, const std::vector<float>& all, bool asked,
                    const char* what) {
  CAPTURE(what);
  if (asked) {
    REQUIRE(!all.empty());
    CHECK(got == all);
  } else {
    CHECK(got.empty());
  }
}

size_t plan(const mut3r::Model& model, mut3r::StreamOptions opt, unsigned outputs) {
  opt.outputs = outputs;
  size_t bytes = 0;
  std::string err;
  REQUIRE_MESSAGE(mut3r::Stream::plan_arena_bytes(model, opt, &bytes, &err) == mut3r::Status::ok, err);
  return bytes;
}

}  // namespace

TEST_CASE("outputs: the maps asked for are those of the all-outputs run, bit for bit; the rest are null") {
  for (const char* name : {"tiny-dpt", "tiny-linear"}) {
    CAPTURE(name);
    mut3r::Model model;
    std::string err;
    REQUIRE_MESSAGE(model.load(test::out_dir() + "/" + name + ".gguf", &err) == mut3r::Status::ok, err);
    std::vector<mut3r::NpyArray> inputs;
    for (int t = 0; t < 4; t++)
      inputs.push_back(test::load_npy(test::golden(name) + "/inputs/img_" + test::frame_tag(t) + ".npy"));
    for (int mode = 0; mode < 3; mode++) {  // ungated, two-pass, streaming
      CAPTURE(mode);
      mut3r::StreamOptions opt;
      opt.height = int(inputs[0].shape[2]);
      opt.width = int(inputs[0].shape[3]);
      opt.gate.enabled = mode > 0;
      opt.gate.mode = mode == 2 ? mut3r::GateMode::streaming : mut3r::GateMode::two_pass;
      const std::vector<Frame> all = run(model, inputs, opt);
      for (unsigned sel : {0u, unsigned(output_self), unsigned(output_world), unsigned(output_rgb),
                           unsigned(output_motion), output_self | output_rgb, output_world | output_motion,
                           output_self | output_world | output_rgb}) {
        CAPTURE(sel);
        mut3r::StreamOptions o = opt;
        o.outputs = sel;
        const std::vector<Frame> got = run(model, inputs, o);
        for (size_t t = 0; t < got.size(); t++) {
          CAPTURE(t);
          const Frame &g = got[t], &a = all[t];
          check_selected(g.pts_self, a.pts_self, sel & output_self, "pts3d_in_self_view");
          check_selected(g.conf_self, a.conf_self, sel & output_self, "conf_self");
          check_selected(g.pts_world, a.pts_world, sel & output_world, "pts3d_in_other_view");
          check_selected(g.conf_world, a.conf_world, sel & output_world, "conf");
          check_selected(g.rgb, a.rgb, sel & output_rgb, "rgb");
          check_selected(g.motion, a.motion, sel & output_motion, "motion");
          // The pose of every frame, so also the state that produced it, is unaffected.
          CHECK(g.pose == a.pose);
          CHECK(g.c2w == a.c2w);
        }
      }
      // Less asked, less arena.
      const size_t everything = plan(model, opt, output_all), self = plan(model, opt, output_self),
                   self_world = plan(model, opt, output_self | output_world), none = plan(model, opt, 0);
      CHECK(none < self);
      CHECK(self < self_world);
      CHECK(self_world < everything);
    }
  }
}

TEST_CASE("outputs: bits that name no output are refused") {
  mut3r::Model model;
  std::string err;
  REQUIRE_MESSAGE(model.load(test::out_dir() + "/tiny-dpt.gguf", &err) == mut3r::Status::ok, err);
  mut3r::StreamOptions opt;
  opt.width = 80;
  opt.height = 48;
  opt.outputs = output_all | (1u << 7);
  mut3r::Stream stream;
  CHECK(stream.create(model, opt, &err) == mut3r::Status::invalid_argument);
  CHECK(err.find("outputs") != std::string::npos);
  size_t bytes = 0;
  CHECK(mut3r::Stream::plan_arena_bytes(model, opt, &bytes) == mut3r::Status::invalid_argument);
  CHECK(mut3r::StreamOptions().outputs == output_all);
}

TEST_CASE("output_flag: the names of the maps") {
  CHECK(mut3r::output_flag("self") == mut3r::output_self);
  CHECK(mut3r::output_flag("world") == mut3r::output_world);
  CHECK(mut3r::output_flag("rgb") == mut3r::output_rgb);
  CHECK(mut3r::output_flag("motion") == mut3r::output_motion);
  CHECK(mut3r::output_flag("pose") == 0u);  // always computed: not a map
  CHECK(mut3r::output_flag("") == 0u);
  CHECK(mut3r::output_flag("Self") == 0u);
}
