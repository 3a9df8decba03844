// Voxel-grid averaging: one pass with a hash map, O(N), where numpy needs a sort (O(N log N)).
#pragma once
#include <cstdint>
#include <vector>

namespace groundmap {

struct VoxelResult {
  std::vector<double> xyz;    // (M, 3) mean position per voxel
  std::vector<float> attrs;   // (M, K) mean attribute per voxel, NaN-aware per column
  std::vector<int64_t> count; // (M,) points per voxel
};

// Average positions and attributes of the points falling in each cubic voxel of edge voxel_m.
// Voxels are returned in order of their first point, so the result is deterministic.
// Non-finite positions are dropped; a NaN attribute is left out of that column's mean only.
VoxelResult voxel_average(const double* xyz, const float* attrs, int64_t n, int64_t k, double voxel_m);

}  // namespace groundmap
