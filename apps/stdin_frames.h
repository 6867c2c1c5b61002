// mut3r_edge's frames from standard input, read as they arrive: binary PNM images one after
// another (P6 colour or P5 grey, 8 or 16 bits, as `ffmpeg ... -f image2pipe -c:v ppm -`
// writes them), or headerless RGB24 frames of a size fixed on the command line
// (`ffmpeg ... -f rawvideo -pix_fmt rgb24 -`).
#pragma once

#include <csignal>
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "mut3r/image.h"

class StdinFrames {
 public:
  enum class Result {
    frame,    // *img holds the next frame
    end,      // the stream ended cleanly, at a frame boundary
    stopped,  // *stop became non-zero while waiting for data
    error,    // bad or truncated data, or a read error: *err says which
  };
  // raw_w, raw_h > 0: headerless RGB24 frames of that size; 0: PNM images. The reads return
  // early when *stop (set by a signal handler) is non-zero.
  StdinFrames(int fd, int raw_w, int raw_h, const volatile std::sig_atomic_t* stop);

  // The next frame, as 8-bit RGB (frames of any size, one after another).
  Result next(mut3r::ImageU8* img, std::string* err);

  const char* format() const { return raw_w_ > 0 ? "raw RGB24" : "PNM (P6/P5)"; }

 private:
  enum class Got { ok, eof, stopped, error };
  Got fill();                              // more bytes into the buffer
  Got byte(uint8_t* b);                    // one byte
  Got bytes(uint8_t* dst, size_t n);       // exactly n bytes
  Result pnm_header(int* w, int* h, int* channels, int* maxval, std::string* err);
  Result fail(std::string* err, const std::string& what);

  int fd_;
  int raw_w_, raw_h_;
  const volatile std::sig_atomic_t* stop_;
  std::vector<uint8_t> buf_;
  size_t pos_ = 0, end_ = 0;
  std::string read_error_;
  std::vector<uint8_t> samples_;  // grey or 16-bit samples before conversion
  int index_ = 0;                 // frames read
};
