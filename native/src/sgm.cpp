// Semi-global matching with a per-pixel disparity range; see sgm.hpp for the algorithm.
#include "sgm.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <limits>
#include <thread>
#include <vector>

namespace groundmap {
namespace {

constexpr int16_t kInf = 0x3FFF;  // a path cost outside a pixel's range; + P1/P2 stays far from int16 overflow
constexpr int16_t kOutCost = 255;  // matching cost of a disparity outside the global range (census costs <= 31)

// ---------------------------------------------------------------------------------------------------------
// 8 x int16 lanes: compiler vector extensions where available (SSE2 / NEON code from portable source), else a
// plain struct with the same operations. Signed lanes: min and compare are single SSE2 instructions.
#if (defined(__GNUC__) || defined(__clang__)) && !defined(GROUNDMAP_SGM_SCALAR) && \
    defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
#define GM_SGM_VECTOR 1
#if defined(__SSE2__)
#include <emmintrin.h>
#elif defined(__ARM_NEON)
#include <arm_neon.h>
#endif
typedef int16_t V8 __attribute__((vector_size(16)));
typedef uint32_t U4 __attribute__((vector_size(16)));
typedef int8_t B16 __attribute__((vector_size(16)));
#if defined(__clang__)
#define GM_SHUF2(a, b, ...) __builtin_shufflevector(a, b, __VA_ARGS__)
#define GM_SHUF1(a, ...) __builtin_shufflevector(a, a, __VA_ARGS__)
#else
#define GM_SHUF2(a, b, ...) __builtin_shuffle(a, b, V8{__VA_ARGS__})
#define GM_SHUF1(a, ...) __builtin_shuffle(a, V8{__VA_ARGS__})
#endif
inline V8 splat(int x) { return V8{} + static_cast<int16_t>(x); }
inline V8 iota8() { return V8{0, 1, 2, 3, 4, 5, 6, 7}; }
#if defined(__SSE2__)
inline V8 vmin(V8 a, V8 b) { return (V8)_mm_min_epi16((__m128i)a, (__m128i)b); }
#else
inline V8 vmin(V8 a, V8 b) { return a < b ? a : b; }
#endif
inline V8 select(V8 mask, V8 a, V8 b) { return (a & mask) | (b & ~mask); }  // mask lanes 0 / -1
inline V8 lt(V8 a, V8 b) { return a < b; }
inline V8 eq(V8 a, V8 b) { return a == b; }
inline V8 band_mask(V8 d, int lo, int hi) { return (d >= splat(lo)) & (d <= splat(hi)); }
// lane i = cur[i - 1], lane 0 = prev[7]: the path cost at d - 1; lane i = cur[i + 1], lane 7 = next[0]: at d + 1.
// Byte shifts where the baseline instruction set has them (a generic two-vector shuffle compiles to lane-by-lane
// moves on SSE2).
#if defined(__SSE2__)
inline V8 shift_up(V8 prev, V8 cur) {
  return (V8)_mm_or_si128(_mm_slli_si128((__m128i)cur, 2), _mm_srli_si128((__m128i)prev, 14));
}
inline V8 shift_down(V8 cur, V8 next) {
  return (V8)_mm_or_si128(_mm_srli_si128((__m128i)cur, 2), _mm_slli_si128((__m128i)next, 14));
}
inline int16_t hmin(V8 v) {
  v = vmin(v, (V8)_mm_shuffle_epi32((__m128i)v, 0x4E));
  v = vmin(v, (V8)_mm_shuffle_epi32((__m128i)v, 0xB1));
  v = vmin(v, (V8)_mm_srli_epi32((__m128i)v, 16));
  return v[0];
}
#elif defined(__ARM_NEON)
inline V8 shift_up(V8 prev, V8 cur) { return (V8)vextq_s16((int16x8_t)prev, (int16x8_t)cur, 7); }
inline V8 shift_down(V8 cur, V8 next) { return (V8)vextq_s16((int16x8_t)cur, (int16x8_t)next, 1); }
inline int16_t hmin(V8 v) { return vminvq_s16((int16x8_t)v); }
#else
inline V8 shift_up(V8 prev, V8 cur) { return GM_SHUF2(prev, cur, 7, 8, 9, 10, 11, 12, 13, 14); }
inline V8 shift_down(V8 cur, V8 next) { return GM_SHUF2(cur, next, 1, 2, 3, 4, 5, 6, 7, 8); }
inline int16_t hmin(V8 v) {
  v = vmin(v, GM_SHUF1(v, 4, 5, 6, 7, 0, 1, 2, 3));
  v = vmin(v, GM_SHUF1(v, 2, 3, 0, 1, 6, 7, 4, 5));
  v = vmin(v, GM_SHUF1(v, 1, 0, 3, 2, 5, 4, 7, 6));
  return v[0];
}
#endif
inline bool any(V8 mask) {
  uint64_t q[2];
  std::memcpy(q, &mask, 16);
  return (q[0] | q[1]) != 0;
}
inline V8 loadu(const int16_t* p) {
  V8 v;
  std::memcpy(&v, p, 16);
  return v;
}
inline void storeu(int16_t* p, V8 v) { std::memcpy(p, &v, 16); }
inline int16_t lane(V8 v, int i) { return v[i]; }
#else
struct V8 {
  int16_t v[8];
};
inline V8 splat(int x) {
  V8 r;
  for (auto& e : r.v) e = static_cast<int16_t>(x);
  return r;
}
inline V8 iota8() { return V8{{0, 1, 2, 3, 4, 5, 6, 7}}; }
#define GM_LANEWISE(expr)                          \
  V8 r;                                            \
  for (int i = 0; i < 8; ++i) r.v[i] = (expr);     \
  return r
inline V8 operator+(V8 a, V8 b) { GM_LANEWISE(static_cast<int16_t>(a.v[i] + b.v[i])); }
inline V8 operator-(V8 a, V8 b) { GM_LANEWISE(static_cast<int16_t>(a.v[i] - b.v[i])); }
inline V8 vmin(V8 a, V8 b) { GM_LANEWISE(std::min(a.v[i], b.v[i])); }
inline V8 select(V8 m, V8 a, V8 b) { GM_LANEWISE(m.v[i] ? a.v[i] : b.v[i]); }
inline V8 lt(V8 a, V8 b) { GM_LANEWISE(static_cast<int16_t>(a.v[i] < b.v[i] ? -1 : 0)); }
inline V8 eq(V8 a, V8 b) { GM_LANEWISE(static_cast<int16_t>(a.v[i] == b.v[i] ? -1 : 0)); }
inline V8 band_mask(V8 d, int lo, int hi) { GM_LANEWISE(static_cast<int16_t>(d.v[i] >= lo && d.v[i] <= hi ? -1 : 0)); }
inline V8 shift_up(V8 prev, V8 cur) { GM_LANEWISE(i == 0 ? prev.v[7] : cur.v[i - 1]); }
inline V8 shift_down(V8 cur, V8 next) { GM_LANEWISE(i == 7 ? next.v[0] : cur.v[i + 1]); }
#undef GM_LANEWISE
inline int16_t hmin(V8 v) { return *std::min_element(v.v, v.v + 8); }
inline bool any(V8 m) {
  for (int16_t e : m.v)
    if (e) return true;
  return false;
}
inline V8 loadu(const int16_t* p) {
  V8 v;
  std::memcpy(v.v, p, 16);
  return v;
}
inline void storeu(int16_t* p, V8 v) { std::memcpy(p, v.v, 16); }
inline int16_t lane(V8 v, int i) { return v.v[i]; }
#endif


inline int floor_div8(int x) { return x >= 0 ? x / 8 : -((-x + 7) / 8); }

// ---------------------------------------------------------------------------------------------------------
// Centre-symmetric census 9x7: 31 comparisons of the pixel pairs mirrored about the centre. Borders replicate.
struct CensusPair {
  int dy, dx;
};
std::vector<CensusPair> census_pairs() {
  std::vector<CensusPair> p;
  for (int dy = -3; dy <= 0; ++dy)
    for (int dx = -4; dx <= 4; ++dx)
      if (dy < 0 || dx < 0) p.push_back({dy, dx});
  return p;  // 31 pairs: (y + dy, x + dx) against (y - dy, x - dx)
}

template <class F>
void parallel_for(int n_items, int n_threads, F&& f) {
  n_threads = std::max(1, std::min(n_threads, n_items));
  if (n_threads == 1) {
    for (int i = 0; i < n_items; ++i) f(i, 0);
    return;
  }
  std::atomic<int> next{0};
  std::vector<std::thread> pool;
  for (int t = 0; t < n_threads; ++t)
    pool.emplace_back([&, t] {
      for (int i; (i = next.fetch_add(1)) < n_items;) f(i, t);
    });
  for (auto& th : pool) th.join();
}

void census(const uint8_t* img, int h, int w, int n_threads, uint32_t* out) {
  constexpr int kPadX = 4, kPadY = 3;
  const int w16 = (w + 15) / 16 * 16;
  const int pw = w16 + 2 * kPadX + 16, ph = h + 2 * kPadY;
  // signed copy (x ^ 0x80) so that an int8 compare orders like the uint8 grey values
  std::vector<int8_t> pad(static_cast<size_t>(pw) * ph);
  for (int y = 0; y < ph; ++y) {
    const uint8_t* src = img + static_cast<size_t>(std::clamp(y - kPadY, 0, h - 1)) * w;
    int8_t* dst = pad.data() + static_cast<size_t>(y) * pw;
    for (int x = 0; x < pw; ++x) dst[x] = static_cast<int8_t>(src[std::clamp(x - kPadX, 0, w - 1)] ^ 0x80);
  }
  const std::vector<CensusPair> pairs = census_pairs();
  parallel_for((h + 15) / 16, n_threads, [&](int chunk, int) {
    std::vector<uint32_t> row(static_cast<size_t>(w16));
    for (int y = chunk * 16; y < std::min(h, chunk * 16 + 16); ++y) {
#ifdef GM_SGM_VECTOR
      for (int x = 0; x < w16; x += 16) {
        B16 plane[4] = {B16{}, B16{}, B16{}, B16{}};
        for (size_t k = 0; k < pairs.size(); ++k) {
          const auto& q = pairs[k];
          B16 a, b;
          std::memcpy(&a, pad.data() + static_cast<size_t>(y + kPadY + q.dy) * pw + x + kPadX + q.dx, 16);
          std::memcpy(&b, pad.data() + static_cast<size_t>(y + kPadY - q.dy) * pw + x + kPadX - q.dx, 16);
          plane[k >> 3] |= (a > b) & static_cast<int8_t>(1 << (k & 7));
        }
        for (int i = 0; i < 16; ++i)
          row[static_cast<size_t>(x + i)] = static_cast<uint8_t>(plane[0][i]) |
                                            (static_cast<uint32_t>(static_cast<uint8_t>(plane[1][i])) << 8) |
                                            (static_cast<uint32_t>(static_cast<uint8_t>(plane[2][i])) << 16) |
                                            (static_cast<uint32_t>(static_cast<uint8_t>(plane[3][i])) << 24);
      }
#else
      for (int x = 0; x < w; ++x) {
        uint32_t bits = 0;
        for (size_t k = 0; k < pairs.size(); ++k) {
          const auto& q = pairs[k];
          const int8_t a = pad[static_cast<size_t>(y + kPadY + q.dy) * pw + x + kPadX + q.dx];
          const int8_t b = pad[static_cast<size_t>(y + kPadY - q.dy) * pw + x + kPadX - q.dx];
          bits |= static_cast<uint32_t>(a > b) << k;
        }
        row[static_cast<size_t>(x)] = bits;
      }
#endif
      std::memcpy(out + static_cast<size_t>(y) * w, row.data(), static_cast<size_t>(w) * 4);
    }
  });
}

// Hamming cost of one block of 8 disparities: even candidates from `ev`, odd ones from `od` (4 words each).
inline V8 block_cost(uint32_t cl, const uint32_t* ev, const uint32_t* od) {
#ifdef GM_SGM_VECTOR
  U4 a, b;
  std::memcpy(&a, ev, 16);
  std::memcpy(&b, od, 16);
  auto popc = [](U4 x) {  // SWAR bit count per 32-bit lane (no popcnt instruction on x86-64 baseline)
    x = x - ((x >> 1) & 0x55555555u);
    x = (x & 0x33333333u) + ((x >> 2) & 0x33333333u);
    x = (x + (x >> 4)) & 0x0F0F0F0Fu;
    x = x + (x >> 8);
    x = x + (x >> 16);
    return x & 0x3Fu;
  };
  // little-endian: the low half of 32-bit lane i is int16 lane 2i (even candidate), the high half lane 2i + 1
  const U4 r = popc(a ^ cl) | (popc(b ^ cl) << 16);
  V8 v;
  std::memcpy(&v, &r, 16);
  return v;
#else
  V8 v;
  for (int i = 0; i < 4; ++i) {
    v.v[2 * i] = static_cast<int16_t>(__builtin_popcount(ev[i] ^ cl));
    v.v[2 * i + 1] = static_cast<int16_t>(__builtin_popcount(od[i] ^ cl));
  }
  return v;
#endif
}

// Row layout: each pixel's blocks of 8 disparities, stored with one guard block before and after (path costs
// there are "infinite"), so that the costs at d - 1 and d + 1 of a block are two unaligned loads.
struct RowLayout {
  std::vector<int16_t> b0, nb;  // first block (disparity 8 * b0) and block count of each pixel (0 = skipped)
  std::vector<int32_t> off;     // index of each pixel's first block in the row's block arrays
  int total = 0, max_nb = 0;
  void build(const int16_t* lo, const int16_t* hi, int w, int glo, int ghi) {
    b0.resize(static_cast<size_t>(w));
    nb.resize(static_cast<size_t>(w));
    off.resize(static_cast<size_t>(w));
    total = 0;
    max_nb = 0;
    for (int x = 0; x < w; ++x) {
      const int l = std::max<int>(lo[x], glo), h = std::min<int>(hi[x], ghi);
      const int first = floor_div8(l);
      b0[x] = static_cast<int16_t>(h < l ? 0 : first);
      nb[x] = static_cast<int16_t>(h < l ? 0 : floor_div8(h) - first + 1);
      off[x] = total + 1;
      total += nb[x] + 2;
      max_nb = std::max<int>(max_nb, nb[x]);
    }
  }
};

// Where one path's previous pixel q is, as seen from pixel p: src[j] is q's cost in p's block j (src[-1] and
// src[nb_p] valid), min_q its minimum. A path that starts at p reads zeros (then L_p = C_p).
struct PathSource {
  const V8* src;
  int16_t min_q;
  int16_t p2;
};

struct BandMatcher {
  const uint32_t *cen_l, *cen_r;
  const uint8_t* grey_l;
  const int16_t *lo, *hi;
  std::vector<int16_t> p2_table;  // P2 by the absolute grey step between a path's pixels
  int h, w;
  SgmParams P;
  int joff;  // candidate (x, d) -> index j = d - x + joff into the right-view arrays
  int n_j;

