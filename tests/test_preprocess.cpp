// Image decoding and CUT3R preprocessing: bit-exact against the golden Pillow results, the
// size rules of load_images, the normalisation, EXIF orientation and bad-input handling.
#include <doctest/doctest.h>

#include <atomic>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <new>
#include <random>
#include <string>
#include <vector>

#include "mut3r/image.h"
#include "mut3r/io.h"

#include "test_json.h"
#include "test_stb.h"
#include "test_util.h"

// ------------------------------------------------------------------------------------------
// Heap allocation counter (this test binary only): Preprocessor::run must not allocate.
static std::atomic<long> g_allocs{0};
void* operator new(std::size_t n) {
  g_allocs.fetch_add(1, std::memory_order_relaxed);
  if (void* p = std::malloc(n ? n : 1)) return p;
  throw std::bad_alloc();
}
void* operator new[](std::size_t n) {
  g_allocs.fetch_add(1, std::memory_order_relaxed);
  if (void* p = std::malloc(n ? n : 1)) return p;
  throw std::bad_alloc();
}
void operator delete(void* p) noexcept { std::free(p); }
void operator delete[](void* p) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }
void operator delete[](void* p, std::size_t) noexcept { std::free(p); }

using namespace mut3r;

namespace {

const std::string kData = MUT3R_TEST_DATA;
const std::string kOut = MUT3R_TEST_OUT;

using test::read_bytes;

void write_bytes(const std::string& path, const std::vector<uint8_t>& d) {
  FILE* f = std::fopen(path.c_str(), "wb");
  REQUIRE(f);
  if (!d.empty()) REQUIRE(std::fwrite(d.data(), 1, d.size(), f) == d.size());
  std::fclose(f);
}

void bytes_sink(void* ctx, void* data, int size) {
  auto* v = static_cast<std::vector<uint8_t>*>(ctx);
  auto* p = static_cast<uint8_t*>(data);
  v->insert(v->end(), p, p + size);
}

// --- a tiny PNG writer (stored deflate) for crafted test files ---
uint32_t crc32(const uint8_t* p, size_t n, uint32_t c = 0) {
  c = ~c;
  for (size_t i = 0; i < n; i++) {
    c ^= p[i];
    for (int k = 0; k < 8; k++) c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));
  }
  return ~c;
}
void put32(std::vector<uint8_t>* v, uint32_t x) {
  for (int s = 24; s >= 0; s -= 8) v->push_back(uint8_t(x >> s));
}
void png_chunk(std::vector<uint8_t>* png, const char* type, const std::vector<uint8_t>& data) {
  put32(png, uint32_t(data.size()));
  std::vector<uint8_t> td(type, type + 4);
  td.insert(td.end(), data.begin(), data.end());
  png->insert(png->end(), td.begin(), td.end());
  put32(png, crc32(td.data(), td.size()));
}
// raw: the filtered scanlines (filter byte 0 + samples per row).
std::vector<uint8_t> make_png(uint32_t w, uint32_t h, int depth, int color,
                              const std::vector<uint8_t>& raw,
                              const std::vector<uint8_t>* exif = nullptr) {
  std::vector<uint8_t> png = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
  std::vector<uint8_t> ihdr;
  put32(&ihdr, w);
  put32(&ihdr, h);
  ihdr.push_back(uint8_t(depth));
  ihdr.push_back(uint8_t(color));
  ihdr.push_back(0);
  ihdr.push_back(0);
  ihdr.push_back(0);
  png_chunk(&png, "IHDR", ihdr);
  if (exif) png_chunk(&png, "eXIf", *exif);
  std::vector<uint8_t> z = {0x78, 0x01};
  size_t pos = 0;
  do {
    size_t n = std::min<size_t>(65535, raw.size() - pos);
    z.push_back(pos + n == raw.size() ? 1 : 0);
    z.push_back(uint8_t(n));
    z.push_back(uint8_t(n >> 8));
    z.push_back(uint8_t(~n));
    z.push_back(uint8_t(~n >> 8));
    z.insert(z.end(), raw.begin() + long(pos), raw.begin() + long(pos + n));
    pos += n;
  } while (pos < raw.size());
  uint32_t a = 1, b = 0;
  for (uint8_t c : raw) {
    a = (a + c) % 65521;
    b = (b + a) % 65521;
  }
  put32(&z, b << 16 | a);
  png_chunk(&png, "IDAT", z);
  png_chunk(&png, "IEND", {});
  return png;
}

// A TIFF block with IFD0 holding a few tags, the orientation among them.
std::vector<uint8_t> make_tiff(int orientation, bool little_endian, uint16_t type = 3) {
  std::vector<uint8_t> t;
  auto p16 = [&](uint32_t v) {
    if (little_endian) { t.push_back(uint8_t(v)); t.push_back(uint8_t(v >> 8)); }
    else { t.push_back(uint8_t(v >> 8)); t.push_back(uint8_t(v)); }
  };
  auto p32 = [&](uint32_t v) {
    if (little_endian) for (int s = 0; s < 32; s += 8) t.push_back(uint8_t(v >> s));
    else for (int s = 24; s >= 0; s -= 8) t.push_back(uint8_t(v >> s));
  };
  if (little_endian) { t.push_back('I'); t.push_back('I'); }
  else { t.push_back('M'); t.push_back('M'); }
  p16(42);
  p32(8);
  p16(3);  // entries
  p16(0x010F); p16(2); p32(4); p32(0x41424300);  // Make "ABC\0" (inline)
  p16(0x0112); p16(type);
  p32(1);
  if (type == 3) { p16(uint32_t(orientation)); p16(0); }
  else p32(uint32_t(orientation));
  p16(0x011A); p16(5); p32(1); p32(0);  // XResolution (offset, unused)
  p32(0);  // next IFD
  return t;
}

