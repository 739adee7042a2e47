// The plain estimator's tile program as one XLA FFI kernel for the CPU.
//
// It computes what the engine's XLA program computes for one tile (see
// jaxcons/_native/__init__.py for the contract): the consensus update of every path, the edge
// draws of the next step from counter-based Threefry-2x32 words or from each path's
// xoshiro128++ stream (the same words, so the same edge states, bit for bit), the per-path
// primitives of every step (X, the count word, ||d||^2), and the block statistics the caller
// defines from them (the "leaves": monomials of the primitives; the "columns": a leaf and a sum
// or max), reduced by the same fixed pairwise trees. Which statistics there are is the
// caller's (jaxcons._estimators.plain.MONOMIALS), not this file's. What it saves is memory
// traffic: the values of a few paths stay in registers through a whole step, where the XLA
// program streams every intermediate array of a tile through memory once per fused loop.
//
// The arithmetic is the XLA program's, operation for operation: the update is
// jaxcons._kernels.consensus_rows, the per-path values jaxcons._kernels.step_values and
// jaxcons._estimators.plain.plain_obs / monomial, the trees jaxcons._engine.reduce. It is
// compiled without fast-math and with -ffp-contract=off (no fused multiply-adds), so every
// variant gives the same bits on every CPU; XLA contracts multiply-adds into FMAs where the CPU
// has them, so the two programs agree to rounding.
//
// It is compiled once per instruction set (JAXCONS_ARCH, JAXCONS_VECTOR_BYTES: the register
// width the lane vectors are written for); dispatch.cc picks one at run time.

#include <cstdint>
#include <cstdlib>
#include <algorithm>
#include <cstring>
#include <new>
#include <tuple>
#include <type_traits>
#include <utility>
#include <vector>

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

#ifndef JAXCONS_ARCH
#define JAXCONS_ARCH generic
#endif
#ifndef JAXCONS_VECTOR_BYTES
#define JAXCONS_VECTOR_BYTES 16
#endif
#define JAXCONS_CAT2(a, b) a##_##b
#define JAXCONS_CAT(a, b) JAXCONS_CAT2(a, b)
#define JAXCONS_NS JAXCONS_CAT(jaxcons_plain, JAXCONS_ARCH)

