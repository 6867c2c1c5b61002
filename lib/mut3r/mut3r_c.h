/* mut3r C API: the C++ engine (mut3r/mut3r.h) behind opaque handles, for firmware and FFI.
 *
 *   mut3r_model* model = NULL;
 *   if (mut3r_model_load("cut3r.gguf", &model) != MUT3R_OK)
 *     fprintf(stderr, "%s\n", mut3r_last_error());
 *   mut3r_preprocessor* pre = NULL;              -- 640 x 480 camera frames, long side 512
 *   mut3r_preprocessor_create(640, 480, 512, &pre);
 *   mut3r_stream_options opt;
 *   mut3r_stream_options_init(&opt);
 *   mut3r_preprocessor_output_size(pre, &opt.width, &opt.height);   -- 512 x 384
 *   mut3r_stream* stream = NULL;
 *   mut3r_stream_create(model, &opt, &stream);   -- plans the arena: the only allocation
 *   mut3r_frame out;
 *   mut3r_preprocessor_run(pre, rgb, 640, 480, image_chw);
 *   mut3r_stream_step(stream, image_chw, &out);  -- no heap allocation per frame
 *   ...
 *   mut3r_stream_free(stream);
 *   mut3r_preprocessor_free(pre);
 *   mut3r_model_free(model);
 *
 * Conventions:
 *  - Every function returning int returns a status code (MUT3R_OK = 0, the values of
 *    mut3r::Status). On failure, mut3r_last_error() gives a message for the calling thread.
 *  - A null handle or output pointer gives MUT3R_INVALID_ARGUMENT, never a crash. The
 *    *_free functions accept NULL.
 *  - No C++ exception crosses this interface; an allocation failure is MUT3R_OUT_OF_MEMORY.
 *  - A model must outlive every stream created from it; the model is read-only once loaded.
 *    A stream must not be used by two threads at the same time; different streams (of one
 *    model or not) may be stepped at once from different threads, each with its own
 *    thread count (mut3r_stream_options.threads).
 *
 * The header is plain C (C89 declarations plus <stddef.h> and mut3r/version.h); it compiles
 * as C and as C++.
 */
#ifndef MUT3R_MUT3R_C_H
#define MUT3R_MUT3R_C_H

#include <stddef.h>

#include "mut3r/version.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Status codes (same values as mut3r::Status). */
#define MUT3R_OK 0
#define MUT3R_INVALID_ARGUMENT 1 /* a bad option, size or pointer from the caller */
#define MUT3R_IO_ERROR 2         /* a file could not be opened, read or written */
#define MUT3R_FORMAT_ERROR 3     /* a file is not what it claims (corrupt, truncated) */
#define MUT3R_MODEL_MISMATCH 4   /* a tensor is missing, unknown or of the wrong shape */
#define MUT3R_OUT_OF_MEMORY 5    /* an allocation failed or a caller's arena is too small */
#define MUT3R_UNSUPPORTED 6      /* a valid input this build cannot handle */

/* MUT3R gating modes (mut3r::GateMode). */
#define MUT3R_GATE_TWO_PASS 0  /* ungated probe pass, then the gated pass (exact; default) */
#define MUT3R_GATE_STREAMING 1 /* one pass: frame t is gated with frame t-1's score */

/* The maps a stream computes (mut3r_stream_options.outputs, an OR of these; mut3r::OutputFlags).
   A map not asked for is not computed, takes no arena and comes back NULL in mut3r_frame. The
   camera pose and the recurrent state are computed on every frame whatever is asked. */
#define MUT3R_OUTPUT_SELF 1u   /* pts3d_in_self_view, conf_self */
#define MUT3R_OUTPUT_WORLD 2u  /* pts3d_in_other_view, conf */
#define MUT3R_OUTPUT_RGB 4u    /* rgb */
#define MUT3R_OUTPUT_MOTION 8u /* motion */
#define MUT3R_OUTPUT_ALL 15u

/* Precision of the attention products (mut3r_stream_options.attention;
   mut3r::AttentionPrecision). Scores, softmax and sums are fp32 in every mode. */
#define MUT3R_ATTENTION_AUTO 0 /* bf16 after Q8_0 projections on a CPU with a bf16 dot product */
#define MUT3R_ATTENTION_F32 1  /* fp32 products everywhere */
#define MUT3R_ATTENTION_BF16 2 /* bf16 operands, fp32 sums, everywhere */

