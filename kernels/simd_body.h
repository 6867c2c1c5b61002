// One templated body for the f32 kernels, instantiated once per instruction-set variant (each
// isa_*.cpp includes this header and is compiled with its own flags). Portable vector code via
// xsimd; the per-ISA pieces (tile sizes, transposes, fp16 loads, the int8 path) come from the
// traits class `Tr` that the including source defines:
//
//   using arch = xsimd::<arch>;           vector type: xsimd::batch<float, arch>
//   MR, NRV, KC                           GEMM micro-tile MR rows x NRV vectors, K block
//   TT                                    transpose tile edge (TT x TT floats)
//   transpose_f32(src, lds, dst, ldd)     dst[k*ldd + j] = src[j*lds + k], j, k < TT
//   transpose_f16(src, lds, dst, ldd)     same, source fp16
//   load_f16(p) -> batch                  W fp16 values to float
//   ATT_BQ, ATT_BKV, ATT_DC               attention: queries per block, key vectors per block,
//                                         output vectors per register chunk
//   q8_linear(...)                        the int8 path (or nullptr)
//
// Everything sits in an anonymous namespace: each variant's instantiations have internal
// linkage, so the linker never merges a function compiled for one ISA into another's code.
#pragma once

#include <xsimd/xsimd.hpp>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <ctime>
#include <limits>
#include <type_traits>

// gelu_v / exp2_nonpos: forced inline on x86 (see gelu_v), left to the inliner elsewhere.
#if defined(__x86_64__) || defined(__i386__)
#define MUT3R_EPILOGUE_INLINE __attribute__((always_inline))
#else
#define MUT3R_EPILOGUE_INLINE
#endif

#include "kernels.h"
#include "kernels_internal.h"

#ifdef _OPENMP
#include <omp.h>
#endif

namespace mut3r {
namespace kernels {
namespace {

// Fused multiply-add a * b + c. xsimd 8.1 has no AVX-512 overload (its generic fallback is a
// multiply and an add, which -ffp-contract=off keeps apart), so AVX-512 gets the intrinsic.
template <class A>
inline xsimd::batch<float, A> vfma(const xsimd::batch<float, A>& a, const xsimd::batch<float, A>& b,
                                   const xsimd::batch<float, A>& c) {
  return xsimd::fma(a, b, c);
}
#if defined(__AVX512F__)
inline xsimd::batch<float, xsimd::avx512bw> vfma(const xsimd::batch<float, xsimd::avx512bw>& a,
                                                 const xsimd::batch<float, xsimd::avx512bw>& b,
                                                 const xsimd::batch<float, xsimd::avx512bw>& c) {
  return _mm512_fmadd_ps(a, b, c);
}
#endif

// Wall clock and an optimisation barrier for the peak loops.
inline double peak_clock() {
#ifdef _OPENMP
  return omp_get_wtime();
#else
  return double(clock()) / CLOCKS_PER_SEC;
#endif
}
template <class T>
inline void peak_keep(T& v) {
  __asm__ volatile("" : "+m"(v));
}

// Tr::BF16_DOT, or false where the traits do not say.
template <class T, class = void>
struct HasBf16Dot : std::false_type {};
template <class T>
struct HasBf16Dot<T, std::void_t<decltype(T::BF16_DOT)>> : std::bool_constant<T::BF16_DOT> {};

// Tr::V4, a 4-lane float vector beside the variant's wider one (with its Tr::fp16_round), or
// false where the traits have none.
template <class T, class = void>
struct HasV4 : std::false_type {};
template <class T>
struct HasV4<T, std::void_t<typename T::V4>> : std::true_type {};

template <class Tr>
struct Body {
  using Traits = Tr;
  using A = typename Tr::arch;
  using V = xsimd::batch<float, A>;
  static constexpr int W = int(V::size);

  // Software prefetch (to L1) of `bytes` from address `begin`, a 64-byte line at a time. An
  // address, not a pointer: the range may pass the end of the array it reads ahead in.
  static void prefetch_bytes(uintptr_t begin, int bytes) {
    for (int i = 0; i < bytes; i += 64) __builtin_prefetch(reinterpret_cast<const void*>(begin + uintptr_t(i)), 0, 3);
  }
  // The same, for lines about to be written (held exclusive: the stores do not wait for them).
  static void prefetch_bytes_for_write(uintptr_t begin, int bytes) {
    for (int i = 0; i < bytes; i += 64) __builtin_prefetch(reinterpret_cast<const void*>(begin + uintptr_t(i)), 1, 3);
  }
  static constexpr int MR = Tr::MR, NRV = Tr::NRV, NR = NRV * W, KC = Tr::KC, TT = Tr::TT;
  static_assert(KC % 8 == 0 && KC % TT == 0, "K block is a multiple of the transpose tile");

  // GELU(v) = v/2 (1 + erf(v / sqrt 2)) with erf from Abramowitz & Stegun 7.1.26
  // (|error| <= 1.5e-7, about one float ulp of 1 + erf): 1 - t P(t) exp(-z^2), t = 1/(1 + p z).
  // A third of xsimd::erf's cost, which matters in the fused GELU epilogue of the MLPs. On x86
  // forced inline, with exp2_nonpos, into the GEMM micro-kernels' epilogues: left to the
  // inliner, a change elsewhere in the variant's source once made it a call there, and the
  // int8 GEMM's micro-kernel around it slower (the 224 q8_0 decoder by about 5%). Not on ARM,
  // where GCC then leaves xsimd's NEON operators out of line, as weak symbols the variants
  // would share (tools/cross-test.sh refuses those).
  MUT3R_EPILOGUE_INLINE static inline V gelu_v(V v) {
    const V half(0.5f), one(1.0f), r2(0.70710678118654752440f);
    const V z = xsimd::abs(v) * r2;
    const V t = one / vfma(V(0.3275911f), z, one);
    V p = vfma(V(1.061405429f), t, V(-1.453152027f));
    p = vfma(p, t, V(1.421413741f));
    p = vfma(p, t, V(-0.284496736f));
    p = vfma(p, t, V(0.254829592f));
    const V q = p * t * exp2_nonpos(z * z * V(-1.44269504088896341f));  // erfc(z): exp(-z^2) in base 2
    const V erf_abs = one - q;
    const V erf = xsimd::select(v < V(0.0f), -erf_abs, erf_abs);
    return half * v * (one + erf);
  }

  // 2^x for x <= 0 or -inf (masked keys): the kernels' one vector exponential. The softmax
  // keeps its scores in base 2 (log2 e folded into the scale), GELU's erfc passes
  // -z^2 log2 e. Cephes' exp2f polynomial (degree 6 on [-1/2, 1/2], within 2 ulp) times 2^n,
  // without the overflow and NaN handling xsimd::exp carries; 0 below -125. Half the
  // operations of a Cody-Waite exp(x).
  MUT3R_EPILOGUE_INLINE static inline V exp2_nonpos(V x) {
    const V n = xsimd::nearbyint(x);
    const V f = x - n;  // in [-1/2, 1/2]
    V p = vfma(V(1.535336188319500e-4f), f, V(1.339887440266574e-3f));
    p = vfma(p, f, V(9.618437357674640e-3f));
    p = vfma(p, f, V(5.550332471162809e-2f));
    p = vfma(p, f, V(2.402264791363012e-1f));
    p = vfma(p, f, V(6.931472028550421e-1f));
    p = vfma(p, f, V(1.0f));
    // 2^n: the bits (n + 127) << 23, made as the float (n + 127) * 2^23 (exact) and converted,
    // with no integer shift (xsimd's NEON shift by a scalar can stay out of line, armv7).
    const V pow2n = xsimd::bitwise_cast<V>(xsimd::to_int(vfma(n, V(8388608.0f), V(1065353216.0f))));
    return xsimd::select(x < V(-125.0f), V(0.0f), p * pow2n);
  }

  // ---- GEMM micro-kernel: C[R][NR] (+)= A[R][kc] * Bp[kc][NR] ------------------------------

  // ACOL: A is column-major (A[r][k] at a[k * lda + r]), as conv_transpose's weights are.
  // NV <= NRV: only the panel's first NV vectors (a narrow panel at the end of a thread's
  // columns).
  // ep: the tile epilogue, applied in registers before the store (the last K block), for C's
  // rows m0.. and columns n0..; null: store the sums as they are.
  template <int R, bool ACOL = false, int NV = NRV>
  static void ukernel(int kc, const float* a, int64_t lda, const float* bp, float* c, int64_t ldc,
                      bool load, const Epi* ep = nullptr, int64_t m0 = 0, int64_t n0 = 0) {
    V acc[R][NV];
    if (load) {
      for (int r = 0; r < R; r++)
        for (int v = 0; v < NV; v++) acc[r][v] = V::load_unaligned(c + r * ldc + v * W);
    } else {
      for (int r = 0; r < R; r++)
        for (int v = 0; v < NV; v++) acc[r][v] = V(0.0f);
    }
    if constexpr (ACOL) {
      for (int k = 0; k < kc; k++) {
        V b[NV];
        for (int v = 0; v < NV; v++) b[v] = V::load_aligned(bp + k * NR + v * W);
        const float* ak = a + k * lda;
        for (int r = 0; r < R; r++) {
          const V av(ak[r]);
          for (int v = 0; v < NV; v++) acc[r][v] = vfma(av, b[v], acc[r][v]);
        }
      }
    } else {
      const float* ar[R];
      for (int r = 0; r < R; r++) ar[r] = a + r * lda;
      for (int k = 0; k < kc; k++) {
        V b[NV];
        for (int v = 0; v < NV; v++) b[v] = V::load_aligned(bp + k * NR + v * W);
        for (int r = 0; r < R; r++) {
          const V av(ar[r][k]);
          for (int v = 0; v < NV; v++) acc[r][v] = vfma(av, b[v], acc[r][v]);
        }
      }
    }
    store_tile<R, NV>(acc, c, ldc, ep, m0, n0);
  }