namespace JAXCONS_NS {

constexpr int VB = JAXCONS_VECTOR_BYTES;  // bytes per register
constexpr int BL = 512;  // paths per statistics block (jaxcons._estimators.base.BLOCK)
// The largest graphs taken (jaxcons._native.MAX_NODES, MAX_EDGES): a block's states and edge
// states are n (BL + CW) and ceil(E / 32) (BL + CW) words (run_tile), its in-edge records 24
// bytes each
constexpr int64_t MAX_NODES = int64_t{1} << 24, MAX_EDGES = int64_t{1} << 26;
// Registers per state value in the update (update_observe): the paths of UNROLL registers share
// the loops over nodes and edges. Two with 32 registers (AVX-512), four with 16 (measured).
#ifndef JAXCONS_UNROLL
#define JAXCONS_UNROLL (JAXCONS_VECTOR_BYTES == 64 ? 2 : 4)
#endif
constexpr int UNROLL = JAXCONS_UNROLL;
constexpr uint32_t SIGN = 0x80000000u;
// AVX-512 compares unsigned lanes into a mask register; before it, x86 compares signed lanes
// only, and w >= t is NOT (t' > w') for the words with the sign bit flipped (t' = t ^ SIGN).
#if defined(__AVX512F__) && defined(__AVX512VL__) && JAXCONS_VECTOR_BYTES == 64
#define JAXCONS_UNSIGNED_COMPARE 1
constexpr bool FLIP = false;
#else
constexpr bool FLIP = true;
#endif
constexpr uint32_t PARITY = 0x1BD11BDAu;

// ------------------------------------------------------------------------------ lane vectors
// GCC vector types of one register: the loops over nodes, edges and groups are scalar loops
// around whole-vector operations, so the values of a few paths stay in registers through a step.
template <typename T, int N>
struct VecT {
  typedef T type __attribute__((vector_size(N * sizeof(T))));
};
template <typename T, int N>
using Vec = typename VecT<T, N>::type;

constexpr int HD = VB / 8;  // float64 lanes per register
using vD = Vec<double, HD>;

template <typename V, typename T>
static inline __attribute__((always_inline)) V load(const T* p) {
  V v;
  std::memcpy(&v, p, sizeof(V));
  return v;
}
template <typename V, typename T>
static inline __attribute__((always_inline)) void store(T* p, const V& v) {
  std::memcpy(p, &v, sizeof(V));
}
template <typename V, typename T>
static inline __attribute__((always_inline)) V splat(T a) {
  return V{} + a;
}

// The state's lanes: one register of F; its float64 values as NH registers of HD lanes.
// The bits of `f` as a `To` (a register-to-register move, or nothing).
template <typename To, typename From>
static inline __attribute__((always_inline)) To bits(const From& f) {
  static_assert(sizeof(To) == sizeof(From), "a bit copy between types of one size");
  To t;
  std::memcpy(&t, &f, sizeof(To));
  return t;
}

template <typename F>
struct Lanes {
  static constexpr int W = VB / static_cast<int>(sizeof(F));
  static constexpr int NH = W / HD;
  using V = Vec<F, W>;
  using U = Vec<uint32_t, W>;
  using I = Vec<std::conditional_t<sizeof(F) == 8, int64_t, int32_t>, W>;  // masks of V
};

// The paths of one chunk: the UNROLL registers that one pass over the nodes updates. A tile runs
// chunk by chunk, a segment of steps of a chunk in a row (run_tile), its states and edge states
// node by node, CW<F> apart: a chunk's two copies of the state are contiguous, small enough for
// the core's cache on graphs of a thousand nodes, and streamed in order on huge graphs (states
// BL apart put a chunk's values of every other node on a new page).
template <typename F>
constexpr int CW = UNROLL * Lanes<F>::W;

// Half `H` of a float32 state register in float64 (exact); a float64 register as it is.
template <int H, typename F>
static inline __attribute__((always_inline)) vD widen(const typename Lanes<F>::V& v) {
  if constexpr (Lanes<F>::NH == 1) {
    return v;
  } else {
#if defined(__AVX512F__) && JAXCONS_VECTOR_BYTES == 64
    // GCC's vector conversion (vcvtps2pd): GCC 12's _mm512_cvtps_pd warns of an uninitialised
    // operand inside its own header (a false positive, fixed in GCC 13)
    using H8 = Vec<float, HD>;
    H8 h;
    std::memcpy(&h, reinterpret_cast<const char*>(&v) + H * sizeof(H8), sizeof(H8));
    const vD d = __builtin_convertvector(h, vD);
#elif defined(__AVX__) && JAXCONS_VECTOR_BYTES == 32
    const __m256 r = reinterpret_cast<const __m256&>(v);
    const __m128 h = H == 0 ? _mm256_castps256_ps128(r) : _mm256_extractf128_ps(r, 1);
    const __m256d d = _mm256_cvtps_pd(h);
#elif defined(__SSE2__) && JAXCONS_VECTOR_BYTES == 16
    const __m128 r = reinterpret_cast<const __m128&>(v);
    const __m128d d = _mm_cvtps_pd(H == 0 ? r : _mm_movehl_ps(r, r));
#else
    vD d;
    for (int i = 0; i < HD; ++i) d[i] = static_cast<double>(v[H * HD + i]);
#endif
    return reinterpret_cast<const vD&>(d);
  }
}

// cnt - [t > w] lane by lane (unsigned; t and w with the sign bit flipped where FLIP).
template <typename U>
static inline __attribute__((always_inline)) U minus_above(U cnt, U t, U w) {
#ifdef JAXCONS_UNSIGNED_COMPARE
  // the lanes of a float32 state (64 bytes) or a float64 one (32 bytes, AVX-512VL)
  static_assert(sizeof(U) == 64 || sizeof(U) == 32, "AVX-512 lane vectors of 16 or 8 words");
  if constexpr (sizeof(U) == 64) {
    const __m512i c = bits<__m512i>(cnt);
    const __mmask16 k = _mm512_cmpgt_epu32_mask(bits<__m512i>(t), bits<__m512i>(w));
    return bits<U>(_mm512_mask_sub_epi32(c, k, c, _mm512_set1_epi32(1)));
  } else {
    const __m256i c = bits<__m256i>(cnt);
    const __mmask8 k = _mm256_cmpgt_epu32_mask(bits<__m256i>(t), bits<__m256i>(w));
    return bits<U>(_mm256_mask_sub_epi32(c, k, c, _mm256_set1_epi32(1)));
  }
#else
  using S = Vec<int32_t, sizeof(U) / 4>;
  return cnt + (U)((S)t > (S)w ? splat<S>(-1) : S{});
#endif
}

// Threefry-2x32 (jaxcons._engine.rng.threefry2x32), elementwise over lane vectors or scalars.
template <int R, typename U>
static inline __attribute__((always_inline)) void threefry(uint32_t k0, uint32_t k1, U& x0,
                                                           U& x1) {
  constexpr int ROT[8] = {13, 15, 26, 6, 17, 29, 16, 24};
  const uint32_t ks[3] = {k0, k1, k0 ^ k1 ^ PARITY};
  x0 += k0;
  x1 += k1;
#pragma GCC unroll 20
  for (int r = 0; r < R; ++r) {
    x0 += x1;
    const int s = ROT[r % 8];
    x1 = (x1 << s) | (x1 >> (32 - s));
    x1 ^= x0;
    if (r % 4 == 3) {
      const int j = (r + 1) / 4;
      x0 += ks[j % 3];
      x1 += ks[(j + 1) % 3] + static_cast<uint32_t>(j);
    }
  }
}

// Threefry-2x32 of NU independent counter pairs side by side (round by round), so that the NU
// chains of dependent operations overlap: one chain is bound by its latency.
template <int R, int NU, typename U>
static inline __attribute__((always_inline)) void threefry_n(uint32_t k0, uint32_t k1,
                                                             U (&x0)[NU], U (&x1)[NU]) {
  constexpr int ROT[8] = {13, 15, 26, 6, 17, 29, 16, 24};
  const uint32_t ks[3] = {k0, k1, k0 ^ k1 ^ PARITY};
#pragma GCC unroll 8
  for (int u = 0; u < NU; ++u) {
    x0[u] += k0;
    x1[u] += k1;
  }
#pragma GCC unroll 20
  for (int r = 0; r < R; ++r) {
    const int s = ROT[r % 8];
#pragma GCC unroll 8
    for (int u = 0; u < NU; ++u) {
      x0[u] += x1[u];
      x1[u] = (x1[u] << s) | (x1[u] >> (32 - s));
      x1[u] ^= x0[u];
    }
    if (r % 4 == 3) {
      const int j = (r + 1) / 4;
#pragma GCC unroll 8
      for (int u = 0; u < NU; ++u) {
        x0[u] += ks[j % 3];
        x1[u] += ks[(j + 1) % 3] + static_cast<uint32_t>(j);
      }
    }
  }
}

// xoshiro128++ (jaxcons._engine.rng_xoshiro.xoshiro128pp_next), elementwise over lane vectors:
// the next output of every lane's stream, and its state advanced.
template <typename U>
static inline __attribute__((always_inline)) U xoshiro_next(U (&s)[4]) {
  const U a = s[0] + s[3];
  const U out = ((a << 7) | (a >> 25)) + s[0];
  const U t = s[1] << 9;
  s[2] ^= s[0];
  s[3] ^= s[1];
  s[1] ^= s[2];
  s[0] ^= s[3];
  s[2] ^= t;
  s[3] = (s[3] << 11) | (s[3] >> 21);
  return out;
}

// The initial xoshiro128++ state of W paths (jaxcons._engine.rng_xoshiro.xoshiro_seed): words
// threefry-20(K_x, (p, 0)) and threefry-20(K_x, (p, 1)) of the path index p, K_x =
// threefry-20(key, (2^32 - 1, 2)); an all-zero state gets s0 = 1. `xs`: 4 rows, stride S.
template <typename U, int S>
static inline void xoshiro_seed(uint32_t kx0, uint32_t kx1, const uint32_t* __restrict index,
                                uint32_t* __restrict xs) {
  U a = load<U>(index), b = U{}, c = load<U>(index), d = U{} + 1u;
  threefry<20>(kx0, kx1, a, b);
  threefry<20>(kx0, kx1, c, d);
  const U zero = (a | b | c | d) == 0 ? U{} + 1u : U{};
  store(xs, a | zero);  // a == 0 where zero is 1
  store(xs + S, b);
  store(xs + 2 * S, c);
  store(xs + 3 * S, d);
}

// ------------------------------------------------------------------------------ configuration
// The statistics of a block: the caller's monomials of the per-path primitives (X, the count
// word, ||d||^2; jaxcons._estimators.plain.PRIMITIVES), each reduced by a sum or max tree.
constexpr int NPRIM = 3;
// A leaf that is one primitive to a power up to MAX_INLINE is computed inside the trees that
// read it (from the primitive's values); any other is computed once per block into a buffer.
constexpr int MAX_INLINE = 4;
struct Leaf {
  int64_t exps[NPRIM];  // the exponent of each primitive
  int prim;             // the one primitive of the monomial (power <= MAX_INLINE), else -1
  int power;            // the power the trees raise the leaf's values to (1 if stored)
  bool stored;          // computed into the leaf buffer (not inline)
};
// Columns reduced together: up to CHUNK of them with the same op and power, one load per
// leaf register
constexpr int CHUNK = 4;
struct Chunk {
  bool max;  // the op: max, else sum
  int power;
  int count;
  int leaf[CHUNK];     // the leaf of each column
  int64_t col[CHUNK];  // its index in the output
};
// All the columns of one primitive's inline leaves in one pass (one load per register of the
// primitive, its powers shared between the columns): the columns of a signature (SIGNATURES),
// in the signature's order.
constexpr int MAX_FUSED = 4;
struct Pass {
  int prim;
  int sig;                 // the index of the signature in SIGNATURES
  int64_t col[MAX_FUSED];  // each column's index in the output
};
struct Plan {
  std::vector<Leaf> leaves;
  std::vector<Pass> passes;  // the fused passes, then the chunks of the other columns
  std::vector<Chunk> chunks;
  bool stored = false;  // a leaf is stored
  int top = -1;  // the leaf of the tail column (lane maxima), -1: none
  int64_t ncol = 0;
};

template <typename F>
struct Config {
  int64_t n, e, words_per_step, group;
  double eps, count_scale;
  Plan plan;
  // in-edges of every node in edge order (CSR: node i's are in[in_ptr[i] .. in_ptr[i + 1]]),
  // one record each: source offset in the state, mask word offset, bit mask, weight
  struct In {
    int64_t src, word;
    uint32_t mask;
    F w;
  };
  std::vector<int64_t> in_ptr;
  std::vector<In> in;
};

// ---------------------------------------------------------------------------- step of W paths
// x <- (1 - s deg) x + s acc per node (consensus_rows: in-edges in edge order, deg and acc start
// from their first term) for the U * W paths at `x` (node stride CW<F>; U registers side by side,
// so that the loops over nodes and edges run once for all of them), and the observation of the
// new state (step_values, plain_obs) into ox, oc, od. `m == nullptr`: no update (state 0).
#define JAXCONS_FOR_U _Pragma("GCC unroll 4") for (int u = 0; u < U; ++u)
template <typename F, int U>
static inline __attribute__((always_inline)) void update_observe(
    const Config<F>& c, const F* __restrict x, F* __restrict xn, const uint32_t* __restrict m,
    F s, const double* __restrict valid, double* __restrict ox, double* __restrict oc,
    double* __restrict od) {
  using L = Lanes<F>;
  using V = typename L::V;
  constexpr int W = L::W;
  constexpr int NH = L::NH;
  const V zero = V{};
  const V one = splat<V>(F(1));
  const V vs = splat<V>(s);
  const int64_t n = c.n;
  // node i's new state (stored to xn unless m is null)
  auto node = [&](int64_t i, V* out) __attribute__((always_inline)) {
    JAXCONS_FOR_U out[u] = load<V>(x + i * CW<F> + u * W);
    if (m == nullptr) return;
    const int64_t t0 = c.in_ptr[i], t1 = c.in_ptr[i + 1];
    if (t0 != t1) {
      V deg[U], acc[U];
      const typename Config<F>::In* __restrict ins = c.in.data();
      // in-edge t's terms of register u: be = w [edge on], bx = be x_src
      auto term = [&](int64_t t, int u, V& be, V& bx) __attribute__((always_inline)) {
        const typename Config<F>::In e = ins[t];
        const V xj = load<V>(x + e.src + u * W);
        const typename L::U me = load<typename L::U>(m + e.word + u * W);
        const auto on = __builtin_convertvector(me & e.mask, typename L::I);
        be = on != 0 ? splat<V>(e.w) : zero;
        bx = be * xj;
      };
      JAXCONS_FOR_U term(t0, u, deg[u], acc[u]);  // deg and acc start from their first term
      for (int64_t t = t0 + 1; t < t1; ++t) {
        JAXCONS_FOR_U {
          V be, bx;
          term(t, u, be, bx);
          deg[u] = deg[u] + be;
          acc[u] = acc[u] + bx;
        }
      }
      JAXCONS_FOR_U out[u] = (one - vs * deg[u]) * out[u] + vs * acc[u];
    }
    JAXCONS_FOR_U store(xn + i * CW<F> + u * W, out[u]);
  };
  V hi[U], lo[U];
  vD tot0[U], tot1[U];
  // float32 states of up to CACHE nodes keep their float64 halves for the second pass
  constexpr int CACHE = NH == 2 ? 16 : 1;
  const bool cached = NH == 2 && n <= CACHE;
  vD wide[CACHE][U][NH];
  {
    V first[U];
    node(0, first);
    JAXCONS_FOR_U {
      hi[u] = first[u];
      lo[u] = first[u];
      tot0[u] = widen<0, F>(first[u]);
      if constexpr (NH == 2) {
        tot1[u] = widen<1, F>(first[u]);
        if (cached) {
          wide[0][u][0] = tot0[u];
          wide[0][u][1] = tot1[u];
        }
      }
    }
  }
  for (int64_t i = 1; i < n; ++i) {
    V out[U];
    node(i, out);
    JAXCONS_FOR_U {
      hi[u] = out[u] > hi[u] ? out[u] : hi[u];
      lo[u] = out[u] < lo[u] ? out[u] : lo[u];
      const vD w0 = widen<0, F>(out[u]);
      tot0[u] = tot0[u] + w0;
      if constexpr (NH == 2) {
        const vD w1 = widen<1, F>(out[u]);
        tot1[u] = tot1[u] + w1;
        if (cached) {
          wide[i][u][0] = w0;
          wide[i][u][1] = w1;
        }
      }
    }
  }
  const F* st = m != nullptr ? xn : x;
  // read once: the stores below may alias c (they are typeless, memcpy) and would reload them
  const vD eps = splat<vD>(c.eps), scale = splat<vD>(c.count_scale);
  const bool pow2 = (n & (n - 1)) == 0;
  const double inv = 1.0 / static_cast<double>(n), nd = static_cast<double>(n);
  const vD vz{};
  // step_values: the mean is tot * (1/n) for a power of two n (exact), else tot / n
  vD mean[U][NH], d2[U][NH] = {};  // d2: set at node 0
  JAXCONS_FOR_U {
#pragma GCC unroll 2
    for (int h = 0; h < NH; ++h) {
      const vD tot = h == 0 ? tot0[u] : tot1[u];
      mean[u][h] = pow2 ? tot * inv : tot / nd;
    }
  }
  // ||d||^2 = sum_i (x_i - mean)^2, node by node in order; the loop over nodes is the outer
  // one, so that the 2 U sums (independent chains of dependent adds) advance side by side
  for (int64_t i = 0; i < n; ++i) {
    JAXCONS_FOR_U {
      vD xw[NH];
      if (cached) {
#pragma GCC unroll 2
        for (int h = 0; h < NH; ++h) xw[h] = wide[i][u][h];
      } else {
        const V xi = load<V>(st + i * CW<F> + u * W);
        xw[0] = widen<0, F>(xi);
        if constexpr (NH == 2) xw[NH - 1] = widen<NH - 1, F>(xi);
      }
#pragma GCC unroll 2
      for (int h = 0; h < NH; ++h) {
        const vD r = xw[h] - mean[u][h];
        d2[u][h] = i == 0 ? r * r : d2[u][h] + r * r;
      }
    }
  }
  JAXCONS_FOR_U {
    // jnp.maximum/minimum order -0 below +0, so X = hi - lo is never -0: adding +0 turns the
    // -0 that a plain compare can leave (hi = -0, lo = +0) into +0 and changes nothing else.
    // The rest is done in float64, where every float32 value is exact.
    const V bigf = (hi[u] - lo[u]) + zero;
#pragma GCC unroll 2
    for (int h = 0; h < NH; ++h) {
      const vD tot = h == 0 ? tot0[u] : tot1[u];
      const vD big = h == 0 ? widen<0, F>(bigf) : widen<NH - 1, F>(bigf);
      // 0 where the path is used, else NaN. A non-finite entry makes the float64 sum of the
      // state non-finite, and X with it (jnp.maximum/minimum propagate NaN); a float32 state's
      // sum cannot overflow, a float64 state's overflowing sum gives a non-finite ||d||^2.
      vD z = (tot - tot) + (big - big);
      if constexpr (sizeof(F) == 8) z = z + (big * big - big * big) + (d2[u][h] - d2[u][h]);
      const int off = u * W + h * HD;
      const vD used = z == 0.0 ? load<vD>(valid + off) : vz;  // 1 where used, else 0
      const vD below = big <= eps ? used : vz;
      store(ox + off, used != 0.0 ? big : vz);
      store(oc + off, used + below * scale);  // 1 + scale [X <= eps] where used
      // equal entries (X = 0): d = 0, whatever the rounding of their mean (step_values)
      store(od + off, used != 0.0 && big != 0.0 ? d2[u][h] : vz);
    }
  }
}

// The packed edge states of the next step for the W paths at `m` (-> `nm`; word stride CW<F>).
// The group words come from the step key (k0, k1) by Threefry (XO false: word g of a path is
// half g % 2 of the block (index, g / 2)) or, XO true, are the next outputs of every path's
// xoshiro128++ stream, whose state is at `xs` (4 rows, stride CW<F>; advanced in place).
// `table` is (words_per_step, rows, 2^G) uint32: per group and row (the previous mode of the
// group for chains, else one row), the group's cumulative thresholds and, in the last slot,
// the cap of its mode count (G > 1), or (threshold, always) for one-edge groups
// (jaxcons._native.draw_tables).
template <typename F, int ROUNDS, int G, bool MARKOV, int NU, bool XO>
static inline __attribute__((always_inline)) void draw(const Config<F>& c,
                                                       const uint32_t* __restrict index,
                                                       const uint32_t* __restrict m,
                                                       uint32_t* __restrict nm, uint32_t k0,
                                                       uint32_t k1,
                                                       const uint32_t* __restrict table,
                                                       const uint32_t* __restrict perm,
                                                       uint32_t* __restrict xs) {
  using U = typename Lanes<F>::U;
  constexpr int W = Lanes<F>::W;
  constexpr int SLOTS = 1 << G;
  constexpr int ROWS = MARKOV ? SLOTS : 1;
  const int64_t nw = c.words_per_step;
  const int64_t nmw = (c.e + 31) / 32;
  // the carry is built word by word: the groups of word w are w * PER .. (w + 1) * PER - 1
  // (G divides 32, and PER is even: the two words of one Threefry block share a carry word)
  constexpr int64_t PER = 32 / G;
  const U ones = splat<U>(1u);
  // group g's edge states of register u from its word wv, shifted to their place in the word
  auto group = [&](int u, int64_t g, const U wv) __attribute__((always_inline)) -> U {
    const int64_t e0 = g * G;
    const int64_t word = e0 / 32;
    const uint32_t sh = static_cast<uint32_t>(e0 % 32);
    const uint32_t* __restrict tab = table + g * ROWS * SLOTS;
    const U wc = FLIP ? wv ^ SIGN : wv;  // the word as minus_above compares it
    U bits;
    if constexpr (G == 1) {
      if constexpr (MARKOV) {
        const U on = (load<U>(m + word * CW<F> + u * W) >> sh) & 1u;
        const U t = on != 0 ? splat<U>(tab[2]) : splat<U>(tab[0]);
        const U a = on != 0 ? splat<U>(tab[3]) : splat<U>(tab[1]);
        bits = (wv < t ? ones : U{}) | a;
      } else {
        bits = (wv < tab[0] ? ones : U{}) | tab[1];
      }
    } else if constexpr (MARKOV) {
      static_assert(G == 2, "two-state chains are drawn in pairs at most");
      // the row of the previous pair mode r (0..3) per lane, by a lane permutation of the
      // table's column j (`rows`: lane r holds row r's entry j)
      const U r = (load<U>(m + word * CW<F> + u * W) >> sh) & 3u;
      U cnt{};
      if constexpr (W >= 4) {
        // rows j < SLOTS - 1 of perm hold the thresholds (sign bit flipped where FLIP)
        const uint32_t* __restrict rows = perm + g * SLOTS * W;
        cnt = splat<U>(static_cast<uint32_t>(SLOTS - 1));
#pragma GCC unroll 4
        for (int j = 0; j < SLOTS - 1; ++j)
          cnt = minus_above(cnt, __builtin_shuffle(load<U>(rows + j * W), r), wc);
        const U cap = __builtin_shuffle(load<U>(rows + (SLOTS - 1) * W), r);
        bits = cnt < cap ? cnt : cap;
      } else {  // fewer lanes than rows: a tree of selects on the bits of r (bit 0 first)
        const auto b0 = (r & 1u) != 0;
        const auto b1 = (r & 2u) != 0;
#pragma GCC unroll 4
        for (int j = 0; j < SLOTS; ++j) {
          const U lo = b0 ? splat<U>(tab[1 * SLOTS + j]) : splat<U>(tab[0 * SLOTS + j]);
          const U hi = b0 ? splat<U>(tab[3 * SLOTS + j]) : splat<U>(tab[2 * SLOTS + j]);
          const U t = b1 ? hi : lo;
          if (j < SLOTS - 1) {
            cnt += wv >= t ? ones : U{};
          } else {
            cnt = cnt < t ? cnt : t;  // the last slot is the cap
          }
        }
        bits = cnt;
      }
    } else {
      // the number of thresholds <= w: SLOTS - 1 minus the number above it
      U cnt = splat<U>(static_cast<uint32_t>(SLOTS - 1));
#pragma GCC unroll 16
      for (int j = 0; j < SLOTS - 1; ++j)
        cnt = minus_above(cnt, splat<U>(FLIP ? tab[j] ^ SIGN : tab[j]), wc);
      const uint32_t cap = tab[SLOTS - 1];
      bits = cnt < cap ? cnt : splat<U>(cap);
    }
    return bits << sh;
  };
  if constexpr (XO && VB == 64) {
    // 32 registers: the NU streams advance side by side (their chains of dependent operations
    // overlap), word by word
    U st[NU][4];
#pragma GCC unroll 8
    for (int u = 0; u < NU; ++u)
      for (int j = 0; j < 4; ++j) st[u][j] = load<U>(xs + j * CW<F> + u * W);
    for (int64_t w = 0; w < nmw; ++w) {
      U acc[NU] = {};
      for (int64_t g = w * PER; g < nw && g < (w + 1) * PER; ++g) {
#pragma GCC unroll 8
        for (int u = 0; u < NU; ++u) acc[u] |= group(u, g, xoshiro_next(st[u]));
      }
#pragma GCC unroll 8
      for (int u = 0; u < NU; ++u) store(nm + w * CW<F> + u * W, acc[u]);
    }
#pragma GCC unroll 8
    for (int u = 0; u < NU; ++u)
      for (int j = 0; j < 4; ++j) store(xs + j * CW<F> + u * W, st[u][j]);
  } else if constexpr (XO) {
    // 16 registers would not hold NU states: one stream at a time (measured 12-15% faster)
#pragma GCC unroll 8
    for (int u = 0; u < NU; ++u) {
      U st[4];
      for (int j = 0; j < 4; ++j) st[j] = load<U>(xs + j * CW<F> + u * W);
      for (int64_t w = 0; w < nmw; ++w) {
        U acc{};
        for (int64_t g = w * PER; g < nw && g < (w + 1) * PER; ++g)
          acc |= group(u, g, xoshiro_next(st));
        store(nm + w * CW<F> + u * W, acc);
      }
      for (int j = 0; j < 4; ++j) store(xs + j * CW<F> + u * W, st[j]);
    }
  } else {
    U idx[NU];
#pragma GCC unroll 8
    for (int u = 0; u < NU; ++u) idx[u] = load<U>(index + u * W);
    for (int64_t w = 0; w < nmw; ++w) {
      U acc[NU] = {};
      const int64_t g1 = nw < (w + 1) * PER ? nw : (w + 1) * PER;
      for (int64_t p = w * PER / 2; p < (g1 + 1) / 2; ++p) {
        U y0[NU], y1[NU];
#pragma GCC unroll 8
        for (int u = 0; u < NU; ++u) {
          y0[u] = idx[u];
          y1[u] = splat<U>(static_cast<uint32_t>(p));
        }
        threefry_n<ROUNDS, NU>(k0, k1, y0, y1);
        for (int64_t g = 2 * p; g < 2 * p + 2 && g < g1; ++g) {
#pragma GCC unroll 8
          for (int u = 0; u < NU; ++u) acc[u] |= group(u, g, g == 2 * p ? y0[u] : y1[u]);
        }
      }
#pragma GCC unroll 8
      for (int u = 0; u < NU; ++u) store(nm + w * CW<F> + u * W, acc[u]);
    }
  }
}

// ---------------------------------------------------------------------------- block reduction
// One column of a block (BL paths) by the fixed halving tree of jaxcons._engine.reduce: level
// h pairs path i with path i + h (first half op second half), h = BL/2, ..., 1. With NV = BL/HD
// registers, the levels h >= HD pair register j with register j + h/HD lane by lane, so the
// register holding the tree over paths {l + HD * j} is, with the bits of j taken from the lowest
// (the last level) to the highest (the first), T(p, b) = op(T(p, b + 1), T(p + 2^b, b + 1)).
constexpr int NV = BL / HD;
constexpr int LOG_NV = __builtin_ctz(NV);

struct Add {
  static inline __attribute__((always_inline)) vD op(vD a, vD b) { return a + b; }
  static inline __attribute__((always_inline)) double op(double a, double b) { return a + b; }
};
struct Max {  // the select of jaxcons._engine.reduce._max (a max column holds no NaN)
  static inline __attribute__((always_inline)) vD op(vD a, vD b) { return a >= b ? a : b; }
  static inline __attribute__((always_inline)) double op(double a, double b) {
    return a >= b ? a : b;
  }
};

// v^E for a compile-time E (the same products as `power`).
template <int E>
static inline __attribute__((always_inline)) vD power_of(vD v) {
  if constexpr (E == 1) {
    return v;
  } else if constexpr (E % 2 == 0) {
    return power_of<E / 2>(v * v);
  } else {
    return v * power_of<E / 2>(v * v);
  }
}

// The trees of N columns together (one leaf register of each per load): `v[j]` is column j's
// per-path values (BL of them), `Op` the columns' op.
template <int N>
struct Regs {
  vD v[N];
};

static inline __attribute__((always_inline)) void pin(vD& x) { asm volatile("" : "+x"(x)); }

// (The columns are expanded by parameter packs, not loops. Each pair of leaves passes through
// an empty asm statement, in order: left free, the compiler computes every leaf's power first
// and spills them, where the tree needs a few registers at a time.)
template <typename Op, int N, int E, int B, std::size_t... J>
static inline __attribute__((always_inline)) Regs<N> tree(const double* const* v, int p,
                                                          std::index_sequence<J...> js) {
  if constexpr (B == LOG_NV) {
    return Regs<N>{{power_of<E>(load<vD>(v[J] + p * HD))...}};
  } else {
    const Regs<N> a = tree<Op, N, E, B + 1>(v, p, js);
    const Regs<N> b = tree<Op, N, E, B + 1>(v, p + (1 << B), js);
    Regs<N> r{{Op::op(a.v[J], b.v[J])...}};
    if constexpr (B == LOG_NV - 1 && E > 1) (pin(r.v[J]), ...);
    return r;
  }
}

// The last levels, inside a register: lane i with lane i + h, h = HD/2, ..., 1.
template <typename Op>
static inline double lanes(const vD& r) {
  double u[HD];
  store(u, r);
  for (int h = HD / 2; h >= 1; h /= 2)
    for (int i = 0; i < h; ++i) u[i] = Op::op(u[i], u[i + h]);
  return u[0];
}

// The trees of N columns (values v[j]^E), into out[col[j] * stride].
template <typename Op, int N, int E>
static void columns(const double* const* v, const int64_t* col, double* out, int64_t stride) {
  const double* w[N];
  for (int j = 0; j < N; ++j) w[j] = v[j];
  const Regs<N> r = tree<Op, N, E, 0>(w, 0, std::make_index_sequence<N>{});
  for (int j = 0; j < N; ++j) out[col[j] * stride] = lanes<Op>(r.v[j]);
}

template <typename Op, int E>
static void columns_n(int n, const double* const* v, const int64_t* col, double* out,
                      int64_t stride) {
  switch (n) {
    case 1: return columns<Op, 1, E>(v, col, out, stride);
    case 2: return columns<Op, 2, E>(v, col, out, stride);
    case 3: return columns<Op, 3, E>(v, col, out, stride);
    default: return columns<Op, 4, E>(v, col, out, stride);
  }
}

template <typename Op>
static void columns_of(int n, int e, const double* const* v, const int64_t* col, double* out,
                       int64_t stride) {
  static_assert(MAX_INLINE == 4, "one case per inline power");
  switch (e) {
    case 1: return columns_n<Op, 1>(n, v, col, out, stride);
    case 2: return columns_n<Op, 2>(n, v, col, out, stride);
    case 3: return columns_n<Op, 3>(n, v, col, out, stride);
    default: return columns_n<Op, 4>(n, v, col, out, stride);
  }
}

// ------------------------------------------------------------- fused passes (column signatures)
// A column of a fused pass: the power E of the pass's primitive, reduced by a max (MAX) or sum.
template <int E, bool MAX>
struct Col {
  static constexpr int power = E;
  static constexpr bool max = MAX;
  using Op = std::conditional_t<MAX, Max, Add>;
};

// The trees of the columns Cs of one primitive together, from one load per register: the
// powers of a loaded register are common subexpressions of the columns (v^4 = (v v)(v v)
// reuses v v), so each is computed once. Every column's leaves and tree are those of `tree`
// (the same products, the same pairs in the same order): the same bits as the chunks.
template <typename... Cs>
struct Fused {
  static constexpr int N = sizeof...(Cs);
  static_assert(N <= MAX_FUSED, "a pass's columns fit Pass::col");
  using Cols = std::tuple<Cs...>;
  template <std::size_t J>
  using Op = typename std::tuple_element_t<J, Cols>::Op;