/* Head types (mut3r::HeadType). */
#define MUT3R_HEAD_LINEAR 0
#define MUT3R_HEAD_DPT 1

typedef struct mut3r_model mut3r_model;   /* immutable weights */
typedef struct mut3r_stream mut3r_stream; /* one recurrent sequence: state + arena */
typedef struct mut3r_preprocessor mut3r_preprocessor; /* CUT3R's preprocessing, planned */

/* Architecture numbers of a loaded model (see mut3r/model_config.h). */
typedef struct mut3r_model_config {
  int patch_size;  /* input sizes must be multiples of this (16) */
  int train_size;  /* the constructor's img_size: the default preprocessing long side */
  int head_type;   /* MUT3R_HEAD_LINEAR or MUT3R_HEAD_DPT */
  int enc_dim, enc_depth, enc_heads;
  int dec_dim, dec_depth, dec_heads;
  int state_heads;
  int state_size; /* state tokens */
  int mem_size;   /* pose memory slots */
  int mem_dim;
  size_t weight_bytes; /* bytes of the weight data */
} mut3r_model_config;

typedef struct mut3r_stream_options {
  int width;   /* fixed input size in pixels, multiples of the patch size */
  int height;
  int threads; /* 0: default thread count */
  unsigned outputs; /* OR of MUT3R_OUTPUT_* (default MUT3R_OUTPUT_ALL); 0: pose and state only */
  /* Optional caller-owned arena, aligned to 64 bytes; NULL: the stream allocates one at
     create. Size it with mut3r_stream_plan_arena_bytes. */
  void* arena;
  size_t arena_size;
  /* MUT3R motion gating (see mut3r::GateOptions). mut3r_stream_options_init sets gating on
     with the defaults below; a zeroed struct means plain CUT3R (and no maps: outputs 0). */
  int gate;              /* 1: gated (default), 0: plain CUT3R; the fields below then unused */
  int gate_mode;         /* MUT3R_GATE_TWO_PASS (default) or MUT3R_GATE_STREAMING */
  float gate_beta;       /* gate sharpness, >= 0 (default 1); 0 disables the effect */
  float gate_tau;        /* sigmoid temperature of the score (default 1) */
  int gate_layer_begin;  /* gated decoder blocks [begin, end) (default 0 and -1 = depth/2) */
  int gate_layer_end;
  int gate_agg_begin;    /* blocks whose self-attention feeds the score (0, -1 = depth) */
  int gate_agg_end;
  int gate_self;         /* which attentions are gated (default 1, 1, 1) */
  int gate_state;
  int gate_img;
  /* Optional [grid_h * grid_w] score used instead of the probe's for every frame; must stay
     valid while the stream lives. NULL: computed (default). */
  const float* gate_score_override;
  int attention; /* MUT3R_ATTENTION_AUTO (default, and a zeroed struct), _F32 or _BF16 */
} mut3r_stream_options;

/* One frame's outputs. The arrays point into the stream's arena and stay valid until the
   next mut3r_stream_step / mut3r_stream_reset / mut3r_stream_free on that stream. A map not
   asked for in mut3r_stream_options.outputs is NULL. */
typedef struct mut3r_frame {
  int width, height;                /* H x W pixels */
  int grid_w, grid_h;               /* patch grid */
  const float* pts3d_in_self_view;  /* [H, W, 3] points in this frame's camera (OUTPUT_SELF) */
  const float* conf_self;           /* [H, W] confidence (>= 1) of the above (OUTPUT_SELF) */
  const float* pts3d_in_other_view; /* [H, W, 3] points in the world (frame 0) frame
                                       (OUTPUT_WORLD) */
  const float* conf;                /* [H, W] confidence of the above (OUTPUT_WORLD) */
  const float* rgb;                 /* [H, W, 3] predicted colour in [-1, 1] (OUTPUT_RGB) */
  float camera_pose[7];             /* tx ty tz qw qx qy qz, camera-to-world; always */
  float camera_c2w[16];             /* row-major 4x4 camera-to-world; always */
  const float* motion;              /* [grid_h, grid_w] motion score g that gated this frame;
                                       0 when not gated (OUTPUT_MOTION) */
  int gated;                        /* 1 if this frame was gated */
  int frame_index;                  /* 0 for the first frame after create / reset */
} mut3r_frame;

