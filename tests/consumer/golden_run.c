/* See golden_run.h. Plain C99 and the C API only (mut3r/mut3r_c.h). */
#include "golden_run.h"

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "mut3r/mut3r_c.h"

static int fail(golden_run_result* r, int status, const char* what, const char* detail) {
  snprintf(r->error, sizeof r->error, "%s: %s", what, detail);
  return status;
}

/* Reads a little-endian float32, C-order .npy file holding exactly n values into dst. */
static int read_npy_f32(const char* path, float* dst, size_t n, golden_run_result* r) {
  FILE* f = fopen(path, "rb");
  unsigned char head[12];
  size_t header_end, got;
  long size;
  int ok;
  if (!f) return fail(r, MUT3R_IO_ERROR, path, "cannot open");
  ok = fread(head, 1, sizeof head, f) == sizeof head && memcmp(head, "\x93NUMPY", 6) == 0;
  if (!ok) {
    fclose(f);
    return fail(r, MUT3R_FORMAT_ERROR, path, "not a .npy file");
  }
  /* Version 1 has a 2-byte header length, versions 2 and 3 a 4-byte one. */
  header_end = head[6] == 1 ? 10u + (head[8] | (size_t)head[9] << 8)
                            : 12u + (head[8] | (size_t)head[9] << 8 | (size_t)head[10] << 16 |
                                     (size_t)head[11] << 24);
  {
    char header[256] = {0};
    const size_t text = header_end - (head[6] == 1 ? 10u : 12u);
    if (text >= sizeof header || fseek(f, (long)(header_end - text), SEEK_SET) != 0 ||
        fread(header, 1, text, f) != text || !strstr(header, "'<f4'") ||
        !strstr(header, "'fortran_order': False")) {
      fclose(f);
      return fail(r, MUT3R_FORMAT_ERROR, path, "not a C-order float32 array");
    }
  }
  if (fseek(f, 0, SEEK_END) != 0 || (size = ftell(f)) < 0 ||
      (size_t)size != header_end + n * sizeof(float) || fseek(f, (long)header_end, SEEK_SET) != 0) {
    fclose(f);
    return fail(r, MUT3R_FORMAT_ERROR, path, "not the expected number of values");
  }
  got = fread(dst, sizeof(float), n, f);
  fclose(f);
  if (got != n) return fail(r, MUT3R_IO_ERROR, path, "short read");
  return MUT3R_OK;
}

static double max_abs_diff(const float* a, const float* b, size_t n) {
  double m = 0;
  size_t i;
  for (i = 0; i < n; i++) {
    const double d = fabs((double)a[i] - (double)b[i]);
    if (!(d <= m)) m = d; /* a NaN makes the deviation NaN: it fails every tolerance */
  }
  return m;
}

static double max_rel_diff(const float* ours, const float* ref, size_t n) {
  double top = 0;
  size_t i;
  for (i = 0; i < n; i++)
    if (fabs(ref[i]) > top) top = fabs(ref[i]);
  return max_abs_diff(ours, ref, n) / (top > 0 ? top : 1);
}

/* Runs the frames on an open stream; buffers sized for width x height. */
static int run_frames(mut3r_stream* stream, const char* dir, int frames, size_t pixels,
                      float* image, float* ref, golden_run_result* r) {
  char path[1024];
  int t, rc;
  for (t = 0; t < frames; t++) {
    mut3r_frame out;
    double d;
    snprintf(path, sizeof path, "%s/inputs/img_%03d.npy", dir, t);
    if ((rc = read_npy_f32(path, image, 3 * pixels, r)) != MUT3R_OK) return rc;
    if ((rc = mut3r_stream_step(stream, image, &out)) != MUT3R_OK)
      return fail(r, rc, "mut3r_stream_step", mut3r_last_error());
    if (out.frame_index != t || out.gated || !out.pts3d_in_self_view || !out.conf_self ||
        out.pts3d_in_other_view || out.conf || out.rgb || out.motion)
      return fail(r, MUT3R_INVALID_ARGUMENT, "mut3r_stream_step", "unexpected frame record");

    snprintf(path, sizeof path, "%s/out/%03d_camera_pose.npy", dir, t);
    if ((rc = read_npy_f32(path, ref, 7, r)) != MUT3R_OK) return rc;
    d = max_abs_diff(out.camera_pose, ref, 7);
    if (!(d <= r->pose_dev)) r->pose_dev = d;
    snprintf(path, sizeof path, "%s/out/%03d_camera_c2w.npy", dir, t);
    if ((rc = read_npy_f32(path, ref, 16, r)) != MUT3R_OK) return rc;
    d = max_abs_diff(out.camera_c2w, ref, 16);
    if (!(d <= r->c2w_dev)) r->c2w_dev = d;
    snprintf(path, sizeof path, "%s/out/%03d_pts3d_in_self_view.npy", dir, t);
    if ((rc = read_npy_f32(path, ref, 3 * pixels, r)) != MUT3R_OK) return rc;
    d = max_rel_diff(out.pts3d_in_self_view, ref, 3 * pixels);
    if (!(d <= r->pts_dev)) r->pts_dev = d;
    snprintf(path, sizeof path, "%s/out/%03d_conf_self.npy", dir, t);
    if ((rc = read_npy_f32(path, ref, pixels, r)) != MUT3R_OK) return rc;
    d = max_rel_diff(out.conf_self, ref, pixels);
    if (!(d <= r->conf_dev)) r->conf_dev = d;
    r->frames = t + 1;
  }
  if ((rc = mut3r_stream_frames_done(stream, &t)) != MUT3R_OK || t != frames)
    return fail(r, rc ? rc : MUT3R_INVALID_ARGUMENT, "mut3r_stream_frames_done", "wrong count");
  return MUT3R_OK;
}

