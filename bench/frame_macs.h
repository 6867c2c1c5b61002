// Analytic multiply-accumulates of one CUT3R frame, for any ModelConfig and input size.
//
// The counting rules are those of the architecture reference (section 11.2): a Linear costs
// rows * in * out, a conv out_pixels * C_out * C_in * k^2, a transposed conv
// in_pixels * C_in * C_out * k^2, an attention call 2 * n_q * n_k * C (q k^T and p v, C the full
// width). Softmax, LayerNorm, GELU, RoPE, interpolation and elementwise work are not counted.
// The model's MACs, not the engine's: the engine may skip work the formulas count (the
// retriever's single-key shortcuts, for instance).
#pragma once

#include <cstdint>
#include <vector>

#include "mut3r/model_config.h"

namespace bench {

struct FrameMacs {
  uint64_t patch_embed = 0;
  uint64_t encoder = 0;        // enc_blocks (linear + attention)
  uint64_t decoder_embed = 0;
  uint64_t image_stream = 0;   // dec_blocks
  uint64_t state_stream = 0;   // dec_blocks_state
  uint64_t retriever = 0;      // write + read (t >= 1) + proj_q
  uint64_t final_transform = 0;
  uint64_t heads = 0;          // dense heads (linear or the three DPT adapters) + pose MLP
  uint64_t probe = 0;          // MUT3R two-pass probe: decoder_embed + both decoder streams
  uint64_t total() const {
    return patch_embed + encoder + decoder_embed + image_stream + state_stream + retriever +
           final_transform + heads + probe;
  }
};

// H x W pixels (multiples of the patch size). first_frame: frame 0 (the retriever is not read).
// two_pass: the MUT3R probe pass is included.
FrameMacs frame_mac_breakdown(const mut3r::ModelConfig& cfg, int H, int W, bool two_pass,
                              bool first_frame = false);

inline uint64_t frame_macs(const mut3r::ModelConfig& cfg, int H, int W, bool two_pass,
                           bool first_frame = false) {
  return frame_mac_breakdown(cfg, H, W, two_pass, first_frame).total();
}

// The attention calls of one frame (t >= 1, ungated), one entry per distinct call site, in the
// order the frame runs them: n_q queries against n_k keys, heads x head_dim (their product is
// the width C), `calls` times a frame. The retriever's single-key attentions are listed too
// (the engine computes them without q and k); the counts above take their MACs from here.
enum class Stage { encoder, image_stream, state_stream, retriever, final_transform };
struct AttentionCall {
  Stage stage;
  int n_q, n_k, heads, head_dim, calls;
  const char* what;  // "enc self", "image x state", ...: queries' tokens, then keys' if other
  uint64_t macs() const {  // per call: q k^T plus p v
    return 2 * uint64_t(n_q) * uint64_t(n_k) * uint64_t(heads) * uint64_t(head_dim);
  }
};
std::vector<AttentionCall> attention_calls(const mut3r::ModelConfig& cfg, int H, int W,
                                           bool first_frame = false);

// One DPT adapter (act_postprocess .. head.4) with out_ch output channels.
uint64_t dpt_adapter_macs(const mut3r::ModelConfig& cfg, int H, int W, int out_ch);


}  // namespace bench
