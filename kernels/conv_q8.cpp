// conv2d() with Q8_0 weights: the int8 path of linear() over rows gathered per tap.
//
// The weight is tap-major ([Cout][ky][kx][Cin], Cin a multiple of 32), so a Q8_0 block is 32
// input channels at one tap, and the quantized row of an output pixel is made of whole
// quantized input pixels: the input is quantized once per pixel (not once per tap: a 3x3
// convolution would quantize every value nine times), then each chunk of output pixels
// copies the pixels under its taps (zero blocks, scale 0, in the padding), multiplies them
// with the active variant's int8 GEMM into [pixels, Cout], and stores that transposed into
// the channel planes with the ReLU and residual. The variant's own quantizer writes the
// rows, in its representation (the VNNI paths keep q + 128).
#include <algorithm>
#include <cstring>

#include "kernels.h"
#include "kernels_internal.h"

namespace mut3r {
namespace kernels {
namespace {

constexpr int64_t kChunkPixels = 1024;  // output pixels per GEMM call
constexpr int64_t kQuantPixels = 16;   // input pixels transposed and quantized at a time

size_t align64(size_t n) { return (n + 63) / 64 * 64; }

// Scratch: the quantized input [in pixels][Cin] (+ scales), the gathered rows of one chunk
// [chunk][k*k*Cin] (+ scales), the chunk's GEMM output [chunk][Cout], and per thread the
// transposition buffer [kQuantPixels][Cin] of the quantizer.
struct Plan {
  int64_t in_pix, K, chunk;
  size_t in_bytes, rows_bytes, y_bytes, tr_bytes;
  size_t total() const { return in_bytes + rows_bytes + y_bytes + tr_bytes; }
};

Plan plan_of(const Conv2dArgs& a) {
  Plan p;
  p.in_pix = int64_t(a.h_in) * a.w_in;
  p.K = int64_t(a.k) * a.k * a.c_in;
  p.chunk = std::min<int64_t>(kChunkPixels, int64_t(a.h_out) * a.w_out);
  p.in_bytes = align64(q8_act_bytes(p.in_pix, a.c_in));
  p.rows_bytes = align64(q8_act_bytes(p.chunk, p.K));
  p.y_bytes = align64(size_t(p.chunk) * size_t(a.c_out) * sizeof(float));
  p.tr_bytes = align64(size_t(kQuantPixels) * size_t(a.c_in) * sizeof(float)) * size_t(max_threads());
  return p;
}

bool int8_path_applies(const Conv2dArgs& a) {
  return a.weight.type == WeightType::q8_0 && a.c_in > 0 && a.c_in % kQ8Block == 0 &&
         a.k > 0 && a.weight.rows == a.c_out && a.weight.cols == int64_t(a.k) * a.k * a.c_in &&
         a.h_in > 0 && a.w_in > 0 && a.h_out > 0 && a.w_out > 0 && a.c_out > 0;
}

void conv2d_q8(const Conv2dArgs& a, const IsaTable& isa) {
  const Plan p = plan_of(a);
  const int Cin = a.c_in, k = a.k, s = a.stride, nbc = Cin / kQ8Block;
  const int64_t HWo = int64_t(a.h_out) * a.w_out;
  const int64_t in_plane = a.in_plane ? a.in_plane : p.in_pix;
  const int64_t out_plane = a.out_plane ? a.out_plane : HWo;
  const int row_shift = a.out_row0 * s - a.in_row0;  // output row y -> band row y*s + shift
  uint8_t* base = static_cast<uint8_t*>(a.scratch);
  const Q8Act qin = q8_act_view(base, p.in_pix, Cin);
  uint8_t* rows_mem = base + p.in_bytes;
  float* y = reinterpret_cast<float*>(rows_mem + p.rows_bytes);
  float* tr_all = reinterpret_cast<float*>(rows_mem + p.rows_bytes + p.y_bytes);
  const size_t tr_stride = p.tr_bytes / size_t(max_threads()) / sizeof(float);

  // 1. Each input pixel's channels to Q8_0 blocks (ReLU first if asked).
  const int64_t nq = (p.in_pix + kQuantPixels - 1) / kQuantPixels;
#pragma omp parallel num_threads(threads_for(double(p.in_pix) * Cin * 8))
  {
    float* tr = tr_all + size_t(team_id()) * tr_stride;
#pragma omp for schedule(static)
    for (int64_t g = 0; g < nq; g++) {
      const int64_t p0 = g * kQuantPixels, np = std::min(kQuantPixels, p.in_pix - p0);
      for (int ci = 0; ci < Cin; ci++) {
        const float* src = a.in + int64_t(ci) * in_plane + p0;
        for (int64_t i = 0; i < np; i++)
          tr[i * Cin + ci] = a.relu_input ? std::max(src[i], 0.0f) : src[i];
      }
      Q8Act dst = qin;
      dst.q += p0 * Cin;
      dst.d += p0 * nbc;
      isa.q8_quantize(tr, np, Cin, dst);
    }
  }

  // 2. Chunks of output pixels: gather, multiply, store transposed.
  for (int64_t c0 = 0; c0 < HWo; c0 += p.chunk) {
    const int64_t nc = std::min(p.chunk, HWo - c0);
    const Q8Act rows = q8_act_view(rows_mem, nc, p.K);
    const int64_t rb = p.K / kQ8Block;  // blocks per gathered row
#pragma omp parallel for schedule(static) num_threads(threads_for(double(nc) * p.K * 4))
    for (int64_t i = 0; i < nc; i++) {
      const int64_t pix = c0 + i;
      const int oy = int(pix / a.w_out), ox = int(pix % a.w_out);
      int8_t* q = rows.q + i * rows.Kp;
      float* d = rows.d + i * rb;
      for (int ky = 0; ky < k; ky++) {
        const int iy = oy * s + row_shift - a.pad + ky;
        for (int kx = 0; kx < k; kx++) {
          const int ix = ox * s - a.pad + kx;
          const int tap = ky * k + kx;
          if (iy < 0 || iy >= a.h_in || ix < 0 || ix >= a.w_in) {
            std::memset(q + int64_t(tap) * Cin, 0, size_t(Cin));
            for (int b = 0; b < nbc; b++) d[tap * nbc + b] = 0.0f;
            continue;
          }
          const int64_t src = int64_t(iy) * a.w_in + ix;
          std::memcpy(q + int64_t(tap) * Cin, qin.q + src * Cin, size_t(Cin));
          std::memcpy(d + tap * nbc, qin.d + src * nbc, sizeof(float) * size_t(nbc));
        }
      }
    }
    isa.q8_linear_quantized(rows, nc, a.weight, a.bias, y, a.c_out, Epilogue::none);
#pragma omp parallel for schedule(static) num_threads(threads_for(double(nc) * a.c_out * 4))
    for (int co = 0; co < a.c_out; co++) {
      float* out = a.out + int64_t(co) * out_plane + c0;
      const float* res = a.residual ? a.residual + int64_t(co) * HWo + c0 : nullptr;
      for (int64_t i = 0; i < nc; i++) {
        float v = y[i * a.c_out + co];
        if (a.relu_output) v = std::max(v, 0.0f);
        if (res) v += res[i];
        out[i] = v;
      }
    }
  }
}

}  // namespace

size_t conv2d_scratch_bytes(const Conv2dArgs& a) {
  return int8_path_applies(a) ? plan_of(a).total() + 64 : 0;
}

void conv2d(const Conv2dArgs& a) {
  if (a.scratch && int8_path_applies(a)) return conv2d_q8(a, active_isa());
  active_isa().conv2d(a);
}

}  // namespace kernels
}  // namespace mut3r
