// MUT3R motion gating: the golden variants (every frame, every output, the score g and the
// attention received), and invariants that need no golden data.
#include <doctest/doctest.h>

#include <map>
#include <string>
#include <vector>

#include "mut3r/mut3r.h"
#include "test_json.h"
#include "test_util.h"

namespace {

struct Taps {
  std::map<std::string, std::vector<float>> t;
  static void fn(void* user, const char* name, int index, const float* data, size_t n) {
    std::string key = name;
    if (key == "dec_img_layer" || key == "dec_state_layer") key += "." + std::to_string(index);
    static_cast<Taps*>(user)->t[key].assign(data, data + n);
  }
};

struct Frame {
  std::vector<float> pts_self, conf_self, pts_other, conf, rgb, motion;
  float pose[7], c2w[16];
  bool gated;
  std::map<std::string, std::vector<float>> taps;
};

// The first `frames` golden frames of `model_name` (all of them: -1) through a stream.
std::vector<Frame> run(const mut3r::Model& model, mut3r::GateOptions gate, int frames = 6,
                       const std::string& model_name = "tiny-dpt") {
  const std::string dir = test::golden(model_name);
  if (frames < 0) frames = test::golden_frames(model_name);
  const auto img0 = test::load_npy(dir + "/inputs/img_000.npy");
  mut3r::StreamOptions opt;
  opt.height = int(img0.shape[2]);
  opt.width = int(img0.shape[3]);
  opt.gate = gate;
  Taps taps;
  opt.tap = &Taps::fn;
  opt.tap_user = &taps;
  mut3r::Stream stream;
  std::string err;
  REQUIRE_MESSAGE(stream.create(model, opt, &err) == mut3r::Status::ok, err);
  const size_t HW = size_t(opt.width) * opt.height;
  std::vector<Frame> out;
  for (int t = 0; t < frames; t++) {
    const auto img = test::load_npy(dir + "/inputs/img_" + test::frame_tag(t) + ".npy");
    mut3r::FrameOutputs o;
    taps.t.clear();
    REQUIRE_MESSAGE(stream.step(img.data.data(), &o, &err) == mut3r::Status::ok, err);
    Frame f;
    f.pts_self.assign(o.pts3d_in_self_view, o.pts3d_in_self_view + 3 * HW);
    f.conf_self.assign(o.conf_self, o.conf_self + HW);
    f.pts_other.assign(o.pts3d_in_other_view, o.pts3d_in_other_view + 3 * HW);
    f.conf.assign(o.conf, o.conf + HW);
    f.rgb.assign(o.rgb, o.rgb + 3 * HW);
    f.motion.assign(o.motion, o.motion + size_t(o.grid_w) * o.grid_h);
    std::copy(o.camera_pose, o.camera_pose + 7, f.pose);
    std::copy(o.camera_c2w, o.camera_c2w + 16, f.c2w);
    f.gated = o.gated;
    f.taps = taps.t;
    out.push_back(std::move(f));
  }
  return out;
}

bool same(const std::vector<float>& a, const std::vector<float>& b) { return a == b; }
bool same_frame(const Frame& a, const Frame& b) {
  return same(a.pts_self, b.pts_self) && same(a.conf_self, b.conf_self) && same(a.pts_other, b.pts_other) &&
         same(a.conf, b.conf) && same(a.rgb, b.rgb) && std::equal(a.pose, a.pose + 7, b.pose) &&
         same(a.taps.at("state_new"), b.taps.at("state_new")) && same(a.taps.at("mem_new"), b.taps.at("mem_new"));
}

// The f32 conversion of a golden model, loaded once.
const mut3r::Model& golden_model(const std::string& name) {
  static std::map<std::string, mut3r::Model> models;
  mut3r::Model& m = models[name];
  if (!m.loaded()) {
    std::string err;
    REQUIRE_MESSAGE(m.load(test::out_dir() + "/" + name + ".gguf", &err) == mut3r::Status::ok, err);
  }
  return m;
}
const mut3r::Model& tiny_dpt() { return golden_model("tiny-dpt"); }

// The options a golden variant ran with, from its variant.json. The engine's constants must
// be the ones it used (eps, std_eps); its aggregated layers are a range.
mut3r::GateOptions gate_from_variant(const test::Json& v, const mut3r::ModelConfig& cfg) {
  for (const char* key : {"beta", "tau", "layers", "agg_layers", "gates", "mode", "eps", "std_eps", "D"})
    REQUIRE_MESSAGE(v.has(key), "variant.json has no " << key);
  mut3r::GateOptions g;
  g.beta = float(v["beta"].num);
  g.tau = float(v["tau"].num);
  REQUIRE(v["layers"].arr.size() == 2);  // half-open [l0, l1)
  g.layer_begin = int(v["layers"][0].i());
  g.layer_end = int(v["layers"][1].i());
  const test::Json& agg = v["agg_layers"];
  REQUIRE(!agg.arr.empty());
  g.agg_begin = int(agg[0].i());
  g.agg_end = int(agg.arr.back().i()) + 1;
  for (size_t i = 0; i < agg.arr.size(); i++)
    REQUIRE_MESSAGE(agg[i].i() == g.agg_begin + int64_t(i), "agg_layers must be consecutive");
  g.gate_self = g.gate_state = g.gate_img = false;
  for (const test::Json& name : v["gates"].arr) {
    REQUIRE_MESSAGE((name.str == "self" || name.str == "state" || name.str == "img"), name.str);
    (name.str == "self" ? g.gate_self : name.str == "state" ? g.gate_state : g.gate_img) = true;
  }
  const std::string mode = v["mode"].str;
  REQUIRE_MESSAGE((mode == "two-pass" || mode == "streaming"), mode);
  g.mode = mode == "streaming" ? mut3r::GateMode::streaming : mut3r::GateMode::two_pass;
  CHECK(v["eps"].num == 1e-6);
  CHECK(v["std_eps"].num == 1e-6);
  CHECK(v["D"].i() == cfg.dec_depth);
  return g;
}

void check_same_gate(const mut3r::GateOptions& a, const mut3r::GateOptions& b, int dec_depth) {
  auto end = [](int e, int dflt) { return e < 0 ? dflt : e; };
  CHECK(a.enabled == b.enabled);
  CHECK(a.beta == b.beta);
  CHECK(a.tau == b.tau);
  CHECK(a.layer_begin == b.layer_begin);
  CHECK(end(a.layer_end, dec_depth / 2) == end(b.layer_end, dec_depth / 2));
  CHECK(a.agg_begin == b.agg_begin);
  CHECK(end(a.agg_end, dec_depth) == end(b.agg_end, dec_depth));
  CHECK(a.gate_self == b.gate_self);
  CHECK(a.gate_state == b.gate_state);
  CHECK(a.gate_img == b.gate_img);
  CHECK(a.mode == b.mode);
}

// Golden variant `variant` of `model_name` (mut3r/<variant>/) on every frame, run with the
// options of its variant.json; `expected`, if given, must be those options.
void check_variant(const std::string& model_name, const std::string& variant,
                   const mut3r::GateOptions* expected = nullptr) {
  CAPTURE(model_name);
  CAPTURE(variant);
  const std::string dir = test::golden(model_name) + "/mut3r/" + variant;
  const mut3r::Model& model = golden_model(model_name);
  const test::Json v = test::load_json(dir + "/variant.json");
  const mut3r::GateOptions gate = gate_from_variant(v, model.config());
  if (expected) check_same_gate(gate, *expected, model.config().dec_depth);
  const auto frames = run(model, gate, -1, model_name);
  CHECK(size_t(v["num_patches"].i()) == frames.at(0).motion.size());
  const bool streaming = gate.mode == mut3r::GateMode::streaming;
  for (int t = 0; t < int(frames.size()); t++) {
    CAPTURE(t);
    const Frame& f = frames[size_t(t)];
    auto ref = [&](const std::string& key) {
      return test::load_npy(dir + "/" + test::frame_tag(t) + "_" + key + ".npy").data;
    };
    test::check_rel("pts3d_in_self_view", f.pts_self.data(), ref("pts3d_in_self_view"), f.pts_self.size(), 2e-4);
    test::check_rel("conf_self", f.conf_self.data(), ref("conf_self"), f.conf_self.size(), 2e-4);
    test::check_rel("pts3d_in_other_view", f.pts_other.data(), ref("pts3d_in_other_view"), f.pts_other.size(), 2e-4);
    test::check_rel("conf", f.conf.data(), ref("conf"), f.conf.size(), 2e-4);
    test::check_rel("rgb", f.rgb.data(), ref("rgb"), f.rgb.size(), 2e-4);
    test::check_abs("camera_pose", f.pose, ref("camera_pose"), 7, 1e-4);
    test::check_abs("camera_c2w", f.c2w, ref("camera_c2w"), 16, 1e-4);
    test::check_rel("state_new", f.taps.at("state_new").data(), ref("state_new"), f.taps.at("state_new").size(), 2e-4);
    test::check_rel("mem_new", f.taps.at("mem_new").data(), ref("mem_new"), f.taps.at("mem_new").size(), 2e-4);
    // The score that gated this frame, as the motion map.
    test::check_abs("g (motion map)", f.motion.data(), ref("g"), f.motion.size(), 1e-4);
    CHECK(f.gated == (!streaming || t > 0));
    if (!streaming) {
      test::check_abs("attn_recv", f.taps.at("attn_recv").data(), ref("attn_recv"), f.motion.size(), 1e-4);
    } else {
      test::check_abs("g_next", f.taps.at("g_next").data(), ref("g_next"), f.motion.size(), 1e-4);
      // a of this frame's own pass (the one that produced g_next).
      test::check_abs("attn_recv", f.taps.at("attn_recv").data(), ref("attn_recv"), f.motion.size(), 1e-4);
    }
  }
}

mut3r::GateOptions ungated() {
  mut3r::GateOptions g;
  g.enabled = false;
  return g;
}

}  // namespace

