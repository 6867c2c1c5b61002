// numpy .npy v1/v2/v3 reading and v1 writing, float32 only.
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <memory>

#include "mut3r/io.h"

namespace mut3r {
namespace {

struct FileCloser {
  void operator()(FILE* f) const { if (f) fclose(f); }
};
using FilePtr = std::unique_ptr<FILE, FileCloser>;

bool fail(std::string* err, const std::string& msg) {
  if (err) *err = msg;
  return false;
}

// Parses "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 2, 3), }".
bool parse_header(const std::string& h, std::vector<int64_t>* shape, std::string* why) {
  auto d = h.find("'descr'");
  if (d == std::string::npos || h.find("'<f4'", d) == std::string::npos) {
    *why = "only little-endian float32 ('<f4') is supported";
    return false;
  }
  auto fo = h.find("'fortran_order'");
  if (fo == std::string::npos || h.find("False", fo) == std::string::npos ||
      h.find("False", fo) > h.find(',', fo + 15) + 8) {
    *why = "fortran_order arrays are not supported";
    return false;
  }
  auto s = h.find("'shape'");
  auto lp = s == std::string::npos ? s : h.find('(', s);
  auto rp = lp == std::string::npos ? lp : h.find(')', lp);
  if (rp == std::string::npos) {
    *why = "no shape in header";
    return false;
  }
  shape->clear();
  std::string inner = h.substr(lp + 1, rp - lp - 1);
  size_t i = 0;
  while (i < inner.size()) {
    while (i < inner.size() && (inner[i] == ' ' || inner[i] == ',')) i++;
    if (i >= inner.size()) break;
    int64_t v = 0;
    size_t j = i;
    while (j < inner.size() && inner[j] >= '0' && inner[j] <= '9') {
      v = v * 10 + (inner[j] - '0');
      if (v > (int64_t(1) << 40)) { *why = "dimension too large"; return false; }
      j++;
    }
    if (j == i) { *why = "bad shape"; return false; }
    shape->push_back(v);
    i = j;
  }
  return true;
}

}  // namespace

Status npy_read(const std::string& path, NpyArray* out, std::string* err) {
  FilePtr f(fopen(path.c_str(), "rb"));
  if (!f) {
    fail(err, "cannot open " + path);
    return Status::io_error;
  }
  unsigned char magic[8];
  if (fread(magic, 1, 8, f.get()) != 8 || memcmp(magic, "\x93NUMPY", 6) != 0) {
    fail(err, path + ": not a .npy file");
    return Status::format_error;
  }
  uint32_t hlen = 0;
  if (magic[6] == 1) {
    unsigned char b[2];
    if (fread(b, 1, 2, f.get()) != 2) { fail(err, path + ": truncated"); return Status::format_error; }
    hlen = b[0] | (b[1] << 8);
  } else {
    unsigned char b[4];
    if (fread(b, 1, 4, f.get()) != 4) { fail(err, path + ": truncated"); return Status::format_error; }
    hlen = b[0] | (b[1] << 8) | (b[2] << 16) | (uint32_t(b[3]) << 24);
  }
  if (hlen > (1u << 20)) { fail(err, path + ": header too large"); return Status::format_error; }
  std::string h(hlen, '\0');
  if (fread(&h[0], 1, hlen, f.get()) != hlen) { fail(err, path + ": truncated header"); return Status::format_error; }
  std::string why;
  if (!parse_header(h, &out->shape, &why)) {
    fail(err, path + ": " + why);
    return Status::format_error;
  }
  // The shape is the file's word: its product is checked against the bytes there are before
  // anything is allocated (a few bytes must not claim terabytes).
  const long data_pos = std::ftell(f.get());
  long file_end = -1;
  if (data_pos >= 0 && std::fseek(f.get(), 0, SEEK_END) == 0) file_end = std::ftell(f.get());
  if (file_end < data_pos || std::fseek(f.get(), data_pos, SEEK_SET) != 0) {
    fail(err, path + ": cannot read");
    return Status::io_error;
  }
  const uint64_t have = uint64_t(file_end - data_pos) / sizeof(float);
  uint64_t n = 1;
  for (auto d : out->shape) {
    if (d != 0 && n > have / uint64_t(d) + 1) n = have + 1;  // more than the file holds
    else n *= uint64_t(d);
  }
  if (n > have) {
    fail(err, path + ": truncated data (the shape needs more values than the file holds)");
    return Status::format_error;
  }
  out->data.resize(size_t(n));
  if (n && fread(out->data.data(), sizeof(float), size_t(n), f.get()) != size_t(n)) {
    fail(err, path + ": truncated data");
    return Status::format_error;
  }
  return Status::ok;
}

Status npy_write(const std::string& path, const float* data, const std::vector<int64_t>& shape,
                 std::string* err) {
  std::string h = "{'descr': '<f4', 'fortran_order': False, 'shape': (";
  int64_t n = 1;
  for (size_t i = 0; i < shape.size(); i++) {
    h += std::to_string(shape[i]);
    if (shape.size() == 1 || i + 1 < shape.size()) h += ",";
    if (i + 1 < shape.size()) h += " ";
    n *= shape[i];
  }
  h += "), }";
  // Pad so that magic(6) + version(2) + len(2) + header is a multiple of 64, ending in '\n'.
  size_t total = 10 + h.size() + 1;
  h.append((64 - total % 64) % 64, ' ');
  h += '\n';
  FilePtr f(fopen(path.c_str(), "wb"));
  if (!f) {
    fail(err, "cannot write " + path);
    return Status::io_error;
  }
  unsigned char pre[10] = {0x93, 'N', 'U', 'M', 'P', 'Y', 1, 0,
                           (unsigned char)(h.size() & 0xff), (unsigned char)(h.size() >> 8)};
  bool ok = fwrite(pre, 1, 10, f.get()) == 10 && fwrite(h.data(), 1, h.size(), f.get()) == h.size() &&
            (n == 0 || fwrite(data, sizeof(float), size_t(n), f.get()) == size_t(n));
  if (!ok || fflush(f.get()) != 0) {
    fail(err, "write failed: " + path);
    return Status::io_error;
  }
  return Status::ok;
}

}  // namespace mut3r
