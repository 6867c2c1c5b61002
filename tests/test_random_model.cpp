// Seeded random models (write_random_model, mut3r_convert --random): the presets' configs, the
// files they write, determinism, and one frame through the engine.
#include <doctest/doctest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

#include "convert.h"
#include "gguf.h"
#include "test_util.h"
#include "mut3r/mut3r.h"
#include "mut3r/model_config.h"

using namespace mut3r;
using test::check_same_config;

namespace {

const std::string kOut = MUT3R_TEST_OUT;

using test::read_bytes;

bool exists(const std::string& path) { return access(path.c_str(), F_OK) == 0; }

int run(const std::string& cmd) {
  const int rc = std::system((cmd + " >/dev/null 2>&1").c_str());
  return WIFEXITED(rc) ? WEXITSTATUS(rc) : -1;
}

// The released architectures (stated by hand in the library, from the architecture reference).
ModelConfig released(HeadType head) { return released_model_config(head); }

// The mini presets, as convert.h describes them.
ModelConfig mini(HeadType head) {
  ModelConfig c;
  c.enc_dim = 256;
  c.enc_depth = 6;
  c.enc_heads = 4;
  c.dec_dim = 192;
  c.dec_depth = 4;
  c.dec_heads = 3;
  c.state_heads = 4;
  c.state_size = 256;
  c.state_pos_width = 16;
  c.mem_size = 64;
  c.mem_dim = 384;
  c.mem_heads = 3;
  c.mem_depth = 2;
  c.head_type = head;
  c.final_transform_blocks = 2;
  c.final_transform_heads = 3;
  c.pose_mlp_hidden = 768;
  if (head == HeadType::linear) {
    c.linear_hidden = 768;
    c.train_size = 224;
  } else {
    c.dpt_feature_dim = 64;
    c.dpt_last_dim = 32;
    c.dpt_layer_dims[0] = 24;
    c.dpt_layer_dims[1] = 48;
    c.dpt_layer_dims[2] = 96;
    c.dpt_layer_dims[3] = 192;
    c.train_size = 512;
  }
  return c;
}


struct PresetCase {
  std::string name;
  ModelConfig cfg;
};

std::vector<PresetCase> all_presets() {
  return {{"cut3r-224-linear", released(HeadType::linear)},
          {"cut3r-512-dpt", released(HeadType::dpt)},
          {"cut3r-mini-224-linear", mini(HeadType::linear)},
          {"cut3r-mini-512-dpt", mini(HeadType::dpt)}};
}

uint64_t params(const ModelConfig& c) {
  uint64_t n = 0;
  for (const TensorSpec& t : expected_tensors(c)) {
    uint64_t k = 1;
    for (int64_t d : t.shape) k *= uint64_t(d);
    n += k;
  }
  return n;
}

// Deletes the files it names when the test case ends (the mini models are ~95 MB each).
struct Cleanup {
  std::vector<std::string> paths;
  ~Cleanup() {
    for (const std::string& p : paths) std::remove(p.c_str());
  }
  std::string add(const std::string& p) {
    paths.push_back(p);
    return paths.back();
  }
};

// Writes a mini preset.
std::string mini_file(const std::string& preset, uint64_t seed, const std::string& tag = "") {
  const std::string path = kOut + "/random-" + preset + "-" + std::to_string(seed) + tag + ".gguf";
  ConvertOptions opt;
  opt.name = "random-test";
  std::string err, log;
  REQUIRE_MESSAGE(write_random_model(preset, path, seed, opt, &err, &log) == Status::ok, err);
  return path;
}

}  // namespace

