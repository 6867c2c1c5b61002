// rope2d(): CUT3R's 2-D rotary embedding (cuRoPE semantics), scalar reference; and the angles
// attention() rotates q and k with (AttentionArgs::q_pos / k_pos).
#include <algorithm>
#include <climits>
#include <cmath>
#include <cstdint>
#include <utility>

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
          rope_pair(u + j, u + j + Q, c, s, fp16_round_io);
        }
      }
    }
  }
}

void att_rope_init(const AttentionArgs& a, float* mem, AttRope* r) {
  *r = AttRope();
  if (!a.q_pos && !a.k_pos) return;
  const int Q = a.head_dim / 4;
  r->Q = std::min(Q, 64);
  r->fp16 = a.rope_fp16;
  for (int j = 0; j < r->Q; j++) r->theta[j] = a.rope_f0 * (1.0f / std::pow(a.rope_base, float(j) / float(Q)));
  int32_t lo = INT32_MAX, hi = INT32_MIN;
  for (const auto& [pos, n] : {std::pair<const int32_t*, int>{a.q_pos, a.n_q}, {a.k_pos, a.n_k}})
    if (pos)
      for (int64_t i = 0; i < 2 * int64_t(n); i++) {
        lo = std::min(lo, pos[i]);
        hi = std::max(hi, pos[i]);
      }
  if (lo > hi || int64_t(hi) - lo >= kAttRopePositions) return;  // per row
  float* t = reinterpret_cast<float*>((reinterpret_cast<uintptr_t>(mem) + 63) & ~uintptr_t(63));
  float* sn = t + size_t(kAttRopePositions) * kAttRopeStride;
  for (int32_t p = lo; p <= hi; p++)
    for (int j = 0; j < r->Q; j++) {
      const float ang = float(p) * r->theta[j];
      t[size_t(p - lo) * kAttRopeStride + j] = std::cos(ang);
      sn[size_t(p - lo) * kAttRopeStride + j] = std::sin(ang);
    }
  r->p_lo = lo;
  r->cos = t;
  r->sin = sn;
}

}  // namespace kernels
}  // namespace mut3r
