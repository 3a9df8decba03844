#include "disparity_voxels.hpp"

#include "cloud_common.hpp"

#include <algorithm>
#include <limits>
#include <vector>

namespace groundmap {

using namespace detail;

namespace {

// The valid pixels of a disparity image as a point source of accumulate(): point j is the j-th valid pixel in
// row-major order (as in fill_pixel_points), computed when visited.
struct DisparityPoints {
  const float* disparity;
  int64_t h, w;
  PixelRule rule;
  const double* V;
  const uint8_t* image;
  int channels;
  const int64_t* row_start;  // (h + 1,) first point of each row
  const double* row_box;     // (h, 4) lo_x, hi_x, lo_y, hi_y of each row's points (empty row: +inf, -inf)

  // the first row holding point b (b < n)
  int64_t row_of(int64_t b) const {
    return static_cast<int64_t>(std::upper_bound(row_start, row_start + h + 1, b) - row_start) - 1;
  }
  void bbox(int64_t b, int64_t e, double& lo_x, double& hi_x, double& lo_y, double& hi_y) const {
    if (e <= b) return;
    for (int64_t r = row_of(b); r < h && row_start[r] < e; ++r) {
      const double* q = row_box + 4 * r;
      lo_x = std::min(lo_x, q[0]);
      hi_x = std::max(hi_x, q[1]);
      lo_y = std::min(lo_y, q[2]);
      hi_y = std::max(hi_y, q[3]);
    }
  }
  template <class F>
  void for_each(int64_t b, int64_t e, F&& f) const {
    if (e <= b) return;
    // each row's points first, for every pixel and without a branch (a loop the compiler vectorises: the
    // divisions overlap), then the valid ones handed on in order
    std::vector<double> X(static_cast<size_t>(w)), Y(X.size()), Z(X.size());
    std::vector<uint8_t> ok(X.size());
    int64_t j = row_start[row_of(b)];
    for (int64_t r = row_of(b); r < h; ++r) {
      if (row_start[r + 1] == row_start[r]) continue;
      row_points(disparity + r * w, static_cast<double>(r), X.data(), Y.data(), Z.data(), ok.data());
      for (int64_t u = 0; u < w; ++u) {
        if (!ok[static_cast<size_t>(u)]) continue;
        if (j >= b) {
          const int64_t i = r * w + u;
          const size_t q = static_cast<size_t>(u);
          if (channels == 3) {
            f(X[q], Y[q], Z[q], image + 3 * i);
          } else {
            const uint8_t grey[3] = {image[i], image[i], image[i]};
            f(X[q], Y[q], Z[q], grey);
          }
        }
        if (++j == e) return;
      }
    }
  }

  void row_points(const float* d, double v, double* X, double* Y, double* Z, uint8_t* ok) const {
    if (rule.compare_f32) {
      if (rule.has_max_depth)
        row_points_t<true, true>(d, v, X, Y, Z, ok);
      else
        row_points_t<true, false>(d, v, X, Y, Z, ok);
    } else if (rule.has_max_depth) {
      row_points_t<false, true>(d, v, X, Y, Z, ok);
    } else {
      row_points_t<false, false>(d, v, X, Y, Z, ok);
    }
  }

