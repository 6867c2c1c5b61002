// The int8 path of linear() for Q8_0 weights, templated on a dot-product policy `P` (one per
// ISA: AVX-512 VNNI, AVX-VNNI, AVX2 maddubs, NEON SDOT, NEON widening multiply). Activations
// are quantized on the fly to blocks of 32 (Q8Act, kernels_internal.h); weight rows are packed
// per call into a panel on the stack (NR columns x one K block), 4 consecutive k of a column in
// one 32-bit lane, which is what the 4-way dot-product instructions consume; a single row of
// activations (gemv) reads the weight rows as they are instead.
//
// Policy `P`:
//   VI / VF            integer and float vector types, LANES int32 lanes each
//   MR, NRV, KCB       micro-tile MR rows x NRV vectors (NR = NRV * LANES columns), K block
//                      in Q8 blocks of 32
//   OFFSET             activations stored as q + 128 (u8 x s8 instructions); the panel then
//                      carries -128 * sum(w) per block and column to undo it
//   CVT_BIAS           (OFFSET only, else 0) added to the int32 accumulators' start value so
//                      that tofloat() can be a float subtraction instead of a conversion
//   block_absmax(x, nb, amax)           max |x| of each block of 32 floats
//   quantize_blocks(x, nb, inv, q)      blocks to int8 with inv = 1 / d (q + 128 if OFFSET)
//   TG, transpose_groups(src[TG], ...)  TG columns of a block into the panel, see pack()
//   zero(), load(p), bcast(p), prep(a), dot(acc, prepped, b), tofloat(acc), ...
//   GV_BLOCKS, gv_dot(acc, a, w, s)     gemv(): GV_BLOCKS blocks of one activation row (a, as
//                                       quantized) and of one weight row (w[i].qs) into acc's
//                                       lanes, each block's lanes times its scale s[i]
//
// Included by an isa_*.cpp after simd_body.h; internal linkage like the f32 body.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstring>

#include "kernels_internal.h"

namespace mut3r {
namespace kernels {
namespace {

// P: the dot-product policy; B: the f32 body of the same variant, whose tile epilogue (bias,
// ReLU, GELU, residual) the int8 path applies.
template <class P, class B>
struct Q8Gemm {
  static constexpr int MR = P::MR, NRV = P::NRV, L = P::LANES, NR = NRV * L, KCB = P::KCB;
  static constexpr int kPrefetchBlocks = 32;  // see run()
  using VI = typename P::VI;
  using VF = typename P::VF;
  static_assert(P::OFFSET || P::CVT_BIAS == 0, "the start values live in the OFFSET panel");

  // Panel for columns n0..n0+nc (rows of w) and Q8 blocks b0..b0+nb (columns from nc up to the
  // next multiple of L are zero; the panel's row stride stays NR):
  //   bq[(bb * 8 + g) * NR + j] = bytes 4g..4g+3 of block b0+bb of row n0+j (int32 lanes)
  //   bd[bb * NR + j] = that block's scale
  //   bs[bb * NR + j] = the int32 accumulators' start value (OFFSET only): -128 * sum of the
  //                     block's bytes, plus the policy's CVT_BIAS
  static void pack(const Q8Rows& w, int64_t n0, int nc, int64_t b0, int nb, int32_t* bq, float* bd,
                   int32_t* bs) {
    const int ncp = (nc + L - 1) / L * L;
    alignas(64) uint16_t dh[KCB * NR];  // the scales as stored (fp16), converted at the end
    const BlockQ8_0* seg[P::TG][kQ8MaxSegs];
    const int seg0 = int(b0 / w.run), off0 = int(b0 % w.run);
    int j = 0;
    // Groups of TG rows, each read front to back: a few sequential streams at a time, which
    // the hardware prefetchers follow (one block of every row of the panel in turn is not).
    for (; j + P::TG <= nc; j += P::TG) {
      for (int t = 0; t < P::TG; t++) w.row(w, n0 + j + t, seg[t]);
      int si = seg0, off = off0;
      for (int bb = 0; bb < nb; bb++) {
        const uint8_t* src[P::TG];
        for (int t = 0; t < P::TG; t++) {
          const BlockQ8_0& blk = seg[t][si][off];
          src[t] = reinterpret_cast<const uint8_t*>(blk.qs);
          dh[bb * NR + j + t] = blk.d;
        }
        P::transpose_groups(src, bq + int64_t(bb) * 8 * NR + j, NR, bs + bb * NR + j);
        if (++off == w.run) { off = 0; si++; }
      }
    }
    // The last rows (fewer than TG), then zero columns up to a whole vector.
    for (; j < ncp; j++) {
      if (j < nc) w.row(w, n0 + j, seg[0]);
      int si = seg0, off = off0;
      for (int bb = 0; bb < nb; bb++) {
        const BlockQ8_0* blk = j < nc ? &seg[0][si][off] : nullptr;
        int32_t sum = 0;
        for (int g = 0; g < 8; g++) {
          int32_t v = 0;
          if (blk) {
            std::memcpy(&v, blk->qs + 4 * g, 4);
            for (int i = 0; i < 4; i++) sum += blk->qs[4 * g + i];
          }
          bq[(int64_t(bb) * 8 + g) * NR + j] = v;
        }
        dh[bb * NR + j] = blk ? blk->d : uint16_t(0);
        bs[bb * NR + j] = -128 * sum;
        if (++off == w.run) { off = 0; si++; }
      }
    }
    for (int bb = 0; bb < nb; bb++) {
      P::cvt_f16(dh + bb * NR, ncp, bd + bb * NR);
      if constexpr (P::CVT_BIAS != 0)
        for (j = 0; j < ncp; j++) bs[bb * NR + j] += P::CVT_BIAS;
    }
  }