  template <int B, std::size_t... J>
  static inline __attribute__((always_inline)) Regs<N> tree(const double* __restrict v, int p,
                                                           std::index_sequence<J...> js) {
    if constexpr (B == LOG_NV) {
      const vD x = load<vD>(v + p * HD);
      return Regs<N>{{power_of<Cs::power>(x)...}};
    } else {
      const Regs<N> a = tree<B + 1>(v, p, js);
      const Regs<N> b = tree<B + 1>(v, p + (1 << B), js);
      return Regs<N>{{Op<J>::op(a.v[J], b.v[J])...}};
    }
  }

  template <std::size_t... J>
  static void run_(const double* v, const int64_t* col, double* out, int64_t stride,
                   std::index_sequence<J...> js) {
    const Regs<N> r = tree<0>(v, 0, js);
    ((out[col[J] * stride] = lanes<Op<J>>(r.v[J])), ...);
  }
  // The N columns of the values v (BL of them), into out[col[j] * stride].
  static void run(const double* v, const int64_t* col, double* out, int64_t stride) {
    run_(v, col, out, stride, std::make_index_sequence<N>{});
  }
  static constexpr int power[N] = {Cs::power...};
  static constexpr bool max[N] = {Cs::max...};
};

// The signatures compiled as fused passes: the columns of MONOMIALS by primitive (the count
// word; X: sum_X, sum_X2, max_X2, sum_X4; ||d||^2: sum_d2, max_d2, sum_d4), each in the order
// (power, sum before max) in which the plan matches them. A primitive whose columns match none
// of them is reduced by the chunks (the same bits, more passes).
struct Signature {
  int n;
  const int* power;
  const bool* max;
};
template <typename S>
constexpr Signature signature() {
  return Signature{S::N, S::power, S::max};
}
using SigCount = Fused<Col<1, false>>;
using SigX = Fused<Col<1, false>, Col<2, false>, Col<2, true>, Col<4, false>>;
using SigD = Fused<Col<1, false>, Col<1, true>, Col<2, false>>;
constexpr Signature SIGNATURES[] = {signature<SigCount>(), signature<SigX>(), signature<SigD>()};
// (reduce calls each signature's pass directly, in this order)
constexpr int NSIG = sizeof(SIGNATURES) / sizeof(SIGNATURES[0]);

// v^e, e >= 1, by binary powering, the lowest bit first (jaxcons._estimators.plain.power).
static inline __attribute__((always_inline)) vD power(vD v, int64_t e) {
  vD out = v, base = v;
  bool have = false;
  for (;;) {
    if (e & 1) {
      out = have ? out * base : base;
      have = true;
    }
    e >>= 1;
    if (e == 0) return out;
    base = base * base;
  }
}

// The distance between two leaves' values in the leaf buffer, and the first one's offset: not a
// multiple of 4096 bytes from the observation buffers, so that the loads of the primitives
// and the stores of the leaves never alias in the low 12 address bits (which stalls loads).
constexpr int64_t LEAF_STRIDE = BL + 40, LEAF_OFFSET = 40;

// Where the trees read each leaf (`at`, once per tile): a stored leaf's values in `buf`, or
// the values of an inline leaf's primitive.
static void leaf_places(const Plan& plan, const double* const* prim, double* buf,
                        const double** at) {
  for (std::size_t l = 0; l < plan.leaves.size(); ++l) {
    const Leaf& f = plan.leaves[l];
    at[l] = f.stored ? buf + LEAF_OFFSET + l * LEAF_STRIDE : prim[f.prim];
  }
}

// The stored leaves' values of a block, into `buf` (the product of the primitives' powers,
// left to right: jaxcons._estimators.plain.monomial).
static void leaf_values(const Plan& plan, const double* const* prim, double* __restrict buf) {
  for (std::size_t l = 0; l < plan.leaves.size(); ++l) {
    const Leaf& f = plan.leaves[l];
    if (!f.stored) continue;
    double* __restrict o = buf + LEAF_OFFSET + l * LEAF_STRIDE;
    for (int p = 0; p < BL; p += HD) {
      vD acc{};
      bool have = false;
      for (int i = 0; i < NPRIM; ++i) {
        if (f.exps[i] == 0) continue;
        const vD t = power(load<vD>(prim[i] + p), f.exps[i]);
        acc = have ? acc * t : t;
        have = true;
      }
      store(o + p, acc);
    }
  }
}

// The block's statistics, `stride` apart in `out` (in the caller's column order), from the
// primitives of its paths (`prim`; the leaves at `at`, leaf_places). The fused passes are
// direct calls (one per signature), which the compiler inlines here.
static void reduce(const Plan& plan, const double* const* prim, double* __restrict buf,
                   const double* const* at, double* out, int64_t stride) {
  if (plan.stored) leaf_values(plan, prim, buf);
  static_assert(NSIG == 3, "one case per signature");
  for (const Pass& f : plan.passes) {
    const double* v = prim[f.prim];
    switch (f.sig) {
      case 0: SigCount::run(v, f.col, out, stride); break;
      case 1: SigX::run(v, f.col, out, stride); break;
      default: SigD::run(v, f.col, out, stride); break;
    }
  }
  for (const Chunk& k : plan.chunks) {
    const double* v[CHUNK];
    for (int j = 0; j < k.count; ++j) v[j] = at[k.leaf[j]];
    if (k.max)
      columns_of<Max>(k.count, k.power, v, k.col, out, stride);
    else
      columns_of<Add>(k.count, k.power, v, k.col, out, stride);
  }
}

// The tail column of a block (jaxcons._engine.core.lane_maxima): entry l is the largest of the
// block's paths l, l + lanes, l + 2 lanes, ... (a maximum: the same bits in any order). Taken
// over at least WIDE running maxima first, then folded down to `lanes`: few lanes would
// otherwise be one long chain of dependent selects. lanes 0: no tail column.
static inline void lane_maxima(const double* __restrict od, int64_t lanes, double* out) {
  if (lanes <= 0) return;
  constexpr int64_t WIDE = 16;
  const int64_t w = lanes < WIDE ? WIDE : lanes;  // both powers of two: lanes divides w
  alignas(64) double acc[BL];
  for (int64_t l = 0; l < w; ++l) acc[l] = od[l];
  for (int64_t j = w; j < BL; j += w)
    for (int64_t l = 0; l < w; ++l) acc[l] = Max::op(acc[l], od[j + l]);
  for (int64_t l = 0; l < lanes; ++l) out[l] = acc[l];
  for (int64_t i = lanes; i < w; i += lanes)
    for (int64_t l = 0; l < lanes; ++l) out[l] = Max::op(out[l], acc[i + l]);
}

// ------------------------------------------------------------------------------------ a tile
// A zeroed work array aligned to a cache line (64 bytes): every register load of the lanes is
// then aligned (glibc's malloc aligns to 16 only; split loads measured 20% slower).
template <typename T>
class Buffer {
 public:
  explicit Buffer(int64_t n)
      : n_(n), p_(static_cast<T*>(std::aligned_alloc(64, ((n * sizeof(T) + 63) / 64) * 64))) {
    if (p_ == nullptr) throw std::bad_alloc();
    std::memset(static_cast<void*>(p_), 0, n * sizeof(T));
  }
  ~Buffer() { std::free(p_); }
  Buffer(const Buffer&) = delete;
  Buffer& operator=(const Buffer&) = delete;
  T* data() { return p_; }
  const T* data() const { return p_; }
  T& operator[](int64_t i) { return p_[i]; }
  void swap(Buffer& o) {
    std::swap(n_, o.n_);
    std::swap(p_, o.p_);
  }