TEST_CASE("random presets: names, and configs equal to the architectures") {
  const std::vector<std::string> names = random_model_presets();
  const std::vector<PresetCase> want = all_presets();
  REQUIRE(names.size() == want.size());
  for (size_t i = 0; i < want.size(); ++i) {
    CAPTURE(want[i].name);
    CHECK(names[i] == want[i].name);
    ModelConfig c;
    ConversionPlan plan;
    std::string err;
    REQUIRE_MESSAGE(random_model_config(want[i].name, &c, &err, &plan) == Status::ok, err);
    check_same_config(c, want[i].cfg);
    CHECK(plan.tensors.size() == expected_tensors(c).size());
    CHECK(plan.unused.empty());
    std::string ctor;
    std::vector<CheckpointTensorInfo> infos;
    REQUIRE(random_model_checkpoint(want[i].name, &ctor, &infos, &err) == Status::ok);
    CHECK(ctor == c.constructor);
  }
  // The full presets carry the released constructor strings: head counts left to CUT3R's
  // defaults where the released strings leave them out.
  ModelConfig c224, c512;
  std::string err;
  REQUIRE(random_model_config("cut3r-224-linear", &c224, &err) == Status::ok);
  REQUIRE(random_model_config("cut3r-512-dpt", &c512, &err) == Status::ok);
  for (const ModelConfig* c : {&c224, &c512}) {
    CHECK(c->constructor.find("state_dec_num_heads") == std::string::npos);
    CHECK(c->constructor.find("local_mem_size") == std::string::npos);
    CHECK(c->constructor.find("enc_num_heads=16") != std::string::npos);
    CHECK(c->constructor.find("dec_num_heads=12") != std::string::npos);
  }
  CHECK(c512.constructor.find("patch_embed_cls='ManyAR_PatchEmbed'") != std::string::npos);
  // Parameter counts of the doc (section 10 / 11.1): the checkpoints' totals minus the
  // ray-map encoder and masked tokens (26,770,432) and, for DPT, the three unused
  // refinenet4.resConfUnit1 (3 x 1,180,160).
  CHECK(params(c224) == 748443655ull - 26770432ull);
  CHECK(params(c512) == 793307858ull - 26770432ull - 3ull * 1180160ull);

  ModelConfig dummy;
  CHECK(random_model_config("cut3r-1024", &dummy, &err) == Status::invalid_argument);
  CHECK(err.find("cut3r-mini-512-dpt") != std::string::npos);  // lists the presets
}

TEST_CASE("random mini models: write, load, config, metadata") {
  for (const PresetCase& p : all_presets()) {
    if (p.name.find("mini") == std::string::npos) continue;
    CAPTURE(p.name);
    Cleanup cleanup;
    const std::string path = cleanup.add(mini_file(p.name, 7));
    CHECK(!exists(path + ".rand"));
    CHECK(!exists(path + ".rand.tmp"));
    Model m;
    std::string err;
    REQUIRE_MESSAGE(m.load(path, &err) == Status::ok, err);
    check_same_config(m.config(), p.cfg);
    CHECK(m.weight_bytes() == params(p.cfg) * 4);

    GgufFile f;
    REQUIRE(f.open(path, &err) == Status::ok);
    REQUIRE(f.value("cut3r.random_preset"));
    CHECK(f.value("cut3r.random_preset")->s == p.name);
    REQUIRE(f.value("cut3r.random_seed"));
    CHECK(f.value("cut3r.random_seed")->s == "7");
    CHECK(f.value("general.name")->s == "random-test");
    CHECK(validate_tensors(f, m.config(), &err) == Status::ok);

    // The distributions of convert.cpp, roughly.
    auto stats = [&](const std::string& name, double* mean, double* sd) {
      const GgufTensor* t = f.tensor(name);
      REQUIRE_MESSAGE(t, name);
      const float* d = static_cast<const float*>(t->data);
      const int64_t n = t->numel();
      double s = 0, s2 = 0;
      bool finite = true;
      for (int64_t i = 0; i < n; ++i) {
        finite = finite && std::isfinite(d[i]);
        s += d[i];
        s2 += double(d[i]) * d[i];
      }
      CHECK(finite);
      *mean = s / double(n);
      *sd = std::sqrt(std::max(0.0, s2 / double(n) - *mean * *mean));
    };
    double mean, sd;
    stats("enc_blocks.0.mlp.fc1.weight", &mean, &sd);  // [1024, 256]
    CHECK(std::fabs(mean) < 0.002);
    CHECK(sd == doctest::Approx(0.5 / 16.0).epsilon(0.02));
    stats("enc_blocks.0.mlp.fc2.weight", &mean, &sd);  // [256, 1024]
    CHECK(sd == doctest::Approx(0.5 / 32.0).epsilon(0.02));
    stats("enc_blocks.0.norm1.weight", &mean, &sd);
    CHECK(mean == doctest::Approx(1.0).epsilon(0.01));
    CHECK(sd < 0.04);
    stats("enc_blocks.0.attn.qkv.bias", &mean, &sd);
    CHECK(sd == doctest::Approx(0.02).epsilon(0.2));
    stats("register_tokens.weight", &mean, &sd);
    CHECK(sd == doctest::Approx(1.0).epsilon(0.02));
    stats("patch_embed.proj.weight", &mean, &sd);  // [256, 3, 16, 16]
    CHECK(sd == doctest::Approx(1.0 / std::sqrt(768.0)).epsilon(0.02));
    if (p.cfg.head_type == HeadType::dpt) {
      stats("head.dpt_self.act_postprocess.0.1.weight", &mean, &sd);  // ConvT [24, 24, 4, 4]
      CHECK(sd == doctest::Approx(1.0 / std::sqrt(24.0)).epsilon(0.05));
      stats("head.dpt_self.scratch.refinenet1.resConfUnit1.conv1.weight", &mean, &sd);
      CHECK(sd == doctest::Approx(1.0 / std::sqrt(64.0 * 9.0)).epsilon(0.02));
    }
  }
}

