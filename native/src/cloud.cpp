#include "cloud.hpp"

#include "slot_table.hpp"

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <new>
#include <limits>
#include <thread>

namespace groundmap {

namespace {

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

inline bool pixel_ok(float d, const PixelRule& r) {
  if (r.compare_f32) {
    const float t = static_cast<float>(r.d_min);
    return r.has_max_depth ? (d >= t) : (d > t);  // NaN compares false
  }
  const double dd = static_cast<double>(d);
  return r.has_max_depth ? (dd >= r.d_min) : (dd > r.d_min);
}

// floor of a finite double within int64 range, exact, without the libm call std::floor is at baseline x86-64
// (no SSE4.1 round instruction): truncate, then step down for negative non-integers.
inline int64_t floor_i64(double x) {
  const int64_t t = static_cast<int64_t>(x);
  return t - (x < static_cast<double>(t) ? 1 : 0);
}

inline double pixel_depth(float d, const PixelRule& r) { return r.fb / (static_cast<double>(d) + r.doffs_px); }

}  // namespace

// ----------------------------------------------------------------------------------------------------------
void count_valid_pixels(const float* disparity, int64_t h, int64_t w, const PixelRule& rule, uint8_t* keep,
                        int64_t* row_count, int n_threads) {
  parallel_chunks(h, 16, n_threads, [&](int64_t, int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const float* d = disparity + r * w;
      uint8_t* k = keep + r * w;
      int64_t c = 0;
      for (int64_t u = 0; u < w; ++u) {
        bool ok = pixel_ok(d[u], rule);
        if (ok && rule.has_max_depth) ok = pixel_depth(d[u], rule) <= rule.max_depth_m;
        k[u] = ok ? 1 : 0;
        c += ok ? 1 : 0;
      }
      row_count[r] = c;
    }
  });
}

void fill_pixel_points(const float* disparity, int64_t h, int64_t w, const PixelRule& rule, const uint8_t* keep,
                       const int64_t* row_start, const double* L, const double* V, const uint8_t* image, int channels,
                       const float* map_x, const float* map_y, const PixelOutputs& out, int n_threads) {
  parallel_chunks(h, 16, n_threads, [&](int64_t, int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      int64_t j = row_start[r];
      const double v = static_cast<double>(r);
      for (int64_t u = 0; u < w; ++u) {
        const int64_t i = r * w + u;
        if (!keep[i]) continue;
        const double z = pixel_depth(disparity[i], rule);
        // (u z, v z, z) through the 3x3 / 3x4 maps, in cv2.transform's order of operations
        const double x = static_cast<double>(u) * z, y = v * z;
        double* pl = out.points_left + 3 * j;
        double* pv = out.points_vehicle + 3 * j;
        for (int a = 0; a < 3; ++a) {
          pl[a] = L[3 * a] * x + L[3 * a + 1] * y + L[3 * a + 2] * z + 0.0;
          pv[a] = V[4 * a] * x + V[4 * a + 1] * y + V[4 * a + 2] * z + V[4 * a + 3];
        }
        uint8_t* c = out.rgb + 3 * j;
        if (channels == 3) {
          const uint8_t* px = image + 3 * i;
          c[0] = px[0];
          c[1] = px[1];
          c[2] = px[2];
        } else {
          c[0] = c[1] = c[2] = image[i];
        }
        out.pixel_raw[2 * j] = static_cast<double>(map_x[i]);
        out.pixel_raw[2 * j + 1] = static_cast<double>(map_y[i]);
        out.pixel_index[j] = i;
        ++j;
      }
    }
  });
}