// Inserts an APP1 Exif segment right after the SOI marker.
std::vector<uint8_t> splice_exif(const std::vector<uint8_t>& jpg, const std::vector<uint8_t>& tiff) {
  const size_t len = 2 + 6 + tiff.size();
  const uint8_t head[10] = {0xFF, 0xE1, uint8_t(len >> 8), uint8_t(len), 'E', 'x', 'i', 'f', 0, 0};
  std::vector<uint8_t> out;
  out.reserve(jpg.size() + 2 + len);
  for (size_t i = 0; i < 2; i++) out.push_back(jpg[i]);
  for (uint8_t b : head) out.push_back(b);
  for (uint8_t b : tiff) out.push_back(b);
  for (size_t i = 2; i < jpg.size(); i++) out.push_back(jpg[i]);
  return out;
}

// 64x48 image, quadrants: TL red, TR green, BL blue, BR white.
ImageU8 quadrants(int w = 64, int h = 48) {
  ImageU8 im;
  im.width = w;
  im.height = h;
  im.rgb.resize(size_t(w) * size_t(h) * 3);
  for (int y = 0; y < h; y++)
    for (int x = 0; x < w; x++) {
      uint8_t* p = &im.rgb[(size_t(y) * size_t(w) + size_t(x)) * 3];
      bool right = x >= w / 2, bottom = y >= h / 2;
      uint8_t r = 0, g = 0, b = 0;
      if (!right && !bottom) r = 255;
      else if (right && !bottom) g = 255;
      else if (!right && bottom) b = 255;
      else r = g = b = 255;
      p[0] = r; p[1] = g; p[2] = b;
    }
  return im;
}

enum Col { R, G, B, W, Other };
Col coarse(const ImageU8& im, int x, int y) {
  const uint8_t* p = &im.rgb[(size_t(y) * size_t(im.width) + size_t(x)) * 3];
  auto hi = [](uint8_t v) { return v > 200; };
  auto lo = [](uint8_t v) { return v < 60; };
  if (hi(p[0]) && lo(p[1]) && lo(p[2])) return R;
  if (lo(p[0]) && hi(p[1]) && lo(p[2])) return G;
  if (lo(p[0]) && lo(p[1]) && hi(p[2])) return B;
  if (hi(p[0]) && hi(p[1]) && hi(p[2])) return W;
  return Other;
}

// PIL's transposition of a W x H image for an EXIF orientation, written independently of
// the library: the source pixel of output (ox, oy).
void reference_source(int o, int W, int H, int ox, int oy, int* sx, int* sy) {
  switch (o) {
    case 2: *sx = W - 1 - ox; *sy = oy; return;          // mirror left-right
    case 3: *sx = W - 1 - ox; *sy = H - 1 - oy; return;  // rotate 180
    case 4: *sx = ox; *sy = H - 1 - oy; return;          // mirror top-bottom
    case 5: *sx = oy; *sy = ox; return;                  // transpose
    case 6: *sx = oy; *sy = H - 1 - ox; return;          // rotate 90 clockwise
    case 7: *sx = W - 1 - oy; *sy = H - 1 - ox; return;  // transverse
    case 8: *sx = W - 1 - oy; *sy = ox; return;          // rotate 90 anticlockwise
    default: *sx = ox; *sy = oy; return;
  }
}

void check_same_image(const ImageU8& a, const ImageU8& b) {
  REQUIRE(a.width == b.width);
  REQUIRE(a.height == b.height);
  REQUIRE(a.rgb.size() == b.rgb.size());
  size_t diff = 0;
  for (size_t i = 0; i < a.rgb.size(); i++) diff += a.rgb[i] != b.rgb[i];
  CHECK_MESSAGE(diff == 0, diff << " of " << a.rgb.size() << " samples differ");
}

size_t count_float_mismatch(const float* a, const float* b, size_t n) {
  size_t bad = 0;
  for (size_t i = 0; i < n; i++)
    if (std::memcmp(&a[i], &b[i], sizeof(float)) != 0) bad++;
  return bad;
}

ImageU8 random_image(int w, int h, uint32_t seed) {
  std::mt19937 rng(seed);
  ImageU8 im;
  im.width = w;
  im.height = h;
  im.rgb.resize(size_t(w) * size_t(h) * 3);
  // Smooth gradients plus noise and hard edges: exercises negative lobes and clamping.
  for (int y = 0; y < h; y++)
    for (int x = 0; x < w; x++)
      for (int c = 0; c < 3; c++) {
        int v = (x * (c + 1) * 7 + y * 3) % 256;
        if (((x / 5) + (y / 7)) % 3 == 0) v = (rng() & 1) ? 255 : 0;
        else v = (v + int(rng() % 32)) & 255;
        im.rgb[(size_t(y) * size_t(w) + size_t(x)) * 3 + size_t(c)] = uint8_t(v);
      }
  return im;
}

}  // namespace

// ------------------------------------------------------------------------------------------

