// Disparity image -> voxel grid in one pass (issue 15, item 2): the voxel means of the points of the valid pixels,
// in the vehicle frame, without writing a point per pixel. The same points (cloud.hpp's rule and maps) and the
// same sums in the same order as fill_pixel_points followed by voxel_grid_u8, so the same bits for any thread
// count; only the 1.9 M x 75 bytes of per-pixel arrays (and their page faults) are gone.
#pragma once
#include <cstdint>

#include "cloud.hpp"

namespace groundmap {

// disparity (h, w) float32; vehicle_from_pixel 3x4 row-major applied to (u z, v z, z); image (h, w, channels)
// uint8, channels 1 (gray, repeated to RGB) or 3; voxel_m > 0. Returns the grid (attrs: mean RGB, k = 3) and sets
// n_points to the number of valid pixels.
VoxelGrid disparity_voxel_grid(const float* disparity, int64_t h, int64_t w, const PixelRule& rule,
                               const double* vehicle_from_pixel, const uint8_t* image, int channels, double voxel_m,
                               int n_threads, int64_t& n_points);

}  // namespace groundmap
