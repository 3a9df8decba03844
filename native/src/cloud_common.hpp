// Pieces shared by the point kernels of cloud.cpp (points from arrays) and disparity_voxels.cpp (points straight
// from a disparity image): the thread split, the pixel validity rule, and the voxel sums. One definition of each,
// so that the two paths compute every point and every sum with the same operations in the same order and give
// the same bits.
#pragma once
#include "cloud.hpp"
#include "slot_table.hpp"

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <new>
#include <thread>
#include <type_traits>
#include <vector>

// The per-point body of accumulate() is a lambda handed to the point source's loop: inlined there, the next
// point's division and transform overlap this one's voxel lookup (GCC kept it a call: ~6 % slower).
#if defined(__GNUC__) || defined(__clang__)
#define GM_ALWAYS_INLINE __attribute__((always_inline))
#else
#define GM_ALWAYS_INLINE
#endif

namespace groundmap {
namespace detail {

// Split [0, n) into chunks of `grain` items taken in turn from a shared counter by n_threads threads (the
// caller's thread works too). Each item is computed alone, so the split never changes a result.
template <class F>
void parallel_chunks(int64_t n, int64_t grain, int n_threads, F f) {
  if (n <= 0) return;
  grain = std::max<int64_t>(1, grain);
  const int64_t n_chunks = (n + grain - 1) / grain;
  n_threads = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(n_threads, n_chunks)));
  if (n_threads == 1) {
    for (int64_t c = 0; c < n_chunks; ++c) f(c, c * grain, std::min(n, (c + 1) * grain));
    return;
  }
  std::atomic<int64_t> next{0};
  auto work = [&]() {
    for (int64_t c = next.fetch_add(1); c < n_chunks; c = next.fetch_add(1)) f(c, c * grain, std::min(n, (c + 1) * grain));
  };
  std::vector<std::thread> pool;
  for (int t = 1; t < n_threads; ++t) pool.emplace_back(work);
  work();
  for (auto& t : pool) t.join();
}

// floor of a finite double within int64 range, exact, without the libm call std::floor is at baseline x86-64
// (no SSE4.1 round instruction): truncate, then step down for negative non-integers.
inline int64_t floor_i64(double x) {
  const int64_t t = static_cast<int64_t>(x);
  return t - (x < static_cast<double>(t) ? 1 : 0);
}

inline bool pixel_ok(float d, const PixelRule& r) {
  if (r.compare_f32) {
    const float t = static_cast<float>(r.d_min);
    return r.has_max_depth ? (d >= t) : (d > t);  // NaN compares false
  }
  const double dd = static_cast<double>(d);
  return r.has_max_depth ? (dd >= r.d_min) : (dd > r.d_min);
}

inline double pixel_depth(float d, const PixelRule& r) { return r.fb / (static_cast<double>(d) + r.doffs_px); }

// The whole rule of stereo/points.py pixels_with_depth: the disparity test, then the depth itself at the limit.
inline bool pixel_valid(float d, const PixelRule& r) {
  bool ok = pixel_ok(d, r);
  if (ok && r.has_max_depth) ok = pixel_depth(d, r) <= r.max_depth_m;
  return ok;
}

// One output coordinate of (u z, v z, z) through a row of a 3x3 / 3x4 map, in cv2.transform's order of
// operations ((m0 x + m1 y) + m2 z) + t.
inline double map_row(const double* m, double x, double y, double z, double t) {
  return m[0] * x + m[1] * y + m[2] * z + t;
}

// ----------------------------------------------------------------------------------------------------------
// Voxel sums. 21 bits per axis, as voxel.cpp: +-1M voxels per axis (+-10 km at 1 cm).
constexpr int64_t kBits = 21;
constexpr int64_t kHalf = int64_t{1} << (kBits - 1);
constexpr int64_t kMask = (int64_t{1} << kBits) - 1;

inline int64_t pack(int64_t ix, int64_t iy, int64_t iz) {
  return ((ix + kHalf) & kMask) | (((iy + kHalf) & kMask) << kBits) | (((iz + kHalf) & kMask) << (2 * kBits));
}

template <class A>
constexpr bool kMayBeMissing = std::is_floating_point<A>::value;

// Points per chunk of the voxel grid. Fixed (not a function of the thread count), so the summation order and
// hence every bit of the result is the same for any number of threads.
constexpr int64_t kVoxelChunk = int64_t{1} << 19;

// Per-voxel sums of one chunk of points, voxels in order of first point, one record a voxel:
// [key (bits), count, x, y, z, attr sums (k), attr counts (k, float attributes only)] as doubles, records
// 64-byte aligned so that a voxel with RGB (8 doubles) is one cache line: adding a run to its voxel then costs
// one miss, not one per array.
template <class A>
class VoxelSums {
 public:
  explicit VoxelSums(int64_t k) : k_(k), stride_(5 + k + (kMayBeMissing<A> ? k : 0)) {}
  VoxelSums(const VoxelSums&) = delete;
  VoxelSums& operator=(const VoxelSums&) = delete;
  VoxelSums(VoxelSums&& o) noexcept : k_(o.k_), stride_(o.stride_), n_(o.n_), cap_(o.cap_), rec_(o.rec_) {
    o.rec_ = nullptr;
    o.n_ = o.cap_ = 0;
  }
  ~VoxelSums() { std::free(rec_); }