// extra/<case>/ of every golden model (tiny-dpt's five, and those of any golden model placed
// beside the shipped ones): source.png, Pillow's resize, the final tensor.
TEST_CASE("golden preprocessing cases: resize and tensor bit-exact to Pillow") {
  CHECK(test::subdirectories(kData + "/golden/tiny-dpt/extra") ==
        std::vector<std::string>{"down_203x131_s80", "portrait_131x203_s80", "round_160x133_s80",
                                 "s224_203x131", "up_61x37_s80"});
  std::vector<std::string> dirs;
  for (const std::string& m : test::golden_models())
    for (const std::string& c : test::subdirectories(kData + "/golden/" + m + "/extra"))
      dirs.push_back(kData + "/golden/" + m + "/extra/" + c + "/");
  CHECK(dirs.size() >= 5);
  for (const std::string& dir : dirs) {
    CAPTURE(dir);
    const test::Json info = test::load_json(dir + "info.json");
    auto ints = [&](const char* key) {
      std::vector<long> v;
      for (const test::Json& x : info[key].arr) v.push_back(long(x.i()));
      REQUIRE_MESSAGE(!v.empty(), key);
      return v;
    };
    const int size = int(info["size_arg"].i());
    const auto src_wh = ints("source_size_wh");
    const auto res_wh = ints("resized_size_wh");
    const auto out_wh = ints("output_size_wh");
    const auto box = ints("crop_box_ltrb");
    const long long_edge = long(info["long_edge_target"].i());
    const std::string filt = info["filter"].str;
    REQUIRE((filt == "LANCZOS" || filt == "BICUBIC"));

    ImageU8 src, resized_ref;
    std::string err;
    REQUIRE_MESSAGE(load_image(dir + "source.png", &src, &err) == Status::ok, err);
    REQUIRE_MESSAGE(load_image(dir + "resized.png", &resized_ref, &err) == Status::ok, err);
    CHECK(src.width == src_wh.at(0));
    CHECK(src.height == src_wh.at(1));

    int rw = 0, rh = 0;
    ResampleFilter f;
    resize_target(src.width, src.height, size, &rw, &rh, &f);
    CHECK(rw == res_wh.at(0));
    CHECK(rh == res_wh.at(1));
    CHECK(std::max(rw, rh) == long_edge);
    CHECK(f == (filt == "LANCZOS" ? ResampleFilter::lanczos : ResampleFilter::bicubic));

    int ow = 0, oh = 0;
    preprocess_size(src.width, src.height, size, &ow, &oh);
    CHECK(ow == out_wh.at(0));
    CHECK(oh == out_wh.at(1));

    ImageU8 resized;
    resize_pillow(src, rw, rh, f, &resized);
    check_same_image(resized, resized_ref);

    Preprocessor pre;
    REQUIRE(pre.plan(src.width, src.height, size, &err) == Status::ok);
    CHECK(pre.crop_left() == box.at(0));
    CHECK(pre.crop_top() == box.at(1));
    CHECK(pre.crop_left() + pre.out_width() == box.at(2));
    CHECK(pre.crop_top() + pre.out_height() == box.at(3));
    CHECK(pre.resized_width() == rw);
    CHECK(pre.resized_height() == rh);

    NpyArray ref;
    REQUIRE_MESSAGE(npy_read(dir + "img.npy", &ref, &err) == Status::ok, err);
    REQUIRE(ref.shape == std::vector<int64_t>{1, 3, oh, ow});
    std::vector<float> out(size_t(3) * size_t(ow) * size_t(oh), -7.f);
    REQUIRE_MESSAGE(preprocess_image(src, size, out.data(), ow, oh, &err) == Status::ok, err);
    CHECK(count_float_mismatch(out.data(), ref.data.data(), out.size()) == 0);

    std::vector<float> out2(out.size(), -7.f);
    REQUIRE(pre.run(src, out2.data(), &err) == Status::ok);
    CHECK(count_float_mismatch(out2.data(), ref.data.data(), out2.size()) == 0);
  }
}

TEST_CASE("golden frames of every model: preprocess_image at the frame size equals inputs/") {
  for (const std::string& model : test::golden_models()) {
    if (!test::main_golden_model(model) && !test::exists(kData + "/golden/" + model + "/frames"))
      continue;  // frames/ is optional beside the main models
    for (int i = 0;; i++) {
      char num[8];
      std::snprintf(num, sizeof num, "%03d", i);
      const std::string base = kData + "/golden/" + model;
      const std::string png = base + "/frames/frame_" + num + ".png";
      if (!test::exists(png)) {
        CHECK_MESSAGE(i >= 2, model << ": expected several frames");
        break;
      }
      CAPTURE(png);
      ImageU8 img;
      std::string err;
      REQUIRE_MESSAGE(load_image(png, &img, &err) == Status::ok, err);
      const int L = std::max(img.width, img.height);
      int ow = 0, oh = 0;
      preprocess_size(img.width, img.height, L, &ow, &oh);
      NpyArray ref;
      REQUIRE_MESSAGE(npy_read(base + "/inputs/img_" + num + ".npy", &ref, &err) == Status::ok,
                      err);
      REQUIRE(ref.shape == std::vector<int64_t>{1, 3, oh, ow});
      std::vector<float> out(ref.data.size());
      REQUIRE_MESSAGE(preprocess_image(img, L, out.data(), ow, oh, &err) == Status::ok, err);
      CHECK(count_float_mismatch(out.data(), ref.data.data(), out.size()) == 0);
    }
  }
}