 private:
  int64_t n_;
  T* p_;
};

// The rows of primitives held per segment of steps (run_tile): 3 SEGMENT BL doubles.
constexpr int64_t SEGMENT = 8;

// One tile, block by block (BL paths) and, inside a block, chunk by chunk (CW<F> paths): a chunk
// takes the steps of a segment (up to SEGMENT states) one after the other, its state and edge
// states in a pool of slots of the block (one slot more than there are chunks: each step writes
// the spare slot and frees the chunk's old one), and writes its paths' primitives of every state
// of the segment; the block's statistics of those states are then reduced row by row. Each
// path's values are computed as in a step-by-step loop (the same operations on the same values):
// the order of the chunks changes no bit.
template <typename F, int ROUNDS, int G, bool MARKOV, bool XO>
static void run_tile(const Config<F>& c, const uint32_t* key, const uint32_t* index,
                     const bool* valid, const F* x0, const uint32_t* table0, const F* steps,
                     int64_t K, const uint32_t* table, int64_t T, double* out, double* tail,
                     int64_t lanes) {
  constexpr int W = Lanes<F>::W;
  constexpr int C = CW<F>;
  constexpr int NC = BL / C;  // chunks per block
  const int64_t nb = T / BL;
  const int64_t tstride = nb * lanes;  // between steps of tail (K + 1, nb * lanes)
  const int64_t nmw = (c.e + 31) / 32;
  const int64_t stride = (K + 1) * nb;  // between columns of out (C, K + 1, nb)
  // slot sizes in elements, whole cache lines (every register load aligned)
  const int64_t xslot = ((c.n * C * static_cast<int64_t>(sizeof(F)) + 63) / 64) * 64 / sizeof(F);
  const int64_t mslot = ((nmw * C * 4 + 63) / 64) * 16;
  Buffer<F> xpool((NC + 1) * xslot);
  Buffer<uint32_t> mpool((NC + 1) * mslot), idx(BL);
  const int64_t rows = K + 1 < SEGMENT ? K + 1 : SEGMENT;
  Buffer<double> vld(BL), ox(rows * BL), oc(rows * BL), od(rows * BL);
  const int64_t nleaves = static_cast<int64_t>(c.plan.leaves.size());
  Buffer<double> leafbuf(LEAF_OFFSET + nleaves * LEAF_STRIDE);  // leaves that are not primitives
  std::vector<const double*> at(nleaves);
  Buffer<uint32_t> xs(XO ? NC * 4 * C : 1);  // the paths' xoshiro128++ states, chunk by chunk
  // the step keys K_k = threefry(key, (k, 0)), k = 0..K
  std::vector<uint32_t> keys(2 * (K + 1));
  for (int64_t k = 0; k <= K; ++k) {
    uint32_t k0 = static_cast<uint32_t>(k), k1 = 0;
    threefry<ROUNDS>(key[0], key[1], k0, k1);
    keys[2 * k] = k0;
    keys[2 * k + 1] = k1;
  }
  // chains in pairs: per group and slot j, the four rows' entries j in lanes 0..3 (draw)
  constexpr int SLOTS = 1 << G;
  std::vector<uint32_t> perm(MARKOV && G == 2 ? c.words_per_step * SLOTS * W : 1, 0u);
  if constexpr (MARKOV && G == 2 && W >= 4) {
    for (int64_t g = 0; g < c.words_per_step; ++g)
      for (int j = 0; j < SLOTS; ++j)
        for (int l = 0; l < W; ++l)
          perm[(g * SLOTS + j) * W + l] =
              table[(g * SLOTS + (l < 4 ? l : 0)) * SLOTS + j] ^
              (FLIP && j < SLOTS - 1 ? SIGN : 0u);
  }
  F* xc[NC];  // each chunk's state (a slot of xpool) and edge states (of mpool)
  uint32_t* mc[NC];
  for (int64_t b = 0; b < nb; ++b) {
    const int64_t off = b * BL;
    for (int l = 0; l < BL; ++l) {
      idx[l] = index[off + l];
      vld[l] = valid[off + l] ? 1.0 : 0.0;
    }
    F* xspare = xpool.data() + NC * xslot;
    uint32_t* mspare = mpool.data() + NC * mslot;
    for (int h = 0; h < NC; ++h) {
      xc[h] = xpool.data() + h * xslot;
      mc[h] = mpool.data() + h * mslot;
    }
    for (int64_t a = 0; a <= K; a += rows) {  // the states a .. z - 1 (row r: state a + r)
      const int64_t z = a + rows < K + 1 ? a + rows : K + 1;
      for (int h = 0; h < NC; ++h) {
        const int l = h * C;
        uint32_t* xsc = xs.data() + h * 4 * C;
        if (a == 0) {
          for (int64_t i = 0; i < c.n; ++i)
            std::memcpy(xc[h] + i * C, x0 + i * T + off + l, sizeof(F) * C);
          if constexpr (XO) {
            uint32_t kx0 = 0xFFFFFFFFu, kx1 = 2;  // the stream-seeding key K_x
            threefry<20>(key[0], key[1], kx0, kx1);
            for (int u = 0; u < C; u += W)
              xoshiro_seed<typename Lanes<F>::U, C>(kx0, kx1, idx.data() + l + u, xsc + u);
          }
          // b(0): the initial law's groups, drawn from the words of step 0 as independent edges
          for (int u = 0; u < C; u += W)
            draw<F, ROUNDS, G, false, 1, XO>(c, idx.data() + l + u, mspare + u, mc[h] + u,
                                             keys[0], keys[1], table0, nullptr, xsc + u);
          for (int u = 0; u < C; u += W)
            update_observe<F, 1>(c, xc[h] + u, nullptr, nullptr, F(0), vld.data() + l + u,
                                 ox.data() + l + u, oc.data() + l + u, od.data() + l + u);
        }
        for (int64_t st = a == 0 ? 1 : a; st < z; ++st) {
          // step k = st - 1 -> state st, its observation and the edge states of step st
          const int64_t k = st - 1, r = (st - a) * BL + l;
          update_observe<F, UNROLL>(c, xc[h], xspare, mc[h], steps[k], vld.data() + l,
                                    ox.data() + r, oc.data() + r, od.data() + r);
          if (st < K)
            draw<F, ROUNDS, G, MARKOV, UNROLL, XO>(c, idx.data() + l, mc[h], mspare,
                                                   keys[2 * st], keys[2 * st + 1], table,
                                                   perm.data(), xsc);
          std::swap(xc[h], xspare);
          if (st < K) std::swap(mc[h], mspare);
        }
      }
      for (int64_t st = a; st < z; ++st) {
        const int64_t r = (st - a) * BL;
        const double* prim[NPRIM] = {ox.data() + r, oc.data() + r, od.data() + r};
        leaf_places(c.plan, prim, leafbuf.data(), at.data());
        reduce(c.plan, prim, leafbuf.data(), at.data(), out + st * nb + b, stride);
        if (lanes > 0) lane_maxima(at[c.plan.top], lanes, tail + st * tstride + b * lanes);
      }
    }
  }
}

template <typename F, int ROUNDS, bool XO>
static bool dispatch_model(const Config<F>& c, bool markov, const uint32_t* key,
                           const uint32_t* index, const bool* valid, const F* x0,
                           const uint32_t* table0, const F* steps, int64_t K,
                           const uint32_t* table, int64_t T, double* out, double* tail,
                           int64_t lanes) {
#define JAXCONS_RUN(G, M)                                                                   \
  run_tile<F, ROUNDS, G, M, XO>(c, key, index, valid, x0, table0, steps, K, table, T, out, \
                                tail, lanes)
  if (!markov && c.group == 1) JAXCONS_RUN(1, false);
  else if (!markov && c.group == 2) JAXCONS_RUN(2, false);
  else if (!markov && c.group == 4) JAXCONS_RUN(4, false);
  else if (markov && c.group == 1) JAXCONS_RUN(1, true);
  else if (markov && c.group == 2) JAXCONS_RUN(2, true);
  else return false;
#undef JAXCONS_RUN
  return true;
}

template <typename F>
static ffi::Error run_typed(ffi::Buffer<ffi::U32>& key, ffi::Buffer<ffi::U32>& index,
                            ffi::Buffer<ffi::PRED>& valid, ffi::AnyBuffer& x0,
                            ffi::Buffer<ffi::U32>& table0, ffi::AnyBuffer& steps,
                            ffi::AnyBuffer& weight, ffi::Buffer<ffi::U32>& table, double* out,
                            double* tail, int64_t lanes, ffi::Span<const int64_t> src,
                            ffi::Span<const int64_t> dst, int64_t n, int64_t group, bool markov,
                            int64_t rounds, bool xoshiro, double eps, double count_scale,
                            Plan&& plan) {
  Config<F> c;
  c.plan = std::move(plan);
  c.count_scale = count_scale;
  c.n = n;
  c.e = static_cast<int64_t>(src.size());
  c.group = group;
  c.words_per_step = (c.e + group - 1) / group;
  c.eps = eps;
  const F* w = static_cast<const F*>(weight.untyped_data());
  c.in_ptr.assign(n + 1, 0);
  for (int64_t e = 0; e < c.e; ++e) c.in_ptr[dst[e] + 1] += 1;
  for (int64_t i = 0; i < n; ++i) c.in_ptr[i + 1] += c.in_ptr[i];
  c.in.assign(c.e, typename Config<F>::In{});
  std::vector<int64_t> fill(c.in_ptr.begin(), c.in_ptr.end() - 1);
  for (int64_t e = 0; e < c.e; ++e)
    c.in[fill[dst[e]]++] = {src[e] * CW<F>, (e / 32) * CW<F>, 1u << (e % 32), w[e]};
  const int64_t T = static_cast<int64_t>(index.element_count());
  const int64_t K = static_cast<int64_t>(steps.element_count());
  const auto* s = static_cast<const F*>(steps.untyped_data());
  const auto* x = static_cast<const F*>(x0.untyped_data());
  bool ok;
#define JAXCONS_MODEL(R, XO)                                                                     \
  dispatch_model<F, R, XO>(c, markov, key.typed_data(), index.typed_data(), valid.typed_data(), \
                           x, table0.typed_data(), s, K, table.typed_data(), T, out, tail, lanes)
  if (xoshiro) ok = JAXCONS_MODEL(20, true);  // Threefry-20 seeds the streams
  else if (rounds == 20) ok = JAXCONS_MODEL(20, false);
  else ok = JAXCONS_MODEL(13, false);
#undef JAXCONS_MODEL
  if (!ok) return ffi::Error::InvalidArgument("jaxcons_plain_tile: unsupported draw group");
  return ffi::Error::Success();
}

// The plan of the statistics (leaves: NPRIM exponents each; columns: (leaf, op: 0 sum, 1 max)
// pairs; top: the tail column's leaf where lanes > 0; fuse: fused passes where the columns of a
// primitive match a signature), or the reason it is invalid (plan then partly filled).
static const char* make_plan(const int64_t* leaves, int64_t nleaves, const int64_t* columns,
                             int64_t ncolumns, int64_t top, int64_t lanes, bool fuse,
                             Plan& plan) {
  const int64_t nl = nleaves / NPRIM;
  if (nleaves != nl * NPRIM || nl < 1)
    return "jaxcons_plain_tile: leaves must be 3 exponents each";
  for (int64_t l = 0; l < nl; ++l) {
    Leaf f{};
    int nz = 0;
    for (int i = 0; i < NPRIM; ++i) {
      f.exps[i] = leaves[l * NPRIM + i];
      if (f.exps[i] < 0 || f.exps[i] > 64)
        return "jaxcons_plain_tile: exponents must be 0 to 64";
      if (f.exps[i] != 0) ++nz, f.prim = i;
    }
    if (nz == 0)
      return "jaxcons_plain_tile: a leaf with no positive exponent";
    // the tail column reads its leaf's values themselves: stored unless a primitive
    const bool top_leaf = lanes > 0 && l == top;
    f.stored = nz > 1 || f.exps[f.prim] > (top_leaf ? 1 : MAX_INLINE);
    if (f.stored) f.prim = -1;
    f.power = f.stored ? 1 : static_cast<int>(f.exps[f.prim]);
    plan.stored = plan.stored || f.stored;
    plan.leaves.push_back(f);
  }
  const int64_t ncol = ncolumns / 2;
  if (ncolumns != 2 * ncol || ncol < 1)
    return "jaxcons_plain_tile: columns must be (leaf, op) pairs";
  for (int64_t j = 0; j < ncol; ++j) {
    const int64_t leaf = columns[2 * j], cop = columns[2 * j + 1];
    if (leaf < 0 || leaf >= nl || (cop != 0 && cop != 1))
      return "jaxcons_plain_tile: a column's leaf or op is invalid";
  }
  // fused passes: the columns of each primitive's inline leaves, in the order (power, sum
  // before max), where they match a signature
  std::vector<bool> fused(ncol, false);
  for (int p = 0; fuse && p < NPRIM; ++p) {
    std::vector<std::pair<std::pair<int, int>, int64_t>> mine;  // ((power, op), column)
    for (int64_t j = 0; j < ncol; ++j) {
      const Leaf& f = plan.leaves[columns[2 * j]];
      if (!f.stored && f.prim == p)
        mine.push_back({{f.power, static_cast<int>(columns[2 * j + 1])}, j});
    }
    std::stable_sort(mine.begin(), mine.end(),
                     [](const auto& a, const auto& b) { return a.first < b.first; });
    for (int g = 0; g < NSIG; ++g) {
      const Signature& sg = SIGNATURES[g];
      bool match = static_cast<int>(mine.size()) == sg.n;
      for (int i = 0; match && i < sg.n; ++i)
        match = mine[i].first == std::make_pair(sg.power[i], sg.max[i] ? 1 : 0);
      if (!match) continue;
      Pass pass{p, g, {}};
      for (int i = 0; i < sg.n; ++i) {
        pass.col[i] = mine[i].second;
        fused[mine[i].second] = true;
      }
      plan.passes.push_back(pass);
      break;
    }
  }
  // chunks of the other columns, of one op and power, in column order
  for (int op = 0; op < 2; ++op) {
    for (int e = 1; e <= MAX_INLINE; ++e) {
      bool open = false;
      for (int64_t j = 0; j < ncol; ++j) {
        const int leaf = static_cast<int>(columns[2 * j]);
        if (fused[j] || columns[2 * j + 1] != op || plan.leaves[leaf].power != e) continue;
        if (!open || plan.chunks.back().count == CHUNK)
          plan.chunks.push_back(Chunk{op == 1, e, 0, {}, {}});
        open = true;
        Chunk& k = plan.chunks.back();
        k.leaf[k.count] = leaf;
        k.col[k.count] = j;
        k.count += 1;
      }
    }
  }
  if (lanes > 0 && (top < 0 || top >= nl))
    return "jaxcons_plain_tile: the tail column's leaf is invalid";
  plan.top = static_cast<int>(top);
  plan.ncol = ncol;
  return nullptr;
}

ffi::Error plain_tile(ffi::Buffer<ffi::U32> key, ffi::Buffer<ffi::U32> index,
                      ffi::Buffer<ffi::PRED> valid, ffi::AnyBuffer x0, ffi::Buffer<ffi::U32> table0,
                      ffi::AnyBuffer steps, ffi::AnyBuffer weight, ffi::Buffer<ffi::U32> table,
                      ffi::Buffer<ffi::F64> eps_arg, ffi::ResultBuffer<ffi::F64> out,
                      ffi::ResultBuffer<ffi::F64> tail, ffi::Span<const int64_t> src,
                      ffi::Span<const int64_t> dst, int64_t n, int64_t group, bool markov,
                      int64_t rounds, bool xoshiro, int64_t lanes, ffi::Span<const int64_t> leaves,
                      ffi::Span<const int64_t> columns, int64_t top, double count_scale,
                      int64_t block, bool fuse) {
  const int64_t e = static_cast<int64_t>(src.size());
  if (block != BL)
    return ffi::Error::InvalidArgument("jaxcons_plain_tile: this kernel reduces blocks of 512");
  Plan plan;
  if (const char* why = make_plan(leaves.begin(), static_cast<int64_t>(leaves.size()),
                                  columns.begin(), static_cast<int64_t>(columns.size()), top,
                                  lanes, fuse, plan))
    return ffi::Error::InvalidArgument(why);
  const int64_t ncol = static_cast<int64_t>(plan.ncol);
  if (static_cast<int64_t>(dst.size()) != e || e < 1 || e > MAX_EDGES || n < 1 || n > MAX_NODES)
    return ffi::Error::InvalidArgument(
        "jaxcons_plain_tile: needs 1 <= n <= 2^24 and 1 <= E <= 2^26 edges");
  for (int64_t k = 0; k < e; ++k)
    if (src[k] < 0 || src[k] >= n || dst[k] < 0 || dst[k] >= n)
      return ffi::Error::InvalidArgument("jaxcons_plain_tile: edge endpoint out of range");
  // eps is an operand, not an attribute: a run's threshold (which follows x0) must not make
  // a new compiled program
  if (eps_arg.element_count() != 1)
    return ffi::Error::InvalidArgument("jaxcons_plain_tile: eps must be one float64");
  const double eps = eps_arg.typed_data()[0];
  if (rounds != 13 && rounds != 20)
    return ffi::Error::InvalidArgument("jaxcons_plain_tile: rounds must be 13 or 20");
  if (group != 1 && group != 2 && group != 4)
    return ffi::Error::InvalidArgument("jaxcons_plain_tile: group must be 1, 2 or 4");
  const int64_t groups = (e + group - 1) / group, slots = int64_t{1} << group;
  if (static_cast<int64_t>(table0.element_count()) != groups * slots ||
      static_cast<int64_t>(table.element_count()) != groups * (markov ? slots : 1) * slots)
    return ffi::Error::InvalidArgument("jaxcons_plain_tile: draw tables of the wrong size");
  const int64_t T = static_cast<int64_t>(index.element_count());
  if (T % BL != 0 || T == 0)
    return ffi::Error::InvalidArgument("jaxcons_plain_tile: tile not a multiple of 512");
  if (lanes < 0 || lanes > BL || (lanes & (lanes - 1)) != 0)
    return ffi::Error::InvalidArgument(
        "jaxcons_plain_tile: lanes must be 0 or a power of two <= 512");
  const int64_t K1 = static_cast<int64_t>(steps.element_count()) + 1;
  if (static_cast<int64_t>(out->element_count()) != ncol * K1 * (T / BL))
    return ffi::Error::InvalidArgument("jaxcons_plain_tile: blocks output of the wrong size");
  if (static_cast<int64_t>(tail->element_count()) != K1 * (T / BL) * (lanes > 0 ? lanes : 1))
    return ffi::Error::InvalidArgument("jaxcons_plain_tile: tail output of the wrong size");
  if (x0.element_count() != static_cast<size_t>(n * T) ||
      weight.element_count() != static_cast<size_t>(e) ||
      weight.element_type() != x0.element_type() || steps.element_type() != x0.element_type())
    return ffi::Error::InvalidArgument("jaxcons_plain_tile: inconsistent operand shapes");
  if (x0.element_type() == ffi::F64)
    return run_typed<double>(key, index, valid, x0, table0, steps, weight, table,
                             out->typed_data(), tail->typed_data(), lanes, src, dst, n, group,
                             markov, rounds, xoshiro, eps, count_scale, std::move(plan));
  if (x0.element_type() == ffi::F32)
    return run_typed<float>(key, index, valid, x0, table0, steps, weight, table,
                            out->typed_data(), tail->typed_data(), lanes, src, dst, n, group,
                            markov, rounds, xoshiro, eps, count_scale, std::move(plan));
  return ffi::Error::InvalidArgument("jaxcons_plain_tile: the state must be float32 or float64");
}

// A check that this variant's code runs on the machine at hand: the XOR of both words of
// Threefry-2x32-20 with key (1, 2) at the counters (i, 7), i = 0..15, computed on this
// variant's lane vectors (jaxcons/_native/build.py compares it with a reference).
static uint32_t probe() {
  using U = Lanes<float>::U;
  constexpr int W = Lanes<float>::W;
  uint32_t out = 0;
  for (int i0 = 0; i0 < 16; i0 += W) {
    U x0, x1;
    for (int l = 0; l < W; ++l) {
      x0[l] = static_cast<uint32_t>(i0 + l);
      x1[l] = 7u;
    }
    threefry<20>(1u, 2u, x0, x1);
    for (int l = 0; l < W; ++l) out ^= x0[l] ^ x1[l];
  }
  return out;
}

// The number of columns of a plan that the fused passes reduce (-1: an invalid plan): what
// the tests check the choice of passes with (jaxcons._native.fused_columns).
static int64_t fused_columns(const int64_t* leaves, int64_t nleaves, const int64_t* columns,
                             int64_t ncolumns, int64_t top, int64_t lanes, bool fuse) {
  Plan plan;
  if (make_plan(leaves, nleaves, columns, ncolumns, top, lanes, fuse, plan) != nullptr) return -1;
  int64_t out = 0;
  for (const Pass& f : plan.passes) out += SIGNATURES[f.sig].n;
  return out;
}

}  // namespace JAXCONS_NS

