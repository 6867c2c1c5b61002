// The engine against the original CUT3R code's outputs on the golden tiny models: every frame,
// every output and the key intermediates.
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <map>
#include <string>
#include <vector>

#include "mut3r/mut3r.h"
#include "test_util.h"
#include "weights.h"

namespace {

// Tolerances (see tests/data/README.md): maps relative to their max, poses absolute.
constexpr double kMapRel = 2e-4;
constexpr double kPoseAbs = 1e-4;

struct Taps {
  std::map<std::string, std::vector<float>> t;  // "name" or "name.index"
  static void fn(void* user, const char* name, int index, const float* data, size_t n) {
    auto* self = static_cast<Taps*>(user);
    std::string key = name;
    if (std::string(name) == "dec_img_layer" || std::string(name) == "dec_state_layer")
      key += "." + std::to_string(index);
    self->t[key].assign(data, data + n);
  }
};

// Golden q/k are [1, heads, tokens, hd]; ours are [tokens, ld] with head h at h*hd.
std::vector<float> heads_to_tokens(const mut3r::NpyArray& g) {
  const int64_t H = g.shape[1], T = g.shape[2], hd = g.shape[3];
  std::vector<float> out(size_t(H * T * hd));
  for (int64_t h = 0; h < H; h++)
    for (int64_t t = 0; t < T; t++)
      for (int64_t d = 0; d < hd; d++) out[size_t(t * H * hd + h * hd + d)] = g.data[size_t((h * T + t) * hd + d)];
  return out;
}

std::vector<float> columns(const std::vector<float>& m, int64_t rows, int64_t ld, int64_t c0, int64_t n) {
  std::vector<float> out(size_t(rows * n));
  for (int64_t r = 0; r < rows; r++)
    for (int64_t c = 0; c < n; c++) out[size_t(r * n + c)] = m[size_t(r * ld + c0 + c)];
  return out;
}

void check_qk(const std::string& what, const std::vector<float>& ours, const mut3r::NpyArray& g,
              bool fp16_exactness) {
  const std::vector<float> ref = heads_to_tokens(g);
  REQUIRE(ours.size() == ref.size());
  if (fp16_exactness) {
    // The encoder rounds q, k to fp16 around RoPE: nearly every element must be identical
    // (without that rounding nearly every one differs, by up to half an fp16 step). A few
    // roundings flip (0-20 per tensor in the shipped models): at most 1%, or 4 in a small one.
    size_t close = 0;
    for (size_t i = 0; i < ref.size(); i++)
      if (std::fabs(ours[i] - ref[i]) <= 1e-5 * std::fabs(ref[i])) close++;
    CHECK_MESSAGE(ref.size() - close <= std::max<size_t>(ref.size() / 100, 4),
                  what << ": only " << close << " of " << ref.size() << " within 1e-5 relative");
    // The rest may differ by a flipped fp16 rounding (of this value or of its RoPE partner):
    // a few half-precision steps, far below 1e-3 of the tensor's range.
    test::check_rel(what, ours.data(), ref, ours.size(), 1e-3);
    return;
  }
  test::check_rel(what, ours.data(), ref, ours.size(), 1e-4);
}

void run_golden(const std::string& model_name) {
  const std::string dir = test::golden(model_name);
  mut3r::Model model;
  std::string err;
  REQUIRE_MESSAGE(model.load(test::out_dir() + "/" + model_name + ".gguf", &err) == mut3r::Status::ok, err);
  const mut3r::ModelConfig& cfg = model.config();

  const mut3r::NpyArray img0 = test::load_npy(dir + "/inputs/img_000.npy");
  REQUIRE(img0.shape.size() == 4);
  mut3r::StreamOptions opt;
  opt.height = int(img0.shape[2]);
  opt.width = int(img0.shape[3]);
  opt.gate.enabled = false;  // plain CUT3R
  Taps taps;
  opt.tap = &Taps::fn;
  opt.tap_user = &taps;
  mut3r::Stream stream;
  REQUIRE_MESSAGE(stream.create(model, opt, &err) == mut3r::Status::ok, err);
  CHECK(stream.arena_bytes() > 0);

  const int N = (opt.height / cfg.patch_size) * (opt.width / cfg.patch_size);
  const int Cd = cfg.dec_dim, Ce = cfg.enc_dim, n1 = N + 1;
  const size_t HW = size_t(opt.width) * opt.height;
  const bool dpt = cfg.head_type == mut3r::HeadType::dpt;
  // The intermediates: in every shipped model; another golden model may have its outputs only.
  const bool inter = test::exists(dir + "/inter");
  CHECK((inter || !test::main_golden_model(model_name)));
  if (!inter) MESSAGE(model_name << ": no inter/, outputs only");
  const int frames = test::golden_frames(model_name);
  int qk_frames = 0, dpt_raw_frames = 0;  // frames with those intermediates (0 and 1; 0)

  for (int t = 0; t < frames; t++) {
    const std::string T = test::frame_tag(t);
    CAPTURE(model_name);
    CAPTURE(t);
    const mut3r::NpyArray img = test::load_npy(dir + "/inputs/img_" + T + ".npy");
    mut3r::FrameOutputs out;
    taps.t.clear();
    REQUIRE_MESSAGE(stream.step(img.data.data(), &out, &err) == mut3r::Status::ok, err);
    CHECK(out.frame_index == t);

    auto ref = [&](const std::string& sub, const std::string& key) {
      return test::load_npy(dir + "/" + sub + "/" + T + "_" + key + ".npy").data;
    };
    // Outputs.
    test::check_rel("pts3d_in_self_view", out.pts3d_in_self_view, ref("out", "pts3d_in_self_view"), HW * 3, kMapRel);
    test::check_rel("conf_self", out.conf_self, ref("out", "conf_self"), HW, kMapRel);
    test::check_rel("pts3d_in_other_view", out.pts3d_in_other_view, ref("out", "pts3d_in_other_view"), HW * 3, kMapRel);
    test::check_rel("conf", out.conf, ref("out", "conf"), HW, kMapRel);
    test::check_rel("rgb", out.rgb, ref("out", "rgb"), HW * 3, kMapRel);
    test::check_abs("camera_pose", out.camera_pose, ref("out", "camera_pose"), 7, kPoseAbs);
    test::check_abs("camera_c2w", out.camera_c2w, ref("out", "camera_c2w"), 16, kPoseAbs);

    if (!inter) continue;
    // Intermediates.
    auto tap = [&](const std::string& k) -> const std::vector<float>& {
      REQUIRE_MESSAGE(taps.t.count(k), "no tap " << k);
      return taps.t[k];
    };
    auto check_tap = [&](const std::string& k, const std::string& golden_key) {
      const auto& a = tap(k);
      test::check_rel(k, a.data(), ref("inter", golden_key), a.size(), kMapRel);
    };
    check_tap("enc_out", "enc_out");
    check_tap("dec_in_img", "dec_in_img");
    check_tap("dec_in_state", "dec_in_state");
    {
      const auto layers_img = ref("inter", "dec_img_layers");
      const auto layers_state = ref("inter", "dec_state_layers");
      REQUIRE(layers_img.size() == size_t(cfg.dec_depth) * n1 * Cd);
      for (int l = 0; l < cfg.dec_depth; l++) {
        std::vector<float> gi(layers_img.begin() + size_t(l) * n1 * Cd, layers_img.begin() + size_t(l + 1) * n1 * Cd);
        std::vector<float> gs(layers_state.begin() + size_t(l) * cfg.state_size * Cd,
                              layers_state.begin() + size_t(l + 1) * cfg.state_size * Cd);
        const auto& ai = tap("dec_img_layer." + std::to_string(l));
        const auto& as = tap("dec_state_layer." + std::to_string(l));
        test::check_rel("dec_img_layer " + std::to_string(l), ai.data(), gi, ai.size(), kMapRel);
        test::check_rel("dec_state_layer " + std::to_string(l), as.data(), gs, as.size(), kMapRel);
      }
    }
    check_tap("head_in_3", "head_in_3");
    check_tap("head_cross_tokens", "head_cross_tokens");
    check_tap("pose_raw", "pose_raw");
    check_tap("state_new", "state_new");
    check_tap("mem_new", "mem_new");
    {
      const auto& e = tap("enc_out");
      test::check_rel("head_in_0", e.data(), ref("inter", "head_in_0"), e.size(), kMapRel);
    }
    if (dpt) {
      check_tap("head_in_1", "head_in_1");
      check_tap("head_in_2", "head_in_2");
      if (test::exists(dir + "/inter/" + T + "_dpt_self_raw.npy")) {  // frame 0
        CHECK(t == 0);
        dpt_raw_frames++;
        check_tap("dpt_self_raw", "dpt_self_raw");
        check_tap("dpt_cross_raw", "dpt_cross_raw");
        check_tap("dpt_rgb_raw", "dpt_rgb_raw");
      }
    }
    if (test::exists(dir + "/inter/" + T + "_attn_enc0_self_q.npy")) {  // frames 0 and 1
      CHECK(t <= 1);
      qk_frames++;
      // q and k as they enter the attention product, block 0 of each attention kind.
      auto g = [&](const std::string& k) { return test::load_npy(dir + "/inter/" + T + "_attn_" + k + ".npy"); };
      const auto& enc = tap("attn_enc0_self_qkv");
      check_qk("enc0 q", columns(enc, N, 3 * Ce, 0, Ce), g("enc0_self_q"), true);
      check_qk("enc0 k", columns(enc, N, 3 * Ce, Ce, Ce), g("enc0_self_k"), true);
      const auto& ds = tap("attn_dec0_self_qkv");
      check_qk("dec0 self q", columns(ds, n1, 3 * Cd, 0, Cd), g("dec0_self_q"), false);
      check_qk("dec0 self k", columns(ds, n1, 3 * Cd, Cd, Cd), g("dec0_self_k"), false);
      check_qk("dec0 cross q", tap("attn_dec0_cross_q"), g("dec0_cross_q"), false);
      check_qk("dec0 cross k", tap("attn_dec0_cross_k"), g("dec0_cross_k"), false);
      const auto& ss = tap("attn_state0_self_qkv");
      check_qk("state0 self q", columns(ss, cfg.state_size, 3 * Cd, 0, Cd), g("state0_self_q"), false);
      check_qk("state0 self k", columns(ss, cfg.state_size, 3 * Cd, Cd, Cd), g("state0_self_k"), false);
      check_qk("state0 cross q", tap("attn_state0_cross_q"), g("state0_cross_q"), false);
      check_qk("state0 cross k", tap("attn_state0_cross_k"), g("state0_cross_k"), false);
    }
  }
  if (inter) {
    CHECK(qk_frames == 2);
    CHECK(dpt_raw_frames == (dpt ? 1 : 0));
  }
  // reset() restarts the sequence: frame 0 again gives frame 0's outputs.
  stream.reset();
  const mut3r::NpyArray img = test::load_npy(dir + "/inputs/img_000.npy");
  mut3r::FrameOutputs out;
  REQUIRE(stream.step(img.data.data(), &out, &err) == mut3r::Status::ok);
  CHECK(out.frame_index == 0);
  test::check_abs("camera_pose after reset", out.camera_pose,
                  test::load_npy(dir + "/out/000_camera_pose.npy").data, 7, kPoseAbs);
}

}  // namespace