TEST_CASE("preprocess_size and resize_target: the examples of load_images") {
  struct Row {
    int w, h, size;
    int rw, rh;  // resize target
    ResampleFilter f;
    int ow, oh;  // after the crop
  };
  const auto LZ = ResampleFilter::lanczos, BC = ResampleFilter::bicubic;
  const Row rows[] = {
      {640, 480, 224, 299, 224, LZ, 224, 224},   {640, 480, 512, 512, 384, LZ, 512, 384},
      {4032, 3024, 224, 299, 224, LZ, 224, 224}, {4032, 3024, 512, 512, 384, LZ, 512, 384},
      {1920, 1080, 224, 398, 224, LZ, 224, 224}, {1920, 1080, 512, 512, 288, LZ, 512, 288},
      {1280, 720, 224, 398, 224, LZ, 224, 224},  {1280, 720, 512, 512, 288, LZ, 512, 288},
      {1080, 1920, 224, 224, 398, LZ, 224, 224}, {1080, 1920, 512, 288, 512, LZ, 288, 512},
      {1000, 1000, 224, 224, 224, LZ, 224, 224}, {1000, 1000, 512, 512, 512, LZ, 512, 384},
      {300, 200, 224, 336, 224, BC, 224, 224},   {300, 200, 512, 512, 341, BC, 512, 336},
      {1241, 376, 224, 739, 224, LZ, 224, 224},  {1241, 376, 512, 512, 155, LZ, 512, 144},
      {512, 384, 224, 299, 224, LZ, 224, 224},   {512, 384, 512, 512, 384, BC, 512, 384},
      // golden/README section 5 and a few more
      {203, 131, 80, 80, 52, LZ, 80, 48},        {61, 37, 80, 80, 49, BC, 80, 48},
      {160, 133, 80, 80, 66, LZ, 80, 64},        {131, 203, 80, 52, 80, LZ, 48, 80},
      {203, 131, 224, 347, 224, BC, 224, 224},   {80, 48, 80, 80, 48, BC, 80, 48},
      {64, 48, 64, 64, 48, BC, 64, 48},
  };
  for (const Row& r : rows) {
    CAPTURE(r.w);
    CAPTURE(r.h);
    CAPTURE(r.size);
    int rw = 0, rh = 0, ow = 0, oh = 0;
    ResampleFilter f;
    resize_target(r.w, r.h, r.size, &rw, &rh, &f);
    CHECK(rw == r.rw);
    CHECK(rh == r.rh);
    CHECK(f == r.f);
    preprocess_size(r.w, r.h, r.size, &ow, &oh);
    CHECK(ow == r.ow);
    CHECK(oh == r.oh);
  }
  // The 640x480 crop at 224: x in [37, 261).
  Preprocessor p;
  REQUIRE(p.plan(640, 480, 224) == Status::ok);
  CHECK(p.crop_left() == 37);
  CHECK(p.crop_top() == 0);
  // 1000x1000 at 512: y in [64, 448).
  REQUIRE(p.plan(1000, 1000, 512) == Status::ok);
  CHECK(p.crop_left() == 0);
  CHECK(p.crop_top() == 64);
  CHECK(p.out_height() == 384);
  // Degenerate inputs give 0 x 0.
  int ow = -1, oh = -1;
  preprocess_size(0, 10, 512, &ow, &oh);
  CHECK((ow == 0 && oh == 0));
  preprocess_size(10, 10, 0, &ow, &oh);
  CHECK((ow == 0 && oh == 0));
}

TEST_CASE("normalisation: float32 (v/255 - 0.5)/0.5 for all 256 values") {
  // 256x192: unchanged by the resize at long side 256 and by the crop (multiples of 16).
  ImageU8 img;
  img.width = 256;
  img.height = 192;
  img.rgb.resize(256 * 192 * 3);
  for (int y = 0; y < 192; y++)
    for (int x = 0; x < 256; x++)
      for (int c = 0; c < 3; c++)
        img.rgb[(size_t(y) * 256 + size_t(x)) * 3 + size_t(c)] = uint8_t((x + 85 * c + y) & 255);
  int ow = 0, oh = 0;
  preprocess_size(256, 192, 256, &ow, &oh);
  REQUIRE(ow == 256);
  REQUIRE(oh == 192);
  std::vector<float> out(size_t(3) * 256 * 192);
  std::string err;
  REQUIRE(preprocess_image(img, 256, out.data(), ow, oh, &err) == Status::ok);
  size_t bad = 0;
  for (int c = 0; c < 3; c++)
    for (int y = 0; y < 192; y++)
      for (int x = 0; x < 256; x++) {
        int v = (x + 85 * c + y) & 255;
        volatile float t = float(v) / 255.0f;
        volatile float expect = (t - 0.5f) / 0.5f;
        float got = out[size_t(c) * 256 * 192 + size_t(y) * 256 + size_t(x)];
        bad += std::memcmp(&got, (const float*)&expect, sizeof(float)) != 0;
      }
  CHECK(bad == 0);
  int differs_from_mul = 0, differs_from_div = 0;
  for (int v = 0; v < 256; v++) {
    float got = out[size_t(v)];  // row 0, channel 0: value v at x = v
    volatile float two_over = 2.0f / 255.0f;
    volatile float prod = float(v) * two_over;
    volatile float mul = prod - 1.0f;
    volatile float div = float(v) / 127.5f;
    volatile float div1 = div - 1.0f;
    differs_from_mul += got != mul;
    differs_from_div += got != div1;
  }
  CHECK(differs_from_mul > 0);  // the guard: v * (2/255) - 1 is not the same computation
  CHECK(differs_from_mul == 111);
  CHECK(differs_from_div == 0);
  CHECK(out[0] == -1.0f);
  CHECK(out[255] == 1.0f);
}

