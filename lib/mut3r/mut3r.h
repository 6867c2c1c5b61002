// mut3r: CUT3R streaming 3-D reconstruction with MUT3R motion gating. C++ API.
//
//   mut3r::Model model;                       // immutable weights (mmap'd GGUF)
//   model.load("cut3r.gguf", &err);
//   mut3r::StreamOptions opt; opt.width = 512; opt.height = 384;
//   mut3r::Stream stream;
//   stream.create(model, opt, &err);          // plans the arena: the only allocation
//   mut3r::FrameOutputs out;
//   stream.step(image_chw, &out);             // no heap allocation per frame
//
// All functions return a Status; on failure *err (if given) says why. No exceptions.
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>

#include "mut3r/model_config.h"
#include "mut3r/status.h"

namespace mut3r {

class GgufFile;
struct ModelWeights;

// How Model::load brings the weights into memory. map (default): the file mapped read-only,
// no copy, pages shared with the page cache, all of them mapped in at load (so that the first
// frame does not fault them in). read: the file read into the process's own
// memory (2 MiB pages where the kernel gives them, read-only afterwards): a copy at load, the
// same resident size, fewer TLB misses; it helps where the weights that are read once a frame
// stall on 4 KiB page misses (measured on a virtual machine: docs/benchmarks.md).
enum class WeightStorage : int { map = 0, read = 1 };

class Model {
 public:
  Model();
  ~Model();
  Model(const Model&) = delete;
  Model& operator=(const Model&) = delete;

  // Maps a GGUF file read-only and validates every tensor.
  Status load(const std::string& path, std::string* err = nullptr);
  // The same with a choice of how the weights come into memory (WeightStorage).
  Status load(const std::string& path, WeightStorage storage, std::string* err = nullptr);
  // Uses a caller-owned GGUF blob in place (for weights embedded in the binary). The blob's
  // address must be a multiple of 4 (64 is best: as a mapped file); else invalid_argument.
  Status load_memory(const void* data, size_t size, std::string* err = nullptr);

  bool loaded() const;
  const ModelConfig& config() const;
  size_t weight_bytes() const;
  const ModelWeights& weights() const;  // engine internal