  // pixel_valid's rule (the depth computed for every pixel and ANDed: the same answer) and the points of
  // fill_pixel_points (u as a double counter: exact, and vectorisable where int64 -> double is not in SSE2)
  template <bool F32, bool MAXD>
  void row_points_t(const float* d, double v, double* X, double* Y, double* Z, uint8_t* ok) const {
    const float tf = static_cast<float>(rule.d_min);
    const double fb = rule.fb, doffs = rule.doffs_px, d_min = rule.d_min, zmax = rule.max_depth_m;
    double ud = 0.0;
    for (int64_t u = 0; u < w; ++u, ud += 1.0) {
      const float dv = d[u];
      bool good;
      if constexpr (F32)
        good = MAXD ? (dv >= tf) : (dv > tf);
      else
        good = MAXD ? (static_cast<double>(dv) >= d_min) : (static_cast<double>(dv) > d_min);
      const double z = fb / (static_cast<double>(dv) + doffs);
      if constexpr (MAXD) good = good & (z <= zmax);
      const double x = ud * z, y = v * z;
      X[u] = map_row(V, x, y, z, V[3]);
      Y[u] = map_row(V + 4, x, y, z, V[7]);
      Z[u] = map_row(V + 8, x, y, z, V[11]);
      ok[u] = good ? 1 : 0;
    }
  }
};

// Valid pixels of one row, without a branch per pixel so that it vectorises: pixel_valid's rule (the depth is
// computed for every pixel and ANDed, which gives the same answer as testing it only where the disparity passed).
template <bool F32, bool MAXD>
int64_t count_row(const float* d, int64_t w, const PixelRule& r) {
  const float tf = static_cast<float>(r.d_min);
  int64_t c = 0;
  for (int64_t u = 0; u < w; ++u) {
    const float dv = d[u];
    bool ok;
    if constexpr (F32)
      ok = MAXD ? (dv >= tf) : (dv > tf);
    else
      ok = MAXD ? (static_cast<double>(dv) >= r.d_min) : (static_cast<double>(dv) > r.d_min);
    if constexpr (MAXD) ok = ok & (r.fb / (static_cast<double>(dv) + r.doffs_px) <= r.max_depth_m);
    c += ok ? 1 : 0;
  }
  return c;
}

int64_t count_valid_row(const float* d, int64_t w, const PixelRule& r) {
  if (r.compare_f32) return r.has_max_depth ? count_row<true, true>(d, w, r) : count_row<true, false>(d, w, r);
  return r.has_max_depth ? count_row<false, true>(d, w, r) : count_row<false, false>(d, w, r);
}

}  // namespace

VoxelGrid disparity_voxel_grid(const float* disparity, int64_t h, int64_t w, const PixelRule& rule,
                               const double* V, const uint8_t* image, int channels, double voxel_m, int n_threads,
                               int64_t& n_points) {
  // Pass 1, over rows: the valid pixels per row, and a box holding the xy of their points (which the voxel pass
  // needs before its first point: it sizes the dense column index from it). With a depth limit the box comes from
  // the view frustum (points are z V (u, v, 1) + t with 0 < z <= max depth: within the box of t and the four
  // image corners at the limit), so this pass only counts; without one it is each row's box of its points.
  std::vector<int64_t> row_start(static_cast<size_t>(h) + 1, 0);
  std::vector<double> row_box(static_cast<size_t>(4 * h));
  const double inf = std::numeric_limits<double>::infinity();
  double frustum[4] = {inf, -inf, inf, -inf};
  if (rule.has_max_depth) {
    const double zm = rule.max_depth_m;
    for (const double cu : {0.0, static_cast<double>(w - 1)})
      for (const double cv : {0.0, static_cast<double>(h - 1)})
        for (const double z : {0.0, zm}) {
          const double px = map_row(V, cu * z, cv * z, z, V[3]), py = map_row(V + 4, cu * z, cv * z, z, V[7]);
          frustum[0] = std::min(frustum[0], px);
          frustum[1] = std::max(frustum[1], px);
          frustum[2] = std::min(frustum[2], py);
          frustum[3] = std::max(frustum[3], py);
        }
  }
  parallel_chunks(h, 16, n_threads, [&](int64_t, int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const float* d = disparity + r * w;
      double* q = row_box.data() + 4 * r;
      if (rule.has_max_depth) {
        const int64_t c = count_valid_row(d, w, rule);
        row_start[static_cast<size_t>(r) + 1] = c;
        for (int a = 0; a < 4; ++a) q[a] = c > 0 ? frustum[a] : (a % 2 == 0 ? inf : -inf);
        continue;
      }
      const double v = static_cast<double>(r);
      double lo_x = inf, lo_y = inf, hi_x = -inf, hi_y = -inf;
      int64_t c = 0;
      for (int64_t u = 0; u < w; ++u) {
        if (!pixel_valid(d[u], rule)) continue;
        const double z = pixel_depth(d[u], rule);
        const double x = static_cast<double>(u) * z, y = v * z;
        const double px = map_row(V, x, y, z, V[3]), py = map_row(V + 4, x, y, z, V[7]);
        lo_x = std::min(lo_x, px);
        hi_x = std::max(hi_x, px);
        lo_y = std::min(lo_y, py);
        hi_y = std::max(hi_y, py);
        ++c;
      }
      row_start[static_cast<size_t>(r) + 1] = c;
      q[0] = lo_x;
      q[1] = hi_x;
      q[2] = lo_y;
      q[3] = hi_y;
    }
  });
  for (int64_t r = 0; r < h; ++r) row_start[static_cast<size_t>(r) + 1] += row_start[static_cast<size_t>(r)];
  const int64_t n = row_start[static_cast<size_t>(h)];
  n_points = n;
  // Pass 2: voxel_grid_u8's chunks of kVoxelChunk points, each summed alone, merged in order.
  const DisparityPoints src{disparity, h, w, rule, V, image, channels, row_start.data(), row_box.data()};
  const int64_t n_chunks = std::max<int64_t>(1, (n + kVoxelChunk - 1) / kVoxelChunk);
  std::vector<VoxelSums<uint8_t>> part;
  part.reserve(static_cast<size_t>(n_chunks));
  for (int64_t c = 0; c < n_chunks; ++c) part.emplace_back(3);
  const double inv = 1.0 / voxel_m;
  parallel_chunks(n, kVoxelChunk, n_threads, [&](int64_t c, int64_t b, int64_t e) {
    accumulate<uint8_t, 3>(src, b, e, 3, inv, part[static_cast<size_t>(c)]);
  });
  return finish_voxels(part, 3);
}

}  // namespace groundmap
