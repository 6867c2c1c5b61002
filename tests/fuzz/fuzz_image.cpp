// Fuzz target: image decoding (stb_image's PNG, JPEG and BMP decoders, the PNG chunk and EXIF
// orientation parsing around them) and, for an image it accepts, CUT3R's preprocessing.
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "mut3r/image.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  mut3r::ImageU8 img;
  std::string err;
  if (mut3r::decode_image(data, size, &img, &err) != mut3r::Status::ok) return 0;
  // A decoded image is what it says; preprocessing it (resize, crop, normalise) only where it
  // stays quick.
  if (int64_t(img.width) * img.height > (int64_t(1) << 20)) return 0;
  int w = 0, h = 0;
  mut3r::preprocess_size(img.width, img.height, 32, &w, &h);
  if (w <= 0 || h <= 0) return 0;
  std::vector<float> out(size_t(3) * size_t(w) * size_t(h));
  (void)mut3r::preprocess_image(img, 32, out.data(), w, h, &err);
  return 0;
}