  // per-thread buffers
  RowLayout lay_prev, lay_cur;
  std::vector<V8> C, S, Lv_prev[3], Lv_cur[3], Lh, zeros, scratch[4];
  std::vector<int16_t> minv_prev[3], minv_cur[3];
  std::vector<uint32_t> ev, od;
  std::vector<int16_t> rmin, rarg, best;
  std::vector<float> sub;

  void build_right(int v) {
    // Rext[j] = right census at column clamp(joff - j); split by parity so that a block's even and odd
    // candidates are 4 consecutive words each.
    const uint32_t* cr = cen_r + static_cast<size_t>(v) * w;
    const int half = n_j / 2 + 8;
    ev.resize(static_cast<size_t>(half));
    od.resize(static_cast<size_t>(half));
    for (int j = 0; j < 2 * half; ++j) {
      const uint32_t c = cr[std::clamp(joff - j, 0, w - 1)];
      (j & 1 ? od : ev)[static_cast<size_t>(j >> 1)] = c;
    }
  }

  inline V8 cost(uint32_t cl, int x, int B) const {
    const int d0 = 8 * B;
    const int j0 = d0 - x + joff, hh = j0 >> 1;
    V8 c = (j0 & 1) ? block_cost(cl, od.data() + hh, ev.data() + hh + 1) : block_cost(cl, ev.data() + hh, od.data() + hh);
    if (d0 < P.global_lo || d0 + 7 > P.global_hi)
      c = select(band_mask(splat(d0) + iota8(), P.global_lo, P.global_hi), c, splat(kOutCost));
    return c;
  }

