// Fuzz target: model loading from memory (the GGUF header, key-value section and tensor table,
// the config they describe and the tensor set checked against it).
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <string>

#include "mut3r/mut3r.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  // A caller's blob is 64-byte aligned (as a mapped file is); the fuzzer's copy need not be.
  void* blob = std::aligned_alloc(64, (size + 63) / 64 * 64 + 64);
  if (!blob) return 0;
  if (size) std::memcpy(blob, data, size);
  {
    mut3r::Model m;
    std::string err;
    if (m.load_memory(blob, size, &err) == mut3r::Status::ok) {
      size_t bytes = 0;
      mut3r::StreamOptions opt;
      opt.width = opt.height = 2 * m.config().patch_size;
      (void)mut3r::Stream::plan_arena_bytes(m.config(), opt, &bytes, &err);
    }
  }
  std::free(blob);
  return 0;
}
