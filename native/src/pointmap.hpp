// The world point map's box-grid merge (mapping/pointmap.py) in the compiled core: the same tiles, the same
// order of points, the same cell means; a merge reads and rewrites only the tiles the overlap box touches, and
// sums cells in one hash pass where numpy sorts.
#pragma once
#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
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
  ~PointMapCore();  // removes the spill files it wrote
  PointMapCore(const PointMapCore&) = delete;
  PointMapCore& operator=(const PointMapCore&) = delete;

  // Spill tiles to disk: a tile that no add() has read or written for `after_adds` adds is written to
  // `dir`/tile_TX_TY.bin and its memory freed; an add() whose overlap box reaches its points, or that appends to it,
  // reads it back first (points in the same order, so every result is the one of the map kept in RAM). result()
  // and take() read spilled tiles from disk. after_adds 0: never spill. `dir` must exist and is not removed.
  void set_spill(const std::string& dir, int64_t after_adds);

  struct SpillStats {
    int64_t tiles = 0, tiles_spilled = 0, points_spilled = 0;  // now
    int64_t spills = 0, reloads = 0, bytes_written = 0, bytes_read = 0;  // since construction
  };
  SpillStats spill_stats() const;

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
    int64_t last_used = 0;  // the add() that last moved points out of it or appended to it
    // spilled: its points are in its file (n_file points of n_file_cols columns), its vectors empty; lo/hi the
    // bounding box of those points (an overlap box that misses it reads nothing back)
    bool spilled = false;
    int64_t n_file = 0, n_file_cols = 0;
    double lo[3] = {0, 0, 0}, hi[3] = {0, 0, 0};
  };
  using Key = std::pair<int64_t, int64_t>;
  void append(const double* p, double w, const float* a);
  std::string tile_path(const Key& key) const;
  // a spilled tile's file as written: xyz (3 n_file) into `xyz`, weights and its n_file_cols attribute columns
  void read_file(const Key& key, const Tile& t, double* xyz, std::vector<double>& w, std::vector<float>& A_file) const;
  // a spilled tile's points from its file, widened to n_cols_ columns with NaN (the columns added since)
  void read_tile(const Key& key, const Tile& t, std::vector<double>& xyz, std::vector<double>& w,
                 std::vector<float>& A) const;
  void load(const Key& key, Tile& t);   // a spilled tile back into RAM (its file removed)
  void spill(const Key& key, Tile& t);  // a tile to its file, its memory freed
  void spill_idle();                    // the end of add(): spill the tiles idle for spill_after_ adds
  // the z tolerance: cell[3 * i + 2] of the new points (i >= n_map) moved to the cube of the nearest map point
  void join_columns(const std::vector<double>& g_xyz, std::vector<int64_t>& cell, std::size_t n_map) const;

  double cell_m_, tile_m_, inv_tile_m_, z_tolerance_m_;
  int64_t n_cols_ = 0;
  int64_t n_ = 0;
  std::map<Key, Tile> tiles_;  // nodes never move: the cached pointer stays valid
  Tile* last_tile_ = nullptr;
  Key last_key_{0, 0};
  int64_t adds_ = 0;  // add() calls so far: the clock of the tiles' last_used
  std::string spill_dir_;
  int64_t spill_after_ = 0;
  std::size_t freed_since_trim_ = 0;
  mutable SpillStats stats_;  // counters (read_tile counts its reads, result() is const)
};

}  // namespace groundmap
