/* A CUT3R model run over a golden sequence through the C API, written in C (C99): the code a
 * C firmware application would write. Built into the test suite (test_c_api) and into the
 * stand-alone project beside it, which links an installed mut3r (tests/install_test.cmake). */
#ifndef MUT3R_TESTS_GOLDEN_RUN_H
#define MUT3R_TESTS_GOLDEN_RUN_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

/* The golden tolerances (tests/data/README.md): maps relative to their largest magnitude,
   camera pose and camera-to-world matrix absolute. */
#define GOLDEN_MAP_REL_TOL 2e-4
#define GOLDEN_POSE_ABS_TOL 1e-4

typedef struct golden_run_result {
  int frames;           /* frames run */
  double pose_dev;      /* max |camera_pose - ref| over the frames */
  double c2w_dev;       /* max |camera_c2w - ref| */
  double pts_dev;       /* max |pts3d_in_self_view - ref| / max |ref|, worst frame */
  double conf_dev;      /* the same for conf_self */
  size_t arena_planned; /* mut3r_stream_plan_arena_bytes */
  size_t arena_used;    /* mut3r_stream_arena_bytes of the stream made in that arena */
  char error[512];      /* "" when the run returned MUT3R_OK */
} golden_run_result;

/* Loads model_path, makes a plain-CUT3R stream (gating off) of width x height in an arena the
   caller allocates, steps it over golden_dir/inputs/img_<t>.npy for t < frames and compares each
   frame with golden_dir/out/<t>_*.npy. Returns MUT3R_OK or the failing call's status code
   (MUT3R_IO_ERROR / MUT3R_FORMAT_ERROR for a golden file that cannot be read). */
int golden_run(const char* model_path, const char* golden_dir, int width, int height, int frames,
               golden_run_result* result);

/* The C API's preprocessing of one RGB8 frame (src_w x src_h, packed rows) at long_side into
   out_chw (room for max_floats floats), its size in *out_w x *out_h. Returns the failing call's
   status code, its message in err (err_size bytes). */
int golden_preprocess(const unsigned char* rgb, int src_w, int src_h, int long_side,
                      float* out_chw, size_t max_floats, int* out_w, int* out_h, char* err,
                      size_t err_size);

/* 1 if every deviation of a successful run is within the golden tolerances. */
int golden_run_within_tolerance(const golden_run_result* result);

#ifdef __cplusplus
} /* extern "C" */
#endif

#endif /* MUT3R_TESTS_GOLDEN_RUN_H */