int golden_run(const char* model_path, const char* golden_dir, int width, int height, int frames,
               golden_run_result* r) {
  mut3r_model* model = NULL;
  mut3r_stream* stream = NULL;
  mut3r_stream_options opt;
  unsigned char* arena_block = NULL;
  float *image = NULL, *ref = NULL;
  size_t pixels;
  int rc;
  if (!r) return MUT3R_INVALID_ARGUMENT;
  memset(r, 0, sizeof *r);
  if (width <= 0 || height <= 0 || frames < 0)
    return fail(r, MUT3R_INVALID_ARGUMENT, "golden_run", "bad size or frame count");
  pixels = (size_t)width * (size_t)height;

  if ((rc = mut3r_model_load(model_path, &model)) != MUT3R_OK)
    return fail(r, rc, "mut3r_model_load", mut3r_last_error());
  mut3r_stream_options_init(&opt);
  opt.width = width;
  opt.height = height;
  opt.gate = 0;                    /* plain CUT3R: the golden outputs */
  opt.outputs = MUT3R_OUTPUT_SELF;                    /* only the maps compared */
  if ((rc = mut3r_stream_plan_arena_bytes(model, &opt, &r->arena_planned)) != MUT3R_OK) {
    fail(r, rc, "mut3r_stream_plan_arena_bytes", mut3r_last_error());
    goto done;
  }
  /* The caller's arena, as firmware would hand in a static buffer: 64-byte aligned. */
  arena_block = (unsigned char*)malloc(r->arena_planned + 63);
  image = (float*)malloc(3 * pixels * sizeof(float));
  ref = (float*)malloc(3 * pixels * sizeof(float) + 16 * sizeof(float));
  if (!arena_block || !image || !ref) {
    rc = fail(r, MUT3R_OUT_OF_MEMORY, "golden_run", "malloc failed");
    goto done;
  }
  opt.arena = arena_block + (64 - (uintptr_t)arena_block % 64) % 64;
  opt.arena_size = r->arena_planned;
  if ((rc = mut3r_stream_create(model, &opt, &stream)) != MUT3R_OK) {
    fail(r, rc, "mut3r_stream_create", mut3r_last_error());
    goto done;
  }
  if ((rc = mut3r_stream_arena_bytes(stream, &r->arena_used)) != MUT3R_OK) {
    fail(r, rc, "mut3r_stream_arena_bytes", mut3r_last_error());
    goto done;
  }
  rc = run_frames(stream, golden_dir, frames, pixels, image, ref, r);
done:
  mut3r_stream_free(stream);
  mut3r_model_free(model);
  free(ref);
  free(image);
  free(arena_block);
  return rc;
}

int golden_preprocess(const unsigned char* rgb, int src_w, int src_h, int long_side,
                      float* out_chw, size_t max_floats, int* out_w, int* out_h, char* err,
                      size_t err_size) {
  mut3r_preprocessor* pre = NULL;
  int rc = mut3r_preprocessor_create(src_w, src_h, long_side, &pre);
  if (rc == MUT3R_OK) rc = mut3r_preprocessor_output_size(pre, out_w, out_h);
  if (rc == MUT3R_OK && (size_t)*out_w * (size_t)*out_h * 3 > max_floats) {
    mut3r_preprocessor_free(pre);
    snprintf(err, err_size, "golden_preprocess: output %dx%d does not fit", *out_w, *out_h);
    return MUT3R_INVALID_ARGUMENT;
  }
  if (rc == MUT3R_OK) rc = mut3r_preprocessor_run(pre, rgb, src_w, src_h, out_chw);
  snprintf(err, err_size, "%s", rc == MUT3R_OK ? "" : mut3r_last_error());
  mut3r_preprocessor_free(pre);
  return rc;
}

int golden_run_within_tolerance(const golden_run_result* r) {
  return r && r->error[0] == '\0' && r->pose_dev <= GOLDEN_POSE_ABS_TOL &&
         r->c2w_dev <= GOLDEN_POSE_ABS_TOL && r->pts_dev <= GOLDEN_MAP_REL_TOL &&
         r->conf_dev <= GOLDEN_MAP_REL_TOL;
}