  // C's tile from registers, through the epilogue if there is one (ep null or empty: none).
  template <int R, int NV>
  static void store_tile(V (&acc)[R][NV], float* c, int64_t ldc, const Epi* ep, int64_t m0,
                         int64_t n0) {
    if (ep && !ep->empty()) {
      for (int r = 0; r < R; r++)
        for (int v = 0; v < NV; v++) acc[r][v] = epi_vector(acc[r][v], *ep, m0 + r, n0 + v * W);
    }
    for (int r = 0; r < R; r++)
      for (int v = 0; v < NV; v++) acc[r][v].store_unaligned(c + r * ldc + v * W);
  }

  template <int R, bool ACOL = false>
  static void ukernel_upto(int rows, int kc, const float* a, int64_t lda, const float* bp, float* c,
                           int64_t ldc, bool load) {
    if constexpr (R > 1) {
      if (rows < R) return ukernel_upto<R - 1, ACOL>(rows, kc, a, lda, bp, c, ldc, load);
    }
    ukernel<R, ACOL>(kc, a, lda, bp, c, ldc, load);
  }

  // ukernel<rows, false, nv> through templates (rows <= MR, nv <= NRV).
  template <int R, int NV = NRV>
  static void ukernel_upto_nv(int rows, int nv, int kc, const float* a, int64_t lda, const float* bp,
                              float* c, int64_t ldc, bool load, const Epi* ep, int64_t m0,
                              int64_t n0) {
    if constexpr (NV > 1) {
      if (nv < NV) return ukernel_upto_nv<R, NV - 1>(rows, nv, kc, a, lda, bp, c, ldc, load, ep, m0, n0);
    }
    if constexpr (R > 1) {
      if (rows < R) return ukernel_upto_nv<R - 1, NV>(rows, nv, kc, a, lda, bp, c, ldc, load, ep, m0, n0);
    }
    ukernel<R, false, NV>(kc, a, lda, bp, c, ldc, load, ep, m0, n0);
  }

  // The epilogue on one vector of C (row m, columns n..n+W): bias, ReLU, GELU, residual, in
  // that order (Epi::apply for one value).
  __attribute__((always_inline)) static inline V epi_vector(V v, const Epi& e, int64_t m, int64_t n) {
    if (e.bias_row) v += V(e.bias_row[m]);
    if (e.bias_col) v += V::load_unaligned(e.bias_col + n);
    if (e.relu) v = xsimd::max(v, V(0.0f));
    if (e.gelu) v = gelu_v(v);
    if (e.res) v += V::load_unaligned(e.res + m * e.ldr + n);
    return v;
  }

  static void epilogue(float* c, int64_t ldc, int rows, int cols, const Epi& e, int64_t m0,
                       int64_t n0) {
    if (e.empty()) return;
    for (int r = 0; r < rows; r++) {
      float* cr = c + r * ldc;
      int j = 0;
      for (; j + W <= cols; j += W) epi_vector(V::load_unaligned(cr + j), e, m0 + r, n0 + j).store_unaligned(cr + j);
      for (; j < cols; j++) cr[j] = e.apply(cr[j], m0 + r, n0 + j);
    }
  }

  // C[M, N] = A[M, K] * B[K, N] (+ C if load_first) then the epilogue. B is supplied as packed
  // panels by pack(n0, nc, k0, kc, bp): bp[k * NR + j] = B[k0 + k][n0 + j], zero for j >= nc.
  // Loop orders. kb_outer (linear): K blocks outermost, so the A block (all rows x kc) stays
  // in L2 while the panels pass; large K blocks keep C traffic low. panel_outer (conv, where A
  // is the small weight matrix and N the huge pixel count): each panel's C tile stays in L1/L2
  // across small K blocks whose packed panel fits L1.
  enum class Order { kb_outer, panel_outer };

  template <class Pack>
  static void gemm(int64_t M, int64_t N, int64_t K, const float* a, int64_t lda, float* c,
                   int64_t ldc, bool load_first, const Epi& e, const Pack& pack,
                   Order order = Order::kb_outer, int kc_cap = KC) {
    const int64_t np = (N + NR - 1) / NR;
    const int nkb = int(std::max<int64_t>(1, (K + kc_cap - 1) / kc_cap));
    const int kcb = int(std::min<int64_t>(kc_cap, ((K + nkb - 1) / nkb + 7) / 8 * 8));
    StealRanges panels;
#pragma omp parallel num_threads(threads_for(double(M) * N * K))
    {
      const int t = team_id(), nt = team_size();
      // Enough panels: each thread has a contiguous range of them (all rows; neighbouring
      // pixel panels of a convolution share input rows) and takes from the back of the
      // others' when its own is done. Else threads split the columns in whole vectors (so
      // that e.g. N = 192, three 64-wide panels, is halved on two threads), and the rows as
      // well if there are fewer panels than threads.
      const bool shared = np >= int64_t(kMinUnitsPerThread) * nt;
      const int tn = int(std::min<int64_t>(nt, np));
      const int tm = std::max(1, nt / tn);
      int64_t n_lo = 0, n_hi = 0, m_lo = 0, m_hi = 0;
      if (shared) {
        m_hi = M;
      } else if (t < tn * tm) {
        split_range(N, t % tn, tn, W, &n_lo, &n_hi);
        split_range(M, t / tn, tm, MR, &m_lo, &m_hi);
      }
      alignas(64) float bp[KC * NR];
      alignas(64) float tmp[MR * NR];
      auto step = [&](int kb, int64_t n0) {
        const int64_t k0 = int64_t(kb) * kcb;
        const int kc = int(std::min<int64_t>(kcb, K - k0));
        const bool load = kb > 0 || load_first, last = kb == nkb - 1;
        const int nc = int(std::min<int64_t>(NR, n_hi - n0));
        const int nv = (nc + W - 1) / W;
        pack(n0, nc, k0, kc, bp);
        for (int64_t m0 = m_lo; m0 < m_hi; m0 += MR) {
          const int rows = int(std::min<int64_t>(MR, m_hi - m0));
          float* ct = c + m0 * ldc + n0;
          if (nc == nv * W) {
            ukernel_upto_nv<MR>(rows, nv, kc, a + m0 * lda + k0, lda, bp, ct, ldc, load,
                                last ? &e : nullptr, m0, n0);
          } else {  // the last columns of N, not a whole vector
            if (load)
              for (int r = 0; r < rows; r++) std::memcpy(tmp + r * NR, ct + r * ldc, sizeof(float) * nc);
            ukernel_upto_nv<MR>(rows, nv, kc, a + m0 * lda + k0, lda, bp, tmp, NR, load, nullptr, 0, 0);
            for (int r = 0; r < rows; r++) std::memcpy(ct + r * ldc, tmp + r * NR, sizeof(float) * nc);
            if (last) epilogue(ct, ldc, rows, nc, e, m0, n0);
          }
        }
      };
      // Panels lo..hi, K blocks kb0..kb1 of each.
      auto panels_of = [&](int kb0, int kb1) {
        return [&, kb0, kb1](int64_t lo, int64_t hi) {
          for (int64_t p = lo; p < hi; p++) {
            n_hi = std::min(N, p * NR + NR);
            for (int kb = kb0; kb < kb1; kb++) step(kb, p * NR);
          }
        };
      };
      if (shared && order == Order::kb_outer) {
        for (int kb = 0; kb < nkb; kb++) {
          if (kb > 0) {
#pragma omp barrier
          }  // every panel's previous K block is done, and no thread is still taking
          panels.share(t, nt, np, 1, 1, panels_of(kb, kb + 1));
        }
      } else if (shared) {
        panels.share(t, nt, np, 1, 1, panels_of(0, nkb));
      } else if (order == Order::kb_outer) {
        for (int kb = 0; kb < nkb; kb++)
          for (int64_t n0 = n_lo; n0 < n_hi; n0 += NR) step(kb, n0);
      } else {
        for (int64_t n0 = n_lo; n0 < n_hi; n0 += NR)
          for (int kb = 0; kb < nkb; kb++) step(kb, n0);
      }
    }
  }