// ----------------------------------------------------------------------------------------------------------
namespace {

// 21 bits per axis, as voxel.cpp: +-1M voxels per axis (+-10 km at 1 cm).
constexpr int64_t kBits = 21;
constexpr int64_t kHalf = int64_t{1} << (kBits - 1);
constexpr int64_t kMask = (int64_t{1} << kBits) - 1;

inline int64_t pack(int64_t ix, int64_t iy, int64_t iz) {
  return ((ix + kHalf) & kMask) | (((iy + kHalf) & kMask) << kBits) | (((iz + kHalf) & kMask) << (2 * kBits));
}

template <class A>
constexpr bool kMayBeMissing = std::is_floating_point<A>::value;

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


// KF > 0: the attribute count known at compile time (3 for RGB), so a run's sums can live in registers.
template <class A, int KF>
void accumulate(const double* xyz, const A* attrs, int64_t b, int64_t e, int64_t k_runtime, double inv,
                VoxelSums<A>& s) {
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
  for (int64_t i = b; i < e; ++i) {
    lo_x = std::min(lo_x, xyz[3 * i]);
    hi_x = std::max(hi_x, xyz[3 * i]);
    lo_y = std::min(lo_y, xyz[3 * i + 1]);
    hi_y = std::max(hi_y, xyz[3 * i + 1]);
  }
  const int64_t ix0 = floor_i64(lo_x * inv), iy0 = floor_i64(lo_y * inv);  // floor(x * inv) is monotone in x
  const int64_t nx = floor_i64(hi_x * inv) - ix0 + 1, ny = floor_i64(hi_y * inv) - iy0 + 1;
  const bool in_range = ix0 >= -kHalf && iy0 >= -kHalf && ix0 + nx <= kHalf && iy0 + ny <= kHalf;  // no wrap
  const bool columns = e > b && in_range && nx * ny <= (int64_t{1} << 22) && nx * ny <= 4 * (e - b);
  std::vector<int32_t> head(columns ? static_cast<size_t>(nx * ny) : 0, -1);
  std::vector<int32_t> next;
  // Neighbouring pixels mostly share a voxel: a run of points in one voxel is summed in registers and added to
  // the voxel's sums once (a read-modify-write of memory per point would chain store-to-load latencies).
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
    for (int64_t j = 0; j < k; ++j) r[5 + j] += run_attr[j];
    if constexpr (kMayBeMissing<A>) {
      for (int64_t j = 0; j < k; ++j) r[5 + k + j] += static_cast<double>(run_n[j]);
    }
  };
  for (int64_t i = b; i < e; ++i) {
    const double x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2];
    const int64_t ix = floor_i64(x * inv), iy = floor_i64(y * inv);
    const int64_t key = pack(ix, iy, floor_i64(z * inv));
    if (key != run_key) {
      flush();
      if (columns) {
        int32_t& h = head[static_cast<size_t>((ix - ix0) * ny + (iy - iy0))];
        int64_t slot = -1;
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
        start_run(key, slot);
        goto add_point;
      }
      Cached& cached = cache[static_cast<size_t>((static_cast<uint64_t>(key) * 0x9E3779B97F4A7C15ull) >> 52)];
      int64_t slot;
      if (cached.key == key) {
        slot = cached.slot;
      } else {
        bool inserted = false;
        slot = table.find_or_insert(key, static_cast<int64_t>(s.size()), inserted);
        cached = Cached{key, slot};
        if (inserted) s.add(key);
      }
      start_run(key, slot);
    }
  add_point:
    run_xyz[0] += x;
    run_xyz[1] += y;
    run_xyz[2] += z;
    const A* a = attrs + i * k;
    if constexpr (kMayBeMissing<A>) {
      for (int64_t j = 0; j < k; ++j) {
        if (std::isfinite(a[j])) {
          run_attr[j] += a[j];
          run_n[j] += 1;
        }
      }
    } else {
      for (int64_t j = 0; j < k; ++j) run_attr[j] += a[j];
    }
    ++run_count;
  }
  flush();
}

// Points per chunk of the voxel grid. Fixed (not a function of the thread count), so the summation order and
// hence every bit of the result is the same for any number of threads.
constexpr int64_t kVoxelChunk = int64_t{1} << 19;

