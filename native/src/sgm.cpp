// Semi-global matching with a per-pixel disparity range; see sgm.hpp for the algorithm.
//
// Layout of one image row: every pixel's candidates are one contiguous run of 8 * nb int16 lanes starting at its
// own disparity s (any integer, not a multiple of 8), with 8 lanes of "infinite" path cost between pixels. A path's
// previous pixel q is then read from the current pixel p's point of view by plain unaligned loads at offset
// s_p - s_q, as long as p's lanes -1 .. 8 nb_p fall within q's run or its guards (ranges of neighbours mostly
// overlap like that); otherwise through a scratch copy. Per pixel the work is: 8 * nb Hamming costs, the three
// downward paths and the path from the left in one pass (their minima in one transposed reduction), then, right
// to left, the path from the right, the sum, the winner, uniqueness, sub-pixel and the right view's minima.
#include "sgm.hpp"

#include <algorithm>
#include <bitset>
#include <atomic>
#include <cmath>
#include <cstring>
#include <limits>
#include <memory>
#include <thread>
#include <vector>

namespace groundmap {
namespace {

constexpr int16_t kInf = 0x3FFF;   // a path cost outside a pixel's range; + P1/P2 stays far from int16 overflow
constexpr int16_t kOutCost = 255;  // matching cost of a disparity outside the global range (census costs <= 31)
constexpr int16_t kNoMatch = std::numeric_limits<int16_t>::min();  // best[x] of a pixel without a valid winner

// ---------------------------------------------------------------------------------------------------------
// 8 x int16 lanes: compiler vector extensions where available (SSE2 / NEON code from portable source), else a
// plain struct with the same operations. Signed lanes: min and compare are single SSE2 instructions.
#if (defined(__GNUC__) || defined(__clang__)) && !defined(GROUNDMAP_SGM_SCALAR) && defined(__BYTE_ORDER__) && \
    __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
#define GM_SGM_VECTOR 1
#if defined(__SSE2__)
#include <emmintrin.h>
#elif defined(__ARM_NEON)
#include <arm_neon.h>
#endif
typedef int16_t V8 __attribute__((vector_size(16)));
typedef uint16_t VU8 __attribute__((vector_size(16)));
typedef int8_t B16 __attribute__((vector_size(16)));
inline V8 splat(int x) { return V8{} + static_cast<int16_t>(x); }
inline V8 iota8() { return V8{0, 1, 2, 3, 4, 5, 6, 7}; }
#if defined(__SSE2__)
inline V8 vmin(V8 a, V8 b) { return (V8)_mm_min_epi16((__m128i)a, (__m128i)b); }
#else
inline V8 vmin(V8 a, V8 b) { return a < b ? a : b; }
#endif
inline V8 select(V8 mask, V8 a, V8 b) { return (a & mask) | (b & ~mask); }  // mask lanes 0 / -1
inline V8 lt(V8 a, V8 b) { return a < b; }
inline V8 loadu(const int16_t* p) {
  V8 v;
  std::memcpy(&v, p, 16);
  return v;
}
inline void storeu(int16_t* p, V8 v) { std::memcpy(p, &v, 16); }
inline V8 load(const int16_t* p) { return *reinterpret_cast<const V8*>(p); }  // 16-byte aligned
inline void store(int16_t* p, V8 v) { *reinterpret_cast<V8*>(p) = v; }
// Hamming distance of 8 candidates whose 31-bit census words are split in low / high 16 bits: SWAR bit count in
// 16-bit lanes, the two halves added once their nibble counts are formed (x86-64 baseline has no popcnt).
inline V8 hamming(V8 rl, V8 rh, V8 cl, V8 ch) {
  VU8 a = (VU8)(rl ^ cl), b = (VU8)(rh ^ ch);
  a = a - ((a >> 1) & 0x5555);
  b = b - ((b >> 1) & 0x5555);
  a = (a & 0x3333) + ((a >> 2) & 0x3333);
  b = (b & 0x3333) + ((b >> 2) & 0x3333);
  a = a + b;                                 // 4-bit fields <= 8
  a = (a & 0x0F0F) + ((a >> 4) & 0x0F0F);    // bytes <= 16 (masked before adding: 16 needs a fifth bit)
  return (V8)((a + (a >> 8)) & 0x00FF);  // <= 32
}
// The smallest lane index i with v[i] == m, or -1.
inline int first_eq(V8 v, int16_t m) {
#if defined(__SSE2__)
  const int bits = _mm_movemask_epi8(_mm_cmpeq_epi16((__m128i)v, _mm_set1_epi16(m)));
  return bits ? __builtin_ctz(static_cast<unsigned>(bits)) >> 1 : -1;
#else
  for (int i = 0; i < 8; ++i)
    if (v[i] == m) return i;
  return -1;
#endif
}
// Bytes a0 b0 a1 b1 ... of the low (high) halves of a and b: little-endian int16 lanes a_i | b_i << 8.
#if defined(__SSE2__)
inline B16 interleave_lo(B16 a, B16 b) { return (B16)_mm_unpacklo_epi8((__m128i)a, (__m128i)b); }
inline B16 interleave_hi(B16 a, B16 b) { return (B16)_mm_unpackhi_epi8((__m128i)a, (__m128i)b); }
#elif defined(__clang__)
inline B16 interleave_lo(B16 a, B16 b) {
  return __builtin_shufflevector(a, b, 0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
}
inline B16 interleave_hi(B16 a, B16 b) {
  return __builtin_shufflevector(a, b, 8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
}
#else
inline B16 interleave_lo(B16 a, B16 b) {
  return __builtin_shuffle(a, b, B16{0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23});
}
inline B16 interleave_hi(B16 a, B16 b) {
  return __builtin_shuffle(a, b, B16{8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31});
}
#endif
// Lane mask of v < t, 2 bits per lane (0 = none).
inline unsigned mask_lt(V8 v, V8 t) {
#if defined(__SSE2__)
  return static_cast<unsigned>(_mm_movemask_epi8((__m128i)(v < t)));
#else
  unsigned m = 0;
  const V8 c = v < t;
  for (int i = 0; i < 8; ++i) m |= c[i] ? 3u << (2 * i) : 0u;
  return m;
#endif
}
// Horizontal minima of four vectors at once (a transposed reduction: 11 instructions for 4 minima on SSE2).
inline void hmin4(V8 a, V8 b, V8 c, V8 d, int16_t* out) {
#if defined(__SSE2__)
  const __m128i ab = _mm_min_epi16(_mm_unpacklo_epi16((__m128i)a, (__m128i)b), _mm_unpackhi_epi16((__m128i)a, (__m128i)b));
  const __m128i cd = _mm_min_epi16(_mm_unpacklo_epi16((__m128i)c, (__m128i)d), _mm_unpackhi_epi16((__m128i)c, (__m128i)d));
  __m128i r = _mm_min_epi16(_mm_unpacklo_epi32(ab, cd), _mm_unpackhi_epi32(ab, cd));
  r = _mm_min_epi16(r, _mm_shuffle_epi32(r, 0x4E));
  int16_t t[8];
  std::memcpy(t, &r, 16);
  for (int i = 0; i < 4; ++i) out[i] = t[i];
#elif defined(__ARM_NEON)
  out[0] = vminvq_s16((int16x8_t)a);
  out[1] = vminvq_s16((int16x8_t)b);
  out[2] = vminvq_s16((int16x8_t)c);
  out[3] = vminvq_s16((int16x8_t)d);
#else
  const V8 v[4] = {a, b, c, d};
  for (int k = 0; k < 4; ++k) {
    int16_t m = v[k][0];
    for (int i = 1; i < 8; ++i) m = std::min<int16_t>(m, v[k][i]);
    out[k] = m;
  }
#endif
}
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
#define GM_LANEWISE(expr)                      \
  V8 r;                                        \
  for (int i = 0; i < 8; ++i) r.v[i] = (expr); \
  return r
inline V8 operator+(V8 a, V8 b) { GM_LANEWISE(static_cast<int16_t>(a.v[i] + b.v[i])); }
inline V8 operator-(V8 a, V8 b) { GM_LANEWISE(static_cast<int16_t>(a.v[i] - b.v[i])); }
inline V8 vmin(V8 a, V8 b) { GM_LANEWISE(std::min(a.v[i], b.v[i])); }
inline V8 select(V8 m, V8 a, V8 b) { GM_LANEWISE(m.v[i] ? a.v[i] : b.v[i]); }
inline V8 lt(V8 a, V8 b) { GM_LANEWISE(static_cast<int16_t>(a.v[i] < b.v[i] ? -1 : 0)); }
inline V8 operator|(V8 a, V8 b) { GM_LANEWISE(static_cast<int16_t>(a.v[i] | b.v[i])); }
inline V8 hamming(V8 rl, V8 rh, V8 cl, V8 ch) {
  GM_LANEWISE(static_cast<int16_t>(
      std::bitset<16>(static_cast<uint16_t>(rl.v[i] ^ cl.v[i])).count() +
      std::bitset<16>(static_cast<uint16_t>(rh.v[i] ^ ch.v[i])).count()));
}
#undef GM_LANEWISE
inline V8 loadu(const int16_t* p) {
  V8 v;
  std::memcpy(v.v, p, 16);
  return v;
}
inline void storeu(int16_t* p, V8 v) { std::memcpy(p, v.v, 16); }
inline V8 load(const int16_t* p) { return loadu(p); }
inline void store(int16_t* p, V8 v) { storeu(p, v); }
inline int first_eq(V8 v, int16_t m) {
  for (int i = 0; i < 8; ++i)
    if (v.v[i] == m) return i;
  return -1;
}
inline void hmin4(V8 a, V8 b, V8 c, V8 d, int16_t* out) {
  const V8 v[4] = {a, b, c, d};
  for (int k = 0; k < 4; ++k) out[k] = *std::min_element(v[k].v, v[k].v + 8);
}
inline unsigned mask_lt(V8 v, V8 t) {
  unsigned m = 0;
  for (int i = 0; i < 8; ++i) m |= v.v[i] < t.v[i] ? 3u << (2 * i) : 0u;
  return m;
}
#endif
}  // namespace
}  // namespace groundmap


namespace groundmap {
namespace {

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

// The census of `img` as two int16 planes (low and high 16 bits of each 31-bit word). With rev_n > 0 each row is
// written reversed and clamped for the right image: out[j] = census at column clamp(rev_off - j, 0, w - 1),
// j = 0 .. rev_n - 1, so that a left pixel's 8 consecutive candidates d .. d + 7 are 8 consecutive words.
void census(const uint8_t* img, int h, int w, int n_threads, int rev_off, int rev_n, int16_t* out_lo,
            int16_t* out_hi) {
  constexpr int kPadX = 4, kPadY = 3;
  const int w16 = (w + 15) / 16 * 16;
  const int pw = w16 + 2 * kPadX + 16, ph = h + 2 * kPadY;
  const int row_n = rev_n > 0 ? rev_n : w;
  // signed copy (x ^ 0x80) so that an int8 compare orders like the uint8 grey values; borders replicate
  std::vector<int8_t> pad(static_cast<size_t>(pw) * ph);
  parallel_for(ph, n_threads, [&](int y, int) {
    const uint8_t* src = img + static_cast<size_t>(std::clamp(y - kPadY, 0, h - 1)) * w;
    int8_t* dst = pad.data() + static_cast<size_t>(y) * pw;
    for (int x = 0; x < kPadX; ++x) dst[x] = static_cast<int8_t>(src[0] ^ 0x80);
    for (int x = 0; x < w; ++x) dst[kPadX + x] = static_cast<int8_t>(src[x] ^ 0x80);
    for (int x = kPadX + w; x < pw; ++x) dst[x] = static_cast<int8_t>(src[w - 1] ^ 0x80);
  });
  const std::vector<CensusPair> pairs = census_pairs();
  parallel_for((h + 15) / 16, n_threads, [&](int chunk, int) {
    std::vector<int16_t> row_lo(static_cast<size_t>(w16)), row_hi(static_cast<size_t>(w16));
    for (int y = chunk * 16; y < std::min(h, chunk * 16 + 16); ++y) {
#ifdef GM_SGM_VECTOR
      for (int x = 0; x < w16; x += 16) {
        // the pairs in order dy = -3..0, dx = -4..4 (dy < 0 or dx < 0), unrolled: plane p holds bits 8p .. 8p + 7
        const int8_t* base = pad.data() + static_cast<size_t>(y + kPadY) * pw + x + kPadX;
        B16 plane[4];
#pragma GCC unroll 4
        for (int pl = 0; pl < 4; ++pl) {
          B16 acc = B16{};
#pragma GCC unroll 8
          for (int bit = 0; bit < 8; ++bit) {
            const int k = 8 * pl + bit;
            if (k < 31) {
              const int dy = -3 + k / 9, dx = -4 + k % 9;
              B16 a, b;
              std::memcpy(&a, base + dy * pw + dx, 16);
              std::memcpy(&b, base - dy * pw - dx, 16);
              acc |= (a > b) & static_cast<int8_t>(1 << bit);
            }
          }
          plane[pl] = acc;
        }
        // bytes of planes 0 / 1 (2 / 3) interleaved: the low (high) 16-bit halves of 16 census words
        const B16 l0 = interleave_lo(plane[0], plane[1]), l1 = interleave_hi(plane[0], plane[1]);
        const B16 h0 = interleave_lo(plane[2], plane[3]), h1 = interleave_hi(plane[2], plane[3]);
        std::memcpy(row_lo.data() + x, &l0, 16);
        std::memcpy(row_lo.data() + x + 8, &l1, 16);
        std::memcpy(row_hi.data() + x, &h0, 16);
        std::memcpy(row_hi.data() + x + 8, &h1, 16);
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
        row_lo[static_cast<size_t>(x)] = static_cast<int16_t>(bits & 0xFFFFu);
        row_hi[static_cast<size_t>(x)] = static_cast<int16_t>(bits >> 16);
      }
#endif
      int16_t* lo = out_lo + static_cast<size_t>(y) * row_n;
      int16_t* hi = out_hi + static_cast<size_t>(y) * row_n;
      if (rev_n > 0) {
        for (int j = 0; j < rev_n; ++j) {
          const size_t xs = static_cast<size_t>(std::clamp(rev_off - j, 0, w - 1));
          lo[j] = row_lo[xs];
          hi[j] = row_hi[xs];
        }
      } else {
        std::memcpy(lo, row_lo.data(), static_cast<size_t>(w) * 2);
        std::memcpy(hi, row_hi.data(), static_cast<size_t>(w) * 2);
      }
    }
  });
}

// One row's layout: pixel x searches disparities s[x] .. s[x] + 8 nb[x] - 1, stored from lane off[x] of the
// row's arrays, with 8 guard lanes before every pixel and after the last one.
struct RowLayout {
  std::vector<int16_t> s, nb, e;  // e = s + 8 nb (nb = 0: e far below s, so no path reads the pixel in place)
  std::vector<int32_t> off;
  int total = 0, max_nb = 0;
  // [lo, hi] of each pixel clipped to [glo, ghi], its length rounded up to whole blocks with the slack split
  // evenly below and above, then shifted inside the global range where that is wide enough.
  void build(const int16_t* lo, const int16_t* hi, int w, int glo, int ghi) {
    s.resize(static_cast<size_t>(w));
    nb.resize(static_cast<size_t>(w));
    e.resize(static_cast<size_t>(w));
    off.resize(static_cast<size_t>(w));
    int pos = 8;
    max_nb = 0;
    for (int x = 0; x < w; ++x) {
      const int l = std::max<int>(lo[x], glo), h = std::min<int>(hi[x], ghi);
      int n = 0, start = 0;
      if (h >= l) {
        n = (h - l + 8) / 8;
        start = l - (8 * n - (h - l + 1)) / 2;
        start = std::min(start, ghi - 8 * n + 1);
        start = std::max(start, glo);
      }
      s[x] = static_cast<int16_t>(start);
      nb[x] = static_cast<int16_t>(n);
      e[x] = static_cast<int16_t>(n > 0 ? start + 8 * n : -30000);
      if (n == 0) s[x] = 30000;
      off[x] = pos;
      pos += 8 * n + 8;
      max_nb = std::max(max_nb, n);
    }
    total = pos;
  }
};

// Raw pointers into a RowLayout, taken once per row: the pixel loops then read them from registers instead of
// reloading each std::vector's storage after every store (~20 instructions a pixel and path).
struct LayoutView {
  const int16_t *s, *e, *nb;
  const int32_t* off;
  explicit LayoutView(const RowLayout& l) : s(l.s.data()), e(l.e.data()), nb(l.nb.data()), off(l.off.data()) {}
};

// Where one path's previous pixel q is, as seen from pixel p: p[i] is q's cost at p's disparity s_p + i, for
// i in -1 .. 8 nb_p. A path that starts at p reads zeros (then L_p = C_p).
struct PathSource {
  const int16_t* p;
  int16_t min_q;
  int16_t p2;
};

struct AlignedBuf {  // int16 lanes on 16-byte boundaries (std::vector<V8> storage)
  std::vector<V8> v;
  int16_t* data() { return reinterpret_cast<int16_t*>(v.data()); }
  const int16_t* data() const { return reinterpret_cast<const int16_t*>(v.data()); }
  void fit(size_t lanes) {
    if (v.size() * 8 < lanes) v.resize((lanes + 7) / 8);
  }
};

struct BandMatcher {
  const int16_t *cl_lo, *cl_hi, *cr_lo, *cr_hi;  // census planes: left (h, w), right reversed (h, n_j)
  const uint8_t* grey_l;
  const int16_t *lo, *hi;
  std::vector<int16_t> p2_table;  // P2 by the absolute grey step between a path's pixels
  // uniqueness threshold by the least total m: min(32767, m * 100 / (100 - u) + 1), a lookup instead of an
  // integer division per pixel
  std::vector<int16_t> uniq_thr;
  const int16_t* p2_lut = nullptr;  // p2_table.data(), read once per pixel and path
  V8 vP1{};                         // splat(P.p1), once per band rather than per pixel
  int h, w;
  SgmParams P;
  int joff;  // candidate (x, d) -> index j = d - x + joff into the right-view arrays
  int n_j;

