// ModelWeights: typed views of the (mmap'd, immutable) GGUF tensors, bound once at load.
// The tensor names and shapes are checked before binding by validate_tensors().
#pragma once

#include <string>
#include <vector>

#include "kernels.h"
#include "mut3r/model_config.h"
#include "mut3r/status.h"

namespace mut3r {

class GgufFile;

struct LinearW {
  kernels::Matrix w;           // [out, in]
  const float* b = nullptr;    // [out] or null
  int64_t out() const { return w.rows; }
  int64_t in() const { return w.cols; }
  // Outputs [r0, r0 + n) alone: those rows of the matrix and of the bias (a view, no copy).
  LinearW rows(int64_t r0, int64_t n) const;
};
struct NormW {
  const float* w = nullptr;
  const float* b = nullptr;
};
struct AttnW {      // self-attention: fused qkv, output projection
  LinearW qkv, proj;
};
struct CrossAttnW {
  LinearW q, k, v, proj;
};
struct MlpW {
  LinearW fc1, fc2;
};
struct EncBlockW {
  NormW norm1, norm2;
  AttnW attn;
  MlpW mlp;
};
struct DecBlockW {
  NormW norm1, norm2, norm3, norm_y;
  AttnW attn;
  CrossAttnW cross;
  MlpW mlp;
};
struct ModLnW {      // LN with affine, modulated by Lin(SiLU(c)) = [shift | scale]
  NormW norm;
  LinearW mod;
};
struct CondBlockW {  // ConditionModulationBlock
  ModLnW norm1, norm2;
  AttnW attn;
  MlpW mlp;
};
struct ConvW {       // Conv2d weight [c_out, c_in * k * k]
  kernels::Matrix w;
  const float* b = nullptr;
  int c_out = 0, c_in = 0, k = 0;
};
struct ConvTW {      // ConvTranspose2d, kernel == stride, weight [c_in, c_out, k, k]
  const float* w = nullptr;
  const float* b = nullptr;
  int c_in = 0, c_out = 0, k = 0;
};
struct RcuW {
  ConvW conv1, conv2;
};
struct FuseW {
  RcuW rcu1, rcu2;   // rcu1 unused in refinenet4
  ConvW out_conv;
};
struct DptW {
  ConvW post0_conv, post1_conv, post2_conv, post3_conv, post3_down;  // act_postprocess 1x1 / 3x3 s2
  ConvTW post0_up, post1_up;
  ConvW layer_rn[4];
  FuseW refine[4];   // refine[i] = refinenet{i+1}
  ConvW head0, head2, head4;
};

struct ModelWeights {
  LinearW patch_embed;  // [Ce, 3 * p * p]
  std::vector<EncBlockW> enc;
  NormW enc_norm;

  LinearW decoder_embed;
  std::vector<DecBlockW> dec;
  NormW dec_norm;
  std::vector<DecBlockW> dec_state;
  NormW dec_norm_state;

  const float* pose_token = nullptr;       // [Cd]
  const float* register_tokens = nullptr;  // [S, Ce]
  LinearW decoder_embed_state;

  const float* mem_init = nullptr;          // [M, 2 Cd]
  const float* mem_masked_token = nullptr;  // [Cd]
  LinearW proj_q;
  std::vector<DecBlockW> mem_write, mem_read;

  MlpW pose_head;
  std::vector<CondBlockW> final_transform;

  MlpW lin_self, lin_cross, lin_rgb;  // linear head: proj, cross_proj, rgb_proj
  DptW dpt_self, dpt_cross, dpt_rgb;  // DPT head

  size_t bytes = 0;
};

Status bind_weights(const GgufFile& f, const ModelConfig& cfg, ModelWeights* w, std::string* err);
// Shapes only, from expected_tensors(cfg): every data pointer null, bytes 0. Enough to plan a
// stream's arena (plan mode reads shapes, never weights).
Status bind_weight_shapes(const ModelConfig& cfg, ModelWeights* w, std::string* err);

}  // namespace mut3r