/* The library's version as built ("0.1.0"; MUT3R_VERSION_STRING of mut3r/version.h). */
const char* mut3r_version(void);

/* Human-readable name of a status code ("ok", "I/O error", ...); never NULL. */
const char* mut3r_status_string(int status);

/* Message of the last failed call on this thread ("" if the last call succeeded).
   Valid until the next mut3r_* call on this thread. Never NULL. */
const char* mut3r_last_error(void);

/* Loads a GGUF file (mapped read-only, every page brought in at load). On failure *out is set
   to NULL. */
int mut3r_model_load(const char* path, mut3r_model** out);
/* The same with a choice of how the weights come into memory: MUT3R_WEIGHTS_MAP (as
   mut3r_model_load) or MUT3R_WEIGHTS_READ (read into the process's own memory, 2 MiB pages
   where the kernel gives them; see mut3r::WeightStorage). */
#define MUT3R_WEIGHTS_MAP 0
#define MUT3R_WEIGHTS_READ 1
int mut3r_model_load_with(const char* path, int storage, mut3r_model** out);
/* Uses a caller-owned GGUF blob in place: it must stay valid until mut3r_model_free, and its
   address must be a multiple of 4 (64 is best), else MUT3R_INVALID_ARGUMENT. */
int mut3r_model_load_memory(const void* data, size_t size, mut3r_model** out);
void mut3r_model_free(mut3r_model* model);
/* Fills *info with the architecture numbers of a loaded model. */
int mut3r_model_info(const mut3r_model* model, mut3r_model_config* info);

/* Fills the defaults: sizes 0, threads 0, all outputs, no arena, MUT3R gating on with its
   defaults. */
void mut3r_stream_options_init(mut3r_stream_options* opt);

/* Arena bytes a stream with these options needs. */
int mut3r_stream_plan_arena_bytes(const mut3r_model* model, const mut3r_stream_options* opt,
                                  size_t* bytes);
/* Creates a stream (the only allocation, unless opt->arena is given). On failure *out = NULL. */
int mut3r_stream_create(const mut3r_model* model, const mut3r_stream_options* opt,
                        mut3r_stream** out);
/* Runs one frame. image_chw: normalised [3, H, W] float in [-1, 1] (CUT3R preprocessing). An
   image with a NaN or infinity is MUT3R_INVALID_ARGUMENT, the stream unchanged. */
int mut3r_stream_step(mut3r_stream* stream, const float* image_chw, mut3r_frame* out);
/* Restarts the sequence: the next step is frame 0 again. */
int mut3r_stream_reset(mut3r_stream* stream);
/* Arena bytes in use by the stream. */
int mut3r_stream_arena_bytes(const mut3r_stream* stream, size_t* bytes);
/* Frames run since create / reset. */
int mut3r_stream_frames_done(const mut3r_stream* stream, int* frames);
void mut3r_stream_free(mut3r_stream* stream);

/* CUT3R's preprocessing of a camera frame (load_images: Pillow's antialiased resize, bit for
   bit, the centre crop, normalisation to [-1, 1]; mut3r::Preprocessor) for RGB8 frames of
   src_width x src_height at long side long_side (the model's train_size,
   mut3r_model_config.train_size, unless told otherwise; 224 is CUT3R's square mode). Its
   tables and scratch are allocated here; runs allocate nothing. On failure *out = NULL. */
int mut3r_preprocessor_create(int src_width, int src_height, int long_side,
                              mut3r_preprocessor** out);
/* The size of the images it makes: the stream's width and height. */
int mut3r_preprocessor_output_size(const mut3r_preprocessor* pre, int* width, int* height);
/* rgb: interleaved RGB8, rows of exactly 3 * width bytes (a padded camera buffer is copied to
   packed rows first), width x height the planned source size; out_chw: 3 * output width *
   output height floats, the image mut3r_stream_step takes. Not thread-safe: one
   preprocessor per thread. */
int mut3r_preprocessor_run(mut3r_preprocessor* pre, const unsigned char* rgb, int width,
                           int height, float* out_chw);
void mut3r_preprocessor_free(mut3r_preprocessor* pre);

#ifdef __cplusplus
} /* extern "C" */
#endif

#endif /* MUT3R_MUT3R_C_H */