  // per-thread buffers
  RowLayout lay_prev, lay_cur;
  AlignedBuf C, S, Lv_prev[3], Lv_cur[3], Lh, Lr, zeros, scratch[4];
  std::vector<int16_t> minv_prev[3], minv_cur[3], minh;
  const int16_t *r_lo = nullptr, *r_hi = nullptr;  // this row's right census by j
  std::vector<int16_t> rmin, rarg, best;
  std::vector<float> sub, lag;

  // q = pixel qx of layout lq with path costs Lq (guards infinite), seen from pixel x of lay_cur.
  PathSource source(bool has_q, const LayoutView& lq, const LayoutView& lp, const int16_t* Lq, const int16_t* minq,
                    int qx, int x, int k, const uint8_t* grey_q, const uint8_t* grey_p) {
    const int sp = lp.s[x];
    if (has_q) {
      const int16_t p2 = p2_lut[std::abs(int(grey_q[qx]) - int(grey_p[x]))];
      // q's run (or its guards) covers p's lanes -1 .. 8 nb_p: read it in place (e = s + 8 nb, nb = 0: never)
      const int sq = lq.s[qx];
      if (sp >= sq - 7 && lp.e[x] <= lq.e[qx] + 7) return {Lq + lq.off[qx] + (sp - sq), minq[qx], p2};
      if (lq.nb[qx] > 0) {
        const int nbp = lp.nb[x], nbq = lq.nb[qx], o = sp - lq.s[qx];
        const int16_t* q = Lq + lq.off[qx];
        int16_t* sc = scratch[k].data() + 8;
        for (int i = -1; i <= 8 * nbp; ++i) {
          const int iq = o + i;
          sc[i] = iq >= 0 && iq < 8 * nbq ? q[iq] : kInf;
        }
        return {sc, minq[qx], p2};
      }
    }
    return {zeros.data() + 8, 0, static_cast<int16_t>(P.p2)};
  }