TEST_CASE("golden tiny-linear: every frame, output and intermediate") { run_golden("tiny-linear"); }
TEST_CASE("golden tiny-dpt: every frame, output and intermediate") { run_golden("tiny-dpt"); }
TEST_CASE("golden: every other model in tests/data/golden") {
  int others = 0;
  for (const std::string& m : test::golden_models()) {
    if (test::main_golden_model(m)) continue;
    CAPTURE(m);
    run_golden(m);
    others++;
  }
  MESSAGE(others << " golden model(s) beside tiny-linear and tiny-dpt");
  CHECK(others >= 2);  // tiny-dpt-portrait and tiny-linear-p8 are shipped: never empty
}

TEST_CASE("golden: a folder is a golden model when it holds a model.pth") {
  namespace fs = std::filesystem;
  const fs::path root = fs::path(test::out_dir()) / "golden-discovery";
  fs::remove_all(root);
  for (const char* d : {"b-model", "a-model", "no-checkpoint", "model.pth-file-only"}) fs::create_directories(root / d);
  for (const char* f : {"b-model/model.pth", "a-model/model.pth", "a-model/other.pth"}) std::ofstream(root / f) << "x";
  std::ofstream(root / "model.pth") << "x";                     // a file at the top: not a model
  fs::create_directories(root / "no-checkpoint" / "model.pth");  // a folder, not a checkpoint
  CHECK(test::golden_models(root.string()) == std::vector<std::string>{"a-model", "b-model"});
  CHECK(test::golden_models((root / "absent").string()).empty());
  fs::remove_all(root);
}

