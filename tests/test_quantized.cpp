// f16 and Q8_0 conversions of the golden models against the original code's f32 outputs, on
// every frame: the storage policy, the engine on mixed weight types, and the accuracy limits
// (about twice the error of the same quantization emulated in the original PyTorch code).
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include "convert.h"
#include "gguf.h"
#include "kernels.h"
#include "kernels_internal.h"
#include "mut3r/compare.h"
#include "mut3r/mut3r.h"
#include "test_util.h"
#include "weights.h"

namespace {

using mut3r::GgmlType;

struct Err {
  double max_abs = 0, max_ref = 0, sum_abs = 0, sum_ref = 0;
  void add(const float* a, const std::vector<float>& ref) {
    for (size_t i = 0; i < ref.size(); i++) {
      max_abs = std::max(max_abs, double(std::fabs(a[i] - ref[i])));
      max_ref = std::max(max_ref, double(std::fabs(ref[i])));
      sum_abs += std::fabs(double(a[i]) - ref[i]);
      sum_ref += std::fabs(double(ref[i]));
    }
  }
  double max_rel() const { return max_abs / max_ref; }       // max|d| / max|ref|
  double mean_rel() const { return sum_abs / sum_ref; }      // sum|d| / sum|ref|
};

struct RunErrors {
  Err pts_self, conf_self, pts_other, conf_other, rgb, pose;  // pose: camera_pose and c2w
};

// Runs every golden frame (plain CUT3R) of `model_name` on the GGUF at `path`.
RunErrors run_against_golden(const std::string& model_name, const std::string& path,
                             mut3r::AttentionPrecision attention = mut3r::AttentionPrecision::automatic) {
  const std::string dir = test::golden(model_name);
  mut3r::Model model;
  std::string err;
  RunErrors e;
  REQUIRE_MESSAGE(model.load(path, &err) == mut3r::Status::ok, err);
  const mut3r::NpyArray img0 = test::load_npy(dir + "/inputs/img_000.npy");
  mut3r::StreamOptions opt;
  opt.height = int(img0.shape[2]);
  opt.width = int(img0.shape[3]);
  opt.gate.enabled = false;
  opt.attention = attention;
  mut3r::Stream stream;
  REQUIRE_MESSAGE(stream.create(model, opt, &err) == mut3r::Status::ok, err);
  const int frames = test::golden_frames(model_name);
  for (int t = 0; t < frames; t++) {
    const std::string T = test::frame_tag(t);
    const mut3r::NpyArray img = test::load_npy(dir + "/inputs/img_" + T + ".npy");
    mut3r::FrameOutputs out;
    REQUIRE_MESSAGE(stream.step(img.data.data(), &out, &err) == mut3r::Status::ok, err);
    auto ref = [&](const std::string& key) { return test::load_npy(dir + "/out/" + T + "_" + key + ".npy").data; };
    e.pts_self.add(out.pts3d_in_self_view, ref("pts3d_in_self_view"));
    e.conf_self.add(out.conf_self, ref("conf_self"));
    e.pts_other.add(out.pts3d_in_other_view, ref("pts3d_in_other_view"));
    e.conf_other.add(out.conf, ref("conf"));
    e.rgb.add(out.rgb, ref("rgb"));
    e.pose.add(out.camera_pose, ref("camera_pose"));
    e.pose.add(out.camera_c2w, ref("camera_c2w"));
  }
  return e;
}

void print(const std::string& what, const RunErrors& e) {
  std::printf("%-18s max|d|/max|ref|: pts %.2e %.2e conf %.2e %.2e rgb %.2e | sum|d|/sum|ref|: "
              "pts %.2e %.2e conf %.2e %.2e | pose max|d| %.2e\n",
              what.c_str(), e.pts_self.max_rel(), e.pts_other.max_rel(), e.conf_self.max_rel(),
              e.conf_other.max_rel(), e.rgb.max_rel(), e.pts_self.mean_rel(),
              e.pts_other.mean_rel(), e.conf_self.mean_rel(), e.conf_other.mean_rel(),
              e.pose.max_abs);
}

// The q8_0 limits against the original f32 outputs: mean relative error (sum|d| / sum|ref|)
// of points and confidences, absolute pose / c2w.
constexpr double kQ8Points = 2e-1, kQ8Conf = 5e-2, kQ8Pose = 6e-2;

void check_f16_limits(const RunErrors& e) {
  constexpr double kMap = 5e-3, kPose = 5e-3;
  CHECK(e.pts_self.max_rel() <= kMap);
  CHECK(e.conf_self.max_rel() <= kMap);
  CHECK(e.pts_other.max_rel() <= kMap);
  CHECK(e.conf_other.max_rel() <= kMap);
  CHECK(e.rgb.max_rel() <= kMap);
  CHECK(e.pose.max_abs <= kPose);
}

std::string model_path(const std::string& model_name, const char* type) {
  return test::out_dir() + "/" + model_name + (type[0] ? std::string("-") + type : "") + ".gguf";
}

GgmlType type_of(const mut3r::GgufFile& f, const std::string& name) {
  const mut3r::GgufTensor* t = f.tensor(name);
  REQUIRE_MESSAGE(t, "no tensor " << name);
  return t->type;
}

// A weight matrix's type in a q8_0 file under the default policy (not kept): Q8_0 if its rows
// make whole blocks of 32, else f16.
GgmlType q8_matrix_type(const mut3r::GgufFile& f, const std::string& name) {
  const mut3r::GgufTensor* t = f.tensor(name);
  REQUIRE_MESSAGE(t, "no tensor " << name);
  REQUIRE(t->shape.size() == 2);
  return t->shape[1] % 32 == 0 ? GgmlType::q8_0 : GgmlType::f16;
}

}  // namespace