TEST_CASE("Preprocessor: matches resize + crop + normalise, and run() does not allocate") {
  struct Case { int w, h, size; };
  const Case cases[] = {{640, 480, 224}, {300, 200, 512}, {1000, 1000, 512}, {203, 131, 80},
                        {61, 37, 80},    {70, 301, 80},   {512, 384, 224},  {512, 384, 512},
                        {100, 60, 100},  {90, 100, 100},  {1241, 376, 512}, {33, 17, 224},
                        {800, 17, 224},  {64, 64, 64},    {100, 100, 224},  {100, 75, 96}};
  uint32_t seed = 1;
  for (const Case& c : cases) {
    CAPTURE(c.w);
    CAPTURE(c.h);
    CAPTURE(c.size);
    ImageU8 img = random_image(c.w, c.h, seed++);
    Preprocessor pre;
    std::string err;
    REQUIRE_MESSAGE(pre.plan(c.w, c.h, c.size, &err) == Status::ok, err);
    int ow = 0, oh = 0;
    preprocess_size(c.w, c.h, c.size, &ow, &oh);
    REQUIRE(pre.out_width() == ow);
    REQUIRE(pre.out_height() == oh);
    REQUIRE(pre.out_floats() == size_t(3) * size_t(ow) * size_t(oh));
    CHECK(ow % 16 == 0);
    CHECK(oh % 16 == 0);
    // Reference: full resize, crop, normalise.
    ImageU8 full;
    resize_pillow(img, pre.resized_width(), pre.resized_height(), pre.filter(), &full);
    REQUIRE(full.width == pre.resized_width());
    std::vector<float> expect(pre.out_floats());
    const size_t plane = size_t(ow) * size_t(oh);
    for (int y = 0; y < oh; y++)
      for (int x = 0; x < ow; x++)
        for (int ch = 0; ch < 3; ch++) {
          uint8_t u = full.rgb[(size_t(y + pre.crop_top()) * size_t(full.width) +
                                size_t(x + pre.crop_left())) * 3 + size_t(ch)];
          volatile float t = float(u) / 255.0f;
          expect[size_t(ch) * plane + size_t(y) * size_t(ow) + size_t(x)] = (t - 0.5f) / 0.5f;
        }
    std::vector<float> out(pre.out_floats(), 9.f);
    for (int rep = 0; rep < 2; rep++) {
      long before = g_allocs.load();
      Status s = pre.run(img, out.data(), &err);
      long after = g_allocs.load();
      REQUIRE(s == Status::ok);
      CHECK(after == before);
      CHECK(count_float_mismatch(out.data(), expect.data(), out.size()) == 0);
    }
    long before = g_allocs.load();
    Status s = pre.run(img.rgb.data(), img.width, img.height, out.data(), &err);
    CHECK(g_allocs.load() == before);
    CHECK(s == Status::ok);
    // No scratch at all when PIL's resize is a plain copy.
    const bool resized = pre.resized_width() != c.w || pre.resized_height() != c.h;
    CHECK((pre.scratch_bytes() > 0) == resized);
    std::vector<float> one(pre.out_floats());
    REQUIRE(preprocess_image(img, c.size, one.data(), ow, oh, &err) == Status::ok);
    CHECK(count_float_mismatch(one.data(), expect.data(), one.size()) == 0);
  }
}

TEST_CASE("resize_pillow: separable passes, a pass skipped when its size is unchanged") {
  ImageU8 img = random_image(57, 41, 99);
  ImageU8 same;
  resize_pillow(img, 57, 41, ResampleFilter::lanczos, &same);
  check_same_image(same, img);  // PIL's copy
  // Only the width changes: the rows are filtered independently, height untouched.
  ImageU8 wide;
  resize_pillow(img, 90, 41, ResampleFilter::bicubic, &wide);
  REQUIRE(wide.width == 90);
  REQUIRE(wide.height == 41);
  ImageU8 row_img;  // one row through the same resize gives the same row
  row_img.width = 57;
  row_img.height = 1;
  row_img.rgb.assign(img.rgb.begin() + 57 * 3 * 5, img.rgb.begin() + 57 * 3 * 6);
  ImageU8 row_out;
  resize_pillow(row_img, 90, 1, ResampleFilter::bicubic, &row_out);
  CHECK(std::equal(row_out.rgb.begin(), row_out.rgb.end(), wide.rgb.begin() + 90 * 3 * 5));
  // A constant image stays constant (the weights are normalised), with both filters.
  ImageU8 flat;
  flat.width = 33;
  flat.height = 29;
  flat.rgb.assign(33 * 29 * 3, 200);
  for (auto f : {ResampleFilter::lanczos, ResampleFilter::bicubic})
    for (auto wh : {std::pair<int, int>{7, 5}, {80, 70}, {33, 100}, {5, 29}}) {
      ImageU8 o;
      resize_pillow(flat, wh.first, wh.second, f, &o);
      REQUIRE(o.rgb.size() == size_t(wh.first) * size_t(wh.second) * 3);
      bool all = true;
      for (uint8_t v : o.rgb) all = all && v == 200;
      CHECK(all);
    }
  ImageU8 bad;
  resize_pillow(img, 0, 10, ResampleFilter::bicubic, &bad);
  CHECK(bad.rgb.empty());
}

TEST_CASE("preprocess_image and Preprocessor reject bad arguments") {
  ImageU8 img = random_image(100, 60, 5);
  std::string err;
  std::vector<float> out(3 * 100 * 64);
  int ow = 0, oh = 0;
  preprocess_size(100, 60, 100, &ow, &oh);
  REQUIRE(ow == 96);
  REQUIRE(oh == 48);
  CHECK(preprocess_image(img, 100, out.data(), 96, 48, &err) == Status::ok);
  err.clear();
  CHECK(preprocess_image(img, 100, out.data(), 100, 60, &err) == Status::invalid_argument);
  CHECK(err.find("96x48") != std::string::npos);
  err.clear();
  CHECK(preprocess_image(img, 100, nullptr, 96, 48, &err) == Status::invalid_argument);
  CHECK(!err.empty());
  err.clear();
  CHECK(preprocess_image(img, 0, out.data(), 96, 48, &err) == Status::invalid_argument);
  CHECK(!err.empty());
  ImageU8 broken = img;
  broken.rgb.resize(10);
  err.clear();
  CHECK(preprocess_image(broken, 100, out.data(), 96, 48, &err) == Status::invalid_argument);
  CHECK(err.find("malformed image (100x60, 10 bytes)") != std::string::npos);
  // Too elongated: 5000x10 at 512 resizes to 512x1, and the crop is empty.
  Preprocessor p;
  err.clear();
  CHECK(p.plan(5000, 10, 512, &err) == Status::invalid_argument);
  CHECK(!err.empty());
  CHECK(!p.planned());
  err.clear();
  CHECK(p.run(img, out.data(), &err) == Status::invalid_argument);  // not planned
  REQUIRE(p.plan(100, 60, 100, &err) == Status::ok);
  ImageU8 other = random_image(60, 100, 6);
  err.clear();
  CHECK(p.run(other, out.data(), &err) == Status::invalid_argument);
  CHECK(err.find("60x100") != std::string::npos);
  err.clear();
  CHECK(p.run(broken, out.data(), &err) == Status::invalid_argument);
  CHECK(err.find("malformed image (100x60, 10 bytes)") != std::string::npos);
  CHECK(p.plan(0, 10, 512, &err) == Status::invalid_argument);
  CHECK(p.plan(20000, 10, 512, &err) == Status::invalid_argument);
}