TEST_CASE("golden: the shipped models are found, with their frames") {
  const std::vector<std::string> models = test::golden_models();
  struct Shipped {
    const char* name;
    int frames;
    bool main;  // named by the tests (test::main_golden_model)
  };
  const Shipped shipped[] = {{"tiny-linear", 6, true},
                             {"tiny-dpt", 6, true},
                             {"tiny-dpt-portrait", 4, false},
                             {"tiny-linear-p8", 4, false}};
  for (const Shipped& s : shipped) {
    const std::string m = s.name;
    CAPTURE(m);
    CHECK(std::count(models.begin(), models.end(), m) == 1);
    CHECK(test::golden_frames(m) == s.frames);
    CHECK(test::main_golden_model(m) == s.main);
    CHECK(test::exists(test::golden(m) + "/inter"));
  }
}

TEST_CASE("golden: initial state, memory and positions") {
  for (const std::string& m : test::golden_models()) {
    CAPTURE(m);
    if (!test::exists(test::golden(m) + "/inter")) continue;
    mut3r::Model model;
    std::string err;
    REQUIRE_MESSAGE(model.load(test::out_dir() + "/" + m + ".gguf", &err) == mut3r::Status::ok, err);
    const std::string dir = test::golden(m);
    const mut3r::ModelConfig& cfg = model.config();
    const auto pos = test::load_npy(dir + "/inter/state_pos.npy");
    REQUIRE(pos.data.size() == size_t(cfg.state_size) * 2);
    for (int i = 0; i < cfg.state_size; i++) {
      CHECK(pos.data[size_t(2 * i)] == float(i / cfg.state_pos_width));
      CHECK(pos.data[size_t(2 * i + 1)] == float(i % cfg.state_pos_width));
    }
    const auto mem = test::load_npy(dir + "/inter/init_mem.npy");
    test::check_abs("init_mem", model.weights().mem_init, mem.data, mem.data.size(), 0.0);
  }
}