  // C[R][V * L] (+)= the tile's dot products over nb blocks: V <= NRV vectors of the panel, so
  // a narrow panel at the end of a thread's columns costs only the vectors it has. Inlined into
  // the tile loop: as a call it runs a few percent slower.
  template <int R, int V>
  __attribute__((always_inline)) static inline void ukernel(
      int nb, const int8_t* aq, int64_t ldq, const float* ad, int64_t ldd, const int32_t* bq,
      const float* bd, const int32_t* bs, float* c, int64_t ldc, bool load, const Epi* ep,
      int64_t m0, int64_t n0) {
    VF acc[R][V];
    for (int r = 0; r < R; r++)
      for (int v = 0; v < V; v++) acc[r][v] = load ? P::loadf(c + r * ldc + v * L) : P::zerof();
    for (int bb = 0; bb < nb; bb++) {
      VI s[R][V];
      for (int v = 0; v < V; v++) {
        const VI init = P::OFFSET ? P::load(bs + bb * NR + v * L) : P::zero();
        for (int r = 0; r < R; r++) s[r][v] = init;
      }
      const int32_t* bqb = bq + int64_t(bb) * 8 * NR;
      const int8_t* ab = aq + bb * kQ8Block;
      for (int g = 0; g < 8; g++) {
        typename P::VB b[V];
        for (int v = 0; v < V; v++) b[v] = P::loadb(bqb + g * NR + v * L);
        for (int r = 0; r < R; r++) {
          const auto a = P::prep(P::bcast(ab + r * ldq + 4 * g));
          for (int v = 0; v < V; v++) s[r][v] = P::dot(s[r][v], a, b[v]);
        }
      }
      VF da[R];
      for (int r = 0; r < R; r++) da[r] = P::set1f(ad[r * ldd + bb]);
      for (int v = 0; v < V; v++) {
        const VF dw = P::loadf(bd + bb * NR + v * L);
        for (int r = 0; r < R; r++) acc[r][v] = P::fmaf(P::tofloat(s[r][v]), P::mulf(dw, da[r]), acc[r][v]);
      }
    }
    if (ep && !ep->empty()) {  // the f32 body's epilogue, in registers
      for (int r = 0; r < R; r++)
        for (int v = 0; v < V; v++)
          acc[r][v] = VF(B::epi_vector(typename B::V(acc[r][v]), *ep, m0 + r, n0 + v * L));
    }
    for (int r = 0; r < R; r++)
      for (int v = 0; v < V; v++) P::storef(c + r * ldc + v * L, acc[r][v]);
  }

