// linear(): y = x W^T + b, scalar reference for every weight type.
#include <cmath>
#include <cstring>
#include <algorithm>

#include "kernels.h"
#include "kernels_internal.h"

namespace mut3r {
namespace kernels {

void weight_row_to_f32(const Matrix& W, int64_t r, float* out) {
  const int64_t K = W.cols;
  switch (W.type) {
    case WeightType::f32:
      std::memcpy(out, static_cast<const float*>(W.data) + r * K, size_t(K) * sizeof(float));
      break;
    case WeightType::f16: {
      const uint16_t* p = static_cast<const uint16_t*>(W.data) + r * K;
      for (int64_t i = 0; i < K; i++) out[i] = fp16_bits_to_fp32(p[i]);
      break;
    }
    case WeightType::q8_0: {
      const BlockQ8_0* b = static_cast<const BlockQ8_0*>(W.data) + r * (K / kQ8Block);
      for (int64_t i = 0; i < K / kQ8Block; i++) {
        const float d = fp16_bits_to_fp32(b[i].d);
        for (int j = 0; j < kQ8Block; j++) out[i * kQ8Block + j] = d * float(b[i].qs[j]);
      }
      break;
    }
  }
}

namespace {

inline float gelu_erf(float v) { return 0.5f * v * (1.0f + std::erf(v * 0.70710678118654752440f)); }

// Dot product of an f32 row with weight row n, converting the weight in chunks on the stack
// (no allocation, whatever the weight type).
inline float dot_weight_row(const float* xr, const Matrix& W, int64_t n) {
  const int64_t K = W.cols;
  if (W.type == WeightType::f32) {
    const float* wr = static_cast<const float*>(W.data) + n * K;
    float acc = 0.0f;
    for (int64_t k = 0; k < K; k++) acc += xr[k] * wr[k];
    return acc;
  }
  constexpr int64_t CH = 256;  // multiple of the Q8_0 block
  float wbuf[CH];
  float acc = 0.0f;
  for (int64_t k0 = 0; k0 < K; k0 += CH) {
    const int64_t kn = std::min(CH, K - k0);
    if (W.type == WeightType::f16) {
      const uint16_t* p = static_cast<const uint16_t*>(W.data) + n * K + k0;
      for (int64_t i = 0; i < kn; i++) wbuf[i] = fp16_bits_to_fp32(p[i]);
    } else {  // q8_0
      const BlockQ8_0* b = static_cast<const BlockQ8_0*>(W.data) + (n * K + k0) / kQ8Block;
      for (int64_t i = 0; i < kn; i++)
        wbuf[i] = fp16_bits_to_fp32(b[i / kQ8Block].d) * float(b[i / kQ8Block].qs[i % kQ8Block]);
    }
    for (int64_t i = 0; i < kn; i++) acc += xr[k0 + i] * wbuf[i];
  }
  return acc;
}

void linear_generic(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                    float* y, int64_t ldy, Epilogue ep) {
  const int64_t N = W.rows;
#pragma omp parallel for collapse(2) schedule(static) num_threads(threads_for(double(M) * N * W.cols))
  for (int64_t m = 0; m < M; m++) {
    for (int64_t n = 0; n < N; n++) {
      float acc = dot_weight_row(x + m * ldx, W, n);
      if (bias) acc += bias[n];
      float* yr = y + m * ldy;
      switch (ep) {
        case Epilogue::none: yr[n] = acc; break;
        case Epilogue::gelu: yr[n] = gelu_erf(acc); break;
        case Epilogue::residual: yr[n] += acc; break;
      }
    }
  }
}

}  // namespace

void linear(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias, float* y,
            int64_t ldy, Epilogue ep) {
  linear_generic(x, M, ldx, W, bias, y, ldy, ep);
}

}  // namespace kernels
}  // namespace mut3r
