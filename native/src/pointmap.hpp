// The world point map's box-grid merge (mapping/pointmap.py) in the compiled core: the same tiles, the same
// order of points, the same cell means; a merge reads and rewrites only the tiles the overlap box touches, and
// sums cells in one hash pass where numpy sorts.
#pragma once
#include <cstddef>
#include <cstdint>
#include <map>
#include <utility>
#include <vector>

namespace groundmap {

struct MergeCounts {
  int64_t n_overlap_map = 0;   // map points inside the overlap box (replaced by cell means)
  int64_t n_overlap_new = 0;   // new points inside it
  int64_t n_cells_merged = 0;  // cell means written back
};

class PointMapCore {
 public:
  // z_tolerance_m: a new point whose own cube holds no map point joins the map point of its xy column nearest in
  // z when that is at most z_tolerance_m away (0: the plain box-grid merge). See mapping/pointmap.py.
  PointMapCore(double cell_m, double tile_m, double z_tolerance_m = 0.0);

  // Widen every point's attributes by `width` NaN columns (a new attribute name).
  void add_columns(int64_t width);

  // One cloud: p (n, 3), w (n,) weights, A (n, n_cols) float32, all finite positions. With merge, the points
  // of the map and of the cloud inside the box [lo, hi] become one weighted mean per cell of cell_m; the rest
  // is appended to its tile untouched. Without merge (first cloud, or boxes apart) everything is appended.
  MergeCounts add(const double* p, const double* w, const float* A, int64_t n, const double* lo, const double* hi,
                  bool merge);

  // The map in tile order (tiles sorted by (tx, ty), points of a tile in the order they were stored).
  void result(std::vector<double>& xyz, std::vector<double>& w, std::vector<float>& A) const;

  // The map read out and emptied in the same tile order as result(), each tile freed once copied (the run's
  // finish step: the map is held about once, tiles shrinking as the arrays fill, instead of tiles + a vector copy
  // + the arrays). xyz (size(), 3) float64; count (size(),) the weights as float32; attribute group g, columns
  // [c0[g], c0[g] + width[g]), into attrs[g] (size(), width[g]) float32. The columns stay, the points are gone.
  void take(double* xyz, float* count, const int64_t* c0, const int64_t* width, float* const* attrs,
            int64_t n_groups);

  int64_t size() const { return n_; }
  int64_t n_cols() const { return n_cols_; }

 private:
  struct Tile {
    std::vector<double> xyz;
    std::vector<double> w;
    std::vector<float> A;
  };
  void append(const double* p, double w, const float* a);
  // the z tolerance: cell[3 * i + 2] of the new points (i >= n_map) moved to the cube of the nearest map point
  void join_columns(const std::vector<double>& g_xyz, std::vector<int64_t>& cell, std::size_t n_map) const;

  double cell_m_, tile_m_, inv_tile_m_, z_tolerance_m_;
  int64_t n_cols_ = 0;
  int64_t n_ = 0;
  std::map<std::pair<int64_t, int64_t>, Tile> tiles_;  // nodes never move: the cached pointer stays valid
  Tile* last_tile_ = nullptr;
  std::pair<int64_t, int64_t> last_key_{0, 0};
};

}  // namespace groundmap