  // q = pixel qx of layout lq with costs Lq, seen from pixel x of lay_cur; k picks the scratch buffer.
  PathSource source(bool has_q, const RowLayout& lq, const std::vector<V8>& Lq, const int16_t* minq, int qx, int x,
                    int k, const uint8_t* grey_q, const uint8_t* grey_p) {
    if (!has_q || lq.nb[qx] == 0) return {zeros.data() + 1, 0, static_cast<int16_t>(P.p2)};
    const int16_t p2 = p2_table[static_cast<size_t>(std::abs(int(grey_q[qx]) - int(grey_p[x])))];
    const int b0p = lay_cur.b0[x], nbp = lay_cur.nb[x], b0q = lq.b0[qx], nbq = lq.nb[qx];
    const V8* q = Lq.data() + lq.off[qx];
    if (b0q == b0p && nbq == nbp) return {q, minq[qx], p2};
    V8* s = scratch[k].data();
    const V8 inf = splat(kInf);
    for (int j = -1; j <= nbp; ++j) {
      const int bq = b0p + j - b0q;
      s[j + 1] = bq >= 0 && bq < nbq ? q[bq] : inf;
    }
    return {s + 1, minq[qx], p2};
  }

  // The path costs of pixel p from N sources: L_k(d) = C(d) + min(L_q(d), L_q(d -+ 1) + P1, min_q + P2) - min_q.
  // Stores each path's costs and minimum; with kSum, S = the sum of the N paths (kAdd: S += it).
  template <int N, bool kSum, bool kAdd>
  inline void paths(const V8* c, int nb, const PathSource* srcs, V8* const* out, int16_t* mins, V8* s) const {
    const V8 P1 = splat(P.p1);
    V8 base[N], subv[N], vm[N];
    for (int k = 0; k < N; ++k) {
      base[k] = splat(srcs[k].min_q + srcs[k].p2);
      subv[k] = splat(srcs[k].min_q);
      vm[k] = splat(kInf);
    }
    for (int j = 0; j < nb; ++j) {
      const V8 cj = c[j];
      V8 acc = kAdd ? s[j] : splat(0);
      for (int k = 0; k < N; ++k) {
        const int16_t* flat = reinterpret_cast<const int16_t*>(srcs[k].src + j);
        const V8 nbr = vmin(loadu(flat - 1), loadu(flat + 1)) + P1;
        const V8 L = cj + vmin(vmin(srcs[k].src[j], base[k]), nbr) - subv[k];
        out[k][j] = L;
        vm[k] = vmin(vm[k], L);
        if (kSum) acc = acc + L;
      }
      if (kSum) s[j] = acc;
    }
    for (int k = 0; k < N; ++k) mins[k] = hmin(vm[k]);
  }

