// layernorm(), gelu(), silu(): scalar references.
#include <cmath>

#include "kernels.h"
#include "kernels_internal.h"

namespace mut3r {
namespace kernels {

void layernorm_row_generic(const float* xr, int64_t C, const float* w, const float* b, float eps,
                           const float* mod_scale, const float* mod_shift, float* yr) {
  double mean = 0.0;
  for (int64_t c = 0; c < C; c++) mean += xr[c];
  mean /= double(C);
  double var = 0.0;
  for (int64_t c = 0; c < C; c++) {
    const double d = xr[c] - mean;
    var += d * d;
  }
  var /= double(C);
  const float m = float(mean);
  const float rstd = float(1.0 / std::sqrt(var + double(eps)));
  for (int64_t c = 0; c < C; c++) {
    float v = (xr[c] - m) * rstd * w[c] + b[c];
    if (mod_scale) v = v * (1.0f + mod_scale[c]) + mod_shift[c];
    yr[c] = v;
  }
}

void layernorm_generic(const float* x, int64_t rows, int64_t ldx, int64_t C, const float* w,
                       const float* b, float eps, float* y, int64_t ldy, const float* mod_scale,
                       const float* mod_shift) {
#pragma omp parallel for schedule(static) num_threads(threads_for(double(rows) * C * 4))
  for (int64_t r = 0; r < rows; r++)
    layernorm_row_generic(x + r * ldx, C, w, b, eps, mod_scale, mod_shift, y + r * ldy);
}

void gelu_generic(float* x, int64_t n) {
#pragma omp parallel for schedule(static) num_threads(threads_for(double(n) * 16))
  for (int64_t i = 0; i < n; i++) x[i] = gelu_exact(x[i]);
}

void silu_generic(const float* x, float* y, int64_t n) {
  for (int64_t i = 0; i < n; i++) y[i] = x[i] / (1.0f + std::exp(-x[i]));
}

}  // namespace kernels
}  // namespace mut3r
