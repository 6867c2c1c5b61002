// Status codes shared by the C++ and C APIs. No exceptions cross the API.
#pragma once

#include "mut3r/version.h"

namespace mut3r {

enum class Status : int {
  ok = 0,
  invalid_argument = 1,  // a bad option, size or pointer from the caller
  io_error = 2,          // a file could not be opened, read or written
  format_error = 3,      // a file is not what it claims (corrupt, truncated, wrong magic)
  model_mismatch = 4,    // a tensor is missing, unknown or of the wrong shape
  out_of_memory = 5,     // an allocation failed or a caller's arena is too small
  unsupported = 6,       // a valid input this build cannot handle
};

const char* status_name(Status s);

// The library's version, as built ("0.1.0"): MUT3R_VERSION_STRING of the mut3r/version.h it
// was compiled with (an application can compare it with the header it sees).
const char* version();

}  // namespace mut3r