  // The path costs of pixel p from N sources: L_k(d) = C(d) + min(L_q(d), L_q(d -+ 1) + P1, min_q + P2) - min_q.
  // Stores each path's costs and their minima; with kSum, S = the sum of the N paths.
  template <int N, bool kSum>
  inline void paths(const int16_t* c, int nb, const PathSource* srcs, int16_t* const* out, int16_t* mins,
                    int16_t* s) const {
    const V8 P1 = vP1, inf = splat(kInf);
    V8 base[N], subv[N], vm[4] = {inf, inf, inf, inf};
    for (int k = 0; k < N; ++k) {
      base[k] = splat(srcs[k].min_q + srcs[k].p2);
      subv[k] = splat(srcs[k].min_q);
    }
    for (int j = 0; j < 8 * nb; j += 8) {
      const V8 cj = load(c + j);
      V8 acc = splat(0);
      for (int k = 0; k < N; ++k) {
        const int16_t* q = srcs[k].p + j;
        const V8 nbr = vmin(loadu(q - 1), loadu(q + 1)) + P1;
        const V8 L = cj + vmin(vmin(loadu(q), base[k]), nbr) - subv[k];
        store(out[k] + j, L);
        vm[k] = vmin(vm[k], L);
        if (kSum) acc = acc + L;
      }
      if (kSum) store(s + j, acc);
    }
    int16_t m[4];
    hmin4(vm[0], vm[1], vm[2], vm[3], m);
    for (int k = 0; k < N; ++k) mins[k] = m[k];
  }

