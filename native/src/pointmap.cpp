#include "pointmap.hpp"

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <limits>
#include <numeric>
#include <stdexcept>
#if defined(__GLIBC__)
#include <malloc.h>  // malloc_trim
#endif


namespace groundmap {

namespace {
// cell keys of mapping/pointmap.py: floor(x / cell) + 2^20 per axis, 21 bits apart (no masking, as numpy)
constexpr int64_t kKeyBits = 21;
constexpr int64_t kKeyHalf = int64_t{1} << (kKeyBits - 1);

// exact floor of a finite double in int64 range without the libm call (no SSE4.1 rounding at baseline x86-64)
inline int64_t floor_i64(double x) {
  const int64_t t = static_cast<int64_t>(x);
  return t - (x < static_cast<double>(t) ? 1 : 0);
}

inline bool inside(const double* p, const double* lo, const double* hi) {
  return p[0] >= lo[0] && p[0] <= hi[0] && p[1] >= lo[1] && p[1] <= hi[1] && p[2] >= lo[2] && p[2] <= hi[2];
}

// A spill file's I/O error, in a form mapping/pointmap.py turns into OSError(errno, strerror, path): the run's
// transaction then names the output and the system's reason in one line (a full disk is the user's to fix).
[[noreturn]] void spill_error(int err, const std::string& path) {
  throw std::runtime_error("groundmap.spill errno=" + std::to_string(err) + " " + path);
}

// freed tiles sit in the heap's free lists (glibc keeps small and medium chunks): they return to the system only
// when trimmed, and a trim walks the free lists, so trim once every kTrimBytes of freed tiles, not per tile
constexpr size_t kTrimBytes = size_t{32} << 20;

inline void trim_heap() {
#if defined(__GLIBC__)
  malloc_trim(0);
#endif
}

template <class T>
size_t bytes_of(const std::vector<T>& v) {
  return v.capacity() * sizeof(T);
}
}  // namespace

PointMapCore::PointMapCore(double cell_m, double tile_m, double z_tolerance_m)
    : cell_m_(cell_m), tile_m_(tile_m), inv_tile_m_(1.0 / tile_m), z_tolerance_m_(z_tolerance_m) {}

PointMapCore::~PointMapCore() {
  for (const auto& kv : tiles_)
    if (kv.second.spilled && kv.second.n_file > 0) std::remove(tile_path(kv.first).c_str());
}

void PointMapCore::set_spill(const std::string& dir, int64_t after_adds) {
  if (after_adds < 0) throw std::invalid_argument("set_spill: after_adds must be >= 0");
  if (after_adds > 0 && dir.empty()) throw std::invalid_argument("set_spill: a folder is needed to spill tiles");
  bool any_spilled = false;
  for (const auto& kv : tiles_) any_spilled = any_spilled || kv.second.spilled;
  if (any_spilled && dir != spill_dir_) throw std::invalid_argument("set_spill: tiles are spilled in " + spill_dir_);
  spill_dir_ = dir;
  spill_after_ = after_adds;
}

PointMapCore::SpillStats PointMapCore::spill_stats() const {
  SpillStats s = stats_;
  s.tiles = static_cast<int64_t>(tiles_.size());
  s.tiles_spilled = 0;
  s.points_spilled = 0;
  for (const auto& kv : tiles_)
    if (kv.second.spilled) {
      ++s.tiles_spilled;
      s.points_spilled += kv.second.n_file;
    }
  return s;
}

std::string PointMapCore::tile_path(const Key& key) const {
  return spill_dir_ + "/tile_" + std::to_string(key.first) + "_" + std::to_string(key.second) + ".bin";
}

void PointMapCore::read_file(const Key& key, const Tile& t, double* xyz, std::vector<double>& w,
                             std::vector<float>& A_file) const {
  const size_t m = static_cast<size_t>(t.n_file), kf = static_cast<size_t>(t.n_file_cols);
  w.resize(m);
  A_file.resize(m * kf);
  if (m == 0) return;
  const std::string path = tile_path(key);
  std::FILE* f = std::fopen(path.c_str(), "rb");
  if (f == nullptr) spill_error(errno, path);
  const bool ok = std::fread(xyz, sizeof(double), 3 * m, f) == 3 * m &&
                  std::fread(w.data(), sizeof(double), m, f) == m &&
                  (kf == 0 || std::fread(A_file.data(), sizeof(float), m * kf, f) == m * kf);
  const int err = ok ? 0 : (std::ferror(f) ? errno : EIO);  // a short read of our own file: EIO
  std::fclose(f);
  if (!ok) spill_error(err, path);
  stats_.bytes_read += static_cast<int64_t>(m * (4 * sizeof(double) + kf * sizeof(float)));
}

void PointMapCore::read_tile(const Key& key, const Tile& t, std::vector<double>& xyz, std::vector<double>& w,
                             std::vector<float>& A) const {
  const size_t m = static_cast<size_t>(t.n_file), kf = static_cast<size_t>(t.n_file_cols);
  const size_t k = static_cast<size_t>(n_cols_);
  xyz.resize(3 * m);
  if (kf == k) {
    read_file(key, t, xyz.data(), w, A);
    return;
  }
  std::vector<float> file_A;
  read_file(key, t, xyz.data(), w, file_A);
  // columns added while it was on disk (add_columns): NaN, as add_columns gives the tiles in RAM
  A.assign(m * k, std::numeric_limits<float>::quiet_NaN());
  for (size_t i = 0; i < m; ++i) std::copy_n(&file_A[i * kf], kf, &A[i * k]);
}

void PointMapCore::load(const Key& key, Tile& t) {
  read_tile(key, t, t.xyz, t.w, t.A);
  if (t.n_file > 0) std::remove(tile_path(key).c_str());  // rewritten whole when it is spilled again
  t.spilled = false;
  t.n_file = t.n_file_cols = 0;
  t.last_used = adds_;
  ++stats_.reloads;
}

void PointMapCore::spill(const Key& key, Tile& t) {
  const size_t m = t.w.size(), k = static_cast<size_t>(n_cols_);
  if (m > 0) {
    const std::string path = tile_path(key);
    std::FILE* f = std::fopen(path.c_str(), "wb");
    if (f == nullptr) spill_error(errno, path);
    bool ok = std::fwrite(t.xyz.data(), sizeof(double), 3 * m, f) == 3 * m &&
              std::fwrite(t.w.data(), sizeof(double), m, f) == m &&
              (k == 0 || std::fwrite(t.A.data(), sizeof(float), m * k, f) == m * k);
    int err = ok ? 0 : errno;
    if (std::fclose(f) != 0 && ok) {  // the buffered tail is written at the close: a full disk shows here
      ok = false;
      err = errno;
    }
    if (!ok) {
      std::remove(path.c_str());
      spill_error(err, path);
    }
    for (int d = 0; d < 3; ++d) {
      t.lo[d] = std::numeric_limits<double>::infinity();
      t.hi[d] = -std::numeric_limits<double>::infinity();
    }
    for (size_t i = 0; i < m; ++i)
      for (int d = 0; d < 3; ++d) {
        t.lo[d] = std::min(t.lo[d], t.xyz[3 * i + d]);
        t.hi[d] = std::max(t.hi[d], t.xyz[3 * i + d]);
      }
    stats_.bytes_written += static_cast<int64_t>(m * (4 * sizeof(double) + k * sizeof(float)));
  }
  freed_since_trim_ += bytes_of(t.xyz) + bytes_of(t.w) + bytes_of(t.A);
  std::vector<double>().swap(t.xyz);
  std::vector<double>().swap(t.w);
  std::vector<float>().swap(t.A);
  t.spilled = true;
  t.n_file = static_cast<int64_t>(m);
  t.n_file_cols = static_cast<int64_t>(k);
  ++stats_.spills;
}

void PointMapCore::spill_idle() {
  if (spill_after_ <= 0) return;
  for (auto& kv : tiles_) {
    Tile& t = kv.second;
    if (!t.spilled && adds_ - t.last_used >= spill_after_) spill(kv.first, t);
  }
  last_tile_ = nullptr;  // it may be on disk now
  if (freed_since_trim_ >= kTrimBytes) {
    trim_heap();
    freed_since_trim_ = 0;
  }
}

void PointMapCore::join_columns(const std::vector<double>& g_xyz, std::vector<int64_t>& cell, size_t n_map) const {
  // PointMap._cells: the map's points sorted by (column, z); each new point whose own cube (same column, same
  // cell z) holds none of them takes the cell z of the nearest one in its column within the tolerance (ties: the
  // lower one). The cube of a new point's height, when it holds map points, is next to the lower_bound.
  const size_t g = g_xyz.size() / 3;
  auto col = [&](size_t i) { return cell[3 * i] | (cell[3 * i + 1] << kKeyBits); };
  std::vector<uint32_t> idx(n_map);
  std::iota(idx.begin(), idx.end(), 0u);
  std::vector<int64_t> m_col(n_map);
  for (size_t i = 0; i < n_map; ++i) m_col[i] = col(i);
  std::sort(idx.begin(), idx.end(), [&](uint32_t a, uint32_t b) {
    return m_col[a] != m_col[b] ? m_col[a] < m_col[b] : (g_xyz[3 * a + 2] != g_xyz[3 * b + 2] ? g_xyz[3 * a + 2] < g_xyz[3 * b + 2] : a < b);
  });
  std::vector<int64_t> s_col(n_map), s_iz(n_map);
  std::vector<double> s_z(n_map);
  for (size_t r = 0; r < n_map; ++r) {
    s_col[r] = m_col[idx[r]];
    s_z[r] = g_xyz[3 * idx[r] + 2];
    s_iz[r] = cell[3 * idx[r] + 2];
  }
  for (size_t i = n_map; i < g; ++i) {
    const int64_t c = col(i);
    const auto run = std::equal_range(s_col.begin(), s_col.end(), c);
    if (run.first == run.second) continue;
    const size_t start = static_cast<size_t>(run.first - s_col.begin()), end = static_cast<size_t>(run.second - s_col.begin());
    const double z = g_xyz[3 * i + 2];
    const size_t at = static_cast<size_t>(std::lower_bound(s_z.begin() + start, s_z.begin() + end, z) - s_z.begin());
    const int64_t iz = cell[3 * i + 2];
    const bool below = at > start, above = at < end;
    if ((below && s_iz[at - 1] == iz) || (above && s_iz[at] == iz)) continue;  // its own cube is in the map
    const double d_below = below ? z - s_z[at - 1] : std::numeric_limits<double>::infinity();
    const double d_above = above ? s_z[at] - z : std::numeric_limits<double>::infinity();
    const bool take_below = d_below <= d_above;
    if ((take_below ? d_below : d_above) <= z_tolerance_m_) cell[3 * i + 2] = take_below ? s_iz[at - 1] : s_iz[at];
  }
}

void PointMapCore::add_columns(int64_t width) {
  const int64_t old = n_cols_, now = n_cols_ + width;
  for (auto& kv : tiles_) {
    Tile& t = kv.second;
    if (t.spilled) continue;  // widened when read back (read_tile)
    const size_t n = t.w.size();
    std::vector<float> grown(n * static_cast<size_t>(now), std::numeric_limits<float>::quiet_NaN());
    for (size_t i = 0; i < n; ++i) std::copy_n(&t.A[i * old], old, &grown[i * now]);
    t.A.swap(grown);
  }
  n_cols_ = now;
}

void PointMapCore::append(const double* p, double w, const float* a) {
  // the tile of a point as _distribute computes it: floor(x * (1 / tile_m))
  const std::pair<int64_t, int64_t> key{floor_i64(p[0] * inv_tile_m_), floor_i64(p[1] * inv_tile_m_)};
  if (last_tile_ == nullptr || key != last_key_) {  // runs of points share a tile: one map lookup per run
    last_tile_ = &tiles_[key];
    last_key_ = key;
    if (last_tile_->spilled) load(key, *last_tile_);  // appended after its points, as in RAM
    last_tile_->last_used = adds_;
  }
  Tile& t = *last_tile_;
  t.xyz.insert(t.xyz.end(), p, p + 3);
  t.w.push_back(w);
  t.A.insert(t.A.end(), a, a + n_cols_);
  ++n_;
}

MergeCounts PointMapCore::add(const double* p, const double* w, const float* A, int64_t n, const double* lo,
                              const double* hi, bool merge) {
  MergeCounts out;
  const int64_t k = n_cols_;
  ++adds_;
  last_tile_ = nullptr;  // a new add: the cached tile is looked up (and stamped) again
  if (!merge) {
    for (int64_t i = 0; i < n; ++i) append(p + 3 * i, w[i], A + i * k);
    spill_idle();
    return out;
  }
  // 1. the map's points inside the box leave their tiles (the rest keep their order)
  const int64_t tx0 = static_cast<int64_t>(std::floor(lo[0] / tile_m_)), tx1 = static_cast<int64_t>(std::floor(hi[0] / tile_m_));
  const int64_t ty0 = static_cast<int64_t>(std::floor(lo[1] / tile_m_)), ty1 = static_cast<int64_t>(std::floor(hi[1] / tile_m_));
  std::vector<Tile*> touched;  // the tiles the box covers that exist: a few lookups per column of tiles
  size_t room = static_cast<size_t>(n);
  for (int64_t tx = tx0; tx <= tx1; ++tx)
    for (auto it = tiles_.lower_bound({tx, ty0}); it != tiles_.end() && it->first.first == tx && it->first.second <= ty1;
         ++it) {
      Tile& t = it->second;
      if (t.spilled) {
        // a spilled tile none of whose points is inside the box gives the merge nothing: it stays on disk
        if (t.n_file == 0 || t.hi[0] < lo[0] || t.lo[0] > hi[0] || t.hi[1] < lo[1] || t.lo[1] > hi[1] ||
            t.hi[2] < lo[2] || t.lo[2] > hi[2])
          continue;
        load(it->first, t);
      }
      touched.push_back(&t);
      room += t.w.size();
    }
  std::vector<double> g_xyz, g_w;
  std::vector<float> g_A;
  g_xyz.reserve(3 * room);
  g_w.reserve(room);
  g_A.reserve(room * static_cast<size_t>(k));
  for (Tile* tile : touched) {
    Tile& t = *tile;
    const size_t m = t.w.size();
    size_t keep = 0;
    for (size_t i = 0; i < m; ++i) {
      const double* q = &t.xyz[3 * i];
      if (inside(q, lo, hi)) {
        g_xyz.insert(g_xyz.end(), q, q + 3);
        g_w.push_back(t.w[i]);
        g_A.insert(g_A.end(), &t.A[i * k], &t.A[i * k] + k);
        continue;
      }
      if (keep != i) {
        std::copy_n(q, 3, &t.xyz[3 * keep]);
        t.w[keep] = t.w[i];
        std::copy_n(&t.A[i * k], k, &t.A[keep * k]);
      }
      ++keep;
    }
    if (keep != m) t.last_used = adds_;  // points left it: it is where the vehicle maps
    t.xyz.resize(3 * keep);
    t.w.resize(keep);
    t.A.resize(keep * static_cast<size_t>(k));
  }
  out.n_overlap_map = static_cast<int64_t>(g_w.size());
  n_ -= out.n_overlap_map;
  // 2. with the cloud's points inside the box
  std::vector<uint8_t> in_new(static_cast<size_t>(n), 0);
  for (int64_t i = 0; i < n; ++i) {
    if (!inside(p + 3 * i, lo, hi)) continue;
    in_new[i] = 1;
    g_xyz.insert(g_xyz.end(), p + 3 * i, p + 3 * i + 3);
    g_w.push_back(w[i]);
    g_A.insert(g_A.end(), A + i * k, A + i * k + k);
    ++out.n_overlap_new;
  }
  // 3. one weighted mean per cell, NaN attributes left out of their mean, cells in key order (np.unique's) and
  // each cell summed in the order of its points (bincount's): a stable radix sort of the cell keys, then one
  // sweep. The keys are (iz, iy, ix) offsets from their minimum, which sort as the packed 21-bit keys do.
  const size_t g = g_w.size();
  std::vector<int64_t> cell(3 * g);
  int64_t cmin[3] = {std::numeric_limits<int64_t>::max(), std::numeric_limits<int64_t>::max(),
                     std::numeric_limits<int64_t>::max()};
  int64_t cmax[3] = {std::numeric_limits<int64_t>::min(), std::numeric_limits<int64_t>::min(),
                     std::numeric_limits<int64_t>::min()};
  for (size_t i = 0; i < g; ++i)
    for (int d = 0; d < 3; ++d) cell[3 * i + d] = floor_i64(g_xyz[3 * i + d] / cell_m_) + kKeyHalf;
  const size_t n_map = static_cast<size_t>(out.n_overlap_map);
  if (z_tolerance_m_ > 0.0 && n_map > 0 && n_map < g) join_columns(g_xyz, cell, n_map);
  for (size_t i = 0; i < g; ++i)
    for (int d = 0; d < 3; ++d) {
      const int64_t c = cell[3 * i + d];
      cmin[d] = std::min(cmin[d], c);
      cmax[d] = std::max(cmax[d], c);
    }
  std::vector<uint64_t> key(g);
  int bits = 0;
  {
    uint64_t span[3];
    for (int d = 0; d < 3; ++d) span[d] = g ? static_cast<uint64_t>(cmax[d] - cmin[d]) + 1 : 1;
    const double cells = static_cast<double>(span[0]) * static_cast<double>(span[1]) * static_cast<double>(span[2]);
    if (cells < 9.0e18) {
      for (size_t i = 0; i < g; ++i)
        key[i] = (static_cast<uint64_t>(cell[3 * i + 2] - cmin[2]) * span[1] +
                  static_cast<uint64_t>(cell[3 * i + 1] - cmin[1])) * span[0] +
                 static_cast<uint64_t>(cell[3 * i] - cmin[0]);
      while (bits < 64 && (cells > std::ldexp(1.0, bits))) ++bits;
    } else {  // beyond the key range: the packed keys as numpy forms them (no masking)
      for (size_t i = 0; i < g; ++i)
        key[i] = static_cast<uint64_t>(cell[3 * i] | (cell[3 * i + 1] << kKeyBits) | (cell[3 * i + 2] << (2 * kKeyBits))) ^
                 (uint64_t{1} << 63);  // signed order as unsigned
      bits = 64;
    }
  }
  std::vector<uint32_t> order(g), tmp(g);
  std::iota(order.begin(), order.end(), 0u);
  constexpr int kDigit = 11;
  std::vector<size_t> hist(size_t{1} << kDigit);
  for (int shift = 0; shift < bits; shift += kDigit) {  // LSD radix sort: stable
    std::fill(hist.begin(), hist.end(), 0);
    for (size_t i = 0; i < g; ++i) ++hist[(key[order[i]] >> shift) & ((1u << kDigit) - 1)];
    size_t sum = 0;
    for (auto& h : hist) {
      const size_t c = h;
      h = sum;
      sum += c;
    }
    for (size_t i = 0; i < g; ++i) tmp[hist[(key[order[i]] >> shift) & ((1u << kDigit) - 1)]++] = order[i];
    order.swap(tmp);
  }
  // 4. back into the tiles: the cell means in key order, then the cloud's points outside the box in input order
  std::vector<double> num(static_cast<size_t>(k)), den(static_cast<size_t>(k));
  std::vector<float> a(static_cast<size_t>(k));
  for (size_t r = 0; r < g;) {
    const uint64_t kr = key[order[r]];
    double W = 0.0, S[3] = {0.0, 0.0, 0.0};
    std::fill(num.begin(), num.end(), 0.0);
    std::fill(den.begin(), den.end(), 0.0);
    size_t e = r;
    for (; e < g && key[order[e]] == kr; ++e) {
      const size_t i = order[e];
      const double wi = g_w[i];
      W += wi;
      for (int d = 0; d < 3; ++d) S[d] += wi * g_xyz[3 * i + d];
      for (int64_t j = 0; j < k; ++j) {
        const double v = static_cast<double>(g_A[i * k + j]);
        if (std::isfinite(v)) {
          num[j] += wi * v;
          den[j] += wi;
        }
      }
    }
    const double q[3] = {S[0] / W, S[1] / W, S[2] / W};
    for (int64_t j = 0; j < k; ++j)
      a[j] = den[j] > 0 ? static_cast<float>(num[j] / den[j]) : std::numeric_limits<float>::quiet_NaN();
    append(q, W, a.data());
    ++out.n_cells_merged;
    r = e;
  }
  for (int64_t i = 0; i < n; ++i)
    if (!in_new[i]) append(p + 3 * i, w[i], A + i * k);
  spill_idle();
  return out;
}

void PointMapCore::result(std::vector<double>& xyz, std::vector<double>& w, std::vector<float>& A) const {
  xyz.clear();
  w.clear();
  A.clear();
  xyz.reserve(3 * static_cast<size_t>(n_));
  w.reserve(static_cast<size_t>(n_));
  A.reserve(static_cast<size_t>(n_ * n_cols_));
  std::vector<double> f_xyz, f_w;
  std::vector<float> f_A;
  for (const auto& kv : tiles_) {
    const Tile* t = &kv.second;
    Tile from_file;
    if (t->spilled) {  // read from its file, left there
      read_tile(kv.first, *t, from_file.xyz, from_file.w, from_file.A);
      t = &from_file;
    }
    xyz.insert(xyz.end(), t->xyz.begin(), t->xyz.end());
    w.insert(w.end(), t->w.begin(), t->w.end());
    A.insert(A.end(), t->A.begin(), t->A.end());
  }
}

void PointMapCore::take(double* xyz, float* count, const int64_t* c0, const int64_t* width, float* const* attrs,
                        int64_t n_groups) {
  const int64_t k = n_cols_;
  // freed tiles sit in the heap's free lists inside the heap (the output arrays are new mappings): they return to
  // the system only when trimmed (kTrimBytes); a spilled tile is read from its file, one tile at a time
  size_t freed = freed_since_trim_;
  int64_t at = 0;
  std::vector<double> file_w;  // a spilled tile's weights and attributes, read straight from its file: buffers
  std::vector<float> file_A;   // reused from tile to tile, no tile allocated and freed again in the heap
  for (auto it = tiles_.begin(); it != tiles_.end();) {
    Tile& t = it->second;
    if (t.spilled) {
      const int64_t m = t.n_file, kf = t.n_file_cols;
      read_file(it->first, t, xyz + 3 * at, file_w, file_A);
      for (int64_t i = 0; i < m; ++i) count[at + i] = static_cast<float>(file_w[i]);
      for (int64_t g = 0; g < n_groups; ++g) {  // columns added since it was written (>= kf): NaN
        float* dst = attrs[g] + at * width[g];
        for (int64_t i = 0; i < m; ++i)
          for (int64_t j = 0; j < width[g]; ++j) {
            const int64_t c = c0[g] + j;
            dst[i * width[g] + j] = c < kf ? file_A[i * kf + c] : std::numeric_limits<float>::quiet_NaN();
          }
      }
      if (m > 0) std::remove(tile_path(it->first).c_str());
      ++stats_.reloads;
      at += m;
      it = tiles_.erase(it);
      continue;
    }
    const int64_t m = static_cast<int64_t>(t.w.size());
    std::copy(t.xyz.begin(), t.xyz.end(), xyz + 3 * at);
    for (int64_t i = 0; i < m; ++i) count[at + i] = static_cast<float>(t.w[i]);  // numpy's astype(float32)
    for (int64_t g = 0; g < n_groups; ++g) {
      float* dst = attrs[g] + at * width[g];
      for (int64_t i = 0; i < m; ++i) std::copy_n(&t.A[i * k + c0[g]], width[g], dst + i * width[g]);
    }
    at += m;
    freed += bytes_of(t.xyz) + bytes_of(t.w) + bytes_of(t.A);
    it = tiles_.erase(it);
    if (freed >= kTrimBytes) {
      trim_heap();
      freed = 0;
    }
  }
  if (freed > 0) trim_heap();
  freed_since_trim_ = 0;
  n_ = 0;
  last_tile_ = nullptr;
}

}  // namespace groundmap
