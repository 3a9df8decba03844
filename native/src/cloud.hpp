// Per-frame point work after disparity (issue 15, item 2): disparity -> points, a voxel grid on an
// open-addressing hash, and the exact k-nearest-neighbour distances of the statistical outlier filter on a
// uniform grid. Every kernel computes each item alone, so results do not depend on the thread count.
#pragma once
#include <cstdint>
#include <vector>

namespace groundmap {

// ----------------------------------------------------------------------------------------------------------
// Disparity -> points. The validity rule is numpy's (stereo/points.py pixels_with_depth):
//   ok  = d >= d_min  (max depth given)  or  d > d_min (none), compared in float32 when compare_f32 (numpy
//         compares a float32 image with a Python float in float32) else in float64; NaN is never ok;
//   z   = fb / (double(d) + doffs), and with a max depth the depth itself decides: keep z <= max_depth_m.
struct PixelRule {
  double fb = 0.0;          // focal_px * baseline_m
  double doffs_px = 0.0;    // cx_right - cx_left
  double d_min = 0.0;       // disparity threshold
  double max_depth_m = 0.0; // used when has_max_depth
  bool has_max_depth = false;
  bool compare_f32 = true;
};

// Pass 1: per row, the number of valid pixels (and a per-pixel keep mask, 1 byte a pixel).
void count_valid_pixels(const float* disparity, int64_t h, int64_t w, const PixelRule& rule, uint8_t* keep,
                        int64_t* row_count, int n_threads);

// Pass 2: fill the outputs of the valid pixels in row-major order, row r starting at row_start[r].
// left_from_pixel: 3x3 row-major, applied to (u z, v z, z); vehicle_from_pixel: 3x4 row-major (rotation | t).
// image: (h, w, channels) uint8 with channels 1 (gray, repeated to RGB) or 3. map_x/map_y: (h, w) float32.
// An output left null is not filled (and its inputs, image or maps, are not read): callers ask for what they use.
struct PixelOutputs {
  double* points_left = nullptr;    // (N, 3)
  double* points_vehicle = nullptr; // (N, 3)
  uint8_t* rgb = nullptr;           // (N, 3)
  double* pixel_raw = nullptr;      // (N, 2)
  int64_t* pixel_index = nullptr;   // (N,)
};
void fill_pixel_points(const float* disparity, int64_t h, int64_t w, const PixelRule& rule, const uint8_t* keep,
                       const int64_t* row_start, const double* left_from_pixel, const double* vehicle_from_pixel,
                       const uint8_t* image, int channels, const float* map_x, const float* map_y,
                       const PixelOutputs& out, int n_threads);

// The valid pixels (keep) whose raw left row map_y lies in [v_min, v_max] (what VIS-NIR fusion indexes: the
// scan line's band of the raw image): pass 1 counts them per row, pass 2 fills their raw pixel (n, 2) and left
// frame point (n, 3), in row-major order (the order of fill_pixel_points' rows, band rows only).
void count_band_pixels(const uint8_t* keep, const float* map_y, int64_t h, int64_t w, double v_min, double v_max,
                       int64_t* row_count, int n_threads);
void fill_band_pixels(const float* disparity, int64_t h, int64_t w, const PixelRule& rule, const uint8_t* keep,
                      const float* map_x, const float* map_y, double v_min, double v_max, const int64_t* row_start,
                      const double* left_from_pixel, double* pixel_raw, double* points_left, int n_threads);

// ----------------------------------------------------------------------------------------------------------
// Voxel grid: mean position and attributes per cubic voxel of edge voxel_m, voxels in order of their first
// point (as the unordered_map kernel of voxel.hpp, which it replaces on the hot path). Points must be finite.
// Attributes: float (NaN = missing, left out of that column's mean) or uint8 (never missing).
struct VoxelGrid {
  std::vector<double> xyz;     // (M, 3)
  std::vector<float> attrs;    // (M, K)
  std::vector<int64_t> count;  // (M,)
};
VoxelGrid voxel_grid_f32(const double* xyz, const float* attrs, int64_t n, int64_t k, double voxel_m, int n_threads);
VoxelGrid voxel_grid_u8(const double* xyz, const uint8_t* attrs, int64_t n, int64_t k, double voxel_m, int n_threads);

// ----------------------------------------------------------------------------------------------------------
// Exact k nearest neighbours (Euclidean, float64) of every point among the others, on a uniform grid searched in
// growing shells until the k-th distance is inside the searched block. dist_out: (N, k) ascending distances
// (what pykdtree's query(k + 1)[:, 1:] returns). Needs n > k and finite points.
void knn_distances(const double* xyz, int64_t n, int k, double* dist_out, int n_threads);

}  // namespace groundmap
