// Helpers shared by kernel implementations (not part of the public kernel API).
#pragma once

#include <cstdint>

#include "kernels.h"

namespace mut3r {
namespace kernels {

uint16_t fp32_to_fp16_bits(float f);
float fp16_bits_to_fp32(uint16_t h);

// Q8_0: GGUF's block of 32 int8 values with one fp16 scale (34 bytes).
constexpr int kQ8Block = 32;
struct BlockQ8_0 {
  uint16_t d;  // fp16 scale
  int8_t qs[kQ8Block];
};
static_assert(sizeof(BlockQ8_0) == 34, "Q8_0 block is 34 bytes");

// Threads for a parallel region doing about `work` multiply-adds: tiny ops stay on one thread
// (waking a team costs more than they do).
inline int threads_for(double work) { return work < 32768.0 ? 1 : max_threads(); }

// Converts row `r` of W to float (n = W.cols values).
void weight_row_to_f32(const Matrix& W, int64_t r, float* out);

}  // namespace kernels
}  // namespace mut3r