extern "C" __attribute__((visibility("default"))) int64_t JAXCONS_CAT(jaxcons_native_fused_columns,
                                                                      JAXCONS_ARCH)(
    const int64_t* leaves, int64_t nleaves, const int64_t* columns, int64_t ncolumns,
    int64_t top, int64_t lanes, bool fuse) {
  return JAXCONS_NS::fused_columns(leaves, nleaves, columns, ncolumns, top, lanes, fuse);
}

extern "C" __attribute__((visibility("default"))) uint32_t JAXCONS_CAT(jaxcons_native_probe,
                                                                       JAXCONS_ARCH)() {
  return JAXCONS_NS::probe();
}

// Exported (the library is built with hidden visibility): the tests call every variant.
#pragma GCC visibility push(default)
XLA_FFI_DEFINE_HANDLER_SYMBOL(JAXCONS_CAT(jaxcons_plain_tile, JAXCONS_ARCH),
                              JAXCONS_NS::plain_tile,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::U32>>()   // key (2,)
                                  .Arg<ffi::Buffer<ffi::U32>>()   // index (T,)
                                  .Arg<ffi::Buffer<ffi::PRED>>()  // valid (T,)
                                  .Arg<ffi::AnyBuffer>()          // x(0) (N, T)
                                  .Arg<ffi::Buffer<ffi::U32>>()   // draw table of b(0)
                                  .Arg<ffi::AnyBuffer>()          // step sizes (K,)
                                  .Arg<ffi::AnyBuffer>()          // edge weights (E,)
                                  .Arg<ffi::Buffer<ffi::U32>>()   // draw table of b(k+1)
                                  .Arg<ffi::Buffer<ffi::F64>>()   // eps ()
                                  .Ret<ffi::Buffer<ffi::F64>>()   // blocks (C, K + 1, T / 512)
                                  .Ret<ffi::Buffer<ffi::F64>>()   // tail (K + 1, T / 512 lanes)
                                  .Attr<ffi::Span<const int64_t>>("src")
                                  .Attr<ffi::Span<const int64_t>>("dst")
                                  .Attr<int64_t>("n")
                                  .Attr<int64_t>("group")
                                  .Attr<bool>("markov")
                                  .Attr<int64_t>("rounds")
                                  .Attr<bool>("xoshiro")
                                  .Attr<int64_t>("lanes")
                                  .Attr<ffi::Span<const int64_t>>("leaves")
                                  .Attr<ffi::Span<const int64_t>>("columns")
                                  .Attr<int64_t>("top")
                                  .Attr<double>("count_scale")
                                  .Attr<int64_t>("block")
                                  .Attr<bool>("fuse"));
#pragma GCC visibility pop