// Every golden model (test::golden_models: the shipped four and any placed beside them).
TEST_CASE("quantized golden models: f16 within 5e-3 of the f32 outputs, every frame") {
  for (const std::string& m : test::golden_models()) {
    CAPTURE(m);
    const RunErrors e = run_against_golden(m, model_path(m, "f16"));
    print(std::string(m) + " f16", e);
    check_f16_limits(e);
    // The errors are those of the weights: the f32 file is two orders of magnitude closer.
    const RunErrors e32 = run_against_golden(m, model_path(m, ""));
    CHECK(e32.pts_self.max_rel() < e.pts_self.max_rel());
  }
}

TEST_CASE("quantized golden models: q8_0 mean relative error within limits, every frame, f32 and bf16 attention") {
  using P = mut3r::AttentionPrecision;
  for (const std::string& m : test::golden_models()) {
    CAPTURE(m);
    // auto: bf16 products where the CPU has a bf16 dot product; forced each way as well.
    for (P att : {P::automatic, P::f32, P::bf16}) {
      CAPTURE(int(att));
      const RunErrors e = run_against_golden(m, model_path(m, "q8_0"), att);
      print(std::string(m) + (att == P::f32 ? " q8_0 f32 att" : att == P::bf16 ? " q8_0 bf16 att" : " q8_0"), e);
      CHECK(e.pts_self.mean_rel() <= kQ8Points);
      CHECK(e.pts_other.mean_rel() <= kQ8Points);
      CHECK(e.conf_self.mean_rel() <= kQ8Conf);
      CHECK(e.conf_other.mean_rel() <= kQ8Conf);
      CHECK(e.pose.max_abs <= kQ8Pose);
      // Quantization does change the outputs (the int8 path ran, not a silent f32 fallback).
      CHECK(e.pts_self.mean_rel() > 1e-4);
    }
    // bf16 attention on the f32 weights: its own error takes at most a tenth of the q8_0
    // budget above (measured on the shipped models: points 5e-4 - 2.8e-3, confidences
    // 9e-5 - 4.4e-4; a broken bf16 product is O(0.1)). Not a ratio to the int8 error: that
    // depends on how many of a model's matrices make whole blocks (on a model with few, bf16
    // attention is the larger part). And it is there: the f32 products are closer.
    const RunErrors eb = run_against_golden(m, model_path(m, ""), P::bf16);
    const RunErrors ef = run_against_golden(m, model_path(m, ""), P::f32);
    print(std::string(m) + " f32 bf16 att", eb);
    CHECK(eb.pts_self.mean_rel() <= 0.1 * kQ8Points);
    CHECK(eb.pts_other.mean_rel() <= 0.1 * kQ8Points);
    CHECK(eb.conf_self.mean_rel() <= 0.1 * kQ8Conf);
    CHECK(eb.conf_other.mean_rel() <= 0.1 * kQ8Conf);
    CHECK(ef.pts_self.mean_rel() < eb.pts_self.mean_rel());
  }
}