  // ukernel<rows, nv> through templates: R = rows <= MR, V = nv <= NRV.
  template <int R, int V>
  static void ukernel_upto(int rows, int nv, int nb, const int8_t* aq, int64_t ldq, const float* ad,
                           int64_t ldd, const int32_t* bq, const float* bd, const int32_t* bs,
                           float* c, int64_t ldc, bool load, const Epi* ep, int64_t m0,
                           int64_t n0) {
    if constexpr (V > 1) {
      if (nv < V)
        return ukernel_upto<R, V - 1>(rows, nv, nb, aq, ldq, ad, ldd, bq, bd, bs, c, ldc, load, ep, m0, n0);
    }
    if constexpr (R > 1) {
      if (rows < R)
        return ukernel_upto<R - 1, V>(rows, nv, nb, aq, ldq, ad, ldd, bq, bd, bs, c, ldc, load, ep, m0, n0);
    }
    ukernel<R, V>(nb, aq, ldq, ad, ldd, bq, bd, bs, c, ldc, load, ep, m0, n0);
  }

  // The variant's int8 entries of its IsaTable (its linear() goes through the traits'
  // q8_linear).
  static void install(IsaTable& t) {
    t.peak_int8_gops = &peak;
    t.q8_quantize_planes = &quantize_planes;
    t.q8_act_from_blocks = &act_from_blocks;
    t.q8_gemm = &gemm;
    t.layernorm_q8 = &layernorm_quantize;
  }

  // Register-resident loop of the policy's dot-product instruction: GOP/s (2 per int8 MAC).
  static double peak(int threads) {
    constexpr int NA = 12;
    const int64_t iters = 100000000 / L / 64 * 64;
    double best = 0;
    for (int rep = 0; rep < 3; rep++) {
      const double t0 = peak_clock();
      int32_t sink = 0;
#pragma omp parallel num_threads(threads) reduction(+ : sink)
      {
        alignas(64) int32_t init[64] = {0};
        alignas(64) int8_t ab[4] = {1, 2, 3, 4};
        VI acc[NA];
        for (int i = 0; i < NA; i++) acc[i] = P::zero();
        typename P::VB b = P::loadb(init);
        const auto a = P::prep(P::bcast(ab));
        // Steps of 8 unrolled: as a loop, GCC 12 moves the vpdpbusd accumulators between
        // registers on every step (60% of the rate), while the f32 loop's FMAs are unaffected.
        for (int64_t it = 0; it < iters; it += 8) {
#pragma GCC unroll 8
          for (int u = 0; u < 8; u++)
            for (int i = 0; i < NA; i++) acc[i] = P::dot(acc[i], a, b);
          peak_keep(b);
        }
        alignas(64) float out[64];
        VF f = P::zerof();
        for (int i = 0; i < NA; i++) f = P::fmaf(P::tofloat(acc[i]), P::set1f(1.0f), f);
        P::storef(out, f);
        sink += int32_t(out[0]);
      }
      const double t = peak_clock() - t0;
      best = std::max(best, double(iters) * NA * L * 4 * 2 * threads / t * 1e-9 + 0 * sink);
    }
    return best;
  }

  // The blocks' scales from their max |x|: d = amax / 127 and 1 / d (0 for an all-zero
  // block), for n blocks at once in a loop the compiler vectorizes where it can (two divisions
  // in a chain per block would bound the quantizer otherwise). d may be amax itself.
  static void block_scales(const float* amax, int n, float* d, float* inv) {
    for (int i = 0; i < n; i++) {
      const float di = amax[i] / 127.0f;
      d[i] = di;
      inv[i] = di > 0.0f ? 1.0f / di : 0.0f;
    }
  }

  // One row of nbk blocks to Q8, bit-identical to q8_quantize_rows_generic. The policy finds
  // each block's max |x| and rounds.
  static void quantize_row(const float* x, int64_t nbk, int8_t* q, float* d) {
    constexpr int CH = 64;
    alignas(64) float amax[CH], inv[CH];
    for (int64_t b0 = 0; b0 < nbk; b0 += CH) {
      const int nb = int(std::min<int64_t>(CH, nbk - b0));
      P::block_absmax(x + b0 * kQ8Block, nb, amax);
      block_scales(amax, nb, d + b0, inv);
      P::quantize_blocks(x + b0 * kQ8Block, nb, inv, q + b0 * kQ8Block);
    }
  }

