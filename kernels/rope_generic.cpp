// rope2d(): CUT3R's 2-D rotary embedding (cuRoPE semantics), scalar reference.
#include <cmath>

#include "kernels.h"
#include "kernels_internal.h"

namespace mut3r {
namespace kernels {

void rope2d_generic(float* x, int64_t rows, int64_t ldx, int n_heads, int head_dim,
                    const int32_t* pos, float base, float f0, bool fp16_round_io) {
  const int Q = head_dim / 4;
  // theta_j = f0 / base^(j/Q), computed in float like the reference.
  float theta[64];
  for (int j = 0; j < Q && j < 64; j++) theta[j] = f0 * (1.0f / std::pow(base, float(j) / float(Q)));
#pragma omp parallel for schedule(static) num_threads(threads_for(double(rows) * n_heads * head_dim * 4))
  for (int64_t r = 0; r < rows; r++) {
    float* xr = x + r * ldx;
    for (int half = 0; half < 2; half++) {
      const float p = float(pos[2 * r + half]);  // half 0: y (row), half 1: x (column)
      for (int j = 0; j < Q; j++) {
        const float ang = p * theta[j];
        const float c = std::cos(ang), s = std::sin(ang);
        for (int h = 0; h < n_heads; h++) {
          float* u = xr + h * head_dim + half * 2 * Q;
          float a = u[j], b = u[j + Q];
          if (fp16_round_io) { a = fp16_round(a); b = fp16_round(b); }
          const float ac = a * c, bs = b * s, bc = b * c, as = a * s;
          float na = ac - bs, nb = bc + as;
          if (fp16_round_io) { na = fp16_round(na); nb = fp16_round(nb); }
          u[j] = na;
          u[j + Q] = nb;
        }
      }
    }
  }
}

}  // namespace kernels
}  // namespace mut3r