TEST_CASE("EXIF orientation in JPEG: rotations and flips like exif_transpose") {
  const ImageU8 q = quadrants(64, 48);
  std::vector<uint8_t> jpg;
  REQUIRE(stbi_write_jpg_to_func(bytes_sink, &jpg, q.width, q.height, 3, q.rgb.data(), 95));
  REQUIRE(jpg.size() > 100);
  // Plain: no EXIF.
  ImageU8 img;
  std::string err;
  REQUIRE_MESSAGE(decode_image(jpg.data(), jpg.size(), &img, &err) == Status::ok, err);
  CHECK(img.width == 64);
  CHECK(img.height == 48);
  CHECK(coarse(img, 16, 12) == R);
  CHECK(coarse(img, 48, 12) == G);
  CHECK(coarse(img, 16, 36) == B);
  CHECK(coarse(img, 48, 36) == W);

  struct Expect { int o; int w, h; Col tl, tr, bl, br; };
  const Expect ex[] = {
      {1, 64, 48, R, G, B, W}, {2, 64, 48, G, R, W, B}, {3, 64, 48, W, B, G, R},
      {4, 64, 48, B, W, R, G}, {5, 48, 64, R, B, G, W}, {6, 48, 64, B, R, W, G},
      {7, 48, 64, W, G, B, R}, {8, 48, 64, G, W, R, B},
  };
  for (bool le : {true, false}) {
    for (const Expect& e : ex) {
      CAPTURE(le);
      CAPTURE(e.o);
      auto with = splice_exif(jpg, make_tiff(e.o, le));
      ImageU8 o;
      REQUIRE_MESSAGE(decode_image(with.data(), with.size(), &o, &err) == Status::ok, err);
      REQUIRE(o.width == e.w);
      REQUIRE(o.height == e.h);
      const int qx = e.w / 4, qy = e.h / 4;
      CHECK(coarse(o, qx, qy) == e.tl);
      CHECK(coarse(o, 3 * qx, qy) == e.tr);
      CHECK(coarse(o, qx, 3 * qy) == e.bl);
      CHECK(coarse(o, 3 * qx, 3 * qy) == e.br);
    }
  }
  // The same transposition as the reference mapping, pixel for pixel (on the decoded JPEG).
  for (int o = 1; o <= 8; o++) {
    CAPTURE(o);
    auto with = splice_exif(jpg, make_tiff(o, o % 2 == 0));
    ImageU8 t;
    REQUIRE(decode_image(with.data(), with.size(), &t, &err) == Status::ok);
    size_t bad = 0;
    for (int oy = 0; oy < t.height; oy++)
      for (int ox = 0; ox < t.width; ox++) {
        int sx, sy;
        reference_source(o, img.width, img.height, ox, oy, &sx, &sy);
        bad += std::memcmp(&t.rgb[(size_t(oy) * size_t(t.width) + size_t(ox)) * 3],
                           &img.rgb[(size_t(sy) * size_t(img.width) + size_t(sx)) * 3], 3) != 0;
      }
    CHECK(bad == 0);
  }
  // Orientation stored as LONG is read too; values outside 1..8, a count other than 1 and a
  // malformed TIFF block leave the image as it is, without an error.
  {
    auto with = splice_exif(jpg, make_tiff(6, true, 4));
    ImageU8 o;
    REQUIRE(decode_image(with.data(), with.size(), &o, &err) == Status::ok);
    CHECK(o.width == 48);
  }
  for (int bad_value : {0, 9, 300}) {
    auto with = splice_exif(jpg, make_tiff(bad_value, false));
    ImageU8 o;
    REQUIRE(decode_image(with.data(), with.size(), &o, &err) == Status::ok);
    CHECK(o.width == 64);
  }
  {
    auto tiff = make_tiff(6, true);
    tiff[4] = 0xF0;  // IFD0 offset far past the end
    auto with = splice_exif(jpg, tiff);
    ImageU8 o;
    REQUIRE(decode_image(with.data(), with.size(), &o, &err) == Status::ok);
    CHECK(o.width == 64);
    auto tiff2 = make_tiff(6, true);
    tiff2.resize(20);  // cut inside the entries
    auto with2 = splice_exif(jpg, tiff2);
    REQUIRE(decode_image(with2.data(), with2.size(), &o, &err) == Status::ok);
    CHECK(o.width == 64);
    auto tiff3 = make_tiff(6, true);
    tiff3[0] = 'X';  // bad byte order mark
    auto with3 = splice_exif(jpg, tiff3);
    REQUIRE(decode_image(with3.data(), with3.size(), &o, &err) == Status::ok);
    CHECK(o.width == 64);
  }
  // Two Exif segments: the first one counts (as in PIL).
  {
    auto twice = splice_exif(splice_exif(jpg, make_tiff(3, true)), make_tiff(6, true));
    ImageU8 o;
    REQUIRE(decode_image(twice.data(), twice.size(), &o, &err) == Status::ok);
    CHECK(o.width == 48);  // the 6 was spliced in last, so it comes first in the stream
  }
  // Through a file as well.
  auto with6 = splice_exif(jpg, make_tiff(6, false));
  const std::string path = kOut + "/exif6.jpg";
  write_bytes(path, with6);
  ImageU8 f;
  REQUIRE_MESSAGE(load_image(path, &f, &err) == Status::ok, err);
  CHECK(f.width == 48);
  CHECK(f.height == 64);
  CHECK(coarse(f, 12, 16) == B);
}