  // Right to left at pixel x: the path from the right (into Lr; Lh keeps the path from the left for the fit of the
  // row paths), the total T = S + L, the winner with uniqueness / range edge / sub-pixel, the right view's minima.
  inline void finish_pixel(int x, const PathSource& src, const LayoutView& lc) {
    const int nb = lc.nb[x], s0 = lc.s[x], off = lc.off[x];
    const V8 P1 = vP1, inf = splat(kInf);
    const V8 base = splat(src.min_q + src.p2), subv = splat(src.min_q);
    const int16_t* c = C.data() + off;
    int16_t* lh = Lh.data() + off;
    int16_t* t = S.data() + off;
    int16_t* lr = Lr.data() + off;  // the path from the right; lh keeps the path from the left
    V8 vmL = inf, vmT = inf;
    for (int j = 0; j < 8 * nb; j += 8) {
      const int16_t* q = src.p + j;
      const V8 nbr = vmin(loadu(q - 1), loadu(q + 1)) + P1;
      const V8 L = load(c + j) + vmin(vmin(loadu(q), base), nbr) - subv;
      store(lr + j, L);
      vmL = vmin(vmL, L);
      const V8 T = load(t + j) + L;
      store(t + j, T);
      vmT = vmin(vmT, T);
    }
    int16_t m2[4];
    hmin4(vmL, vmT, vmT, vmT, m2);
    minh[x] = m2[0];
    const int16_t m = m2[1];
    best[x] = kNoMatch;
    int dr = -1;  // winner relative to s0: the smallest disparity of least total cost
    for (int j = 0; j < 8 * nb; j += 8) {
      const int i = first_eq(load(t + j), m);
      if (i >= 0) {
        dr = j + i;
        break;
      }
    }
    const int d = s0 + dr;
    const int lo_eff = std::max(s0, P.global_lo), hi_eff = std::min(s0 + 8 * nb - 1, P.global_hi);
    const bool edge = (d == lo_eff && lo_eff > P.global_lo) || (d == hi_eff && hi_eff < P.global_hi);
    bool ok = !edge;
    if (ok && P.uniqueness_pct > 0) {
      // unique: every total cost farther than 1 px from the winner is above m * 100 / (100 - u); a tie is not
      // unique either (OpenCV uses <, which lets a textureless region with zero cost through)
      const V8 thr = splat(uniq_thr[static_cast<size_t>(std::max<int16_t>(m, 0))]);
      // the winner's lanes -1 .. +1 are excluded: set to the largest cost for the test, then restored (lanes -1
      // and 8 nb are guards, outside the blocks tested)
      const int16_t keep[3] = {t[dr - 1], t[dr], t[dr + 1]};
      t[dr - 1] = t[dr] = t[dr + 1] = 32767;
      unsigned any = 0;
      for (int j = 0; j < 8 * nb; j += 8) any |= mask_lt(load(t + j), thr);
      t[dr - 1] = keep[0];
      t[dr] = keep[1];
      t[dr + 1] = keep[2];
      ok = any == 0;
    }
    if (ok) {
      float ds = static_cast<float>(d), dh = 0.f;
      if (d > lo_eff && d < hi_eff) {
        // Equiangular (V) fit, not a parabola: SGM totals of census costs are V-shaped about the minimum
        // (slopes ~P1), and a parabola pulls them to whole pixels (pixel locking: robust spread of the
        // disparity error 0.205 px against 0.167 on the demo recording).
        const int sm = t[dr - 1], sp = t[dr + 1];
        const int slope = std::max(sm, sp) - m;
        if (slope > 0) ds += static_cast<float>(sm - sp) / static_cast<float>(2 * slope);
        // The same fit on the two row paths alone: the downward paths carry the rows above, so on a surface
        // whose disparity grows downwards (the ground) the total lags by a few rows' disparity change; the
        // row paths do not (noisier, unbiased). Their difference is the caller's lag estimate.
        const int hm = lh[dr - 1] + lr[dr - 1], h0 = lh[dr] + lr[dr], hp = lh[dr + 1] + lr[dr + 1];
        const int hslope = std::max(hm, hp) - h0;
        if (hslope > 0)
          dh = std::min(1.f, std::max(-1.f, static_cast<float>(hm - hp) / static_cast<float>(2 * hslope)));
        dh += static_cast<float>(d) - ds;
      }
      lag[x] = dh;
      best[x] = static_cast<int16_t>(d);
      sub[x] = ds;
    }
    if (P.disp12_max_diff >= 0) {
      // right-view winners: for each right column xr = x - d, the d of least total cost over the left pixels
      const bool inside = s0 >= P.global_lo && s0 + 8 * nb - 1 <= P.global_hi;
      int16_t *rm = rmin.data() + (s0 - x + joff), *ra = rarg.data() + (s0 - x + joff);
      V8 dv = splat(s0) + iota8();
      const V8 eight = splat(8);
      for (int j = 0; j < 8 * nb; j += 8, dv = dv + eight) {
        V8 T = load(t + j);
        if (!inside) T = select(lt(dv, splat(P.global_lo)) | lt(splat(P.global_hi), dv), inf, T);
        const V8 old = loadu(rm + j);
        storeu(rm + j, vmin(T, old));
        storeu(ra + j, select(lt(T, old), dv, loadu(ra + j)));
      }
    }
  }