TEST_CASE("MUT3R golden: default (two-pass, all gates, layers [0, D/2))") {
  const mut3r::GateOptions g;
  check_variant("tiny-dpt", "default", &g);
}

TEST_CASE("MUT3R golden: self gate only") {
  mut3r::GateOptions g;
  g.gate_state = g.gate_img = false;
  check_variant("tiny-dpt", "self-only", &g);
}

TEST_CASE("MUT3R golden: beta 2, layers 0:2") {
  mut3r::GateOptions g;
  g.beta = 2.0f;
  g.layer_begin = 0;
  g.layer_end = 2;
  check_variant("tiny-dpt", "beta2-layers0-2", &g);
}

TEST_CASE("MUT3R golden: streaming") {
  mut3r::GateOptions g;
  g.mode = mut3r::GateMode::streaming;
  check_variant("tiny-dpt", "streaming", &g);
}

TEST_CASE("MUT3R golden: every variant of every other golden model") {
  CHECK(test::subdirectories(test::golden("tiny-dpt") + "/mut3r") ==
        std::vector<std::string>{"beta2-layers0-2", "default", "self-only", "streaming"});
  int variants = 0;
  for (const std::string& m : test::golden_models()) {
    if (test::main_golden_model(m)) continue;
    for (const std::string& v : test::subdirectories(test::golden(m) + "/mut3r")) {
      check_variant(m, v);
      variants++;
    }
  }
  MESSAGE(variants << " variant(s) of golden models other than tiny-dpt");
  CHECK(variants >= 2);  // tiny-dpt-portrait's two are shipped: this case is never empty
}