template <class A>
VoxelGrid voxel_grid_impl(const double* xyz, const A* attrs, int64_t n, int64_t k, double voxel_m, int n_threads) {
  const double inv = 1.0 / voxel_m;
  const int64_t n_chunks = std::max<int64_t>(1, (n + kVoxelChunk - 1) / kVoxelChunk);
  std::vector<VoxelSums<A>> part;
  part.reserve(static_cast<size_t>(n_chunks));
  for (int64_t c = 0; c < n_chunks; ++c) part.emplace_back(k);
  parallel_chunks(n, kVoxelChunk, n_threads, [&](int64_t c, int64_t b, int64_t e) {
    if (k == 3)
      accumulate<A, 3>(xyz, attrs, b, e, k, inv, part[static_cast<size_t>(c)]);
    else
      accumulate<A, 0>(xyz, attrs, b, e, k, inv, part[static_cast<size_t>(c)]);
  });
  const VoxelSums<A>* total = &part[0];
  VoxelSums<A> merged(k);
  const size_t stride = static_cast<size_t>(5 + k + (kMayBeMissing<A> ? k : 0));
  if (n_chunks > 1) {
    // chunks in order, each chunk's voxels in order of first point: the global order of first points
    SlotTable table(part[0].size() * static_cast<size_t>(n_chunks));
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

}  // namespace

VoxelGrid voxel_grid_f32(const double* xyz, const float* attrs, int64_t n, int64_t k, double voxel_m, int n_threads) {
  return voxel_grid_impl(xyz, attrs, n, k, voxel_m, n_threads);
}

VoxelGrid voxel_grid_u8(const double* xyz, const uint8_t* attrs, int64_t n, int64_t k, double voxel_m, int n_threads) {
  return voxel_grid_impl(xyz, attrs, n, k, voxel_m, n_threads);
}

// ----------------------------------------------------------------------------------------------------------
namespace {

// Points bucketed into the cells of a dense uniform grid over their bounding box (counting sort), coordinates
// copied in cell order so a neighbourhood search reads contiguous memory.
struct Grid {
  double lo[3] = {0, 0, 0};
  double h = 1.0, inv_h = 1.0;
  int64_t dim[3] = {1, 1, 1};
  std::vector<int64_t> start;  // (cells + 1,) first point of each cell in `sorted`
  std::vector<double> sorted;  // (n, 3) points in cell order
  std::vector<int64_t> order;  // (n,) original index of each sorted point
  std::vector<int64_t> cell_of;  // (n,) cell of each original point
  std::vector<int64_t> occupied; // cells holding points, ascending
  // A coarse level (kCoarse^3 cells each) for far, isolated points: its occupied cells, each with its occupied
  // fine cells (CSR), so such a point looks at the few hundred coarse cells instead of a huge block of mostly
  // empty fine ones.
  static constexpr int64_t kCoarse = 8;
  int64_t cdim[3] = {1, 1, 1};
  std::vector<int64_t> coarse;         // occupied coarse cells (coarse coordinates packed like fine ones)
  std::vector<int64_t> coarse_start;   // (coarse.size() + 1,) into coarse_fine
  std::vector<int64_t> coarse_fine;    // fine occupied cells, grouped by coarse cell

  int64_t cell_index(const double* p, int64_t* c) const {
    for (int a = 0; a < 3; ++a) {
      int64_t v = floor_i64((p[a] - lo[a]) * inv_h);
      c[a] = std::min(std::max<int64_t>(v, 0), dim[a] - 1);
    }
    return (c[2] * dim[1] + c[1]) * dim[0] + c[0];
  }
};

int64_t occupied_cells(const double* xyz, int64_t n, const double* lo, double h, std::vector<uint8_t>& seen,
                       const int64_t* dim) {
  const int64_t cells = dim[0] * dim[1] * dim[2];
  seen.assign(static_cast<size_t>(cells), 0);
  int64_t c = 0;
  for (int64_t i = 0; i < n; ++i) {
    int64_t q[3];
    for (int a = 0; a < 3; ++a)
      q[a] = std::min(std::max<int64_t>(floor_i64((xyz[3 * i + a] - lo[a]) / h), 0), dim[a] - 1);
    uint8_t& s = seen[static_cast<size_t>((q[2] * dim[1] + q[1]) * dim[0] + q[0])];
    c += s ? 0 : 1;
    s = 1;
  }
  return c;
}

// Cell edge: at most ~16 cells a point (memory), and about k/2 points per occupied cell so that the 3x3x3 block
// around a point usually holds its k nearest neighbours. Only speed depends on it, never the result.
void choose_cell(const double* xyz, int64_t n, int k, double* lo, double& h, int64_t* dim) {
  double hi[3];
  for (int a = 0; a < 3; ++a) {
    lo[a] = std::numeric_limits<double>::infinity();
    hi[a] = -lo[a];
  }
  for (int64_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min(lo[a], xyz[3 * i + a]);
      hi[a] = std::max(hi[a], xyz[3 * i + a]);
    }
  double ext[3];
  for (int a = 0; a < 3; ++a) ext[a] = hi[a] - lo[a];
  std::sort(ext, ext + 3);
  const double max_cells = std::max<double>(16.0 * static_cast<double>(n), 1 << 20);
  auto dims_for = [&](double hh, int64_t* d) {
    for (int a = 0; a < 3; ++a) d[a] = static_cast<int64_t>(std::floor((hi[a] - lo[a]) / hh)) + 1;
  };
  auto cells_for = [&](double hh) {
    double c = 1.0;
    for (int a = 0; a < 3; ++a) c *= std::floor((hi[a] - lo[a]) / hh) + 1.0;
    return c;
  };
  auto fit_memory = [&](double hh) {
    while (cells_for(hh) > max_cells) hh *= 1.25;
    return hh;
  };
  if (!(ext[2] > 0)) {  // all points at one place
    h = 1.0;
    dims_for(h, dim);
    return;
  }
  // a surface guess (the two largest extents), corrected once by the measured occupancy
  const double area = ext[1] > 0 ? ext[2] * ext[1] : ext[2] * ext[2] / static_cast<double>(n);
  const double target = std::max(1.0, 0.5 * k);
  h = fit_memory(std::sqrt(area * target / static_cast<double>(n)));
  dims_for(h, dim);
  std::vector<uint8_t> seen;
  const double q = static_cast<double>(n) / static_cast<double>(occupied_cells(xyz, n, lo, h, seen, dim));
  h = fit_memory(h * std::sqrt(target / q));
  dims_for(h, dim);
}

void build_grid(const double* xyz, int64_t n, int k, Grid& g) {
  choose_cell(xyz, n, k, g.lo, g.h, g.dim);
  g.inv_h = 1.0 / g.h;
  const int64_t cells = g.dim[0] * g.dim[1] * g.dim[2];
  g.start.assign(static_cast<size_t>(cells + 1), 0);
  g.cell_of.resize(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i) {
    int64_t c[3];
    g.cell_of[i] = g.cell_index(xyz + 3 * i, c);
    g.start[g.cell_of[i] + 1] += 1;
  }
  for (int64_t c = 0; c < cells; ++c) {
    if (g.start[c + 1] > 0) g.occupied.push_back(c);
    g.start[c + 1] += g.start[c];
  }
  for (int a = 0; a < 3; ++a) g.cdim[a] = (g.dim[a] + Grid::kCoarse - 1) / Grid::kCoarse;
  {
    std::vector<std::pair<int64_t, int64_t>> cf;  // (coarse cell, fine cell)
    cf.reserve(g.occupied.size());
    for (const int64_t cell : g.occupied) {
      const int64_t x = cell % g.dim[0], y = (cell / g.dim[0]) % g.dim[1], z = cell / (g.dim[0] * g.dim[1]);
      cf.emplace_back(((z / Grid::kCoarse) * g.cdim[1] + y / Grid::kCoarse) * g.cdim[0] + x / Grid::kCoarse, cell);
    }
    std::sort(cf.begin(), cf.end());
    for (size_t i = 0; i < cf.size(); ++i) {
      if (i == 0 || cf[i].first != cf[i - 1].first) {
        g.coarse.push_back(cf[i].first);
        g.coarse_start.push_back(static_cast<int64_t>(i));
      }
      g.coarse_fine.push_back(cf[i].second);
    }
    g.coarse_start.push_back(static_cast<int64_t>(cf.size()));
  }
  std::vector<int64_t> fill(g.start.begin(), g.start.end() - 1);
  g.sorted.resize(static_cast<size_t>(3 * n));
  g.order.resize(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i) {
    const int64_t j = fill[g.cell_of[i]]++;
    std::memcpy(&g.sorted[3 * j], xyz + 3 * i, 3 * sizeof(double));
    g.order[j] = i;
  }
}

// The m smallest squared distances seen so far, ascending (m = k + 1: the point itself is among them).
struct Best {
  explicit Best(int m) : d2(static_cast<size_t>(m), std::numeric_limits<double>::infinity()) {}
  void clear() { std::fill(d2.begin(), d2.end(), std::numeric_limits<double>::infinity()); }
  double worst() const { return d2.back(); }
  void offer(double v) {
    if (!(v < d2.back())) return;
    size_t i = d2.size() - 1;
    while (i > 0 && d2[i - 1] > v) {
      d2[i] = d2[i - 1];
      --i;
    }
    d2[i] = v;
  }
  std::vector<double> d2;
};

inline double sq_dist(const double* p, const double* q) {
  const double dx = p[0] - q[0], dy = p[1] - q[1], dz = p[2] - q[2];
  return dx * dx + dy * dy + dz * dz;  // pykdtree's order: ((dx^2 + dy^2) + dz^2)
}

// Squared distance from p to the box of cell c (0 inside).
inline double cell_lower_bound(const Grid& g, const double* p, const int64_t* c) {
  double s = 0.0;
  for (int a = 0; a < 3; ++a) {
    const double lo = g.lo[a] + static_cast<double>(c[a]) * g.h, hi = lo + g.h;
    const double d = p[a] < lo ? lo - p[a] : (p[a] > hi ? p[a] - hi : 0.0);
    s += d * d;
  }
  return s;
}

void scan_cell(const Grid& g, int64_t cell, const double* p, Best& best) {
  for (int64_t j = g.start[cell]; j < g.start[cell + 1]; ++j) best.offer(sq_dist(p, &g.sorted[3 * j]));
}

void coarse_search(const Grid& g, const double* p, const int64_t* c, int64_t r_done, Best& best) {
  std::vector<std::pair<double, size_t>> near;
  near.reserve(g.coarse.size());
  const double side = g.h * static_cast<double>(Grid::kCoarse);
  for (size_t i = 0; i < g.coarse.size(); ++i) {
    const int64_t cc = g.coarse[i];
    const int64_t q[3] = {cc % g.cdim[0], (cc / g.cdim[0]) % g.cdim[1], cc / (g.cdim[0] * g.cdim[1])};
    double lb = 0.0;
    for (int a = 0; a < 3; ++a) {
      const double lo = g.lo[a] + static_cast<double>(q[a]) * side, hi = lo + side;
      const double d = p[a] < lo ? lo - p[a] : (p[a] > hi ? p[a] - hi : 0.0);
      lb += d * d;
    }
    if (lb * (1.0 - 1e-9) <= best.worst()) near.emplace_back(lb, i);
  }
  std::sort(near.begin(), near.end());
  for (const auto& [lb, i] : near) {
    if (lb * (1.0 - 1e-9) > best.worst()) break;
    for (int64_t f = g.coarse_start[i]; f < g.coarse_start[i + 1]; ++f) {
      const int64_t cell = g.coarse_fine[static_cast<size_t>(f)];
      const int64_t q[3] = {cell % g.dim[0], (cell / g.dim[0]) % g.dim[1], cell / (g.dim[0] * g.dim[1])};
      if (std::max({std::abs(q[0] - c[0]), std::abs(q[1] - c[1]), std::abs(q[2] - c[2])}) <= r_done) continue;
      if (cell_lower_bound(g, p, q) * (1.0 - 1e-9) <= best.worst()) scan_cell(g, cell, p, best);
    }
  }
}

void query_point(const Grid& g, const double* p, Best& best) {
  best.clear();
  int64_t c[3];
  g.cell_index(p, c);
  const int64_t max_r = std::max({g.dim[0], g.dim[1], g.dim[2]});
  for (int64_t r = 0; r <= max_r; ++r) {
    // past a few shells (far, isolated points): the coarse cells nearest first, skipping what the shells saw
    if (r > 3) {
      coarse_search(g, p, c, r - 1, best);
      return;
    }
    // the shell of Chebyshev radius r around the point's cell, clipped to the grid
    const int64_t z0 = std::max<int64_t>(c[2] - r, 0), z1 = std::min(c[2] + r, g.dim[2] - 1);
    const int64_t y0 = std::max<int64_t>(c[1] - r, 0), y1 = std::min(c[1] + r, g.dim[1] - 1);
    const int64_t x0 = std::max<int64_t>(c[0] - r, 0), x1 = std::min(c[0] + r, g.dim[0] - 1);
    for (int64_t z = z0; z <= z1; ++z) {
      for (int64_t y = y0; y <= y1; ++y) {
        const bool face = std::abs(z - c[2]) == r || std::abs(y - c[1]) == r;
        const int64_t step = face ? 1 : std::max<int64_t>(1, 2 * r);
        for (int64_t x = face ? x0 : c[0] - r; x <= x1; x += step) {
          if (x < x0) continue;
          const int64_t q[3] = {x, y, z};
          if (r > 0 && cell_lower_bound(g, p, q) * (1.0 - 1e-9) > best.worst()) continue;  // margin: rounding
          scan_cell(g, (z * g.dim[1] + y) * g.dim[0] + x, p, best);
        }
      }
    }
    // every point closer than the block's nearest open face has been seen (no points lie beyond a clipped face)
    double guaranteed = std::numeric_limits<double>::infinity();
    bool whole = true;
    for (int a = 0; a < 3; ++a) {
      if (c[a] - r > 0) {
        guaranteed = std::min(guaranteed, p[a] - (g.lo[a] + static_cast<double>(c[a] - r) * g.h));
        whole = false;
      }
      if (c[a] + r < g.dim[a] - 1) {
        guaranteed = std::min(guaranteed, g.lo[a] + static_cast<double>(c[a] + r + 1) * g.h - p[a]);
        whole = false;
      }
    }
    if (whole) return;
    guaranteed = std::max(0.0, guaranteed * (1.0 - 1e-9));  // margin for the rounding of cell bounds
    if (best.worst() <= guaranteed * guaranteed) return;
  }
}

}  // namespace

void knn_distances(const double* xyz, int64_t n, int k, double* dist_out, int n_threads) {
  Grid g;
  build_grid(xyz, n, k, g);
  // Cell by cell: the points of the 3x3x3 block around a cell are copied once into contiguous x, y, z arrays and
  // every point of the cell is measured against all of them (a loop the compiler vectorises); a point whose k-th
  // distance is not inside the block (the block's nearest open face) is searched again shell by shell.
  const int64_t n_cells = static_cast<int64_t>(g.occupied.size());
  parallel_chunks(n_cells, 256, n_threads, [&](int64_t, int64_t b, int64_t e) {
    Best best(k + 1);
    std::vector<double> bx, by, bz, d2;
    for (int64_t oc = b; oc < e; ++oc) {
      const int64_t cell = g.occupied[static_cast<size_t>(oc)];
      const int64_t c[3] = {cell % g.dim[0], (cell / g.dim[0]) % g.dim[1], cell / (g.dim[0] * g.dim[1])};
      bx.clear();
      by.clear();
      bz.clear();
      for (int64_t z = std::max<int64_t>(c[2] - 1, 0); z <= std::min(c[2] + 1, g.dim[2] - 1); ++z)
        for (int64_t y = std::max<int64_t>(c[1] - 1, 0); y <= std::min(c[1] + 1, g.dim[1] - 1); ++y) {
          // the three cells of a row of the block are contiguous in the sorted points
          const int64_t row = (z * g.dim[1] + y) * g.dim[0];
          const int64_t j0 = g.start[row + std::max<int64_t>(c[0] - 1, 0)];
          const int64_t j1 = g.start[row + std::min(c[0] + 1, g.dim[0] - 1) + 1];
          for (int64_t j = j0; j < j1; ++j) {
            bx.push_back(g.sorted[3 * j]);
            by.push_back(g.sorted[3 * j + 1]);
            bz.push_back(g.sorted[3 * j + 2]);
          }
        }
      const size_t m = bx.size();
      d2.resize(m);
      // the block's faces; a face on the grid's border has nothing beyond it
      double face_lo[3], face_hi[3];
      for (int a = 0; a < 3; ++a) {
        face_lo[a] = c[a] - 1 > 0 ? g.lo[a] + static_cast<double>(c[a] - 1) * g.h : -std::numeric_limits<double>::infinity();
        face_hi[a] = c[a] + 1 < g.dim[a] - 1 ? g.lo[a] + static_cast<double>(c[a] + 2) * g.h
                                             : std::numeric_limits<double>::infinity();
      }
      for (int64_t j = g.start[cell]; j < g.start[cell + 1]; ++j) {
        const double* p = &g.sorted[3 * j];
        const double px = p[0], py = p[1], pz = p[2];
        // every point nearer than the block's nearest open face is in the block; a face on the grid's border has
        // nothing beyond it
        double guaranteed = std::numeric_limits<double>::infinity();
        for (int a = 0; a < 3; ++a) guaranteed = std::min({guaranteed, p[a] - face_lo[a], face_hi[a] - p[a]});
        guaranteed = std::max(0.0, guaranteed * (1.0 - 1e-9));  // margin for the rounding of cell bounds
        const double g2 = guaranteed * guaranteed;
        // distances, keeping (without a branch) only those inside that radius: if k + 1 of them are, the k + 1
        // nearest are among them; if not, the point is searched shell by shell
        size_t cnt = 0;
        for (size_t i = 0; i < m; ++i) {
          const double dx = px - bx[i], dy = py - by[i], dz = pz - bz[i];
          const double v = dx * dx + dy * dy + dz * dz;  // pykdtree's order: ((dx^2 + dy^2) + dz^2)
          d2[cnt] = v;
          cnt += v <= g2 ? 1 : 0;
        }
        const int k1 = k + 1;
        if (cnt < static_cast<size_t>(k1)) {
          query_point(g, p, best);
        } else {
          // the k + 1 smallest: a sorted array, each further candidate merged in without a branch
          // (new[i] = max(old[i-1], min(old[i], v)), high index first), exact since min/max pick values
          double* bd = best.d2.data();
          std::copy_n(d2.data(), k1, bd);
          std::sort(bd, bd + k1);
          for (size_t i = static_cast<size_t>(k1); i < cnt; ++i) {
            const double v = d2[i];
            if (!(v < bd[k1 - 1])) continue;
            for (int q = k1 - 1; q > 0; --q) bd[q] = std::max(bd[q - 1], std::min(bd[q], v));
            bd[0] = std::min(bd[0], v);
          }
        }
        double* out = dist_out + g.order[j] * k;
        for (int i = 0; i < k; ++i) out[i] = std::sqrt(best.d2[static_cast<size_t>(i) + 1]);
      }
    }
  });
}

}  // namespace groundmap
