// File formats the CLI writes (and tests read): numpy .npy, binary PLY, 8/16-bit PNG, TUM
// trajectories. No allocation-sensitive code lives here: these run outside step().
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "mut3r/status.h"

namespace mut3r {

// --- .npy (float32, C order, little-endian) ---
struct NpyArray {
  std::vector<int64_t> shape;
  std::vector<float> data;
};
Status npy_read(const std::string& path, NpyArray* out, std::string* err = nullptr);
Status npy_write(const std::string& path, const float* data, const std::vector<int64_t>& shape,
                 std::string* err = nullptr);

// --- binary little-endian PLY: x y z float, red green blue uchar ---
Status ply_write(const std::string& path, const float* xyz, const uint8_t* rgb, size_t n_points,
                 std::string* err = nullptr);

// Streams points to a PLY file whose vertex count is filled in by finish(). The header has a
// fixed length, so a writer destroyed before finish() (e.g. a run stopped by an error) still
// leaves a valid file holding the points appended so far.
class PlyWriter {
 public:
  PlyWriter() = default;
  ~PlyWriter();
  PlyWriter(const PlyWriter&) = delete;
  PlyWriter& operator=(const PlyWriter&) = delete;

  Status open(const std::string& path, std::string* err = nullptr);
  // xyz: n * 3 floats, rgb: n * 3 bytes.
  Status append(const float* xyz, const uint8_t* rgb, size_t n, std::string* err = nullptr);
  Status finish(std::string* err = nullptr);
  uint64_t count() const { return count_; }

 private:
  std::string path_;
  void* file_ = nullptr;  // FILE*
  uint64_t count_ = 0;
  std::vector<uint8_t> buf_;
};

// --- PNG (uncompressed-deflate encoder of our own; 16-bit grey and 8-bit RGB) ---
Status png_write_gray16(const std::string& path, const uint16_t* pixels, int width, int height,
                        std::string* err = nullptr);
Status png_write_rgb8(const std::string& path, const uint8_t* rgb, int width, int height,
                      std::string* err = nullptr);

// --- MUT3R motion map as a colour image ---
// g [grid_h, grid_w] in [0, 1] -> RGB8 [grid_h * scale, grid_w * scale], each patch a
// scale x scale block (nearest upsampling). Fixed colour scale, clamped to [0, 1]:
// 0 black, 0.25 purple (87,16,110), 0.5 red (188,55,84), 0.75 orange (249,142,9),
// 1 light yellow (252,255,164), linear in between.
void motion_heatmap_rgb8(const float* g, int grid_w, int grid_h, int scale, uint8_t* rgb);

// --- camera trajectory, TUM format: "t tx ty tz qx qy qz qw" per line ---
// pose7 is CUT3R's [tx ty tz qw qx qy qz].
std::string tum_line(double t, const float pose7[7]);

}  // namespace mut3r