  // Matching costs of pixel x's blocks.
  inline void costs(int x, int16_t lo16, int16_t hi16, const LayoutView& lc) {
    const int nb = lc.nb[x], s0 = lc.s[x];
    int16_t* c = C.data() + lc.off[x];
    const V8 cl_lo = splat(lo16), cl_hi = splat(hi16);
    const int16_t *rl = r_lo + (s0 - x + joff), *rh = r_hi + (s0 - x + joff);
    if (s0 >= P.global_lo && s0 + 8 * nb - 1 <= P.global_hi) {  // the usual case: no lane outside the range
      for (int j = 0; j < 8 * nb; j += 8) store(c + j, hamming(loadu(rl + j), loadu(rh + j), cl_lo, cl_hi));
      return;
    }
    for (int j = 0; j < 8 * nb; j += 8) {
      const int d0 = s0 + j;
      V8 cv = hamming(loadu(rl + j), loadu(rh + j), cl_lo, cl_hi);
      if (d0 < P.global_lo || d0 + 7 > P.global_hi) {
        const V8 dv = splat(d0) + iota8();
        cv = select(lt(dv, splat(P.global_lo)) | lt(splat(P.global_hi), dv), splat(kOutCost), cv);
      }
      store(c + j, cv);
    }
  }

  // NV downward paths (down; with 3: also down-right, down-left) and, in produced rows, the path from the left.
  template <int NV>
  void left_to_right(int, bool produce, bool has_prev, const int16_t* c_lo, const int16_t* c_hi, const uint8_t* gl) {
    const int dx[3] = {0, -1, 1};  // down (from above), down-right (from up-left), down-left (from up-right)
    int16_t* lh = Lh.data();
    const LayoutView lc(lay_cur), lp(lay_prev);
    for (int x = 0; x < w; ++x) {
      const int nb = lc.nb[x], off = lc.off[x];
      if (nb == 0) continue;
      costs(x, c_lo[x], c_hi[x], lc);
      PathSource src[NV + 1];
      int16_t* dst[NV + 1];
      for (int k = 0; k < NV; ++k) {
        const int qx = x + dx[k];
        src[k] = source(has_prev && qx >= 0 && qx < w, lp, lc, Lv_prev[k].data(), minv_prev[k].data(), qx, x, k,
                        gl - w, gl);
        dst[k] = Lv_cur[k].data() + off;
      }
      dst[NV] = lh + off;
      int16_t mins[4];
      if (produce) {
        src[NV] = source(x > 0, lc, lc, lh, minh.data(), x - 1, x, 3, gl, gl);
        paths<NV + 1, true>(C.data() + off, nb, src, dst, mins, S.data() + off);
        minh[x] = mins[NV];
      } else {
        paths<NV, false>(C.data() + off, nb, src, dst, mins, nullptr);
      }
      for (int k = 0; k < NV; ++k) minv_cur[k][x] = mins[k];
    }
  }