TEST_CASE("random models are deterministic: same seed same bytes, other seed other bytes") {
  Cleanup cleanup;
  const std::string a = cleanup.add(mini_file("cut3r-mini-224-linear", 42, "a"));
  const std::string b = cleanup.add(mini_file("cut3r-mini-224-linear", 42, "b"));
  const std::string c = cleanup.add(mini_file("cut3r-mini-224-linear", 43, "c"));
  const std::vector<uint8_t> fa = read_bytes(a), fb = read_bytes(b), fc = read_bytes(c);
  CHECK(fa.size() > 1000000);
  CHECK(fa == fb);
  CHECK(fa.size() == fc.size());
  CHECK(fa != fc);

  // Not only the seed string: every tensor differs.
  GgufFile ga, gc;
  std::string err;
  REQUIRE(ga.open(a, &err) == Status::ok);
  REQUIRE(gc.open(c, &err) == Status::ok);
  REQUIRE(ga.tensors().size() == gc.tensors().size());
  for (size_t i = 0; i < ga.tensors().size(); ++i) {
    const GgufTensor& x = ga.tensors()[i];
    const GgufTensor& y = gc.tensors()[i];
    REQUIRE(x.nbytes == y.nbytes);
    CHECK_MESSAGE(std::memcmp(x.data, y.data, x.nbytes) != 0, x.name);
  }
  // Tensors within one model are drawn from their own streams: no two are equal.
  const GgufTensor* q0 = ga.tensor("enc_blocks.0.attn.qkv.weight");
  const GgufTensor* q1 = ga.tensor("enc_blocks.1.attn.qkv.weight");
  REQUIRE(q0);
  REQUIRE(q1);
  CHECK(std::memcmp(q0->data, q1->data, q0->nbytes) != 0);

  // The DPT mini preset too.
  const std::string d1 = cleanup.add(mini_file("cut3r-mini-512-dpt", 5, "a"));
  const std::string d2 = cleanup.add(mini_file("cut3r-mini-512-dpt", 5, "b"));
  CHECK(read_bytes(d1) == read_bytes(d2));
}