TEST_CASE("MUT3R invariants: beta = 0 and g = 0 give plain CUT3R bit for bit") {
  const auto plain = run(tiny_dpt(), ungated(), 3);
  for (int mode = 0; mode < 2; mode++) {
    mut3r::GateOptions g;
    g.beta = 0.0f;
    g.mode = mode ? mut3r::GateMode::streaming : mut3r::GateMode::two_pass;
    const auto b0 = run(tiny_dpt(), g, 3);
    for (int t = 0; t < 3; t++) {
      CAPTURE(mode);
      CAPTURE(t);
      CHECK(same_frame(b0[size_t(t)], plain[size_t(t)]));
    }
  }
  std::vector<float> zeros(15, 0.0f);
  mut3r::GateOptions g0;
  g0.score_override = zeros.data();
  const auto z = run(tiny_dpt(), g0, 3);
  for (int t = 0; t < 3; t++) {
    CAPTURE(t);
    CHECK(z[size_t(t)].gated);
    CHECK(same_frame(z[size_t(t)], plain[size_t(t)]));
  }
}

TEST_CASE("MUT3R invariants: a non-constant g moves the outputs; each gate only what it should") {
  std::vector<float> score(15);
  for (size_t i = 0; i < score.size(); i++) score[i] = float(i % 4) * 0.3f;  // 0 .. 0.9
  const auto plain = run(tiny_dpt(), ungated(), 1);
  struct Case { bool self, state, img; };
  for (Case cs : {Case{true, true, true}, Case{true, false, false}, Case{false, true, false}, Case{false, false, true}}) {
    CAPTURE(cs.self); CAPTURE(cs.state); CAPTURE(cs.img);
    mut3r::GateOptions g;
    g.score_override = score.data();
    g.gate_self = cs.self;
    g.gate_state = cs.state;
    g.gate_img = cs.img;
    const auto f = run(tiny_dpt(), g, 1);
    // The frame's outputs move.
    CHECK_FALSE(same(f[0].pts_self, plain[0].pts_self));
    CHECK_FALSE(same(f[0].taps.at("state_new"), plain[0].taps.at("state_new")));
    // Layer 0: the image block's output moves with the self or img gate, the state block's
    // with the state gate; the other stays bit-identical.
    const bool img_moves = cs.self || cs.img;
    CHECK(same(f[0].taps.at("dec_img_layer.0"), plain[0].taps.at("dec_img_layer.0")) == !img_moves);
    CHECK(same(f[0].taps.at("dec_state_layer.0"), plain[0].taps.at("dec_state_layer.0")) == !cs.state);
    // Inputs of layer 0's attentions are never touched by the gates.
    CHECK(same(f[0].taps.at("attn_state0_cross_q"), plain[0].taps.at("attn_state0_cross_q")));
    CHECK(same(f[0].taps.at("attn_state0_cross_k"), plain[0].taps.at("attn_state0_cross_k")));
    CHECK(same(f[0].taps.at("attn_dec0_self_qkv"), plain[0].taps.at("attn_dec0_self_qkv")));
  }
  // Gating only layers [1, 2): layer 0 is untouched.
  mut3r::GateOptions g;
  g.score_override = score.data();
  g.layer_begin = 1;
  g.layer_end = 2;
  const auto f = run(tiny_dpt(), g, 1);
  CHECK(same(f[0].taps.at("dec_img_layer.0"), plain[0].taps.at("dec_img_layer.0")));
  CHECK(same(f[0].taps.at("dec_state_layer.0"), plain[0].taps.at("dec_state_layer.0")));
  CHECK_FALSE(same(f[0].taps.at("dec_img_layer.1"), plain[0].taps.at("dec_img_layer.1")));
}