  size_t size() const { return n_; }
  size_t stride() const { return stride_; }
  int64_t key(size_t v) const {
    int64_t key;
    std::memcpy(&key, rec_ + v * stride_, sizeof key);
    return key;
  }
  double* rec(size_t v) { return rec_ + v * stride_; }
  const double* rec(size_t v) const { return rec_ + v * stride_; }
  int64_t k() const { return k_; }

  // A new voxel of zero sums; returns its slot.
  int64_t add(int64_t key) {
    if (n_ == cap_) grow();
    double* r = rec_ + n_ * stride_;
    std::fill(r, r + stride_, 0.0);
    std::memcpy(r, &key, sizeof key);
    return static_cast<int64_t>(n_++);
  }

 private:
  void grow() {
    const size_t cap = std::max<size_t>(1024, 2 * cap_);
    const size_t bytes = (cap * static_cast<size_t>(stride_) * sizeof(double) + 63) / 64 * 64;
    auto* fresh = static_cast<double*>(std::aligned_alloc(64, bytes));
    if (fresh == nullptr) throw std::bad_alloc();
    if (n_ > 0) std::memcpy(fresh, rec_, n_ * static_cast<size_t>(stride_) * sizeof(double));
    std::free(rec_);
    rec_ = fresh;
    cap_ = cap;
  }
  int64_t k_;
  size_t stride_;
  size_t n_ = 0, cap_ = 0;
  double* rec_ = nullptr;
};

