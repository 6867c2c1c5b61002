// File formats (npy, PNG, PLY, TUM) and the C API's error paths.
#include <doctest/doctest.h>

#include <sys/stat.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iterator>
#include <random>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "mut3r/image.h"
#include "mut3r/io.h"
#include "mut3r/mut3r_c.h"

#include "test_stb.h"
#include "test_util.h"

using mut3r::Status;

namespace {

std::string out_dir() {
  std::string d = std::string(MUT3R_TEST_OUT) + "/io";
  mkdir(d.c_str(), 0777);
  return d;
}

using test::exists;
using test::read_bytes;

// Independent (bitwise, table-free) checksums to verify the encoder's.
uint32_t ref_crc32(const uint8_t* p, size_t n) {
  uint32_t c = 0xFFFFFFFFu;
  for (size_t i = 0; i < n; i++) {
    c ^= p[i];
    for (int k = 0; k < 8; k++) c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));
  }
  return ~c;
}

uint32_t ref_adler32(const uint8_t* p, size_t n) {
  uint64_t a = 1, b = 0;
  for (size_t i = 0; i < n; i++) {
    a = (a + p[i]) % 65521;
    b = (b + a) % 65521;
  }
  return uint32_t((b << 16) | a);
}

uint32_t be32(const uint8_t* p) {
  return (uint32_t(p[0]) << 24) | (uint32_t(p[1]) << 16) | (uint32_t(p[2]) << 8) | p[3];
}

// Walks a PNG: checks the signature, every chunk CRC, that IDAT is a zlib stream of stored
// blocks whose Adler-32 matches, and returns the inflated scanlines.
std::vector<uint8_t> check_png_structure(const std::vector<uint8_t>& f, int* w, int* h,
                                         int* depth, int* ctype) {
  static const uint8_t sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
  REQUIRE(f.size() > 8);
  REQUIRE(memcmp(f.data(), sig, 8) == 0);
  size_t pos = 8;
  std::vector<uint8_t> z;
  bool seen_iend = false;
  while (pos + 12 <= f.size()) {
    uint32_t len = be32(&f[pos]);
    REQUIRE(pos + 12 + len <= f.size());
    std::string type(reinterpret_cast<const char*>(&f[pos + 4]), 4);
    uint32_t crc = be32(&f[pos + 8 + len]);
    CHECK(crc == ref_crc32(&f[pos + 4], len + 4));
    if (type == "IHDR") {
      REQUIRE(len == 13);
      *w = int(be32(&f[pos + 8]));
      *h = int(be32(&f[pos + 12]));
      *depth = f[pos + 16];
      *ctype = f[pos + 17];
      CHECK(f[pos + 18] == 0);
      CHECK(f[pos + 19] == 0);
      CHECK(f[pos + 20] == 0);
    } else if (type == "IDAT") {
      z.insert(z.end(), f.begin() + long(pos + 8), f.begin() + long(pos + 8 + len));
    } else if (type == "IEND") {
      seen_iend = true;
      CHECK(len == 0);
    }
    pos += 12 + len;
  }
  CHECK(seen_iend);
  CHECK(pos == f.size());
  // zlib: header, stored blocks, Adler-32.
  REQUIRE(z.size() >= 6);
  CHECK(((unsigned(z[0]) << 8) | z[1]) % 31 == 0);
  CHECK((z[0] & 0x0F) == 8);
  std::vector<uint8_t> raw;
  size_t zp = 2;
  bool final_block = false;
  while (!final_block) {
    REQUIRE(zp + 5 <= z.size());
    final_block = (z[zp] & 1) != 0;
    CHECK((z[zp] >> 1) == 0);  // BTYPE 00, no other bits
    unsigned len = z[zp + 1] | (unsigned(z[zp + 2]) << 8);
    unsigned nlen = z[zp + 3] | (unsigned(z[zp + 4]) << 8);
    CHECK((len ^ 0xFFFFu) == nlen);
    zp += 5;
    REQUIRE(zp + len <= z.size());
    raw.insert(raw.end(), z.begin() + long(zp), z.begin() + long(zp + len));
    zp += len;
  }
  REQUIRE(zp + 4 == z.size());
  CHECK(be32(&z[zp]) == ref_adler32(raw.data(), raw.size()));
  return raw;
}

}  // namespace

TEST_CASE("reference checksums") {
  const char* s = "123456789";
  CHECK(ref_crc32(reinterpret_cast<const uint8_t*>(s), 9) == 0xCBF43926u);
  const char* w = "Wikipedia";
  CHECK(ref_adler32(reinterpret_cast<const uint8_t*>(w), 9) == 0x11E60398u);
}

TEST_CASE("npy round trip") {
  const std::string d = out_dir();
  const std::vector<std::vector<int64_t>> shapes = {
      {2, 3, 4}, {1, 48, 80, 3}, {7}, {}, {1}, {0}, {3, 0, 2}, {1, 7}, {1, 4, 4}};
  int k = 0;
  for (const auto& shape : shapes) {
    int64_t n = 1;
    for (auto s : shape) n *= s;
    std::vector<float> v(static_cast<size_t>(n));
    for (int64_t i = 0; i < n; i++) v[size_t(i)] = float(i) * 0.37f - 3.0f + float(k);
    if (n > 2) {
      v[1] = -0.0f;
      v[2] = 1e-38f;
    }
    const std::string p = d + "/rt_" + std::to_string(k++) + ".npy";
    std::string err;
    REQUIRE(mut3r::npy_write(p, v.data(), shape, &err) == Status::ok);
    // Header is padded to a multiple of 64 bytes (numpy's v1 rule).
    auto bytes = read_bytes(p);
    REQUIRE(bytes.size() >= 10);
    size_t hlen = bytes[8] | (size_t(bytes[9]) << 8);
    CHECK((10 + hlen) % 64 == 0);
    CHECK(bytes.size() == 10 + hlen + 4 * size_t(n));
    CHECK(bytes[10 + hlen - 1] == '\n');
    mut3r::NpyArray a;
    REQUIRE(mut3r::npy_read(p, &a, &err) == Status::ok);
    CHECK(a.shape == shape);
    REQUIRE(a.data.size() == v.size());
    CHECK((v.empty() || memcmp(a.data.data(), v.data(), v.size() * 4) == 0));  // bitwise: -0.0 too
  }
  // The textual shape numpy expects: "(7,)" for 1-d, "()" for 0-d.
  {
    auto b = read_bytes(d + "/rt_2.npy");
    std::string h(b.begin() + 10, b.end());
    CHECK(h.find("'shape': (7,)") != std::string::npos);
    auto b0 = read_bytes(d + "/rt_3.npy");
    std::string h0(b0.begin() + 10, b0.end());
    CHECK(h0.find("'shape': ()") != std::string::npos);
    CHECK((b0.size() - 4) % 64 == 0);  // header + one element
  }
}

