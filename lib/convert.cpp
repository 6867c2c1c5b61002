// CUT3R checkpoint -> GGUF. See convert.h.
#include "convert.h"

#include <cstring>
#include <deque>
#include <map>

namespace mut3r {

namespace {

void set_err(std::string* err, const std::string& m) {
  if (err) *err = m;
}

std::string shape_str(const std::vector<int64_t>& s) {
  std::string r = "[";
  for (size_t i = 0; i < s.size(); ++i) r += (i ? ", " : "") + std::to_string(s[i]);
  return r + "]";
}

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
        ConversionPlan::Entry{s.name, tensors[it->second].name, s.shape, it->second});
  }
  *plan = std::move(p);
  return Status::ok;
}

Status convert_checkpoint(const PthCheckpoint& ckpt, const std::string& out_path,
                          const ConvertOptions& opt, std::string* err, std::string* log) {
  if (opt.type != GgmlType::f32) {
    set_err(err, std::string("weight type ") + ggml_type_name(opt.type) +
                     " is not supported yet (only f32)");
    return Status::unsupported;
  }
  const std::string ctor = opt.constructor.empty() ? ckpt.constructor() : opt.constructor;
  std::string lg;
  lg += "constructor: " + (ctor.empty() ? std::string("(none)") : ctor) + "\n";

  std::vector<CheckpointTensorInfo> infos;
  infos.reserve(ckpt.tensors.size());
  for (const PthTensor& t : ckpt.tensors) infos.push_back(CheckpointTensorInfo{t.name, t.shape});
  ConversionPlan plan;
  Status s = plan_conversion(infos, ctor, &plan, err);
  if (s != Status::ok) {
    if (log) *log = lg;
    return s;
  }
  lg += "config: " + describe_config(plan.cfg) + "\n";

  GgufWriter w;
  config_to_gguf(plan.cfg, &w);
  w.set_str("general.name", opt.name.empty() ? file_stem(out_path) : opt.name);
  std::deque<std::vector<float>> owned;  // tensors that needed a conversion or a gather
  size_t bytes = 0, copies = 0;
  for (const ConversionPlan::Entry& e : plan.tensors) {
    const PthTensor& t = ckpt.tensors[e.source];
    const size_t nbytes = size_t(t.numel()) * 4;
    const void* data = ckpt.f32_bytes(t);
    if (!data) {
      owned.emplace_back();
      std::string e2;
      s = ckpt.to_f32(t, &owned.back(), &e2);
      if (s != Status::ok) {
        set_err(err, e2);
        if (log) *log = lg;
        return s;
      }
      data = owned.back().data();
      ++copies;
    }
    w.add_tensor(e.gguf_name, GgmlType::f32, e.shape, data, nbytes);
    bytes += nbytes;
  }
  s = w.write(out_path, err);
  if (s != Status::ok) {
    if (log) *log = lg;
    return s;
  }
  lg += "wrote " + std::to_string(plan.tensors.size()) + " tensors (" + std::to_string(bytes) +
        " bytes of f32";
  if (copies) lg += ", " + std::to_string(copies) + " converted or gathered";
  lg += "), skipped " + std::to_string(plan.unused.size()) + " unused, to " + out_path + "\n";
  if (log) *log = lg;
  return Status::ok;
}

Status convert_checkpoint(const std::string& in_path, const std::string& out_path,
                          const ConvertOptions& opt, std::string* err, std::string* log) {
  if (opt.type != GgmlType::f32) {
    set_err(err, std::string("weight type ") + ggml_type_name(opt.type) +
                     " is not supported yet (only f32)");
    return Status::unsupported;
  }
  PthCheckpoint ckpt;
  const Status s = ckpt.open(in_path, err);
  if (s != Status::ok) return s;
  return convert_checkpoint(ckpt, out_path, opt, err, log);
}

}  // namespace mut3r
