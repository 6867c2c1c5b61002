// CUT3R's inference path, frame by frame: patch embedding, encoder, two-stream decoder, pose
// retriever, heads (linear or DPT) and post-processing. Shapes follow ModelConfig; every
// buffer comes from the arena; all math goes through kernels/.
#include "model.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <initializer_list>

#include "kernels.h"

namespace mut3r {

namespace k = kernels;

namespace {

// ---------------------------------------------------------------------------------------------
// Thin op wrappers: skip all work in plan mode.

// Q8_0 weights take the int8 path with its activation scratch from the arena (f32 and f16
// weights need none: linear_scratch_bytes is 0).
void linear(Ctx& c, const float* x, int64_t M, int64_t ldx, const LinearW& W, float* y,
            int64_t ldy, k::Epilogue ep = k::Epilogue::none) {
  ArenaScope scope(c.arena);
  const size_t scratch_bytes = k::linear_scratch_bytes(M, W.w);
  void* scratch = scratch_bytes ? c.alloc((scratch_bytes + 3) / 4) : nullptr;
  if (c.plan()) return;
  k::linear(x, M, ldx, W.w, W.b, y, ldy, ep, scratch);
}

void layernorm(Ctx& c, const float* x, int64_t rows, int64_t C, const NormW& n, float* y,
               const float* mod_scale = nullptr, const float* mod_shift = nullptr) {
  if (c.plan()) return;
  k::layernorm(x, rows, C, C, n.w, n.b, c.cfg.ln_eps, y, C, mod_scale, mod_shift);
}

// LN(x) as the linears after a layernorm read it: quantized once, straight into the int8
// path's scratch, where every one of them takes Q8_0 weights (layernorm_quantized: no float
// rows written and read back), else as floats.
struct Normed {
  const float* f32 = nullptr;  // LN(x) [n, C], or null
  void* q8 = nullptr;          // or linear()'s scratch holding it quantized
};

Normed normalize(Ctx& c, const float* x, int64_t n, int64_t C, const NormW& nw,
                 std::initializer_list<const LinearW*> readers, const float* mod_scale = nullptr,
                 const float* mod_shift = nullptr) {
  bool q8 = readers.size() > 0;
  for (const LinearW* w : readers) q8 = q8 && w->in() == C && k::layernorm_quantized_applies(w->w);
  // Room for the floats either way (more than the quantized rows take), so that the plan of a
  // model with Q8_0 weights, as the config-only plan assumes, bounds one of any other types.
  const size_t q8_floats = q8 ? (k::linear_scratch_bytes(n, (*readers.begin())->w) + 3) / 4 : 0;
  float* buf = c.alloc(std::max(size_t(n) * size_t(C), q8_floats));
  Normed r;
  if (q8) {
    r.q8 = buf;
    if (!c.plan())
      k::layernorm_quantized(x, n, C, C, nw.w, nw.b, c.cfg.ln_eps, r.q8, mod_scale, mod_shift);
  } else {
    layernorm(c, x, n, C, nw, buf, mod_scale, mod_shift);
    r.f32 = buf;
  }
  return r;
}

// linear() of normalised rows (W.in() columns; W one of normalize()'s readers).
void linear(Ctx& c, const Normed& x, int64_t M, const LinearW& W, float* y, int64_t ldy,
            k::Epilogue ep = k::Epilogue::none) {
  if (x.f32) return linear(c, x.f32, M, W.in(), W, y, ldy, ep);
  if (c.plan()) return;
  k::linear(nullptr, M, 0, W.w, W.b, y, ldy, ep, x.q8);
}

void copy(Ctx& c, float* dst, const float* src, size_t n) {
  if (c.plan()) return;
  k::copy_floats(dst, src, n);
}

// ---------------------------------------------------------------------------------------------
// Attention blocks. Token matrices are [n, C] row-major.

struct Rope {
  const int32_t* q_pos = nullptr;  // null: no RoPE
  const int32_t* k_pos = nullptr;
  bool fp16 = false;               // CroCo encoder: q, k rounded to fp16 around RoPE
};

// Whether an attention whose q, k and v come from these weights takes bf16 products
// (AttentionPrecision::automatic: after Q8_0 projections, on a CPU with a bf16 dot product,
// where the int8 activations already carry more error than bf16 adds).
bool attention_bf16(const Ctx& c, std::initializer_list<const LinearW*> qkv) {
  if (c.attention != AttentionPrecision::automatic) return c.attention == AttentionPrecision::bf16;
  if (!k::attention_bf16_path()) return false;
  for (const LinearW* w : qkv)
    if (w->w.type != k::WeightType::q8_0) return false;
  return true;
}

void attention(Ctx& c, int n_q, int n_k, int heads, int hd, const float* q, int64_t ldq,
               const float* kk, int64_t ldk, const float* v, int64_t ldv, float* out, int64_t ldo,
               const AttnGate& g, bool bf16) {
  float* scratch = c.alloc(k::attention_scratch_floats(n_q, n_k, heads, hd, k::max_threads()));
  if (c.plan()) return;
  k::AttentionArgs a;
  a.n_q = n_q; a.n_k = n_k; a.n_heads = heads; a.head_dim = hd;
  a.q = q; a.ldq = ldq; a.k = kk; a.ldk = ldk; a.v = v; a.ldv = ldv; a.out = out; a.ldo = ldo;
  a.scale = 1.0f / std::sqrt(float(hd));
  a.key_bias = g.key_bias;
  a.pair_g = g.pair_g;
  a.pair_beta = g.beta;
  a.row_scale = g.row_scale;
  a.key_prob_sum = g.key_prob_sum;
  a.bf16 = bf16;
  a.scratch = scratch;
  k::attention(a);
}

void rope(Ctx& c, float* x, int64_t n, int64_t ld, int heads, int hd, const int32_t* pos, bool fp16) {
  if (c.plan() || !pos) return;
  k::rope2d(x, n, ld, heads, hd, pos, c.cfg.rope_base, c.cfg.rope_f0, fp16);
}

// Attention over a single key gives every query that key's value (its softmax weight is
// exactly 1), so q and k need not be computed: the pose retriever's read (one token attending
// to itself) and write (the memory attending to one token). Not with a gate (a row scale or the
// probe's sums would see it) or a tap on q / k.
bool single_key(int n_k, const AttnGate& g) {
  return n_k == 1 && !g.key_bias && !g.pair_g && !g.row_scale && !g.key_prob_sum;
}

// x += proj(Attn(qkv(xn))) over n tokens.
void self_attention_forward(Ctx& c, float* x, const Normed& xn, int n, const AttnW& W, int heads,
                            const int32_t* pos, bool fp16, const AttnGate& g, const char* tag) {
  ArenaScope scope(c.arena);
  const int C = int(W.proj.out());
  const int hd = C / heads;
  if (single_key(n, g) && !tag) {  // x += proj(v(xn)): the last third of the qkv rows
    float* v = c.alloc(size_t(C));
    linear(c, xn, 1, W.qkv.rows(2 * C, C), v, C);
    linear(c, v, 1, C, W.proj, x, C, k::Epilogue::residual);
    return;
  }
  float* qkv = c.alloc(size_t(n) * 3 * C);
  float* o = c.alloc(size_t(n) * C);
  linear(c, xn, n, W.qkv, qkv, 3 * C);
  // q and k in one pass: k's heads follow q's in each row, at the same positions.
  rope(c, qkv, n, 3 * C, 2 * heads, hd, pos, fp16);
  if (tag) c.report(tag, 0, qkv, size_t(n) * 3 * C);
  attention(c, n, n, heads, hd, qkv, 3 * C, qkv + C, 3 * C, qkv + 2 * C, 3 * C, o, C, g,
            attention_bf16(c, {&W.qkv}));
  linear(c, o, n, C, W.proj, x, C, k::Epilogue::residual);
}

// x += proj(Attn(q(xn), k(yn), v(yn))).
void cross_attention_forward(Ctx& c, float* x, const Normed& xn, int nx, const Normed& yn, int ny,
                             const CrossAttnW& W, int heads, const Rope& r, const AttnGate& g,
                             const char* tag_q, const char* tag_k) {
  ArenaScope scope(c.arena);
  const int C = int(W.proj.out());
  const int hd = C / heads;
  if (single_key(ny, g) && !tag_q && !tag_k) {  // every row of x += proj(v(yn)), computed once
    float* v = c.alloc(size_t(C));
    float* o = c.alloc(size_t(C));
    linear(c, yn, 1, W.v, v, C);
    linear(c, v, 1, C, W.proj, o, C);
    if (!c.plan())
      for (int i = 0; i < nx; i++)
        for (int j = 0; j < C; j++) x[size_t(i) * C + j] += o[j];
    return;
  }
  float* q = c.alloc(size_t(nx) * C);
  float* kk = c.alloc(size_t(ny) * C);
  float* v = c.alloc(size_t(ny) * C);
  float* o = c.alloc(size_t(nx) * C);
  linear(c, xn, nx, W.q, q, C);
  linear(c, yn, ny, W.k, kk, C);
  linear(c, yn, ny, W.v, v, C);
  rope(c, q, nx, C, heads, hd, r.q_pos, false);
  rope(c, kk, ny, C, heads, hd, r.k_pos, false);
  if (tag_q) c.report(tag_q, 0, q, size_t(nx) * C);
  if (tag_k) c.report(tag_k, 0, kk, size_t(ny) * C);
  attention(c, nx, ny, heads, hd, q, C, kk, C, v, C, o, C, g, attention_bf16(c, {&W.q, &W.k, &W.v}));
  linear(c, o, nx, C, W.proj, x, C, k::Epilogue::residual);
}

// x += fc2(GELU(fc1(xn))).
void mlp_forward(Ctx& c, float* x, const Normed& xn, int n, const MlpW& W) {
  ArenaScope scope(c.arena);
  const int64_t Hd = W.fc1.out();
  float* h = c.alloc(size_t(n) * Hd);
  linear(c, xn, n, W.fc1, h, Hd, k::Epilogue::gelu);
  linear(c, h, n, Hd, W.fc2, x, W.fc2.out(), k::Epilogue::residual);
}

// Pre-norm ViT block (encoder).
void encoder_block_forward(Ctx& c, float* x, int n, const EncBlockW& W, int heads,
                           const int32_t* pos, const char* tag) {
  const int C = int(W.attn.proj.out());
  {
    ArenaScope scope(c.arena);
    const Normed xn = normalize(c, x, n, C, W.norm1, {&W.attn.qkv});
    self_attention_forward(c, x, xn, n, W.attn, heads, pos, /*fp16=*/true, AttnGate(), tag);
  }
  ArenaScope scope(c.arena);
  mlp_forward(c, x, normalize(c, x, n, C, W.norm2, {&W.mlp.fc1}), n, W.mlp);
}

struct DecTags {
  const char* self = nullptr;
  const char* cross_q = nullptr;
  const char* cross_k = nullptr;
};

// CUT3R DecoderBlock: x (nx tokens) is updated, y (ny tokens) is only read. Each block
// normalises y with its own norm_y; K and V both come from that normalised y.
void decoder_block_forward(Ctx& c, float* x, int nx, const float* y, int ny, const DecBlockW& W,
                           int heads, const int32_t* xpos, const int32_t* ypos,
                           const AttnGate& self_gate, const AttnGate& cross_gate,
                           const DecTags& tags, bool self_attention_only = false) {
  const int C = int(W.attn.proj.out());
  {
    ArenaScope scope(c.arena);
    const Normed xn = normalize(c, x, nx, C, W.norm1, {&W.attn.qkv});
    self_attention_forward(c, x, xn, nx, W.attn, heads, xpos, false, self_gate, tags.self);
  }
  if (self_attention_only) return;
  {
    ArenaScope scope(c.arena);
    const Normed yn = normalize(c, y, ny, C, W.norm_y, {&W.cross.k, &W.cross.v});
    const Normed xn = normalize(c, x, nx, C, W.norm2, {&W.cross.q});
    Rope r;
    r.q_pos = xpos;
    r.k_pos = ypos;
    cross_attention_forward(c, x, xn, nx, yn, ny, W.cross, heads, r, cross_gate, tags.cross_q,
                            tags.cross_k);
  }
  ArenaScope scope(c.arena);
  mlp_forward(c, x, normalize(c, x, nx, C, W.norm3, {&W.mlp.fc1}), nx, W.mlp);
}

// ---------------------------------------------------------------------------------------------
// Encoder

// enc_out[N, Ce] = enc_norm(blocks(patch_embed(img))).
void encoder_forward(Ctx& c, const StreamState& s, const float* img, float* enc_out) {
  ArenaScope scope(c.arena);
  const int p = c.cfg.patch_size, Ce = c.cfg.enc_dim, N = c.N;
  const int P = 3 * p * p;
  float* patches = c.alloc(size_t(N) * P);
  float* x = c.alloc(size_t(N) * Ce);
  if (!c.plan()) {
    // Patch (py, px) as a row: [c][ky][kx], matching the conv weight [Ce, 3, p, p].
    for (int n = 0; n < N; n++) {
      const int py = n / c.gw, px = n % c.gw;
      float* row = patches + size_t(n) * P;
      for (int ch = 0; ch < 3; ch++)
        for (int ky = 0; ky < p; ky++)
          std::memcpy(row + (ch * p + ky) * p,
                      img + (size_t(ch) * c.H + py * p + ky) * c.W + px * p, p * sizeof(float));
    }
  }
  linear(c, patches, N, P, c.w.patch_embed, x, Ce);
  const int32_t* pos = s.img_pos + 2;  // patches only
  for (int l = 0; l < c.cfg.enc_depth; l++)
    encoder_block_forward(c, x, N, c.w.enc[size_t(l)], c.cfg.enc_heads, pos,
                          l == 0 ? "attn_enc0_self_qkv" : nullptr);
  layernorm(c, x, N, Ce, c.w.enc_norm, enc_out);
  c.report("enc_out", 0, enc_out, size_t(N) * Ce);
}

// ---------------------------------------------------------------------------------------------
// Pose retriever (LocalMemory): no RoPE; one query token of width 2Cd.

// P_t = last Cd channels of read_blocks([proj_q(g) | masked_token], mem).
void pose_retriever_inquire(Ctx& c, const float* gfeat, const float* mem, float* ptok_in) {
  ArenaScope scope(c.arena);
  const int Cd = c.cfg.dec_dim, E = c.cfg.mem_dim, M = c.cfg.mem_size;
  float* x = c.alloc(E);
  linear(c, gfeat, 1, c.cfg.enc_dim, c.w.proj_q, x, Cd);
  copy(c, x + Cd, c.w.mem_masked_token, size_t(Cd));
  for (const DecBlockW& b : c.w.mem_read)
    decoder_block_forward(c, x, 1, mem, M, b, c.cfg.mem_heads, nullptr, nullptr, AttnGate(),
                          AttnGate(), DecTags());
  copy(c, ptok_in, x + (E - Cd), size_t(Cd));
}

// mem_out = write_blocks(mem, [proj_q(g) | ptok]).
void pose_retriever_update(Ctx& c, const float* gfeat, const float* ptok, const float* mem,
                           float* mem_out) {
  ArenaScope scope(c.arena);
  const int Cd = c.cfg.dec_dim, E = c.cfg.mem_dim, M = c.cfg.mem_size;
  float* f = c.alloc(E);
  linear(c, gfeat, 1, c.cfg.enc_dim, c.w.proj_q, f, Cd);
  copy(c, f + Cd, ptok, size_t(Cd));
  copy(c, mem_out, mem, size_t(M) * E);
  for (const DecBlockW& b : c.w.mem_write)
    decoder_block_forward(c, mem_out, M, f, 1, b, c.cfg.mem_heads, nullptr, nullptr, AttnGate(),
                          AttnGate(), DecTags());
}

// ---------------------------------------------------------------------------------------------
// Decoder: image stream F ([pose; N patches]) and state stream S in lock-step.

// MUT3R options of one decoder pass.
struct DecoderGating {
  const float* g = nullptr;               // [1+N] score per image token (g[0] = 0); null: ungated
  const float* state_key_bias = nullptr;  // [1+N] beta * ln(max(eps, 1 - g))
  const float* img_row_scale = nullptr;   // [1+N] (1 - g)^beta
  float* recv = nullptr;                  // [1+N] attention received, summed (probe), or null
  // The pass only feeds recv (the two-pass probe): see decoder_forward; out is not written.
  bool probe_only = false;
};

struct DecoderOut {
  float* f_out = nullptr;  // [1+N, Cd] dec_norm(F^D)
  float* s_out = nullptr;  // [S, Cd]   dec_norm_state(S^D)
  float* hook1 = nullptr;  // [1+N, Cd] F^{D/2}  (raw)
  float* hook2 = nullptr;  // [1+N, Cd] F^{3D/4} (raw)
};

int hook_layer(int D, int i) { return i == 1 ? D * 2 / 4 : D * 3 / 4; }

void decoder_forward(Ctx& c, const StreamState& s, const float* state_in, const float* ptok_in,
                     const float* enc_out, const DecoderOut& out, const DecoderGating& gate) {
  ArenaScope scope(c.arena);
  const ModelConfig& cfg = c.cfg;
  const int Cd = cfg.dec_dim, S = cfg.state_size, n = c.N + 1, D = cfg.dec_depth;
  float* F = c.alloc(size_t(n) * Cd);
  float* Sx = c.alloc(size_t(S) * Cd);
  float* Snext = c.alloc(size_t(S) * Cd);
  copy(c, F, ptok_in, size_t(Cd));
  linear(c, enc_out, c.N, cfg.enc_dim, c.w.decoder_embed, F + Cd, Cd);
  copy(c, Sx, state_in, size_t(S) * Cd);
  c.report("dec_in_img", 0, F, size_t(n) * Cd);
  c.report("dec_in_state", 0, Sx, size_t(S) * Cd);
  // The two-pass probe feeds only recv, so it ends with the image self-attention of the last
  // aggregated layer (nothing after it reaches the score), and skips the state block of the
  // layer before, whose output only that last layer's cross-attention would read.
  const GateParams& gp = c.gate;
  const int layers = gate.probe_only ? gp.agg1 : D;
  for (int l = 0; l < layers; l++) {
    // Both streams read the previous layer's pair: the state block sees the old F, then the
    // image block sees the old S (kept in Sx until the swap).
    DecTags st, it;
    if (l == 0) {
      st = DecTags{"attn_state0_self_qkv", "attn_state0_cross_q", "attn_state0_cross_k"};
      it = DecTags{"attn_dec0_self_qkv", "attn_dec0_cross_q", "attn_dec0_cross_k"};
    }
    AttnGate img_self, img_cross, state_cross;
    if (gate.g && l >= gp.l0 && l < gp.l1) {
      if (gp.self) {
        img_self.pair_g = gate.g;
        img_self.beta = gp.beta;
      }
      if (gp.state) state_cross.key_bias = gate.state_key_bias;
      if (gp.img) img_cross.row_scale = gate.img_row_scale;
    }
    if (gate.recv && l >= gp.agg0 && l < gp.agg1) img_self.key_prob_sum = gate.recv;
    const bool probe_end = gate.probe_only && l == layers - 1;
    const bool state_block = !(gate.probe_only && l >= layers - 2);
    if (state_block) {
      copy(c, Snext, Sx, size_t(S) * Cd);
      decoder_block_forward(c, Snext, S, F, n, c.w.dec_state[size_t(l)], cfg.state_heads,
                            s.state_pos, s.img_pos, AttnGate(), state_cross, st);
    }
    decoder_block_forward(c, F, n, Sx, S, c.w.dec[size_t(l)], cfg.dec_heads, s.img_pos,
                          s.state_pos, img_self, img_cross, it, /*self_attention_only=*/probe_end);
    if (state_block) std::swap(Sx, Snext);
    if (gate.probe_only) continue;  // no layer outputs: the gated pass reports them
    c.report("dec_img_layer", l, F, size_t(n) * Cd);
    c.report("dec_state_layer", l, Sx, size_t(S) * Cd);
    if (out.hook1 && l + 1 == hook_layer(D, 1)) copy(c, out.hook1, F, size_t(n) * Cd);
    if (out.hook2 && l + 1 == hook_layer(D, 2)) copy(c, out.hook2, F, size_t(n) * Cd);
  }
  if (gate.probe_only) return;
  layernorm(c, F, n, Cd, c.w.dec_norm, out.f_out);
  layernorm(c, Sx, S, Cd, c.w.dec_norm_state, out.s_out);
}

// ---------------------------------------------------------------------------------------------
// MUT3R score and gate tables

// g[1+k] = sigmoid(-tau * z_k), z = standardised attention received by patch k; g[0] = 0.
// Computed in double from the float probabilities.
void motion_score(Ctx& c, float* recv, float* g, const char* tap_name) {
  if (c.plan()) return;
  const int N = c.N;
  const int layers = c.gate.agg1 - c.gate.agg0;
  const double denom = double(layers) * c.cfg.dec_heads * (N + 1);
  double mean = 0;
  for (int k = 0; k < N; k++) mean += recv[1 + k] / denom;
  mean /= N;
  double var = 0;
  for (int k = 0; k < N; k++) {
    const double d = recv[1 + k] / denom - mean;
    var += d * d;
  }
  const double sd = std::sqrt(var / N);
  g[0] = 0.0f;
  for (int k = 0; k < N; k++) {
    const double z = (recv[1 + k] / denom - mean) / (sd + 1e-6);
    g[1 + k] = float(1.0 / (1.0 + std::exp(c.gate.tau * z)));
  }
  // recv now holds the mean received attention a_k (reported, pose column dropped).
  for (int k = 0; k < N; k++) recv[k] = float(recv[1 + k] / denom);
  c.report("attn_recv", 0, recv, size_t(N));
  c.report(tap_name, 0, g + 1, size_t(N));
}

// Per-token tables of the state and img gates (float32, as the definition).
void gate_tables(Ctx& c, const float* g, float* key_bias, float* row_scale) {
  if (c.plan()) return;
  const float beta = c.gate.beta, eps = 1e-6f;
  for (int i = 0; i <= c.N; i++) {
    key_bias[i] = beta * std::log(std::max(eps, 1.0f - g[i]));
    row_scale[i] = beta == 1.0f ? 1.0f - g[i] : std::pow(1.0f - g[i], beta);
  }
}

// ---------------------------------------------------------------------------------------------
// Heads

// World-frame conditioning: ConditionModulationBlocks on the patch tokens, modulated by ptok.
void final_transform_forward(Ctx& c, const StreamState& s, const float* tokens, const float* ptok,
                             float* out) {
  ArenaScope scope(c.arena);
  const int Cd = c.cfg.dec_dim, N = c.N;
  float* act = c.alloc(size_t(Cd));
  float* ss = c.alloc(size_t(2) * Cd);  // [shift | scale]
  if (!c.plan()) k::silu(ptok, act, Cd);
  copy(c, out, tokens, size_t(N) * Cd);
  for (const CondBlockW& b : c.w.final_transform) {
    {
      ArenaScope block(c.arena);
      linear(c, act, 1, Cd, b.norm1.mod, ss, 2 * Cd);
      const Normed xn = normalize(c, out, N, Cd, b.norm1.norm, {&b.attn.qkv}, ss + Cd, ss);
      self_attention_forward(c, out, xn, N, b.attn, c.cfg.final_transform_heads, s.img_pos + 2,
                             false, AttnGate(), nullptr);
    }
    ArenaScope block(c.arena);
    linear(c, act, 1, Cd, b.norm2.mod, ss, 2 * Cd);
    mlp_forward(c, out, normalize(c, out, N, Cd, b.norm2.norm, {&b.mlp.fc1}, ss + Cd, ss), N, b.mlp);
  }
  c.report("head_cross_tokens", 0, out, size_t(N) * Cd);
}

// Activations of CUT3R's heads (depth 'exp', conf 'exp' from 1).
inline void pts_act(const float* r, bool pos_z, float* o) {
  float x = r[0], y = r[1], z = r[2];
  if (pos_z) {
    const float sg = z > 0 ? 1.0f : (z < 0 ? -1.0f : 0.0f);
    x *= sg; y *= sg; z *= sg;
  }
  const float d = std::sqrt(x * x + y * y + z * z);
  const float inv = 1.0f / std::max(d, 1e-8f);
  const float e = std::expm1(d);
  o[0] = x * inv * e;
  o[1] = y * inv * e;
  o[2] = z * inv * e;
}
inline float conf_act(float r) { return 1.0f + std::exp(r); }
inline float rgb_act(float r) {
  const float sg = 1.0f / (1.0f + std::exp(-r));
  return (sg * (1.0f - 2e-6f) + 1e-6f - 0.5f) * 2.0f;
}

enum class MapKind { pts_conf, rgb };

// Writes a [C, H, W] raw head map (or its accessor) into the [H, W, *] outputs.
void postprocess_map(Ctx& c, const float* raw_chw, MapKind kind, bool pos_z, float* pts,
                     float* conf) {
  if (c.plan()) return;
  const size_t HW = size_t(c.H) * c.W;
  // Pixels shared over the threads (a few exponentials each; 196,608 a map at 512x384).
  k::parallel_for(int64_t(HW), 64.0, [&](int64_t lo, int64_t hi) {
    for (size_t i = size_t(lo); i < size_t(hi); i++) {
      if (kind == MapKind::rgb) {
        for (int ch = 0; ch < 3; ch++) pts[i * 3 + ch] = rgb_act(raw_chw[ch * HW + i]);
      } else {
        const float r[3] = {raw_chw[i], raw_chw[HW + i], raw_chw[2 * HW + i]};
        pts_act(r, pos_z, pts + i * 3);
        conf[i] = conf_act(raw_chw[3 * HW + i]);
      }
    }
  });
}

// Linear head: per-token MLP to C*p*p values, pixel-shuffled to [C, H, W].
void linear_head_forward(Ctx& c, const float* tokens, const MlpW& W, float* raw_chw) {
  ArenaScope scope(c.arena);
  const int N = c.N, p = c.cfg.patch_size;
  const int64_t Hd = W.fc1.out(), O = W.fc2.out();
  const int C = int(O / (p * p));
  float* h = c.alloc(size_t(N) * Hd);
  float* o = c.alloc(size_t(N) * O);
  linear(c, tokens, N, W.fc1.in(), W.fc1, h, Hd, k::Epilogue::gelu);
  linear(c, h, N, Hd, W.fc2, o, O);
  if (c.plan()) return;
  k::parallel_for(N, double(O), [&](int64_t lo, int64_t hi) {
    for (int n = int(lo); n < int(hi); n++) {
      const int py = n / c.gw, px = n % c.gw;
      for (int ch = 0; ch < C; ch++)
        for (int i = 0; i < p; i++)
          for (int j = 0; j < p; j++)
            raw_chw[(size_t(ch) * c.H + py * p + i) * c.W + px * p + j] =
                o[size_t(n) * O + (ch * p + i) * p + j];
    }
  });
}

// --- DPT ---

// Arguments of a stride-s convolution over a whole [c_in, h, w] map.
k::Conv2dArgs conv_args(const float* in, int h, int w, const ConvW& W, int stride, float* out) {
  k::Conv2dArgs a;
  a.in = in; a.c_in = W.c_in; a.h_in = h; a.w_in = w;
  a.weight = W.w; a.bias = W.b;
  a.k = W.k; a.stride = stride; a.pad = W.k / 2;
  a.out = out; a.c_out = W.c_out;
  a.h_out = (h + 2 * a.pad - W.k) / stride + 1;
  a.w_out = (w + 2 * a.pad - W.k) / stride + 1;
  return a;
}

// Arena scratch for the convolution's int8 path (Q8_0 weights), none otherwise.
void conv2d_with_scratch(Ctx& c, k::Conv2dArgs a) {
  ArenaScope scope(c.arena);
  const size_t bytes = k::conv2d_scratch_bytes(a);
  a.scratch = bytes ? c.alloc((bytes + 3) / 4) : nullptr;
  if (c.plan()) return;
  k::conv2d(a);
}

void conv(Ctx& c, const float* in, int h, int w, const ConvW& W, int stride, float* out,
          bool relu_in = false, const float* residual = nullptr, bool relu_out = false) {
  k::Conv2dArgs a = conv_args(in, h, w, W, stride, out);
  a.relu_input = relu_in;
  a.relu_output = relu_out;
  a.residual = residual;
  conv2d_with_scratch(c, a);
}

// [N, C] tokens -> [C, gh, gw].
void tokens_to_chw(Ctx& c, const float* tokens, int64_t ld, int C, float* out) {
  if (c.plan()) return;
  k::transpose(tokens, c.N, C, ld, out, c.N);
}

// RCU: x + conv2(relu(conv1(relu(x)))).
void rcu_forward(Ctx& c, const float* x, int h, int w, const RcuW& W, float* out) {
  ArenaScope scope(c.arena);
  float* t = c.alloc(size_t(W.conv1.c_out) * h * w);
  conv(c, x, h, w, W.conv1, 1, t, /*relu_in=*/true);
  conv(c, t, h, w, W.conv2, 1, out, /*relu_in=*/true, /*residual=*/x);
}

// A fusion block up to its upsampling: out = RCU2(a + RCU1(b)), or RCU2(a) without b. [F, h, w].
void fuse_rcu_forward(Ctx& c, const float* a, const float* b, int h, int w, const FuseW& W,
                      float* out) {
  ArenaScope scope(c.arena);
  if (!b) return rcu_forward(c, a, h, w, W.rcu2, out);
  const size_t n = size_t(W.out_conv.c_in) * h * w;
  float* sum = c.alloc(n);
  rcu_forward(c, b, h, w, W.rcu1, sum);
  if (!c.plan())
    for (size_t i = 0; i < n; i++) sum[i] = a[i] + sum[i];
  rcu_forward(c, sum, h, w, W.rcu2, out);
}

// Fusion: a (+ RCU1(b)) -> RCU2 -> bilinear x2 (align_corners) -> 1x1 out_conv. out [F, 2h, 2w].
void fuse_forward(Ctx& c, const float* a, const float* b, int h, int w, const FuseW& W, float* out) {
  ArenaScope scope(c.arena);
  const int F = W.out_conv.c_in;
  const size_t n = size_t(F) * h * w;
  float* t = c.alloc(n);
  float* up = c.alloc(n * 4);
  fuse_rcu_forward(c, a, b, h, w, W, t);
  if (!c.plan()) k::upsample2x_bilinear_ac(t, F, h, w, up);
  conv(c, up, 2 * h, 2 * w, W.out_conv, 1, out);
}

void crop_chw(Ctx& c, const float* in, int C, int h, int w, int h2, int w2, float* out) {
  if (c.plan()) return;
  for (int ch = 0; ch < C; ch++)
    for (int y = 0; y < h2; y++)
      std::memcpy(out + (size_t(ch) * h2 + y) * w2, in + (size_t(ch) * h + y) * w, w2 * sizeof(float));
}

// Rows [lo, hi) of a [C, rows, w] map, held at the front of a buffer of `cap` rows per channel
// (channel ch at data + ch * cap * w). The full-resolution end of the DPT head slides such
// windows down the image instead of holding its maps whole.
struct RowWindow {
  float* data = nullptr;
  int C = 0, w = 0, cap = 0;
  int lo = 0, hi = 0;
  int64_t plane() const { return int64_t(cap) * w; }
  float* row(int y) const { return data + int64_t(y - lo) * w; }  // map row y of channel 0
};

RowWindow alloc_window(Ctx& c, int C, int w, int cap) {
  RowWindow r;
  r.data = c.alloc(size_t(C) * cap * w);
  r.C = C;
  r.w = w;
  r.cap = cap;
  return r;
}

// A whole [C, h, w] map, or the rows [lo, hi) held densely at data, as a window.
RowWindow window_of(const float* data, int C, int w, int lo, int hi) {
  RowWindow r;
  r.data = const_cast<float*>(data);  // only read
  r.C = C;
  r.w = w;
  r.cap = hi - lo;
  r.lo = lo;
  r.hi = hi;
  return r;
}

// Forgets the rows above `lo`, moving the rest to the front of each channel.
void window_drop_above(Ctx& c, RowWindow* win, int lo) {
  if (lo >= win->hi) {
    win->lo = win->hi = lo;
    return;
  }
  if (lo > win->lo && !c.plan()) {
    const size_t keep = size_t(win->hi - lo) * win->w;
    for (int ch = 0; ch < win->C; ch++) {
      float* p = win->data + ch * win->plane();
      std::memmove(p, p + int64_t(lo - win->lo) * win->w, keep * sizeof(float));
    }
  }
  win->lo = lo;
}

// Output rows [y0, y1) of a stride-1 convolution of the map `in` holds rows of, to `out`
// (channel stride out_plane).
void conv_rows(Ctx& c, const ConvW& W, const RowWindow& in, int y0, int y1, float* out,
               int64_t out_plane, bool relu_out = false) {
  if (y1 <= y0) return;
  k::Conv2dArgs a = conv_args(in.data, in.hi - in.lo, in.w, W, 1, out);
  a.in_row0 = in.lo;
  a.in_plane = in.plane();
  a.h_out = y1 - y0;
  a.out_row0 = y0;
  a.out_plane = out_plane;
  a.relu_output = relu_out;
  conv2d_with_scratch(c, a);
}

// Output rows [y0, y1) of the x2 upsampling (align_corners) of an h-row map `in` holds rows
// of, to `out` (channel stride out_plane).
void upsample_rows(Ctx& c, const RowWindow& in, int h, int y0, int y1, float* out,
                   int64_t out_plane) {
  if (c.plan() || y1 <= y0) return;
  k::Upsample2xArgs a;
  a.in = in.data; a.C = in.C; a.h = h; a.w = in.w;
  a.in_row0 = in.lo; a.in_plane = in.plane();
  a.out = out; a.out_row0 = y0; a.out_row1 = y1; a.out_plane = out_plane;
  k::upsample2x_bilinear_ac(a);
}

// The rows of each map that one band of output rows [out0, out1) needs, clipped to the maps.
// Every range only moves down from one band to the next.
struct TailRows {
  int out0, out1;  // head2 and head4 output rows (full resolution)
  int up0, up1;    // rows of the x2 upsampled head0 output that head2 reads
  int z0, z1;      // head0 output rows (half resolution) the upsampling reads
  int p0, p1;      // refinenet1 output rows (half resolution) head0 reads
};

TailRows tail_rows(const DptW& W, int H, int band, int out0) {
  const int H2 = H / 2;
  TailRows r;
  r.out0 = out0;
  r.out1 = std::min(H, out0 + band);
  r.up0 = std::max(0, r.out0 - W.head2.k / 2);
  r.up1 = std::min(H, r.out1 + W.head2.k / 2);
  k::upsample2x_ac_input_rows(H2, r.up0, r.up1, &r.z0, &r.z1);
  r.p0 = std::max(0, r.z0 - W.head0.k / 2);
  r.p1 = std::min(H2, r.z1 + W.head0.k / 2);
  return r;
}

// Full-resolution output rows per band of the DPT head's end. A band's buffers take about
// 416 floats per pixel row at the released widths (28 MiB at 512 wide, 32 rows), less than the
// refinement levels held just before, so at 512x384 and 512x288 the bands cost no arena; taller
// bands would only mean fewer kernel calls.
constexpr int kDptBandRows = 32;

}  // namespace

void dpt_tail_forward(Ctx& c, const DptW& W, const float* t, int h, int w, int band, float* out) {
  ArenaScope scope(c.arena);
  band = std::max(1, std::min(band, 4 * h));
  const FuseW& fuse = W.refine[0];
  const int F = fuse.out_conv.c_in, F2 = W.head0.c_out, L = W.head2.c_out;
  const int H2 = 2 * h, W2 = 2 * w, H = 4 * h, Wd = 4 * w;
  // Window sizes: the most rows any band holds, and the most refinenet1 rows a band adds.
  int cap_p = 0, cap_new_p = 0, cap_z = 0, cap_up = 0, p_done = 0;
  for (int r0 = 0; r0 < H; r0 += band) {
    const TailRows r = tail_rows(W, H, band, r0);
    cap_p = std::max(cap_p, r.p1 - r.p0);
    cap_new_p = std::max(cap_new_p, r.p1 - std::max(p_done, r.p0));
    cap_z = std::max(cap_z, r.z1 - r.z0);
    cap_up = std::max(cap_up, r.up1 - r.up0);
    p_done = r.p1;
  }
  RowWindow p = alloc_window(c, F, W2, cap_p);       // refinenet1 output [F, H/2, W/2]
  float* p_in = c.alloc(size_t(F) * cap_new_p * W2);  // its out_conv's input: t upsampled
  RowWindow z = alloc_window(c, F2, W2, cap_z);      // head0 output [F/2, H/2, W/2]
  RowWindow zu = alloc_window(c, F2, Wd, cap_up);    // its x2 upsampling [F/2, H, W]
  float* z2 = c.alloc(size_t(L) * band * Wd);        // head2 output of one band
  // The band loop runs when planning too (moving no data): the convolutions plan their
  // scratch per band.
  const RowWindow t_all = window_of(t, F, w, 0, h);
  for (int r0 = 0; r0 < H; r0 += band) {
    const TailRows r = tail_rows(W, H, band, r0);
    // refinenet1's x2 upsampling and 1x1 out_conv, for the rows the window lacks.
    window_drop_above(c, &p, r.p0);
    if (r.p1 > p.hi) {
      const int n = r.p1 - p.hi;
      upsample_rows(c, t_all, h, p.hi, r.p1, p_in, int64_t(n) * W2);
      conv_rows(c, fuse.out_conv, window_of(p_in, F, W2, p.hi, r.p1), p.hi, r.p1, p.row(p.hi),
                p.plane());
      p.hi = r.p1;
    }
    // head0: 3x3 conv.
    window_drop_above(c, &z, r.z0);
    if (r.z1 > z.hi) {
      conv_rows(c, W.head0, p, z.hi, r.z1, z.row(z.hi), z.plane());
      z.hi = r.z1;
    }
    // x2 upsampling to full resolution.
    window_drop_above(c, &zu, r.up0);
    if (r.up1 > zu.hi) {
      upsample_rows(c, z, H2, zu.hi, r.up1, zu.row(zu.hi), zu.plane());
      zu.hi = r.up1;
    }
    // head2: 3x3 conv + ReLU, head4: 1x1 conv, straight into the band's rows of out.
    const int rows = r.out1 - r.out0;
    conv_rows(c, W.head2, zu, r.out0, r.out1, z2, int64_t(rows) * Wd, /*relu_out=*/true);
    conv_rows(c, W.head4, window_of(z2, L, Wd, r.out0, r.out1), r.out0, r.out1,
              out + int64_t(r.out0) * Wd, int64_t(H) * Wd);
  }
}

namespace {

// One DPT adapter: inputs L0 [N, Ce], L1/L2 [N, Cd] (stride ld12), L3 [N, Cd]; out [C_out, H, W].
void dpt_forward(Ctx& c, const DptW& W, const float* L0, const float* L1, const float* L2,
                 int64_t ld12, const float* L3, float* out) {
  ArenaScope scope(c.arena);
  const int h = c.gh, w = c.gw, Cd = c.cfg.dec_dim, Ce = c.cfg.enc_dim;
  const int F = W.layer_rn[0].c_out;
  // refinenet1 before its upsampling, [F, 4h, 4w]: all the full-resolution end needs.
  float* t1 = c.alloc(size_t(F) * 16 * h * w);
  {
    ArenaScope levels(c.arena);
    const int h2 = (h + 1) / 2, w2 = (w + 1) / 2;
    float* R[4];
    int rh[4] = {4 * h, 2 * h, h, h2}, rw[4] = {4 * w, 2 * w, w, w2};
    for (int i = 0; i < 4; i++) R[i] = c.alloc(size_t(F) * rh[i] * rw[i]);
    {
      // act_postprocess then layer_rn, one level at a time.
      ArenaScope s2(c.arena);
      float* tok = c.alloc(size_t(std::max(Ce, Cd)) * c.N);
      const int d0 = W.post0_conv.c_out, d1 = W.post1_conv.c_out, d2 = W.post2_conv.c_out,
                d3 = W.post3_conv.c_out;
      float* t0 = c.alloc(size_t(std::max({d0, d1, d2, d3})) * c.N);
      float* a = c.alloc(size_t(std::max({d0 * 16, d1 * 4, d2, d3})) * c.N);
      // level 0: 1x1, ConvT x4
      tokens_to_chw(c, L0, Ce, Ce, tok);
      conv(c, tok, h, w, W.post0_conv, 1, t0);
      if (!c.plan()) k::conv_transpose_k_eq_s(t0, d0, h, w, W.post0_up.w, W.post0_up.b, d0, W.post0_up.k, a);
      conv(c, a, 4 * h, 4 * w, W.layer_rn[0], 1, R[0]);
      // level 1: 1x1, ConvT x2
      tokens_to_chw(c, L1, ld12, Cd, tok);
      conv(c, tok, h, w, W.post1_conv, 1, t0);
      if (!c.plan()) k::conv_transpose_k_eq_s(t0, d1, h, w, W.post1_up.w, W.post1_up.b, d1, W.post1_up.k, a);
      conv(c, a, 2 * h, 2 * w, W.layer_rn[1], 1, R[1]);
      // level 2: 1x1
      tokens_to_chw(c, L2, ld12, Cd, tok);
      conv(c, tok, h, w, W.post2_conv, 1, a);
      conv(c, a, h, w, W.layer_rn[2], 1, R[2]);
      // level 3: 1x1, 3x3 stride 2
      tokens_to_chw(c, L3, Cd, Cd, tok);
      conv(c, tok, h, w, W.post3_conv, 1, t0);
      conv(c, t0, h, w, W.post3_down, 2, a);
      conv(c, a, h2, w2, W.layer_rn[3], 1, R[3]);
    }
    float* p4full = c.alloc(size_t(F) * 4 * h2 * w2);
    float* p4 = c.alloc(size_t(F) * h * w);
    fuse_forward(c, R[3], nullptr, h2, w2, W.refine[3], p4full);
    crop_chw(c, p4full, F, 2 * h2, 2 * w2, h, w, p4);  // refinenet4 output cropped to level 2
    float* p3 = c.alloc(size_t(F) * 4 * h * w);
    fuse_forward(c, p4, R[2], h, w, W.refine[2], p3);
    float* p2 = c.alloc(size_t(F) * 16 * h * w);
    fuse_forward(c, p3, R[1], 2 * h, 2 * w, W.refine[1], p2);
    fuse_rcu_forward(c, p2, R[0], 4 * h, 4 * w, W.refine[0], t1);
  }
  // refinenet1's upsampling and out_conv, head0, upsampling, head2, head4: by row bands.
  dpt_tail_forward(c, W, t1, 4 * h, 4 * w, kDptBandRows, out);
}

// ---------------------------------------------------------------------------------------------
// Pose

void pose_postprocess(const float* r, float* pose, float* c2w) {
  const float tx = r[0], ty = r[1], tz = r[2];
  const float d = std::sqrt(tx * tx + ty * ty + tz * tz);
  const float f = std::expm1(d) / std::max(d, 1e-8f);
  pose[0] = tx * f;
  pose[1] = ty * f;
  pose[2] = tz * f;
  float qw = r[3], qx = r[4], qy = r[5], qz = r[6];
  const float qn = std::max(std::sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12f);
  qw /= qn; qx /= qn; qy /= qn; qz /= qn;
  if (qw < 0) { qw = -qw; qx = -qx; qy = -qy; qz = -qz; }
  pose[3] = qw; pose[4] = qx; pose[5] = qy; pose[6] = qz;
  const float s = 2.0f / (qw * qw + qx * qx + qy * qy + qz * qz);
  const float R[9] = {1 - s * (qy * qy + qz * qz), s * (qx * qy - qz * qw), s * (qx * qz + qy * qw),
                      s * (qx * qy + qz * qw), 1 - s * (qx * qx + qz * qz), s * (qy * qz - qx * qw),
                      s * (qx * qz - qy * qw), s * (qy * qz + qx * qw), 1 - s * (qx * qx + qy * qy)};
  for (int i = 0; i < 3; i++) {
    for (int j = 0; j < 3; j++) c2w[i * 4 + j] = R[i * 3 + j];
    c2w[i * 4 + 3] = pose[i];
  }
  c2w[12] = c2w[13] = c2w[14] = 0.0f;
  c2w[15] = 1.0f;
}

void pose_head_forward(Ctx& c, const float* ptok, StreamState* s) {
  ArenaScope scope(c.arena);
  const MlpW& W = c.w.pose_head;
  float* h = c.alloc(size_t(W.fc1.out()));
  float* r = c.alloc(size_t(W.fc2.out()));
  linear(c, ptok, 1, W.fc1.in(), W.fc1, h, W.fc1.out(), k::Epilogue::gelu);
  linear(c, h, 1, W.fc1.out(), W.fc2, r, W.fc2.out());
  c.report("pose_raw", 0, r, 7);
  if (!c.plan()) pose_postprocess(r, s->pose, s->c2w);
}

// The dense maps asked for (the others are not computed).
unsigned map_outputs(const Ctx& c) {
  return c.outputs & (output_self | output_world | output_rgb);
}

// The pose, then the dense heads of the maps asked for (StreamOptions::outputs).
void heads_forward(Ctx& c, StreamState* s, const float* enc_out, const DecoderOut& d) {
  ArenaScope scope(c.arena);
  const int Cd = c.cfg.dec_dim, N = c.N;
  const float* ptok = d.f_out;
  const float* T = d.f_out + Cd;
  pose_head_forward(c, ptok, s);
  const unsigned maps = map_outputs(c);
  if (!maps) return;
  // World-frame branch: its tokens are modulated by the pose token first.
  float* Tx = nullptr;
  if (maps & output_world) {
    Tx = c.alloc(size_t(N) * Cd);
    final_transform_forward(c, *s, T, ptok, Tx);
  }
  const size_t HW = size_t(c.H) * c.W;
  float* raw = c.alloc((maps == output_rgb ? 3 : 4) * HW);
  if (c.cfg.head_type == HeadType::linear) {
    if (maps & output_self) {
      linear_head_forward(c, T, c.w.lin_self, raw);
      postprocess_map(c, raw, MapKind::pts_conf, /*pos_z=*/true, s->pts_self, s->conf_self);
    }
    if (maps & output_world) {
      linear_head_forward(c, Tx, c.w.lin_cross, raw);
      postprocess_map(c, raw, MapKind::pts_conf, false, s->pts_other, s->conf_other);
    }
    if (maps & output_rgb) {
      linear_head_forward(c, T, c.w.lin_rgb, raw);
      postprocess_map(c, raw, MapKind::rgb, false, s->rgb, nullptr);
    }
  } else {
    const float* h1 = d.hook1 + Cd;
    const float* h2 = d.hook2 + Cd;
    if (maps & output_self) {
      dpt_forward(c, c.w.dpt_self, enc_out, h1, h2, Cd, T, raw);
      c.report("dpt_self_raw", 0, raw, 4 * HW);
      postprocess_map(c, raw, MapKind::pts_conf, false, s->pts_self, s->conf_self);
    }
    if (maps & output_world) {
      dpt_forward(c, c.w.dpt_cross, enc_out, h1, h2, Cd, Tx, raw);
      c.report("dpt_cross_raw", 0, raw, 4 * HW);
      postprocess_map(c, raw, MapKind::pts_conf, false, s->pts_other, s->conf_other);
    }
    if (maps & output_rgb) {
      dpt_forward(c, c.w.dpt_rgb, enc_out, h1, h2, Cd, T, raw);
      c.report("dpt_rgb_raw", 0, raw, 3 * HW);
      postprocess_map(c, raw, MapKind::rgb, false, s->rgb, nullptr);
    }
  }
}

}  // namespace

// ---------------------------------------------------------------------------------------------

GateParams resolve_gate(const GateOptions& o, const ModelConfig& cfg) {
  GateParams p;
  p.enabled = o.enabled;
  p.streaming = o.mode == GateMode::streaming;
  p.beta = o.beta;
  p.tau = o.tau;
  p.l0 = o.layer_begin;
  p.l1 = o.layer_end < 0 ? cfg.dec_depth / 2 : o.layer_end;
  p.agg0 = o.agg_begin;
  p.agg1 = o.agg_end < 0 ? cfg.dec_depth : o.agg_end;
  p.self = o.gate_self;
  p.state = o.gate_state;
  p.img = o.gate_img;
  p.score_override = o.score_override;
  return p;
}

void stream_state_init(Ctx& c, StreamState* s) {
  const ModelConfig& cfg = c.cfg;
  const size_t HW = size_t(c.H) * c.W;
  const int S = cfg.state_size, Cd = cfg.dec_dim;
  s->state = c.alloc(size_t(S) * Cd);
  s->mem = c.alloc(size_t(cfg.mem_size) * cfg.mem_dim);
  s->init_state = c.alloc(size_t(S) * Cd);
  s->img_pos = c.arena.alloc_i32(size_t(c.N + 1) * 2);
  s->state_pos = c.arena.alloc_i32(size_t(S) * 2);
  if (c.outputs & output_self) {
    s->pts_self = c.alloc(HW * 3);
    s->conf_self = c.alloc(HW);
  }
  if (c.outputs & output_world) {
    s->pts_other = c.alloc(HW * 3);
    s->conf_other = c.alloc(HW);
  }
  if (c.outputs & output_rgb) s->rgb = c.alloc(HW * 3);
  if (c.outputs & output_motion) s->motion = c.alloc(size_t(c.N));
  s->g_next = c.alloc(size_t(c.N + 1));
  linear(c, c.w.register_tokens, S, cfg.enc_dim, c.w.decoder_embed_state, s->init_state, Cd);
  if (c.plan()) return;
  s->img_pos[0] = -1;  // pose token
  s->img_pos[1] = -1;
  for (int n = 0; n < c.N; n++) {
    s->img_pos[2 * (n + 1)] = n / c.gw;
    s->img_pos[2 * (n + 1) + 1] = n % c.gw;
  }
  for (int i = 0; i < S; i++) {
    s->state_pos[2 * i] = i / cfg.state_pos_width;
    s->state_pos[2 * i + 1] = i % cfg.state_pos_width;
  }
  stream_state_reset(c, s);
}

void stream_state_reset(Ctx& c, StreamState* s) {
  if (c.plan()) return;
  const ModelConfig& cfg = c.cfg;
  std::memcpy(s->state, s->init_state, sizeof(float) * size_t(cfg.state_size) * cfg.dec_dim);
  std::memcpy(s->mem, c.w.mem_init, sizeof(float) * size_t(cfg.mem_size) * cfg.mem_dim);
  if (s->motion) std::memset(s->motion, 0, sizeof(float) * size_t(c.N));
  std::memset(s->g_next, 0, sizeof(float) * size_t(c.N + 1));
  s->gated = false;
}

namespace {
// Accumulates wall time into one stage after another (nothing in plan mode).
class StageTimer {
 public:
  StageTimer(const Ctx& c, double* first) : on_(!c.plan()), dst_(first), t0_(clock::now()) {}
  void next(double* dst) {
    stop();
    dst_ = dst;
  }
  void stop() {
    const auto t1 = clock::now();
    if (on_ && dst_) *dst_ += std::chrono::duration<double, std::milli>(t1 - t0_).count();
    t0_ = t1;
    dst_ = nullptr;
  }
  ~StageTimer() { stop(); }