  // Packs rows n0.. of a row-major [N, K] weight (transposed into the panel).
  template <class T>
  static void pack_nk(const T* w, int64_t ldw, int nc, int kc, float* bp) {
    int j = 0;
    if (nc == NR) {
      for (; j + TT <= nc; j += TT) {
        int k = 0;
        for (; k + TT <= kc; k += TT) {
          if constexpr (std::is_same<T, float>::value)
            Tr::transpose_f32(w + j * ldw + k, ldw, bp + k * NR + j, NR);
          else
            Tr::transpose_f16(w + j * ldw + k, ldw, bp + k * NR + j, NR);
        }
        for (; k < kc; k++)
          for (int jj = j; jj < j + TT; jj++) bp[k * NR + jj] = to_f32(w[jj * ldw + k]);
      }
    }
    for (int k = 0; k < kc; k++) {
      for (int jj = j; jj < nc; jj++) bp[k * NR + jj] = to_f32(w[jj * ldw + k]);
      for (int jj = nc; jj < NR; jj++) bp[k * NR + jj] = 0.0f;
    }
  }
  static float to_f32(float v) { return v; }
  static float to_f32(uint16_t h) { return fp16_bits_to_fp32(h); }

  // ---- small M: dot products straight from the weight rows --------------------------------

  template <class T, int MM>
  static void gemv_rows(const float* x, int64_t ldx, const T* w, int64_t K, int nr, float* out) {
    // out[m * 4 + j] = dot(x_m, w_j) for j < nr (<= 4)
    V acc[MM][4];
    for (int m = 0; m < MM; m++)
      for (int j = 0; j < 4; j++) acc[m][j] = V(0.0f);
    const T* wr[4];
    for (int j = 0; j < 4; j++) wr[j] = w + std::min(j, nr - 1) * K;
    int64_t k = 0;
    for (; k + W <= K; k += W) {
      V wv[4];
      for (int j = 0; j < 4; j++) wv[j] = load_w(wr[j] + k);
      for (int m = 0; m < MM; m++) {
        const V xv = V::load_unaligned(x + m * ldx + k);
        for (int j = 0; j < 4; j++) acc[m][j] = vfma(xv, wv[j], acc[m][j]);
      }
    }
    for (int m = 0; m < MM; m++)
      for (int j = 0; j < nr; j++) {
        float s = xsimd::hadd(acc[m][j]);
        for (int64_t kk = k; kk < K; kk++) s += x[m * ldx + kk] * to_f32(wr[j][kk]);
        out[m * 4 + j] = s;
      }
  }
  static V load_w(const float* p) { return V::load_unaligned(p); }
  static V load_w(const uint16_t* p) { return Tr::load_f16(p); }

  template <class T>
  static void gemv(const float* x, int64_t M, int64_t ldx, const T* w, int64_t N, int64_t K,
                   const float* bias, float* y, int64_t ldy, Epilogue ep) {
#pragma omp parallel num_threads(threads_for(double(M) * N * K))
    {
      int64_t lo, hi;
      split_range(N, team_id(), team_size(), 4, &lo, &hi);
      float out[4 * 4];
      for (int64_t n = lo; n < hi; n += 4) {
        const int nr = int(std::min<int64_t>(4, hi - n));
        for (int64_t m0 = 0; m0 < M; m0 += 4) {
          const int mm = int(std::min<int64_t>(4, M - m0));
          const float* xm = x + m0 * ldx;
          switch (mm) {
            case 1: gemv_rows<T, 1>(xm, ldx, w + n * K, K, nr, out); break;
            case 2: gemv_rows<T, 2>(xm, ldx, w + n * K, K, nr, out); break;
            case 3: gemv_rows<T, 3>(xm, ldx, w + n * K, K, nr, out); break;
            default: gemv_rows<T, 4>(xm, ldx, w + n * K, K, nr, out); break;
          }
          for (int m = 0; m < mm; m++)
            for (int j = 0; j < nr; j++) {
              float v = out[m * 4 + j] + (bias ? bias[n + j] : 0.0f);
              float& d = y[(m0 + m) * ldy + n + j];
              if (ep == Epilogue::gelu) v = gelu_exact(v);
              if (ep == Epilogue::residual) v += d;
              d = v;
            }
        }
      }
    }
  }

  // ---- linear -----------------------------------------------------------------------------

  template <class T>
  static void linear_typed(const float* x, int64_t M, int64_t ldx, const T* w, int64_t N,
                           int64_t K, const float* bias, float* y, int64_t ldy, Epilogue ep) {
    if (M <= 4) return gemv<T>(x, M, ldx, w, N, K, bias, y, ldy, ep);
    gemm(M, N, K, x, ldx, y, ldy, ep == Epilogue::residual, Epi::of_linear(bias, ep),
         [&](int64_t n0, int nc, int64_t k0, int kc, float* bp) {
           pack_nk<T>(w + n0 * K + k0, K, nc, kc, bp);
         });
  }

  static void linear(const float* x, int64_t M, int64_t ldx, const Matrix& W, const float* bias,
                     float* y, int64_t ldy, Epilogue ep, void* scratch) {
    switch (W.type) {
      case WeightType::f32:
        return linear_typed<float>(x, M, ldx, static_cast<const float*>(W.data), W.rows, W.cols,
                                   bias, y, ldy, ep);
      case WeightType::f16:
        return linear_typed<uint16_t>(x, M, ldx, static_cast<const uint16_t*>(W.data), W.rows,
                                      W.cols, bias, y, ldy, ep);
      case WeightType::q8_0:
        if (scratch && Tr::q8_linear)
          return Tr::q8_linear(x, M, ldx, W, bias, y, ldy, ep, scratch);
        return linear_generic(x, M, ldx, W, bias, y, ldy, ep, scratch);
    }
  }

  // ---- conv2d as a GEMM: C[Cout, pixels] = Wt[Cout, Cin*k*k] * im2col --------------------

  // 1x1 convolution with fewer output channels than a GEMM row tile (the DPT heads' last
  // layer has 4): each output vector accumulates straight from the input planes, NV vectors
  // of pixels at a time, every input value read once, where the GEMM would copy every panel
  // of pixels to use it in one short tile. The same fused multiply-adds in the same order as
  // the GEMM, so the same bits.
  template <int NV>
  static void conv1x1_few_out_pixels(const Conv2dArgs& a, const Epi& e, const float* in,
                                     int64_t in_plane, int64_t out_plane, int64_t p) {
    const float* w = static_cast<const float*>(a.weight.data);
    V acc[MR][NV];
    for (int co = 0; co < a.c_out; co++)
      for (int v = 0; v < NV; v++) acc[co][v] = V(0.0f);
    for (int ci = 0; ci < a.c_in; ci++) {
      V x[NV];
      // The row's pixels two chunks on: the chunk reads c_in rows a plane apart, more streams
      // than the hardware prefetchers follow (bench_kernels head.4: twice as fast with this).
      prefetch_bytes(reinterpret_cast<uintptr_t>(in + ci * in_plane + p) + 2 * NV * W * sizeof(float),
                     NV * W * int(sizeof(float)));
      for (int v = 0; v < NV; v++) {
        x[v] = V::load_unaligned(in + ci * in_plane + p + v * W);
        if (a.relu_input) x[v] = xsimd::max(x[v], V(0.0f));
      }
      for (int co = 0; co < a.c_out; co++) {
        const V wv(w[co * a.c_in + ci]);
        for (int v = 0; v < NV; v++) acc[co][v] = vfma(wv, x[v], acc[co][v]);
      }
    }
    for (int co = 0; co < a.c_out; co++)
      for (int v = 0; v < NV; v++)
        epi_vector(acc[co][v], e, co, p + v * W).store_unaligned(a.out + co * out_plane + p + v * W);
  }
  static void conv1x1_few_out(const Conv2dArgs& a) {
    constexpr int NV = W >= 8 ? 4 : 2, P = NV * W;
    const int64_t HWo = int64_t(a.h_out) * a.w_out;
    const int64_t in_plane = a.in_plane ? a.in_plane : int64_t(a.h_in) * a.w_in;
    const int64_t out_plane = a.out_plane ? a.out_plane : HWo;
    // Output row y reads band row y + out_row0 - in_row0 (k = 1, stride 1, no padding).
    const float* in = a.in + int64_t(a.out_row0 - a.in_row0) * a.w_in;
    const float* w = static_cast<const float*>(a.weight.data);
    const Epi e = Epi::of_conv(a);
#pragma omp parallel num_threads(threads_for(double(a.c_out) * HWo * a.c_in))
    {
      int64_t lo, hi;
      split_range(HWo, team_id(), team_size(), P, &lo, &hi);
      int64_t p = lo;
      for (; p + P <= hi; p += P) conv1x1_few_out_pixels<NV>(a, e, in, in_plane, out_plane, p);
      for (; p + W <= hi; p += W) conv1x1_few_out_pixels<1>(a, e, in, in_plane, out_plane, p);
      for (; p < hi; p++)
        for (int co = 0; co < a.c_out; co++) {
          float acc = 0.0f;
          for (int ci = 0; ci < a.c_in; ci++) {
            const float x = in[ci * in_plane + p];
            acc = std::fma(w[co * a.c_in + ci], a.relu_input ? std::max(x, 0.0f) : x, acc);
          }
          a.out[co * out_plane + p] = e.apply(acc, co, p);
        }
    }
  }