  // Winner, uniqueness, range edge and sub-pixel of pixel x from its summed costs; best = -1: invalid.
  void winner(int x, int16_t m) {
    best[x] = -1;
    const int nb = lay_cur.nb[x], b0 = lay_cur.b0[x];
    const V8* s = S.data() + lay_cur.off[x];
    int d = -1;
    const V8 mv = splat(m);
    for (int j = 0; j < nb && d < 0; ++j)
      if (any(eq(s[j], mv)))
        for (int i = 0; i < 8; ++i)
          if (lane(s[j], i) == m) {
            d = 8 * (b0 + j) + i;
            break;
          }
    const int lo_eff = std::max(8 * b0, P.global_lo), hi_eff = std::min(8 * (b0 + nb) - 1, P.global_hi);
    if ((d == lo_eff && lo_eff > P.global_lo) || (d == hi_eff && hi_eff < P.global_hi)) return;
    if (P.uniqueness_pct > 0) {
      V8 vm2 = splat(kInf);
      for (int j = 0; j < nb; ++j)
        vm2 = vmin(vm2, select(band_mask(splat(8 * (b0 + j)) + iota8(), d - 1, d + 1), splat(kInf), s[j]));
      // a tie is not unique either (OpenCV uses <, which lets a textureless region with zero cost through)
      if (static_cast<int>(hmin(vm2)) * (100 - P.uniqueness_pct) <= static_cast<int>(m) * 100) return;
    }
    const int16_t* sf = reinterpret_cast<const int16_t*>(s);
    float ds = static_cast<float>(d);
    if (d > lo_eff && d < hi_eff) {
      const int sm = sf[d - 1 - 8 * b0], sp = sf[d + 1 - 8 * b0];
      const int denom = sm + sp - 2 * m;
      if (denom > 0) ds += static_cast<float>(sm - sp) / static_cast<float>(2 * denom);
    }
    best[x] = static_cast<int16_t>(d);
    sub[x] = ds;
  }

