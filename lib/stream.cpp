// Model (weights) and Stream (per-sequence state + arena): the C++ API.
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <new>

#include "gguf.h"
#include "huge_pages.h"
#include "kernels.h"
#include "model.h"
#include "weights.h"
#include "mut3r/mut3r.h"

namespace mut3r {

namespace {
Status fail(std::string* err, Status s, const std::string& msg) {
  if (err) *err = msg;
  return s;
}

// Index of the first NaN or infinity of x[0..n), or n. The bits' exponent field (all ones
// only for those), in blocks whose test vectorises; the position only once one is found.
size_t first_non_finite(const float* x, size_t n) {
  constexpr uint32_t kExp = 0x7f800000u;
  constexpr size_t kBlock = 1024;
  for (size_t b = 0; b < n; b += kBlock) {
    const size_t e = b + kBlock < n ? b + kBlock : n;
    uint32_t bad = 0;
    for (size_t i = b; i < e; i++) {
      uint32_t u;
      std::memcpy(&u, x + i, 4);
      bad |= uint32_t((u & kExp) == kExp);
    }
    if (bad)
      for (size_t i = b; i < e; i++)
        if (!std::isfinite(x[i])) return i;
  }
  return n;
}
}  // namespace

// ---------------------------------------------------------------------------------------------
// Model

Model::Model() = default;
Model::~Model() = default;

Status Model::load(const std::string& path, std::string* err) {
  return load(path, WeightStorage::map, err);
}

Status Model::load(const std::string& path, WeightStorage storage, std::string* err) {
  file_.reset(new (std::nothrow) GgufFile());
  if (!file_) return fail(err, Status::out_of_memory, "out of memory");
  Status s = file_->open(path, err, storage == WeightStorage::read);
  if (s != Status::ok) {
    file_.reset();
    return s;
  }
  return finish_load(err);
}

Status Model::load_memory(const void* data, size_t size, std::string* err) {
  file_.reset(new (std::nothrow) GgufFile());
  if (!file_) return fail(err, Status::out_of_memory, "out of memory");
  Status s = file_->open_memory(data, size, err);
  if (s != Status::ok) {
    file_.reset();
    return s;
  }
  return finish_load(err);
}

Status Model::finish_load(std::string* err) {
  std::string e;
  Status s = config_from_gguf(*file_, &cfg_, &e);
  if (s == Status::ok) s = validate_tensors(*file_, cfg_, &e);
  if (s == Status::ok) {
    weights_.reset(new (std::nothrow) ModelWeights());
    if (!weights_) s = Status::out_of_memory, e = "out of memory";
  }
  if (s == Status::ok) s = bind_weights(*file_, cfg_, weights_.get(), &e);
  if (s != Status::ok) {
    weights_.reset();
    file_.reset();
    return fail(err, s, e);
  }
  return Status::ok;
}

bool Model::loaded() const { return weights_ != nullptr; }
const ModelConfig& Model::config() const { return cfg_; }
size_t Model::weight_bytes() const { return weights_ ? weights_->bytes : 0; }
const ModelWeights& Model::weights() const { return *weights_; }

// ---------------------------------------------------------------------------------------------
// Stream

struct Stream::Impl {
  const ModelConfig* cfg = nullptr;
  const ModelWeights* weights = nullptr;
  StreamOptions opt;
  int threads = 1;  // the kernels' thread count, fixed at creation (the arena is planned for it)
  Arena arena;
  StreamState state;
  HugePageBuffer owned;  // arena memory we allocated (empty if the caller's)
  uint8_t* base = nullptr;
  size_t bytes = 0;
  size_t persistent_mark = 0;
  int frames = 0;
  int gh = 0, gw = 0;

