// Binds GGUF tensors to ModelWeights. Names follow the checkpoint, with "downstream_head."
// shortened to "head." (see gguf_name_from_torch).
#include "weights.h"

#include <functional>
#include <map>

#include "gguf.h"

namespace mut3r {

LinearW LinearW::rows(int64_t r0, int64_t n) const {
  // WeightType's values are GGML's type ids, so GGUF's row size is the matrix's.
  // Arena planning runs the forward pass on null weights: their views stay null.
  const size_t row = ggml_row_bytes(static_cast<GgmlType>(w.type), w.cols);
  const uint8_t* data = static_cast<const uint8_t*>(w.data);
  return LinearW{kernels::Matrix{w.type, data ? data + size_t(r0) * row : nullptr, n, w.cols},
                 b ? b + r0 : nullptr};
}
namespace {

using TensorLookup = std::function<const GgufTensor*(const std::string& name)>;

struct Binder {
  const TensorLookup& find;
  std::string err;
  size_t bytes = 0;

  const GgufTensor* get(const std::string& name) {
    const GgufTensor* t = find(name);
    if (!t && err.empty()) err = "missing tensor " + name;
    if (t) bytes += t->nbytes;
    return t;
  }
  const float* f32(const std::string& name) {
    const GgufTensor* t = get(name);
    if (!t) return nullptr;
    if (t->type != GgmlType::f32) {
      if (err.empty()) err = "tensor " + name + " must be f32";
      return nullptr;
    }
    return static_cast<const float*>(t->data);
  }
  // A weight as a matrix [shape[0], prod(rest)].
  kernels::Matrix matrix(const std::string& name) {
    kernels::Matrix m;
    const GgufTensor* t = get(name);
    if (!t) return m;
    m.type = static_cast<kernels::WeightType>(t->type);
    m.data = t->data;
    m.rows = t->shape.empty() ? 0 : t->shape[0];
    m.cols = m.rows ? t->numel() / m.rows : 0;
    return m;
  }
  LinearW linear(const std::string& p) {
    LinearW l;
    l.w = matrix(p + ".weight");
    l.b = f32(p + ".bias");
    return l;
  }
  NormW norm(const std::string& p) { return NormW{f32(p + ".weight"), f32(p + ".bias")}; }
  MlpW mlp(const std::string& p) { return MlpW{linear(p + ".fc1"), linear(p + ".fc2")}; }
  AttnW attn(const std::string& p) { return AttnW{linear(p + ".qkv"), linear(p + ".proj")}; }
  DecBlockW dec_block(const std::string& p) {
    DecBlockW b;
    b.norm1 = norm(p + ".norm1");
    b.norm2 = norm(p + ".norm2");
    b.norm3 = norm(p + ".norm3");
    b.norm_y = norm(p + ".norm_y");
    b.attn = attn(p + ".attn");
    b.cross.q = linear(p + ".cross_attn.projq");
    b.cross.k = linear(p + ".cross_attn.projk");
    b.cross.v = linear(p + ".cross_attn.projv");
    b.cross.proj = linear(p + ".cross_attn.proj");
    b.mlp = mlp(p + ".mlp");
    return b;
  }
  ConvW conv(const std::string& p, bool has_bias) {
    ConvW c;
    c.w = matrix(p + ".weight");
    c.b = has_bias ? f32(p + ".bias") : nullptr;
    const GgufTensor* t = find(p + ".weight");
    if (t && t->shape.size() == 4) {  // [out, in, k, k]; Q8_0 tap-major [out, k, k, in]
      const bool tap_major = t->type == GgmlType::q8_0;
      c.c_out = int(t->shape[0]);
      c.c_in = int(t->shape[tap_major ? 3 : 1]);
      c.k = int(t->shape[tap_major ? 1 : 2]);
    }
    return c;
  }
  ConvTW convt(const std::string& p) {
    ConvTW c;
    c.w = f32(p + ".weight");
    c.b = f32(p + ".bias");
    const GgufTensor* t = find(p + ".weight");
    if (t && t->shape.size() == 4) {
      c.c_in = int(t->shape[0]);
      c.c_out = int(t->shape[1]);
      c.k = int(t->shape[2]);
    }
    return c;
  }
  RcuW rcu(const std::string& p) { return RcuW{conv(p + ".conv1", true), conv(p + ".conv2", true)}; }
  DptW dpt(const std::string& p) {
    DptW d;
    d.post0_conv = conv(p + ".act_postprocess.0.0", true);
    d.post0_up = convt(p + ".act_postprocess.0.1");
    d.post1_conv = conv(p + ".act_postprocess.1.0", true);
    d.post1_up = convt(p + ".act_postprocess.1.1");
    d.post2_conv = conv(p + ".act_postprocess.2.0", true);
    d.post3_conv = conv(p + ".act_postprocess.3.0", true);
    d.post3_down = conv(p + ".act_postprocess.3.1", true);
    for (int i = 0; i < 4; i++) {
      d.layer_rn[i] = conv(p + ".scratch.layer" + std::to_string(i + 1) + "_rn", false);
      const std::string r = p + ".scratch.refinenet" + std::to_string(i + 1);
      if (i != 3) d.refine[i].rcu1 = rcu(r + ".resConfUnit1");
      d.refine[i].rcu2 = rcu(r + ".resConfUnit2");
      d.refine[i].out_conv = conv(r + ".out_conv", true);
    }
    d.head0 = conv(p + ".head.0", true);
    d.head2 = conv(p + ".head.2", true);
    d.head4 = conv(p + ".head.4", true);
    return d;
  }
};

Status bind_from(const TensorLookup& find, const ModelConfig& cfg, ModelWeights* w,
                 std::string* err) {
  Binder b{find, {}, 0};
  *w = ModelWeights();
  w->patch_embed = b.linear("patch_embed.proj");
  for (int l = 0; l < cfg.enc_depth; l++) {
    const std::string p = "enc_blocks." + std::to_string(l);
    EncBlockW e;
    e.norm1 = b.norm(p + ".norm1");
    e.norm2 = b.norm(p + ".norm2");
    e.attn = b.attn(p + ".attn");
    e.mlp = b.mlp(p + ".mlp");
    w->enc.push_back(e);
  }
  w->enc_norm = b.norm("enc_norm");
  w->decoder_embed = b.linear("decoder_embed");
  for (int l = 0; l < cfg.dec_depth; l++) {
    w->dec.push_back(b.dec_block("dec_blocks." + std::to_string(l)));
    w->dec_state.push_back(b.dec_block("dec_blocks_state." + std::to_string(l)));
  }
  w->dec_norm = b.norm("dec_norm");
  w->dec_norm_state = b.norm("dec_norm_state");
  w->pose_token = b.f32("pose_token");
  w->register_tokens = b.f32("register_tokens.weight");
  w->decoder_embed_state = b.linear("decoder_embed_state");
  w->mem_init = b.f32("pose_retriever.mem");
  w->mem_masked_token = b.f32("pose_retriever.masked_token");
  w->proj_q = b.linear("pose_retriever.proj_q");
  for (int l = 0; l < cfg.mem_depth; l++) {
    w->mem_write.push_back(b.dec_block("pose_retriever.write_blocks." + std::to_string(l)));
    w->mem_read.push_back(b.dec_block("pose_retriever.read_blocks." + std::to_string(l)));
  }
  w->pose_head = b.mlp("head.pose_head.mlp");
  for (int l = 0; l < cfg.final_transform_blocks; l++) {
    const std::string p = "head.final_transform." + std::to_string(l);
    CondBlockW c;
    c.norm1 = ModLnW{b.norm(p + ".norm1.norm"), b.linear(p + ".norm1.mlp.1")};
    c.norm2 = ModLnW{b.norm(p + ".norm2.norm"), b.linear(p + ".norm2.mlp.1")};
    c.attn = b.attn(p + ".attn");
    c.mlp = b.mlp(p + ".mlp");
    w->final_transform.push_back(c);
  }
  if (cfg.head_type == HeadType::linear) {
    w->lin_self = b.mlp("head.proj");
    w->lin_cross = b.mlp("head.cross_proj");
    w->lin_rgb = b.mlp("head.rgb_proj");
  } else {
    w->dpt_self = b.dpt("head.dpt_self");
    w->dpt_cross = b.dpt("head.dpt_cross");
    w->dpt_rgb = b.dpt("head.dpt_rgb");
  }
  w->bytes = b.bytes;
  if (!b.err.empty()) {
    if (err) *err = b.err;
    return Status::model_mismatch;
  }
  return Status::ok;
}

}  // namespace

Status bind_weights(const GgufFile& f, const ModelConfig& cfg, ModelWeights* w, std::string* err) {
  return bind_from([&f](const std::string& name) { return f.tensor(name); }, cfg, w, err);
}

Status bind_weight_shapes(const ModelConfig& cfg, ModelWeights* w, std::string* err) {
  std::map<std::string, GgufTensor> shapes;
  for (const TensorSpec& spec : expected_tensors(cfg)) {
    GgufTensor& t = shapes[spec.name];
    t.name = spec.name;
    // Matrices and convolutions as Q8_0, whose int8 path needs arena scratch (f32 and f16
    // need none): the plan is then an upper bound for every file of the architecture.
    t.type = spec.use == TensorUse::param ? GgmlType::f32 : GgmlType::q8_0;
    t.shape = stored_shape(spec, t.type);
  }
  const TensorLookup find = [&shapes](const std::string& name) -> const GgufTensor* {
    auto it = shapes.find(name);
    return it == shapes.end() ? nullptr : &it->second;
  };
  return bind_from(find, cfg, w, err);
}

}  // namespace mut3r