  static constexpr int kConvPrefetchChannels = 2;
  static void conv2d(const Conv2dArgs& a) {
    if (a.weight.type != WeightType::f32) return conv2d_generic(a);
    if (a.k == 1 && a.stride == 1 && a.pad == 0 && a.w_in == a.w_out && a.c_out < MR)
      return conv1x1_few_out(a);
    const int k = a.k, KK = k * k, s = a.stride;
    const int64_t HWo = int64_t(a.h_out) * a.w_out, K = int64_t(a.c_in) * KK;
    const int64_t in_plane = a.in_plane ? a.in_plane : int64_t(a.h_in) * a.w_in;
    const int64_t out_plane = a.out_plane ? a.out_plane : HWo;
    const int row_shift = a.out_row0 * s - a.in_row0;  // output row y -> band row y*s + shift
    const Epi e = Epi::of_conv(a);
    const float* in = a.in;
    const bool relu_in = a.relu_input;
    auto pack = [&](int64_t n0, int nc, int64_t k0, int kc, float* bp) {
      // The panel's pixels as runs within one output row (the same for every K row).
      struct Run { int j, len, y, x0; };
      Run runs[NR];
      int nruns = 0;
      for (int j = 0; j < nc;) {
        const int64_t pix = n0 + j;
        const int y = int(pix / a.w_out), x0 = int(pix % a.w_out);
        const int len = std::min(nc - j, a.w_out - x0);
        runs[nruns++] = {j, len, y, x0};
        j += len;
      }
      int ci = int(k0 / KK), ky = int(k0 % KK) / k, kx = int(k0 % KK) % k;
      for (int kk = 0; kk < kc; kk++, kx++) {
        if (kx == k) { kx = 0; if (++ky == k) { ky = 0; ci++; } }
        const float* plane = in + int64_t(ci) * in_plane;
        float* dst = bp + int64_t(kk) * NR;
        for (int ri = 0; ri < nruns; ri++) {
          const Run& run = runs[ri];
          const int len = run.len;
          const int iy = run.y * s + row_shift - a.pad + ky;
          float* d = dst + run.j;
          if (iy < 0 || iy >= a.h_in) {
            for (int i = 0; i < len; i++) d[i] = 0.0f;
            continue;
          }
          const float* src = plane + int64_t(iy) * a.w_in;
          const int ix0 = run.x0 * s - a.pad + kx;
          // The same row segment kConvPrefetchChannels planes on, to L1: the panel reads a
          // row of every input plane, too many streams for the hardware prefetchers, from
          // beyond L2 (bench_kernels --only conv: 3x3 at 192 x 256 and 384 x 512 12-15%
          // faster with this).
          if (kx == 0 && ci + kConvPrefetchChannels < a.c_in) {
            const uintptr_t ahead = reinterpret_cast<uintptr_t>(src + std::max(0, ix0)) +
                                    uintptr_t(kConvPrefetchChannels * in_plane) * sizeof(float);
            prefetch_bytes(ahead, (len * s + 16) * int(sizeof(float)));
          }
          if (s == 1) {
            // valid i: 0 <= ix0 + i < w_in
            const int lo = std::min(len, std::max(0, -ix0)), hi = std::max(lo, std::min(len, a.w_in - ix0));
            int i = 0;
            for (; i < lo; i++) d[i] = 0.0f;
            if (relu_in) {
              for (; i + W <= hi; i += W)
                xsimd::max(V::load_unaligned(src + ix0 + i), V(0.0f)).store_unaligned(d + i);
              for (; i < hi; i++) d[i] = std::max(src[ix0 + i], 0.0f);
            } else {
              for (; i + W <= hi; i += W) V::load_unaligned(src + ix0 + i).store_unaligned(d + i);
              for (; i < hi; i++) d[i] = src[ix0 + i];
            }
            for (; i < len; i++) d[i] = 0.0f;
          } else {
            for (int i = 0; i < len; i++) {
              const int ix = ix0 + i * s;
              const float v = ix >= 0 && ix < a.w_in ? src[ix] : 0.0f;
              d[i] = relu_in ? std::max(v, 0.0f) : v;
            }
          }
        }
        for (int j = nc; j < NR; j++) dst[j] = 0.0f;
      }
    };
    gemm(a.c_out, HWo, K, static_cast<const float*>(a.weight.data), K, a.out, out_plane, false, e,
         pack, Order::panel_outer, Tr::KC_CONV);
  }

  // ---- conv_transpose (k == s) as one GEMM per call -----------------------------------------
  //
  // C[m = (co, i, j)][p = (y, x)] = sum_ci W[ci][m] * in[ci][p]: A = the weight viewed as
  // [Cin, Cout*k*k], read column-major; B = the input (panels copied as for a 1x1 conv); each
  // tile is scattered to out[co][y*k + i][x*k + j] with the bias.
  static void conv_transpose_k_eq_s(const float* in, int c_in, int h, int w, const float* weight,
                                    const float* bias, int c_out, int k, float* out) {
    const int64_t HW = int64_t(h) * w, Mrows = int64_t(c_out) * k * k, Wo = int64_t(w) * k;
    if (c_in > KC || c_in <= 0 || HW <= 0)
      return conv_transpose_k_eq_s_generic(in, c_in, h, w, weight, bias, c_out, k, out);
    const int64_t np = (HW + NR - 1) / NR;
    WorkCounter next_panel;
#pragma omp parallel num_threads(threads_for(double(Mrows) * HW * c_in))
    {
      alignas(64) float bp[KC * NR];
      alignas(64) float tmp[MR * NR];
      for (int64_t p = next_panel.take(); p < np; p = next_panel.take()) {
        const int64_t n0 = p * NR;
        const int nc = int(std::min<int64_t>(NR, HW - n0));
        for (int ci = 0; ci < c_in; ci++) {
          const float* src = in + ci * HW + n0;
          float* d = bp + ci * NR;
          int j = 0;
          for (; j + W <= nc; j += W) V::load_unaligned(src + j).store_aligned(d + j);
          for (; j < nc; j++) d[j] = src[j];
          for (; j < NR; j++) d[j] = 0.0f;
        }
        for (int64_t m0 = 0; m0 < Mrows; m0 += MR) {
          const int rows = int(std::min<int64_t>(MR, Mrows - m0));
          ukernel_upto<MR, true>(rows, c_in, weight + m0, Mrows, bp, tmp, NR, false);
          for (int r = 0; r < rows; r++) {
            const int64_t m = m0 + r;
            const int co = int(m / (k * k)), i = int(m / k % k), jj = int(m % k);
            const float b = bias ? bias[co] : 0.0f;
            float* o = out + int64_t(co) * HW * k * k + int64_t(i) * Wo + jj;
            int64_t y = n0 / w, x = n0 % w;
            for (int t = 0; t < nc; t++) {
              o[y * k * Wo + x * k] = tmp[r * NR + t] + b;
              if (++x == w) { x = 0; y++; }
            }
          }
        }
      }
    }
  }

  // dst[c][r] = src[r][c] in TT x TT tiles (the traits' register transpose), edges scalar.
  static void transpose(const float* src, int64_t rows, int64_t cols, int64_t lds, float* dst,
                        int64_t ldd) {
    int64_t r = 0;
    for (; r + TT <= rows; r += TT) {
      int64_t c = 0;
      for (; c + TT <= cols; c += TT) Tr::transpose_f32(src + r * lds + c, lds, dst + c * ldd + r, ldd);
      for (; c < cols; c++)
        for (int i = 0; i < TT; i++) dst[c * ldd + r + i] = src[(r + i) * lds + c];
    }
    for (; r < rows; r++)
      for (int64_t c = 0; c < cols; c++) dst[c * ldd + r] = src[r * lds + c];
  }

