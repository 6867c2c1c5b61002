// Image input: decoding with stb_image (plus the EXIF orientation) and CUT3R's preprocessing
// (load_images: Pillow resize, centre crop, normalisation), bit-exact to Pillow's 8-bit
// resampler.
//
// Decoding, compared with PIL's Image.open(path) + exif_transpose + convert("RGB"):
//  - 8-bit PNG (and plain 24/32-bit BMP) decode to the same pixels. Alpha is dropped (not composited), grey is
//    replicated, palettes are expanded, 1/2/4-bit grey is scaled by 255/(2^bits - 1).
//  - 16-bit PNG: PIL opens 16-bit RGB(A) and grey+alpha with the ";16B" unpackers, which keep
//    the high byte of each sample; we do the same (stb's 16 -> 8 conversion is v >> 8).
//    16-bit grey without alpha is opened by PIL as mode "I" (32-bit integer) and
//    convert("RGB") *clamps* it to 0..255 (it does not scale): every sample >= 255 becomes 255.
//    We reproduce that clamp, odd as it is.
//  - JPEG: stb_image's IDCT, chroma upsampling and YCbCr conversion are not libjpeg-turbo's, so
//    decoded JPEG pixels can differ from PIL's by a few levels. Everything after the decode is
//    exact. stb does not read arithmetic-coded JPEGs. A JPEG whose data ends before an EOI
//    marker is rejected as truncated (PIL raises "image file is truncated" for a cut file;
//    it may accept a complete scan that merely lacks EOI, which we reject). Huffman
//    tables are checked before stb_image sees the file (stb 2.27 overflows on > 256 symbols).
//  - The EXIF orientation (tag 0x0112 of IFD0) is read from the first APP1 "Exif" segment of a
//    JPEG (before the first SOS, as PIL does) or from the last PNG eXIf chunk, and applied like
//    ImageOps.exif_transpose. A malformed EXIF block is ignored (orientation 1), never an error.
//    Not implemented: PIL's fallbacks to an XMP tiff:Orientation and to a PNG "Raw profile
//    type exif" text chunk.
#include "mut3r/image.h"

#include "kernels.h"

#include <algorithm>
#include <cerrno>
#include <climits>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <memory>

#if defined(__FAST_MATH__)
#error "lib/image.cpp must not be compiled with -ffast-math: the resampler is bit-exact to Pillow"
#endif

#define STB_IMAGE_IMPLEMENTATION
#define STBI_ONLY_JPEG
#define STBI_ONLY_PNG
#define STBI_ONLY_BMP
#define STBI_NO_STDIO
#define STBI_MAX_DIMENSIONS 16384
#if defined(__GNUC__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wall"
#pragma GCC diagnostic ignored "-Wextra"
#pragma GCC diagnostic ignored "-Wsign-compare"
#pragma GCC diagnostic ignored "-Wunused-function"
#pragma GCC diagnostic ignored "-Wmissing-field-initializers"
#pragma GCC diagnostic ignored "-Wimplicit-fallthrough"
#endif
#include <stb_image.h>
#if defined(__GNUC__)
#pragma GCC diagnostic pop
#endif

// The floating-point code below (sizes, filters, coefficients) must round every double
// operation separately, as Pillow's baseline x86-64 build does: no fused multiply-add
// contraction, whatever the target (aarch64 has FMA in its baseline).
#if defined(__clang__)
#pragma clang fp contract(off)
#endif

