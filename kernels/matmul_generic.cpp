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

// y = epilogue(acc) for one output value (acc has the bias).
inline void store_epilogue(float* y, float acc, Epilogue ep) {
  switch (ep) {
    case Epilogue::none: *y = acc; break;
    case Epilogue::gelu: *y = gelu_exact(acc); break;
    case Epilogue::residual: *y += acc; break;
  }
}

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

}  // namespace

void linear_generic(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                    float* y, int64_t ldy, Epilogue ep, void* scratch) {
  if (W.type == WeightType::q8_0 && scratch) {
    const Q8Act a = q8_act_view(scratch, M, W.cols);
    if (x) q8_quantize_rows_generic(x, M, ldx, W.cols, a);  // else quantized by layernorm_q8
    q8_linear_generic(a, M, W, bias, y, ldy, ep);
    return;
  }
  const int64_t N = W.rows;
#pragma omp parallel for collapse(2) schedule(static) num_threads(threads_for(double(M) * N * W.cols))
  for (int64_t m = 0; m < M; m++) {
    for (int64_t n = 0; n < N; n++) {
      float acc = dot_weight_row(x + m * ldx, W, n);
      if (bias) acc += bias[n];
      store_epilogue(y + m * ldy + n, acc, ep);
    }
  }
}

Q8Rows q8_rows_of(const Matrix& W) {
  Q8Rows r;
  r.n = W.rows;
  r.nbk = r.run = W.cols / kQ8Block;
  r.matrix = static_cast<const BlockQ8_0*>(W.data);
  r.row = [](const Q8Rows& w, int64_t row, const BlockQ8_0** seg) { seg[0] = w.matrix + row * w.nbk; };
  return r;
}

size_t q8_act_bytes(int64_t M, int64_t K) {
  const int64_t Kp = (K + kQ8Block - 1) / kQ8Block * kQ8Block;
  // q, then (64-byte aligned) the float scales, plus room to align the start.
  return size_t(M * Kp + 64 + M * (Kp / kQ8Block) * 4 + 64);
}

Q8Act q8_act_view(void* scratch, int64_t M, int64_t K) {
  Q8Act a;
  a.Kp = (K + kQ8Block - 1) / kQ8Block * kQ8Block;
  uintptr_t p = (reinterpret_cast<uintptr_t>(scratch) + 63) & ~uintptr_t(63);
  a.q = reinterpret_cast<int8_t*>(p);
  p = (p + uintptr_t(M * a.Kp) + 63) & ~uintptr_t(63);
  a.d = reinterpret_cast<float*>(p);
  return a;
}

size_t linear_scratch_bytes(int64_t M, const Matrix& W) {
  return W.type == WeightType::q8_0 ? q8_act_bytes(M, W.cols) : 0;
}

void q8_quantize_rows_generic(const float* x, int64_t M, int64_t ldx, int64_t K, const Q8Act& a) {
  const int64_t nb = a.Kp / kQ8Block;
  for (int64_t m = 0; m < M; m++) {
    const float* xr = x + m * ldx;
    int8_t* q = a.q + m * a.Kp;
    for (int64_t b = 0; b < nb; b++) {
      float amax = 0.0f;
      for (int j = 0; j < kQ8Block; j++) {
        const int64_t i = b * kQ8Block + j;
        if (i < K) amax = std::max(amax, std::fabs(xr[i]));
      }
      const float d = amax / 127.0f;
      const float id = d > 0.0f ? 1.0f / d : 0.0f;
      for (int j = 0; j < kQ8Block; j++) {
        const int64_t i = b * kQ8Block + j;
        // Round half away from zero, in float (the SIMD quantizers do exactly this). |v| <= 127
        // but for a NaN (which amax passed over): 0, not a NaN converted to an integer.
        const float v = i < K ? xr[i] * id : 0.0f;
        const float r = std::fabs(v) + 0.5f;
        q[i] = int8_t(r < 128.0f ? int32_t(r) * (v < 0.0f ? -1 : 1) : 0);
      }
      a.d[m * nb + b] = d;
    }
  }
}

void encode_f16(const float* x, int64_t n, uint16_t* out) {
  for (int64_t i = 0; i < n; i++) out[i] = fp32_to_fp16_bits(x[i]);
}