  static void upsample2x_bilinear_ac(const Upsample2xArgs& a) {
    const int C = a.C, h = a.h, w = a.w, Ho = 2 * h, Wo = 2 * w;
    if (Wo > 8192 || h <= 0 || w <= 0) return upsample2x_bilinear_ac_generic(a);
    const int r0 = a.out_row0, r1 = a.out_row1 < 0 ? Ho : a.out_row1, rows = r1 - r0;
    const int64_t in_plane = a.in_plane ? a.in_plane : int64_t(h) * w;
    const int64_t out_plane = a.out_plane ? a.out_plane : int64_t(rows) * Wo;
    const float sy = Ho > 1 ? float(h - 1) / float(Ho - 1) : 0.0f;
    const float sx = Wo > 1 ? float(w - 1) / float(Wo - 1) : 0.0f;
    StealRanges out_rows;
#pragma omp parallel num_threads(threads_for(double(C) * rows * Wo * 4))
    {
      int32_t x0[8192];  // per output column: left input column and its weight
      float lx[8192];
      float lx0[8192];
      for (int ox = 0; ox < Wo; ox++) {
        const float fx = sx * float(ox);
        x0[ox] = std::min(int(fx), w - 1);
        lx[ox] = fx - float(x0[ox]);
        lx0[ox] = 1.0f - lx[ox];
      }
      // Vector columns (traits with a lane permute): W outputs read at most W / 2 + 2
      // consecutive inputs (the step is below 1/2), so one load at the chunk's first left
      // column and one at the next hold both neighbours of every output; chunk j's lane
      // indices are perm[j * W ..].
      const int nchunk = Tr::LANE_PERMUTE ? Wo / W : 0;
      alignas(64) int32_t perm[8192];
      for (int j = 0; j < nchunk; j++)
        for (int i = 0; i < W; i++) perm[j * W + i] = x0[j * W + i] - x0[j * W];
      alignas(64) float row[4096 + 16] = {};  // the vertically blended input row
      // Output rows of each channel in turn, a contiguous range per thread (neighbours share
      // input rows), runs of 8 taken from the others' ranges when a thread's own is done.
      out_rows.share(team_id(), team_size(), int64_t(C) * rows, 8, 16, [&](int64_t lo, int64_t hi) {
        for (int64_t item = lo; item < hi; item++) {  // one output row of one channel
          const int c = int(item / rows), oy = r0 + int(item % rows);
          const float fy = sy * float(oy);
          const int y0 = std::min(int(fy), h - 1), y1 = std::min(y0 + 1, h - 1);
          const float ly1 = fy - float(y0), ly0 = 1.0f - ly1;
          const float* upper = a.in + int64_t(c) * in_plane + int64_t(y0 - a.in_row0) * w;
          const float* lower = a.in + int64_t(c) * in_plane + int64_t(y1 - a.in_row0) * w;
          int x = 0;
          for (; x + W <= w; x += W)
            (V::load_unaligned(upper + x) * V(ly0) + V::load_unaligned(lower + x) * V(ly1))
                .store_aligned(row + x);
          for (; x < w; x++) row[x] = upper[x] * ly0 + lower[x] * ly1;
          row[w] = row[w - 1];
          float* o = a.out + int64_t(c) * out_plane + int64_t(oy - r0) * Wo;
          int ox = 0;
          if constexpr (Tr::LANE_PERMUTE) {  // (a gather measured slower than scalar on Zen 5)
            for (int j = 0; j < nchunk; j++, ox += W) {
              const float* rr = row + x0[ox];
              const V left = Tr::permute(V::load_unaligned(rr), perm + ox);
              const V right = Tr::permute(V::load_unaligned(rr + 1), perm + ox);
              (V::load_unaligned(lx0 + ox) * left + V::load_unaligned(lx + ox) * right)
                  .store_unaligned(o + ox);
            }
          }
          for (; ox < Wo; ox++) {
            const float* rr = row + x0[ox];
            o[ox] = lx0[ox] * rr[0] + lx[ox] * rr[1];
          }
        }
      });
    }
  }

  // ---- attention --------------------------------------------------------------------------

  // A key block is KH halves of BH keys: the scores of a half fit the registers (BQ x BKV
  // vectors); the softmax bookkeeping and the P V loop run once per block of BK keys.
  static constexpr int BQ = Tr::ATT_BQ, BKV = Tr::ATT_BKV, BH = BKV * W, KH = 2, BK = KH * BH,
                       DC = Tr::ATT_DC;

  // bf16 products (AttentionArgs::bf16). With the traits' bf16 dot product (Tr::BF16_DOT;
  // dot_bf16(acc, a, b) adds to each fp32 lane the two products of the bf16 pairs in that lane
  // of a and b) the operands are kept as bf16 pairs in 32-bit lanes (float arrays holding the
  // bits), which halves the steps of both products:
  //   K, per half of a key block: kt[j][key] = (k[key][2j], k[key][2j + 1]), j < hd / 2
  //   V:                          vr[i][d] = (v[2i][d], v[2i + 1][d])
  //   q rows, exponentials:       bf16 in their order, a pair per 32 bits (broadcast whole).
  // Without it the same roundings (round_bf16) are applied to fp32 operands.
  static constexpr bool NATIVE_BF16 = HasBf16Dot<Tr>::value;

  // x rounded to bf16 (nearest, ties to even) as floats, the low 16 bits cleared; NaN stays
  // NaN. The vector form of bf16_round.
  static V round_bf16(V x) {
    using VU = xsimd::batch<uint32_t, A>;
    const VU b = xsimd::bitwise_cast<VU>(x);
    const VU r = (b + VU(0x7fffu) + ((b >> 16) & VU(1u))) & VU(0xffff0000u);
    return xsimd::select(x != x, x, xsimd::bitwise_cast<V>(r));
  }

  // s[BQ][NV vectors] (row stride BK) = (q rows . kt half) * scale + bias (null: none), and
  // each row's max in mx, from the registers: NV < BKV for a last half that holds fewer keys.
  // PAIRS: q rows and kt hold bf16 pairs (hd / 2 steps of the bf16 dot), else floats.
  template <int NV, bool PAIRS>
  static void att_scores(const float* const* qr, int hd, const float* kt, V scale,
                         const float* bias, float* s, float* mx) {
    V acc[BQ][NV];
    for (int i = 0; i < BQ; i++)
      for (int v = 0; v < NV; v++) acc[i][v] = V(0.0f);
    const int steps = PAIRS ? hd / 2 : hd;
    for (int j = 0; j < steps; j++) {
      V kv[NV];
      for (int v = 0; v < NV; v++) kv[v] = V::load_aligned(kt + j * BH + v * W);
      for (int i = 0; i < BQ; i++) {
        const V qb(qr[i][j]);
        for (int v = 0; v < NV; v++) {
          if constexpr (PAIRS)
            acc[i][v] = Tr::dot_bf16(acc[i][v], qb, kv[v]);
          else
            acc[i][v] = vfma(qb, kv[v], acc[i][v]);
        }
      }
    }
    for (int i = 0; i < BQ; i++) {
      V m(-INFINITY);
      for (int v = 0; v < NV; v++) {
        V x = acc[i][v] * scale;
        if (bias) x += V::load_aligned(bias + v * W);
        x.store_aligned(s + i * BK + v * W);
        m = xsimd::max(m, x);
      }
      mx[i] = Tr::hmax(m);
    }
  }
  template <bool PAIRS, int NV = BKV>
  static void att_scores_upto(int nv, const float* const* qr, int hd, const float* kt, V scale,
                              const float* bias, float* s, float* mx) {
    if constexpr (NV > 1) {
      if (nv < NV) return att_scores_upto<PAIRS, NV - 1>(nv, qr, hd, kt, scale, bias, s, mx);
    }
    att_scores<NV, PAIRS>(qr, hd, kt, scale, bias, s, mx);
  }

  // o[BQ][NC vectors] = o * alpha + p[BQ][n] . v[n][NC vectors], p's rows ldp apart; alpha
  // null: o = p . v (the first key block: o is not read). PAIRS: n pairs of keys, p and v as
  // bf16 pairs; else n keys.
  template <int NC, bool PAIRS>
  static void att_pv(const float* p, int ldp, int n, const float* vb, int64_t ldv, float* o,
                     int ldo, const float* alpha) {
    V acc[BQ][NC];
    for (int i = 0; i < BQ; i++)
      for (int c = 0; c < NC; c++)
        acc[i][c] = alpha ? V::load_aligned(o + i * ldo + c * W) * V(alpha[i]) : V(0.0f);
    for (int kk = 0; kk < n; kk++) {
      const float* vr = vb + kk * ldv;
      V vv[NC];
      for (int c = 0; c < NC; c++) vv[c] = V::load_unaligned(vr + c * W);
      for (int i = 0; i < BQ; i++) {
        const V pb(p[i * ldp + kk]);
        for (int c = 0; c < NC; c++) {
          if constexpr (PAIRS)
            acc[i][c] = Tr::dot_bf16(acc[i][c], pb, vv[c]);
          else
            acc[i][c] = vfma(pb, vv[c], acc[i][c]);
        }
      }
    }
    for (int i = 0; i < BQ; i++)
      for (int c = 0; c < NC; c++) acc[i][c].store_aligned(o + i * ldo + c * W);
  }

  template <int NC, bool PAIRS>
  static void att_pv_upto(int nc, const float* p, int ldp, int n, const float* vb, int64_t ldv,
                          float* o, int ldo, const float* alpha) {
    if constexpr (NC > 1) {
      if (nc < NC) return att_pv_upto<NC - 1, PAIRS>(nc, p, ldp, n, vb, ldv, o, ldo, alpha);
    }
    att_pv<NC, PAIRS>(p, ldp, n, vb, ldv, o, ldo, alpha);
  }