TEST_CASE("npy errors") {
  std::string err;
  mut3r::NpyArray a;
  CHECK(mut3r::npy_read(out_dir() + "/does_not_exist.npy", &a, &err) == Status::io_error);
  CHECK(!err.empty());
  const std::string bad = out_dir() + "/bad.npy";
  {
    std::ofstream f(bad, std::ios::binary);
    f << "not a numpy file at all";
  }
  err.clear();
  CHECK(mut3r::npy_read(bad, &a, &err) == Status::format_error);
  CHECK(!err.empty());
  float x = 1;
  err.clear();
  CHECK(mut3r::npy_write(out_dir() + "/no/such/dir/x.npy", &x, {1}, &err) == Status::io_error);
  CHECK(!err.empty());
  // A header's shape larger than the file: refused before anything is allocated, also where
  // the product of the dimensions overflows 64 bits (a few bytes must not claim terabytes).
  const float four[4] = {1, 2, 3, 4};
  REQUIRE(mut3r::npy_write(bad, four, {4}, &err) == Status::ok);
  for (const char* shape : {"(5,)", "(2, 3)", "(1099511627776, 1099511627776, 16)", "(1000000000000,)"}) {
    CAPTURE(shape);
    std::string h = std::string("{'descr': '<f4', 'fortran_order': False, 'shape': ") + shape + ", }";
    while ((10 + h.size() + 1) % 64 != 0) h += ' ';
    h += '\n';
    std::string file = std::string("\x93NUMPY\x01\x00", 8);
    file += char(h.size() & 0xFF);
    file += char(h.size() >> 8);
    file += h;
    file.append(reinterpret_cast<const char*>(four), sizeof four);  // 4 values
    const std::string p = out_dir() + "/shape.npy";
    {
      std::ofstream f(p, std::ios::binary);
      f << file;
    }
    err.clear();
    CHECK(mut3r::npy_read(p, &a, &err) == Status::format_error);
    CHECK_MESSAGE(err.find("truncated") != std::string::npos, err);
  }
  // The same file as written: read back.
  REQUIRE(mut3r::npy_read(bad, &a, &err) == Status::ok);
  CHECK(a.data == std::vector<float>(four, four + 4));
}

namespace {

// A w x h RGB PNG of px written by png_write_rgb8, as bytes, and where its first IDAT chunk
// starts (its length field).
std::vector<uint8_t> png_file(const std::vector<uint8_t>& px, int w, int h, size_t* idat_chunk) {
  const std::string p = out_dir() + "/idat_test.png";
  std::string err;
  REQUIRE(mut3r::png_write_rgb8(p, px.data(), w, h, &err) == Status::ok);
  const auto file = read_bytes(p);
  const std::string s(file.begin(), file.end());
  const size_t idat = s.find("IDAT");
  REQUIRE(idat != std::string::npos);
  *idat_chunk = idat - 4;
  return file;
}
// An empty IDAT chunk, with its CRC.
const unsigned char kEmptyIdat[12] = {0, 0, 0, 0, 'I', 'D', 'A', 'T', 0x35, 0xAF, 0x06, 0x1E};

}  // namespace

TEST_CASE("png with an empty IDAT chunk before the image data: decoded as without it") {
  // Legal PNG; stb_image would copy its zero bytes to a buffer it has not allocated yet
  // (undefined behaviour: tools/test.sh's sanitized build aborts), so the loader leaves such chunks out.
  const int w = 9, h = 5;
  std::vector<uint8_t> px(size_t(w) * h * 3);
  for (size_t i = 0; i < px.size(); i++) px[i] = uint8_t(i * 37 + 11);
  size_t idat = 0;
  const auto file = png_file(px, w, h, &idat);
  std::string err;
  for (int copies = 1; copies <= 2; copies++) {
    CAPTURE(copies);
    std::vector<uint8_t> edited(file.begin(), file.begin() + long(idat));
    for (int c = 0; c < copies; c++) edited.insert(edited.end(), kEmptyIdat, kEmptyIdat + 12);
    edited.insert(edited.end(), file.begin() + long(idat), file.end());
    const std::string q = out_dir() + "/empty_idat_edited.png";
    {
      std::ofstream f(q, std::ios::binary);
      f.write(reinterpret_cast<const char*>(edited.data()), std::streamsize(edited.size()));
    }
    mut3r::ImageU8 img;
    REQUIRE_MESSAGE(mut3r::load_image(q, &img, &err) == Status::ok, err);
    CHECK(img.width == w);
    CHECK(img.height == h);
    CHECK(img.rgb == px);
  }
}

TEST_CASE("png cut short inside an empty IDAT chunk's CRC: an error, no undefined behaviour") {
  // The file ends 8 to 11 bytes into an empty IDAT before any image data: stb_image reads the
  // chunk's zero bytes (to a buffer it has not allocated) before it finds the CRC missing. The
  // loader cuts the file before such a chunk; the sanitized build aborts on the copy otherwise.
  const int w = 4, h = 3;
  size_t idat = 0;
  const auto file = png_file(std::vector<uint8_t>(size_t(w) * h * 3, 200), w, h, &idat);
  for (int crc_bytes = 0; crc_bytes < 4; crc_bytes++) {
    CAPTURE(crc_bytes);
    std::vector<uint8_t> edited(file.begin(), file.begin() + long(idat));
    edited.insert(edited.end(), kEmptyIdat, kEmptyIdat + 8 + crc_bytes);
    mut3r::ImageU8 img;
    std::string err;
    CHECK(mut3r::decode_image(edited.data(), edited.size(), &img, &err) != Status::ok);
    CHECK(!err.empty());
  }
}

TEST_CASE("png gray16: exact values, re-decoded by stb_image") {
  const std::string d = out_dir();
  // Small image with extreme values, and one large enough for several stored blocks
  // (a block boundary then falls inside a row).
  const int sizes[][2] = {{7, 5}, {1, 1}, {300, 200}, {65, 1024}};
  int k = 0;
  for (const auto& s : sizes) {
    const int w = s[0], h = s[1];
    std::vector<uint16_t> px(size_t(w) * size_t(h));
    for (size_t i = 0; i < px.size(); i++) px[i] = uint16_t((i * 2654435761u) >> 7);
    px[0] = 0;
    if (px.size() > 1) px[1] = 65535;
    if (px.size() > 2) px[2] = 0x1234;
    if (px.size() > 3) px[3] = 0x00FF;
    if (px.size() > 4) px[4] = 0xFF00;
    const std::string p = d + "/g16_" + std::to_string(k++) + ".png";
    std::string err;
    REQUIRE(mut3r::png_write_gray16(p, px.data(), w, h, &err) == Status::ok);

    auto file = read_bytes(p);
    int pw = 0, ph = 0, depth = 0, ctype = -1;
    auto raw = check_png_structure(file, &pw, &ph, &depth, &ctype);
    CHECK(pw == w);
    CHECK(ph == h);
    CHECK(depth == 16);
    CHECK(ctype == 0);
    REQUIRE(raw.size() == size_t(h) * (1 + 2 * size_t(w)));
    // Big-endian samples behind filter byte 0.
    CHECK(raw[0] == 0);
    if (px.size() > 2) {
      CHECK(raw[1 + 2 * 2] == 0x12);
      CHECK(raw[1 + 2 * 2 + 1] == 0x34);
    }

    int dw = 0, dh = 0, dc = 0;
    CHECK(stbi_is_16_bit(p.c_str()) == 1);
    stbi_us* dec = stbi_load_16(p.c_str(), &dw, &dh, &dc, 0);
    REQUIRE(dec != nullptr);
    CHECK(dw == w);
    CHECK(dh == h);
    CHECK(dc == 1);
    size_t mismatches = 0;
    for (size_t i = 0; i < px.size(); i++) mismatches += dec[i] != px[i];
    CHECK(mismatches == 0);
    stbi_image_free(dec);
  }
}

