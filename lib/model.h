// The CUT3R forward pass, one frame at a time (engine internal).
//
// Everything runs on buffers from the stream's Arena; in plan mode (arena.planning()) the same
// code only allocates, so planning and running can never disagree. model.cpp is the one
// readable model file: encoder, decoder, pose retriever, heads, post-processing.
#pragma once

#include <cstdint>

#include "arena.h"
#include "mut3r/mut3r.h"
#include "weights.h"

namespace mut3r {

// Per-attention MUT3R options (all null: plain CUT3R).
struct AttnGate {
  const float* key_bias = nullptr;  // [n_k]
  const float* pair_g = nullptr;    // [n] self-attention pairwise gate scores
  float beta = 1.0f;
  const float* row_scale = nullptr; // [n_q]
  float* key_prob_sum = nullptr;    // [n_k] accumulated probabilities
};

// Buffers that persist across frames (allocated first in the arena).
struct StreamState {
  float* state = nullptr;       // [S, Cd]   recurrent state
  float* mem = nullptr;         // [M, 2Cd]  pose memory
  float* init_state = nullptr;  // [S, Cd]   decoder_embed_state(register_tokens), computed once
  int32_t* img_pos = nullptr;   // [1+N, 2]  (y, x); row 0 is the pose token at (-1, -1)
  int32_t* state_pos = nullptr; // [S, 2]
  // Outputs of the last frame (null: not asked for, see StreamOptions::outputs).
  float* pts_self = nullptr;    // [H, W, 3]
  float* conf_self = nullptr;   // [H, W]
  float* pts_other = nullptr;   // [H, W, 3]
  float* conf_other = nullptr;  // [H, W]
  float* rgb = nullptr;         // [H, W, 3]
  float* motion = nullptr;      // [N]   score g that gated the last frame (0: not gated)
  float* g_next = nullptr;      // [1+N] streaming: score for the next frame (row 0: pose, 0)
  bool gated = false;           // whether the last frame was gated
  StageTimes timing;            // of the last frame
  float pose[7] = {};
  float c2w[16] = {};
};

// Resolved gating options (layer ranges made concrete).
struct GateParams {
  bool enabled = false;
  bool streaming = false;
  float beta = 1.0f, tau = 1.0f;
  int l0 = 0, l1 = 0;      // gated layers
  int agg0 = 0, agg1 = 0;  // layers feeding the score
  bool self = true, state = true, img = true;
  const float* score_override = nullptr;  // [N]
};
GateParams resolve_gate(const GateOptions& o, const ModelConfig& cfg);

struct Ctx {
  Arena& arena;
  const ModelConfig& cfg;
  const ModelWeights& w;
  GateParams gate;
  unsigned outputs = output_all;  // OutputFlags: the maps this stream computes
  AttentionPrecision attention = AttentionPrecision::f32;
  TapFn tap = nullptr;
  void* tap_user = nullptr;
  int H = 0, W = 0;        // pixels
  int gh = 0, gw = 0, N = 0;  // patch grid

  bool plan() const { return arena.planning(); }
  float* alloc(size_t n) { return arena.alloc_f32(n); }
  void report(const char* name, int index, const float* data, size_t n) const {
    if (tap && !arena.planning()) tap(tap_user, name, index, data, n);
  }
};

// Allocates the persistent buffers and fills positions / initial state / initial memory.
void stream_state_init(Ctx& c, StreamState* s);
// Restores the initial state and memory (frame 0 of a new sequence).
void stream_state_reset(Ctx& c, StreamState* s);
// Runs frame `t` on a normalised [3, H, W] image and updates the state.
void frame_forward(Ctx& c, StreamState* s, const float* image_chw, int t);

// The DPT head's full-resolution end, from refinenet1's RCU output t [F, h, w]: its x2
// upsampling and 1x1 out_conv, head0 (3x3), x2 upsampling, head2 (3x3, ReLU) and head4 (1x1),
// into out [C_out, 4h, 4w], computed `band` output rows at a time with the halo rows each step
// reads. Any band height gives the same values bit for bit; band >= 4h is the whole-map
// computation. (Part of frame_forward; declared here for the tests.)
void dpt_tail_forward(Ctx& c, const DptW& W, const float* t, int h, int w, int band, float* out);

}  // namespace mut3r
