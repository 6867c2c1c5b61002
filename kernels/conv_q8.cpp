// conv2d() with Q8_0 weights: the int8 path of linear() over the input pixels under each tap.
//
// The weight is tap-major ([Cout][ky][kx][Cin], Cin a multiple of 32), so a Q8_0 block is 32
// input channels at one tap, and the row of an output pixel is made of whole quantized input
// pixels: the input is quantized once per pixel (not once per tap: a 3x3 convolution would
// quantize every value nine times), and the GEMM reads each output pixel's row as one run of
// blocks per tap, straight from the quantized input (a zero block, scale 0, in the padding;
// Q8Rows), so nothing is gathered. The GEMM takes the weights as its activation side and the
// pixels as its weight side, so that it writes [Cout, pixels] straight into the channel planes,
// with the bias, ReLU and residual in its tile epilogue. The active variant's own quantizer,
// weight conversion and GEMM run it.
#include <algorithm>
#include <cstring>

#include "kernels.h"
#include "kernels_internal.h"

namespace mut3r {
namespace kernels {
namespace {

constexpr int64_t kQuantPixels = 256;  // input pixels a thread quantizes at a time

size_t align64(size_t n) { return (n + 63) / 64 * 64; }

// Scratch: the weights as quantized activations [Cout][K] (+ scales), the quantized input
// [in pixels][Cin / 32 blocks] and one pixel of zero blocks (the padding).
struct Plan {
  int64_t in_pix, K;
  size_t w_bytes, in_bytes, zero_bytes;
  size_t total() const { return w_bytes + in_bytes + zero_bytes; }
};

Plan plan_of(const Conv2dArgs& a) {
  Plan p;
  p.in_pix = int64_t(a.h_in) * a.w_in;
  p.K = int64_t(a.k) * a.k * a.c_in;
  p.w_bytes = align64(q8_act_bytes(a.c_out, p.K));
  p.in_bytes = align64(size_t(p.in_pix) * size_t(a.c_in / kQ8Block) * sizeof(BlockQ8_0));
  p.zero_bytes = align64(size_t(a.c_in / kQ8Block) * sizeof(BlockQ8_0));
  return p;
}

// Row r of the GEMM's weight side (output pixel r of the band): per tap, the quantized input
// pixel under it, or the zero blocks outside the input.
struct PixelRows {
  const BlockQ8_0* qin;
  const BlockQ8_0* zero;
  int k, s, pad, row_shift, w_out, h_in, w_in, nbc;
  static void row(const Q8Rows& w, int64_t r, const BlockQ8_0** seg) {
    const PixelRows& p = *static_cast<const PixelRows*>(w.user);
    const int oy = int(r / p.w_out), ox = int(r % p.w_out);
    for (int ky = 0; ky < p.k; ky++) {
      const int iy = oy * p.s + p.row_shift - p.pad + ky;
      for (int kx = 0; kx < p.k; kx++) {
        const int ix = ox * p.s - p.pad + kx;
        seg[ky * p.k + kx] = iy < 0 || iy >= p.h_in || ix < 0 || ix >= p.w_in
                                 ? p.zero
                                 : p.qin + (int64_t(iy) * p.w_in + ix) * p.nbc;
      }
    }
  }
};

}  // namespace

bool conv2d_q8_applies(const Conv2dArgs& a) {
  return a.weight.type == WeightType::q8_0 && a.c_in > 0 && a.c_in % kQ8Block == 0 &&
         a.k > 0 && a.k * a.k <= kQ8MaxSegs && a.weight.rows == a.c_out && a.weight.cols == int64_t(a.k) * a.k * a.c_in &&
         a.h_in > 0 && a.w_in > 0 && a.h_out > 0 && a.w_out > 0 && a.c_out > 0;
}

void conv2d_q8(const Conv2dArgs& a, const IsaTable& isa) {
  const Plan p = plan_of(a);
  const int Cin = a.c_in, k = a.k, s = a.stride, nbc = Cin / kQ8Block;
  const int64_t HWo = int64_t(a.h_out) * a.w_out, nbk = p.K / kQ8Block;
  const int64_t in_plane = a.in_plane ? a.in_plane : p.in_pix;
  const int64_t out_plane = a.out_plane ? a.out_plane : HWo;
  const int row_shift = a.out_row0 * s - a.in_row0;  // output row y -> band row y*s + shift
  uint8_t* base = static_cast<uint8_t*>(a.scratch);
  const Q8Act wa = q8_act_view(base, a.c_out, p.K);
  BlockQ8_0* qin = reinterpret_cast<BlockQ8_0*>(base + p.w_bytes);
  BlockQ8_0* zero = reinterpret_cast<BlockQ8_0*>(base + p.w_bytes + p.in_bytes);
  std::memset(zero, 0, sizeof(BlockQ8_0) * size_t(nbc));

  // 1. The weights as the GEMM's activation side; each input pixel's channels to Q8_0 blocks
  //    (ReLU first if asked).
  const int64_t nq = (p.in_pix + kQuantPixels - 1) / kQuantPixels;
  StealRanges groups;
#pragma omp parallel num_threads(threads_for(double(p.in_pix + a.c_out) * p.K))
  {
    const int t = team_id(), nt = team_size();
    int64_t lo, hi;
    split_range(a.c_out, t, nt, 1, &lo, &hi);
    Q8Act wr = wa;
    wr.q += lo * wa.Kp;
    wr.d += lo * nbk;
    isa.q8_act_from_blocks(static_cast<const BlockQ8_0*>(a.weight.data) + lo * nbk, hi - lo, nbk, wr);
    groups.start_once(nt, nq);
    groups.drain(t, nt, nq, 1, 1, [&](int64_t g0, int64_t g1) {
      const int64_t p0 = g0 * kQuantPixels, np = std::min(g1 * kQuantPixels, p.in_pix) - p0;
      isa.q8_quantize_planes(a.in + p0, in_plane, np, nbc, a.relu_input, qin + p0 * nbc);
    });
  }

  // 2. [Cout, pixels] = weights . (pixels under the taps)^T, into the output planes.
  const PixelRows pr{qin, zero, k, s, a.pad, row_shift, a.w_out, a.h_in, a.w_in, nbc};
  Q8Rows rows;
  rows.n = HWo;
  rows.nbk = nbk;
  rows.segs = k * k;
  rows.run = nbc;
  rows.row = &PixelRows::row;
  rows.user = &pr;
  isa.q8_gemm(wa, a.c_out, rows, Epi::of_conv(a), false, a.out, out_plane);
}

size_t conv2d_scratch_bytes(const Conv2dArgs& a) {
  return conv2d_q8_applies(a) ? plan_of(a).total() + 64 : 0;
}

}  // namespace kernels
}  // namespace mut3r
