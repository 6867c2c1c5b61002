/* mut3r_c.h says it is C89 plus <stddef.h>: this file, compiled as -std=c89 -pedantic-errors,
   holds it to that. */
#include "mut3r/mut3r_c.h"

int mut3r_c89_header_status(void);
int mut3r_c89_header_status(void) {
  mut3r_stream_options opt;
  mut3r_stream_options_init(&opt);
  return opt.gate == 1 && opt.outputs == MUT3R_OUTPUT_ALL ? MUT3R_OK : MUT3R_INVALID_ARGUMENT;
}