TEST_CASE("PNG decoding: eXIf orientation, alpha dropped, grey expanded, 16-bit like PIL") {
  const int w = 7, h = 5;
  ImageU8 ref = random_image(w, h, 42);
  std::vector<uint8_t> raw;
  for (int y = 0; y < h; y++) {
    raw.push_back(0);
    raw.insert(raw.end(), ref.rgb.begin() + y * w * 3, ref.rgb.begin() + (y + 1) * w * 3);
  }
  std::string err;
  {
    auto png = make_png(w, h, 8, 2, raw);
    ImageU8 o;
    REQUIRE_MESSAGE(decode_image(png.data(), png.size(), &o, &err) == Status::ok, err);
    check_same_image(o, ref);
  }
  for (int orient = 1; orient <= 8; orient++) {
    CAPTURE(orient);
    auto tiff = make_tiff(orient, orient % 3 == 0);
    auto png = make_png(w, h, 8, 2, raw, &tiff);
    ImageU8 o;
    REQUIRE_MESSAGE(decode_image(png.data(), png.size(), &o, &err) == Status::ok, err);
    const bool swap = orient >= 5;
    REQUIRE(o.width == (swap ? h : w));
    REQUIRE(o.height == (swap ? w : h));
    size_t bad = 0;
    for (int oy = 0; oy < o.height; oy++)
      for (int ox = 0; ox < o.width; ox++) {
        int sx, sy;
        reference_source(orient, w, h, ox, oy, &sx, &sy);
        bad += std::memcmp(&o.rgb[(size_t(oy) * size_t(o.width) + size_t(ox)) * 3],
                           &ref.rgb[(size_t(sy) * size_t(w) + size_t(sx)) * 3], 3) != 0;
      }
    CHECK(bad == 0);
  }
  // RGBA: alpha dropped, not composited.
  {
    std::vector<uint8_t> r4;
    for (int y = 0; y < h; y++) {
      r4.push_back(0);
      for (int x = 0; x < w; x++) {
        const uint8_t* p = &ref.rgb[size_t(y * w + x) * 3];
        r4.insert(r4.end(), p, p + 3);
        r4.push_back(uint8_t(x * 30));
      }
    }
    auto png = make_png(w, h, 8, 6, r4);
    ImageU8 o;
    REQUIRE(decode_image(png.data(), png.size(), &o, &err) == Status::ok);
    check_same_image(o, ref);
  }
  // 8-bit grey and grey+alpha: replicated.
  {
    std::vector<uint8_t> g1, g2;
    for (int y = 0; y < h; y++) {
      g1.push_back(0);
      g2.push_back(0);
      for (int x = 0; x < w; x++) {
        g1.push_back(uint8_t(y * 40 + x));
        g2.push_back(uint8_t(y * 40 + x));
        g2.push_back(17);
      }
    }
    for (int color : {0, 4}) {
      auto png = make_png(w, h, 8, color, color == 0 ? g1 : g2);
      ImageU8 o;
      REQUIRE(decode_image(png.data(), png.size(), &o, &err) == Status::ok);
      REQUIRE(o.width == w);
      bool ok = true;
      for (int y = 0; y < h; y++)
        for (int x = 0; x < w; x++)
          for (int c = 0; c < 3; c++)
            ok = ok && o.rgb[size_t(y * w + x) * 3 + size_t(c)] == uint8_t(y * 40 + x);
      CHECK(ok);
    }
  }
  // 16-bit RGB: the high byte of each sample (PIL's "RGB;16B").
  {
    std::vector<uint8_t> r16;
    for (int y = 0; y < h; y++) {
      r16.push_back(0);
      for (int x = 0; x < w * 3; x++) {
        r16.push_back(ref.rgb[size_t(y * w * 3 + x)]);
        r16.push_back(uint8_t(255 - x));
      }
    }
    auto png = make_png(w, h, 16, 2, r16);
    ImageU8 o;
    REQUIRE(decode_image(png.data(), png.size(), &o, &err) == Status::ok);
    check_same_image(o, ref);
  }
  // 16-bit grey: PIL's mode "I" converted to RGB clamps to 0..255.
  {
    const uint16_t vals[7] = {0, 1, 200, 255, 256, 4000, 65535};
    std::vector<uint8_t> g16;
    g16.push_back(0);
    for (uint16_t v : vals) {
      g16.push_back(uint8_t(v >> 8));
      g16.push_back(uint8_t(v));
    }
    auto png = make_png(7, 1, 16, 0, g16);
    ImageU8 o;
    REQUIRE_MESSAGE(decode_image(png.data(), png.size(), &o, &err) == Status::ok, err);
    REQUIRE(o.width == 7);
    const uint8_t expect[7] = {0, 1, 200, 255, 255, 255, 255};
    for (int i = 0; i < 7; i++) {
      CHECK(o.rgb[size_t(i) * 3] == expect[i]);
      CHECK(o.rgb[size_t(i) * 3 + 1] == expect[i]);
      CHECK(o.rgb[size_t(i) * 3 + 2] == expect[i]);
    }
  }
  // Palette, 2 bits per index.
  {
    std::vector<uint8_t> png = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
    std::vector<uint8_t> ihdr;
    put32(&ihdr, 4);
    put32(&ihdr, 1);
    ihdr.insert(ihdr.end(), {2, 3, 0, 0, 0});
    png_chunk(&png, "IHDR", ihdr);
    png_chunk(&png, "PLTE", {10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 110, 120});
    png_chunk(&png, "tRNS", {0, 128, 255, 255});
    std::vector<uint8_t> raw2 = {0, 0x1B};  // indices 0 1 2 3
    auto full = make_png(4, 1, 2, 3, raw2);
    // Take IDAT and IEND from the generic writer (after its IHDR chunk: 8 + 25 bytes).
    png.insert(png.end(), full.begin() + 33, full.end());
    ImageU8 o;
    REQUIRE_MESSAGE(decode_image(png.data(), png.size(), &o, &err) == Status::ok, err);
    REQUIRE(o.width == 4);
    const uint8_t expect[12] = {10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 110, 120};
    CHECK(std::memcmp(o.rgb.data(), expect, 12) == 0);
  }
}

