#include "stdin_frames.h"

#include <poll.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

namespace {

bool is_space(uint8_t c) { return c == ' ' || c == '\t' || c == '\n' || c == '\r' || c == '\v' || c == '\f'; }

}  // namespace

StdinFrames::StdinFrames(int fd, int raw_w, int raw_h, const volatile std::sig_atomic_t* stop)
    : fd_(fd), raw_w_(raw_w), raw_h_(raw_h), stop_(stop), buf_(size_t(1) << 16) {}

// Waits for data in slices of 100 ms, looking at *stop_ in between: the signal that sets it
// may be delivered to any of the process's threads (the kernels' among them), so a blocked
// read() in this one would not always return.
StdinFrames::Got StdinFrames::fill() {
  for (;;) {
    if (stop_ && *stop_) return Got::stopped;
    struct pollfd p = {fd_, POLLIN, 0};
    const int ready = ::poll(&p, 1, 100);
    if (ready == 0 || (ready < 0 && errno == EINTR)) continue;
    const ssize_t n = ::read(fd_, buf_.data(), buf_.size());
    if (n > 0) {
      pos_ = 0;
      end_ = size_t(n);
      return Got::ok;
    }
    if (n == 0) return Got::eof;
    if (errno == EINTR || errno == EAGAIN) continue;
    read_error_ = std::strerror(errno);
    return Got::error;
  }
}

StdinFrames::Got StdinFrames::byte(uint8_t* b) {
  if (pos_ == end_) {
    const Got g = fill();
    if (g != Got::ok) return g;
  }
  *b = buf_[pos_++];
  return Got::ok;
}

StdinFrames::Got StdinFrames::bytes(uint8_t* dst, size_t n) {
  while (n > 0) {
    if (pos_ == end_) {
      const Got g = fill();
      if (g != Got::ok) return g;
    }
    const size_t k = std::min(n, end_ - pos_);
    std::memcpy(dst, buf_.data() + pos_, k);
    pos_ += k;
    dst += k;
    n -= k;
  }
  return Got::ok;
}

StdinFrames::Result StdinFrames::fail(std::string* err, const std::string& what) {
  *err = "frame stdin:" + std::to_string(index_) + ": " + what;  // mut3r_edge's frame name
  return Result::error;
}

// "P6" or "P5", then width, height and maxval as decimal numbers separated by whitespace and
// '#' comments, then one whitespace byte before the samples (the Netpbm format).
StdinFrames::Result StdinFrames::pnm_header(int* w, int* h, int* channels, int* maxval,
                                            std::string* err) {
  uint8_t c = 0;
  Got g;
  // Whitespace between images is tolerated; the end of the stream is only clean here.
  do {
    g = byte(&c);
    if (g == Got::eof) return Result::end;
  } while (g == Got::ok && is_space(c));
  uint8_t kind = 0;
  if (g == Got::ok) g = byte(&kind);
  if (g == Got::stopped) return Result::stopped;
  if (g == Got::error) return fail(err, "read failed: " + read_error_);
  if (g == Got::eof) return fail(err, "the stream ended inside a PNM header");
  if (c != 'P' || (kind != '6' && kind != '5'))
    return fail(err, "not a binary PPM/PGM image (P6 or P5 expected; for headerless RGB24 use --raw WxH)");
  *channels = kind == '6' ? 3 : 1;
  int64_t v[3];
  for (int i = 0; i < 3; i++) {
    g = byte(&c);
    for (;;) {  // whitespace and comments
      if (g != Got::ok) break;
      if (c == '#') {
        while ((g = byte(&c)) == Got::ok && c != '\n' && c != '\r') {
        }
        continue;
      }
      if (!is_space(c)) break;
      g = byte(&c);
    }
    if (g == Got::stopped) return Result::stopped;
    if (g == Got::error) return fail(err, "read failed: " + read_error_);
    if (g == Got::eof) return fail(err, "the stream ended inside a PNM header");
    if (c < '0' || c > '9') return fail(err, "bad PNM header (a number expected)");
    v[i] = 0;
    while (g == Got::ok && c >= '0' && c <= '9') {
      v[i] = v[i] * 10 + (c - '0');
      if (v[i] > 1000000) return fail(err, "bad PNM header (number too large)");
      g = byte(&c);
    }
    if (g == Got::stopped) return Result::stopped;
    if (g == Got::error) return fail(err, "read failed: " + read_error_);
    if (g == Got::eof) return fail(err, "the stream ended inside a PNM header");
    if (!is_space(c)) return fail(err, "bad PNM header (whitespace expected after a number)");
  }
  if (v[0] < 1 || v[1] < 1 || v[2] < 1 || v[2] > 65535)
    return fail(err, "bad PNM header (" + std::to_string(v[0]) + "x" + std::to_string(v[1]) +
                         ", maxval " + std::to_string(v[2]) + ")");
  if (!mut3r::image_size_ok(v[0], v[1])) return fail(err, mut3r::image_size_limit_message(v[0], v[1]));
  *w = int(v[0]);
  *h = int(v[1]);
  *maxval = int(v[2]);
  return Result::frame;
}

StdinFrames::Result StdinFrames::next(mut3r::ImageU8* img, std::string* err) {
  err->clear();
  int w = raw_w_, h = raw_h_, channels = 3, maxval = 255;
  if (raw_w_ <= 0) {
    const Result r = pnm_header(&w, &h, &channels, &maxval, err);
    if (r != Result::frame) return r;
  }
  const size_t pixels = size_t(w) * size_t(h), sample_bytes = maxval > 255 ? 2 : 1;
  const size_t n = pixels * size_t(channels) * sample_bytes;
  img->width = w;
  img->height = h;
  img->rgb.resize(3 * pixels);
  const bool direct = channels == 3 && maxval == 255;
  if (!direct) samples_.resize(n);
  uint8_t* dst = direct ? img->rgb.data() : samples_.data();
  // A raw stream ends cleanly only at a frame boundary: before the frame's first byte.
  if (raw_w_ > 0 && pos_ == end_) {
    const Got g = fill();
    if (g == Got::eof) return Result::end;
    if (g == Got::stopped) return Result::stopped;
    if (g == Got::error) return fail(err, "read failed: " + read_error_);
  }
  const Got g = bytes(dst, n);
  if (g == Got::stopped) return Result::stopped;
  if (g == Got::error) return fail(err, "read failed: " + read_error_);
  if (g == Got::eof)
    return fail(err, "the stream ended inside the frame (" + std::to_string(w) + "x" +
                         std::to_string(h) + ", " + std::to_string(n) + " bytes of samples)");
  if (!direct) {  // to 8-bit RGB: samples scaled from 0..maxval to 0..255, rounded
    for (size_t i = 0; i < pixels; i++)
      for (int ch = 0; ch < 3; ch++) {
        const size_t s = i * size_t(channels) + size_t(channels == 3 ? ch : 0);
        const uint32_t v = sample_bytes == 2 ? uint32_t(samples_[2 * s]) << 8 | samples_[2 * s + 1]
                                             : samples_[s];
        const uint32_t m = uint32_t(maxval), u = v > m ? m : v;  // samples above maxval: clamped
        img->rgb[3 * i + size_t(ch)] = uint8_t((u * 255u + m / 2) / m);
      }
  }
  index_++;
  return Result::frame;
}