TEST_CASE("storage policy of the converted files") {
  std::string err;
  for (const std::string& m : test::golden_models()) {
    CAPTURE(m);
    mut3r::GgufFile f32, f16, q8;
    REQUIRE(f32.open(model_path(m, ""), &err) == mut3r::Status::ok);
    REQUIRE(f16.open(model_path(m, "f16"), &err) == mut3r::Status::ok);
    REQUIRE(q8.open(model_path(m, "q8_0"), &err) == mut3r::Status::ok);
    CHECK(f32.value("cut3r.weight_type")->s == "f32");
    CHECK(f16.value("cut3r.weight_type")->s == "f16");
    CHECK(q8.value("cut3r.weight_type")->s == "q8_0");
    CHECK(q8.value("general.file_type")->u == 7);
    CHECK(q8.value("cut3r.weight_keep")->s.find("patch_embed.*") != std::string::npos);
    // Matrices at the target type, kept ones one step up, everything else f32.
    CHECK(type_of(f16, "enc_blocks.0.attn.qkv.weight") == GgmlType::f16);
    CHECK(type_of(q8, "enc_blocks.0.attn.qkv.weight") == q8_matrix_type(q8, "enc_blocks.0.attn.qkv.weight"));
    CHECK(type_of(q8, "patch_embed.proj.weight") == GgmlType::f16);
    CHECK(type_of(f16, "patch_embed.proj.weight") == GgmlType::f32);
    CHECK(type_of(q8, "head.pose_head.mlp.fc2.weight") == GgmlType::f16);
    for (const mut3r::GgufFile* f : {&f16, &q8}) {
      CHECK(type_of(*f, "enc_norm.weight") == GgmlType::f32);
      CHECK(type_of(*f, "enc_blocks.0.attn.qkv.bias") == GgmlType::f32);
      CHECK(type_of(*f, "register_tokens.weight") == GgmlType::f32);
      CHECK(type_of(*f, "pose_retriever.mem") == GgmlType::f32);
    }
    mut3r::ModelConfig cfg;
    REQUIRE(mut3r::config_from_gguf(q8, &cfg, &err) == mut3r::Status::ok);
    const std::string last_dec = "dec_blocks." + std::to_string(cfg.dec_depth - 1);
    CHECK(type_of(q8, last_dec + ".mlp.fc2.weight") == q8_matrix_type(q8, last_dec + ".mlp.fc2.weight"));
    if (cfg.head_type == mut3r::HeadType::dpt) {
      CHECK(type_of(q8, "head.dpt_self.act_postprocess.0.1.weight") == GgmlType::f32);  // ConvT
      CHECK(type_of(q8, "head.dpt_self.head.4.weight") == GgmlType::f32);  // the last conv, kept
      // Convolutions: Q8_0, tap-major, where the input channels make whole blocks and there
      // are enough outputs; else f32.
      int q8_convs = 0;
      for (const mut3r::TensorSpec& s : mut3r::expected_tensors(cfg)) {
        if (s.use != mut3r::TensorUse::conv) continue;
        CAPTURE(s.name);
        const mut3r::GgufTensor* t = q8.tensor(s.name);
        REQUIRE(t);
        const bool kept = s.name.find(".head.4.") != std::string::npos;
        const bool few_out_1x1 = s.shape[2] == 1 && s.shape[0] < mut3r::kQ8Conv1x1MinOutputs;
        const bool q8_conv = s.shape[1] % 32 == 0 && !few_out_1x1 && !kept;
        CHECK(t->type == (q8_conv ? GgmlType::q8_0 : GgmlType::f32));
        CHECK(t->shape == mut3r::stored_shape(s, t->type));
        CHECK(type_of(f16, s.name) == GgmlType::f32);
        q8_convs += t->type == GgmlType::q8_0;
      }
      // Not vacuous on the main models; another model's widths may give no whole blocks.
      if (test::main_golden_model(m)) CHECK(q8_convs > 10);
    } else {
      CHECK(type_of(q8, "head.proj.fc1.weight") == q8_matrix_type(q8, "head.proj.fc1.weight"));
      CHECK(type_of(q8, "head.proj.fc2.weight") == GgmlType::f16);
    }
    // Smaller where any tensor made whole blocks (every main model's matrices do; a model whose
    // every reduction width is off the block size is its f16 file again).
    const bool any_q8 = std::any_of(q8.tensors().begin(), q8.tensors().end(),
                                    [](const mut3r::GgufTensor& t) { return t.type == GgmlType::q8_0; });
    if (test::main_golden_model(m)) CHECK(any_q8);
    if (any_q8) CHECK(q8.size_bytes() < f16.size_bytes());
    CHECK(f16.size_bytes() < f32.size_bytes());
  }
}