TEST_CASE("bad input: an error with a message naming the file, never a crash") {
  std::string err;
  ImageU8 img;
  auto expect_fail = [&](const std::string& path, const std::string& what) {
    CAPTURE(what);
    err.clear();
    img.width = 5;
    Status s = load_image(path, &img, &err);
    CHECK(s != Status::ok);
    CHECK((s == Status::io_error || s == Status::format_error));
    CHECK(err.find(path) != std::string::npos);
    CHECK(img.width == 0);
    CHECK(img.rgb.empty());
  };
  expect_fail(kOut + "/does_not_exist.png", "missing file");
  CHECK(load_image(kOut + "/does_not_exist.png", &img, &err) == Status::io_error);
  expect_fail(kOut, "a directory");

  write_bytes(kOut + "/empty.png", {});
  expect_fail(kOut + "/empty.png", "empty file");

  const auto good = read_bytes(kData + "/golden/tiny-dpt/extra/down_203x131_s80/source.png");
  REQUIRE(good.size() > 1000);
  for (size_t cut : {size_t(8), size_t(20), size_t(40), good.size() / 3, good.size() / 2,
                     good.size() - 13}) {
    write_bytes(kOut + "/truncated.png", std::vector<uint8_t>(good.begin(), good.begin() + long(cut)));
    expect_fail(kOut + "/truncated.png", "truncated PNG");
  }
  {
    auto corrupt = good;  // damage the compressed data
    for (size_t i = good.size() / 2; i < good.size() / 2 + 64; i++) corrupt[i] ^= 0x5A;
    write_bytes(kOut + "/corrupt.png", corrupt);
    err.clear();
    Status s = load_image(kOut + "/corrupt.png", &img, &err);
    if (s != Status::ok) CHECK(err.find("corrupt.png") != std::string::npos);
  }

  std::mt19937 rng(7);
  for (int t = 0; t < 20; t++) {
    std::vector<uint8_t> junk(size_t(1 + rng() % 5000));
    for (auto& b : junk) b = uint8_t(rng());
    if (t == 1) { junk[0] = 0xFF; junk[1] = 0xD8; junk[2] = 0xFF; }           // JPEG magic
    if (t == 2) { const uint8_t s[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
                  std::memcpy(junk.data(), s, std::min<size_t>(8, junk.size())); }
    if (t == 3) { junk[0] = 'B'; junk[1] = 'M'; }
    write_bytes(kOut + "/random.bin", junk);
    expect_fail(kOut + "/random.bin", "random bytes");
  }

  // A valid-looking PNG header claiming 100000 x 100000 pixels.
  {
    auto png = make_png(100000, 100000, 8, 2, std::vector<uint8_t>(100, 0));
    write_bytes(kOut + "/huge.png", png);
    expect_fail(kOut + "/huge.png", "100000x100000 PNG");
    CHECK(err.find("100000x100000") != std::string::npos);
    auto png2 = make_png(16000, 16000, 8, 2, std::vector<uint8_t>(100, 0));  // 256 Mpixel
    write_bytes(kOut + "/huge2.png", png2);
    expect_fail(kOut + "/huge2.png", "16000x16000 PNG");
    CHECK(err.find("large") != std::string::npos);
    auto png3 = make_png(0, 0, 8, 2, std::vector<uint8_t>(1, 0));
    write_bytes(kOut + "/zero.png", png3);
    expect_fail(kOut + "/zero.png", "0x0 PNG");
    CHECK(err.find("no pixels") != std::string::npos);
  }

  // JPEG: truncated, and a header claiming a huge size.
  {
    const ImageU8 q = quadrants(64, 48);
    std::vector<uint8_t> jpg;
    REQUIRE(stbi_write_jpg_to_func(bytes_sink, &jpg, q.width, q.height, 3, q.rgb.data(), 90));
    for (size_t cut : {size_t(3), size_t(30), jpg.size() / 2, jpg.size() - 2}) {
      write_bytes(kOut + "/truncated.jpg", std::vector<uint8_t>(jpg.begin(), jpg.begin() + long(cut)));
      expect_fail(kOut + "/truncated.jpg", "truncated JPEG");
    }
    // Rewrite the frame size in SOF0 (FF C0 len(2) precision(1) height(2) width(2)).
    auto big = jpg;
    for (size_t i = 2; i + 9 < big.size(); i++)
      if (big[i] == 0xFF && big[i + 1] == 0xC0) {
        big[i + 5] = 0xFF; big[i + 6] = 0xF0;  // height 65520
        big[i + 7] = 0xFF; big[i + 8] = 0xF0;  // width 65520
        break;
      }
    write_bytes(kOut + "/huge.jpg", big);
    expect_fail(kOut + "/huge.jpg", "65520x65520 JPEG");
    CHECK(err.find("65520x65520") != std::string::npos);
    write_bytes(kOut + "/ok.jpg", jpg);
    CHECK(load_image(kOut + "/ok.jpg", &img, &err) == Status::ok);
  }

  // decode_image on memory.
  err.clear();
  CHECK(decode_image(nullptr, 0, &img, &err) == Status::format_error);
  CHECK(!err.empty());
  const uint8_t three[3] = {1, 2, 3};
  CHECK(decode_image(three, 3, &img, &err) == Status::format_error);
  CHECK(decode_image(three, 3, nullptr, &err) == Status::invalid_argument);
  CHECK(load_image(kOut + "/ok.jpg", nullptr, &err) == Status::invalid_argument);
}