TEST_CASE("random mini models run: finite outputs, conf >= 1") {
  struct Run {
    std::string preset;
    int w, h;
  };
  // The DPT model at a small size with an odd grid height (7 rows: refinenet4's crop).
  for (const Run& r : {Run{"cut3r-mini-224-linear", 224, 224}, Run{"cut3r-mini-512-dpt", 160, 112}}) {
    CAPTURE(r.preset);
    Cleanup cleanup;
    const std::string path = cleanup.add(mini_file(r.preset, 11));
    Model m;
    std::string err;
    REQUIRE_MESSAGE(m.load(path, &err) == Status::ok, err);
    StreamOptions opt;
    opt.width = r.w;
    opt.height = r.h;
    Stream s;
    REQUIRE_MESSAGE(s.create(m, opt, &err) == Status::ok, err);
    const size_t hw = size_t(r.w) * r.h;
    std::vector<float> img(3 * hw);
    for (size_t i = 0; i < img.size(); ++i) img[i] = float(std::sin(0.013 * double(i))) * 0.9f;
    for (int t = 0; t < 2; ++t) {  // frame 0, and a frame that reads the memory
      CAPTURE(t);
      FrameOutputs o;
      REQUIRE_MESSAGE(s.step(img.data(), &o, &err) == Status::ok, err);
      REQUIRE(o.width == r.w);
      REQUIRE(o.height == r.h);
      bool finite = true, conf_ok = true, rgb_ok = true;
      for (size_t i = 0; i < hw; ++i) {
        for (int k = 0; k < 3; ++k) {
          finite = finite && std::isfinite(o.pts3d_in_self_view[3 * i + k]) &&
                   std::isfinite(o.pts3d_in_other_view[3 * i + k]);
          rgb_ok = rgb_ok && o.rgb[3 * i + k] >= -1.0f && o.rgb[3 * i + k] <= 1.0f;
        }
        finite = finite && std::isfinite(o.conf[i]) && std::isfinite(o.conf_self[i]);
        conf_ok = conf_ok && o.conf[i] >= 1.0f && o.conf_self[i] >= 1.0f;
      }
      CHECK(finite);
      CHECK(conf_ok);
      CHECK(rgb_ok);
      for (float v : o.camera_pose) CHECK(std::isfinite(v));
      for (float v : o.camera_c2w) CHECK(std::isfinite(v));
    }
  }
}

TEST_CASE("mut3r_convert --random command line") {
  const std::string exe = MUT3R_CONVERT_EXE;
  Cleanup cleanup;
  const std::string out = cleanup.add(kOut + "/random-cli.gguf");
  std::remove(out.c_str());
  CHECK(run(exe + " --random") == 2);
  CHECK(run(exe + " --random cut3r-mini-224-linear") == 2);
  CHECK(run(exe + " --random no-such-preset " + out) == 2);
  CHECK(run(exe + " --random cut3r-mini-224-linear " + out + " extra") == 2);
  CHECK(run(exe + " --random cut3r-mini-224-linear " + out + " --seed -1") == 2);
  CHECK(run(exe + " --random cut3r-mini-224-linear " + out + " --seed 12x") == 2);
  CHECK(run(exe + " --random cut3r-mini-224-linear " + out + " --seed 18446744073709551616") == 2);
  CHECK(run(exe + " a.pth " + out + " --seed 1") == 2);
  CHECK(run(exe + " --random cut3r-mini-224-linear " + out + " --type q4_0") == 2);
  CHECK(!exists(out));

  CHECK(run(exe + " --random cut3r-mini-224-linear " + out + " --seed 18446744073709551615") == 0);
  GgufFile f;
  std::string err;
  REQUIRE(f.open(out, &err) == Status::ok);
  CHECK(f.value("cut3r.random_seed")->s == "18446744073709551615");
  CHECK(f.value("general.name")->s == "random-cli");

  // The library and the tool write the same file.
  CHECK(run(exe + " --random=cut3r-mini-224-linear " + out + " --seed=3") == 0);
  ConvertOptions opt;
  const std::string lib = cleanup.add(kOut + "/random-cli-lib.gguf");
  REQUIRE(write_random_model("cut3r-mini-224-linear", lib, 3, opt, &err, nullptr) == Status::ok);
  // general.name (the file stem) differs; the tensors do not.
  Model a, b;
  REQUIRE(a.load(out, &err) == Status::ok);
  REQUIRE(b.load(lib, &err) == Status::ok);
  GgufFile fx, fy;
  REQUIRE(fx.open(out, &err) == Status::ok);
  REQUIRE(fy.open(lib, &err) == Status::ok);
  CHECK(fx.value("general.name")->s == "random-cli");
  CHECK(fy.value("general.name")->s == "random-cli-lib");
  REQUIRE(fx.tensors().size() == fy.tensors().size());
  for (size_t i = 0; i < fx.tensors().size(); ++i)
    CHECK(std::memcmp(fx.tensors()[i].data, fy.tensors()[i].data, fx.tensors()[i].nbytes) == 0);
}