TEST_CASE("storage_type: keep patterns, explicit types, the block rule") {
  using mut3r::TensorSpec;
  using mut3r::TensorUse;
  mut3r::ConvertOptions q8;
  q8.type = GgmlType::q8_0;
  const TensorSpec qkv{"dec_blocks.0.attn.qkv.weight", {96, 32}, TensorUse::linear};
  const TensorSpec odd{"dec_blocks.0.attn.qkv.weight", {96, 48}, TensorUse::linear};
  const TensorSpec pe{"patch_embed.proj.weight", {64, 3, 16, 16}, TensorUse::linear};
  const TensorSpec conv{"head.dpt_self.head.0.weight", {16, 32, 3, 3}, TensorUse::conv};
  const TensorSpec conv_odd{"head.dpt_self.head.0.weight", {16, 48, 3, 3}, TensorUse::conv};
  const TensorSpec conv_last{"head.dpt_self.head.4.weight", {4, 32, 1, 1}, TensorUse::conv};
  const TensorSpec conv_few{"head.dpt_self.head.2.weight", {5, 32, 1, 1}, TensorUse::conv};
  const TensorSpec conv_six{"head.dpt_self.head.2.weight", {6, 32, 1, 1}, TensorUse::conv};
  const TensorSpec conv_few_3x3{"head.dpt_self.head.2.weight", {4, 32, 3, 3}, TensorUse::conv};
  const TensorSpec bias{"dec_blocks.0.attn.qkv.bias", {96}, TensorUse::param};
  CHECK(mut3r::storage_type(qkv, q8) == GgmlType::q8_0);
  CHECK(mut3r::storage_type(odd, q8) == GgmlType::f16);  // 48 is not a multiple of 32
  CHECK(mut3r::storage_type(pe, q8) == GgmlType::f16);   // default keep list
  CHECK(mut3r::storage_type(conv, q8) == GgmlType::q8_0);     // tap-major blocks of Cin = 32
  CHECK(mut3r::storage_type(conv_odd, q8) == GgmlType::f32);  // Cin = 48: no whole blocks
  CHECK(mut3r::storage_type(conv_last, q8) == GgmlType::f32); // default keep list, kept f32
  CHECK(mut3r::stored_shape(conv, GgmlType::q8_0) == std::vector<int64_t>{16, 3, 3, 32});
  CHECK(mut3r::stored_shape(conv, GgmlType::f32) == conv.shape);
  CHECK(mut3r::storage_type(bias, q8) == GgmlType::f32);
  CHECK(mut3r::storage_type(conv_few, q8) == GgmlType::f32);       // 1x1, 5 outputs: the f32
  CHECK(mut3r::storage_type(conv_six, q8) == GgmlType::q8_0);      // few-output path is faster
  CHECK(mut3r::storage_type(conv_few_3x3, q8) == GgmlType::q8_0);  // only 1x1 has that path
  q8.keep_given = true;  // an empty list: nothing kept; the patch embedding's 16-wide rows: f16
  CHECK(mut3r::storage_type(pe, q8) == GgmlType::f16);
  CHECK(mut3r::storage_type(conv_last, q8) == GgmlType::f32);  // 4 outputs, even unkept
  CHECK(mut3r::storage_type(conv, q8) == GgmlType::q8_0);
  q8.keep = {"dec_blocks.*.attn.*=f32"};
  CHECK(mut3r::storage_type(qkv, q8) == GgmlType::f32);
  q8.keep = {"dec_blocks.0.*"};
  CHECK(mut3r::storage_type(qkv, q8) == GgmlType::f16);
  mut3r::ConvertOptions f16;
  f16.type = GgmlType::f16;
  CHECK(mut3r::storage_type(qkv, f16) == GgmlType::f16);
  CHECK(mut3r::storage_type(odd, f16) == GgmlType::f16);
  CHECK(mut3r::storage_type(pe, f16) == GgmlType::f32);
  CHECK(mut3r::storage_type(conv, f16) == GgmlType::f32);  // the f32 convolution kernel's operand
  std::string err;
  CHECK(mut3r::check_keep_patterns({"a.*=q8_0"}, &err) == mut3r::Status::invalid_argument);
  CHECK(err.find("a.*=q8_0") != std::string::npos);
  CHECK(mut3r::check_keep_patterns({""}, &err) == mut3r::Status::invalid_argument);
  CHECK(mut3r::check_keep_patterns({"=f16"}, &err) == mut3r::Status::invalid_argument);
  CHECK(mut3r::check_keep_patterns({"head.*", "x=f16"}, &err) == mut3r::Status::ok);
}