// The sums of points [b, e) of a point source into s. Src gives the chunk's xy bounding box (a box that holds
// it; only speed depends on it) and visits the points in order: src.bbox(b, e, lo_x, hi_x, lo_y, hi_y) and
// src.for_each(b, e, f) with f(x, y, z, const A* attrs). KF > 0: the attribute count known at compile time (3
// for RGB), so a run's sums can live in registers.
template <class A, int KF, class Src>
void accumulate(const Src& src, int64_t b, int64_t e, int64_t k_runtime, double inv, VoxelSums<A>& s) {
  const int64_t k = KF > 0 ? KF : k_runtime;
  SlotTable table(static_cast<size_t>((e - b) / 32 + 16));  // ~30 points a voxel in a stereo frame; grows
  // The voxels one image row touches are mostly the ones the rows just above touched: a small direct-mapped
  // cache (64 KB) in front of the table answers most lookups.
  constexpr size_t kCache = 4096;
  struct Cached {
    int64_t key, slot;
  };
  std::vector<Cached> cache(kCache, Cached{-1, 0});
  // A stereo frame spans a few metres: when the chunk's xy extent is small, a dense (x, y) column index (int32
  // heads, a short list of voxels per column, chained through `next`) replaces the hash; it stays in cache.
  double lo_x = std::numeric_limits<double>::infinity(), lo_y = lo_x, hi_x = -lo_x, hi_y = -lo_x;
  src.bbox(b, e, lo_x, hi_x, lo_y, hi_y);
  const int64_t ix0 = floor_i64(lo_x * inv), iy0 = floor_i64(lo_y * inv);  // floor(x * inv) is monotone in x
  const int64_t nx = floor_i64(hi_x * inv) - ix0 + 1, ny = floor_i64(hi_y * inv) - iy0 + 1;
  const bool in_range = ix0 >= -kHalf && iy0 >= -kHalf && ix0 + nx <= kHalf && iy0 + ny <= kHalf;  // no wrap
  const bool columns = e > b && in_range && nx * ny <= (int64_t{1} << 22) && nx * ny <= 4 * (e - b);
  std::vector<int32_t> head(columns ? static_cast<size_t>(nx * ny) : 0, -1);
  std::vector<int32_t> next;
  // Neighbouring pixels mostly share a voxel: a run of points in one voxel is summed in registers and added to
  // the voxel's sums once (a read-modify-write of memory per point would chain store-to-load latencies).
  // run_attr: float attribute sums; run_n: their counts, or the sums of integer attributes.
  int64_t run_key = -1, run_slot = -1, run_count = 0;
  double run_xyz[3] = {0.0, 0.0, 0.0};
  constexpr size_t kFixed = KF > 0 ? KF : 1;
  std::array<double, kFixed> run_attr_fixed{};
  std::array<int64_t, kFixed> run_n_fixed{};
  std::vector<double> run_attr_any(KF > 0 ? 0 : static_cast<size_t>(k), 0.0);
  std::vector<int64_t> run_n_any(KF > 0 ? 0 : static_cast<size_t>(k), 0);
  double* run_attr = KF > 0 ? run_attr_fixed.data() : run_attr_any.data();
  int64_t* run_n = KF > 0 ? run_n_fixed.data() : run_n_any.data();
  auto start_run = [&](int64_t key, int64_t slot) {  // a new run of points in one voxel
    run_key = key;
    run_slot = slot;
    run_count = 0;
    run_xyz[0] = run_xyz[1] = run_xyz[2] = 0.0;
    std::fill(run_attr, run_attr + k, 0.0);
    std::fill(run_n, run_n + k, 0);
  };
  auto flush = [&]() {
    if (run_slot < 0) return;
    double* r = s.rec(static_cast<size_t>(run_slot));
    r[1] += static_cast<double>(run_count);
    for (int d = 0; d < 3; ++d) r[2 + d] += run_xyz[d];
    if constexpr (kMayBeMissing<A>) {
      for (int64_t j = 0; j < k; ++j) r[5 + j] += run_attr[j];
      for (int64_t j = 0; j < k; ++j) r[5 + k + j] += static_cast<double>(run_n[j]);
    } else {
      for (int64_t j = 0; j < k; ++j) r[5 + j] += static_cast<double>(run_n[j]);
    }
  };
  src.for_each(b, e, [&](double x, double y, double z, const A* a) GM_ALWAYS_INLINE {
    const int64_t ix = floor_i64(x * inv), iy = floor_i64(y * inv);
    const int64_t key = pack(ix, iy, floor_i64(z * inv));
    if (key != run_key) {
      flush();
      int64_t slot = -1;
      // a point outside the box (a source's box may be an estimate) takes the hash: a key always takes the
      // same path, so the voxel order and sums do not depend on it
      if (columns && ix >= ix0 && ix - ix0 < nx && iy >= iy0 && iy - iy0 < ny) {
        int32_t& h = head[static_cast<size_t>((ix - ix0) * ny + (iy - iy0))];
        for (int32_t sl = h; sl >= 0; sl = next[static_cast<size_t>(sl)])
          if (s.key(static_cast<size_t>(sl)) == key) {
            slot = sl;
            break;
          }
        if (slot < 0) {
          slot = s.add(key);
          next.push_back(h);
          h = static_cast<int32_t>(slot);
        }
      } else {
        Cached& cached = cache[static_cast<size_t>((static_cast<uint64_t>(key) * 0x9E3779B97F4A7C15ull) >> 52)];
        if (cached.key == key) {
          slot = cached.slot;
        } else {
          bool inserted = false;
          slot = table.find_or_insert(key, static_cast<int64_t>(s.size()), inserted);
          cached = Cached{key, slot};
          if (inserted) s.add(key);
        }
      }
      start_run(key, slot);
    }
    run_xyz[0] += x;
    run_xyz[1] += y;
    run_xyz[2] += z;
    if constexpr (kMayBeMissing<A>) {
      for (int64_t j = 0; j < k; ++j) {
        if (std::isfinite(a[j])) {
          run_attr[j] += a[j];
          run_n[j] += 1;
        }
      }
    } else {
      // integer attributes summed as integers: the same value as summing them in double (exact below 2^53),
      // without a conversion per point
      for (int64_t j = 0; j < k; ++j) run_n[j] += a[j];
    }
    ++run_count;
  });
  flush();
}

// The chunks' sums merged in chunk order (each chunk's voxels in order of first point: the global order of first
// points), then the means.
template <class A>
VoxelGrid finish_voxels(std::vector<VoxelSums<A>>& part, int64_t k) {
  const VoxelSums<A>* total = &part[0];
  VoxelSums<A> merged(k);
  const size_t stride = part[0].stride();
  if (part.size() > 1) {
    SlotTable table(part[0].size() * part.size());
    for (const auto& p : part) {
      for (size_t v = 0; v < p.size(); ++v) {
        bool inserted = false;
        const int64_t key = p.key(v);
        const int64_t slot = table.find_or_insert(key, static_cast<int64_t>(merged.size()), inserted);
        if (inserted) merged.add(key);
        double* r = merged.rec(static_cast<size_t>(slot));
        const double* q = p.rec(v);
        for (size_t j = 1; j < stride; ++j) r[j] += q[j];
      }
    }
    total = &merged;
  }
  VoxelGrid out;
  const size_t m = total->size();
  out.xyz.resize(3 * m);
  out.attrs.resize(m * static_cast<size_t>(k));
  out.count.resize(m);
  for (size_t v = 0; v < m; ++v) {
    const double* r = total->rec(v);
    const double c = r[1];
    out.count[v] = static_cast<int64_t>(c);
    for (int d = 0; d < 3; ++d) out.xyz[3 * v + d] = r[2 + d] / c;
    for (int64_t j = 0; j < k; ++j) {
      const double na = kMayBeMissing<A> ? r[5 + k + j] : c;
      out.attrs[v * k + j] = na > 0 ? static_cast<float>(r[5 + j] / na) : std::numeric_limits<float>::quiet_NaN();
    }
  }
  return out;
}

}  // namespace detail
}  // namespace groundmap