TEST_CASE("random models in f16 / q8_0: the f32 model's tensors, stored by the policy") {
  Cleanup cleanup;
  std::string err;
  const std::string f32 = cleanup.add(kOut + "/random-types-f32.gguf");
  REQUIRE(write_random_model("cut3r-mini-512-dpt", f32, 5, ConvertOptions(), &err, nullptr) == Status::ok);
  GgufFile a;
  REQUIRE(a.open(f32, &err) == Status::ok);
  for (GgmlType type : {GgmlType::f16, GgmlType::q8_0}) {
    CAPTURE(ggml_type_name(type));
    ConvertOptions opt;
    opt.type = type;
    const std::string path = cleanup.add(kOut + "/random-types-" + ggml_type_name(type) + ".gguf");
    std::string log;
    REQUIRE_MESSAGE(write_random_model("cut3r-mini-512-dpt", path, 5, opt, &err, &log) == Status::ok, err);
    CHECK(log.find(std::string(" ") + ggml_type_name(type) + " (") != std::string::npos);
    GgufFile b;
    REQUIRE(b.open(path, &err) == Status::ok);
    CHECK(b.value("cut3r.weight_type")->s == ggml_type_name(type));
    ModelConfig cfg;
    REQUIRE(config_from_gguf(b, &cfg, &err) == Status::ok);
    REQUIRE(validate_tensors(b, cfg, &err) == Status::ok);
    int at_target = 0;
    std::vector<uint8_t> want;
    for (const TensorSpec& spec : expected_tensors(cfg)) {
      const GgufTensor* ta = a.tensor(spec.name);
      const GgufTensor* tb = b.tensor(spec.name);
      REQUIRE(ta);
      REQUIRE(tb);
      CHECK(tb->type == storage_type(spec, opt));
      at_target += tb->type == type;
      CHECK(tb->shape == stored_shape(spec, tb->type));
      encode_tensor(static_cast<const float*>(ta->data), spec, tb->type, &want);
      REQUIRE(want.size() == tb->nbytes);
      CHECK_MESSAGE(std::memcmp(want.data(), tb->data, want.size()) == 0, spec.name);
    }
    CHECK(at_target > 100);
    Model m;
    REQUIRE_MESSAGE(m.load(path, &err) == Status::ok, err);
    CHECK(m.weight_bytes() < a.size_bytes() * (type == GgmlType::f16 ? 0.6 : 0.4));
  }
}

// The full-size presets are too big to write in a test (2.9 / 3.1 GB). Given files written by
// `mut3r_convert --random cut3r-224-linear DIR/cut3r-224-linear.gguf` (and cut3r-512-dpt), this
// checks them: MUT3R_RANDOM_FULL_DIR=DIR test_random_model.
TEST_CASE("full-size random models (opt-in: MUT3R_RANDOM_FULL_DIR)") {
  const char* dir = std::getenv("MUT3R_RANDOM_FULL_DIR");
  if (!dir || !*dir) {
    MESSAGE("MUT3R_RANDOM_FULL_DIR not set: full-size presets not checked");
    return;
  }
  for (const PresetCase& p : all_presets()) {
    if (p.name.find("mini") != std::string::npos) continue;
    CAPTURE(p.name);
    const std::string path = std::string(dir) + "/" + p.name + ".gguf";
    Model m;
    std::string err;
    REQUIRE_MESSAGE(m.load(path, &err) == Status::ok, err);
    check_same_config(m.config(), p.cfg);
    CHECK(m.weight_bytes() == params(p.cfg) * 4);
    GgufFile f;
    REQUIRE(f.open(path, &err) == Status::ok);
    REQUIRE(f.value("cut3r.random_preset"));
    CHECK(f.value("cut3r.random_preset")->s == p.name);
    MESSAGE(p.name << ": " << f.size_bytes() << " bytes, " << params(p.cfg) << " parameters");
  }
}