  // A head's key and value rows are read once per thread, a page or more apart (rows of the
  // q, k, v projections' output): the hardware prefetchers do not follow them, so the bf16
  // preparation, which reads them a row at a time, fetches kAttPrefetchRows rows ahead.
  static constexpr int kAttPrefetchRows = 8;
  static constexpr int64_t kAttCopyVFloats = 16384;  // 64 KB of v per head: see copy_v
  static constexpr int64_t kAttAliasFloats = 1024;   // 4 KiB: see copy_v

  static size_t att_thread_floats(int n_k, int hd) {
    const size_t nkp = size_t((n_k + BK - 1) / BK) * BK;
    return 2 * nkp * size_t(hd) + size_t(BQ) * BK + 2 * size_t(BQ) * hd + size_t(BQ) * nkp +
           2 * nkp + size_t(BQ) * (nkp / BK) + 10 * 16;
  }

  static void attention(const AttentionArgs& a) {
    if (a.bf16)
      attention_impl<true>(a);
    else
      attention_impl<false>(a);
  }
  // AttentionArgs::bf16 set (the bf16 source's entry point).
  static void attention_bf16(const AttentionArgs& a) { attention_impl<true>(a); }

  template <bool BF>
  static void attention_impl(const AttentionArgs& a) {
    constexpr bool PAIRS = BF && NATIVE_BF16;   // bf16 pairs into the bf16 dot product
    constexpr bool ROUND = BF && !NATIVE_BF16;  // fp32 operands rounded to bf16
    const int hd = a.head_dim, nk = a.n_k;
    if (hd % W != 0 || a.n_q <= 0 || nk <= 0 || BQ > kAttMaxQueryBlock || BK > kAttMaxKeyBlock ||
        a.n_heads <= 0)
      return attention_generic(a);
    const int nkb = (nk + BK - 1) / BK, nkp = nkb * BK;
    const int nqb = (a.n_q + BQ - 1) / BQ;
    const int khs = (PAIRS ? hd / 2 : hd) * BH;  // floats per half of a key block of K^T
    const bool probe = a.key_prob_sum != nullptr;
    const bool pair_mul = a.pair_g && a.pair_beta == 1.0f;
    const bool pair_log = a.pair_g && !pair_mul;
    // f32 products: a head's v rows read where they are (rows of the projections' output, a
    // page or more apart) while they fit L1; more, and the P V loop missed (769 x 769 x 12 x 64:
    // 5% slower), so they are copied contiguous per thread with K^T (at 197 x 64 the copy
    // cost more than it saved). So too when the rows are a multiple of 4 KiB apart (the
    // encoder's 3 x 1024 floats): they then share L1 sets, and on AVX2 the 196-token encoder
    // attention ran 22% slower read in place. The bf16 paths always pack v.
    const bool copy_v = !PAIRS && !ROUND &&
                        (int64_t(nk) * hd > kAttCopyVFloats || a.ldv % kAttAliasFloats == 0);
    const int T = max_threads();
    const size_t per = att_thread_floats(nk, hd);
    auto align16 = [](float* p) {
      return reinterpret_cast<float*>((reinterpret_cast<uintptr_t>(p) + 63) & ~uintptr_t(63));
    };
    [[maybe_unused]] const int used = std::min(T, threads_for(double(a.n_q) * nk * hd * a.n_heads * 2));
    const int64_t n_items = int64_t(a.n_heads) * nqb;
    // The probe's sums per chunk of items (att_probe_chunks), after the threads' areas.
    const int64_t n_chunks = std::min<int64_t>(n_items, att_probe_chunks(T));
    float* chunk_sums = align16(a.scratch + size_t(T) * per);
    StealRanges ranges;  // of items, or of chunks with the probe
#pragma omp parallel num_threads(used)
    {
      const int t = team_id(), nt = team_size();
      float* base = a.scratch + size_t(t) * per;
      float* kt = align16(base);
      float* s = align16(kt + size_t(nkp) * hd);
      float* o = align16(s + BQ * BK);
      float* lg = align16(o + BQ * hd);
      float* kbias = align16(lg + size_t(BQ) * nkp);
      float* gpad = align16(kbias + nkp);
      float* mblk = align16(gpad + nkp);  // [BQ][nkb] running max when each key block was seen
      float* vr = align16(mblk + BQ * nkb);  // bf16: this head's v, rounded or as key pairs
      float* qbuf = align16(vr + size_t(nkp) * hd);  // bf16: the query block's rows
      float* ps = nullptr;                // the probe: the current chunk's per-key sums
      alignas(64) float pp[PAIRS ? BQ * BK / 2 : 1];  // PAIRS: the exponentials as bf16 pairs
      // Scores in base 2: the scale, the key bias and the log gate's beta times log2 e.
      constexpr float kLog2e = 1.44269504088896341f;
      for (int kk = 0; kk < nkp; kk++) {
        kbias[kk] = kk < nk ? (a.key_bias ? a.key_bias[kk] * kLog2e : 0.0f) : -INFINITY;
        gpad[kk] = kk < nk && a.pair_g ? a.pair_g[kk] : 0.0f;
      }
      int cur = -1;
      const V vscale(a.scale * kLog2e), veps(a.pair_eps), vbeta(a.pair_beta * kLog2e), one(1.0f);
      auto query_block = [&](int h, int qb) __attribute__((always_inline)) {
        if (h != cur) {  // K^T of this head, halves of [hd][BH] (PAIRS: [hd / 2][BH]), keys
                         // past the last zero; with bf16, v too
          for (int hb = 0; hb < nkb * KH; hb++) {
            float* dst = kt + size_t(hb) * khs;
            const int key0 = hb * BH, nkey = std::max(0, std::min(BH, nk - key0));
            const float* ks = a.k + int64_t(key0) * a.ldk + h * hd;
            if constexpr (PAIRS) {  // the rows as pairs in vr (free until v is packed), transposed
              for (int r = 0; r < nkey; r++) {
                if (r + kAttPrefetchRows < nkey)
                  prefetch_bytes(reinterpret_cast<uintptr_t>(ks + int64_t(r + kAttPrefetchRows) * a.ldk), hd * int(sizeof(float)));
                for (int d = 0; d < hd; d += W)
                  Tr::store_bf16(V::load_unaligned(ks + int64_t(r) * a.ldk + d), vr + r * (hd / 2) + d / 2);
              }
              if (nkey > 0) transpose(vr, nkey, hd / 2, hd / 2, dst, BH);
            } else if (nkey > 0) {
              transpose(ks, nkey, hd, a.ldk, dst, BH);
            }
            for (int j = 0; j < khs / BH; j++)
              for (int kk = nkey; kk < BH; kk++) dst[j * BH + kk] = 0.0f;
            if constexpr (ROUND)
              for (int j = 0; j < khs; j += W) round_bf16(V::load_aligned(dst + j)).store_aligned(dst + j);
          }
          if constexpr (PAIRS) {  // key pairs of v, an odd last key paired with zeros
            for (int i = 0; 2 * i < nk; i++) {
              const float* v0 = a.v + int64_t(2 * i) * a.ldv + h * hd;
              for (int r = 2 * i + kAttPrefetchRows; r < std::min(nk, 2 * i + kAttPrefetchRows + 2); r++)
                prefetch_bytes(reinterpret_cast<uintptr_t>(a.v + int64_t(r) * a.ldv + h * hd), hd * int(sizeof(float)));
              const float* v1 = 2 * i + 1 < nk ? v0 + a.ldv : nullptr;
              for (int d = 0; d < hd; d += W) Tr::interleave_bf16(v0 + d, v1 ? v1 + d : nullptr, vr + size_t(i) * hd + d);
            }
          } else if (ROUND || copy_v) {  // v rows contiguous (ROUND: rounded)
            for (int r = 0; r < nk; r++)
              for (int d = 0; d < hd; d += W) {
                const V x = V::load_unaligned(a.v + int64_t(r) * a.ldv + h * hd + d);
                (ROUND ? round_bf16(x) : x).store_aligned(vr + size_t(r) * hd + d);
              }
          }
          cur = h;
        }
        const int q0 = qb * BQ, nq = std::min(BQ, a.n_q - q0);
        // The next query block's rows (a page or more apart, as k's) and its output rows,
        // fetched while this one runs.
        for (int i = q0 + BQ; i < std::min(a.n_q, q0 + 2 * BQ); i++) {
          prefetch_bytes(reinterpret_cast<uintptr_t>(a.q + int64_t(i) * a.ldq + h * hd), hd * int(sizeof(float)));
          prefetch_bytes_for_write(reinterpret_cast<uintptr_t>(a.out + int64_t(i) * a.ldo + h * hd), hd * int(sizeof(float)));
        }
        const float* qr[BQ];
        float mrow[BQ], lrow[BQ], alpha[BQ], gq[BQ];
        V lsum[BQ];  // each row's running sum of exponentials, reduced after the last block
        for (int i = 0; i < BQ; i++) {
          const int qi = q0 + std::min(i, nq - 1);
          qr[i] = a.q + int64_t(qi) * a.ldq + h * hd;
          if constexpr (PAIRS) {
            for (int d = 0; d < hd; d += W) Tr::store_bf16(V::load_unaligned(qr[i] + d), qbuf + i * (hd / 2) + d / 2);
            qr[i] = qbuf + i * (hd / 2);
          } else if constexpr (ROUND) {
            for (int d = 0; d < hd; d += W) round_bf16(V::load_unaligned(qr[i] + d)).store_aligned(qbuf + i * hd + d);
            qr[i] = qbuf + i * hd;
          }
          mrow[i] = -INFINITY;
          lsum[i] = V(0.0f);
          gq[i] = a.pair_g ? 1.0f - a.pair_g[qi] : 0.0f;
        }
        for (int kbk = 0; kbk < nkb; kbk++) {
          const int key0 = kbk * BK;
          const int nkv = std::min(BK, nk - key0), nv = (nkv + W - 1) / W;  // keys, vectors
          const bool add_bias = a.key_bias || nkv != nv * W;
          // Each row's max over this block. The two halves' score calls are written out: as a
          // loop over KH they measured a few percent slower at 197 keys (not unrolled).
          static_assert(KH == 2, "two halves per key block, written out below");
          float bmax[BQ];
          const int nv0 = std::min(nv, BKV);
          att_scores_upto<PAIRS>(nv0, qr, hd, kt + size_t(kbk) * KH * khs, vscale,
                                 add_bias ? kbias + key0 : nullptr, s, bmax);
          if (nv > BKV) {
            float bmax1[BQ];
            att_scores_upto<PAIRS>(nv - BKV, qr, hd, kt + (size_t(kbk) * KH + 1) * khs, vscale,
                                   add_bias ? kbias + key0 + BH : nullptr, s + BH, bmax1);
            for (int i = 0; i < BQ; i++) bmax[i] = std::max(bmax[i], bmax1[i]);
          }
          for (int i = 0; i < BQ; i++) {
            if (pair_log) {
              V mx(-INFINITY);
              for (int v = 0; v < nv; v++) {
                const V f = xsimd::max(veps, one - V(gq[i]) * V::load_aligned(gpad + key0 + v * W));
                const V x = vfma(vbeta, xsimd::log(f), V::load_aligned(s + i * BK + v * W));
                x.store_aligned(s + i * BK + v * W);
                mx = xsimd::max(mx, x);
              }
              bmax[i] = Tr::hmax(mx);
            }
            const float m = std::max(mrow[i], bmax[i]);
            alpha[i] = m == mrow[i] ? 1.0f : std::exp2(mrow[i] - m);  // max unchanged: no rescale
            mrow[i] = m;
            if (probe) mblk[i * nkb + kbk] = m;
            V sum(0.0f);
            // No key of the row seen yet (all masked so far): 0, so that their exponentials
            // are exp2(-inf) = 0, not exp2(-inf - -inf) = NaN.
            const V vm(m == -INFINITY ? 0.0f : m);
            // The loop's pointers and flags as locals: read through the lambda's references,
            // they are reloaded after every vector store (which may alias them).
            float* const srow = s + i * BK;
            float* const prow = PAIRS ? pp + i * (BK / 2) : nullptr;
            float* const lgrow = probe ? lg + size_t(i) * nkp + key0 : nullptr;
            const float* const grow = pair_mul ? gpad + key0 : nullptr;
            const V vgq(gq[i]);
            for (int v = 0; v < nv; v++) {
              V e = exp2_nonpos(V::load_aligned(srow + v * W) - vm);
              if (grow) e *= xsimd::max(veps, one - vgq * V::load_aligned(grow + v * W));
              if constexpr (PAIRS)
                Tr::store_bf16(e, prow + v * (W / 2));
              else
                (ROUND ? round_bf16(e) : e).store_aligned(srow + v * W);
              if (lgrow) e.store_aligned(lgrow + v * W);
              sum += e;
            }
            lsum[i] = vfma(lsum[i], V(alpha[i]), sum);
          }
          for (int d0 = 0; d0 < hd; d0 += DC * W) {
            const int nc = std::min(DC, (hd - d0) / W);
            const float* al = kbk > 0 ? alpha : nullptr;
            if constexpr (PAIRS)
              att_pv_upto<DC, true>(nc, pp, BK / 2, (nkv + 1) / 2, vr + size_t(key0 / 2) * hd + d0,
                                    hd, o + d0, hd, al);
            else if (ROUND || copy_v)
              att_pv_upto<DC, false>(nc, s, BK, nkv, vr + size_t(key0) * hd + d0, hd, o + d0, hd, al);
            else
              att_pv_upto<DC, false>(nc, s, BK, nkv, a.v + int64_t(key0) * a.ldv + h * hd + d0,
                                     a.ldv, o + d0, hd, al);
          }
        }
        for (int i = 0; i < nq; i++) lrow[i] = xsimd::hadd(lsum[i]);
        for (int i = 0; i < nq; i++) {
          const float r = (a.row_scale ? a.row_scale[q0 + i] : 1.0f) / lrow[i];
          float* dst = a.out + int64_t(q0 + i) * a.ldo + h * hd;
          for (int d = 0; d < hd; d += W) (V::load_aligned(o + i * hd + d) * V(r)).store_unaligned(dst + d);
        }
        if (probe) {  // p = e * exp(m_block - m_final) / l: one scalar exp per key block
          for (int i = 0; i < nq; i++) {
            const float* li = lg + size_t(i) * nkp;
            for (int kbk = 0; kbk < nkb; kbk++) {
              const V f(std::exp2(mblk[i * nkb + kbk] - mrow[i]) / lrow[i]);
              for (int kk = kbk * BK; kk < std::min((kbk + 1) * BK, nk); kk += W)
                vfma(V::load_aligned(li + kk), f, V::load_aligned(ps + kk)).store_aligned(ps + kk);
            }
          }
        }
      };
      auto run_items = [&](int64_t lo, int64_t hi) __attribute__((always_inline)) {
        for (int64_t item = lo; item < hi; item++) query_block(int(item / nqb), int(item % nqb));
      };
      auto run_chunk = [&](int64_t c) {  // the probe: its items, its own row of sums
        ps = chunk_sums + size_t(c) * nkp;
        std::fill(ps, ps + nkp, 0.0f);
        run_items(n_items * c / n_chunks, n_items * (c + 1) / n_chunks);
      };
      // The static ranges, the faster threads then taking from the others' ends.
      if (probe) {  // whole chunks
        ranges.share(t, nt, n_chunks, 1, 1, [&](int64_t lo, int64_t hi) {
          for (int64_t c = lo; c < hi; c++) run_chunk(c);
        });
      } else {
        // Runs of 16 query blocks (each take is a fence, which waits for the output stores of
        // the run before: with 4, a few percent of the 197-key attentions); a thief transposes
        // K for its first item of a head, worth a few query blocks, so it leaves a range with
        // fewer than 8 to its owner.
        ranges.share(t, nt, n_items, 16, 8, run_items);
      }
    }
    if (probe)  // in chunk order: the same bits whoever ran which chunk
      for (int64_t c = 0; c < n_chunks; c++) {
        const float* cs = chunk_sums + size_t(c) * nkp;
        for (int kk = 0; kk < nk; kk++) a.key_prob_sum[kk] += cs[kk];
      }
  }