  Ctx ctx() {
    Ctx c{arena, *cfg, *weights, resolve_gate(opt.gate, *cfg)};
    c.outputs = opt.outputs;
    c.attention = opt.attention;
    c.tap = opt.tap;
    c.tap_user = opt.tap_user;
    c.H = opt.height;
    c.W = opt.width;
    c.gh = gh;
    c.gw = gw;
    c.N = gh * gw;
    return c;
  }
};

Stream::Stream() = default;
Stream::~Stream() = default;

namespace {

Status check_options(const ModelConfig& cfg, const StreamOptions& opt, std::string* err) {
  const int p = cfg.patch_size;
  if (opt.width <= 0 || opt.height <= 0 || opt.width % p || opt.height % p)
    return fail(err, Status::invalid_argument,
                "input size " + std::to_string(opt.width) + "x" + std::to_string(opt.height) +
                    " must be positive multiples of the patch size " + std::to_string(p));
  if (opt.width > 8192 || opt.height > 8192)
    return fail(err, Status::invalid_argument, "input size is larger than 8192 pixels");
  if (opt.threads < 0) return fail(err, Status::invalid_argument, "threads must be >= 0");
  if (opt.outputs & ~unsigned(output_all))
    return fail(err, Status::invalid_argument,
                "outputs has bits that name no output: " + std::to_string(opt.outputs));
  if (int(opt.attention) < 0 || int(opt.attention) > int(AttentionPrecision::bf16))
    return fail(err, Status::invalid_argument,
                "attention precision " + std::to_string(int(opt.attention)) + " is none of auto, f32, bf16");
  const GateOptions& g = opt.gate;
  const int D = cfg.dec_depth;
  const GateParams gp = resolve_gate(g, cfg);
  if (g.enabled) {
    if (!(g.beta >= 0.0f) || !std::isfinite(g.beta))
      return fail(err, Status::invalid_argument, "gate beta must be a finite value >= 0");
    if (!std::isfinite(g.tau)) return fail(err, Status::invalid_argument, "gate tau must be finite");
    if (gp.l0 < 0 || gp.l1 > D || gp.l0 > gp.l1)
      return fail(err, Status::invalid_argument,
                  "gate layers " + std::to_string(gp.l0) + ":" + std::to_string(gp.l1) +
                      " must satisfy 0 <= L0 <= L1 <= " + std::to_string(D));
    if (gp.agg0 < 0 || gp.agg1 > D || gp.agg0 >= gp.agg1)
      return fail(err, Status::invalid_argument,
                  "score layers must be a non-empty range within 0:" + std::to_string(D));
  }
  return Status::ok;
}

Status check_options(const Model& model, const StreamOptions& opt, std::string* err) {
  if (!model.loaded()) return fail(err, Status::invalid_argument, "model is not loaded");
  return check_options(model.config(), opt, err);
}

void init_impl(Stream::Impl& im, const ModelConfig& cfg, const ModelWeights& w,
               const StreamOptions& opt) {
  im.cfg = &cfg;
  im.weights = &w;
  im.opt = opt;
  im.gh = opt.height / cfg.patch_size;
  im.gw = opt.width / cfg.patch_size;
}

// Plans persistent buffers + one frame; returns the peak and the persistent mark.
size_t plan_bytes(Stream::Impl& im, size_t* persistent) {
  im.arena.begin_plan();
  Ctx c = im.ctx();
  StreamState st;
  stream_state_init(c, &st);
  *persistent = im.arena.mark();
  frame_forward(c, &st, nullptr, 0);
  frame_forward(c, &st, nullptr, 1);
  return im.arena.peak();
}

}  // namespace

bool attention_precision_from_name(const std::string& name, AttentionPrecision* out) {
  if (name == "auto") *out = AttentionPrecision::automatic;
  else if (name == "f32") *out = AttentionPrecision::f32;
  else if (name == "bf16") *out = AttentionPrecision::bf16;
  else return false;
  return true;
}

std::string attention_precision_description(AttentionPrecision p) {
  const char* path = kernels::attention_bf16_path();
  const std::string bf16 = std::string("bf16 (") + (path ? path : "rounded fp32 operands") + ")";
  switch (p) {
    case AttentionPrecision::f32: return "f32";
    case AttentionPrecision::bf16: return bf16;
    case AttentionPrecision::automatic: break;
  }
  return path ? "auto: " + bf16 + " after Q8_0 projections, else f32" : "auto: f32 (no bf16 dot product here)";
}

unsigned output_flag(const std::string& name) {
  if (name == "self") return output_self;
  if (name == "world") return output_world;
  if (name == "rgb") return output_rgb;
  if (name == "motion") return output_motion;
  return 0;
}

Status Stream::plan_arena_bytes(const Model& model, const StreamOptions& opt, size_t* bytes,
                                std::string* err) {
  Status s = check_options(model, opt, err);
  if (s != Status::ok) return s;
  Impl im;
  init_impl(im, model.config(), model.weights(), opt);
  if (opt.threads > 0) kernels::set_threads(opt.threads);
  size_t persistent = 0;
  *bytes = plan_bytes(im, &persistent);
  return Status::ok;
}

Status Stream::plan_arena_bytes(const ModelConfig& cfg, const StreamOptions& opt, size_t* bytes,
                                std::string* err) {
  std::string e;
  if (!validate_config(cfg, &e))
    return fail(err, Status::invalid_argument, "bad model config: " + e);
  Status s = check_options(cfg, opt, err);
  if (s != Status::ok) return s;
  ModelWeights shapes;
  s = bind_weight_shapes(cfg, &shapes, &e);
  if (s != Status::ok) return fail(err, s, e);
  Impl im;
  init_impl(im, cfg, shapes, opt);
  if (opt.threads > 0) kernels::set_threads(opt.threads);
  size_t persistent = 0;
  *bytes = plan_bytes(im, &persistent);
  return Status::ok;
}

Status Stream::create(const Model& model, const StreamOptions& opt, std::string* err) {
  Status s = check_options(model, opt, err);
  if (s != Status::ok) return s;
  std::unique_ptr<Impl> im(new (std::nothrow) Impl());
  if (!im) return fail(err, Status::out_of_memory, "out of memory");
  init_impl(*im, model.config(), model.weights(), opt);
  im->threads = opt.threads > 0 ? opt.threads : kernels::max_threads();
  kernels::set_threads(im->threads);
  im->bytes = plan_bytes(*im, &im->persistent_mark);
  if (opt.arena) {
    if (reinterpret_cast<uintptr_t>(opt.arena) % Arena::kAlign)
      return fail(err, Status::invalid_argument, "caller arena must be 64-byte aligned");
    if (opt.arena_size < im->bytes)
      return fail(err, Status::out_of_memory,
                  "caller arena has " + std::to_string(opt.arena_size) + " bytes, " +
                      std::to_string(im->bytes) + " needed");
    im->base = static_cast<uint8_t*>(opt.arena);
  } else {
    // On 2 MiB pages where the system gives them: every frame walks the whole arena.
    if (!im->owned.allocate(im->bytes))
      return fail(err, Status::out_of_memory,
                  "cannot allocate an arena of " + std::to_string(im->bytes) + " bytes");
    im->base = static_cast<uint8_t*>(im->owned.data());
  }
  // Touch every page once now, so that no frame pays for first-touch page faults.
  std::memset(im->base, 0, im->bytes);
  im->arena.begin_run(im->base, im->bytes);
  Ctx c = im->ctx();
  stream_state_init(c, &im->state);
  impl_ = std::move(im);
  return Status::ok;
}

Status Stream::step(const float* image_chw, FrameOutputs* out, std::string* err) {
  if (!impl_) return fail(err, Status::invalid_argument, "stream is not created");
  if (!image_chw) return fail(err, Status::invalid_argument, "image is null");
  Impl& im = *impl_;
  // A NaN or infinity would reach the recurrent state and every later frame: refused before
  // anything runs, the stream as it was.
  const size_t plane = size_t(im.opt.width) * size_t(im.opt.height);
  const size_t bad = first_non_finite(image_chw, 3 * plane);
  if (bad < 3 * plane)
    return fail(err, Status::invalid_argument,
                "image has a non-finite value (" + std::string(std::isnan(image_chw[bad]) ? "NaN" : "infinity") +
                    ") at channel " + std::to_string(bad / plane) + ", row " +
                    std::to_string(bad % plane / size_t(im.opt.width)) + ", column " +
                    std::to_string(bad % size_t(im.opt.width)) + "; frame not run, stream unchanged");
  Ctx c = im.ctx();
  kernels::set_threads(im.threads);  // this thread's kernels: the count the arena was planned for
  im.arena.release(im.persistent_mark);
  frame_forward(c, &im.state, image_chw, im.frames);
  if (im.arena.overflowed())
    return fail(err, Status::out_of_memory, "arena overflow (planning error)");
  const int t = im.frames++;
  if (out) {
    const StreamState& s = im.state;
    out->width = im.opt.width;
    out->height = im.opt.height;
    out->grid_w = im.gw;
    out->grid_h = im.gh;
    out->pts3d_in_self_view = s.pts_self;
    out->conf_self = s.conf_self;
    out->pts3d_in_other_view = s.pts_other;
    out->conf = s.conf_other;
    out->rgb = s.rgb;
    std::memcpy(out->camera_pose, s.pose, sizeof(s.pose));
    std::memcpy(out->camera_c2w, s.c2w, sizeof(s.c2w));
    out->motion = s.motion;
    out->gated = s.gated;
    out->timing = s.timing;
    out->frame_index = t;
  }
  return Status::ok;
}

void Stream::reset() {
  if (!impl_) return;
  Ctx c = impl_->ctx();
  stream_state_reset(c, &impl_->state);
  impl_->frames = 0;
}

size_t Stream::arena_bytes() const { return impl_ ? impl_->bytes : 0; }
int Stream::frames_done() const { return impl_ ? impl_->frames : 0; }

}  // namespace mut3r
