/* golden_run MODEL.gguf GOLDEN_DIR WIDTH HEIGHT FRAMES: golden_run() from a command line.
 * Exit status 0 when the run succeeded within the golden tolerances. */
#include <stdio.h>
#include <stdlib.h>

#include "golden_run.h"

int main(int argc, char** argv) {
  golden_run_result r;
  int rc;
  if (argc != 6) {
    fprintf(stderr, "usage: %s MODEL.gguf GOLDEN_DIR WIDTH HEIGHT FRAMES\n", argv[0]);
    return 2;
  }
  rc = golden_run(argv[1], argv[2], atoi(argv[3]), atoi(argv[4]), atoi(argv[5]), &r);
  if (rc != 0) {
    fprintf(stderr, "golden_run: status %d: %s\n", rc, r.error);
    return 1;
  }
  printf("frames %d: pose %.3g, c2w %.3g, points %.3g, confidence %.3g; arena %lu bytes\n",
         r.frames, r.pose_dev, r.c2w_dev, r.pts_dev, r.conf_dev, (unsigned long)r.arena_used);
  return golden_run_within_tolerance(&r) ? 0 : 1;
}
