#include "voxel.hpp"

#include <cmath>
#include <limits>
#include <unordered_map>

namespace groundmap {

namespace {
// 21 bits per axis: +-1M voxels per axis is +-10 km at 1 cm, far beyond a field run.
constexpr int64_t kBits = 21;
constexpr int64_t kHalf = int64_t{1} << (kBits - 1);
constexpr int64_t kMask = (int64_t{1} << kBits) - 1;

inline int64_t pack(int64_t ix, int64_t iy, int64_t iz) {
  return ((ix + kHalf) & kMask) | (((iy + kHalf) & kMask) << kBits) | (((iz + kHalf) & kMask) << (2 * kBits));
}
}  // namespace

VoxelResult voxel_average(const double* xyz, const float* attrs, int64_t n, int64_t k, double voxel_m) {
  const double inv = 1.0 / voxel_m;
  std::unordered_map<int64_t, int64_t> slot_of;
  slot_of.reserve(static_cast<size_t>(n / 4 + 16));
  std::vector<double> sum_xyz;
  std::vector<double> sum_attr;
  std::vector<int64_t> n_attr;
  std::vector<int64_t> count;
  for (int64_t i = 0; i < n; ++i) {
    const double x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2];
    if (!std::isfinite(x) || !std::isfinite(y) || !std::isfinite(z)) continue;
    const int64_t key = pack(static_cast<int64_t>(std::floor(x * inv)), static_cast<int64_t>(std::floor(y * inv)),
                             static_cast<int64_t>(std::floor(z * inv)));
    auto [it, inserted] = slot_of.try_emplace(key, static_cast<int64_t>(count.size()));
    const int64_t s = it->second;
    if (inserted) {
      sum_xyz.insert(sum_xyz.end(), {0.0, 0.0, 0.0});
      sum_attr.resize(sum_attr.size() + k, 0.0);
      n_attr.resize(n_attr.size() + k, 0);
      count.push_back(0);
    }
    sum_xyz[3 * s] += x;
    sum_xyz[3 * s + 1] += y;
    sum_xyz[3 * s + 2] += z;
    for (int64_t j = 0; j < k; ++j) {
      const float a = attrs[i * k + j];
      if (std::isfinite(a)) {
        sum_attr[s * k + j] += a;
        n_attr[s * k + j] += 1;
      }
    }
    count[s] += 1;
  }
  VoxelResult out;
  const size_t m = count.size();
  out.xyz.resize(3 * m);
  out.attrs.resize(m * k);
  out.count = count;
  for (size_t s = 0; s < m; ++s) {
    const double c = static_cast<double>(count[s]);
    for (int d = 0; d < 3; ++d) out.xyz[3 * s + d] = sum_xyz[3 * s + d] / c;
    for (int64_t j = 0; j < k; ++j) {
      const int64_t na = n_attr[s * k + j];
      out.attrs[s * k + j] = na > 0 ? static_cast<float>(sum_attr[s * k + j] / static_cast<double>(na))
                                    : std::numeric_limits<float>::quiet_NaN();
    }
  }
  return out;
}

}  // namespace groundmap
