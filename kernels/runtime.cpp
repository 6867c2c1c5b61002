// Thread control and fp16 conversions shared by all kernels.
#include <algorithm>
#include <cstdint>
#include <cstring>

#include "kernels.h"
#include "kernels_internal.h"

#ifdef _OPENMP
#include <omp.h>
#endif

namespace mut3r {
namespace kernels {

namespace {
// Per calling thread, as OpenMP's own thread count is: streams stepped from two threads each
// set theirs without changing the other's (a stream's arena is planned for its count).
thread_local int g_threads = 0;
}

int max_threads() {
#ifdef _OPENMP
  return g_threads > 0 ? g_threads : omp_get_max_threads();
#else
  return 1;
#endif
}

void set_threads(int n) {
  g_threads = n > 0 ? n : 0;
#ifdef _OPENMP
  if (n > 0) omp_set_num_threads(n);
#endif
}

void parallel_for(int64_t n, double cost_per_item, void (*fn)(void*, int64_t, int64_t), void* ctx) {
  if (n <= 0) return;
#pragma omp parallel num_threads(std::max(1, std::min<int>(threads_for(double(n) * cost_per_item), int(std::min<int64_t>(n, max_threads())))))
  {
    int64_t lo, hi;
    split_range(n, team_id(), team_size(), 1, &lo, &hi);
    if (lo < hi) fn(ctx, lo, hi);
  }
}

void copy_floats(float* dst, const float* src, size_t n) {
  // 16 KiB a unit; a copy below 128 KiB stays on the calling thread (threads_for).
  constexpr size_t kUnit = 4096;
  parallel_for(int64_t((n + kUnit - 1) / kUnit), double(kUnit), [&](int64_t lo, int64_t hi) {
    const size_t b = size_t(lo) * kUnit, e = std::min(n, size_t(hi) * kUnit);
    std::memcpy(dst + b, src + b, (e - b) * sizeof(float));
  });
}

float fp16_bits_to_fp32(uint16_t h) {
  const uint32_t sign = uint32_t(h & 0x8000u) << 16;
  uint32_t e = (h >> 10) & 0x1f;
  uint32_t m = h & 0x3ffu;
  uint32_t x;
  if (e == 0) {
    if (m == 0) {
      x = sign;
    } else {  // subnormal: normalise
      e = 113;
      while (!(m & 0x400u)) { m <<= 1; e--; }
      m &= 0x3ffu;
      x = sign | (e << 23) | (m << 13);
    }
  } else if (e == 31) {
    x = sign | 0x7f800000u | (m << 13);
  } else {
    x = sign | ((e + 112) << 23) | (m << 13);
  }
  float f;
  std::memcpy(&f, &x, 4);
  return f;
}

float fp16_round(float x) { return fp16_bits_to_fp32(fp32_to_fp16_bits(x)); }

}  // namespace kernels
}  // namespace mut3r