  // ---- RoPE2D -------------------------------------------------------------------------------
  //
  // Same arithmetic as rope2d_generic, vectorised over the pair index j within each head (in
  // 4-lane vectors, Tr::V4, where Q is not a multiple of the variant's width): the angles'
  // cos/sin by scalar std::cos/std::sin of p * theta_j as the reference, products and sums
  // unfused, fp16 rounding by the hardware's round-to-nearest-even conversions (exact).
  // Positions are patch-grid coordinates, so the cos/sin are computed once per distinct p
  // (a table over [min p, max p]) rather than for every row, when that range is small.
  static constexpr int kRopeTableRows = 128;
  static void rope2d(float* x, int64_t rows, int64_t ldx, int n_heads, int head_dim,
                     const int32_t* pos, float base, float f0, bool fp16_round_io) {
    const int Q = head_dim / 4;
    if (head_dim % 4 != 0 || Q > 64 || Q < 1)
      return rope2d_generic(x, rows, ldx, n_heads, head_dim, pos, base, f0, fp16_round_io);
    float theta[64];
    for (int j = 0; j < Q; j++) theta[j] = f0 * (1.0f / std::pow(base, float(j) / float(Q)));
    const int Qp = (Q + 15) / 16 * 16;  // table row stride: 64-byte aligned rows
    int32_t p_lo = 0, p_hi = -1;
    if (rows > 0) {
      p_lo = p_hi = pos[0];
      for (int64_t i = 0; i < 2 * rows; i++) {
        p_lo = std::min(p_lo, pos[i]);
        p_hi = std::max(p_hi, pos[i]);
      }
    }
    const int64_t n_p = int64_t(p_hi) - p_lo + 1;  // table rows; a row has two positions
    const bool use_table = n_p <= kRopeTableRows && n_p <= 2 * rows;
    alignas(64) float cos_t[kRopeTableRows * 64], sin_t[kRopeTableRows * 64];
    if (use_table)
      for (int32_t p = p_lo; p <= p_hi; p++)
        for (int j = 0; j < Q; j++) {
          const float ang = float(p) * theta[j];
          cos_t[(p - p_lo) * Qp + j] = std::cos(ang);
          sin_t[(p - p_lo) * Qp + j] = std::sin(ang);
        }
    const RopeTables tab{theta, use_table ? cos_t : nullptr, use_table ? sin_t : nullptr, Qp, p_lo};
    if constexpr (HasV4<Tr>::value) {
      if (Q % W != 0)
        return rope_rows<typename Tr::V4>(x, rows, ldx, n_heads, head_dim, pos, tab, fp16_round_io);
    }
    rope_rows<V>(x, rows, ldx, n_heads, head_dim, pos, tab, fp16_round_io);
  }
  // The angles: theta[j], and (when the positions' range is small) cos / sin tables of Qp
  // floats per position from p_lo.
  struct RopeTables {
    const float* theta;
    const float* cos_t;  // null: computed per row
    const float* sin_t;
    int Qp;
    int32_t p_lo;
  };
  // Every row's pairs in vectors of VB.
  template <class VB>
  static void rope_rows(float* x, int64_t rows, int64_t ldx, int n_heads, int head_dim,
                        const int32_t* pos, const RopeTables& tab, bool fp16_round_io) {
    const int Q = head_dim / 4;
#pragma omp parallel for schedule(static) num_threads(threads_for(double(rows) * n_heads * head_dim * 4))
    for (int64_t r = 0; r < rows; r++) {
      float* xr = x + r * ldx;
      alignas(64) float cs_row[2][64], sn_row[2][64];
      const float* cs[2];
      const float* sn[2];
      for (int half = 0; half < 2; half++) {
        if (tab.cos_t) {
          cs[half] = tab.cos_t + (pos[2 * r + half] - tab.p_lo) * tab.Qp;
          sn[half] = tab.sin_t + (pos[2 * r + half] - tab.p_lo) * tab.Qp;
          continue;
        }
        const float p = float(pos[2 * r + half]);
        for (int j = 0; j < Q; j++) {
          const float ang = p * tab.theta[j];
          cs_row[half][j] = std::cos(ang);
          sn_row[half][j] = std::sin(ang);
        }
        cs[half] = cs_row[half];
        sn[half] = sn_row[half];
      }
      for (int h = 0; h < n_heads; h++)
        for (int half = 0; half < 2; half++)
          rope_pairs<VB>(xr + h * head_dim + half * 2 * Q, Q, cs[half], sn[half], fp16_round_io);
    }
  }
  // The pairs (u[j], u[j + Q]), j < Q, rotated by the angles' cos c[j] and sin s[j], in vectors
  // of VB (the variant's V, or Tr::V4 when Q is not a multiple of V's width: 16 heads of 48
  // give Q = 12), then one at a time.
  template <class VB>
  __attribute__((always_inline)) static inline void rope_pairs(float* u, int Q, const float* c, const float* s, bool fp16_round_io) {
    constexpr int VW = int(VB::size);
    int j = 0;
    for (; j + VW <= Q; j += VW) {
      VB a = VB::load_unaligned(u + j), b = VB::load_unaligned(u + j + Q);
      if (fp16_round_io) { a = Tr::fp16_round(a); b = Tr::fp16_round(b); }
      const VB cv = VB::load_aligned(c + j), sv = VB::load_aligned(s + j);  // rows 64-byte aligned
      const VB ac = a * cv, bs = b * sv, bc = b * cv, as = a * sv;
      VB na = ac - bs, nb = bc + as;
      if (fp16_round_io) { na = Tr::fp16_round(na); nb = Tr::fp16_round(nb); }
      na.store_unaligned(u + j);
      nb.store_unaligned(u + j + Q);
    }
    for (; j < Q; j++) {
      float a = u[j], b = u[j + Q];
      if (fp16_round_io) { a = fp16_round(a); b = fp16_round(b); }
      const float ac = a * c[j], bs = b * s[j], bc = b * c[j], as = a * s[j];
      float na = ac - bs, nb = bc + as;
      if (fp16_round_io) { na = fp16_round(na); nb = fp16_round(nb); }
      u[j] = na;
      u[j + Q] = nb;
    }
  }

