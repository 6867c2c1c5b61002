// conv2d(), conv_transpose_k_eq_s(), upsample2x_bilinear_ac(): scalar references on [C, H, W].
#include <algorithm>
#include <cmath>

#include "kernels.h"
#include "kernels_internal.h"

namespace mut3r {
namespace kernels {

void conv2d_generic(const Conv2dArgs& a) {
  const int k = a.k, KK = k * k;
  const int64_t HWo = int64_t(a.h_out) * a.w_out;
  const int64_t row_len = int64_t(a.c_in) * KK;
  const int64_t in_plane = a.in_plane ? a.in_plane : int64_t(a.h_in) * a.w_in;
  const int64_t out_plane = a.out_plane ? a.out_plane : HWo;
  const int row_shift = a.out_row0 * a.stride - a.in_row0;  // output row y -> band row y*s + shift
#pragma omp parallel for schedule(static) num_threads(threads_for(double(a.c_out) * HWo * row_len))
  for (int co = 0; co < a.c_out; co++) {
    // f32 weights are read in place; f16 / q8_0 (tap-major) are converted per tap.
    const float* wr = a.weight.type == WeightType::f32
                          ? static_cast<const float*>(a.weight.data) + int64_t(co) * row_len
                          : nullptr;
    float* out = a.out + int64_t(co) * out_plane;
    const float b = a.bias ? a.bias[co] : 0.0f;
    for (int64_t i = 0; i < HWo; i++) out[i] = 0.0f;
    for (int ci = 0; ci < a.c_in; ci++) {
      const float* in = a.in + int64_t(ci) * in_plane;
      for (int ky = 0; ky < k; ky++) {
        for (int kx = 0; kx < k; kx++) {
          float w;
          if (wr) {
            w = wr[ci * KK + ky * k + kx];
          } else {
            if (a.weight.type == WeightType::f16) {
              const int64_t idx = int64_t(co) * row_len + ci * KK + ky * k + kx;
              w = fp16_bits_to_fp32(static_cast<const uint16_t*>(a.weight.data)[idx]);
            } else {  // q8_0: tap-major rows
              const int64_t idx = int64_t(co) * row_len + int64_t(ky * k + kx) * a.c_in + ci;
              const BlockQ8_0* blk = static_cast<const BlockQ8_0*>(a.weight.data) + idx / kQ8Block;
              w = fp16_bits_to_fp32(blk->d) * float(blk->qs[idx % kQ8Block]);
            }
          }
          for (int y = 0; y < a.h_out; y++) {
            const int iy = y * a.stride + row_shift - a.pad + ky;
            if (iy < 0 || iy >= a.h_in) continue;
            const float* inr = in + int64_t(iy) * a.w_in;
            float* outr = out + int64_t(y) * a.w_out;
            for (int x = 0; x < a.w_out; x++) {
              const int ix = x * a.stride - a.pad + kx;
              if (ix < 0 || ix >= a.w_in) continue;
              float v = inr[ix];
              if (a.relu_input) v = std::max(v, 0.0f);
              outr[x] += w * v;
            }
          }
        }
      }
    }
    for (int64_t i = 0; i < HWo; i++) {
      float v = out[i] + b;
      if (a.relu_output) v = std::max(v, 0.0f);
      if (a.residual) v += a.residual[int64_t(co) * HWo + i];
      out[i] = v;
    }
  }
}

void conv_transpose_k_eq_s_generic(const float* in, int c_in, int h, int w, const float* weight,
                                   const float* bias, int c_out, int k, float* out) {
  const int Ho = h * k, Wo = w * k;
#pragma omp parallel for schedule(static) num_threads(threads_for(double(c_out) * Ho * Wo * c_in))
  for (int co = 0; co < c_out; co++) {
    float* o = out + int64_t(co) * Ho * Wo;
    for (int y = 0; y < h; y++) {
      for (int x = 0; x < w; x++) {
        for (int i = 0; i < k; i++) {
          for (int j = 0; j < k; j++) {
            float acc = 0.0f;
            for (int ci = 0; ci < c_in; ci++)
              acc += in[(int64_t(ci) * h + y) * w + x] * weight[((int64_t(ci) * c_out + co) * k + i) * k + j];
            o[int64_t(y * k + i) * Wo + x * k + j] = acc + (bias ? bias[co] : 0.0f);
          }
        }
      }
    }
  }
}

namespace {

// Output row oy of the x2 upsampling of an h-row map (align_corners=True) blends input rows
// y0 and y1 with weights 1 - l1 and l1.
struct SourceRow {
  int y0, y1;
  float l1;
};
SourceRow source_row(int h, int oy) {
  const int Ho = 2 * h;
  const float sy = Ho > 1 ? float(h - 1) / float(Ho - 1) : 0.0f;
  const float fy = sy * float(oy);
  const int y0 = std::min(int(fy), h - 1);
  return {y0, std::min(y0 + 1, h - 1), fy - float(y0)};
}

}  // namespace

void upsample2x_ac_input_rows(int h, int out_row0, int out_row1, int* lo, int* hi) {
  if (out_row1 <= out_row0) {
    *lo = *hi = 0;
    return;
  }
  *lo = source_row(h, out_row0).y0;  // rows only move down as oy grows
  *hi = source_row(h, out_row1 - 1).y1 + 1;
}

void upsample2x_bilinear_ac_generic(const Upsample2xArgs& a) {
  const int C = a.C, h = a.h, w = a.w, Wo = 2 * w;
  const int r0 = a.out_row0, r1 = a.out_row1 < 0 ? 2 * h : a.out_row1;
  const int64_t in_plane = a.in_plane ? a.in_plane : int64_t(h) * w;
  const int64_t out_plane = a.out_plane ? a.out_plane : int64_t(r1 - r0) * Wo;
  const float sx = Wo > 1 ? float(w - 1) / float(Wo - 1) : 0.0f;
#pragma omp parallel for schedule(static) num_threads(threads_for(double(C) * (r1 - r0) * Wo * 4))
  for (int c = 0; c < C; c++) {
    const float* ip = a.in + int64_t(c) * in_plane;
    float* op = a.out + int64_t(c) * out_plane;
    for (int oy = r0; oy < r1; oy++) {
      const SourceRow sr = source_row(h, oy);
      const float* i0 = ip + int64_t(sr.y0 - a.in_row0) * w;
      const float* i1 = ip + int64_t(sr.y1 - a.in_row0) * w;
      const float ly1 = sr.l1, ly0 = 1.0f - ly1;
      for (int ox = 0; ox < Wo; ox++) {
        const float fx = sx * float(ox);
        const int x0 = std::min(int(fx), w - 1);
        const int x1 = std::min(x0 + 1, w - 1);
        const float lx1 = fx - float(x0), lx0 = 1.0f - lx1;
        op[int64_t(oy - r0) * Wo + ox] =
            ly0 * (lx0 * i0[x0] + lx1 * i0[x1]) + ly1 * (lx0 * i1[x0] + lx1 * i1[x1]);
      }
    }
  }
}

void transpose_generic(const float* src, int64_t rows, int64_t cols, int64_t lds, float* dst,
                       int64_t ldd) {
  for (int64_t r = 0; r < rows; r++)
    for (int64_t c = 0; c < cols; c++) dst[c * ldd + r] = src[r * lds + c];
}

}  // namespace kernels
}  // namespace mut3r