  void run_band(int r0, int r1, float* out, float* lag_out) {
    const int start = std::max(0, r0 - P.warmup_rows);
    vP1 = splat(P.p1);
    best.resize(static_cast<size_t>(w));
    sub.resize(static_cast<size_t>(w));
    lag.resize(static_cast<size_t>(w));
    minh.resize(static_cast<size_t>(w));
    for (int k = 0; k < 3; ++k) {
      minv_prev[k].resize(static_cast<size_t>(w));
      minv_cur[k].resize(static_cast<size_t>(w));
    }
    const V8 inf = splat(kInf);
    for (int v = start; v < r1; ++v) {
      const bool produce = v >= r0;
      const size_t row = static_cast<size_t>(v) * w;
      lay_cur.build(lo + row, hi + row, w, P.global_lo, P.global_hi);
      const size_t n = static_cast<size_t>(lay_cur.total) + 8;
      const size_t scratch_n = 8 * static_cast<size_t>(std::max(lay_cur.max_nb, lay_prev.max_nb)) + 24;
      if (zeros.v.size() * 8 < scratch_n) zeros.v.assign((scratch_n + 7) / 8, splat(0));
      for (auto& sc : scratch) sc.fit(scratch_n);
      C.fit(n);
      S.fit(n);
      for (int k = 0; k < 3; ++k) Lv_cur[k].fit(n);
      Lh.fit(n);
      Lr.fit(n);
      int16_t* lv[3] = {Lv_cur[0].data(), Lv_cur[1].data(), Lv_cur[2].data()};
      const int n_down = P.n_paths == 5 ? 3 : 1;  // downward paths in use (only their guards are read)
      int16_t* lh = Lh.data();
      for (int x = 0; x <= w; ++x) {  // the guards before each pixel and after the last: infinite path costs
        const size_t g = x < w ? static_cast<size_t>(lay_cur.off[static_cast<size_t>(x)] - 8)
                               : static_cast<size_t>(lay_cur.total - 8);
        for (int k = 0; k < n_down; ++k) store(lv[k] + g, inf);
        store(lh + g, inf);
        store(Lr.data() + g, inf);
      }
      r_lo = cr_lo + static_cast<size_t>(v) * n_j;
      r_hi = cr_hi + static_cast<size_t>(v) * n_j;
      const int16_t *c_lo = cl_lo + row, *c_hi = cl_hi + row;
      const uint8_t* gl = grey_l + row;
      const bool has_prev = v > start;
      // left to right: costs, the downward paths and the path from the left
      if (P.n_paths == 5)
        left_to_right<3>(v, produce, has_prev, c_lo, c_hi, gl);
      else
        left_to_right<1>(v, produce, has_prev, c_lo, c_hi, gl);
      if (produce) {
        std::fill(rmin.begin(), rmin.end(), kInf);
        const LayoutView lc(lay_cur);
        for (int x = w - 1; x >= 0; --x) {
          if (lc.nb[x] == 0) {
            best[x] = kNoMatch;
            continue;
          }
          const PathSource src = source(x + 1 < w, lc, lc, Lr.data(), minh.data(), x + 1, x, 0, gl, gl);
          finish_pixel(x, src, lc);
        }
        float* o = out + row;
        for (int x = 0; x < w; ++x) {
          const int d = best[x];
          bool ok = d != kNoMatch;
          if (ok && P.disp12_max_diff >= 0) {
            const int dr = rarg[static_cast<size_t>(d - x + joff)];
            ok = std::abs(dr - d) <= P.disp12_max_diff;
          }
          o[x] = ok ? sub[x] : std::numeric_limits<float>::quiet_NaN();
          if (lag_out) lag_out[row + x] = ok ? lag[x] : std::numeric_limits<float>::quiet_NaN();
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
                   const SgmParams& params, float* out, float* lag_out) {
  const int d_lo = params.global_lo, d_hi = params.global_hi + 8;
  const int joff = w - 1 - d_lo, n_j = w + (d_hi - d_lo + 1) + 16;
  // census planes, every element written by census() (not value-initialised: ~16 MB at 1600x1200)
  const size_t n_l = static_cast<size_t>(h) * w, n_r = static_cast<size_t>(h) * n_j;
  std::unique_ptr<int16_t[]> cl_lo(new int16_t[n_l]), cl_hi(new int16_t[n_l]);
  std::unique_ptr<int16_t[]> cr_lo(new int16_t[n_r]), cr_hi(new int16_t[n_r]);
  census(left, h, w, params.n_threads, 0, 0, cl_lo.get(), cl_hi.get());
  census(right, h, w, params.n_threads, joff, n_j, cr_lo.get(), cr_hi.get());
  const int n_bands = (h + params.band_rows - 1) / params.band_rows;
  const int n_threads = std::max(1, std::min(params.n_threads, n_bands));
  std::vector<BandMatcher> matchers(static_cast<size_t>(n_threads));
  for (auto& m : matchers) {
    m.cl_lo = cl_lo.get();
    m.cl_hi = cl_hi.get();
    m.cr_lo = cr_lo.get();
    m.cr_hi = cr_hi.get();
    m.grey_l = left;
    m.p2_table.resize(256);
    for (int g = 0; g < 256; ++g)
      m.p2_table[static_cast<size_t>(g)] = static_cast<int16_t>(
          params.p2_edge > 0 ? std::max(params.p1 + 1, params.p2 * params.p2_edge / (params.p2_edge + g)) : params.p2);
    if (params.uniqueness_pct > 0) {
      m.uniq_thr.resize(32768);
      for (int t = 0; t < 32768; ++t)
        m.uniq_thr[static_cast<size_t>(t)] =
            static_cast<int16_t>(std::min(32767, t * 100 / (100 - params.uniqueness_pct) + 1));
    }
    m.p2_lut = m.p2_table.data();
    m.lo = lo;
    m.hi = hi;
    m.h = h;
    m.w = w;
    m.P = params;
    m.joff = joff;
    m.n_j = n_j;
    m.rmin.assign(static_cast<size_t>(m.n_j), kInf);
    m.rarg.assign(static_cast<size_t>(m.n_j), -1);
  }
  parallel_for(n_bands, n_threads, [&](int band, int t) {
    matchers[static_cast<size_t>(t)].run_band(band * params.band_rows, std::min(h, (band + 1) * params.band_rows),
                                              out, lag_out);
  });
}

}  // namespace groundmap

// ---------------------------------------------------------------------------------------------------------
// Post-processing of a disparity image: OpenCV's speckle filter, exactly, without the round trip through
// numpy's fixed-point copies (issue 15: ~27 CPU ms a 1600x1200 frame went to filterSpeckles and its passes).
//
// filterSpeckles removes every 4-connected region of at most max_size pixels, where neighbours belong together
// when both are valid and their 1/16 px values differ by at most max_diff. The regions are the connected
// components of that graph, so any labelling gives OpenCV's result: here runs of horizontally connected pixels
// are labelled per row (threads over rows), then runs touching across rows are joined by union-find, band by
// band in parallel (a band's unions touch only its own runs), then across the band boundaries.
namespace groundmap {
namespace {

struct RunForest {
  std::vector<int32_t> parent, size;
  int32_t find(int32_t a) {
    while (parent[static_cast<size_t>(a)] != a) {
      const int32_t g = parent[static_cast<size_t>(parent[static_cast<size_t>(a)])];
      parent[static_cast<size_t>(a)] = g;  // path halving
      a = g;
    }
    return a;
  }
  void join(int32_t a, int32_t b) {
    a = find(a);
    b = find(b);
    if (a == b) return;
    if (size[static_cast<size_t>(a)] < size[static_cast<size_t>(b)]) std::swap(a, b);
    parent[static_cast<size_t>(b)] = a;
    size[static_cast<size_t>(a)] += size[static_cast<size_t>(b)];
  }
};

}  // namespace

void disparity_speckle(float* d, int h, int w, const SpeckleParams& sp) {
  const size_t n = static_cast<size_t>(h) * w;
  const int bad = sp.invalid_fixed, md = sp.max_diff;
  // Kept per calling thread between frames (fresh pages cost more than the passes that fill them): the 1/16 px
  // values OpenCV would see (bad = invalid) and each row's runs as [x0, x1) pairs.
  thread_local std::vector<int16_t> fx_buf;
  thread_local std::vector<std::vector<int32_t>> runs_buf;
  if (fx_buf.size() < n) fx_buf.resize(n);
  if (runs_buf.size() < static_cast<size_t>(h)) runs_buf.resize(static_cast<size_t>(h));
  std::vector<std::vector<int32_t>>& runs = runs_buf;  // the caller's: the worker threads' thread_local differ
  int16_t* fx = fx_buf.data();
  std::vector<int32_t> row_off(static_cast<size_t>(h) + 1, 0);
  // 1. fixed point, then the row's runs: a run is a maximal stretch of valid pixels whose neighbours differ by
  // at most max_diff
  parallel_for(h, sp.n_threads, [&](int y, int) {
    const float* dr = d + static_cast<size_t>(y) * w;
    int16_t* f = fx + static_cast<size_t>(y) * w;
    for (int x = 0; x < w; ++x) {
      const float v = dr[x];
      // round half to even by the 1.5 * 2^23 trick (exact for |16 v| < 2^22; nearbyint is a library call on
      // baseline x86-64), then numpy's float -> int16 cast; NaN is invalid
      const float r16 = (v * 16.f + 12582912.f) - 12582912.f;
      f[x] = v == v ? static_cast<int16_t>(static_cast<int>(r16)) : static_cast<int16_t>(bad);
    }
    std::vector<int32_t>& r = runs[static_cast<size_t>(y)];
    r.clear();
    bool pv = false;
    int prev = 0;
    for (int x = 0; x < w; ++x) {
      const int q = f[x];
      const bool v = q != bad;
      if (!(pv && v && std::abs(q - prev) <= md)) {
        if (pv) r.push_back(x);
        if (v) r.push_back(x);
      }
      pv = v;
      prev = q;
    }
    if (pv) r.push_back(w);
    row_off[static_cast<size_t>(y) + 1] = static_cast<int32_t>(r.size() / 2);
  });
  for (int y = 0; y < h; ++y) row_off[static_cast<size_t>(y) + 1] += row_off[static_cast<size_t>(y)];
  const int32_t n_runs = row_off[static_cast<size_t>(h)];
  RunForest uf;
  uf.parent.resize(static_cast<size_t>(n_runs));
  uf.size.resize(static_cast<size_t>(n_runs));
  for (int y = 0; y < h; ++y) {
    const std::vector<int32_t>& r = runs[static_cast<size_t>(y)];
    for (size_t k = 0; k < r.size() / 2; ++k) {
      const size_t id = static_cast<size_t>(row_off[static_cast<size_t>(y)]) + k;
      uf.parent[id] = static_cast<int32_t>(id);
      uf.size[id] = r[2 * k + 1] - r[2 * k];
    }
  }
  // 2. join the runs of rows y - 1 and y that overlap and touch somewhere (a vertical pair within max_diff)
  auto join_rows = [&](int y) {
    const int16_t *fa = fx + static_cast<size_t>(y - 1) * w, *fb = fa + w;
    const std::vector<int32_t>&ra = runs[static_cast<size_t>(y) - 1], &rb = runs[static_cast<size_t>(y)];
    const int32_t oa = row_off[static_cast<size_t>(y) - 1], ob = row_off[static_cast<size_t>(y)];
    size_t i = 0, j = 0;
    while (i < ra.size() && j < rb.size()) {
      const int lo = std::max(ra[i], rb[j]), hi = std::min(ra[i + 1], rb[j + 1]);
      for (int x = lo; x < hi; ++x)
        if (std::abs(int(fa[x]) - int(fb[x])) <= md) {
          uf.join(oa + static_cast<int32_t>(i / 2), ob + static_cast<int32_t>(j / 2));
          break;
        }
      if (ra[i + 1] < rb[j + 1])
        i += 2;
      else
        j += 2;
    }
  };
  const int n_bands = std::max(1, std::min(sp.n_threads, h / 32));
  const int band_h = (h + n_bands - 1) / n_bands;
  parallel_for(n_bands, sp.n_threads, [&](int b, int) {  // a band's unions touch only its own runs
    for (int y = std::max(1, b * band_h + 1); y < std::min(h, (b + 1) * band_h); ++y) join_rows(y);
  });
  for (int b = 1; b < n_bands; ++b)
    if (b * band_h < h) join_rows(b * band_h);
  // 3. runs of small regions, then the output: invalid pixels (gaps between runs, removed runs, and with
  // left_check_max_d >= 0 matches left of the right image) NaN or the median's fill
  std::vector<uint8_t> removed(static_cast<size_t>(n_runs));
  for (int32_t i = 0; i < n_runs; ++i)
    removed[static_cast<size_t>(i)] = uf.size[static_cast<size_t>(uf.find(i))] <= sp.max_size;
  const float nan = std::numeric_limits<float>::quiet_NaN();
  // d <= left_check_max_d: x - d < 0 is possible only left of column left_check_max_d + 1
  const int x_check = std::min(w, sp.left_check_max_d + 1);
  parallel_for(h, sp.n_threads, [&](int y, int) {
    float* dr = d + static_cast<size_t>(y) * w;
    const std::vector<int32_t>& r = runs[static_cast<size_t>(y)];
    const uint8_t* rm = removed.data() + row_off[static_cast<size_t>(y)];
    auto invalidate = [&](int x0, int x1) {
      if (sp.fill_big > 0)
        for (int x = x0; x < x1; ++x) dr[x] = (x + y) % 2 == 0 ? -sp.fill_big : sp.fill_big;
      else
        for (int x = x0; x < x1; ++x) dr[x] = nan;
    };
    int x_end = 0;  // end of the previous run
    for (size_t k = 0; k < r.size() / 2; ++k) {
      const int x0 = r[2 * k], x1 = r[2 * k + 1];
      invalidate(x_end, x0);
      if (rm[k]) {
        invalidate(x0, x1);
      } else {
        for (int x = x0; x < std::min(x1, x_check); ++x)
          if (static_cast<float>(x) - dr[x] < 0.f) invalidate(x, x + 1);
      }
      x_end = x1;
    }
    invalidate(x_end, w);
  });
}

void median_restore(float* m, const float* filled, size_t n, float big) {
  const float half = big / 2, nan = std::numeric_limits<float>::quiet_NaN();
  for (size_t i = 0; i < n; ++i)
    if (std::abs(filled[i]) > half || std::abs(m[i]) > half) m[i] = nan;
}

}  // namespace groundmap
