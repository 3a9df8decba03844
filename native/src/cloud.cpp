#include "cloud.hpp"

#include "cloud_common.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

namespace groundmap {

using namespace detail;

// ----------------------------------------------------------------------------------------------------------
void count_valid_pixels(const float* disparity, int64_t h, int64_t w, const PixelRule& rule, uint8_t* keep,
                        int64_t* row_count, int n_threads) {
  parallel_chunks(h, 16, n_threads, [&](int64_t, int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const float* d = disparity + r * w;
      uint8_t* k = keep + r * w;
      int64_t c = 0;
      for (int64_t u = 0; u < w; ++u) {
        const bool ok = pixel_valid(d[u], rule);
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
        if (out.points_left != nullptr || out.points_vehicle != nullptr) {
          const double z = pixel_depth(disparity[i], rule);
          const double x = static_cast<double>(u) * z, y = v * z;  // (u z, v z, z) through the 3x3 / 3x4 maps
          if (out.points_left != nullptr)
            for (int a = 0; a < 3; ++a) out.points_left[3 * j + a] = map_row(L + 3 * a, x, y, z, 0.0);
          if (out.points_vehicle != nullptr)
            for (int a = 0; a < 3; ++a) out.points_vehicle[3 * j + a] = map_row(V + 4 * a, x, y, z, V[4 * a + 3]);
        }
        if (out.rgb != nullptr) {
          uint8_t* c = out.rgb + 3 * j;
          if (channels == 3) {
            const uint8_t* px = image + 3 * i;
            c[0] = px[0];
            c[1] = px[1];
            c[2] = px[2];
          } else {
            c[0] = c[1] = c[2] = image[i];
          }
        }
        if (out.pixel_raw != nullptr) {
          out.pixel_raw[2 * j] = static_cast<double>(map_x[i]);
          out.pixel_raw[2 * j + 1] = static_cast<double>(map_y[i]);
        }
        if (out.pixel_index != nullptr) out.pixel_index[j] = i;
        ++j;
      }
    }
  });
}

namespace {
// numpy's (v >= v_min) & (v <= v_max) on the float64 value of the map (NaN: outside)
inline bool in_band(float v, double v_min, double v_max) {
  const double vd = static_cast<double>(v);
  return vd >= v_min && vd <= v_max;
}
}  // namespace

void count_band_pixels(const uint8_t* keep, const float* map_y, int64_t h, int64_t w, double v_min, double v_max,
                       int64_t* row_count, int n_threads) {
  parallel_chunks(h, 16, n_threads, [&](int64_t, int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      int64_t c = 0;
      for (int64_t u = 0; u < w; ++u) c += (keep[r * w + u] && in_band(map_y[r * w + u], v_min, v_max)) ? 1 : 0;
      row_count[r] = c;
    }
  });
}

void fill_band_pixels(const float* disparity, int64_t h, int64_t w, const PixelRule& rule, const uint8_t* keep,
                      const float* map_x, const float* map_y, double v_min, double v_max, const int64_t* row_start,
                      const double* L, double* pixel_raw, double* points_left, int n_threads) {
  parallel_chunks(h, 16, n_threads, [&](int64_t, int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      int64_t j = row_start[r];
      if (row_start[r + 1] == j) continue;
      const double v = static_cast<double>(r);
      for (int64_t u = 0; u < w; ++u) {
        const int64_t i = r * w + u;
        if (!keep[i] || !in_band(map_y[i], v_min, v_max)) continue;
        const double z = pixel_depth(disparity[i], rule);
        const double x = static_cast<double>(u) * z, y = v * z;
        for (int a = 0; a < 3; ++a) points_left[3 * j + a] = map_row(L + 3 * a, x, y, z, 0.0);
        pixel_raw[2 * j] = static_cast<double>(map_x[i]);
        pixel_raw[2 * j + 1] = static_cast<double>(map_y[i]);
        ++j;
      }
    }
  });
}

// ----------------------------------------------------------------------------------------------------------
namespace {

// Points given as arrays: xyz (n, 3) and attrs (n, k).
template <class A>
struct ArrayPoints {
  const double* xyz;
  const A* attrs;
  int64_t k;
  void bbox(int64_t b, int64_t e, double& lo_x, double& hi_x, double& lo_y, double& hi_y) const {
    for (int64_t i = b; i < e; ++i) {
      lo_x = std::min(lo_x, xyz[3 * i]);
      hi_x = std::max(hi_x, xyz[3 * i]);
      lo_y = std::min(lo_y, xyz[3 * i + 1]);
      hi_y = std::max(hi_y, xyz[3 * i + 1]);
    }
  }
  template <class F>
  void for_each(int64_t b, int64_t e, F&& f) const {
    for (int64_t i = b; i < e; ++i) f(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2], attrs + i * k);
  }
};

template <class A>
VoxelGrid voxel_grid_impl(const double* xyz, const A* attrs, int64_t n, int64_t k, double voxel_m, int n_threads) {
  const double inv = 1.0 / voxel_m;
  const int64_t n_chunks = std::max<int64_t>(1, (n + kVoxelChunk - 1) / kVoxelChunk);
  std::vector<VoxelSums<A>> part;
  part.reserve(static_cast<size_t>(n_chunks));
  for (int64_t c = 0; c < n_chunks; ++c) part.emplace_back(k);
  const ArrayPoints<A> src{xyz, attrs, k};
  parallel_chunks(n, kVoxelChunk, n_threads, [&](int64_t c, int64_t b, int64_t e) {
    if (k == 3)
      accumulate<A, 3>(src, b, e, k, inv, part[static_cast<size_t>(c)]);
    else
      accumulate<A, 0>(src, b, e, k, inv, part[static_cast<size_t>(c)]);
  });
  return finish_voxels(part, k);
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