  // y = epilogue(x W^T + b): quantize x into scratch, then the panel GEMM, in one parallel
  // region (the team quantizes its rows, waits, then multiplies). x null: scratch already holds
  // the quantized rows (layernorm_quantize).
  static void linear(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                     float* y, int64_t ldy, Epilogue ep, void* scratch) {
    if (W.cols % kQ8Block != 0) return linear_generic(x, M, ldx, W, bias, y, ldy, ep, scratch);
    if (M == 1) return gemv(x, q8_act_view(scratch, 1, W.cols), W, bias, ep, y);
    run(x, M, ldx, q8_act_view(scratch, M, W.cols), q8_rows_of(W), Epi::of_linear(bias, ep),
        ep == Epilogue::residual, y, ldy);
  }

  // M = 1 (the pose retriever's token): dot products straight from the Q8_0 weight rows,
  // read once, instead of panels, whose packing costs several times the products of one row
  // (from two rows on, the panels' reuse wins again). The same quantizer; the sums are kept per
  // lane (4 bytes) in float and added at the end, so they may differ from the GEMM's by
  // rounding.
  static void gemv(const float* x, const Q8Act& qa, const Matrix& W, const float* bias,
                   Epilogue ep, float* y) {
    const int64_t N = W.rows, nbk = W.cols / kQ8Block;
    if (x) quantize_row(x, nbk, qa.q, qa.d);
    const Epi e = Epi::of_linear(bias, ep);
    const BlockQ8_0* w = static_cast<const BlockQ8_0*>(W.data);
    constexpr int G = P::GV_BLOCKS, CH = 64;  // blocks per gv_dot; blocks whose scales convert together
    static_assert(CH % G == 0 && CH % 16 == 0, "chunks of whole gv_dot steps and cvt_f16 runs");
#pragma omp parallel num_threads(threads_for(double(N) * W.cols / 4))
    {
      int64_t lo, hi;
      split_range(N, team_id(), team_size(), 1, &lo, &hi);
      alignas(64) uint16_t dh[CH];
      alignas(64) float dw[CH], sc[CH];
      for (int64_t n = lo; n < hi; n++) {
        const BlockQ8_0* wr = w + n * nbk;
        VF acc = P::zerof();
        for (int64_t c0 = 0; c0 < nbk; c0 += CH) {
          const int nc = int(std::min<int64_t>(CH, nbk - c0)), ncv = (nc + 15) / 16 * 16;
          const int nfull = nc / G * G;  // whole gv_dot steps; then a short one if nc is odd
          for (int i = 0; i < ncv; i++) dh[i] = i < nc ? wr[c0 + i].d : uint16_t(0);
          P::cvt_f16(dh, ncv, dw);
          const float* da = qa.d + c0;
          for (int i = 0; i < nc; i++) sc[i] = dw[i] * da[i];
          const int8_t* a = qa.q + c0 * kQ8Block;
          for (int i = 0; i < nfull; i += G) acc = P::gv_dot(acc, a + i * kQ8Block, wr + c0 + i, sc + i);
          if (nfull < nc) {  // the last blocks, with zero weights and scales after them
            BlockQ8_0 tw[G] = {};
            alignas(64) int8_t ta[G * kQ8Block] = {};
            float ts[G] = {};
            for (int g = 0; g < nc - nfull; g++) {
              tw[g] = wr[c0 + nfull + g];
              ts[g] = sc[nfull + g];
            }
            std::memcpy(ta, a + nfull * kQ8Block, size_t(nc - nfull) * kQ8Block);
            acc = P::gv_dot(acc, ta, tw, ts);
          }
        }
        alignas(64) float lanes[L];
        P::storef(lanes, acc);
        float v = 0.0f;
        for (int l = 0; l < L; l++) v += lanes[l];
        y[n] = e.apply(ep == Epilogue::residual ? y[n] + v : v, 0, n);
      }
    }
  }

