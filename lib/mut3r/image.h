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
// images are expanded. Never crashes on a bad file: io_error / format_error with a message.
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

}  // namespace mut3r
