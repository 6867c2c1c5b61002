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

// One DPT adapter (act_postprocess .. head.4) with out_ch output channels.
uint64_t dpt_adapter_macs(const mut3r::ModelConfig& cfg, int H, int W, int out_ch);


}  // namespace bench