  // IsaTable::layernorm_q8: each row normalised by the f32 body's layernorm_row into a local
  // row, then quantized by quantize_row, as linear() would quantize layernorm()'s output.
  static void layernorm_quantize(const float* x, int64_t rows, int64_t ldx, int64_t C,
                                 const float* w, const float* b, float eps, const float* ms,
                                 const float* mh, const Q8Act& a) {
    const int64_t nbk = C / kQ8Block;
#pragma omp parallel for schedule(static) num_threads(threads_for(double(rows) * C * 8))
    for (int64_t r = 0; r < rows; r++) {
      alignas(64) float row[kLayerNormQ8MaxC];
      B::layernorm_row(x + r * ldx, C, w, b, eps, ms, mh, row);
      quantize_row(row, nbk, a.q + r * a.Kp, a.d + r * nbk);
    }
  }

  // The pieces the convolution uses (IsaTable::q8_quantize_planes, q8_act_from_blocks,
  // q8_gemm). quantize_planes (one thread): pixels 0 .. n_pix of nbc * 32 channel planes
  // (channel c of pixel p at x[c * plane + p]), ReLU first if asked, to a row of nbc Q8_0 blocks
  // per pixel (out[p * nbc + b]), with this policy's quantizer (the same q and scale as an
  // activation row; the scale then stored as fp16). A block's max |x| is a vertical max over
  // its 32 channel rows, read once each, G pixels (whole cache lines) at a time, into a local
  // copy that is transposed there: the planes' stride is often a multiple of 4 KiB, and
  // reading them twice, or a line in two halves, misses the cache each time.
  static void quantize_planes(const float* x, int64_t plane, int64_t n_pix, int nbc, bool relu,
                              BlockQ8_0* out) {
    using V = typename B::V;
    constexpr int W = B::W, G = 128, NV = G / W;
    static_assert(G % W == 0 && G % B::TT == 0 && kQ8Block % B::TT == 0, "whole vectors and tiles");
    alignas(64) float xs[kQ8Block][G];  // [channel][pixel]
    alignas(64) float xt[G][kQ8Block];  // [pixel][channel]
    alignas(64) float d[G], inv[G];
    alignas(64) int8_t q[G * kQ8Block];
    const V zero(0.0f);
    for (int64_t p0 = 0; p0 < n_pix; p0 += G) {
      const int np = int(std::min<int64_t>(G, n_pix - p0));
      for (int b = 0; b < nbc; b++) {
        const float* xb = x + int64_t(b) * kQ8Block * plane + p0;
        V m[NV];
        for (int v = 0; v < NV; v++) m[v] = zero;
        for (int c = 0; c < kQ8Block; c++) {
          const float* xc = xb + int64_t(c) * plane;
          if (np < G) {  // last group: the pixels there are, then zeros
            for (int i = 0; i < G; i++) xs[c][i] = i < np ? xc[i] : 0.0f;
            xc = xs[c];
          }
          for (int v = 0; v < NV; v++) {
            V t = V::load_unaligned(xc + v * W);
            if (relu) t = xsimd::select(t > zero, t, zero);
            t.store_aligned(&xs[c][v * W]);
            m[v] = xsimd::max(m[v], xsimd::abs(t));
          }
        }
        for (int v = 0; v < NV; v++) m[v].store_aligned(d + v * W);
        block_scales(d, G, d, inv);
        for (int r = 0; r < kQ8Block; r += B::TT)
          for (int c = 0; c < G; c += B::TT) B::Traits::transpose_f32(&xs[r][c], G, &xt[c][r], kQ8Block);
        P::quantize_blocks(&xt[0][0], np, inv, q);
        for (int i = 0; i < np; i++) {
          BlockQ8_0& o = out[(p0 + i) * nbc + b];
          o.d = fp32_to_fp16_bits(d[i]);
          for (int j = 0; j < kQ8Block; j++)
            o.qs[j] = int8_t(P::OFFSET ? q[i * kQ8Block + j] ^ 0x80 : q[i * kQ8Block + j]);
        }
      }
    }
  }
  // act_from_blocks (one thread): Q8_0 rows as quantized activations, in this policy's
  // representation.
  static void act_from_blocks(const BlockQ8_0* w, int64_t M, int64_t nbk, const Q8Act& a) {
    for (int64_t m = 0; m < M; m++)
      for (int64_t b = 0; b < nbk; b++) {
        const BlockQ8_0& blk = w[m * nbk + b];
        a.d[m * nbk + b] = fp16_bits_to_fp32(blk.d);
        int8_t* q = a.q + m * a.Kp + b * kQ8Block;
        for (int j = 0; j < kQ8Block; j++) q[j] = int8_t(P::OFFSET ? blk.qs[j] ^ 0x80 : blk.qs[j]);
      }
  }
  // C = epilogue(a . w^T), from C's contents if load_c.
  static void gemm(const Q8Act& a, int64_t M, const Q8Rows& w, const Epi& e, bool load_c, float* c,
                   int64_t ldc) {
    run(nullptr, M, 0, a, w, e, load_c, c, ldc);
  }