 private:
  using clock = std::chrono::steady_clock;
  bool on_;
  double* dst_;
  clock::time_point t0_;
};
}  // namespace

void frame_forward(Ctx& c, StreamState* s, const float* image_chw, int t) {
  s->timing = StageTimes();
  ArenaScope scope(c.arena);
  const ModelConfig& cfg = c.cfg;
  const int N = c.N, Ce = cfg.enc_dim, Cd = cfg.dec_dim, S = cfg.state_size;
  float* enc_out = c.alloc(size_t(N) * Ce);
  float* gfeat = c.alloc(size_t(Ce));
  float* ptok_in = c.alloc(size_t(Cd));
  DecoderOut d;
  d.f_out = c.alloc(size_t(N + 1) * Cd);
  d.s_out = c.alloc(size_t(S) * Cd);
  const bool dpt_maps = cfg.head_type == HeadType::dpt && map_outputs(c);  // need the hooks
  d.hook1 = dpt_maps ? c.alloc(size_t(N + 1) * Cd) : nullptr;
  d.hook2 = dpt_maps ? c.alloc(size_t(N + 1) * Cd) : nullptr;
  float* mem_new = c.alloc(size_t(cfg.mem_size) * cfg.mem_dim);

  StageTimer timer(c, &s->timing.encoder_ms);
  encoder_forward(c, *s, image_chw, enc_out);
  timer.next(&s->timing.retriever_ms);
  if (!c.plan()) {  // global image feature: mean over patches of the encoder output
    for (int ch = 0; ch < Ce; ch++) gfeat[ch] = 0.0f;
    for (int n = 0; n < N; n++)
      for (int ch = 0; ch < Ce; ch++) gfeat[ch] += enc_out[size_t(n) * Ce + ch];
    for (int ch = 0; ch < Ce; ch++) gfeat[ch] /= float(N);
  }
  if (t == 0)
    copy(c, ptok_in, c.w.pose_token, size_t(Cd));
  else
    pose_retriever_inquire(c, gfeat, s->mem, ptok_in);

  // Decoder, with MUT3R gating when enabled.
  const GateParams& gp = c.gate;
  DecoderGating gate;
  float* g = gp.enabled ? c.alloc(size_t(N + 1)) : nullptr;
  float* recv = gp.enabled ? c.alloc(size_t(N + 1)) : nullptr;
  float* key_bias = gp.enabled ? c.alloc(size_t(N + 1)) : nullptr;
  float* row_scale = gp.enabled ? c.alloc(size_t(N + 1)) : nullptr;
  s->gated = false;
  if (gp.enabled && gp.score_override) {
    if (!c.plan()) {
      g[0] = 0.0f;
      std::memcpy(g + 1, gp.score_override, sizeof(float) * size_t(N));
    }
    gate.g = g;
    s->gated = true;
  } else if (gp.enabled && !gp.streaming) {
    // Probe: the ungated decoder gives this frame's score; heads and memory are not run.
    if (!c.plan()) std::memset(recv, 0, sizeof(float) * size_t(N + 1));
    DecoderGating probe;
    probe.recv = recv;
    probe.probe_only = true;
    timer.next(&s->timing.probe_ms);
    decoder_forward(c, *s, s->state, ptok_in, enc_out, d, probe);
    motion_score(c, recv, g, "g");
    gate.g = g;
    s->gated = true;
  } else if (gp.enabled && t > 0) {
    copy(c, g, s->g_next, size_t(N + 1));  // score of the previous frame's pass
    c.report("g", 0, g + 1, size_t(N));
    gate.g = g;
    s->gated = true;
  }
  if (gate.g) {
    gate_tables(c, gate.g, key_bias, row_scale);
    gate.state_key_bias = key_bias;
    gate.img_row_scale = row_scale;
  }
  const bool streaming_probe = gp.enabled && gp.streaming && !gp.score_override;
  if (streaming_probe) {
    if (!c.plan()) std::memset(recv, 0, sizeof(float) * size_t(N + 1));
    gate.recv = recv;
  }
  timer.next(&s->timing.decoder_ms);
  decoder_forward(c, *s, s->state, ptok_in, enc_out, d, gate);
  if (streaming_probe) {
    motion_score(c, recv, s->g_next, "g_next");  // gates the next frame
  }
  if (s->motion && !c.plan()) {
    for (int k = 0; k < N; k++) s->motion[k] = s->gated ? gate.g[1 + k] : 0.0f;
  }
  if (d.hook1) c.report("head_in_1", 0, d.hook1 + Cd, size_t(N) * Cd);
  if (d.hook2) c.report("head_in_2", 0, d.hook2 + Cd, size_t(N) * Cd);
  c.report("head_in_3", 0, d.f_out, size_t(N + 1) * Cd);
  timer.next(&s->timing.retriever_ms);
  pose_retriever_update(c, gfeat, d.f_out, s->mem, mem_new);
  timer.next(&s->timing.heads_ms);
  heads_forward(c, s, enc_out, d);
  timer.stop();

  copy(c, s->state, d.s_out, size_t(S) * Cd);
  copy(c, s->mem, mem_new, size_t(cfg.mem_size) * cfg.mem_dim);
  c.report("state_new", 0, s->state, size_t(S) * Cd);
  c.report("mem_new", 0, s->mem, size_t(cfg.mem_size) * cfg.mem_dim);
}

}  // namespace mut3r
