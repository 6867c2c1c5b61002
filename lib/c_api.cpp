// The C API (mut3r/mut3r_c.h) over the C++ engine. Every entry point catches everything:
// no exception leaves this file.
#include "mut3r/mut3r_c.h"

#include <cstdio>
#include <cstring>
#include <exception>
#include <new>
#include <string>

#include "mut3r/image.h"
#include "mut3r/mut3r.h"

struct mut3r_model {
  mut3r::Model model;
};

struct mut3r_stream {
  mut3r::Stream stream;
};

struct mut3r_preprocessor {
  mut3r::Preprocessor pre;
};

namespace {

static_assert(MUT3R_OK == int(mut3r::Status::ok), "status values");
static_assert(MUT3R_INVALID_ARGUMENT == int(mut3r::Status::invalid_argument), "status values");
static_assert(MUT3R_IO_ERROR == int(mut3r::Status::io_error), "status values");
static_assert(MUT3R_FORMAT_ERROR == int(mut3r::Status::format_error), "status values");
static_assert(MUT3R_MODEL_MISMATCH == int(mut3r::Status::model_mismatch), "status values");
static_assert(MUT3R_OUT_OF_MEMORY == int(mut3r::Status::out_of_memory), "status values");
static_assert(MUT3R_UNSUPPORTED == int(mut3r::Status::unsupported), "status values");
static_assert(MUT3R_HEAD_LINEAR == int(mut3r::HeadType::linear), "head values");
static_assert(MUT3R_HEAD_DPT == int(mut3r::HeadType::dpt), "head values");
static_assert(MUT3R_GATE_TWO_PASS == int(mut3r::GateMode::two_pass), "gate values");
static_assert(MUT3R_ATTENTION_AUTO == int(mut3r::AttentionPrecision::automatic) &&
                  MUT3R_ATTENTION_F32 == int(mut3r::AttentionPrecision::f32) &&
                  MUT3R_ATTENTION_BF16 == int(mut3r::AttentionPrecision::bf16),
              "attention values");
static_assert(MUT3R_GATE_STREAMING == int(mut3r::GateMode::streaming), "gate values");
static_assert(MUT3R_OUTPUT_SELF == mut3r::output_self, "output values");
static_assert(MUT3R_OUTPUT_WORLD == mut3r::output_world, "output values");
static_assert(MUT3R_OUTPUT_RGB == mut3r::output_rgb, "output values");
static_assert(MUT3R_OUTPUT_MOTION == mut3r::output_motion, "output values");
static_assert(MUT3R_OUTPUT_ALL == mut3r::output_all, "output values");

// Message of the last failed call on this thread. Fixed-size so that recording an error
// never allocates (and so never fails, even when the failure was an allocation).
constexpr size_t kErrMax = 512;
thread_local char t_err[kErrMax] = "";

void set_error(const char* msg) {
  if (!msg) msg = "";
  size_t n = strlen(msg);
  if (n >= kErrMax) n = kErrMax - 1;
  memcpy(t_err, msg, n);
  t_err[n] = '\0';
}

void clear_error() { t_err[0] = '\0'; }

int report(mut3r::Status s, const std::string& msg) {
  if (s != mut3r::Status::ok) {
    set_error(msg.empty() ? mut3r::status_name(s) : msg.c_str());
  } else {
    clear_error();
  }
  return int(s);
}

int invalid(const char* msg) {
  set_error(msg);
  return MUT3R_INVALID_ARGUMENT;
}

// Runs `fn` (returning int), turning any exception into a status code.
template <class Fn>
int guarded(const char* what, Fn fn) {
  clear_error();
  try {
    return fn();
  } catch (const std::bad_alloc&) {
    set_error((std::string(what) + ": out of memory").c_str());
    return MUT3R_OUT_OF_MEMORY;
  } catch (const std::exception& e) {
    // set_error itself must not throw: build the message in a fixed buffer.
    char buf[kErrMax];
    snprintf(buf, sizeof buf, "%s: %s", what, e.what());
    set_error(buf);
    return MUT3R_UNSUPPORTED;
  } catch (...) {
    char buf[kErrMax];
    snprintf(buf, sizeof buf, "%s: unexpected internal error", what);
    set_error(buf);
    return MUT3R_UNSUPPORTED;
  }
}

mut3r::StreamOptions to_options(const mut3r_stream_options& o) {
  mut3r::StreamOptions opt;
  opt.width = o.width;
  opt.height = o.height;
  opt.threads = o.threads;
  opt.outputs = o.outputs;
  opt.arena = o.arena;
  opt.arena_size = o.arena_size;
  opt.gate.enabled = o.gate != 0;
  opt.gate.mode = o.gate_mode == MUT3R_GATE_STREAMING ? mut3r::GateMode::streaming
                                                     : mut3r::GateMode::two_pass;
  opt.gate.beta = o.gate_beta;
  opt.gate.tau = o.gate_tau;
  opt.gate.layer_begin = o.gate_layer_begin;
  opt.gate.layer_end = o.gate_layer_end;
  opt.gate.agg_begin = o.gate_agg_begin;
  opt.gate.agg_end = o.gate_agg_end;
  opt.gate.gate_self = o.gate_self != 0;
  opt.gate.gate_state = o.gate_state != 0;
  opt.gate.gate_img = o.gate_img != 0;
  opt.gate.score_override = o.gate_score_override;
  opt.attention = static_cast<mut3r::AttentionPrecision>(o.attention);
  return opt;
}

int check_options(const mut3r_stream_options* opt) {
  if (!opt) return invalid("stream options: null pointer");
  if (opt->width <= 0 || opt->height <= 0) {
    char buf[128];
    snprintf(buf, sizeof buf, "stream options: bad size %dx%d", opt->width, opt->height);
    set_error(buf);
    return MUT3R_INVALID_ARGUMENT;
  }
  if (opt->threads < 0) return invalid("stream options: negative thread count");
  if (opt->outputs & ~MUT3R_OUTPUT_ALL)
    return invalid("stream options: outputs has bits that are no MUT3R_OUTPUT_* value");
  if (!opt->arena && opt->arena_size != 0)
    return invalid("stream options: arena_size given without an arena");
  if (opt->gate && opt->gate_mode != MUT3R_GATE_TWO_PASS && opt->gate_mode != MUT3R_GATE_STREAMING)
    return invalid("stream options: unknown gate_mode");
  if (opt->attention != MUT3R_ATTENTION_AUTO && opt->attention != MUT3R_ATTENTION_F32 &&
      opt->attention != MUT3R_ATTENTION_BF16)
    return invalid("stream options: attention is none of MUT3R_ATTENTION_AUTO, _F32, _BF16");
  return MUT3R_OK;
}

// Allocates a handle of type H (mut3r_model, mut3r_stream, mut3r_preprocessor) and fills it
// with init(handle, &err); *out is set only on success (the caller has nulled it).
template <class H, class Init>
int new_handle(const char* fn, H** out, Init init) {
  H* h = new (std::nothrow) H;
  if (!h) {
    snprintf(t_err, kErrMax, "%s: out of memory", fn);  // no allocation here
    return MUT3R_OUT_OF_MEMORY;
  }
  std::string err;
  mut3r::Status s;
  try {
    s = init(h, &err);
  } catch (...) {
    delete h;
    throw;
  }
  if (s != mut3r::Status::ok) {
    delete h;
    return report(s, err);
  }
  *out = h;
  return MUT3R_OK;
}
}  // namespace