  // Right-view winners: for each right column xr = x - d, the d of least summed cost over the left pixels.
  void right_view(int x) {
    const int nb = lay_cur.nb[x], b0 = lay_cur.b0[x];
    const V8* s = S.data() + lay_cur.off[x];
    for (int j = 0; j < nb; ++j) {
      const int d0 = 8 * (b0 + j), j0 = d0 - x + joff;
      const V8 dv = splat(d0) + iota8();
      V8 c = s[j];
      if (d0 < P.global_lo || d0 + 7 > P.global_hi)
        c = select(band_mask(dv, P.global_lo, P.global_hi), c, splat(kInf));
      const V8 old = loadu(rmin.data() + j0);
      const V8 better = lt(c, old);
      storeu(rmin.data() + j0, vmin(c, old));
      storeu(rarg.data() + j0, select(better, dv, loadu(rarg.data() + j0)));
    }
  }

  void run_band(int r0, int r1, float* out) {
    const int start = std::max(0, r0 - P.warmup_rows);
    const int dx[3] = {0, -1, 1};  // down (from above), down-right (from up-left), down-left (from up-right)
    best.resize(static_cast<size_t>(w));
    sub.resize(static_cast<size_t>(w));
    for (int k = 0; k < 3; ++k) {
      minv_prev[k].resize(static_cast<size_t>(w));
      minv_cur[k].resize(static_cast<size_t>(w));
    }
    std::vector<int16_t> minh(static_cast<size_t>(w));
    const V8 inf = splat(kInf);
    for (int v = start; v < r1; ++v) {
      const bool produce = v >= r0;
      const size_t row = static_cast<size_t>(v) * w;
      lay_cur.build(lo + row, hi + row, w, P.global_lo, P.global_hi);
      const size_t n = static_cast<size_t>(lay_cur.total);
      const size_t scratch_n = static_cast<size_t>(std::max(lay_cur.max_nb, lay_prev.max_nb)) + 2;
      if (zeros.size() < scratch_n) zeros.assign(scratch_n, splat(0));
      for (auto& sc : scratch)
        if (sc.size() < scratch_n) sc.resize(scratch_n);
      C.resize(n);
      S.resize(n);
      for (int k = 0; k < 3; ++k) Lv_cur[k].resize(n);
      if (produce) Lh.resize(n);
      for (int x = 0; x < w; ++x) {  // the guard blocks around each pixel's blocks: infinite path costs
        const size_t g0 = static_cast<size_t>(lay_cur.off[x] - 1), g1 = g0 + 1 + lay_cur.nb[x];
        for (int k = 0; k < 3; ++k) Lv_cur[k][g0] = Lv_cur[k][g1] = inf;
        if (produce) Lh[g0] = Lh[g1] = inf;
      }
      build_right(v);
      const uint32_t* cl = cen_l + row;
      const uint8_t* gl = grey_l + row;
      // left to right: costs, the three downward paths and the path from the left
      for (int x = 0; x < w; ++x) {
        const int nb = lay_cur.nb[x], b0 = lay_cur.b0[x], off = lay_cur.off[x];
        if (nb == 0) continue;
        V8* c = C.data() + off;
        for (int j = 0; j < nb; ++j) c[j] = cost(cl[x], x, b0 + j);
        PathSource src[4];
        for (int k = 0; k < 3; ++k) {
          const int qx = x + dx[k];
          src[k] = source(v > start && qx >= 0 && qx < w, lay_prev, Lv_prev[k], minv_prev[k].data(), qx, x, k,
                          gl - w, gl);
        }
        V8* dst[4] = {Lv_cur[0].data() + off, Lv_cur[1].data() + off, Lv_cur[2].data() + off, Lh.data() + off};
        int16_t mins[4];
        if (produce) {
          src[3] = source(x > 0, lay_cur, Lh, minh.data(), x - 1, x, 3, gl, gl);
          paths<4, true, false>(c, nb, src, dst, mins, S.data() + off);
          minh[x] = mins[3];
        } else {
          paths<3, false, false>(c, nb, src, dst, mins, nullptr);
        }
        for (int k = 0; k < 3; ++k) minv_cur[k][x] = mins[k];
      }
      if (produce) {
        // right to left: the path from the right (its costs overwrite the path from the left, no longer
        // needed), then the winner of each pixel and the right view
        std::fill(rmin.begin(), rmin.end(), kInf);
        for (int x = w - 1; x >= 0; --x) {
          const int nb = lay_cur.nb[x], off = lay_cur.off[x];
          if (nb == 0) {
            best[x] = -1;
            continue;
          }
          PathSource src = source(x + 1 < w, lay_cur, Lh, minh.data(), x + 1, x, 0, gl, gl);
          V8* dst = Lh.data() + off;
          int16_t m;
          paths<1, true, true>(C.data() + off, nb, &src, &dst, &m, S.data() + off);
          minh[x] = m;
          V8 vm = inf;
          const V8* s = S.data() + off;
          for (int j = 0; j < nb; ++j) vm = vmin(vm, s[j]);
          winner(x, hmin(vm));
          if (P.disp12_max_diff >= 0) right_view(x);
        }
        float* o = out + row;
        for (int x = 0; x < w; ++x) {
          const int d = best[x];
          bool ok = d >= 0;
          if (ok && P.disp12_max_diff >= 0) {
            const int dr = rarg[static_cast<size_t>(d - x + joff)];
            ok = std::abs(dr - d) <= P.disp12_max_diff;
          }
          o[x] = ok ? sub[x] : std::numeric_limits<float>::quiet_NaN();
        }
      }
      std::swap(lay_prev, lay_cur);
      for (int k = 0; k < 3; ++k) {
        std::swap(Lv_prev[k], Lv_cur[k]);
        std::swap(minv_prev[k], minv_cur[k]);
      }
    }
  }
};

}  // namespace

void sgm_disparity(const uint8_t* left, const uint8_t* right, int h, int w, const int16_t* lo, const int16_t* hi,
                   const SgmParams& params, float* out) {
  std::vector<uint32_t> cen_l(static_cast<size_t>(h) * w), cen_r(static_cast<size_t>(h) * w);
  census(left, h, w, params.n_threads, cen_l.data());
  census(right, h, w, params.n_threads, cen_r.data());
  const int n_bands = (h + params.band_rows - 1) / params.band_rows;
  const int n_threads = std::max(1, std::min(params.n_threads, n_bands));
  std::vector<BandMatcher> matchers(static_cast<size_t>(n_threads));
  const int d_lo = 8 * floor_div8(params.global_lo), d_hi = 8 * floor_div8(params.global_hi) + 7;
  for (auto& m : matchers) {
    m.cen_l = cen_l.data();
    m.cen_r = cen_r.data();
    m.grey_l = left;
    m.p2_table.resize(256);
    for (int g = 0; g < 256; ++g)
      m.p2_table[static_cast<size_t>(g)] = static_cast<int16_t>(
          params.p2_edge > 0 ? std::max(params.p1 + 1, params.p2 * params.p2_edge / (params.p2_edge + g)) : params.p2);
    m.lo = lo;
    m.hi = hi;
    m.h = h;
    m.w = w;
    m.P = params;
    m.joff = w - 1 - d_lo;
    m.n_j = w + (d_hi - d_lo + 1) + 16;
    m.rmin.assign(static_cast<size_t>(m.n_j), kInf);
    m.rarg.assign(static_cast<size_t>(m.n_j), -1);
  }
  parallel_for(n_bands, n_threads, [&](int band, int t) {
    matchers[static_cast<size_t>(t)].run_band(band * params.band_rows, std::min(h, (band + 1) * params.band_rows),
                                              out);
  });
}

}  // namespace groundmap