TEST_CASE("png rgb8: exact values, re-decoded by stb_image") {
  const std::string d = out_dir();
  const int sizes[][2] = {{13, 7}, {1, 1}, {257, 100}};
  int k = 0;
  for (const auto& s : sizes) {
    const int w = s[0], h = s[1];
    std::vector<uint8_t> px(size_t(w) * size_t(h) * 3);
    for (size_t i = 0; i < px.size(); i++) px[i] = uint8_t((i * 31 + i / 7) & 0xFF);
    px[0] = 0;
    if (px.size() > 5) {
      px[1] = 255;
      px[2] = 128;
    }
    const std::string p = d + "/rgb8_" + std::to_string(k++) + ".png";
    std::string err;
    REQUIRE(mut3r::png_write_rgb8(p, px.data(), w, h, &err) == Status::ok);
    auto file = read_bytes(p);
    int pw = 0, ph = 0, depth = 0, ctype = -1;
    auto raw = check_png_structure(file, &pw, &ph, &depth, &ctype);
    CHECK(pw == w);
    CHECK(ph == h);
    CHECK(depth == 8);
    CHECK(ctype == 2);
    CHECK(raw.size() == size_t(h) * (1 + 3 * size_t(w)));

    int dw = 0, dh = 0, dc = 0;
    CHECK(stbi_is_16_bit(p.c_str()) == 0);
    stbi_uc* dec = stbi_load(p.c_str(), &dw, &dh, &dc, 0);
    REQUIRE(dec != nullptr);
    CHECK(dw == w);
    CHECK(dh == h);
    CHECK(dc == 3);
    CHECK(memcmp(dec, px.data(), px.size()) == 0);
    stbi_image_free(dec);
  }
}

TEST_CASE("png errors") {
  std::string err;
  uint16_t g = 1;
  uint8_t c[3] = {1, 2, 3};
  CHECK(mut3r::png_write_gray16(out_dir() + "/e.png", &g, 0, 1, &err) == Status::invalid_argument);
  CHECK(!err.empty());
  err.clear();
  CHECK(mut3r::png_write_rgb8(out_dir() + "/e.png", c, 1, -3, &err) == Status::invalid_argument);
  CHECK(!err.empty());
  err.clear();
  CHECK(mut3r::png_write_rgb8(out_dir() + "/e.png", nullptr, 1, 1, &err) ==
        Status::invalid_argument);
  err.clear();
  CHECK(mut3r::png_write_gray16(out_dir() + "/no/such/dir/e.png", &g, 1, 1, &err) ==
        Status::io_error);
  CHECK(err.find("no/such/dir") != std::string::npos);
}

TEST_CASE("ply: header and binary layout") {
  const std::string p = out_dir() + "/pts.ply";
  const float xyz[9] = {1.0f, -2.5f, 3.25f, 0.0f, 1e-3f, -7.0f, 100.0f, 200.0f, 300.0f};
  const uint8_t rgb[9] = {255, 0, 128, 1, 2, 3, 10, 20, 30};
  std::string err;
  REQUIRE(mut3r::ply_write(p, xyz, rgb, 3, &err) == Status::ok);
  auto b = read_bytes(p);
  const std::string header =
      "ply\n"
      "format binary_little_endian 1.0\n"
      "comment mut3r points                    \n"
      "element vertex 3\n"
      "property float x\n"
      "property float y\n"
      "property float z\n"
      "property uchar red\n"
      "property uchar green\n"
      "property uchar blue\n"
      "end_header\n";
  REQUIRE(b.size() == header.size() + 3 * 15);
  CHECK(std::string(b.begin(), b.begin() + long(header.size())) == header);
  for (int i = 0; i < 3; i++) {
    const uint8_t* v = &b[header.size() + 15 * size_t(i)];
    for (int c = 0; c < 3; c++) {
      uint32_t u = v[4 * c] | (uint32_t(v[4 * c + 1]) << 8) | (uint32_t(v[4 * c + 2]) << 16) |
                   (uint32_t(v[4 * c + 3]) << 24);
      float f;
      memcpy(&f, &u, 4);
      CHECK(f == xyz[3 * i + c]);
    }
    CHECK(v[12] == rgb[3 * i]);
    CHECK(v[13] == rgb[3 * i + 1]);
    CHECK(v[14] == rgb[3 * i + 2]);
  }
  // Empty cloud: header only; more than one batch.
  REQUIRE(mut3r::ply_write(out_dir() + "/empty.ply", nullptr, nullptr, 0, &err) == Status::ok);
  CHECK(read_bytes(out_dir() + "/empty.ply").size() == header.size());
  std::vector<float> big(3 * 10000, 0.5f);
  std::vector<uint8_t> bigc(3 * 10000, 7);
  REQUIRE(mut3r::ply_write(out_dir() + "/big.ply", big.data(), bigc.data(), 10000, &err) ==
          Status::ok);
  // The header has a fixed length whatever the count.
  CHECK(read_bytes(out_dir() + "/big.ply").size() == header.size() + 10000 * 15);
  // Errors.
  err.clear();
  CHECK(mut3r::ply_write(p, nullptr, rgb, 3, &err) == Status::invalid_argument);
  CHECK(!err.empty());
  err.clear();
  CHECK(mut3r::ply_write(out_dir() + "/no/such/dir/p.ply", xyz, rgb, 3, &err) == Status::io_error);
  CHECK(err.find("no/such/dir") != std::string::npos);
}

TEST_CASE("PlyWriter: streamed appends; a writer dropped before finish leaves a valid file") {
  const std::string p = out_dir() + "/stream.ply";
  const float xyz[9] = {1, 2, 3, 4, 5, 6, 7, 8, 9};
  const uint8_t rgb[9] = {9, 8, 7, 6, 5, 4, 3, 2, 1};
  std::string err;
  {
    mut3r::PlyWriter w;
    REQUIRE(w.open(p, &err) == Status::ok);
    REQUIRE(w.append(xyz, rgb, 2, &err) == Status::ok);
    REQUIRE(w.append(xyz + 6, rgb + 6, 1, &err) == Status::ok);
    CHECK(w.count() == 3);
  }  // no finish(): the destructor writes the count
  mut3r::PlyWriter one;
  REQUIRE(one.open(out_dir() + "/one.ply", &err) == Status::ok);
  REQUIRE(one.append(xyz, rgb, 3, &err) == Status::ok);
  REQUIRE(one.finish(&err) == Status::ok);
  CHECK(read_bytes(p) == read_bytes(out_dir() + "/one.ply"));
  const auto b = read_bytes(p);
  const std::string text(b.begin(), b.end());
  CHECK(text.find("element vertex 3\n") != std::string::npos);
  mut3r::PlyWriter closed;
  CHECK(closed.append(xyz, rgb, 1, &err) == Status::invalid_argument);
}

