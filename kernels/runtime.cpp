// Thread control and fp16 conversions shared by all kernels.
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
