// CUT3R checkpoint -> GGUF. See convert.h.
#include "convert.h"
#include "error_text.h"

#include <sys/types.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <deque>
#include <fnmatch.h>
#include <map>

#include "kernels.h"

namespace mut3r {

namespace {

std::string file_stem(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  std::string base = slash == std::string::npos ? path : path.substr(slash + 1);
  const size_t dot = base.find_last_of('.');
  if (dot != std::string::npos && dot > 0) base = base.substr(0, dot);
  return base.empty() ? "cut3r" : base;
}

}  // namespace

std::string describe_config(const ModelConfig& c) {
  std::string s;
  s += "encoder " + std::to_string(c.enc_dim) + "x" + std::to_string(c.enc_depth) + " (" +
       std::to_string(c.enc_heads) + " heads), decoder " + std::to_string(c.dec_dim) + "x" +
       std::to_string(c.dec_depth) + " (" + std::to_string(c.dec_heads) + " heads; state " +
       std::to_string(c.state_heads) + " heads), state " + std::to_string(c.state_size) +
       " tokens (pos width " + std::to_string(c.state_pos_width) + "), memory " +
       std::to_string(c.mem_size) + "x" + std::to_string(c.mem_dim) + " (" +
       std::to_string(c.mem_heads) + " heads, " + std::to_string(c.mem_depth) + "+" +
       std::to_string(c.mem_depth) + " blocks)\n";
  s += "patch " + std::to_string(c.patch_size) + ", RoPE base " + std::to_string(int(c.rope_base)) +
       ", mlp ratio " + std::to_string(c.mlp_ratio) + ", train size " +
       std::to_string(c.train_size) + ", head ";
  if (c.head_type == HeadType::dpt) {
    s += "dpt (feature " + std::to_string(c.dpt_feature_dim) + ", last " +
         std::to_string(c.dpt_last_dim) + ", layers " + std::to_string(c.dpt_layer_dims[0]) + "/" +
         std::to_string(c.dpt_layer_dims[1]) + "/" + std::to_string(c.dpt_layer_dims[2]) + "/" +
         std::to_string(c.dpt_layer_dims[3]) + ")";
  } else {
    s += "linear (hidden " + std::to_string(c.linear_hidden) + ")";
  }
  s += ", pose MLP hidden " + std::to_string(c.pose_mlp_hidden) + ", final_transform " +
       std::to_string(c.final_transform_blocks) + " blocks x " +
       std::to_string(c.final_transform_heads) + " heads";
  return s;
}

Status plan_conversion(const std::vector<CheckpointTensorInfo>& tensors,
                       const std::string& constructor, ConversionPlan* plan, std::string* err) {
  std::map<std::string, size_t> index;
  for (size_t i = 0; i < tensors.size(); ++i)
    if (!index.emplace(tensors[i].name, i).second) {
      set_err(err, "tensor '" + tensors[i].name + "' appears twice in the checkpoint");
      return Status::model_mismatch;
    }
  const ShapeLookup lookup = [&](const std::string& name, std::vector<int64_t>* shape) {
    const auto it = index.find(name);
    if (it == index.end()) return false;
    *shape = tensors[it->second].shape;
    return true;
  };
  ConversionPlan p;
  std::string e;
  if (!derive_config(lookup, constructor, &p.cfg, &e)) {
    set_err(err, e);
    // derive_config's messages say what kind of problem it is.
    auto starts = [&](const char* prefix) {
      return e.compare(0, std::strlen(prefix), prefix) == 0;
    };
    if (starts("unsupported") || starts("unknown constructor")) return Status::unsupported;
    if (starts("cannot parse") || starts("the checkpoint has no constructor"))
      return Status::format_error;
    return Status::model_mismatch;
  }
  int ray_depth = 0;
  while (ray_depth < 1024 &&
         index.count("enc_blocks_ray_map." + std::to_string(ray_depth) + ".attn.qkv.weight"))
    ++ray_depth;

  const std::vector<TensorSpec> want = expected_tensors(p.cfg);
  const std::vector<TensorSpec> unused = unused_tensors(p.cfg, ray_depth);
  std::map<std::string, const TensorSpec*> want_by_name, unused_by_name;
  for (const TensorSpec& s : want) want_by_name[s.name] = &s;
  for (const TensorSpec& s : unused) unused_by_name[s.name] = &s;

  std::map<std::string, size_t> found;  // gguf name -> checkpoint index
  for (size_t i = 0; i < tensors.size(); ++i) {
    const CheckpointTensorInfo& t = tensors[i];
    const std::string g = gguf_name_from_torch(t.name);
    const TensorSpec* spec = nullptr;
    if (g.empty()) {
      const auto it = unused_by_name.find(t.name);
      if (it != unused_by_name.end()) spec = it->second;
    } else {
      const auto it = want_by_name.find(g);
      if (it != want_by_name.end()) spec = it->second;
    }
    if (!spec) {
      set_err(err, "unexpected tensor '" + t.name + "' " + shape_str(t.shape) +
                       " in the checkpoint: not part of the CUT3R model described by its "
                       "constructor and shapes");
      return Status::model_mismatch;
    }
    if (t.shape != spec->shape) {
      set_err(err, "tensor '" + t.name + "' has shape " + shape_str(t.shape) + ", expected " +
                       shape_str(spec->shape));
      return Status::model_mismatch;
    }
    if (g.empty())
      p.unused.push_back(t.name);
    else
      found[g] = i;
  }
  for (const TensorSpec& s : want) {
    const auto it = found.find(s.name);
    if (it == found.end()) {
      set_err(err, "missing tensor '" + torch_name_from_gguf(s.name) + "' (expected shape " +
                       shape_str(s.shape) + ")");
      return Status::model_mismatch;
    }
    p.tensors.push_back(
        ConversionPlan::Entry{s.name, tensors[it->second].name, s.shape, it->second, s.use});
  }
  *plan = std::move(p);
  return Status::ok;
}

// ---------------------------------------------------------------------------------------------
// Storage policy

std::vector<std::string> default_keep_patterns() {
  return {"patch_embed.*",         "head.proj.fc2.*",          "head.cross_proj.fc2.*",
          "head.rgb_proj.fc2.*",   "head.pose_head.mlp.fc2.*", "head.dpt_*.head.4.*"};
}

std::vector<std::string> effective_keep_patterns(const ConvertOptions& opt) {
  return opt.keep_given ? opt.keep : default_keep_patterns();
}

namespace {

// "GLOB" or "GLOB=TYPE" -> glob, and the type (f32 when `forced` is false: one step up).
void split_keep(const std::string& p, std::string* glob, bool* forced, GgmlType* type) {
  const size_t eq = p.rfind('=');
  *forced = false;
  *glob = p;
  if (eq == std::string::npos) return;
  const std::string t = p.substr(eq + 1);
  if (t == "f32" || t == "f16") {
    *forced = true;
    *type = t == "f32" ? GgmlType::f32 : GgmlType::f16;
    *glob = p.substr(0, eq);
  }
}

GgmlType more_precise(GgmlType t) { return t == GgmlType::q8_0 ? GgmlType::f16 : GgmlType::f32; }

void setup_policy_metadata(const ConvertOptions& opt, GgufWriter* w) {
  // ggml's general.file_type: 0 all f32, 1 mostly f16, 7 mostly q8_0.
  const uint32_t ftype = opt.type == GgmlType::q8_0 ? 7 : opt.type == GgmlType::f16 ? 1 : 0;
  w->set_u32("general.file_type", ftype);
  if (opt.type == GgmlType::q8_0) w->set_u32("general.quantization_version", 2);
  w->set_str("cut3r.weight_type", ggml_type_name(opt.type));
  std::string keep;
  for (const std::string& k : effective_keep_patterns(opt)) keep += (keep.empty() ? "" : ",") + k;
  w->set_str("cut3r.weight_keep", keep);
}

size_t stored_bytes(const std::vector<int64_t>& shape, GgmlType type) {
  if (shape.empty()) return ggml_row_bytes(type, 1);
  size_t rows = 1;
  for (size_t i = 0; i + 1 < shape.size(); i++) rows *= size_t(shape[i]);
  return rows * ggml_row_bytes(type, shape.back());
}
size_t stored_bytes(const TensorSpec& spec, GgmlType type) {
  return stored_bytes(stored_shape(spec, type), type);
}

}  // namespace

Status check_keep_patterns(const std::vector<std::string>& keep, std::string* err) {
  for (const std::string& p : keep) {
    std::string glob;
    bool forced;
    GgmlType t = GgmlType::f32;
    split_keep(p, &glob, &forced, &t);
    const size_t eq = p.rfind('=');
    if (!forced && eq != std::string::npos) {
      set_err(err, "keep pattern '" + p + "': type '" + p.substr(eq + 1) +
                       "' is not f32 or f16 (kept tensors are never stored below f16)");
      return Status::invalid_argument;
    }
    if (glob.empty()) {
      set_err(err, "empty keep pattern in '" + p + "'");
      return Status::invalid_argument;
    }
  }
  return Status::ok;
}

GgmlType storage_type(const TensorSpec& spec, const ConvertOptions& opt) {
  if (spec.use == TensorUse::param || opt.type == GgmlType::f32) return GgmlType::f32;
  // Convolutions: Q8_0 with --type q8_0 (the int8 path), else f32, the operand of the f32
  // kernel (f16 weights would take the slow converting path).
  const bool conv = spec.use == TensorUse::conv;
  if (conv && opt.type != GgmlType::q8_0) return GgmlType::f32;
  for (const std::string& p : effective_keep_patterns(opt)) {
    std::string glob;
    bool forced;
    GgmlType t = GgmlType::f32;
    split_keep(p, &glob, &forced, &t);
    if (fnmatch(glob.c_str(), spec.name.c_str(), 0) == 0)
      return forced ? t : conv ? GgmlType::f32 : more_precise(opt.type);
  }
  // Tap-major blocks: 32 input channels at one tap. A 1x1 convolution with fewer than
  // kQ8Conv1x1MinOutputs outputs (the DPT heads' last, 4) runs faster on the f32 kernel's
  // few-output path than on the int8 one (bench_kernels --only conv, head.4), so it stays f32
  // even with --keep none.
  if (conv) {
    if (spec.shape.size() != 4 || spec.shape[1] % 32 != 0) return GgmlType::f32;
    const bool few_out_1x1 = spec.shape[2] == 1 && spec.shape[3] == 1 && spec.shape[0] < kQ8Conv1x1MinOutputs;
    return few_out_1x1 ? GgmlType::f32 : GgmlType::q8_0;
  }
  if (opt.type == GgmlType::q8_0 && (spec.shape.empty() || spec.shape.back() % 32 != 0))
    return GgmlType::f16;  // rows do not split into blocks of 32
  return opt.type;
}

void encode_tensor(const float* x, const TensorSpec& spec, GgmlType type,
                   std::vector<uint8_t>* out) {
  const std::vector<int64_t>& shape = spec.shape;
  size_t n = 1;
  for (int64_t d : shape) n *= size_t(d);
  std::vector<float> tap_major;
  if (stored_shape(spec, type) != shape) {  // [out, in, k, k] -> [out, k, k, in]
    const int64_t O = shape[0], I = shape[1], KK = shape[2] * shape[3];
    tap_major.resize(n);
    for (int64_t o = 0; o < O; o++)
      for (int64_t i = 0; i < I; i++)
        for (int64_t t = 0; t < KK; t++) tap_major[size_t((o * KK + t) * I + i)] = x[(o * I + i) * KK + t];
    x = tap_major.data();
  }
  out->assign(stored_bytes(spec, type), 0);
  switch (type) {
    case GgmlType::f32:
      std::memcpy(out->data(), x, n * sizeof(float));
      break;
    case GgmlType::f16:
      kernels::encode_f16(x, int64_t(n), reinterpret_cast<uint16_t*>(out->data()));
      break;
    case GgmlType::q8_0:
      kernels::encode_q8_0(x, int64_t(n), out->data());
      break;
  }
}

Status convert_checkpoint(const PthCheckpoint& ckpt, const std::string& out_path,
                          const ConvertOptions& opt, std::string* err, std::string* log) {
  Status s = check_keep_patterns(effective_keep_patterns(opt), err);
  if (s != Status::ok) return s;
  const std::string ctor = opt.constructor.empty() ? ckpt.constructor() : opt.constructor;
  std::string lg;
  lg += "constructor: " + (ctor.empty() ? std::string("(none)") : ctor) + "\n";

  std::vector<CheckpointTensorInfo> infos;
  infos.reserve(ckpt.tensors.size());
  for (const PthTensor& t : ckpt.tensors) infos.push_back(CheckpointTensorInfo{t.name, t.shape});
  ConversionPlan plan;
  s = plan_conversion(infos, ctor, &plan, err);
  if (s != Status::ok) {
    if (log) *log = lg;
    return s;
  }
  lg += "config: " + describe_config(plan.cfg) + "\n";

  GgufWriter w;
  config_to_gguf(plan.cfg, &w);
  w.set_str("general.name", opt.name.empty() ? file_stem(out_path) : opt.name);
  setup_policy_metadata(opt, &w);
  std::deque<std::vector<uint8_t>> owned;  // tensors that needed a conversion or a gather
  std::vector<float> values;
  GgmlTypeTally tally;
  size_t copies = 0;
  for (const ConversionPlan::Entry& e : plan.tensors) {
    const PthTensor& t = ckpt.tensors[e.source];
    const GgmlType type = storage_type(TensorSpec{e.gguf_name, e.shape, e.use}, opt);
    const void* data = ckpt.f32_bytes(t);  // stored f32 and contiguous: written in place
    size_t nbytes = size_t(t.numel()) * 4;
    if (!data || type != GgmlType::f32) {
      // Encoded from the record in place only where it is aligned for floats (a record's
      // start in the archive need not be): else read value by value into `values`.
      const float* x = reinterpret_cast<uintptr_t>(data) % alignof(float) == 0 ? static_cast<const float*>(data) : nullptr;
      if (!x) {
        std::string e2;
        s = ckpt.to_f32(t, &values, &e2);
        if (s != Status::ok) {
          set_err(err, e2);
          if (log) *log = lg;
          return s;
        }
        x = values.data();
      }
      owned.emplace_back();
      encode_tensor(x, TensorSpec{e.gguf_name, e.shape, e.use}, type, &owned.back());
      data = owned.back().data();
      nbytes = owned.back().size();
      ++copies;
    }
    w.add_tensor(e.gguf_name, type, stored_shape(TensorSpec{e.gguf_name, e.shape, e.use}, type),
                 data, nbytes);
    tally.add(type, nbytes);
  }
  s = w.write(out_path, err);
  if (s != Status::ok) {
    if (log) *log = lg;
    return s;
  }
  lg += "wrote " + std::to_string(plan.tensors.size()) + " tensors (" + tally.str();
  if (copies) lg += "; " + std::to_string(copies) + " converted or gathered";
  lg += "), skipped " + std::to_string(plan.unused.size()) + " unused, to " + out_path + "\n";
  if (log) *log = lg;
  return Status::ok;
}

Status convert_checkpoint(const std::string& in_path, const std::string& out_path,
                          const ConvertOptions& opt, std::string* err, std::string* log) {
  const Status sk = check_keep_patterns(effective_keep_patterns(opt), err);
  if (sk != Status::ok) return sk;
  PthCheckpoint ckpt;
  const Status s = ckpt.open(in_path, err);
  if (s != Status::ok) return s;
  return convert_checkpoint(ckpt, out_path, opt, err, log);
}

// ---------------------------------------------------------------------------------------------
// Seeded random models.
//
// Each tensor has its own generator, seeded from the model seed and the tensor's GGUF name, so
// a tensor's values do not depend on the order or presence of the others. The generator is
// xoshiro256** seeded through splitmix64; normal deviates come from the Box-Muller transform in
// double precision, rounded to float. Everything is specified here (no std::*_distribution,
// whose output differs between standard libraries); only libm's log / sin / cos could, in
// principle, change a last bit on another platform.
//
// The distributions aim at a trained network's scale, so activations stay finite and O(1)
// through every depth (N(m, s^2) is a normal with mean m and standard deviation s):
//   LayerNorm weights (the rank-1 ".weight" tensors)     1 + N(0, 0.02^2)
//   every bias                                           N(0, 0.02^2)
//   Linear weights [out, in]                             N(0, (0.5 / sqrt(in))^2)
//   Conv2d weights [out, in, k, k]                       N(0, 1 / (in * k * k))
//   ConvTranspose weights [in, out, k, k] (k = stride)   N(0, 1 / in): each output sums in terms
//   register_tokens.weight, pose_retriever.mem           N(0, 1): the initial state and memory
//   pose_token, pose_retriever.masked_token              N(0, 0.02^2)

namespace {

struct RandomPreset {
  const char* name;
  const char* constructor;
  HeadType head;
  int enc_dim, enc_depth, dec_dim, dec_depth, state_size, mem_size;
  int dpt_feature, dpt_last, dpt_layers[4];
};

// The released constructor strings, verbatim from CUT3R's config/linear_224_fixed_16.yaml and
// config/dpt_512_vary_4_64.yaml.
const char* const kCtor224 =
    "ARCroco3DStereo(ARCroco3DStereoConfig(freeze='encoder', state_size=768, state_pe='2d', "
    "pos_embed='RoPE100', rgb_head=True, pose_head=True,  img_size=(224, 224), "
    "head_type='linear', output_mode='pts3d+pose', depth_mode=('exp', -inf, inf), "
    "conf_mode=('exp', 1, inf), pose_mode=('exp', -inf, inf), enc_embed_dim=1024, enc_depth=24, "
    "enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12))";
const char* const kCtor512 =
    "ARCroco3DStereo(ARCroco3DStereoConfig(freeze='encoder', state_size=768, state_pe='2d', "
    "pos_embed='RoPE100', rgb_head=True, pose_head=True, patch_embed_cls='ManyAR_PatchEmbed', "
    "img_size=(512, 512), head_type='dpt', output_mode='pts3d+pose', depth_mode=('exp', -inf, "
    "inf), conf_mode=('exp', 1, inf), pose_mode=('exp', -inf, inf), enc_embed_dim=1024, "
    "enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12, "
    "landscape_only=False))";
// The small versions: same structure and head widths (encoder 64, image stream 64, state
// stream 48, retriever 128), every other size reduced.
const char* const kCtorMini224 =
    "ARCroco3DStereo(ARCroco3DStereoConfig(freeze='encoder', state_size=256, local_mem_size=64, "
    "state_pe='2d', pos_embed='RoPE100', rgb_head=True, pose_head=True, img_size=(224, 224), "
    "head_type='linear', output_mode='pts3d+pose', depth_mode=('exp', -inf, inf), "
    "conf_mode=('exp', 1, inf), pose_mode=('exp', -inf, inf), enc_embed_dim=256, enc_depth=6, "
    "enc_num_heads=4, dec_embed_dim=192, dec_depth=4, dec_num_heads=3, state_dec_num_heads=4))";
const char* const kCtorMini512 =
    "ARCroco3DStereo(ARCroco3DStereoConfig(freeze='encoder', state_size=256, local_mem_size=64, "
    "state_pe='2d', pos_embed='RoPE100', rgb_head=True, pose_head=True, "
    "patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), head_type='dpt', "
    "output_mode='pts3d+pose', depth_mode=('exp', -inf, inf), conf_mode=('exp', 1, inf), "
    "pose_mode=('exp', -inf, inf), enc_embed_dim=256, enc_depth=6, enc_num_heads=4, "
    "dec_embed_dim=192, dec_depth=4, dec_num_heads=3, state_dec_num_heads=4, "
    "landscape_only=False))";

const RandomPreset kPresets[] = {
    {"cut3r-224-linear", kCtor224, HeadType::linear, 1024, 24, 768, 12, 768, 256, 0, 0, {0, 0, 0, 0}},
    {"cut3r-512-dpt", kCtor512, HeadType::dpt, 1024, 24, 768, 12, 768, 256, 256, 128,
     {96, 192, 384, 768}},
    {"cut3r-mini-224-linear", kCtorMini224, HeadType::linear, 256, 6, 192, 4, 256, 64, 0, 0,
     {0, 0, 0, 0}},
    {"cut3r-mini-512-dpt", kCtorMini512, HeadType::dpt, 256, 6, 192, 4, 256, 64, 64, 32,
     {24, 48, 96, 192}},
};

const RandomPreset* find_preset(const std::string& name) {
  for (const RandomPreset& p : kPresets)
    if (name == p.name) return &p;
  return nullptr;
}

std::string preset_list() {
  std::string s;
  for (const RandomPreset& p : kPresets) s += std::string(s.empty() ? "" : ", ") + p.name;
  return s;
}

uint64_t splitmix64(uint64_t* state) {
  uint64_t z = (*state += 0x9E3779B97F4A7C15ull);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

uint64_t fnv1a64(const std::string& s) {
  uint64_t h = 0xCBF29CE484222325ull;
  for (unsigned char c : s) h = (h ^ c) * 0x100000001B3ull;
  return h;
}

class Xoshiro256 {
 public:
  explicit Xoshiro256(uint64_t seed) {
    for (uint64_t& w : s_) w = splitmix64(&seed);
  }
  uint64_t next() {
    const uint64_t r = rotl(s_[1] * 5, 7) * 9;
    const uint64_t t = s_[1] << 17;
    s_[2] ^= s_[0];
    s_[3] ^= s_[1];
    s_[1] ^= s_[2];
    s_[0] ^= s_[3];
    s_[2] ^= t;
    s_[3] = rotl(s_[3], 45);
    return r;
  }
  // Uniform in (0, 1]: 53 random bits.
  double uniform() { return double((next() >> 11) + 1) * 0x1.0p-53; }

 private:
  static uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }
  uint64_t s_[4];
};

// out[i] = mean + stddev * N(0, 1), Box-Muller pairs.
void fill_normal(Xoshiro256* rng, double mean, double stddev, float* out, size_t n) {
  constexpr double kTwoPi = 6.283185307179586476925286766559;
  for (size_t i = 0; i < n; i += 2) {
    const double r = std::sqrt(-2.0 * std::log(rng->uniform()));
    const double a = kTwoPi * rng->uniform();
    out[i] = float(mean + stddev * r * std::cos(a));
    if (i + 1 < n) out[i + 1] = float(mean + stddev * r * std::sin(a));
  }
}

bool ends_with(const std::string& s, const char* suffix) {
  const size_t n = std::strlen(suffix);
  return s.size() >= n && s.compare(s.size() - n, n, suffix) == 0;
}

// The rule of the comment above, for one tensor.
void random_tensor(const std::string& name, const std::vector<int64_t>& shape, uint64_t seed,
                   float* out, size_t n) {
  uint64_t mix = seed;
  Xoshiro256 rng(splitmix64(&mix) ^ fnv1a64(name));
  double mean = 0.0, sd = 0.02;
  if (ends_with(name, ".bias")) {
    sd = 0.02;
  } else if (name == "register_tokens.weight" || name == "pose_retriever.mem") {
    sd = 1.0;
  } else if (name == "pose_token" || name == "pose_retriever.masked_token") {
    sd = 0.02;
  } else if (shape.size() == 1) {  // LayerNorm weight
    mean = 1.0;
    sd = 0.02;
  } else if (shape.size() == 2) {  // Linear [out, in]
    sd = 0.5 / std::sqrt(double(shape[1]));
  } else if (shape.size() == 4) {
    const bool transposed = name.find(".act_postprocess.") != std::string::npos &&
                            ends_with(name, ".1.weight") &&
                            (name.find(".act_postprocess.0.") != std::string::npos ||
                             name.find(".act_postprocess.1.") != std::string::npos);
    const double fan_in =
        transposed ? double(shape[0]) : double(shape[1]) * double(shape[2]) * double(shape[3]);
    sd = 1.0 / std::sqrt(fan_in);
  }
  fill_normal(&rng, mean, sd, out, n);
}

size_t numel_of(const std::vector<int64_t>& shape) {
  size_t n = 1;
  for (int64_t d : shape) n *= size_t(d);
  return n;
}

// Reads the alignment the writer used back from the file.
uint64_t file_alignment(const GgufFile& f) {
  const GgufValue* v = f.value("general.alignment");
  return v && v->kind == GgufValue::u32 && v->u ? v->u : 32;
}

}  // namespace

std::vector<std::string> random_model_presets() {
  std::vector<std::string> v;
  for (const RandomPreset& p : kPresets) v.push_back(p.name);
  return v;
}

Status random_model_checkpoint(const std::string& preset, std::string* constructor,
                               std::vector<CheckpointTensorInfo>* tensors, std::string* err) {
  const RandomPreset* p = find_preset(preset);
  if (!p) {
    set_err(err, "unknown preset '" + preset + "' (expected one of: " + preset_list() + ")");
    return Status::invalid_argument;
  }
  // The dimensions expected_tensors() reads; head counts are the constructor's business.
  ModelConfig c;
  c.patch_size = 16;
  c.mlp_ratio = 4;
  c.enc_dim = p->enc_dim;
  c.enc_depth = p->enc_depth;
  c.dec_dim = p->dec_dim;
  c.dec_depth = p->dec_depth;
  c.state_size = p->state_size;
  c.mem_size = p->mem_size;
  c.mem_dim = 2 * p->dec_dim;
  c.mem_depth = 2;
  c.head_type = p->head;
  c.final_transform_blocks = 2;
  c.pose_mlp_hidden = 4 * p->dec_dim;
  c.linear_hidden = 4 * p->dec_dim;
  c.dpt_feature_dim = p->dpt_feature;
  c.dpt_last_dim = p->dpt_last;
  for (int i = 0; i < 4; ++i) c.dpt_layer_dims[i] = p->dpt_layers[i];
  tensors->clear();
  for (const TensorSpec& t : expected_tensors(c))
    tensors->push_back(CheckpointTensorInfo{torch_name_from_gguf(t.name), t.shape});
  *constructor = p->constructor;
  return Status::ok;
}

namespace {

Status random_plan(const std::string& preset, const std::string& ctor_override,
                   ConversionPlan* plan, std::string* used_ctor, std::string* err) {
  std::string ctor;
  std::vector<CheckpointTensorInfo> infos;
  Status s = random_model_checkpoint(preset, &ctor, &infos, err);
  if (s != Status::ok) return s;
  if (!ctor_override.empty()) ctor = ctor_override;
  if (used_ctor) *used_ctor = ctor;
  return plan_conversion(infos, ctor, plan, err);
}

}  // namespace

Status random_model_config(const std::string& preset, ModelConfig* cfg, std::string* err,
                           ConversionPlan* plan) {
  ConversionPlan p;
  const Status s = random_plan(preset, "", &p, nullptr, err);
  if (s != Status::ok) return s;
  *cfg = p.cfg;
  if (plan) *plan = std::move(p);
  return Status::ok;
}

// The writer needs every tensor's bytes when write() is called. To keep one tensor in memory
// instead of the model, the file is written twice: first by GgufWriter with all tensors
// pointing at one zero buffer (this lays out the header and the aligned data section), then
// the data section is overwritten in place, tensor by tensor, as each is generated. Both
// passes go to out_path + ".rand", renamed to out_path at the end.
Status write_random_model(const std::string& preset, const std::string& out_path, uint64_t seed,
                          const ConvertOptions& opt, std::string* err, std::string* log) {
  Status s = check_keep_patterns(effective_keep_patterns(opt), err);
  if (s != Status::ok) return s;
  std::string lg = "preset: " + preset + ", seed " + std::to_string(seed) + "\n";
  ConversionPlan plan;
  std::string ctor;
  s = random_plan(preset, opt.constructor, &plan, &ctor, err);
  if (s != Status::ok) {
    if (log) *log = lg;
    return s;
  }
  lg += "constructor: " + ctor + "\n";
  lg += "config: " + describe_config(plan.cfg) + "\n";

  std::vector<GgmlType> types;
  size_t max_numel = 0;
  GgmlTypeTally tally;
  for (const ConversionPlan::Entry& e : plan.tensors) {
    types.push_back(storage_type(TensorSpec{e.gguf_name, e.shape, e.use}, opt));
    max_numel = std::max(max_numel, numel_of(e.shape));
    tally.add(types.back(), stored_bytes(TensorSpec{e.gguf_name, e.shape, e.use}, types.back()));
  }
  std::vector<float> buf(max_numel, 0.0f);  // f32 is the largest encoding: also the zero bytes
  std::vector<uint8_t> encoded;

  const std::string tmp = out_path + ".rand";
  {
    GgufWriter w;
    config_to_gguf(plan.cfg, &w);
    w.set_str("general.name", opt.name.empty() ? file_stem(out_path) : opt.name);
    w.set_str("cut3r.random_preset", preset);
    w.set_str("cut3r.random_seed", std::to_string(seed));
    setup_policy_metadata(opt, &w);
    for (size_t i = 0; i < plan.tensors.size(); ++i) {
      const ConversionPlan::Entry& e = plan.tensors[i];
      const TensorSpec spec{e.gguf_name, e.shape, e.use};
      w.add_tensor(e.gguf_name, types[i], stored_shape(spec, types[i]), buf.data(),
                   stored_bytes(spec, types[i]));
    }
    s = w.write(tmp, err);
    if (s != Status::ok) {
      if (log) *log = lg;
      return s;
    }
  }
  auto fail_io = [&](const std::string& m) {
    std::remove(tmp.c_str());
    set_err(err, m);
    if (log) *log = lg;
    return Status::io_error;
  };

  // Where the data section starts, and each tensor's offset in it, as the writer laid them out.
  std::vector<uint64_t> offsets;
  uint64_t data_start = 0;
  {
    GgufFile f;
    std::string e;
    if (f.open(tmp, &e) != Status::ok) return fail_io("cannot reopen '" + tmp + "': " + e);
    const std::vector<GgufTensor>& ts = f.tensors();
    if (ts.size() != plan.tensors.size() || ts.empty())
      return fail_io("'" + tmp + "' does not hold the tensors just written");
    const uint64_t align = file_alignment(f);
    const uint8_t* first = static_cast<const uint8_t*>(ts.front().data);
    for (size_t i = 0; i < ts.size(); ++i) {
      if (ts[i].name != plan.tensors[i].gguf_name || ts[i].type != types[i] ||
          ts[i].nbytes != stored_bytes(ts[i].shape, types[i]))
        return fail_io("'" + tmp + "': unexpected layout at tensor '" + ts[i].name + "'");
      offsets.push_back(uint64_t(static_cast<const uint8_t*>(ts[i].data) - first));
    }
    const uint64_t data_bytes =
        offsets.back() + (ts.back().nbytes + align - 1) / align * align;
    if (data_bytes > f.size_bytes())
      return fail_io("'" + tmp + "': data section larger than the file");
    data_start = f.size_bytes() - data_bytes;
  }

  std::FILE* f = std::fopen(tmp.c_str(), "r+b");
  if (!f) return fail_io("cannot open '" + tmp + "': " + std::strerror(errno));
  bool ok = true;
  for (size_t i = 0; ok && i < plan.tensors.size(); ++i) {
    const ConversionPlan::Entry& e = plan.tensors[i];
    const size_t n = numel_of(e.shape);
    random_tensor(e.gguf_name, e.shape, seed, buf.data(), n);
    const uint64_t at = data_start + offsets[i];
    if (uint64_t(off_t(at)) != at || off_t(at) < 0) {
      std::fclose(f);
      return fail_io("'" + tmp + "' is too large for this platform's file offsets");
    }
    encode_tensor(buf.data(), TensorSpec{e.gguf_name, e.shape, e.use}, types[i], &encoded);
    ok = fseeko(f, off_t(at), SEEK_SET) == 0 &&
         std::fwrite(encoded.data(), 1, encoded.size(), f) == encoded.size();
  }
  ok = ok && std::fflush(f) == 0 && fsync(fileno(f)) == 0;
  const int saved = errno;
  ok = std::fclose(f) == 0 && ok;
  if (!ok)
    return fail_io("cannot write '" + tmp + "': " + std::strerror(saved ? saved : EIO));
  if (std::rename(tmp.c_str(), out_path.c_str()) != 0)
    return fail_io("cannot rename '" + tmp + "' to '" + out_path + "': " + std::strerror(errno));
  lg += "wrote " + std::to_string(plan.tensors.size()) + " tensors (" + tally.str() +
        "; random, seed " + std::to_string(seed) + ") to " + out_path + "\n";
  if (log) *log = lg;
  return Status::ok;
}

}  // namespace mut3r