  // x null: qa already holds the quantized rows. A plain matrix w (a linear layer's weights,
  // which do not stay in cache from one call to the next) is prefetched: each panel's row
  // tiles also fetch the next panel's bytes, a slice each; without that, pack() waits on them
  // (bench_kernels' "cold W" column). Not for the convolution, whose rows are its input
  // pixels, already in cache.
  static void run(const float* x, int64_t M, int64_t ldx, const Q8Act& qa, const Q8Rows& w,
                  const Epi& e, bool load_c, float* y, int64_t ldy) {
    const int64_t N = w.n, nbk = w.nbk;
    [[maybe_unused]] const int64_t K = nbk * kQ8Block;  // the thread count's work estimate
    const int64_t np = (N + NR - 1) / NR;
    const int nkb = int((nbk + KCB - 1) / KCB);
    const int kcb = int((nbk + nkb - 1) / nkb);
    StealRanges row_groups;
    StealRanges panels;
#pragma omp parallel num_threads(threads_for(double(M) * N * K / 4))
    {
      const int t = team_id(), nt = team_size();
      // Enough panels: each thread has a contiguous range of them (all rows; the int8
      // convolution's neighbouring pixel panels share input rows) and takes from the back of
      // the others' when its own is done.
      const bool shared = np >= int64_t(kMinUnitsPerThread) * nt;
      // (start() before the quantizer's barrier, which then serves both, and drain() after.)
      if (shared) panels.start(t, nt, np);
      if (x) {  // rows in groups of 8, a contiguous range of them per thread
        const int64_t groups = (M + 7) / 8;
        row_groups.start_once(nt, groups);
        row_groups.drain(t, nt, groups, 4, 1, [&](int64_t lo, int64_t hi) {
          for (int64_t m = lo * 8; m < std::min(M, hi * 8); m++)
            quantize_row(x + m * ldx, nbk, qa.q + m * qa.Kp, qa.d + m * nbk);
        });
      }
      if (x || shared) {
#pragma omp barrier
      }
      alignas(64) int32_t bq[KCB * 8 * NR];
      alignas(64) float bd[KCB * NR];
      alignas(64) int32_t bs[KCB * NR];
      alignas(64) float tmp[MR * NR];
      // Columns n_lo..n_hi (panels of NR) times rows m_lo..m_hi, every K block of each panel in
      // turn (the order in which each C value sums its blocks is the same whoever runs it).
      // Prefetches reach columns up to pf_hi: the next panel a thread takes is usually the
      // one after its current one.
      auto tiles = [&](int64_t n_lo, int64_t n_hi, int64_t m_lo, int64_t m_hi, int64_t pf_hi) {
        for (int64_t n0 = n_lo; n0 < n_hi; n0 += NR) {
          const int nc = int(std::min<int64_t>(NR, n_hi - n0));
          const int nv = (nc + L - 1) / L;
          for (int kb = 0; kb < nkb; kb++) {
            const int64_t b0 = int64_t(kb) * kcb;
            const int nb = int(std::min<int64_t>(kcb, nbk - b0));
            const bool load = kb > 0 || load_c, last = kb == nkb - 1;
            pack(w, n0, nc, b0, nb, bq, bd, bs);
            // What pack() reads next (this panel's next K block, or the next panel's first):
            // its rows' segments of pnb blocks (one range where they are whole rows), in lines
            // spread evenly over the row tiles (all at once is slower). Only segments of up
            // to kPrefetchBlocks blocks: on longer ones the hardware prefetchers keep up, and
            // the extra lines in L2 cost (bench_kernels' cold W column, K = 3072 / 4096).
            const int64_t pn0 = kb + 1 < nkb ? n0 : n0 + NR, pb0 = kb + 1 < nkb ? b0 + kcb : 0;
            const int pnb = int(std::min<int64_t>(kcb, nbk - pb0));
            const int64_t pnr = std::clamp<int64_t>(pf_hi - pn0, 0, NR);
            uintptr_t pf = 0;  // the first segment (an address: the last line may pass the end)
            int64_t pf_segs = 0, pf_seg_lines = 0;
            if (w.matrix && pnb <= kPrefetchBlocks && pnr > 0) {
              pf = reinterpret_cast<uintptr_t>(w.matrix + pn0 * nbk + pb0);
              pf_segs = pnb == nbk ? 1 : pnr;
              // + 1: a segment need not start on a line
              pf_seg_lines = (int64_t(sizeof(BlockQ8_0)) * pnb * (pnb == nbk ? pnr : 1) + 63) / 64 + 1;
            }
            const int64_t pf_lines = pf_segs * pf_seg_lines, n_tiles = (m_hi - m_lo + MR - 1) / MR;
            int64_t tile = 0;
            for (int64_t m0 = m_lo; m0 < m_hi; m0 += MR, tile++) {
              if (pf_lines > 0) {
                const int64_t l0 = pf_lines * tile / n_tiles, l1 = pf_lines * (tile + 1) / n_tiles;
                const uintptr_t stride = uintptr_t(nbk) * sizeof(BlockQ8_0);
                uintptr_t seg = uintptr_t(l0 / pf_seg_lines), j = uintptr_t(l0 % pf_seg_lines);
                for (int64_t l = l0; l < l1; l++) {
                  __builtin_prefetch(reinterpret_cast<const void*>(pf + seg * stride + 64 * j), 0, 2);
                  if (++j == uintptr_t(pf_seg_lines)) { j = 0; seg++; }
                }
              }
              const int rows = int(std::min<int64_t>(MR, m_hi - m0));
              const int8_t* aq = qa.q + m0 * qa.Kp + b0 * kQ8Block;
              const float* ad = qa.d + m0 * nbk + b0;
              float* ct = y + m0 * ldy + n0;
              if (nc == nv * L) {
                ukernel_upto<MR, NRV>(rows, nv, nb, aq, qa.Kp, ad, nbk, bq, bd, bs, ct, ldy, load,
                                      last ? &e : nullptr, m0, n0);
              } else {  // the last columns of N, not a whole vector
                if (load)
                  for (int r = 0; r < rows; r++) std::memcpy(tmp + r * NR, ct + r * ldy, sizeof(float) * nc);
                ukernel_upto<MR, NRV>(rows, nv, nb, aq, qa.Kp, ad, nbk, bq, bd, bs, tmp, NR, load, nullptr, 0, 0);
                for (int r = 0; r < rows; r++) std::memcpy(ct + r * ldy, tmp + r * NR, sizeof(float) * nc);
                if (last) B::epilogue(ct, ldy, rows, nc, e, m0, n0);
              }
            }
          }
        }
      };
      if (shared) {
        panels.drain(t, nt, np, 1, 1, [&](int64_t lo, int64_t hi) {
          for (int64_t p = lo; p < hi; p++) tiles(p * NR, std::min(N, p * NR + NR), 0, M, N);
        });
      } else {
        // Few panels: a static split of the columns in whole vectors (balanced even when N is
        // not a multiple of the panel width), and of the rows too if there are fewer panels
        // than threads.
        const int tn = int(std::min<int64_t>(nt, np));
        const int tm = std::max(1, nt / tn);
        if (t < tn * tm) {
          int64_t n_lo, n_hi, m_lo, m_hi;
          split_range(N, t % tn, tn, L, &n_lo, &n_hi);
          split_range(M, t / tn, tm, MR, &m_lo, &m_hi);
          tiles(n_lo, n_hi, m_lo, m_hi, n_hi);
        }
      }
    }
  }
};

}  // namespace
}  // namespace kernels
}  // namespace mut3r
