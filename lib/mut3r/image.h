// Image input: decoding (stb_image) and CUT3R's exact preprocessing (Pillow's resampling).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "mut3r/status.h"

namespace mut3r {

struct ImageU8 {
  int width = 0, height = 0;   // pixels
  std::vector<uint8_t> rgb;    // interleaved RGB, row-major, 3 * width * height
};

// Decodes PNG / JPEG / BMP (anything stb_image reads) to 8-bit RGB, applying the JPEG EXIF
// orientation like PIL's exif_transpose. Alpha is dropped (not composited), grey and palette
// images are expanded. Never crashes on a bad file: io_error / format_error with a message
// naming the file. 16-bit PNGs are reduced as PIL does: RGB(A) and grey+alpha keep the high
// byte; plain 16-bit grey is clamped to 0..255 (PIL's "I" -> "RGB"). At most kMaxImageSide
// pixels per side and kMaxImagePixels in all. JPEG pixels come from stb_image's decoder and
// may differ from libjpeg's (PIL's) by a few levels; see lib/image.cpp.
Status load_image(const std::string& path, ImageU8* out, std::string* err = nullptr);
Status decode_image(const uint8_t* data, size_t size, ImageU8* out, std::string* err = nullptr);

// The size CUT3R's load_images(size=long_side) produces from a W1 x H1 image (after resize
// and crop). long_side == 224 is CUT3R's square mode; any other value sets the long side.
void preprocess_size(int w1, int h1, int long_side, int* out_w, int* out_h);

// Pillow-exact resize (two-pass, 8-bit intermediate; LANCZOS when the source long side
// exceeds the target long side, else BICUBIC), centre crop, normalisation to [-1, 1].
// out_chw must hold 3 * out_w * out_h floats for the size preprocess_size() gives.
// Scratch is allocated internally; see PreprocessPlan for the allocation-free variant.
Status preprocess_image(const ImageU8& img, int long_side, float* out_chw, int out_w, int out_h,
                        std::string* err = nullptr);

// Steps exposed for tests.
// Pillow's resize of an RGB8 image to (new_w, new_h) with the filter CUT3R would choose.
enum class ResampleFilter { bicubic, lanczos };
void resize_pillow(const ImageU8& in, int new_w, int new_h, ResampleFilter filter, ImageU8* out);
// CUT3R's resize target (before crop) and filter choice.
void resize_target(int w1, int h1, int long_side, int* w, int* h, ResampleFilter* filter);

// Limits enforced by the decoder (and by Preprocessor::plan on the source size).
constexpr int kMaxImageSide = 16384;              // pixels per side
constexpr int64_t kMaxImagePixels = 100000000;    // width * height
// Whether a w x h image (w, h >= 0) is within them, and the message for one that is not:
// "image too large (WxH; limits ...)". The one check of the decoder, the preprocessor and the
// CLI's frame streams.
bool image_size_ok(int64_t w, int64_t h);
std::string image_size_limit_message(int64_t w, int64_t h);

// The preprocessing of preprocess_image() for a fixed source size, with every table and the
// scratch buffer allocated once in plan(); run() performs no heap allocation (its error
// paths excepted, which format *err). Bit-identical to preprocess_image(). Not thread-safe:
// use one Preprocessor per thread.
//
//   mut3r::Preprocessor pre;
//   pre.plan(1920, 1080, 512, &err);          // -> out_width() x out_height() = 512 x 288
//   std::vector<float> chw(pre.out_floats());
//   pre.run(frame, chw.data(), &err);          // per frame, frame is 1920 x 1080
class Preprocessor {
 public:
  Preprocessor();

  // Plans CUT3R's load_images(size=long_side) for src_w x src_h images.
  // invalid_argument if a size is out of range or the result would be empty.
  Status plan(int src_w, int src_h, int long_side, std::string* err = nullptr);
  // Resizes rgb (interleaved RGB8, 3 * width bytes per row, the planned source size) and
  // writes the normalised [3, out_height(), out_width()] tensor to out_chw.
  Status run(const uint8_t* rgb, int width, int height, float* out_chw,
             std::string* err = nullptr);
  Status run(const ImageU8& img, float* out_chw, std::string* err = nullptr);

  bool planned() const { return planned_; }
  int src_width() const { return src_w_; }
  int src_height() const { return src_h_; }
  int resized_width() const { return rw_; }   // PIL's resize result, before the crop
  int resized_height() const { return rh_; }
  int crop_left() const { return crop_l_; }   // crop box origin in the resized image
  int crop_top() const { return crop_t_; }
  int out_width() const { return out_w_; }
  int out_height() const { return out_h_; }
  size_t out_floats() const { return size_t(3) * size_t(out_w_) * size_t(out_h_); }
  ResampleFilter filter() const { return filter_; }
  // Heap bytes held by the plan: the 8-bit intermediate, row scratch and coefficient tables
  // (0 when PIL's resize would be a plain copy).
  size_t scratch_bytes() const;

  // One separable pass restricted to the output indices the crop keeps (engine internal).
  struct Pass {
    bool active = false;           // false: the dimension is unchanged, the pass is skipped
    int ksize = 0;                 // coefficients per output index
    int src_lo = 0, src_hi = 0;    // source index range [lo, hi) the taps touch
    std::vector<int32_t> first;    // per output index: first source index
    std::vector<int32_t> count;    // per output index: number of taps
    std::vector<int32_t> coef;     // per output index: ksize fixed-point (22-bit) weights
  };

 private:
  friend void resize_pillow(const ImageU8&, int, int, ResampleFilter, ImageU8*);
  Status plan_resize(int src_w, int src_h, int rw, int rh, ResampleFilter f, int crop_l,
                     int crop_t, int crop_w, int crop_h, std::string* err);
  void run_planned(const uint8_t* rgb, float* out_chw, uint8_t* out_rgb);

  bool planned_ = false;
  int src_w_ = 0, src_h_ = 0, rw_ = 0, rh_ = 0;
  int crop_l_ = 0, crop_t_ = 0, out_w_ = 0, out_h_ = 0;
  ResampleFilter filter_ = ResampleFilter::bicubic;
  Pass h_, v_;
  int tmp_row0_ = 0, tmp_rows_ = 0;  // source rows held by the horizontal-pass intermediate
  std::vector<uint8_t> tmp_;          // the 8-bit intermediate (cropped columns only)
  // The passes run in kRowChunks bands of rows, shared over the kernels' threads, each band
  // with its own planes and accumulators.
  static constexpr int kRowChunks = 4;
  std::vector<uint8_t> planes_;       // per band: one source row split into R, G, B planes
  std::vector<int32_t> acc_;          // per band: vertical-pass accumulators, one output row
  float lut_[256];                   // u8 -> (u/255 - 0.5)/0.5 in float32
};
using PreprocessPlan = Preprocessor;

}  // namespace mut3r