TEST_CASE("encode_q8_0: GGUF's block rule") {
  std::vector<float> x(64);
  for (int i = 0; i < 64; i++) x[i] = float(i - 20) * 0.37f;
  x[40] = 0.0f;
  std::vector<uint8_t> b(2 * mut3r::kernels::kQ8_0BlockBytes);
  mut3r::kernels::encode_q8_0(x.data(), 64, b.data());
  for (int blk = 0; blk < 2; blk++) {
    float amax = 0;
    for (int j = 0; j < 32; j++) amax = std::max(amax, std::fabs(x[blk * 32 + j]));
    const uint8_t* p = b.data() + blk * 34;
    uint16_t h;
    std::memcpy(&h, p, 2);
    std::vector<uint16_t> want_d(1);
    const float d = amax / 127.0f;
    mut3r::kernels::encode_f16(&d, 1, want_d.data());
    CHECK(h == want_d[0]);
    for (int j = 0; j < 32; j++) {
      const int q = int8_t(p[2 + j]);
      CHECK(q == int(std::round(x[blk * 32 + j] / d)));
      CHECK(std::abs(q) <= 127);
    }
  }
  // An all-zero block: scale 0, values 0.
  std::vector<float> z(32, 0.0f);
  mut3r::kernels::encode_q8_0(z.data(), 32, b.data());
  for (int j = 0; j < 34; j++) CHECK(b[j] == 0);
  // A block with a NaN or an infinity (a damaged checkpoint): NaN scale, as f32 would give
  // NaN products; values 0. The other block is untouched.
  for (const float bad : {NAN, INFINITY, -INFINITY}) {
    std::vector<float> y = x;
    y[37] = bad;
    mut3r::kernels::encode_q8_0(y.data(), 64, b.data());
    uint16_t h0, h1;
    std::memcpy(&h0, b.data(), 2);
    std::memcpy(&h1, b.data() + 34, 2);
    CHECK(std::isnan(mut3r::kernels::fp16_bits_to_fp32(h1)));
    CHECK(std::isfinite(mut3r::kernels::fp16_bits_to_fp32(h0)));
    for (int j = 0; j < 32; j++) CHECK(b[34 + 2 + j] == 0);
  }
}

namespace {

// The f32 tiny DPT model, rewritten: every tensor copied into a writer unless `replace` adds
// its own for it (and returns true). The file stays open, as the writer reads the tensors
// only when it writes.
struct TinyDptRewrite {
  mut3r::GgufFile src;
  mut3r::ModelConfig cfg;
  TinyDptRewrite() {
    std::string err;
    REQUIRE(src.open(model_path("tiny-dpt", ""), &err) == mut3r::Status::ok);
    REQUIRE(mut3r::config_from_gguf(src, &cfg, &err) == mut3r::Status::ok);
  }
  template <class Replace>
  void fill(mut3r::GgufWriter* w, const Replace& replace) const {
    for (const auto& kv : src.values()) w->set(kv.first, kv.second);
    for (const mut3r::TensorSpec& s : mut3r::expected_tensors(cfg)) {
      const mut3r::GgufTensor* t = src.tensor(s.name);
      REQUIRE(t);
      if (!replace(s, *t, w)) w->add_tensor(t->name, t->type, t->shape, t->data, t->nbytes);
    }
  }
};

}  // namespace

