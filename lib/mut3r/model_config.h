// ModelConfig: every dimension of a CUT3R model, in one place.
//
// A config is derived from a checkpoint's tensor shapes plus the constructor
// string (head counts cannot be read off shapes), written into GGUF metadata
// under "cut3r.", and read back from there by the engine. Nothing in the
// engine hard-codes the released sizes.
#pragma once

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

namespace mut3r {

enum class HeadType : int { linear = 0, dpt = 1 };

struct ModelConfig {
  int patch_size = 16;

  int enc_dim = 0;    // Ce
  int enc_depth = 0;
  int enc_heads = 0;

  int dec_dim = 0;    // Cd
  int dec_depth = 0;  // D
  int dec_heads = 0;  // image-stream decoder heads
  int state_heads = 0;  // state-stream decoder heads (CUT3R default 16)

  int state_size = 0;       // S
  int state_pos_width = 0;  // floor(sqrt(S)), +1 if odd

  int mem_size = 0;   // M (local_mem_size)
  int mem_dim = 0;    // 2 * Cd
  int mem_heads = 0;  // pose retriever heads
  int mem_depth = 0;  // read blocks = write blocks

  int mlp_ratio = 4;  // encoder and decoder blocks (the retriever and head blocks keep 4)
  float rope_base = 100.0f;
  float rope_f0 = 1.0f;
  float ln_eps = 1e-6f;

  HeadType head_type = HeadType::linear;
  int final_transform_blocks = 0;  // ConditionModulationBlocks before the world branch
  int final_transform_heads = 0;
  int pose_mlp_hidden = 0;         // pose_head.mlp.fc1 rows

  // Linear head: MLP hidden width of proj / cross_proj / rgb_proj.
  int linear_hidden = 0;

  // DPT head widths (read from shapes; the released model uses 256 / 128 / 96,192,384,768).
  int dpt_feature_dim = 0;
  int dpt_last_dim = 0;
  int dpt_layer_dims[4] = {0, 0, 0, 0};

  int train_size = 0;  // img_size in the constructor: the default preprocessing long side

  std::string constructor;  // as stored in the checkpoint's args.model

  int dec_head_dim() const { return dec_dim / dec_heads; }
  int state_head_dim() const { return dec_dim / state_heads; }
  int enc_head_dim() const { return enc_dim / enc_heads; }
};

// How the engine reads a tensor, which decides the storage types it accepts.
enum class TensorUse {
  param,   // norms, biases, tokens, positional data, transposed-conv weights: f32 only
  linear,  // a Linear (or patch embedding) weight [out, in...]: f32, f16 or Q8_0
  conv,    // a Conv2d weight [out, in, k, k]: f32, f16 or Q8_0 (f32 takes the fast kernel)
};

// One expected tensor of the image-only streaming model.
struct TensorSpec {
  std::string name;             // GGUF name (see gguf_name_from_torch)
  std::vector<int64_t> shape;   // PyTorch order, outermost first
  TensorUse use = TensorUse::param;
};

// The complete list of tensors the engine needs, with their shapes, for a config.
// Used by the converter (to validate a checkpoint) and by the loader (to validate a GGUF).
std::vector<TensorSpec> expected_tensors(const ModelConfig& cfg);

// Checkpoint name -> GGUF name ("downstream_head." becomes "head." to respect GGUF's 64-byte
// names). Returns "" for tensors image-only inference never uses (ray-map encoder, masked
// tokens, aliased DPT weights, refinenet4.resConfUnit1).
std::string gguf_name_from_torch(const std::string& torch_name);

// Derives a config from a shape lookup (torch names, torch order; returns false if absent)
// and the constructor string. On failure returns false and sets *err naming the tensor or
// constructor argument at fault.
using ShapeLookup = std::function<bool(const std::string& torch_name, std::vector<int64_t>* shape)>;
bool derive_config(const ShapeLookup& shapes, const std::string& constructor, ModelConfig* cfg,
                   std::string* err);

// Checks a config for internal consistency (positive and bounded dims, head widths dividing the
// model widths and divisible by 4 where RoPE applies, state_pos_width and mem_dim rules, mlp
// ratio 4). Used by derive_config and config_from_gguf. On failure sets *err naming the field.
bool validate_config(const ModelConfig& cfg, std::string* err);

// The checkpoint tensors image-only inference never uses, with their expected shapes (torch
// names): ray-map encoder (`ray_enc_depth` blocks), masked tokens, the DPT `scratch.layer_rn.*`
// aliases and `refinenet4.resConfUnit1`. A converter accepts exactly these besides
// expected_tensors().
std::vector<TensorSpec> unused_tensors(const ModelConfig& cfg, int ray_enc_depth);

// Inverse of gguf_name_from_torch for the names of expected_tensors().
std::string torch_name_from_gguf(const std::string& gguf_name);

// The architecture of the released checkpoints: HeadType::linear = cut3r_224_linear_4,
// HeadType::dpt = cut3r_512_dpt_4_64 (training size 224 / 512).
ModelConfig released_model_config(HeadType head);

}  // namespace mut3r