extern "C" {

const char* mut3r_status_string(int status) {
  if (status < MUT3R_OK || status > MUT3R_UNSUPPORTED) return "unknown status";
  return mut3r::status_name(mut3r::Status(status));
}

const char* mut3r_last_error(void) { return t_err; }

const char* mut3r_version(void) { return mut3r::version(); }

int mut3r_model_load(const char* path, mut3r_model** out) {
  return guarded("mut3r_model_load", [&]() -> int {
    if (!out) return invalid("mut3r_model_load: null output pointer");
    *out = nullptr;
    if (!path) return invalid("mut3r_model_load: null path");
    return new_handle("mut3r_model_load", out, [&](mut3r_model* m, std::string* err) {
      return m->model.load(path, err);
    });
  });
}

int mut3r_model_load_with(const char* path, int storage, mut3r_model** out) {
  return guarded("mut3r_model_load_with", [&]() -> int {
    if (!out) return invalid("mut3r_model_load_with: null output pointer");
    *out = nullptr;
    if (!path) return invalid("mut3r_model_load_with: null path");
    if (storage != MUT3R_WEIGHTS_MAP && storage != MUT3R_WEIGHTS_READ)
      return invalid("mut3r_model_load_with: storage must be MUT3R_WEIGHTS_MAP or MUT3R_WEIGHTS_READ");
    return new_handle("mut3r_model_load_with", out, [&](mut3r_model* m, std::string* err) {
      return m->model.load(path, static_cast<mut3r::WeightStorage>(storage), err);
    });
  });
}

int mut3r_model_load_memory(const void* data, size_t size, mut3r_model** out) {
  return guarded("mut3r_model_load_memory", [&]() -> int {
    if (!out) return invalid("mut3r_model_load_memory: null output pointer");
    *out = nullptr;
    if (!data) return invalid("mut3r_model_load_memory: null data");
    if (size == 0) return invalid("mut3r_model_load_memory: empty buffer");
    return new_handle("mut3r_model_load_memory", out, [&](mut3r_model* m, std::string* err) {
      return m->model.load_memory(data, size, err);
    });
  });
}

void mut3r_model_free(mut3r_model* model) {
  try {
    delete model;
  } catch (...) {
  }
}

int mut3r_model_info(const mut3r_model* model, mut3r_model_config* info) {
  return guarded("mut3r_model_info", [&]() -> int {
    if (!model) return invalid("mut3r_model_info: null model");
    if (!info) return invalid("mut3r_model_info: null output pointer");
    memset(info, 0, sizeof *info);
    if (!model->model.loaded()) return invalid("mut3r_model_info: model not loaded");
    const mut3r::ModelConfig& c = model->model.config();
    info->patch_size = c.patch_size;
    info->train_size = c.train_size;
    info->head_type = int(c.head_type);
    info->enc_dim = c.enc_dim;
    info->enc_depth = c.enc_depth;
    info->enc_heads = c.enc_heads;
    info->dec_dim = c.dec_dim;
    info->dec_depth = c.dec_depth;
    info->dec_heads = c.dec_heads;
    info->state_heads = c.state_heads;
    info->state_size = c.state_size;
    info->mem_size = c.mem_size;
    info->mem_dim = c.mem_dim;
    info->weight_bytes = model->model.weight_bytes();
    return MUT3R_OK;
  });
}

void mut3r_stream_options_init(mut3r_stream_options* opt) {
  if (!opt) return;
  opt->width = 0;
  opt->height = 0;
  opt->threads = 0;
  opt->outputs = MUT3R_OUTPUT_ALL;
  opt->arena = nullptr;
  opt->arena_size = 0;
  const mut3r::GateOptions g;  // the engine's defaults
  opt->gate = g.enabled ? 1 : 0;
  opt->gate_mode = g.mode == mut3r::GateMode::streaming ? MUT3R_GATE_STREAMING : MUT3R_GATE_TWO_PASS;
  opt->gate_beta = g.beta;
  opt->gate_tau = g.tau;
  opt->gate_layer_begin = g.layer_begin;
  opt->gate_layer_end = g.layer_end;
  opt->gate_agg_begin = g.agg_begin;
  opt->gate_agg_end = g.agg_end;
  opt->gate_self = g.gate_self ? 1 : 0;
  opt->gate_state = g.gate_state ? 1 : 0;
  opt->gate_img = g.gate_img ? 1 : 0;
  opt->gate_score_override = g.score_override;
  opt->attention = MUT3R_ATTENTION_AUTO;
}

int mut3r_stream_plan_arena_bytes(const mut3r_model* model, const mut3r_stream_options* opt,
                                  size_t* bytes) {
  return guarded("mut3r_stream_plan_arena_bytes", [&]() -> int {
    if (!bytes) return invalid("mut3r_stream_plan_arena_bytes: null output pointer");
    *bytes = 0;
    if (!model) return invalid("mut3r_stream_plan_arena_bytes: null model");
    if (!model->model.loaded()) return invalid("mut3r_stream_plan_arena_bytes: model not loaded");
    int rc = check_options(opt);
    if (rc != MUT3R_OK) return rc;
    std::string err;
    const mut3r::StreamOptions so = to_options(*opt);
    mut3r::Status s = mut3r::Stream::plan_arena_bytes(model->model, so, bytes, &err);
    return report(s, err);
  });
}

int mut3r_stream_create(const mut3r_model* model, const mut3r_stream_options* opt,
                        mut3r_stream** out) {
  return guarded("mut3r_stream_create", [&]() -> int {
    if (!out) return invalid("mut3r_stream_create: null output pointer");
    *out = nullptr;
    if (!model) return invalid("mut3r_stream_create: null model");
    if (!model->model.loaded()) return invalid("mut3r_stream_create: model not loaded");
    int rc = check_options(opt);
    if (rc != MUT3R_OK) return rc;
    const mut3r::StreamOptions so = to_options(*opt);
    return new_handle("mut3r_stream_create", out, [&](mut3r_stream* st, std::string* err) {
      return st->stream.create(model->model, so, err);
    });
  });
}

int mut3r_stream_step(mut3r_stream* stream, const float* image_chw, mut3r_frame* out) {
  return guarded("mut3r_stream_step", [&]() -> int {
    if (!out) return invalid("mut3r_stream_step: null output pointer");
    memset(out, 0, sizeof *out);
    if (!stream) return invalid("mut3r_stream_step: null stream");
    if (!image_chw) return invalid("mut3r_stream_step: null image");
    mut3r::FrameOutputs fo;
    // step() reports errors through a std::string; only an error message can allocate.
    std::string err;
    mut3r::Status s = stream->stream.step(image_chw, &fo, &err);
    if (s != mut3r::Status::ok) return report(s, err);
    out->width = fo.width;
    out->height = fo.height;
    out->grid_w = fo.grid_w;
    out->grid_h = fo.grid_h;
    out->pts3d_in_self_view = fo.pts3d_in_self_view;
    out->conf_self = fo.conf_self;
    out->pts3d_in_other_view = fo.pts3d_in_other_view;
    out->conf = fo.conf;
    out->rgb = fo.rgb;
    memcpy(out->camera_pose, fo.camera_pose, sizeof out->camera_pose);
    memcpy(out->camera_c2w, fo.camera_c2w, sizeof out->camera_c2w);
    out->motion = fo.motion;
    out->gated = fo.gated ? 1 : 0;
    out->frame_index = fo.frame_index;
    return MUT3R_OK;
  });
}

int mut3r_stream_reset(mut3r_stream* stream) {
  return guarded("mut3r_stream_reset", [&]() -> int {
    if (!stream) return invalid("mut3r_stream_reset: null stream");
    stream->stream.reset();
    return MUT3R_OK;
  });
}

int mut3r_stream_arena_bytes(const mut3r_stream* stream, size_t* bytes) {
  return guarded("mut3r_stream_arena_bytes", [&]() -> int {
    if (!bytes) return invalid("mut3r_stream_arena_bytes: null output pointer");
    *bytes = 0;
    if (!stream) return invalid("mut3r_stream_arena_bytes: null stream");
    *bytes = stream->stream.arena_bytes();
    return MUT3R_OK;
  });
}

int mut3r_stream_frames_done(const mut3r_stream* stream, int* frames) {
  return guarded("mut3r_stream_frames_done", [&]() -> int {
    if (!frames) return invalid("mut3r_stream_frames_done: null output pointer");
    *frames = 0;
    if (!stream) return invalid("mut3r_stream_frames_done: null stream");
    *frames = stream->stream.frames_done();
    return MUT3R_OK;
  });
}

void mut3r_stream_free(mut3r_stream* stream) {
  try {
    delete stream;
  } catch (...) {
  }
}

int mut3r_preprocessor_create(int src_width, int src_height, int long_side,
                              mut3r_preprocessor** out) {
  return guarded("mut3r_preprocessor_create", [&]() -> int {
    if (!out) return invalid("mut3r_preprocessor_create: null output pointer");
    *out = nullptr;
    return new_handle("mut3r_preprocessor_create", out, [&](mut3r_preprocessor* p, std::string* err) {
      return p->pre.plan(src_width, src_height, long_side, err);
    });
  });
}

int mut3r_preprocessor_output_size(const mut3r_preprocessor* pre, int* width, int* height) {
  return guarded("mut3r_preprocessor_output_size", [&]() -> int {
    if (!width || !height) return invalid("mut3r_preprocessor_output_size: null output pointer");
    *width = *height = 0;
    if (!pre) return invalid("mut3r_preprocessor_output_size: null preprocessor");
    *width = pre->pre.out_width();
    *height = pre->pre.out_height();
    return MUT3R_OK;
  });
}

int mut3r_preprocessor_run(mut3r_preprocessor* pre, const unsigned char* rgb, int width,
                           int height, float* out_chw) {
  return guarded("mut3r_preprocessor_run", [&]() -> int {
    if (!pre) return invalid("mut3r_preprocessor_run: null preprocessor");
    std::string err;
    return report(pre->pre.run(rgb, width, height, out_chw, &err), err);
  });
}

void mut3r_preprocessor_free(mut3r_preprocessor* pre) {
  try {
    delete pre;
  } catch (...) {
  }
}

}  // extern "C"
