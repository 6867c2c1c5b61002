// attention(): fused multi-head softmax attention with MUT3R's gating options. Scalar
// reference: one query row at a time, its scores in a per-thread row buffer (never an
// [n_q, n_k] matrix).
#include <algorithm>
#include <cmath>
#include <cstring>

#include "kernels.h"
#include "kernels_internal.h"

#ifdef _OPENMP
#include <omp.h>
#endif

namespace mut3r {
namespace kernels {

size_t attention_scratch_floats(int n_q, int n_k, int n_heads, int head_dim, int n_threads) {
  (void)n_q; (void)n_heads;
  const size_t T = size_t(std::max(n_threads, 1));
  // Reference: per thread one score row; per probe chunk one row of per-key sums.
  const size_t generic = (T + size_t(att_probe_chunks(int(T)))) * size_t(n_k);
  // Vector variants (blocks of at most kAttMaxQueryBlock queries x kAttMaxKeyBlock keys),
  // per thread: K^T of one head, the score block, the output block, the block's logits for
  // the probe, padded key bias, gate and per-key sums, the block maxima (key blocks of at
  // least 4), for bf16 one head's v and a query block, and alignment slack; then one row of
  // per-key sums per probe chunk.
  const size_t BQ = kAttMaxQueryBlock, BK = kAttMaxKeyBlock;
  const size_t nkp = size_t(n_k) + BK, hd = size_t(head_dim);
  const size_t simd = T * (2 * nkp * hd + BQ * BK + 2 * BQ * hd + BQ * nkp + 3 * nkp + BQ * (nkp / 4) + 10 * 16) +
                      size_t(att_probe_chunks(int(T))) * nkp + 16;  // the probe's chunk sums
  return std::max(generic, simd);
}

void attention_generic(const AttentionArgs& a) {
  const int T = max_threads();
  const int nk = a.n_k, hd = a.head_dim;
  float* rows = a.scratch;
  // The probe's sums per chunk of consecutive (head, query) rows, added in chunk order at the
  // end: the same bits on any thread count (att_probe_chunks).
  const int64_t n_rows = int64_t(a.n_heads) * a.n_q;
  const int64_t n_chunks = std::min<int64_t>(n_rows, att_probe_chunks(T));
  float* chunk_sums = a.scratch + size_t(T) * nk;
  // beta == 1: the pairwise gate is a factor on the exponentials (no log per element).
  const bool pair_mul = a.pair_g && a.pair_beta == 1.0f;

#pragma omp parallel num_threads(threads_for(double(a.n_q) * nk * hd * a.n_heads * 2))
  {
#ifdef _OPENMP
    const int tid = omp_get_thread_num();
#else
    const int tid = 0;
#endif
    float* s = rows + size_t(tid) * nk;
#pragma omp for schedule(static)
    for (int64_t c = 0; c < n_chunks; c++) {
      float* ps = chunk_sums + size_t(c) * nk;
      if (a.key_prob_sum) std::memset(ps, 0, sizeof(float) * size_t(nk));
      for (int64_t r = n_rows * c / n_chunks; r < n_rows * (c + 1) / n_chunks; r++) {
        const int h = int(r / a.n_q), qi = int(r % a.n_q);
        const float* qv = a.q + qi * a.ldq + h * hd;
        float mx = -INFINITY;
        for (int k = 0; k < nk; k++) {
          const float* kv = a.k + k * a.ldk + h * hd;
          float dot = 0.0f;
          if (a.bf16)
            for (int d = 0; d < hd; d++) dot += bf16_round(qv[d]) * bf16_round(kv[d]);
          else
            for (int d = 0; d < hd; d++) dot += qv[d] * kv[d];
          float l = dot * a.scale;
          if (a.key_bias) l += a.key_bias[k];
          if (a.pair_g && !pair_mul) {
            const float f = std::max(a.pair_eps, 1.0f - (1.0f - a.pair_g[qi]) * a.pair_g[k]);
            l += a.pair_beta * std::log(f);
          }
          s[k] = l;
          mx = std::max(mx, l);
        }
        float sum = 0.0f;
        for (int k = 0; k < nk; k++) {
          float e = std::exp(s[k] - mx);
          if (pair_mul) e *= std::max(a.pair_eps, 1.0f - (1.0f - a.pair_g[qi]) * a.pair_g[k]);
          s[k] = e;
          sum += e;
        }
        const float inv = 1.0f / sum;
        const float rs = a.row_scale ? a.row_scale[qi] : 1.0f;
        float* o = a.out + qi * a.ldo + h * hd;
        for (int d = 0; d < hd; d++) o[d] = 0.0f;
        if (a.bf16) {  // rounded exponentials, not yet normalised (as the vector kernels), weight v
          for (int k = 0; k < nk; k++) {
            const float p = bf16_round(s[k]);
            const float* vv = a.v + k * a.ldv + h * hd;
            for (int d = 0; d < hd; d++) o[d] += p * bf16_round(vv[d]);
          }
          const float r = rs / sum;
          for (int d = 0; d < hd; d++) o[d] *= r;
        }
        for (int k = 0; k < nk; k++) s[k] *= inv;
        if (a.key_prob_sum)
          for (int k = 0; k < nk; k++) ps[k] += s[k];
        if (!a.bf16)
          for (int k = 0; k < nk; k++) {
            const float p = s[k] * rs;
            const float* vv = a.v + k * a.ldv + h * hd;
            for (int d = 0; d < hd; d++) o[d] += p * vv[d];
          }
      }
    }
  }
  if (a.key_prob_sum)
    for (int64_t c = 0; c < n_chunks; c++)
      for (int k = 0; k < nk; k++) a.key_prob_sum[k] += chunk_sums[size_t(c) * nk + k];
}

}  // namespace kernels
}  // namespace mut3r