 private:
  Status finish_load(std::string* err);
  std::unique_ptr<GgufFile> file_;
  std::unique_ptr<ModelWeights> weights_;
  ModelConfig cfg_;
};

// Intermediate tensors reported to a tap (tests, debugging). `name` is e.g. "enc_out",
// "dec_img_layer" (index = layer), "state_new"; data is valid during the call only.
using TapFn = void (*)(void* user, const char* name, int index, const float* data, size_t n);

// MUT3R motion gating (docs/gating.md). The score g of each patch comes from the attention
// it receives in the decoder's image self-attention; layers [layer_begin, layer_end) are then
// biased so that moving content does not leak into the state and the pose.
enum class GateMode : int {
  two_pass = 0,   // probe pass (decoder only, ungated) then the gated pass: exact, default
  streaming = 1,  // one pass: frame t is gated with the score of frame t-1's pass
};
struct GateOptions {
  bool enabled = true;     // false: plain CUT3R
  float beta = 1.0f;       // gate sharpness; 0 disables the effect
  float tau = 1.0f;        // sigmoid temperature of the score
  int layer_begin = 0;     // gated decoder blocks [layer_begin, layer_end)
  int layer_end = -1;      // -1: dec_depth / 2
  int agg_begin = 0;       // layers whose self-attention feeds the score
  int agg_end = -1;        // -1: dec_depth
  bool gate_self = true;   // image self-attention, pairwise
  bool gate_state = true;  // image-to-state: state queries, per image key
  bool gate_img = true;    // state-to-image: image query rows scaled
  GateMode mode = GateMode::two_pass;
  // Optional [grid_h * grid_w] score used instead of the probe's for every frame (an external
  // motion prior, or a fixed map for experiments); must stay valid while the stream lives.
  const float* score_override = nullptr;
};

// The maps a stream computes (StreamOptions::outputs, an OR of these). A map that is not asked
// for is not computed (its head branch is skipped: the world map's branch includes the
// final_transform blocks), takes no arena, and its FrameOutputs pointer is null. The camera
// pose and the recurrent state are computed on every frame whatever is asked: the state (and
// so every later frame) never depends on the selection, and the pose head costs next to
// nothing.
enum OutputFlags : unsigned {
  output_self = 1u << 0,    // pts3d_in_self_view, conf_self: points in the frame's camera
  output_world = 1u << 1,   // pts3d_in_other_view, conf: points in the world (first) frame
  output_rgb = 1u << 2,     // rgb
  output_motion = 1u << 3,  // motion: the MUT3R score (computed for gating all the same)
  output_all = output_self | output_world | output_rgb | output_motion,
};
// The flag named "self", "world", "rgb" or "motion" (the names of mut3r_edge --outputs), or 0.
unsigned output_flag(const std::string& name);

// Precision of the attention products q k^T and p v (StreamOptions::attention). Scores,
// softmax, its sums and the MUT3R probe are fp32 in every mode.
enum class AttentionPrecision : int {
  automatic = 0,  // bf16 where q, k and v come from Q8_0 weights and the CPU has a bf16 dot
                  // product (kernels::attention_bf16_path()), f32 elsewhere
  f32 = 1,        // fp32 products everywhere
  bf16 = 2,       // bf16 operands, fp32 sums, everywhere (a CPU without a bf16 dot product
                  // rounds fp32 operands: same values, no faster)
};
// The precision named "auto", "f32" or "bf16" (mut3r_edge --attention); false if none.
bool attention_precision_from_name(const std::string& name, AttentionPrecision* out);
// What that precision runs on this CPU's kernel variant, for logs: "f32", "bf16 (avx512-bf16)",
// "bf16 (rounded fp32 operands)", "auto: bf16 (avx512-bf16) after Q8_0 projections, else f32"
// or "auto: f32 (no bf16 dot product here)".
std::string attention_precision_description(AttentionPrecision p);

struct StreamOptions {
  int width = 0;    // fixed input size in pixels, multiples of the patch size
  int height = 0;
  // Kernel threads for this stream's frames (0: OpenMP's default at create()); streams of one
  // model may be stepped at once from different threads, each with its own count.
  int threads = 0;
  unsigned outputs = output_all;  // OutputFlags; 0: pose and state only
  AttentionPrecision attention = AttentionPrecision::automatic;
  // Optional caller-owned arena (aligned to 64 bytes); if null, the stream allocates one at
  // create(). Use Stream::plan_arena_bytes to size it.
  void* arena = nullptr;
  size_t arena_size = 0;
  GateOptions gate;
  TapFn tap = nullptr;
  void* tap_user = nullptr;
};

// Wall time of one frame's stages, in milliseconds.
struct StageTimes {
  double encoder_ms = 0;    // patch embedding + encoder
  double retriever_ms = 0;  // pose retriever read + memory write
  double probe_ms = 0;      // MUT3R two-pass probe (decoder only)
  double decoder_ms = 0;    // the decoder pass that feeds the heads
  double heads_ms = 0;      // pose, world conditioning, dense heads, post-processing
  double total_ms() const { return encoder_ms + retriever_ms + probe_ms + decoder_ms + heads_ms; }
};

// One frame's outputs: views into the stream's arena, valid until the next step()/reset().
// A map not asked for in StreamOptions::outputs is null (it was not computed).
struct FrameOutputs {
  int width = 0, height = 0;             // H x W pixels
  int grid_w = 0, grid_h = 0;            // patch grid
  const float* pts3d_in_self_view = nullptr;   // [H, W, 3]; null without output_self
  const float* conf_self = nullptr;            // [H, W];    null without output_self
  const float* pts3d_in_other_view = nullptr;  // [H, W, 3]; null without output_world
  const float* conf = nullptr;                 // [H, W];    null without output_world
  const float* rgb = nullptr;                  // [H, W, 3], in [-1, 1]; null without output_rgb
  float camera_pose[7] = {};                   // tx ty tz qw qx qy qz (camera-to-world); always
  float camera_c2w[16] = {};                   // row-major 4x4; always
  // [grid_h, grid_w] MUT3R score g that gated this frame (0: not gated); null without
  // output_motion.
  const float* motion = nullptr;
  bool gated = false;             // whether this frame was gated
  StageTimes timing;
  int frame_index = 0;
};

class Stream {
 public:
  Stream();
  ~Stream();
  Stream(const Stream&) = delete;
  Stream& operator=(const Stream&) = delete;

  // Arena bytes a stream with these options needs (no allocation beyond planning).
  static Status plan_arena_bytes(const Model& model, const StreamOptions& opt, size_t* bytes,
                                 std::string* err = nullptr);
  // The same from the architecture alone, no weights needed (e.g. released_model_config()):
  // the arena depends on the shapes and on which weights are Q8_0 (their int8 path takes
  // scratch), never on the values; this plans as if every matrix and convolution were
  // Q8_0, an upper bound for any file of the architecture.
  static Status plan_arena_bytes(const ModelConfig& cfg, const StreamOptions& opt, size_t* bytes,
                                 std::string* err = nullptr);

  Status create(const Model& model, const StreamOptions& opt, std::string* err = nullptr);
  // image: normalised [3, H, W] float in [-1, 1] (see preprocess_image()). An image with a NaN
  // or infinity is refused (invalid_argument, the stream unchanged): it would poison the state.
  Status step(const float* image_chw, FrameOutputs* out, std::string* err = nullptr);
  // Restart the sequence: the next step() is frame 0 again.
  void reset();

  size_t arena_bytes() const;
  int frames_done() const;

  struct Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace mut3r