  // ---- layernorm, GELU, SiLU --------------------------------------------------------------

  static void layernorm(const float* x, int64_t rows, int64_t ldx, int64_t C, const float* w,
                        const float* b, float eps, float* y, int64_t ldy, const float* ms,
                        const float* mh) {
#pragma omp parallel for schedule(static) num_threads(threads_for(double(rows) * C * 4))
    for (int64_t r = 0; r < rows; r++) layernorm_row(x + r * ldx, C, w, b, eps, ms, mh, y + r * ldy);
  }
  // One row of layernorm() (also the int8 path's layernorm_quantize, which must match it).
  static void layernorm_row(const float* xr, int64_t C, const float* w, const float* b, float eps,
                            const float* ms, const float* mh, float* yr) {
    V s0(0.0f);
    int64_t c = 0;
    for (; c + W <= C; c += W) s0 += V::load_unaligned(xr + c);
    double sum = double(xsimd::hadd(s0));
    for (; c < C; c++) sum += xr[c];
    const float m = float(sum / double(C));
    V v0(0.0f);
    const V vm(m);
    for (c = 0; c + W <= C; c += W) {
      const V d = V::load_unaligned(xr + c) - vm;
      v0 = vfma(d, d, v0);
    }
    double var = double(xsimd::hadd(v0));
    for (; c < C; c++) var += double(xr[c] - m) * double(xr[c] - m);
    var /= double(C);
    const float rstd = float(1.0 / std::sqrt(var + double(eps)));
    const V vr(rstd), one(1.0f);
    for (c = 0; c + W <= C; c += W) {
      V v = (V::load_unaligned(xr + c) - vm) * vr * V::load_unaligned(w + c) + V::load_unaligned(b + c);
      if (ms) v = vfma(v, one + V::load_unaligned(ms + c), V::load_unaligned(mh + c));
      v.store_unaligned(yr + c);
    }
    for (; c < C; c++) {
      float v = (xr[c] - m) * rstd * w[c] + b[c];
      if (ms) v = v * (1.0f + ms[c]) + mh[c];
      yr[c] = v;
    }
  }

  static void gelu(float* x, int64_t n) {
#pragma omp parallel num_threads(threads_for(double(n) * 16))
    {
      int64_t lo, hi;
      split_range(n, team_id(), team_size(), W, &lo, &hi);
      int64_t i = lo;
      for (; i + W <= hi; i += W) gelu_v(V::load_unaligned(x + i)).store_unaligned(x + i);
      for (; i < hi; i++) x[i] = gelu_exact(x[i]);
    }
  }

  static void silu(const float* x, float* y, int64_t n) {
    int64_t i = 0;
    const V one(1.0f);
    for (; i + W <= n; i += W) {
      const V v = V::load_unaligned(x + i);
      (v / (one + xsimd::exp(-v))).store_unaligned(y + i);
    }
    for (; i < n; i++) y[i] = x[i] / (1.0f + std::exp(-x[i]));
  }

  // ---- peak loop ---------------------------------------------------------------------------

  static double peak_f32(int threads) {
    constexpr int NA = 12;
    const int64_t iters = (200000000 / W + 63) / 64 * 64;  // ~25 ms per repetition
    double best = 0;
    for (int rep = 0; rep < 3; rep++) {
      const double t0 = peak_clock();
      float sink = 0;
#pragma omp parallel num_threads(threads) reduction(+ : sink)
      {
        V acc[NA];
        for (int i = 0; i < NA; i++) acc[i] = V(float(i) * 1e-3f);
        V b(0.999f), c(1e-4f);
        for (int64_t it = 0; it < iters; it += 64) {
          for (int u = 0; u < 64; u++)
            for (int i = 0; i < NA; i++) acc[i] = vfma(acc[i], b, c);
          peak_keep(b);
        }
        V s0 = acc[0];
        for (int i = 1; i < NA; i++) s0 += acc[i];
        sink += xsimd::hadd(s0);
      }
      const double t = peak_clock() - t0;
      if (sink == 12345.0f) best += 0;  // keep the loop
      best = std::max(best, double(iters) * NA * W * 2 * threads / t * 1e-9);
    }
    return best;
  }
  static IsaTable table(const char* name, const char* int8_path) {
    IsaTable t = isa_table_generic();
    t.name = name;
    t.linear = linear;
    t.attention = attention;
    t.conv2d = conv2d;
    t.layernorm = layernorm;
    t.gelu = gelu;
    t.silu = silu;
    t.conv_transpose_k_eq_s = conv_transpose_k_eq_s;
    t.rope2d = rope2d;
    t.upsample2x_bilinear_ac = upsample2x_bilinear_ac;
    t.transpose = transpose;
    t.int8_path = int8_path;
    t.peak_f32_gflops = peak_f32;
    return t;
  }
};

}  // namespace
}  // namespace kernels
}  // namespace mut3r