TEST_CASE("tum_line: CUT3R [t q(wxyz)] to TUM [t q(xyzw)]") {
  const float pose[7] = {1.5f, -2.25f, 3.0f, 0.7f, 0.1f, -0.2f, 0.3f};
  std::string line = mut3r::tum_line(4, pose);
  CHECK(line.substr(0, 2) == "4 ");
  std::istringstream is(line);
  double v[8];
  for (double& x : v) REQUIRE(bool(is >> x));
  std::string rest;
  CHECK(!(is >> rest));
  CHECK(v[0] == 4.0);
  const int order[7] = {0, 1, 2, 4, 5, 6, 3};  // tx ty tz qx qy qz qw
  for (int i = 0; i < 7; i++) CHECK(float(v[1 + i]) == pose[order[i]]);  // %.9g round-trips
  // Enough digits to reproduce a float exactly.
  const float fine[7] = {0.123456789f, 1e-7f, -12345.678f, 1.0f, 0.0f, 0.0f, 0.0f};
  std::istringstream is2(mut3r::tum_line(0, fine));
  for (double& x : v) REQUIRE(bool(is2 >> x));
  CHECK(float(v[1]) == fine[0]);
  CHECK(float(v[2]) == fine[1]);
  CHECK(float(v[3]) == fine[2]);
  CHECK(v[7] == 1.0);
  // Real-valued timestamps keep their fraction.
  std::istringstream is3(mut3r::tum_line(1305031102.175304, fine));
  REQUIRE(bool(is3 >> v[0]));
  CHECK(std::fabs(v[0] - 1305031102.175304) < 1e-6);
  CHECK(mut3r::tum_line(0, pose).find('\n') == std::string::npos);
}

// ---- C API ---------------------------------------------------------------------------------

TEST_CASE("C API: status strings and error state") {
  CHECK(MUT3R_OK == 0);
  CHECK(std::string(mut3r_status_string(MUT3R_OK)) == "ok");
  CHECK(std::string(mut3r_status_string(MUT3R_IO_ERROR)) == "I/O error");
  CHECK(std::string(mut3r_status_string(MUT3R_OUT_OF_MEMORY)) == "out of memory");
  CHECK(std::string(mut3r_status_string(-1)) == "unknown status");
  CHECK(std::string(mut3r_status_string(1000)) == "unknown status");
  CHECK(mut3r_last_error() != nullptr);
}

TEST_CASE("C API: null pointers are invalid_argument, never a crash") {
  mut3r_model* m = reinterpret_cast<mut3r_model*>(0x1);
  CHECK(mut3r_model_load(nullptr, &m) == MUT3R_INVALID_ARGUMENT);
  CHECK(m == nullptr);
  CHECK(std::string(mut3r_last_error()).find("null") != std::string::npos);
  CHECK(mut3r_model_load("x.gguf", nullptr) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_model_load_memory(nullptr, 10, &m) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_model_load_memory("GGUF", 0, &m) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_model_load_memory("GGUF", 4, nullptr) == MUT3R_INVALID_ARGUMENT);

  mut3r_model_config info;
  CHECK(mut3r_model_info(nullptr, &info) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_model_info(nullptr, nullptr) == MUT3R_INVALID_ARGUMENT);

  mut3r_stream_options opt;
  mut3r_stream_options_init(&opt);
  mut3r_stream_options_init(nullptr);
  CHECK(opt.width == 0);
  CHECK(opt.arena == nullptr);
  CHECK(opt.gate == 1);  // MUT3R gating on by default, with the engine's defaults
  CHECK(opt.gate_mode == MUT3R_GATE_TWO_PASS);
  CHECK(opt.gate_beta == 1.0f);
  CHECK(opt.gate_tau == 1.0f);
  CHECK(opt.gate_layer_begin == 0);
  CHECK(opt.gate_layer_end == -1);
  CHECK(opt.gate_self == 1);
  CHECK(opt.gate_state == 1);
  CHECK(opt.gate_img == 1);
  CHECK(opt.attention == MUT3R_ATTENTION_AUTO);
  CHECK(opt.gate_score_override == nullptr);
  opt.width = 64;
  opt.height = 48;
  size_t bytes = 123;
  CHECK(mut3r_stream_plan_arena_bytes(nullptr, &opt, &bytes) == MUT3R_INVALID_ARGUMENT);
  CHECK(bytes == 0);
  CHECK(mut3r_stream_plan_arena_bytes(nullptr, nullptr, nullptr) == MUT3R_INVALID_ARGUMENT);
  mut3r_stream* s = reinterpret_cast<mut3r_stream*>(0x1);
  CHECK(mut3r_stream_create(nullptr, &opt, &s) == MUT3R_INVALID_ARGUMENT);
  CHECK(s == nullptr);
  CHECK(mut3r_stream_create(nullptr, &opt, nullptr) == MUT3R_INVALID_ARGUMENT);
  mut3r_frame fr;
  float img[3] = {0, 0, 0};
  CHECK(mut3r_stream_step(nullptr, img, &fr) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_stream_step(nullptr, nullptr, nullptr) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_stream_reset(nullptr) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_stream_arena_bytes(nullptr, &bytes) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_stream_arena_bytes(nullptr, nullptr) == MUT3R_INVALID_ARGUMENT);
  int frames = 5;
  CHECK(mut3r_stream_frames_done(nullptr, &frames) == MUT3R_INVALID_ARGUMENT);
  CHECK(frames == 0);
  mut3r_stream_free(nullptr);
  mut3r_model_free(nullptr);
}

TEST_CASE("C API: missing and corrupt model files") {
  mut3r_model* m = reinterpret_cast<mut3r_model*>(0x1);
  int rc = mut3r_model_load((out_dir() + "/no_such_model.gguf").c_str(), &m);
  CHECK(rc == MUT3R_IO_ERROR);
  CHECK(m == nullptr);
  CHECK(std::string(mut3r_last_error()).size() > 0);

  const std::string junk = out_dir() + "/junk.gguf";
  {
    std::ofstream f(junk, std::ios::binary);
    for (int i = 0; i < 4096; i++) f.put(char((i * 7919) & 0xFF));
  }
  m = reinterpret_cast<mut3r_model*>(0x1);
  rc = mut3r_model_load(junk.c_str(), &m);
  CHECK(rc == MUT3R_FORMAT_ERROR);
  CHECK(m == nullptr);
  CHECK(std::string(mut3r_last_error()).size() > 0);

  static const char blob[] = "this is not a gguf blob, just some bytes of text";
  m = reinterpret_cast<mut3r_model*>(0x1);
  rc = mut3r_model_load_memory(blob, sizeof blob, &m);
  CHECK(rc == MUT3R_FORMAT_ERROR);
  CHECK(m == nullptr);

  // A GGUF header cut short.
  static const unsigned char trunc[] = {'G', 'G', 'U', 'F', 3, 0, 0, 0, 1};
  rc = mut3r_model_load_memory(trunc, sizeof trunc, &m);
  CHECK(rc == MUT3R_FORMAT_ERROR);
  CHECK(m == nullptr);

  // mut3r_status_string is pure: it leaves the last error alone.
  CHECK(mut3r_model_load(nullptr, nullptr) == MUT3R_INVALID_ARGUMENT);
  CHECK(std::string(mut3r_last_error()).size() > 0);
  mut3r_stream_options opt;
  mut3r_stream_options_init(&opt);
  CHECK(std::string(mut3r_status_string(MUT3R_OK)) == "ok");  // pure: no effect
  CHECK(std::string(mut3r_last_error()).size() > 0);
}

