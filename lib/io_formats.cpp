// Binary PLY, PNG (our own encoder: zlib stream of deflate "stored" blocks, CRC-32 and
// Adler-32 computed here) and TUM trajectory lines.
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <limits>
#include <memory>
#include <new>
#include <string>
#include <vector>

#include "mut3r/io.h"

namespace mut3r {
namespace {

struct FileCloser {
  void operator()(FILE* f) const { if (f) fclose(f); }
};
using FilePtr = std::unique_ptr<FILE, FileCloser>;

Status fail(std::string* err, Status s, const std::string& msg) {
  if (err) *err = msg;
  return s;
}

std::string errno_text() { return errno ? std::string(": ") + strerror(errno) : std::string(); }

// Opens for writing; on failure reports "cannot write <path>: <reason>".
FILE* open_write(const std::string& path, std::string* why) {
  errno = 0;
  FILE* f = fopen(path.c_str(), "wb");
  if (!f) *why = "cannot write " + path + errno_text();
  return f;
}

// Flushes and closes, reporting a late write error (disk full, ...).
Status finish_file(FilePtr* f, const std::string& path, std::string* err) {
  errno = 0;
  bool ok = fflush(f->get()) == 0 && !ferror(f->get());
  FILE* raw = f->release();
  ok = (fclose(raw) == 0) && ok;
  if (!ok) return fail(err, Status::io_error, "write failed: " + path + errno_text());
  return Status::ok;
}

// ---- checksums -----------------------------------------------------------------------------

struct Crc32Table {
  uint32_t v[256];
  Crc32Table() {
    for (uint32_t n = 0; n < 256; n++) {
      uint32_t c = n;
      for (int k = 0; k < 8; k++) c = (c & 1) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
      v[n] = c;
    }
  }
};

// Running CRC-32 (ISO-HDLC, as PNG uses): start with crc = 0, pass the previous value back in.
uint32_t crc32_update(uint32_t crc, const uint8_t* p, size_t n) {
  static const Crc32Table table;
  uint32_t c = crc ^ 0xFFFFFFFFu;
  for (size_t i = 0; i < n; i++) c = table.v[(c ^ p[i]) & 0xFF] ^ (c >> 8);
  return c ^ 0xFFFFFFFFu;
}

// Running Adler-32 (RFC 1950): start with 1.
uint32_t adler32_update(uint32_t adler, const uint8_t* p, size_t n) {
  const uint32_t mod = 65521u;
  uint32_t a = adler & 0xFFFF, b = adler >> 16;
  while (n > 0) {
    size_t chunk = n < 5552 ? n : 5552;  // the largest run without 32-bit overflow
    n -= chunk;
    for (size_t i = 0; i < chunk; i++) {
      a += p[i];
      b += a;
    }
    p += chunk;
    a %= mod;
    b %= mod;
  }
  return (b << 16) | a;
}

void put_be32(uint8_t* p, uint32_t v) {
  p[0] = uint8_t(v >> 24);
  p[1] = uint8_t(v >> 16);
  p[2] = uint8_t(v >> 8);
  p[3] = uint8_t(v);
}

// ---- PNG -----------------------------------------------------------------------------------

// Writes one chunk: length, type, data, CRC over type + data.
bool write_chunk(FILE* f, const char type[4], const uint8_t* data, size_t n) {
  uint8_t head[8];
  put_be32(head, uint32_t(n));
  memcpy(head + 4, type, 4);
  uint32_t crc = crc32_update(0, head + 4, 4);
  if (n) crc = crc32_update(crc, data, n);
  uint8_t tail[4];
  put_be32(tail, crc);
  return fwrite(head, 1, 8, f) == 8 && (n == 0 || fwrite(data, 1, n, f) == n) &&
         fwrite(tail, 1, 4, f) == 4;
}

// Encodes the filtered scanlines (filter byte 0 + row_bytes per row), produced row by row by
// `fill_row(y, dst)`, as a zlib stream of stored deflate blocks in a single IDAT chunk.
template <class FillRow>
Status png_write(const std::string& path, int width, int height, int bit_depth, int color_type,
                 size_t bytes_per_pixel, FillRow fill_row, std::string* err) {
  if (width <= 0 || height <= 0)
    return fail(err, Status::invalid_argument,
                "png: bad image size " + std::to_string(width) + "x" + std::to_string(height) +
                    " for " + path);
  // PNG limits dimensions to 2^31-1; a single IDAT chunk must also stay below 2^31 bytes.
  const size_t row_bytes = size_t(width) * bytes_per_pixel;
  const size_t raw_max = size_t(0x7FFFFFFF) / 2;  // generous bound, leaves room for headers
  if (row_bytes / bytes_per_pixel != size_t(width) || row_bytes + 1 > raw_max / size_t(height))
    return fail(err, Status::invalid_argument, "png: image too large for " + path);
  const size_t raw_size = (row_bytes + 1) * size_t(height);
  const size_t n_blocks = raw_size == 0 ? 1 : (raw_size + 65534) / 65535;
  const size_t zsize = 2 + raw_size + 5 * n_blocks + 4;

  std::vector<uint8_t> z;
  try {
    z.resize(zsize);
  } catch (const std::bad_alloc&) {
    return fail(err, Status::out_of_memory, "png: out of memory for " + path);
  }

  // Scanlines first (at their final offsets inside the stored blocks), then the framing.
  uint8_t* zp = z.data();
  zp[0] = 0x78;  // CM = 8 (deflate), CINFO = 7 (32 KiB window)
  zp[1] = 0x01;  // FLEVEL 0, FCHECK such that (0x78 << 8 | 0x01) % 31 == 0
  size_t raw_pos = 0;  // position in the uncompressed stream
  uint32_t adler = 1;
  size_t out = 2;
  std::vector<uint8_t> row;
  try {
    row.resize(row_bytes + 1);
  } catch (const std::bad_alloc&) {
    return fail(err, Status::out_of_memory, "png: out of memory for " + path);
  }
  int y = 0;
  size_t row_off = row_bytes + 1;  // consumed bytes of `row`; full = need the next row
  while (raw_pos < raw_size) {
    const size_t block = raw_size - raw_pos < 65535 ? raw_size - raw_pos : 65535;
    const bool last = raw_pos + block == raw_size;
    zp[out++] = last ? 1 : 0;  // BFINAL, BTYPE = 00 (stored)
    zp[out++] = uint8_t(block & 0xFF);
    zp[out++] = uint8_t(block >> 8);
    zp[out++] = uint8_t(~block & 0xFF);
    zp[out++] = uint8_t((~block >> 8) & 0xFF);
    size_t left = block;
    while (left > 0) {
      if (row_off == row_bytes + 1) {
        row[0] = 0;  // filter type None
        fill_row(y++, row.data() + 1);
        row_off = 0;
      }
      size_t take = row_bytes + 1 - row_off;
      if (take > left) take = left;
      memcpy(zp + out, row.data() + row_off, take);
      adler = adler32_update(adler, row.data() + row_off, take);
      out += take;
      row_off += take;
      left -= take;
    }
    raw_pos += block;
  }
  put_be32(zp + out, adler);
  out += 4;
  if (out != zsize) return fail(err, Status::invalid_argument, "png: internal size error");

  std::string why;
  FilePtr f(open_write(path, &why));
  if (!f) return fail(err, Status::io_error, why);
  static const uint8_t sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
  uint8_t ihdr[13];
  put_be32(ihdr, uint32_t(width));
  put_be32(ihdr + 4, uint32_t(height));
  ihdr[8] = uint8_t(bit_depth);
  ihdr[9] = uint8_t(color_type);
  ihdr[10] = 0;  // compression: deflate
  ihdr[11] = 0;  // filter method 0
  ihdr[12] = 0;  // no interlace
  errno = 0;
  bool ok = fwrite(sig, 1, 8, f.get()) == 8 && write_chunk(f.get(), "IHDR", ihdr, 13) &&
            write_chunk(f.get(), "IDAT", z.data(), z.size()) &&
            write_chunk(f.get(), "IEND", nullptr, 0);
  if (!ok) return fail(err, Status::io_error, "write failed: " + path + errno_text());
  return finish_file(&f, path, err);
}

// Formats a double with printf-style `fmt` into a std::string.
void append_num(std::string* s, const char* fmt, double v) {
  char buf[64];
  int n = snprintf(buf, sizeof buf, fmt, v);
  if (n > 0) s->append(buf, size_t(n) < sizeof buf ? size_t(n) : sizeof buf - 1);
}

}  // namespace

// ---- PLY -----------------------------------------------------------------------------------

namespace {

// Fixed length whatever the count (the comment line absorbs the digits), so that the header
// can be rewritten in place once the count is known.
std::string ply_header(uint64_t n) {
  const std::string count = std::to_string(n);
  return "ply\n"
         "format binary_little_endian 1.0\n"
         "comment mut3r points" + std::string(21 - count.size(), ' ') + "\n"
         "element vertex " + count + "\n"
         "property float x\n"
         "property float y\n"
         "property float z\n"
         "property uchar red\n"
         "property uchar green\n"
         "property uchar blue\n"
         "end_header\n";
}

constexpr size_t kPlyRecord = 15;  // 3 x float32 little-endian + 3 x uint8
constexpr size_t kPlyBatch = 4096;

}  // namespace

PlyWriter::~PlyWriter() {
  if (file_) finish(nullptr);
}

Status PlyWriter::open(const std::string& path, std::string* err) {
  if (file_) finish(nullptr);
  path_ = path;
  count_ = 0;
  std::string why;
  FILE* f = open_write(path, &why);
  if (!f) return fail(err, Status::io_error, why);
  file_ = f;
  buf_.resize(kPlyBatch * kPlyRecord);
  const std::string h = ply_header(0);
  errno = 0;
  if (fwrite(h.data(), 1, h.size(), f) != h.size())
    return fail(err, Status::io_error, "write failed: " + path + errno_text());
  return Status::ok;
}

Status PlyWriter::append(const float* xyz, const uint8_t* rgb, size_t n, std::string* err) {
  FILE* f = static_cast<FILE*>(file_);
  if (!f) return fail(err, Status::invalid_argument, "ply: writer is not open");
  if (n > 0 && (!xyz || !rgb))
    return fail(err, Status::invalid_argument, "ply: null point or colour array for " + path_);
  for (size_t i0 = 0; i0 < n; i0 += kPlyBatch) {
    const size_t m = n - i0 < kPlyBatch ? n - i0 : kPlyBatch;
    uint8_t* p = buf_.data();
    for (size_t i = i0; i < i0 + m; i++) {
      for (int c = 0; c < 3; c++) {  // little-endian whatever the host order
        uint32_t u;
        memcpy(&u, &xyz[3 * i + c], 4);
        p[0] = uint8_t(u);
        p[1] = uint8_t(u >> 8);
        p[2] = uint8_t(u >> 16);
        p[3] = uint8_t(u >> 24);
        p += 4;
      }
      p[0] = rgb[3 * i];
      p[1] = rgb[3 * i + 1];
      p[2] = rgb[3 * i + 2];
      p += 3;
    }
    errno = 0;
    if (fwrite(buf_.data(), 1, m * kPlyRecord, f) != m * kPlyRecord)
      return fail(err, Status::io_error, "write failed: " + path_ + errno_text());
    count_ += m;
  }
  return Status::ok;
}

Status PlyWriter::finish(std::string* err) {
  FILE* f = static_cast<FILE*>(file_);
  if (!f) return Status::ok;
  file_ = nullptr;
  const std::string h = ply_header(count_);
  errno = 0;
  bool ok = fflush(f) == 0 && fseek(f, 0, SEEK_SET) == 0 &&
            fwrite(h.data(), 1, h.size(), f) == h.size() && fflush(f) == 0;
  ok = fclose(f) == 0 && ok;
  if (!ok) return fail(err, Status::io_error, "write failed: " + path_ + errno_text());
  return Status::ok;
}

Status ply_write(const std::string& path, const float* xyz, const uint8_t* rgb, size_t n_points,
                 std::string* err) {
  if (n_points > 0 && (!xyz || !rgb))
    return fail(err, Status::invalid_argument, "ply: null point or colour array for " + path);
  PlyWriter w;
  Status s = w.open(path, err);
  if (s == Status::ok) s = w.append(xyz, rgb, n_points, err);
  if (s == Status::ok) s = w.finish(err);
  return s;
}

// ---- PNG -----------------------------------------------------------------------------------

Status png_write_gray16(const std::string& path, const uint16_t* pixels, int width, int height,
                        std::string* err) {
  if (!pixels) return fail(err, Status::invalid_argument, "png: null pixels for " + path);
  const size_t w = width > 0 ? size_t(width) : 0;
  return png_write(
      path, width, height, 16, 0, 2,
      [&](int y, uint8_t* dst) {
        const uint16_t* src = pixels + size_t(y) * w;
        for (size_t x = 0; x < w; x++) {  // PNG samples are big-endian
          dst[2 * x] = uint8_t(src[x] >> 8);
          dst[2 * x + 1] = uint8_t(src[x] & 0xFF);
        }
      },
      err);
}

Status png_write_rgb8(const std::string& path, const uint8_t* rgb, int width, int height,
                      std::string* err) {
  if (!rgb) return fail(err, Status::invalid_argument, "png: null pixels for " + path);
  const size_t w = width > 0 ? size_t(width) : 0;
  return png_write(
      path, width, height, 8, 2, 3,
      [&](int y, uint8_t* dst) { memcpy(dst, rgb + size_t(y) * w * 3, w * 3); }, err);
}

// ---- TUM -----------------------------------------------------------------------------------

std::string tum_line(double t, const float pose7[7]) {
  std::string s;
  // Integral timestamps (frame indices) print as integers; others with microseconds.
  if (std::isfinite(t) && t == std::floor(t) && std::fabs(t) < 1e15)
    append_num(&s, "%.0f", t);
  else
    append_num(&s, "%.6f", t);
  if (!pose7) return s;
  // CUT3R [tx ty tz qw qx qy qz] -> TUM tx ty tz qx qy qz qw.
  static const int order[7] = {0, 1, 2, 4, 5, 6, 3};
  for (int i = 0; i < 7; i++) {
    s += ' ';
    append_num(&s, "%.9g", double(pose7[order[i]]));
  }
  return s;
}

void motion_heatmap_rgb8(const float* g, int grid_w, int grid_h, int scale, uint8_t* rgb) {
  static const float stops[5][3] = {
      {0, 0, 0}, {87, 16, 110}, {188, 55, 84}, {249, 142, 9}, {252, 255, 164}};
  const int W = grid_w * scale;
  for (int gy = 0; gy < grid_h; gy++) {
    for (int gx = 0; gx < grid_w; gx++) {
      float v = g[gy * grid_w + gx];
      if (!(v >= 0.0f)) v = 0.0f;  // also NaN
      if (v > 1.0f) v = 1.0f;
      const float f = v * 4.0f;
      const int i = f >= 4.0f ? 3 : int(f);
      const float u = f - float(i);
      uint8_t c[3];
      for (int ch = 0; ch < 3; ch++)
        c[ch] = uint8_t(std::lround(stops[i][ch] + u * (stops[i + 1][ch] - stops[i][ch])));
      for (int y = gy * scale; y < (gy + 1) * scale; y++)
        for (int x = gx * scale; x < (gx + 1) * scale; x++) {
          uint8_t* px = rgb + (size_t(y) * W + x) * 3;
          px[0] = c[0];
          px[1] = c[1];
          px[2] = c[2];
        }
    }
  }
}

}  // namespace mut3r
