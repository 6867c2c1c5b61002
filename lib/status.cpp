#include "mut3r/status.h"

namespace mut3r {

const char* version() { return MUT3R_VERSION_STRING; }

const char* status_name(Status s) {
  switch (s) {
    case Status::ok: return "ok";
    case Status::invalid_argument: return "invalid argument";
    case Status::io_error: return "I/O error";
    case Status::format_error: return "format error";
    case Status::model_mismatch: return "model mismatch";
    case Status::out_of_memory: return "out of memory";
    case Status::unsupported: return "unsupported";
  }
  return "unknown status";
}

}  // namespace mut3r
