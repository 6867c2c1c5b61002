// Fuzz target: mut3r_edge's frame stream on standard input (apps/stdin_frames.*): PNM images
// one after another, or headerless RGB24 frames. The first byte picks the mode (odd: raw, of
// a small size it also gives), the rest is the stream, read from a memory file.
#include <sys/mman.h>
#include <unistd.h>

#include <csignal>
#include <cstddef>
#include <cstdint>
#include <string>

#include "stdin_frames.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size == 0) return 0;
  const int raw = data[0] & 1;
  const int raw_w = raw ? 1 + (data[0] >> 1) % 8 : 0, raw_h = raw ? 1 + (data[0] >> 4) : 0;
  const int fd = memfd_create("stream", 0);
  if (fd < 0) return 0;
  if (size > 1 && write(fd, data + 1, size - 1) != ssize_t(size - 1)) {
    close(fd);
    return 0;
  }
  lseek(fd, 0, SEEK_SET);
  static volatile std::sig_atomic_t stop = 0;
  StdinFrames frames(fd, raw_w, raw_h, &stop);
  mut3r::ImageU8 img;
  std::string err;
  for (int i = 0; i < 64 && frames.next(&img, &err) == StdinFrames::Result::frame; i++) {
  }
  close(fd);
  return 0;
}