namespace mut3r {
namespace {

static_assert(STBI_MAX_DIMENSIONS == kMaxImageSide, "decoder limit mismatch");

constexpr int kPrecisionBits = 22;  // Pillow's PRECISION_BITS = 32 - 8 - 2
constexpr size_t kMaxFileBytes = size_t(1) << 30;

Status fail(std::string* err, Status s, const std::string& msg) {
  if (err) *err = msg;
  return s;
}

// An RGB8 image with a positive size and 3 bytes a pixel.
bool image_well_formed(const ImageU8& img) {
  return img.width > 0 && img.height > 0 &&
         img.rgb.size() == size_t(img.width) * size_t(img.height) * 3;
}
Status check_image(const ImageU8& img, std::string* err) {
  if (image_well_formed(img)) return Status::ok;
  return fail(err, Status::invalid_argument,
              "preprocess: malformed image (" + std::to_string(img.width) + "x" +
                  std::to_string(img.height) + ", " + std::to_string(img.rgb.size()) + " bytes)");
}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")
#endif

// ------------------------------------------------------------------------------------------
// Rounding and sizes.

// Python's round() for doubles: to nearest, ties to even. Independent of the FP environment.
double round_half_even(double x) {
  double f = std::floor(x);
  double d = x - f;  // exact for |x| < 2^52
  if (d > 0.5) return f + 1.0;
  if (d < 0.5) return f;
  return std::fmod(f, 2.0) == 0.0 ? f : f + 1.0;
}

// L for _resize_pillow_image: the long side the resize aims at (before the crop).
int64_t long_edge_target(int w1, int h1, int long_side) {
  if (long_side != 224) return long_side;
  double r = std::max(double(w1) / double(h1), double(h1) / double(w1));
  return int64_t(round_half_even(224.0 * r));
}

// round(x * L / S) as Python computes it: the integer product, then a true division.
int64_t scaled_side(int x, int64_t L, int S) {
  return int64_t(round_half_even(double(int64_t(x) * L) / double(S)));
}

bool target_sizes(int w1, int h1, int long_side, int64_t* w, int64_t* h, ResampleFilter* f) {
  if (w1 <= 0 || h1 <= 0 || long_side <= 0) return false;
  int64_t L = long_edge_target(w1, h1, long_side);
  int S = std::max(w1, h1);
  // x * L must be exact in a double (Python divides the exact integer product).
  if (L <= 0 || L > (int64_t(1) << 53) / S) return false;
  *f = int64_t(S) > L ? ResampleFilter::lanczos : ResampleFilter::bicubic;
  *w = scaled_side(w1, L, S);
  *h = scaled_side(h1, L, S);
  return true;
}

// The centre crop of load_images on a W x H resized image: box origin and size.
void crop_box(int64_t W, int64_t H, int long_side, int64_t* l, int64_t* t, int64_t* cw,
              int64_t* ch) {
  int64_t cx = W / 2, cy = H / 2;
  int64_t hw, hh;
  if (long_side == 224) {
    hw = hh = std::min(cx, cy);
  } else {
    hw = ((2 * cx) / 16) * 8;
    hh = ((2 * cy) / 16) * 8;
    if (W == H) hh = 3 * hw / 4;  // hw is a multiple of 8: exact
  }
  *l = cx - hw;
  *t = cy - hh;
  *cw = 2 * hw;
  *ch = 2 * hh;
}

// ------------------------------------------------------------------------------------------
// Pillow's resampling filters and coefficients (all in double).

constexpr double kPi = 3.14159265358979323846;

double sinc(double x) {
  if (x == 0.0) return 1.0;
  x = x * kPi;
  return std::sin(x) / x;
}

double lanczos3(double x) {
  if (-3.0 <= x && x < 3.0) return sinc(x) * sinc(x / 3);
  return 0.0;
}

double bicubic(double x) {  // Keys cubic, a = -0.5
  const double a = -0.5;
  if (x < 0.0) x = -x;
  if (x < 1.0) return ((a + 2.0) * x - (a + 3.0)) * x * x + 1;
  if (x < 2.0) return (((x - 5) * x + 8) * x - 4) * a;
  return 0.0;
}

// Taps of the pass n_in -> n_out, for the output indices [o0, o0 + n).
void compute_pass(int n_in, int n_out, int o0, int n, ResampleFilter filter,
                  Preprocessor::Pass* p) {
  const double support_base = filter == ResampleFilter::lanczos ? 3.0 : 2.0;
  double scale = double(n_in) / double(n_out);
  double filterscale = scale < 1.0 ? 1.0 : scale;
  double support = support_base * filterscale;
  int ksize = int(std::ceil(support)) * 2 + 1;
  p->active = true;
  p->ksize = ksize;
  p->first.assign(size_t(n), 0);
  p->count.assign(size_t(n), 0);
  p->coef.assign(size_t(n) * size_t(ksize), 0);
  std::vector<double> w(size_t(ksize), 0.0);
  const double ss = 1.0 / filterscale;
  int lo = INT_MAX, hi = INT_MIN;
  for (int i = 0; i < n; i++) {
    int xx = o0 + i;
    double center = (xx + 0.5) * scale;
    int xmin = int(center - support + 0.5);
    if (xmin < 0) xmin = 0;
    int xmax = int(center + support + 0.5);
    if (xmax > n_in) xmax = n_in;
    xmax -= xmin;
    if (xmax < 0) xmax = 0;
    if (xmax > ksize) xmax = ksize;  // cannot happen; keeps the table access in bounds
    double ww = 0.0;
    for (int x = 0; x < xmax; x++) {
      double v = filter == ResampleFilter::lanczos ? lanczos3((x + xmin - center + 0.5) * ss)
                                                   : bicubic((x + xmin - center + 0.5) * ss);
      w[size_t(x)] = v;
      ww += v;
    }
    int32_t* k = &p->coef[size_t(i) * size_t(ksize)];
    for (int x = 0; x < xmax; x++) {
      double v = w[size_t(x)];
      if (ww != 0.0) v /= ww;
      if (v < 0)
        k[x] = int32_t(-0.5 + v * (1 << kPrecisionBits));
      else
        k[x] = int32_t(0.5 + v * (1 << kPrecisionBits));
    }
    p->first[size_t(i)] = xmin;
    p->count[size_t(i)] = xmax;
    if (xmax > 0) {
      lo = std::min(lo, xmin);
      hi = std::max(hi, xmin + xmax);
    }
  }
  if (lo > hi) lo = hi = 0;
  p->src_lo = lo;
  p->src_hi = hi;
}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif

inline uint8_t clip8(int32_t acc) {
  int32_t v = acc >> kPrecisionBits;  // arithmetic shift
  return uint8_t(v < 0 ? 0 : (v > 255 ? 255 : v));
}

// Horizontal pass over source rows [row0, row0 + rows): dst row r = pass(src row row0 + r).
// Each source row is first split into R, G, B planes (planes: 3 * the row's pixel count of
// scratch) so that the tap loops are contiguous dot products the compiler can vectorise.
void horizontal_pass(const uint8_t* src, size_t src_stride, int row0, int rows,
                     const Preprocessor::Pass& p, uint8_t* planes, uint8_t* dst,
                     size_t dst_stride) {
  const int n = int(p.first.size());
  const size_t lo = size_t(p.src_lo), span = size_t(p.src_hi - p.src_lo);
  uint8_t* pr = planes;
  uint8_t* pg = planes + span;
  uint8_t* pb = planes + 2 * span;
  for (int r = 0; r < rows; r++) {
    const uint8_t* in = src + size_t(row0 + r) * src_stride + lo * 3;
    for (size_t x = 0; x < span; x++) {
      pr[x] = in[3 * x];
      pg[x] = in[3 * x + 1];
      pb[x] = in[3 * x + 2];
    }
    uint8_t* out = dst + size_t(r) * dst_stride;
    for (int i = 0; i < n; i++) {
      const int cnt = p.count[size_t(i)];
      int32_t s0 = 1 << (kPrecisionBits - 1), s1 = s0, s2 = s0;
      if (cnt == 0) {
        out[3 * i] = out[3 * i + 1] = out[3 * i + 2] = clip8(s0);
        continue;
      }
      const int32_t* __restrict k = &p.coef[size_t(i) * size_t(p.ksize)];
      const size_t off = size_t(p.first[size_t(i)]) - lo;
      const uint8_t* __restrict r0 = pr + off;
      const uint8_t* __restrict g0 = pg + off;
      const uint8_t* __restrict b0 = pb + off;
      for (int x = 0; x < cnt; x++) s0 += int32_t(r0[x]) * k[x];
      for (int x = 0; x < cnt; x++) s1 += int32_t(g0[x]) * k[x];
      for (int x = 0; x < cnt; x++) s2 += int32_t(b0[x]) * k[x];
      out[3 * i + 0] = clip8(s0);
      out[3 * i + 1] = clip8(s1);
      out[3 * i + 2] = clip8(s2);
    }
  }
}

// ------------------------------------------------------------------------------------------
// EXIF orientation.

struct Reader {
  const uint8_t* p;
  size_t n;
  bool le;
  bool u16(size_t off, uint32_t* v) const {
    if (off > n || n - off < 2) return false;
    *v = le ? uint32_t(p[off]) | uint32_t(p[off + 1]) << 8
            : uint32_t(p[off]) << 8 | uint32_t(p[off + 1]);
    return true;
  }
  bool u32(size_t off, uint32_t* v) const {
    if (off > n || n - off < 4) return false;
    *v = le ? uint32_t(p[off]) | uint32_t(p[off + 1]) << 8 | uint32_t(p[off + 2]) << 16 |
                  uint32_t(p[off + 3]) << 24
            : uint32_t(p[off]) << 24 | uint32_t(p[off + 1]) << 16 | uint32_t(p[off + 2]) << 8 |
                  uint32_t(p[off + 3]);
    return true;
  }
};

// Orientation (1..8) from a TIFF block (the content of an Exif segment after "Exif\0\0").
// Anything malformed or absent gives 1. A tag listed twice: the last one counts, as in PIL.
int tiff_orientation(const uint8_t* p, size_t n) {
  if (n < 8) return 1;
  Reader r{p, n, true};
  if (p[0] == 'I' && p[1] == 'I')
    r.le = true;
  else if (p[0] == 'M' && p[1] == 'M')
    r.le = false;
  else
    return 1;
  uint32_t magic = 0, ifd = 0, count = 0;
  if (!r.u16(2, &magic) || magic != 42 || !r.u32(4, &ifd) || !r.u16(ifd, &count)) return 1;
  int orientation = 1;
  for (uint32_t e = 0; e < count; e++) {
    size_t off = size_t(ifd) + 2 + size_t(e) * 12;
    uint32_t tag = 0, type = 0, cnt = 0, v = 0;
    if (!r.u16(off, &tag) || !r.u16(off + 2, &type) || !r.u32(off + 4, &cnt)) break;
    if (off + 12 > n) break;
    if (tag != 0x0112) continue;
    if (cnt != 1) {  // PIL gets a tuple, which maps to no transposition
      orientation = 1;
      continue;
    }
    bool okv = true;
    switch (type) {
      case 1: v = p[off + 8]; break;                                 // BYTE
      case 3: okv = r.u16(off + 8, &v); break;                       // SHORT
      case 4: okv = r.u32(off + 8, &v); break;                       // LONG
      case 8: okv = r.u16(off + 8, &v); v = uint32_t(int16_t(v)); break;  // SSHORT
      case 9: okv = r.u32(off + 8, &v); break;                       // SLONG
      default: okv = false;
    }
    orientation = (okv && v >= 1 && v <= 8) ? int(v) : 1;
  }
  return orientation;
}

// Where the data after the SOI marker starts (0: not a JPEG), with stb_image's rule: 0xFF,
// any number of 0xFF fill bytes, then 0xD8.
size_t jpeg_start(const uint8_t* p, size_t n) {
  if (n < 2 || p[0] != 0xFF) return 0;
  size_t i = 1;
  while (i < n && p[i] == 0xFF) i++;
  return (i < n && p[i] == 0xD8) ? i + 1 : 0;
}
bool is_png(const uint8_t* p, size_t n) {
  static const uint8_t sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
  return n >= 8 && std::memcmp(p, sig, 8) == 0;
}

bool is_standalone_marker(uint8_t m) { return m == 0x01 || m == 0xD8 || (m >= 0xD0 && m <= 0xD7); }

// Huffman tables of a DHT segment: each must hold at most 256 symbols. (stb_image 2.27 does
// not check this and writes past its tables on such a file; we reject it first.)
bool dht_ok(const uint8_t* seg, size_t n) {
  size_t pos = 0;
  while (pos < n) {
    if (n - pos < 17) return false;
    const uint8_t q = seg[pos];
    if ((q >> 4) > 1 || (q & 15) > 3) return false;
    size_t symbols = 0;
    for (int i = 1; i <= 16; i++) symbols += seg[pos + size_t(i)];
    if (symbols > 256 || symbols > n - pos - 17) return false;
    pos += 17 + symbols;
  }
  return true;
}

struct JpegScan {
  int orientation = 1;
  bool has_eoi = false;  // false: the data ends before the end-of-image marker
  bool bad_table = false;
};

// Walks a JPEG's marker segments the way stb_image does (bytes between segments are skipped
// up to the next 0xFF). Takes the orientation of the first APP1 Exif segment before the first
// SOS (as PIL does), checks every Huffman table, and notes whether EOI is reached.
JpegScan jpeg_scan(const uint8_t* p, size_t n, size_t start) {
  JpegScan r;
  bool exif_seen = false, in_header = true;
  size_t pos = start;
  while (pos + 1 < n) {
    if (p[pos] != 0xFF) { pos++; continue; }  // junk between segments
    uint8_t m = p[pos + 1];
    if (m == 0xFF) { pos++; continue; }      // fill byte
    if (m == 0xD9) { r.has_eoi = true; return r; }
    if (m == 0x00 || is_standalone_marker(m)) { pos += 2; continue; }
    if (pos + 4 > n) return r;
    size_t len = size_t(p[pos + 2]) << 8 | p[pos + 3];
    if (len < 2) { pos += 2; continue; }
    if (len > n - pos - 2) {  // segment runs past the end of the data
      if (m == 0xC4) r.bad_table = true;
      return r;
    }
    const uint8_t* seg = p + pos + 4;
    size_t seg_n = len - 2;
    if (m == 0xC4 && !dht_ok(seg, seg_n)) r.bad_table = true;
    if (in_header && m == 0xE1 && !exif_seen && seg_n >= 6 &&
        std::memcmp(seg, "Exif\0\0", 6) == 0) {
      exif_seen = true;
      r.orientation = tiff_orientation(seg + 6, seg_n - 6);
    }
    pos += 2 + len;
    if (m == 0xDA) {  // start of scan: skip the entropy-coded data up to the next marker
      in_header = false;
      while (pos + 1 < n) {
        if (p[pos] == 0xFF) {
          uint8_t q = p[pos + 1];
          if (q == 0x00 || (q >= 0xD0 && q <= 0xD7)) { pos += 2; continue; }
          if (q == 0xFF) { pos++; continue; }
          break;
        }
        pos++;
      }
    }
  }
  return r;
}

// f(pos, type, len) for each whole chunk of the PNG p[0, n) (pos: the chunk's start, its data
// at pos + 8), up to IEND or a chunk cut short; f returns false to stop. Returns where it
// stopped: the start of the chunk f stopped at or that is cut short, or n.
template <class F>
size_t for_each_png_chunk(const uint8_t* p, size_t n, F&& f) {
  size_t pos = 8;
  while (pos + 12 <= n) {
    const size_t len = size_t(p[pos]) << 24 | size_t(p[pos + 1]) << 16 | size_t(p[pos + 2]) << 8 | p[pos + 3];
    if (len > n - pos - 12) return pos;
    const uint8_t* type = p + pos + 4;
    if (!f(pos, type, len) || std::memcmp(type, "IEND", 4) == 0) return pos;
    pos += 12 + len;
  }
  return std::min(pos, n);
}

// Orientation from a PNG eXIf chunk (the last one, as PIL keeps the last).
int png_orientation(const uint8_t* p, size_t n) {
  int orientation = 1;
  for_each_png_chunk(p, n, [&](size_t pos, const uint8_t* type, size_t len) {
    if (std::memcmp(type, "eXIf", 4) == 0) orientation = tiff_orientation(p + pos + 8, len);
    return true;
  });
  return orientation;
}

// stb_image allocates a PNG's compressed-data buffer at the first IDAT chunk with data: empty
// IDAT chunks before it (legal PNG) have it copy zero bytes to a null pointer, which is
// undefined behaviour. Those chunks carry nothing; *out is the file without them (false: there
// are none, decode the file as it is). So too an empty IDAT whose CRC the file cuts short
// (stb reads the chunk's data before its CRC): the file is cut before it, nothing can follow.
bool png_without_leading_empty_idat(const uint8_t* p, size_t n, std::vector<uint8_t>* out) {
  std::vector<size_t> cut;  // starts of the 12-byte chunks to leave out
  bool data = false;        // an IDAT with data seen: stb has its buffer
  const size_t end = for_each_png_chunk(p, n, [&](size_t pos, const uint8_t* type, size_t len) {
    if (std::memcmp(type, "IDAT", 4) != 0) return true;
    if (len > 0) {  // the image data starts: stb allocates here
      data = true;
      return false;
    }
    cut.push_back(pos);
    return true;
  });
  const bool cut_tail = !data && end + 8 <= n && std::memcmp(p + end, "\0\0\0\0IDAT", 8) == 0;
  if (cut.empty() && !cut_tail) return false;
  out->clear();
  out->reserve(n);
  size_t from = 0;
  for (size_t c : cut) {
    out->insert(out->end(), p + from, p + c);
    from = c + 12;
  }
  out->insert(out->end(), p + from, p + (cut_tail ? end : n));
  return true;
}

// ImageOps.exif_transpose: 2 FLIP_LEFT_RIGHT, 3 ROTATE_180, 4 FLIP_TOP_BOTTOM, 5 TRANSPOSE,
// 6 ROTATE_270 (90 degrees clockwise), 7 TRANSVERSE, 8 ROTATE_90 (90 degrees anticlockwise).
void apply_orientation(int orientation, ImageU8* img) {
  if (orientation < 2 || orientation > 8) return;
  const int W = img->width, H = img->height;
  const bool swap = orientation >= 5;
  const int OW = swap ? H : W, OH = swap ? W : H;
  std::vector<uint8_t> out(img->rgb.size());
  for (int oy = 0; oy < OH; oy++) {
    for (int ox = 0; ox < OW; ox++) {
      int sx = 0, sy = 0;
      switch (orientation) {
        case 2: sx = W - 1 - ox; sy = oy; break;
        case 3: sx = W - 1 - ox; sy = H - 1 - oy; break;
        case 4: sx = ox; sy = H - 1 - oy; break;
        case 5: sx = oy; sy = ox; break;
        case 6: sx = oy; sy = H - 1 - ox; break;
        case 7: sx = W - 1 - oy; sy = H - 1 - ox; break;
        case 8: sx = W - 1 - oy; sy = ox; break;
      }
      const uint8_t* s = &img->rgb[(size_t(sy) * size_t(W) + size_t(sx)) * 3];
      uint8_t* d = &out[(size_t(oy) * size_t(OW) + size_t(ox)) * 3];
      d[0] = s[0];
      d[1] = s[1];
      d[2] = s[2];
    }
  }
  img->rgb.swap(out);
  img->width = OW;
  img->height = OH;
}

// The size a PNG / JPEG / BMP header claims, read before stb_image sees the file so that an
// absurd size is reported as such. False if no size could be read.
bool header_dims(const uint8_t* p, size_t n, int64_t* w, int64_t* h) {
  if (is_png(p, n)) {
    if (n < 24 || std::memcmp(p + 12, "IHDR", 4) != 0) return false;
    *w = int64_t(p[16]) << 24 | int64_t(p[17]) << 16 | int64_t(p[18]) << 8 | p[19];
    *h = int64_t(p[20]) << 24 | int64_t(p[21]) << 16 | int64_t(p[22]) << 8 | p[23];
    return true;
  }
  if (size_t start = jpeg_start(p, n)) {
    size_t pos = start;
    while (pos + 4 <= n && p[pos] == 0xFF) {
      uint8_t m = p[pos + 1];
      if (m == 0xFF) { pos++; continue; }
      if (is_standalone_marker(m)) { pos += 2; continue; }
      if (m == 0xD9 || m == 0xDA) return false;
      size_t len = size_t(p[pos + 2]) << 8 | p[pos + 3];
      const bool sof = m >= 0xC0 && m <= 0xCF && m != 0xC4 && m != 0xC8 && m != 0xCC;
      if (sof) {
        if (len < 7 || pos + 9 > n) return false;
        *h = int64_t(p[pos + 5]) << 8 | p[pos + 6];
        *w = int64_t(p[pos + 7]) << 8 | p[pos + 8];
        return true;
      }
      if (len < 2) return false;
      pos += 2 + len;
    }
    return false;
  }
  if (n >= 26 && p[0] == 'B' && p[1] == 'M') {
    uint32_t hs = uint32_t(p[14]) | uint32_t(p[15]) << 8 | uint32_t(p[16]) << 16 | uint32_t(p[17]) << 24;
    if (hs == 12) {  // OS/2 BITMAPCOREHEADER: 16-bit sizes
      *w = int64_t(p[18]) | int64_t(p[19]) << 8;
      *h = int64_t(p[20]) | int64_t(p[21]) << 8;
      return true;
    }
    int32_t bw = int32_t(uint32_t(p[18]) | uint32_t(p[19]) << 8 | uint32_t(p[20]) << 16 | uint32_t(p[21]) << 24);
    int32_t bh = int32_t(uint32_t(p[22]) | uint32_t(p[23]) << 8 | uint32_t(p[24]) << 16 | uint32_t(p[25]) << 24);
    *w = bw < 0 ? -int64_t(bw) : int64_t(bw);
    *h = bh < 0 ? -int64_t(bh) : int64_t(bh);
    return true;
  }
  return false;
}

struct StbFree {
  void operator()(void* p) const { stbi_image_free(p); }
};

Status decode_named(const uint8_t* data, size_t size, const std::string& name, ImageU8* out,
                    std::string* err) {
  if (!out) return fail(err, Status::invalid_argument, name + ": no output image given");
  *out = ImageU8();
  if (!data && size > 0) return fail(err, Status::invalid_argument, name + ": null data");
  if (size == 0) return fail(err, Status::format_error, name + ": empty file");
  if (size > size_t(INT_MAX))
    return fail(err, Status::format_error, name + ": file too large to decode");
  int64_t hw = 0, hh = 0;
  if (header_dims(data, size, &hw, &hh)) {
    if (hw <= 0 || hh <= 0)
      return fail(err, Status::format_error,
                  name + ": image has no pixels (" + std::to_string(hw) + "x" +
                      std::to_string(hh) + ")");
    if (!image_size_ok(hw, hh)) return fail(err, Status::format_error, name + ": " + image_size_limit_message(hw, hh));
  }
  // Our own pass over the container first: the EXIF orientation, and the checks that keep
  // malformed JPEGs away from stb_image (whose header parsing already decodes DHT tables).
  int orientation = 1;
  if (size_t start = jpeg_start(data, size)) {
    const JpegScan js = jpeg_scan(data, size, start);
    if (js.bad_table)
      return fail(err, Status::format_error, name + ": corrupt JPEG (bad Huffman table)");
    if (!js.has_eoi)
      return fail(err, Status::format_error, name + ": truncated JPEG (no end-of-image marker)");
    orientation = js.orientation;
  } else if (is_png(data, size)) {
    orientation = png_orientation(data, size);
  }
  std::vector<uint8_t> png_copy;
  int len = int(size);
  if (is_png(data, size) && png_without_leading_empty_idat(data, size, &png_copy)) {
    data = png_copy.data();
    len = int(png_copy.size());
  }
  int w = 0, h = 0, comp = 0;
  if (!stbi_info_from_memory(data, len, &w, &h, &comp)) {
    const char* why = stbi_failure_reason();
    std::string reason = why ? why : "unknown";
    if (reason == "too large")
      reason = "image too large (limit " + std::to_string(kMaxImageSide) + " px per side)";
    return fail(err, Status::format_error,
                name + ": not a decodable PNG/JPEG/BMP image (" + reason + ")");
  }
  if (w <= 0 || h <= 0)
    return fail(err, Status::format_error, name + ": image has no pixels");
  if (!image_size_ok(w, h)) return fail(err, Status::format_error, name + ": " + image_size_limit_message(w, h));

  int dw = 0, dh = 0, dc = 0;
  const size_t npix = size_t(w) * size_t(h);
  if (comp == 1 && stbi_is_16_bit_from_memory(data, len)) {
    // 16-bit grey: PIL's "I" -> "RGB" clamps to 0..255.
    std::unique_ptr<stbi_us, StbFree> px(stbi_load_16_from_memory(data, len, &dw, &dh, &dc, 1));
    if (!px || dw != w || dh != h) {
      const char* why = stbi_failure_reason();
      return fail(err, Status::format_error,
                  name + ": cannot decode image (" + (why ? why : "size mismatch") + ")");
    }
    out->rgb.resize(npix * 3);
    for (size_t i = 0; i < npix; i++) {
      uint16_t v = px.get()[i];
      uint8_t u = v >= 255 ? 255 : uint8_t(v);
      out->rgb[3 * i] = out->rgb[3 * i + 1] = out->rgb[3 * i + 2] = u;
    }
  } else {
    std::unique_ptr<stbi_uc, StbFree> px(stbi_load_from_memory(data, len, &dw, &dh, &dc, 3));
    if (!px || dw != w || dh != h) {
      const char* why = stbi_failure_reason();
      return fail(err, Status::format_error,
                  name + ": cannot decode image (" + (why ? why : "size mismatch") + ")");
    }
    out->rgb.assign(px.get(), px.get() + npix * 3);
  }
  out->width = w;
  out->height = h;
  apply_orientation(orientation, out);
  return Status::ok;
}

struct FileCloser {
  void operator()(FILE* f) const { if (f) std::fclose(f); }
};

}  // namespace

std::string image_size_limit_message(int64_t w, int64_t h) {
  return "image too large (" + std::to_string(w) + "x" + std::to_string(h) + "; limits " +
         std::to_string(kMaxImageSide) + " px per side, " +
         std::to_string(kMaxImagePixels / 1000000) + " Mpixel)";
}

bool image_size_ok(int64_t w, int64_t h) {
  return w <= kMaxImageSide && h <= kMaxImageSide && w * h <= kMaxImagePixels;
}

// ------------------------------------------------------------------------------------------
// Decoding.

Status load_image(const std::string& path, ImageU8* out, std::string* err) {
  if (!out) return fail(err, Status::invalid_argument, path + ": no output image given");
  *out = ImageU8();
  errno = 0;
  std::unique_ptr<FILE, FileCloser> f(std::fopen(path.c_str(), "rb"));
  if (!f)
    return fail(err, Status::io_error,
                path + ": cannot open (" + (errno ? std::strerror(errno) : "unknown error") + ")");
  std::vector<uint8_t> data;
  uint8_t buf[1 << 16];
  for (;;) {
    size_t got = std::fread(buf, 1, sizeof(buf), f.get());
    if (got > 0) {
      if (data.size() + got > kMaxFileBytes)
        return fail(err, Status::format_error, path + ": file too large (over 1 GiB)");
      data.insert(data.end(), buf, buf + got);
    }
    if (got < sizeof(buf)) {
      if (std::ferror(f.get()))
        return fail(err, Status::io_error,
                    path + ": read error (" + (errno ? std::strerror(errno) : "unknown") + ")");
      break;
    }
  }
  return decode_named(data.data(), data.size(), path, out, err);
}

Status decode_image(const uint8_t* data, size_t size, ImageU8* out, std::string* err) {
  return decode_named(data, size, "image data", out, err);
}

// ------------------------------------------------------------------------------------------
// Sizes.

void resize_target(int w1, int h1, int long_side, int* w, int* h, ResampleFilter* filter) {
  int64_t W = 0, H = 0;
  ResampleFilter f = ResampleFilter::bicubic;
  bool ok = target_sizes(w1, h1, long_side, &W, &H, &f);
  if (!ok || W > INT_MAX || H > INT_MAX) W = H = 0;
  if (w) *w = int(W);
  if (h) *h = int(H);
  if (filter) *filter = f;
}

void preprocess_size(int w1, int h1, int long_side, int* out_w, int* out_h) {
  int64_t W = 0, H = 0, l = 0, t = 0, cw = 0, ch = 0;
  ResampleFilter f;
  if (target_sizes(w1, h1, long_side, &W, &H, &f) && W <= INT_MAX && H <= INT_MAX)
    crop_box(W, H, long_side, &l, &t, &cw, &ch);
  if (out_w) *out_w = int(cw);
  if (out_h) *out_h = int(ch);
}

// ------------------------------------------------------------------------------------------
// Preprocessor.

Preprocessor::Preprocessor() {
  for (int u = 0; u < 256; u++) {
    float t = float(u) / 255.0f;  // ToTensor: a float32 division
    lut_[u] = (t - 0.5f) / 0.5f;  // Normalize(0.5, 0.5)
  }
}

size_t Preprocessor::scratch_bytes() const {
  auto pass = [](const Pass& p) {
    return (p.first.capacity() + p.count.capacity() + p.coef.capacity()) * sizeof(int32_t);
  };
  return tmp_.capacity() + planes_.capacity() + acc_.capacity() * sizeof(int32_t) + pass(h_) +
         pass(v_);
}

Status Preprocessor::plan_resize(int src_w, int src_h, int rw, int rh, ResampleFilter f,
                                 int crop_l, int crop_t, int crop_w, int crop_h,
                                 std::string* err) {
  planned_ = false;
  src_w_ = src_w;
  src_h_ = src_h;
  rw_ = rw;
  rh_ = rh;
  filter_ = f;
  crop_l_ = crop_l;
  crop_t_ = crop_t;
  out_w_ = crop_w;
  out_h_ = crop_h;
  h_ = Pass();
  v_ = Pass();
  tmp_.clear();
  planes_.clear();
  acc_.clear();
  tmp_row0_ = tmp_rows_ = 0;
  // Pillow skips a pass whose dimension is unchanged (and copies when neither changes).
  const bool need_h = rw != src_w, need_v = rh != src_h;
  if (need_v) {
    compute_pass(src_h, rh, crop_t, crop_h, f, &v_);
    acc_.assign(size_t(crop_w) * 3 * kRowChunks, 0);
  }
  if (need_h) {
    compute_pass(src_w, rw, crop_l, crop_w, f, &h_);
    // Rows of the source the horizontal pass must produce: those the vertical pass reads
    // (Pillow 9.4+ does the same), or the cropped rows themselves.
    if (need_v) {
      tmp_row0_ = v_.src_lo;
      tmp_rows_ = v_.src_hi - v_.src_lo;
    } else {
      tmp_row0_ = crop_t;
      tmp_rows_ = crop_h;
    }
    size_t bytes = size_t(tmp_rows_) * size_t(crop_w) * 3;
    tmp_.assign(bytes, 0);
    planes_.assign(size_t(h_.src_hi - h_.src_lo) * 3 * kRowChunks, 0);
  }
  (void)err;
  planned_ = true;
  return Status::ok;
}

Status Preprocessor::plan(int src_w, int src_h, int long_side, std::string* err) {
  planned_ = false;
  if (src_w <= 0 || src_h <= 0 || !image_size_ok(src_w, src_h))
    return fail(err, Status::invalid_argument,
                "preprocess: source size " + std::to_string(src_w) + "x" +
                    std::to_string(src_h) + " out of range (1.." +
                    std::to_string(kMaxImageSide) + " px per side, " +
                    std::to_string(kMaxImagePixels / 1000000) + " Mpixel)");
  if (long_side <= 0 || long_side > kMaxImageSide)
    return fail(err, Status::invalid_argument,
                "preprocess: long side " + std::to_string(long_side) + " out of range (1.." +
                    std::to_string(kMaxImageSide) + ")");
  int64_t W = 0, H = 0, l = 0, t = 0, cw = 0, ch = 0;
  ResampleFilter f = ResampleFilter::bicubic;
  target_sizes(src_w, src_h, long_side, &W, &H, &f);
  if (W <= 0 || H <= 0 || W > INT_MAX / 4 || H > INT_MAX / 4)
    return fail(err, Status::invalid_argument,
                "preprocess: a " + std::to_string(src_w) + "x" + std::to_string(src_h) +
                    " image resizes to " + std::to_string(W) + "x" + std::to_string(H) +
                    " at size " + std::to_string(long_side));
  crop_box(W, H, long_side, &l, &t, &cw, &ch);
  if (cw <= 0 || ch <= 0)
    return fail(err, Status::invalid_argument,
                "preprocess: a " + std::to_string(src_w) + "x" + std::to_string(src_h) +
                    " image is too small or too elongated for size " +
                    std::to_string(long_side) + " (resized " + std::to_string(W) + "x" +
                    std::to_string(H) + ", crop " + std::to_string(cw) + "x" +
                    std::to_string(ch) + ")");
  return plan_resize(src_w, src_h, int(W), int(H), f, int(l), int(t), int(cw), int(ch), err);
}

void Preprocessor::run_planned(const uint8_t* rgb, float* out_chw, uint8_t* out_rgb) {
  const int ow = out_w_, oh = out_h_;
  // The image the vertical step reads: rows are indexed in source (= resized-height) rows.
  const uint8_t* view;
  size_t view_stride;
  int view_row0;
  // Band b of n rows: rows [n * b / kRowChunks, n * (b + 1) / kRowChunks).
  auto band = [](int n, int64_t b) { return int(int64_t(n) * b / kRowChunks); };
  if (h_.active) {
    const size_t span3 = size_t(h_.src_hi - h_.src_lo) * 3, stride = size_t(ow) * 3;
    // cost per band: its rows x output values x taps, as the vertical pass's below
    kernels::parallel_for(kRowChunks, double(tmp_rows_) * double(stride) * double(h_.ksize) / kRowChunks, [&](int64_t lo, int64_t hi) {
      for (int64_t b = lo; b < hi; b++) {
        const int r0 = band(tmp_rows_, b), r1 = band(tmp_rows_, b + 1);
        horizontal_pass(rgb, size_t(src_w_) * 3, tmp_row0_ + r0, r1 - r0, h_,
                        planes_.data() + size_t(b) * span3, tmp_.data() + size_t(r0) * stride, stride);
      }
    });
    view = tmp_.data();
    view_stride = size_t(ow) * 3;
    view_row0 = tmp_row0_;
  } else {
    view = rgb + size_t(crop_l_) * 3;
    view_stride = size_t(src_w_) * 3;
    view_row0 = 0;
  }
  const size_t plane = size_t(ow) * size_t(oh);
  auto emit = [&](int y, int x, uint8_t r, uint8_t g, uint8_t b) {
    const size_t i = size_t(y) * size_t(ow) + size_t(x);
    if (out_chw) {
      out_chw[i] = lut_[r];
      out_chw[plane + i] = lut_[g];
      out_chw[2 * plane + i] = lut_[b];
    } else {
      out_rgb[3 * i] = r;
      out_rgb[3 * i + 1] = g;
      out_rgb[3 * i + 2] = b;
    }
  };
  if (v_.active) {
    // Row by row: acc[x] += row_j[x] * k[j] over the taps, contiguous in x.
    const size_t n = size_t(ow) * 3;
    kernels::parallel_for(kRowChunks, double(oh) * double(n) * double(v_.ksize) / kRowChunks, [&](int64_t lo, int64_t hi) {
      for (int64_t b = lo; b < hi; b++) {
        int32_t* acc = acc_.data() + size_t(b) * n;
        for (int y = band(oh, b); y < band(oh, b + 1); y++) {
          const int32_t* k = &v_.coef[size_t(y) * size_t(v_.ksize)];
          const int cnt = v_.count[size_t(y)];
          for (size_t x = 0; x < n; x++) acc[x] = 1 << (kPrecisionBits - 1);
          for (int j = 0; j < cnt; j++) {
            const uint8_t* __restrict row =
                view + size_t(v_.first[size_t(y)] + j - view_row0) * view_stride;
            const int32_t kj = k[j];
            for (size_t x = 0; x < n; x++) acc[x] += int32_t(row[x]) * kj;
          }
          for (int x = 0; x < ow; x++)
            emit(y, x, clip8(acc[3 * x]), clip8(acc[3 * x + 1]), clip8(acc[3 * x + 2]));
        }
      }
    });
  } else {
    for (int y = 0; y < oh; y++) {
      const uint8_t* row = view + size_t(crop_t_ + y - view_row0) * view_stride;
      for (int x = 0; x < ow; x++) emit(y, x, row[3 * x], row[3 * x + 1], row[3 * x + 2]);
    }
  }
}

Status Preprocessor::run(const uint8_t* rgb, int width, int height, float* out_chw,
                         std::string* err) {
  if (!planned_) return fail(err, Status::invalid_argument, "preprocess: run() before plan()");
  if (!rgb || !out_chw)
    return fail(err, Status::invalid_argument, "preprocess: null image or output pointer");
  if (width != src_w_ || height != src_h_)
    return fail(err, Status::invalid_argument,
                "preprocess: image is " + std::to_string(width) + "x" + std::to_string(height) +
                    " but the plan is for " + std::to_string(src_w_) + "x" +
                    std::to_string(src_h_));
  run_planned(rgb, out_chw, nullptr);
  return Status::ok;
}

Status Preprocessor::run(const ImageU8& img, float* out_chw, std::string* err) {
  if (Status s = check_image(img, err); s != Status::ok) return s;
  return run(img.rgb.data(), img.width, img.height, out_chw, err);
}

// ------------------------------------------------------------------------------------------
// One-shot entry points.

void resize_pillow(const ImageU8& in, int new_w, int new_h, ResampleFilter filter, ImageU8* out) {
  if (!out) return;
  ImageU8 result;
  const bool valid = image_well_formed(in) && new_w > 0 && new_h > 0 && new_w <= INT_MAX / 4 &&
                     new_h <= INT_MAX / 4;
  if (valid) {
    if (new_w == in.width && new_h == in.height) {
      result = in;  // PIL returns a copy, no filtering
    } else {
      Preprocessor p;
      p.plan_resize(in.width, in.height, new_w, new_h, filter, 0, 0, new_w, new_h, nullptr);
      result.width = new_w;
      result.height = new_h;
      result.rgb.resize(size_t(new_w) * size_t(new_h) * 3);
      p.run_planned(in.rgb.data(), nullptr, result.rgb.data());
    }
  }
  *out = std::move(result);
}

Status preprocess_image(const ImageU8& img, int long_side, float* out_chw, int out_w, int out_h,
                        std::string* err) {
  if (!out_chw) return fail(err, Status::invalid_argument, "preprocess: null output pointer");
  if (Status s = check_image(img, err); s != Status::ok) return s;
  Preprocessor p;
  Status s = p.plan(img.width, img.height, long_side, err);
  if (s != Status::ok) return s;
  if (out_w != p.out_width() || out_h != p.out_height())
    return fail(err, Status::invalid_argument,
                "preprocess: output size " + std::to_string(out_w) + "x" +
                    std::to_string(out_h) + " given, but a " + std::to_string(img.width) + "x" +
                    std::to_string(img.height) + " image at size " + std::to_string(long_side) +
                    " gives " + std::to_string(p.out_width()) + "x" +
                    std::to_string(p.out_height()));
  return p.run(img, out_chw, err);
}

}  // namespace mut3r