TEST_CASE("LinearW::rows: a view of some outputs multiplies as those outputs of the whole, every weight type") {
  namespace k = mut3r::kernels;
  const int K = 96, N = 40, r0 = 24, n = 9;
  std::vector<float> w(size_t(N) * K), x(static_cast<size_t>(K)), bias(static_cast<size_t>(N));
  for (size_t i = 0; i < w.size(); i++) w[i] = std::sin(0.37f * float(i));
  for (size_t i = 0; i < x.size(); i++) x[i] = std::cos(0.11f * float(i));
  for (size_t i = 0; i < bias.size(); i++) bias[i] = 0.01f * float(i);
  std::vector<uint16_t> wh(w.size());
  k::encode_f16(w.data(), int64_t(w.size()), wh.data());
  std::vector<uint8_t> wq(w.size() / 32 * k::kQ8_0BlockBytes);
  k::encode_q8_0(w.data(), int64_t(w.size()), wq.data());
  const mut3r::LinearW full[] = {{{k::WeightType::f32, w.data(), N, K}, bias.data()},
                                 {{k::WeightType::f16, wh.data(), N, K}, bias.data()},
                                 {{k::WeightType::q8_0, wq.data(), N, K}, bias.data()}};
  for (const mut3r::LinearW& l : full) {
    CAPTURE(int(l.w.type));
    const mut3r::LinearW part = l.rows(r0, n);
    CHECK(part.out() == n);
    CHECK(part.in() == K);
    std::vector<float> all(static_cast<size_t>(N)), some(static_cast<size_t>(n));
    k::linear(x.data(), 1, K, l.w, l.b, all.data(), N);
    k::linear(x.data(), 1, K, part.w, part.b, some.data(), n);
    CHECK(std::memcmp(some.data(), all.data() + r0, sizeof(float) * n) == 0);
  }
  // The arena planner's null weights: a view of them is null too (no arithmetic on null).
  const mut3r::LinearW none{k::Matrix{k::WeightType::q8_0, nullptr, 64, 32}, nullptr};
  const mut3r::LinearW part = none.rows(16, 8);
  CHECK(part.w.data == nullptr);
  CHECK(part.b == nullptr);
  CHECK(part.w.rows == 8);
}

TEST_CASE("engine on any mix: convolution weights stored f16") {
  // The f32 DPT model with every Conv2d weight rewritten as f16: the engine must run it (the
  // convolution takes its converting path) and stay within the f16 limits.
  std::string err;
  const TinyDptRewrite model;
  mut3r::GgufWriter w;
  std::vector<std::vector<uint16_t>> halves;
  halves.reserve(model.src.tensors().size());
  int converted = 0;
  model.fill(&w, [&](const mut3r::TensorSpec& s, const mut3r::GgufTensor& t, mut3r::GgufWriter* out) {
    if (s.use != mut3r::TensorUse::conv) return false;
    halves.emplace_back(size_t(t.numel()));
    mut3r::kernels::encode_f16(static_cast<const float*>(t.data), t.numel(), halves.back().data());
    out->add_tensor(t.name, GgmlType::f16, t.shape, halves.back().data(), halves.back().size() * 2);
    converted++;
    return true;
  });
  CHECK(converted > 20);
  const std::string path = test::out_dir() + "/tiny-dpt-conv-f16.gguf";
  REQUIRE_MESSAGE(w.write(path, &err) == mut3r::Status::ok, err);
  const RunErrors e = run_against_golden("tiny-dpt", path);
  print("tiny-dpt conv f16", e);
  check_f16_limits(e);
  CHECK(e.pts_self.max_abs > 0);  // the f16 weights were used
  std::remove(path.c_str());
}

TEST_CASE("engine on any mix: a Q8_0 convolution must be tap-major") {
  // One convolution of the f32 DPT model as Q8_0: stored tap-major it loads and runs within
  // the q8_0 limits; with the PyTorch shape [out, in, k, k] it is no GGUF Q8_0 tensor at all
  // (the innermost dimension, kx, is not a multiple of 32), which the writer refuses.
  std::string err;
  const TinyDptRewrite model;
  const std::string name = "head.dpt_self.scratch.refinenet1.resConfUnit1.conv1.weight";
  for (int tap_major = 0; tap_major < 2; tap_major++) {
    CAPTURE(tap_major);
    mut3r::GgufWriter w;
    std::vector<uint8_t> q8;
    model.fill(&w, [&](const mut3r::TensorSpec& s, const mut3r::GgufTensor& t, mut3r::GgufWriter* out) {
      if (s.name != name) return false;
      REQUIRE(s.shape[1] % 32 == 0);
      if (tap_major) {
        mut3r::encode_tensor(static_cast<const float*>(t.data), s, GgmlType::q8_0, &q8);
        out->add_tensor(t.name, GgmlType::q8_0, mut3r::stored_shape(s, GgmlType::q8_0), q8.data(), q8.size());
      } else {
        q8.resize(size_t(t.numel()) / 32 * 34);
        mut3r::kernels::encode_q8_0(static_cast<const float*>(t.data), t.numel(), q8.data());
        out->add_tensor(t.name, GgmlType::q8_0, t.shape, q8.data(), q8.size());
      }
      return true;
    });
    const std::string path = test::out_dir() + "/tiny-dpt-conv-q8.gguf";
    if (!tap_major) {
      CHECK(w.write(path, &err) != mut3r::Status::ok);
      CHECK(err.find(name) != std::string::npos);
      continue;
    }
    REQUIRE_MESSAGE(w.write(path, &err) == mut3r::Status::ok, err);
    const RunErrors e = run_against_golden("tiny-dpt", path);
    // The Q8_0 convolution was used (the f32 file is two orders of magnitude closer) ...
    const RunErrors e32 = run_against_golden("tiny-dpt", model_path("tiny-dpt", ""));
    CHECK(e.pts_self.mean_rel() > 10 * e32.pts_self.mean_rel());
    // ... and stays within the q8_0 limits.
    CHECK(e.pts_self.mean_rel() <= kQ8Points);
    CHECK(e.conf_self.mean_rel() <= kQ8Conf);
    std::remove(path.c_str());
  }
}

