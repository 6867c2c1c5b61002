// Analytic MACs per frame. See frame_macs.h.
#include "frame_macs.h"

namespace bench {

using mut3r::HeadType;
using mut3r::ModelConfig;
using u64 = uint64_t;

namespace {

// One DecoderBlock's linear layers: x [nx, C] self-attends and cross-attends to y [ny, C]; MLP
// ratio r. qkv 3 + proj 1 + projq 1 + proj 1 + fc1 r + fc2 r per x row (C^2 each), projk and
// projv per y row. Its two attention calls are in attention_calls().
u64 dec_block_linear(u64 nx, u64 ny, u64 C, u64 r) { return (6 + 2 * r) * nx * C * C + 2 * ny * C * C; }

u64 attention_macs(const std::vector<AttentionCall>& calls, Stage s) {
  u64 m = 0;
  for (const AttentionCall& a : calls)
    if (a.stage == s) m += u64(a.calls) * a.macs();
  return m;
}

u64 ceil_half(u64 n) { return (n + 1) / 2; }

}  // namespace

uint64_t dpt_adapter_macs(const ModelConfig& c, int H, int W, int out_ch) {
  const u64 p = u64(c.patch_size), h = u64(H) / p, w = u64(W) / p, N = h * w;
  const u64 Ce = u64(c.enc_dim), Cd = u64(c.dec_dim), F = u64(c.dpt_feature_dim);
  const u64 L0 = u64(c.dpt_layer_dims[0]), L1 = u64(c.dpt_layer_dims[1]),
            L2 = u64(c.dpt_layer_dims[2]), L3 = u64(c.dpt_layer_dims[3]);
  const u64 h2 = ceil_half(h), w2 = ceil_half(w);
  u64 m = 0;
  // act_postprocess: 1x1 convs at h x w; ConvT k4 s4 / k2 s2 (per input pixel); 3x3 s2.
  m += N * L0 * Ce + N * L0 * L0 * 16;
  m += N * L1 * Cd + N * L1 * L1 * 4;
  m += N * L2 * Cd;
  m += N * L3 * Cd + h2 * w2 * L3 * L3 * 9;
  // layer*_rn: 3x3, to F channels, at 4h x 4w, 2h x 2w, h x w, h2 x w2.
  m += 9 * F * (16 * N * L0 + 4 * N * L1 + N * L2 + h2 * w2 * L3);
  const u64 rcu = 2 * 9 * F * F;  // one residual conv unit, per pixel
  // refinenet4: RCU2 at h2 x w2, out_conv (1x1) after Up2 at 2h2 x 2w2.
  m += h2 * w2 * rcu + 4 * h2 * w2 * F * F;
  // refinenet3/2/1: RCU1 (lateral) + RCU2 at n pixels, out_conv at 4n.
  for (u64 n : {N, 4 * N, 16 * N}) m += 2 * n * rcu + 4 * n * F * F;
  // head.0: 3x3 F -> F/2 at 8h x 8w; Up2; head.2: 3x3 F/2 -> last at 16h x 16w (= H x W, the
  // DPT structure assumes 16-pixel patches); head.4: 1x1.
  const u64 HW = 256 * N;
  m += 64 * N * (F / 2) * F * 9;
  m += HW * u64(c.dpt_last_dim) * (F / 2) * 9;
  m += HW * u64(out_ch) * u64(c.dpt_last_dim);
  return m;
}

std::vector<AttentionCall> attention_calls(const ModelConfig& c, int H, int W, bool first_frame) {
  const int N = (H / c.patch_size) * (W / c.patch_size), N1 = N + 1, S = c.state_size,
            M = c.mem_size;
  const int enc_hd = c.enc_dim / c.enc_heads, img_hd = c.dec_dim / c.dec_heads,
            st_hd = c.dec_dim / c.state_heads, mem_hd = c.mem_dim / c.mem_heads,
            ft_hd = c.dec_dim / c.final_transform_heads;
  std::vector<AttentionCall> v = {
      {Stage::encoder, N, N, c.enc_heads, enc_hd, c.enc_depth, "enc self"}};
  if (!first_frame) {  // the retriever's read: the pose token [1, E] against the memory
    v.push_back({Stage::retriever, 1, 1, c.mem_heads, mem_hd, c.mem_depth, "pose token self"});
    v.push_back({Stage::retriever, 1, M, c.mem_heads, mem_hd, c.mem_depth, "pose token x memory"});
  }
  // The decoder: image stream [pose; N patches] and state stream in lock-step.
  v.push_back({Stage::image_stream, N1, N1, c.dec_heads, img_hd, c.dec_depth, "image self"});
  v.push_back({Stage::image_stream, N1, S, c.dec_heads, img_hd, c.dec_depth, "image x state"});
  v.push_back({Stage::state_stream, S, S, c.state_heads, st_hd, c.dec_depth, "state self"});
  v.push_back({Stage::state_stream, S, N1, c.state_heads, st_hd, c.dec_depth, "state x image"});
  // The retriever's write: the memory [M, E] against the new token.
  v.push_back({Stage::retriever, M, M, c.mem_heads, mem_hd, c.mem_depth, "memory self"});
  v.push_back({Stage::retriever, M, 1, c.mem_heads, mem_hd, c.mem_depth, "memory x pose token"});
  v.push_back({Stage::final_transform, N, N, c.final_transform_heads, ft_hd,
               c.final_transform_blocks, "final_transform self"});
  return v;
}

FrameMacs frame_mac_breakdown(const ModelConfig& c, int H, int W, bool two_pass,
                              bool first_frame) {
  FrameMacs m;
  const u64 p = u64(c.patch_size), N = (u64(H) / p) * (u64(W) / p), N1 = N + 1;
  const u64 Ce = u64(c.enc_dim), Cd = u64(c.dec_dim), S = u64(c.state_size);
  const u64 E = u64(c.mem_dim), M = u64(c.mem_size), r = u64(c.mlp_ratio);
  const std::vector<AttentionCall> att = attention_calls(c, H, W, first_frame);
  m.patch_embed = N * Ce * 3 * p * p;
  m.encoder = u64(c.enc_depth) * (4 + 2 * r) * N * Ce * Ce + attention_macs(att, Stage::encoder);
  m.decoder_embed = N * Ce * Cd;
  m.image_stream = u64(c.dec_depth) * dec_block_linear(N1, S, Cd, r) +
                   attention_macs(att, Stage::image_stream);
  m.state_stream = u64(c.dec_depth) * dec_block_linear(S, N1, Cd, r) +
                   attention_macs(att, Stage::state_stream);
  // Retriever blocks use MLP ratio 4. Write: memory [M, E] against one key; read: one query
  // against the memory. proj_q runs for each.
  const u64 write = u64(c.mem_depth) * dec_block_linear(M, 1, E, 4);
  const u64 read = u64(c.mem_depth) * dec_block_linear(1, M, E, 4);
  m.retriever = write + Ce * Cd + (first_frame ? 0 : read + Ce * Cd) +
                attention_macs(att, Stage::retriever);
  // ConditionModulationBlocks: attention + MLP (12 C^2 per row), two ModLN projections
  // (C -> 2C each, on the single pose token).
  m.final_transform = u64(c.final_transform_blocks) * ((4 + 2 * r) * N * Cd * Cd + 4 * Cd * Cd) +
                      attention_macs(att, Stage::final_transform);
  const u64 pose = Cd * u64(c.pose_mlp_hidden) + u64(c.pose_mlp_hidden) * 7;
  if (c.head_type == HeadType::linear) {
    const u64 hid = u64(c.linear_hidden), pp = p * p;
    m.heads = 2 * N * (Cd * hid + hid * 4 * pp) + N * (Cd * hid + hid * 3 * pp) + pose;
  } else {
    m.heads = 2 * dpt_adapter_macs(c, H, W, 4) + dpt_adapter_macs(c, H, W, 3) + pose;
  }
  if (two_pass) m.probe = m.decoder_embed + m.image_stream + m.state_stream;
  return m;
}


}  // namespace bench