namespace {

std::string golden_gguf(const char* name) { return std::string(MUT3R_TEST_OUT) + "/" + name + ".gguf"; }

float max_abs(const float* a, size_t n) {
  float m = 0;
  for (size_t i = 0; i < n; i++) m = std::max(m, std::fabs(a[i]));
  return m;
}

float max_diff(const float* a, const float* b, size_t n) {
  float m = 0;
  for (size_t i = 0; i < n; i++) {
    float d = std::fabs(a[i] - b[i]);
    if (!(d <= m)) m = d;  // NaN propagates as a failure
  }
  return m;
}

}  // namespace

// Needs the converted golden models (CTest runs convert_golden_models first: a fixture).
TEST_CASE("C API: damaged model bytes (seeded): refused with a message, or loaded and run; never a crash") {
  // Each case damages a copy of a converted golden model in memory: a few bytes changed in the
  // header and tensor table (the first 32 KiB), a 64-bit field there set to a huge value, the
  // file cut short, or bytes changed anywhere (tensor data too). The loader must refuse with a
  // format or model error and a message, or accept, in which case a stream on it must run a
  // frame (weights may now be NaN) or fail with a status: the process must survive all.
  const std::string g = std::string(MUT3R_TEST_DATA) + "/golden/tiny-dpt";
  mut3r::NpyArray in;
  std::string err;
  REQUIRE(mut3r::npy_read(g + "/inputs/img_000.npy", &in, &err) == Status::ok);
  int refused = 0, ran = 0;
  for (const char* name : {"tiny-dpt", "tiny-linear"}) {
    const std::string path = golden_gguf(name);
    REQUIRE_MESSAGE(exists(path), path << " not found: run the convert_golden_models test first");
    std::ifstream f(path, std::ios::binary);
    const std::vector<unsigned char> good((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
    REQUIRE(good.size() > 65536);
    std::mt19937 rng(2024);
    for (int c = 0; c < 150; c++) {
      CAPTURE(name);
      CAPTURE(c);
      std::vector<unsigned char> bad = good;
      auto pick = [&](size_t n) { return size_t(rng() % n); };
      switch (c % 4) {
        case 0:
          for (int i = 0, n = 1 + int(pick(8)); i < n; i++) bad[pick(32768)] = (unsigned char)rng();
          break;
        case 1: {
          const uint64_t huge = uint64_t(1) << (32 + pick(31));
          std::memcpy(&bad[pick(32768 - 8)], &huge, 8);
          break;
        }
        case 2: bad.resize(pick(bad.size())); break;
        default:
          for (int i = 0, n = 1 + int(pick(64)); i < n; i++) bad[pick(bad.size())] = (unsigned char)rng();
      }
      mut3r_model* m = nullptr;
      const int rc = mut3r_model_load_memory(bad.data(), bad.size(), &m);
      if (rc != MUT3R_OK) {
        CHECK((rc == MUT3R_FORMAT_ERROR || rc == MUT3R_MODEL_MISMATCH || rc == MUT3R_UNSUPPORTED));
        CHECK(m == nullptr);
        CHECK(std::string(mut3r_last_error()).size() > 0);
        refused++;
        continue;
      }
      REQUIRE(m != nullptr);
      mut3r_stream_options opt;
      mut3r_stream_options_init(&opt);
      opt.width = 80;
      opt.height = 48;
      opt.threads = 1;
      mut3r_stream* s = nullptr;
      if (mut3r_stream_create(m, &opt, &s) == MUT3R_OK) {
        mut3r_frame fr;
        const int rs = mut3r_stream_step(s, in.data.data(), &fr);
        CHECK((rs == MUT3R_OK || std::string(mut3r_last_error()).size() > 0));
        ran++;
        mut3r_stream_free(s);
      } else {
        CHECK(std::string(mut3r_last_error()).size() > 0);
      }
      mut3r_model_free(m);
    }
  }
  MESSAGE("damaged models: " << refused << " refused, " << ran << " ran a frame");
  // Both outcomes occur: the damage is not all in one place.
  CHECK(refused > 10);
  CHECK(ran > 10);
}

TEST_CASE("C API: two streams of one model stepped at once from two threads, with different thread counts, give their sequential results bit for bit") {
  // The model is read-only and each stream owns its state and arena, so streams may run
  // concurrently; the kernels' thread count is the calling thread's (each stream sets its own
  // before a frame), and a stream's arena was planned for its count.
  const std::string path = golden_gguf("tiny-dpt");
  REQUIRE_MESSAGE(exists(path), path << " not found: run the convert_golden_models test first");
  mut3r_model* m = nullptr;
  REQUIRE(mut3r_model_load(path.c_str(), &m) == MUT3R_OK);
  const std::string g = std::string(MUT3R_TEST_DATA) + "/golden/tiny-dpt";
  std::vector<mut3r::NpyArray> in(2);
  std::string err;
  for (int t = 0; t < 2; t++)
    REQUIRE(mut3r::npy_read(g + "/inputs/img_00" + std::to_string(t) + ".npy", &in[size_t(t)], &err) == Status::ok);
  const int kRounds = 30;
  // Runs kRounds x 2 frames (a reset between rounds), the two frames in the order given, and
  // keeps every frame's points and pose. The two streams take the frames in opposite orders,
  // so that any state they shared would show (a process-wide K^T buffer in attention fails
  // this every time in 30 rounds; 6 rounds caught it once in three).
  auto run = [&](int threads, int first, std::vector<float>* got, int* status) {
    mut3r_stream_options opt;
    mut3r_stream_options_init(&opt);
    opt.width = 80;
    opt.height = 48;
    opt.threads = threads;
    mut3r_stream* s = nullptr;
    *status = mut3r_stream_create(m, &opt, &s);
    if (*status != MUT3R_OK) return;
    for (int r = 0; r < kRounds && *status == MUT3R_OK; r++) {
      for (int t = 0; t < 2 && *status == MUT3R_OK; t++) {
        mut3r_frame fr;
        *status = mut3r_stream_step(s, in[size_t(t ^ first)].data.data(), &fr);
        if (*status != MUT3R_OK) break;
        got->insert(got->end(), fr.pts3d_in_self_view, fr.pts3d_in_self_view + 80 * 48 * 3);
        got->insert(got->end(), fr.camera_pose, fr.camera_pose + 7);
      }
      if (*status == MUT3R_OK) *status = mut3r_stream_reset(s);
    }
    mut3r_stream_free(s);
  };
  std::vector<float> ref2, ref1, got2, got1;
  int st = -1;
  run(2, 0, &ref2, &st);
  REQUIRE(st == MUT3R_OK);
  run(1, 1, &ref1, &st);
  REQUIRE(st == MUT3R_OK);
  int st2 = -1, st1 = -1;
  std::thread a([&] { run(2, 0, &got2, &st2); });
  std::thread b([&] { run(1, 1, &got1, &st1); });
  a.join();
  b.join();
  CHECK(st2 == MUT3R_OK);
  CHECK(st1 == MUT3R_OK);
  REQUIRE(got2.size() == ref2.size());
  REQUIRE(got1.size() == ref1.size());
  CHECK(std::memcmp(got2.data(), ref2.data(), ref2.size() * sizeof(float)) == 0);
  CHECK(std::memcmp(got1.data(), ref1.data(), ref1.size() * sizeof(float)) == 0);
  mut3r_model_free(m);
}

TEST_CASE("C API: a golden model through the C interface") {
  const std::string path = golden_gguf("tiny-dpt");
  REQUIRE_MESSAGE(exists(path), path << " not found: run the convert_golden_models test first");
  mut3r_model* m = nullptr;
  int rc = mut3r_model_load(path.c_str(), &m);
  REQUIRE_MESSAGE(rc == MUT3R_OK, mut3r_last_error());
  REQUIRE(m != nullptr);
  CHECK(std::string(mut3r_last_error()).empty());

  mut3r_model_config info;
  REQUIRE(mut3r_model_info(m, &info) == MUT3R_OK);
  CHECK(info.patch_size == 16);
  CHECK(info.train_size == 80);
  CHECK(info.head_type == MUT3R_HEAD_DPT);
  CHECK(info.enc_dim == 64);
  CHECK(info.enc_depth == 2);
  CHECK(info.enc_heads == 4);
  CHECK(info.dec_dim == 32);
  CHECK(info.dec_depth == 4);
  CHECK(info.dec_heads == 4);
  CHECK(info.state_heads == 2);
  CHECK(info.state_size == 16);
  CHECK(info.mem_size == 8);
  CHECK(info.weight_bytes > 0);

  mut3r_stream_options opt;
  mut3r_stream_options_init(&opt);
  opt.width = 80;
  opt.height = 48;
  opt.threads = 1;
  opt.gate = 0;  // plain CUT3R: compared with out/
  size_t plan = 0;
  REQUIRE(mut3r_stream_plan_arena_bytes(m, &opt, &plan) == MUT3R_OK);
  CHECK(plan > 0);

  // Bad sizes are rejected.
  mut3r_stream_options bad = opt;
  bad.width = 17;
  bad.height = 3;
  mut3r_stream* s = reinterpret_cast<mut3r_stream*>(0x1);
  CHECK(mut3r_stream_create(m, &bad, &s) == MUT3R_INVALID_ARGUMENT);
  CHECK(s == nullptr);
  bad.width = -16;
  bad.height = 48;
  CHECK(mut3r_stream_create(m, &bad, &s) == MUT3R_INVALID_ARGUMENT);

  // A caller arena that is too small.
  std::vector<unsigned char> small_arena(64 + 64);
  mut3r_stream_options small = opt;
  small.arena = small_arena.data() + (64 - reinterpret_cast<uintptr_t>(small_arena.data()) % 64) % 64;
  small.arena_size = 64;
  CHECK(mut3r_stream_create(m, &small, &s) == MUT3R_OUT_OF_MEMORY);
  CHECK(s == nullptr);

  // A caller arena of the planned size.
  std::vector<unsigned char> arena(plan + 64);
  mut3r_stream_options own = opt;
  own.arena = arena.data() + (64 - reinterpret_cast<uintptr_t>(arena.data()) % 64) % 64;
  own.arena_size = plan;
  rc = mut3r_stream_create(m, &own, &s);
  REQUIRE_MESSAGE(rc == MUT3R_OK, mut3r_last_error());
  REQUIRE(s != nullptr);
  size_t used = 0;
  CHECK(mut3r_stream_arena_bytes(s, &used) == MUT3R_OK);
  CHECK(used <= plan);
  CHECK(mut3r_stream_step(s, nullptr, nullptr) == MUT3R_INVALID_ARGUMENT);

  const std::string g = std::string(MUT3R_TEST_DATA) + "/golden/tiny-dpt";
  for (int pass = 0; pass < 2; pass++) {  // the second pass after a reset must repeat the first
    for (int t = 0; t < 2; t++) {
      char idx[8];
      snprintf(idx, sizeof idx, "%03d", t);
      mut3r::NpyArray in, ref_pts, ref_pose;
      std::string err;
      REQUIRE(mut3r::npy_read(g + "/inputs/img_" + idx + ".npy", &in, &err) == Status::ok);
      REQUIRE(mut3r::npy_read(g + "/out/" + idx + "_pts3d_in_self_view.npy", &ref_pts, &err) ==
              Status::ok);
      REQUIRE(mut3r::npy_read(g + "/out/" + idx + "_camera_pose.npy", &ref_pose, &err) ==
              Status::ok);
      mut3r_frame fr;
      rc = mut3r_stream_step(s, in.data.data(), &fr);
      REQUIRE_MESSAGE(rc == MUT3R_OK, mut3r_last_error());
      CHECK(fr.width == 80);
      CHECK(fr.height == 48);
      CHECK(fr.grid_w == 5);
      CHECK(fr.grid_h == 3);
      CHECK(fr.frame_index == t);
      REQUIRE(fr.pts3d_in_self_view != nullptr);
      REQUIRE(fr.conf_self != nullptr);
      REQUIRE(fr.pts3d_in_other_view != nullptr);
      REQUIRE(fr.conf != nullptr);
      REQUIRE(fr.rgb != nullptr);
      const size_t n = ref_pts.data.size();
      CHECK(max_diff(fr.pts3d_in_self_view, ref_pts.data.data(), n) <=
            2e-4f * max_abs(ref_pts.data.data(), n));
      CHECK(max_diff(fr.camera_pose, ref_pose.data.data(), 7) <= 1e-4f);
      int done = -1;
      CHECK(mut3r_stream_frames_done(s, &done) == MUT3R_OK);
      CHECK(done == t + 1);
    }
    CHECK(mut3r_stream_reset(s) == MUT3R_OK);
    int done = -1;
    CHECK(mut3r_stream_frames_done(s, &done) == MUT3R_OK);
    CHECK(done == 0);
  }
  mut3r_stream_free(s);

  // And with an arena the stream allocates itself, MUT3R-gated (two-pass): mut3r/default.
  mut3r_stream_options gopt;
  mut3r_stream_options_init(&gopt);
  gopt.width = 80;
  gopt.height = 48;
  gopt.threads = 1;
  mut3r_stream_options badg = gopt;
  badg.gate_mode = 7;
  s = reinterpret_cast<mut3r_stream*>(0x1);
  CHECK(mut3r_stream_create(m, &badg, &s) == MUT3R_INVALID_ARGUMENT);
  CHECK(s == nullptr);
  badg = gopt;
  badg.gate_layer_begin = 0;
  badg.gate_layer_end = 99;
  CHECK(mut3r_stream_create(m, &badg, &s) == MUT3R_INVALID_ARGUMENT);
  for (int bad : {-1, 3}) {  // no such attention precision
    badg = gopt;
    badg.attention = bad;
    CHECK(mut3r_stream_create(m, &badg, &s) == MUT3R_INVALID_ARGUMENT);
    CHECK(std::string(mut3r_last_error()).find("attention") != std::string::npos);
  }
  s = nullptr;
  rc = mut3r_stream_create(m, &gopt, &s);
  REQUIRE_MESSAGE(rc == MUT3R_OK, mut3r_last_error());
  CHECK(mut3r_stream_arena_bytes(s, &used) == MUT3R_OK);
  CHECK(used > 0);
  for (int t = 0; t < 2; t++) {
    char idx[8];
    snprintf(idx, sizeof idx, "%03d", t);
    const std::string v = g + "/mut3r/default/";
    mut3r::NpyArray in, ref_pts, ref_g;
    std::string err;
    REQUIRE(mut3r::npy_read(g + "/inputs/img_" + idx + ".npy", &in, &err) == Status::ok);
    REQUIRE(mut3r::npy_read(v + idx + "_pts3d_in_self_view.npy", &ref_pts, &err) == Status::ok);
    REQUIRE(mut3r::npy_read(v + idx + "_g.npy", &ref_g, &err) == Status::ok);
    mut3r_frame fr;
    rc = mut3r_stream_step(s, in.data.data(), &fr);
    REQUIRE_MESSAGE(rc == MUT3R_OK, mut3r_last_error());
    CHECK(fr.gated == 1);
    REQUIRE(fr.motion != nullptr);
    REQUIRE(ref_g.data.size() == size_t(fr.grid_w * fr.grid_h));
    CHECK(max_diff(fr.motion, ref_g.data.data(), ref_g.data.size()) <= 1e-4f);
    const size_t n = ref_pts.data.size();
    CHECK(max_diff(fr.pts3d_in_self_view, ref_pts.data.data(), n) <=
          2e-4f * max_abs(ref_pts.data.data(), n));
  }
  mut3r_stream_free(s);

  // An output selection: the self-view maps only; the rest come back NULL.
  CHECK(gopt.outputs == MUT3R_OUTPUT_ALL);
  mut3r_stream_options sel = gopt;
  sel.outputs = MUT3R_OUTPUT_ALL + 1;
  s = reinterpret_cast<mut3r_stream*>(0x1);
  CHECK(mut3r_stream_create(m, &sel, &s) == MUT3R_INVALID_ARGUMENT);
  CHECK(std::string(mut3r_last_error()).find("outputs") != std::string::npos);
  CHECK(s == nullptr);
  sel.outputs = MUT3R_OUTPUT_SELF;
  size_t sel_plan = 0, all_plan = 0;
  REQUIRE(mut3r_stream_plan_arena_bytes(m, &sel, &sel_plan) == MUT3R_OK);
  REQUIRE(mut3r_stream_plan_arena_bytes(m, &gopt, &all_plan) == MUT3R_OK);
  CHECK(sel_plan < all_plan);
  rc = mut3r_stream_create(m, &sel, &s);
  REQUIRE_MESSAGE(rc == MUT3R_OK, mut3r_last_error());
  {
    mut3r::NpyArray in, ref_pts;
    std::string err;
    REQUIRE(mut3r::npy_read(g + "/inputs/img_000.npy", &in, &err) == Status::ok);
    REQUIRE(mut3r::npy_read(g + "/mut3r/default/000_pts3d_in_self_view.npy", &ref_pts, &err) == Status::ok);
    mut3r_frame fr;
    rc = mut3r_stream_step(s, in.data.data(), &fr);
    REQUIRE_MESSAGE(rc == MUT3R_OK, mut3r_last_error());
    REQUIRE(fr.pts3d_in_self_view != nullptr);
    CHECK(fr.conf_self != nullptr);
    CHECK(fr.pts3d_in_other_view == nullptr);
    CHECK(fr.conf == nullptr);
    CHECK(fr.rgb == nullptr);
    CHECK(fr.motion == nullptr);
    CHECK(fr.gated == 1);
    const size_t n = ref_pts.data.size();
    CHECK(max_diff(fr.pts3d_in_self_view, ref_pts.data.data(), n) <=
          2e-4f * max_abs(ref_pts.data.data(), n));
  }
  mut3r_stream_free(s);
  mut3r_model_free(m);

  // load_memory on the same bytes.
  auto blob = read_bytes(path);
  REQUIRE(!blob.empty());
  // The engine may need the blob aligned like a mapped file.
  std::vector<uint64_t> aligned((blob.size() + 7) / 8);
  memcpy(aligned.data(), blob.data(), blob.size());
  m = nullptr;
  rc = mut3r_model_load_memory(aligned.data(), blob.size(), &m);
  REQUIRE_MESSAGE(rc == MUT3R_OK, mut3r_last_error());
  REQUIRE(mut3r_model_info(m, &info) == MUT3R_OK);
  CHECK(info.head_type == MUT3R_HEAD_DPT);
  mut3r_model_free(m);
  // Half of it is a format error, not a crash.
  m = reinterpret_cast<mut3r_model*>(0x1);
  rc = mut3r_model_load_memory(aligned.data(), blob.size() / 2, &m);
  CHECK(rc == MUT3R_FORMAT_ERROR);
  CHECK(m == nullptr);
  // At an address that is not a multiple of 4 the tensors would be read misaligned: refused
  // with a message (1, 2, 3 bytes past an aligned start), while 4 past one is fine.
  std::vector<uint64_t> shifted((blob.size() + 16) / 8);
  for (size_t shift : {1, 2, 3, 4}) {
    CAPTURE(shift);
    unsigned char* p = reinterpret_cast<unsigned char*>(shifted.data()) + shift;
    memcpy(p, blob.data(), blob.size());
    m = reinterpret_cast<mut3r_model*>(0x1);
    rc = mut3r_model_load_memory(p, blob.size(), &m);
    if (shift % 4 != 0) {
      CHECK(rc == MUT3R_INVALID_ARGUMENT);
      CHECK(m == nullptr);
      CHECK(std::string(mut3r_last_error()).find("multiple of 4") != std::string::npos);
    } else {  // and it runs there: tensors 4 but not 32 bytes aligned
      REQUIRE_MESSAGE(rc == MUT3R_OK, mut3r_last_error());
      mut3r_stream* st = nullptr;
      REQUIRE_MESSAGE(mut3r_stream_create(m, &gopt, &st) == MUT3R_OK, mut3r_last_error());
      mut3r::NpyArray in, ref_pts;
      std::string err;
      REQUIRE(mut3r::npy_read(g + "/inputs/img_000.npy", &in, &err) == Status::ok);
      REQUIRE(mut3r::npy_read(g + "/mut3r/default/000_pts3d_in_self_view.npy", &ref_pts, &err) == Status::ok);
      mut3r_frame fr;
      REQUIRE_MESSAGE(mut3r_stream_step(st, in.data.data(), &fr) == MUT3R_OK, mut3r_last_error());
      const size_t n = ref_pts.data.size();
      CHECK(max_diff(fr.pts3d_in_self_view, ref_pts.data.data(), n) <= 2e-4f * max_abs(ref_pts.data.data(), n));
      mut3r_stream_free(st);
      mut3r_model_free(m);
    }
  }
}

// The header must be plain C. If a C compiler is on PATH, compile a file using it.
TEST_CASE("C API header compiles as C") {
  if (std::system("command -v cc >/dev/null 2>&1") != 0) {
    MESSAGE("skipped: no C compiler 'cc' on PATH");
    return;
  }
  const std::string dir = out_dir();
  const std::string src = dir + "/c_header_check.c";
  {
    std::ofstream f(src);
    f << "#include \"mut3r/mut3r_c.h\"\n"
         "int check(void);\n"
         "int check(void) {\n"
         "  mut3r_model* m = 0; mut3r_stream* s = 0; mut3r_frame fr; mut3r_model_config mc;\n"
         "  mut3r_stream_options o; size_t b = 0; int n = 0;\n"
         "  mut3r_stream_options_init(&o);\n"
         "  if (mut3r_model_load(\"x\", &m) != MUT3R_OK) return 1;\n"
         "  (void)mut3r_model_info(m, &mc); (void)mut3r_stream_plan_arena_bytes(m, &o, &b);\n"
         "  (void)mut3r_stream_create(m, &o, &s); (void)mut3r_stream_step(s, 0, &fr);\n"
         "  (void)mut3r_stream_reset(s); (void)mut3r_stream_arena_bytes(s, &b);\n"
         "  (void)mut3r_stream_frames_done(s, &n); mut3r_stream_free(s); mut3r_model_free(m);\n"
         "  return mut3r_status_string(0)[0] + mut3r_last_error()[0] + mc.patch_size;\n"
         "}\n";
  }
  const std::string inc = std::string(MUT3R_TEST_DATA) + "/../../lib";
  for (const char* std_flag : {"-std=c89", "-std=c99", "-std=c11"}) {
    const std::string cmd = std::string("cc ") + std_flag + " -pedantic -Wall -Wextra -Werror -fsyntax-only -I'" +
                            inc + "' '" + src + "' 2>'" + dir + "/c_header_check.log'";
    int rc = std::system(cmd.c_str());
    CHECK_MESSAGE(rc == 0, "C compile failed (" << std_flag << "), see " << dir << "/c_header_check.log");
  }
}

namespace {
// The process's resident set (VmRSS), in bytes.
size_t resident_bytes() {
  std::FILE* f = std::fopen("/proc/self/status", "r");
  REQUIRE_MESSAGE(f, "/proc/self/status");
  char line[256];
  size_t kb = 0;
  while (std::fgets(line, sizeof line, f))
    if (std::sscanf(line, "VmRSS: %zu kB", &kb) == 1) break;
  std::fclose(f);
  REQUIRE(kb > 0);
  return kb * 1024;
}
}  // namespace

// Needs the converted golden model (the convert_golden_models fixture), as the next one.
TEST_CASE("C API: a mapped model's pages are in memory once it is loaded, not faulted in by the first frame") {
  // Every weight is read every frame: the mapping is populated at load (reading the file if it
  // is not cached), so that the first frame runs as the others do.
  const std::string path = golden_gguf("tiny-dpt");
  REQUIRE_MESSAGE(exists(path), path << " not found: run the convert_golden_models test first");
  const size_t file_bytes = size_t(std::filesystem::file_size(path));
  const size_t before = resident_bytes();
  mut3r_model* model = nullptr;
  REQUIRE_MESSAGE(mut3r_model_load(path.c_str(), &model) == MUT3R_OK, mut3r_last_error());
  const size_t after = resident_bytes();
  mut3r_model_free(model);
  CAPTURE(file_bytes);
  CAPTURE(before);
  CAPTURE(after);
  CHECK(after >= before + file_bytes * 9 / 10);
}

TEST_CASE("C API: weights read into memory give the mapped file's outputs, bit for bit") {
  const std::string path = golden_gguf("tiny-dpt-q8_0");
  REQUIRE_MESSAGE(exists(path), path << " not found: run the convert_golden_models test first");
  mut3r_model* m = reinterpret_cast<mut3r_model*>(0x1);
  CHECK(mut3r_model_load_with(path.c_str(), 7, &m) == MUT3R_INVALID_ARGUMENT);
  CHECK(m == nullptr);
  CHECK(std::string(mut3r_last_error()).find("MUT3R_WEIGHTS_READ") != std::string::npos);
  CHECK(mut3r_model_load_with(nullptr, MUT3R_WEIGHTS_READ, &m) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_model_load_with((path + ".missing").c_str(), MUT3R_WEIGHTS_READ, &m) == MUT3R_IO_ERROR);
  CHECK(m == nullptr);

  std::vector<float> img(size_t(3) * 48 * 80);
  for (size_t i = 0; i < img.size(); i++) img[i] = float(int(i % 97) - 48) / 48.0f;
  std::vector<std::vector<float>> outs[2];
  for (int storage : {MUT3R_WEIGHTS_MAP, MUT3R_WEIGHTS_READ}) {
    mut3r_model* model = nullptr;
    REQUIRE_MESSAGE(mut3r_model_load_with(path.c_str(), storage, &model) == MUT3R_OK, mut3r_last_error());
    mut3r_model_config info;
    REQUIRE(mut3r_model_info(model, &info) == MUT3R_OK);
    CHECK(info.weight_bytes > 0);
    mut3r_stream_options opt;
    mut3r_stream_options_init(&opt);
    opt.width = 80;
    opt.height = 48;
    mut3r_stream* s = nullptr;
    REQUIRE_MESSAGE(mut3r_stream_create(model, &opt, &s) == MUT3R_OK, mut3r_last_error());
    for (int t = 0; t < 2; t++) {
      mut3r_frame out;
      REQUIRE_MESSAGE(mut3r_stream_step(s, img.data(), &out) == MUT3R_OK, mut3r_last_error());
      outs[storage].emplace_back(out.pts3d_in_self_view, out.pts3d_in_self_view + size_t(3) * 48 * 80);
      outs[storage].emplace_back(out.camera_pose, out.camera_pose + 7);
    }
    mut3r_stream_free(s);
    mut3r_model_free(model);
  }
  REQUIRE(outs[0].size() == outs[1].size());
  for (size_t i = 0; i < outs[0].size(); i++)
    CHECK(std::memcmp(outs[0][i].data(), outs[1][i].data(), outs[0][i].size() * sizeof(float)) == 0);
}