TEST_CASE("OutputComparison: deviations on synthetic outputs") {
  const int W = 4, H = 2, HW = W * H;
  std::vector<float> pr(3 * HW), pa(3 * HW), cr(HW, 2.0f), ca(HW, 2.0f);
  for (int i = 0; i < HW; i++) {
    pr[3 * i] = pr[3 * i + 1] = 0.0f;
    pr[3 * i + 2] = 1.0f + i;                         // depth 1..8
    pa[3 * i] = pa[3 * i + 1] = 0.0f;
    pa[3 * i + 2] = (1.0f + i) * (i < 6 ? 1.1f : 1.3f);  // 10% off, two pixels 30% off
  }
  ca[0] = 3.0f;  // one confidence 1 off
  mut3r::FrameOutputs a, r;
  a.width = r.width = W;
  a.height = r.height = H;
  a.pts3d_in_self_view = pa.data();
  r.pts3d_in_self_view = pr.data();
  a.conf_self = ca.data();
  r.conf_self = cr.data();
  const float q90[4] = {std::sqrt(0.5f), 0.0f, 0.0f, std::sqrt(0.5f)};  // 90 degrees about z
  r.camera_pose[3] = 1.0f;                                             // identity
  a.camera_pose[0] = 3.0f;
  a.camera_pose[1] = 4.0f;
  for (int i = 0; i < 4; i++) a.camera_pose[3 + i] = -q90[i];  // -q: the same rotation
  a.camera_c2w[5] = 0.5f;
  mut3r::OutputComparison c;
  c.add(a, r);
  using C = mut3r::OutputComparison;
  double sum_d = 0, sum_r = 0;
  for (int i = 0; i < HW; i++) {
    sum_d += std::fabs(pa[3 * i + 2] - pr[3 * i + 2]);
    sum_r += pr[3 * i + 2];
  }
  CHECK(c.map(C::pts_self).mean_rel() == doctest::Approx(sum_d / sum_r));
  CHECK(c.map(C::pts_self).max_rel() == doctest::Approx((8 * 1.3 - 8) / 8));
  CHECK(c.map(C::conf_self).max_rel() == doctest::Approx(0.5));
  CHECK(c.map(C::conf_self).mean_rel() == doctest::Approx(1.0 / 16));
  CHECK(c.map(C::pts_other).count == 0);  // not given: skipped
  CHECK(c.depth_abs_rel() == doctest::Approx((6 * 0.1 + 2 * 0.3) / 8).epsilon(1e-5));
  CHECK(c.depth_delta125() == doctest::Approx(6.0 / 8));
  CHECK(c.trans_max() == doctest::Approx(5.0));
  CHECK(c.rot_max_deg() == doctest::Approx(90.0).epsilon(1e-4));
  CHECK(c.c2w_max_abs() == doctest::Approx(0.5));
  CHECK(c.frames() == 1);
  const std::string rep = c.report();
  CHECK(rep.find("pts3d_in_self_view") != std::string::npos);
  CHECK(rep.find("pts3d_in_other_view") == std::string::npos);
  CHECK(rep.find("delta<1.25 75.0000%") != std::string::npos);
}