void encode_q8_0(const float* x, int64_t n, void* out) {
  static_assert(kQ8_0BlockValues == kQ8Block && kQ8_0BlockBytes == sizeof(BlockQ8_0), "Q8_0 layout");
  BlockQ8_0* blocks = static_cast<BlockQ8_0*>(out);
  for (int64_t b = 0; b < n / kQ8Block; b++) {
    const float* xb = x + b * kQ8Block;
    float amax = 0.0f;
    bool finite = true;
    for (int j = 0; j < kQ8Block; j++) {
      amax = std::max(amax, std::fabs(xb[j]));
      finite = finite && std::isfinite(xb[j]);
    }
    // A block with a NaN or infinity (a damaged checkpoint) keeps it as f32 would: its scale
    // is NaN, so every product with it is; its values are 0.
    const float d = finite ? amax / 127.0f : NAN;
    const float id = finite && d > 0.0f ? 1.0f / d : 0.0f;
    blocks[b].d = fp32_to_fp16_bits(d);
    for (int j = 0; j < kQ8Block; j++) blocks[b].qs[j] = int8_t(finite ? std::round(xb[j] * id) : 0.0f);
  }
}

void q8_quantize_planes_generic(const float* x, int64_t plane, int64_t n_pix, int nbc, bool relu,
                                BlockQ8_0* out) {
  float v[kQ8Block], d;
  int8_t q[kQ8Block];
  const Q8Act a{q, &d, kQ8Block};
  for (int64_t p = 0; p < n_pix; p++)
    for (int b = 0; b < nbc; b++) {
      for (int c = 0; c < kQ8Block; c++) {
        const float xc = x[(int64_t(b) * kQ8Block + c) * plane + p];
        v[c] = relu ? (xc > 0.0f ? xc : 0.0f) : xc;
      }
      q8_quantize_rows_generic(v, 1, 0, kQ8Block, a);
      BlockQ8_0& o = out[p * nbc + b];
      o.d = fp32_to_fp16_bits(d);
      std::memcpy(o.qs, q, kQ8Block);
    }
}

void q8_act_from_blocks_generic(const BlockQ8_0* w, int64_t M, int64_t nbk, const Q8Act& a) {
  for (int64_t m = 0; m < M; m++)
    for (int64_t b = 0; b < nbk; b++) {
      a.d[m * nbk + b] = fp16_bits_to_fp32(w[m * nbk + b].d);
      std::memcpy(a.q + m * a.Kp + b * kQ8Block, w[m * nbk + b].qs, kQ8Block);
    }
}

void q8_gemm_generic(const Q8Act& a, int64_t M, const Q8Rows& w, const Epi& e, bool load_c,
                     float* c, int64_t ldc) {
  const int64_t N = w.n, nb = w.nbk;
#pragma omp parallel for schedule(static) num_threads(threads_for(double(M) * N * nb * kQ8Block))
  for (int64_t n = 0; n < N; n++) {
    const BlockQ8_0* seg[kQ8MaxSegs];
    w.row(w, n, seg);
    for (int64_t m = 0; m < M; m++) {
      const int8_t* q = a.q + m * a.Kp;
      const float* d = a.d + m * (a.Kp / kQ8Block);
      float acc = 0.0f;
      for (int64_t b = 0; b < nb; b++) {
        const BlockQ8_0& wb = seg[b / w.run][b % w.run];
        int32_t s = 0;
        for (int j = 0; j < kQ8Block; j++) s += int32_t(q[b * kQ8Block + j]) * int32_t(wb.qs[j]);
        acc += float(s) * (d[b] * fp16_bits_to_fp32(wb.d));
      }
      float& y = c[m * ldc + n];
      y = e.apply(load_c ? y + acc : acc, m, n);
    }
  }
}

void layernorm_q8_generic(const float* x, int64_t rows, int64_t ldx, int64_t C, const float* w,
                          const float* b, float eps, const float* mod_scale, const float* mod_shift,
                          const Q8Act& a) {
  const int64_t nbk = a.Kp / kQ8Block;
#pragma omp parallel for schedule(static) num_threads(threads_for(double(rows) * C * 8))
  for (int64_t r = 0; r < rows; r++) {
    float row[kLayerNormQ8MaxC];
    layernorm_row_generic(x + r * ldx, C, w, b, eps, mod_scale, mod_shift, row);
    q8_quantize_rows_generic(row, 1, C, C, Q8Act{a.q + r * a.Kp, a.d + r * nbk, a.Kp});
  }
}

void q8_linear_generic(const Q8Act& a, int64_t M, const Matrix& W, const float* bias, float* y,
                       int64_t ldy, Epilogue ep) {
  q8_gemm_generic(a, M, q8_rows_of(W), Epi::of_linear(bias, ep), ep == Epilogue::residual, y, ldy);
}

}  // namespace kernels
}  // namespace mut3r