TEST_CASE("MUT3R: the two-pass probe, which stops after the last aggregated layer, scores as a full ungated pass") {
  // Frame 0 of streaming mode runs the whole ungated decoder and scores it (g_next); frame 0
  // of two-pass mode scores the same ungated decoder from its shortened probe pass (g).
  for (int a0 = 0; a0 < 4; a0++)
    for (int a1 : {a0 + 1, 4}) {
      CAPTURE(a0); CAPTURE(a1);
      mut3r::GateOptions gate;
      gate.agg_begin = a0;
      gate.agg_end = a1;
      const auto two = run(tiny_dpt(), gate, 1);
      gate.mode = mut3r::GateMode::streaming;
      const auto stream = run(tiny_dpt(), gate, 1);
      REQUIRE(two[0].gated);
      CHECK(same(two[0].taps.at("g"), stream[0].taps.at("g_next")));
    }
}

TEST_CASE("MUT3R options are validated") {
  const auto img0 = test::load_npy(test::golden("tiny-dpt") + "/inputs/img_000.npy");
  mut3r::StreamOptions opt;
  opt.height = int(img0.shape[2]);
  opt.width = int(img0.shape[3]);
  std::string err;
  for (int bad = 0; bad < 4; bad++) {
    mut3r::StreamOptions o = opt;
    if (bad == 0) o.gate.beta = -1.0f;
    if (bad == 1) { o.gate.layer_begin = 3; o.gate.layer_end = 2; }
    if (bad == 2) o.gate.layer_end = 5;  // D = 4
    if (bad == 3) { o.gate.agg_begin = 2; o.gate.agg_end = 2; }
    mut3r::Stream s;
    CHECK(s.create(tiny_dpt(), o, &err) == mut3r::Status::invalid_argument);
    CHECK(!err.empty());
  }
}
