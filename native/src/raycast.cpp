#include "raycast.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <thread>

namespace groundmap {

namespace {
constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kEps = 1e-9;

inline double dot3(const double* a, const double* b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

template <class F>
void parallel_for(int64_t n, int n_threads, F f) {
  n_threads = std::max(1, std::min<int>(n_threads, static_cast<int>(std::max<int64_t>(1, n / 2048))));
  if (n_threads == 1) {
    f(int64_t{0}, n);
    return;
  }
  std::vector<std::thread> pool;
  const int64_t chunk = (n + n_threads - 1) / n_threads;
  for (int k = 0; k < n_threads; ++k) {
    const int64_t b = k * chunk, e = std::min(n, b + chunk);
    if (b < e) pool.emplace_back([=, &f] { f(b, e); });
  }
  for (auto& th : pool) th.join();
}

// First hit of a ray with a finite cylinder (side and both caps); returns t (kInf if none) and the normal.
double hit_cylinder(const Cylinder& c, const double* o, const double* d, double* nrm) {
  double a[3] = {c.p1[0] - c.p0[0], c.p1[1] - c.p0[1], c.p1[2] - c.p0[2]};
  const double L = std::sqrt(dot3(a, a));
  if (L < kEps) return kInf;
  for (double& v : a) v /= L;
  const double w[3] = {o[0] - c.p0[0], o[1] - c.p0[1], o[2] - c.p0[2]};
  const double wa = dot3(w, a), da = dot3(d, a);
  double wp[3], dp[3];
  for (int i = 0; i < 3; ++i) {
    wp[i] = w[i] - wa * a[i];
    dp[i] = d[i] - da * a[i];
  }
  double best = kInf;
  const double A = dot3(dp, dp), B = 2.0 * dot3(wp, dp), C = dot3(wp, wp) - c.radius * c.radius;
  if (A > kEps) {
    const double disc = B * B - 4.0 * A * C;
    if (disc >= 0.0) {
      const double sq = std::sqrt(disc);
      for (double t : {(-B - sq) / (2.0 * A), (-B + sq) / (2.0 * A)}) {
        if (t <= kEps || t >= best) continue;
        const double s = wa + t * da;
        if (s < 0.0 || s > L) continue;
        best = t;
        for (int i = 0; i < 3; ++i) nrm[i] = (wp[i] + t * dp[i]) / c.radius;
        break;
      }
    }
  }
  if (std::abs(da) > kEps) {
    for (int cap = 0; cap < 2; ++cap) {
      const double s_cap = cap == 0 ? 0.0 : L;
      const double t = (s_cap - wa) / da;
      if (t <= kEps || t >= best) continue;
      double r2 = 0.0;
      for (int i = 0; i < 3; ++i) {
        const double q = wp[i] + t * dp[i];
        r2 += q * q;
      }
      if (r2 > c.radius * c.radius) continue;
      best = t;
      for (int i = 0; i < 3; ++i) nrm[i] = cap == 0 ? -a[i] : a[i];
    }
  }
  return best;
}

// First hit with an oriented box (slab method in the box frame).
double hit_box(const Box& b, const double* o, const double* d, double* nrm) {
  double ob[3], db[3];
  const double w[3] = {o[0] - b.centre[0], o[1] - b.centre[1], o[2] - b.centre[2]};
  for (int i = 0; i < 3; ++i) {  // R^T w, R^T d
    ob[i] = b.R[0 * 3 + i] * w[0] + b.R[1 * 3 + i] * w[1] + b.R[2 * 3 + i] * w[2];
    db[i] = b.R[0 * 3 + i] * d[0] + b.R[1 * 3 + i] * d[1] + b.R[2 * 3 + i] * d[2];
  }
  double tnear = -kInf, tfar = kInf;
  int axis = -1;
  double sign = 0.0;
  for (int i = 0; i < 3; ++i) {
    if (std::abs(db[i]) < kEps) {
      if (std::abs(ob[i]) > b.half[i]) return kInf;
      continue;
    }
    double t1 = (-b.half[i] - ob[i]) / db[i], t2 = (b.half[i] - ob[i]) / db[i];
    double s = -1.0;
    if (t1 > t2) {
      std::swap(t1, t2);
      s = 1.0;
    }
    if (t1 > tnear) {
      tnear = t1;
      axis = i;
      sign = s;
    }
    tfar = std::min(tfar, t2);
  }
  if (axis < 0 || tnear > tfar || tnear <= kEps) return kInf;
  for (int i = 0; i < 3; ++i) nrm[i] = b.R[i * 3 + axis] * sign;
  return tnear;
}
}  // namespace

Heightfield::Heightfield(std::vector<float> heights, int64_t rows, int64_t cols, double x_min, double y_max,
                         double cell, int64_t tile)
    : h_(std::move(heights)), rows_(rows), cols_(cols), x_min_(x_min), y_max_(y_max), cell_(cell), tile_(tile) {
  if (rows_ < 2 || cols_ < 2) throw std::invalid_argument("heightfield needs at least 2x2 cells");
  if (static_cast<int64_t>(h_.size()) != rows_ * cols_) throw std::invalid_argument("heights size mismatch");
  if (!(cell_ > 0.0) || tile_ < 1) throw std::invalid_argument("cell must be > 0 and tile >= 1");
  trows_ = (rows_ - 1 + tile_ - 1) / tile_;
  tcols_ = (cols_ - 1 + tile_ - 1) / tile_;
  tmin_.assign(static_cast<size_t>(trows_ * tcols_), std::numeric_limits<float>::infinity());
  tmax_.assign(static_cast<size_t>(trows_ * tcols_), -std::numeric_limits<float>::infinity());
  zmin_ = std::numeric_limits<float>::infinity();
  zmax_ = -zmin_;
  for (int64_t r = 0; r < rows_; ++r) {
    for (int64_t c = 0; c < cols_; ++c) {
      const float v = h_[r * cols_ + c];
      if (!std::isfinite(v)) throw std::invalid_argument("heights must be finite");
      zmin_ = std::min(zmin_, v);
      zmax_ = std::max(zmax_, v);
      // A cell centre is a corner of up to four tiles (those whose span [k T, (k+1) T] contains it).
      const int64_t tr0 = std::max<int64_t>(0, (r - 1) / tile_), tr1 = std::min(trows_ - 1, r / tile_);
      const int64_t tc0 = std::max<int64_t>(0, (c - 1) / tile_), tc1 = std::min(tcols_ - 1, c / tile_);
      for (int64_t tr = tr0; tr <= tr1; ++tr)
        for (int64_t tc = tc0; tc <= tc1; ++tc) {
          float& lo = tmin_[tr * tcols_ + tc];
          float& hi = tmax_[tr * tcols_ + tc];
          lo = std::min(lo, v);
          hi = std::max(hi, v);
        }
    }
  }
}

void Heightfield::set_obstacles(std::vector<Cylinder> cyl, std::vector<Box> box) {
  cyl_ = std::move(cyl);
  box_ = std::move(box);
}

double Heightfield::h_grid(double gx, double gy) const {
  int64_t j = static_cast<int64_t>(std::floor(gx)), i = static_cast<int64_t>(std::floor(gy));
  j = std::clamp<int64_t>(j, 0, cols_ - 2);
  i = std::clamp<int64_t>(i, 0, rows_ - 2);
  const double fx = gx - static_cast<double>(j), fy = gy - static_cast<double>(i);
  const float* p = &h_[i * cols_ + j];
  return (1 - fy) * ((1 - fx) * p[0] + fx * p[1]) + fy * ((1 - fx) * p[cols_] + fx * p[cols_ + 1]);
}

double Heightfield::height(double x, double y) const {
  return h_grid((x - x_min_) / cell_ - 0.5, (y_max_ - y) / cell_ - 0.5);
}

bool Heightfield::cast_terrain(const double* o, const double* d, double t_lim, double& t_hit) const {
  const double ax = (o[0] - x_min_) / cell_ - 0.5, bx = d[0] / cell_;
  const double ay = (y_max_ - o[1]) / cell_ - 0.5, by = -d[1] / cell_;
  double t0 = 0.0, t1 = t_lim;
  // The band of heights.
  if (std::abs(d[2]) < kEps) {
    if (o[2] > zmax_ + 1e-4 || o[2] < zmin_ - 1e-4) return false;
  } else {
    // The band is padded a little so that a flat terrain (zmin == zmax) still brackets the hit.
    double ta = (zmax_ + 1e-4 - o[2]) / d[2], tb = (zmin_ - 1e-4 - o[2]) / d[2];
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta);
    t1 = std::min(t1, tb);
  }
  // The grid domain in grid coordinates.
  const double gmax[2] = {static_cast<double>(cols_ - 1), static_cast<double>(rows_ - 1)};
  const double as[2] = {ax, ay}, bs[2] = {bx, by};
  for (int k = 0; k < 2; ++k) {
    if (std::abs(bs[k]) < 1e-12) {
      if (as[k] < 0.0 || as[k] > gmax[k]) return false;
    } else {
      double ta = (0.0 - as[k]) / bs[k], tb = (gmax[k] - as[k]) / bs[k];
      if (ta > tb) std::swap(ta, tb);
      t0 = std::max(t0, ta);
      t1 = std::min(t1, tb);
    }
  }
  if (!(t0 < t1)) return false;
  auto f = [&](double t) { return o[2] + d[2] * t - h_grid(ax + bx * t, ay + by * t); };
  double fa = f(t0);
  if (fa <= 0.0) {
    t_hit = t0;
    return true;
  }
  const double T = static_cast<double>(tile_);
  const double gx0 = ax + bx * t0, gy0 = ay + by * t0;
  int64_t tj = std::clamp<int64_t>(static_cast<int64_t>(std::floor(gx0 / T)), 0, tcols_ - 1);
  int64_t ti = std::clamp<int64_t>(static_cast<int64_t>(std::floor(gy0 / T)), 0, trows_ - 1);
  const int64_t sj = bx > 0 ? 1 : -1, si = by > 0 ? 1 : -1;
  double tmx = std::abs(bx) < 1e-12 ? kInf : ((static_cast<double>(tj + (bx > 0 ? 1 : 0)) * T) - ax) / bx;
  double tmy = std::abs(by) < 1e-12 ? kInf : ((static_cast<double>(ti + (by > 0 ? 1 : 0)) * T) - ay) / by;
  const double tdx = std::abs(bx) < 1e-12 ? kInf : T / std::abs(bx);
  const double tdy = std::abs(by) < 1e-12 ? kInf : T / std::abs(by);
  const double dt_h = 0.9 / std::max(1e-12, std::sqrt(bx * bx + by * by));  // < 1 cell per step
  double ta = t0;
  while (ta < t1) {
    const double tb = std::min({tmx, tmy, t1});
    const float lo = tmin_[ti * tcols_ + tj], hi = tmax_[ti * tcols_ + tj];
    const double za = o[2] + d[2] * ta, zb = o[2] + d[2] * tb;
    if (std::min(za, zb) <= hi + 1e-6 && std::max(za, zb) >= lo - 1e-6) {
      // Steps of < 1 cell horizontally resolve the bilinear surface; the segment end is always sampled, so a
      // steep ray (tiny horizontal motion) still brackets its hit within the tile's height range.
      const double dt = dt_h;
      double tp = ta, fp = f(ta);
      if (fp <= 0.0) {
        t_hit = ta;
        return true;
      }
      while (tp < tb) {
        const double tn = std::min(tp + dt, tb);
        const double fn = f(tn);
        if (fn <= 0.0) {
          double a = tp, b = tn, fa2 = fp, fb2 = fn;
          for (int it = 0; it < 5; ++it) {
            const double m = 0.5 * (a + b), fm = f(m);
            if (fm > 0.0) {
              a = m;
              fa2 = fm;
            } else {
              b = m;
              fb2 = fm;
            }
          }
          // Final secant step inside the (tiny) bracket.
          t_hit = (fa2 - fb2) > 0.0 ? a + (b - a) * fa2 / (fa2 - fb2) : b;
          return true;
        }
        tp = tn;
        fp = fn;
      }
    }
    if (tb >= t1) break;
    if (tmx < tmy) {
      tj += sj;
      tmx += tdx;
    } else {
      ti += si;
      tmy += tdy;
    }
    if (tj < 0 || tj >= tcols_ || ti < 0 || ti >= trows_) break;
    ta = tb;
  }
  return false;
}

void Heightfield::cast_range(const double* o, const double* d, int64_t begin, int64_t end, double t_max,
                             double* t_out, float* n_out, int32_t* id_out) const {
  for (int64_t r = begin; r < end; ++r) {
    const double* orr = o + 3 * r;
    const double* dr = d + 3 * r;
    double best = t_max, nrm[3] = {0, 0, 1}, tmp[3];
    int32_t id = -1;
    for (const auto& c : cyl_) {
      const double t = hit_cylinder(c, orr, dr, tmp);
      if (t < best) {
        best = t;
        id = c.id;
        std::copy(tmp, tmp + 3, nrm);
      }
    }
    for (const auto& b : box_) {
      const double t = hit_box(b, orr, dr, tmp);
      if (t < best) {
        best = t;
        id = b.id;
        std::copy(tmp, tmp + 3, nrm);
      }
    }
    double th = 0.0;
    if (cast_terrain(orr, dr, best, th)) {
      best = th;
      id = 0;
      const double x = orr[0] + th * dr[0], y = orr[1] + th * dr[1];
      const double gx = (x - x_min_) / cell_ - 0.5, gy = (y_max_ - y) / cell_ - 0.5;
      // Analytic gradient of the bilinear patch holding the hit.
      const int64_t j = std::clamp<int64_t>(static_cast<int64_t>(std::floor(gx)), 0, cols_ - 2);
      const int64_t i = std::clamp<int64_t>(static_cast<int64_t>(std::floor(gy)), 0, rows_ - 2);
      const double fx = std::clamp(gx - static_cast<double>(j), 0.0, 1.0), fy = std::clamp(gy - static_cast<double>(i), 0.0, 1.0);
      const float* p = &h_[i * cols_ + j];
      const double dgx = (1 - fy) * (p[1] - p[0]) + fy * (p[cols_ + 1] - p[cols_]);
      const double dgy = (1 - fx) * (p[cols_] - p[0]) + fx * (p[cols_ + 1] - p[1]);
      const double dhdx = dgx / cell_, dhdy = -dgy / cell_;
      nrm[0] = -dhdx;
      nrm[1] = -dhdy;
      nrm[2] = 1.0;
    }
    if (id < 0) {
      t_out[r] = std::numeric_limits<double>::quiet_NaN();
      n_out[3 * r] = n_out[3 * r + 1] = n_out[3 * r + 2] = 0.0f;
    } else {
      const double nn = std::sqrt(dot3(nrm, nrm));
      t_out[r] = best;
      for (int i = 0; i < 3; ++i) n_out[3 * r + i] = static_cast<float>(nrm[i] / nn);
    }
    id_out[r] = id;
  }
}

void Heightfield::cast(const double* o, const double* d, int64_t n, double t_max, double* t_out, float* n_out,
                       int32_t* id_out, int n_threads) const {
  parallel_for(n, n_threads,
               [&](int64_t b, int64_t e) { cast_range(o, d, b, e, t_max, t_out, n_out, id_out); });
}

void Heightfield::set_fields(std::vector<float> fields, int64_t k, std::vector<uint8_t> label) {
  if (static_cast<int64_t>(fields.size()) != k * rows_ * cols_) throw std::invalid_argument("fields size mismatch");
  if (static_cast<int64_t>(label.size()) != rows_ * cols_) throw std::invalid_argument("label size mismatch");
  fields_ = std::move(fields);
  label_ = std::move(label);
  k_ = k;
}

void Heightfield::sample_at(double x, double y, float* out) const {
  const double gx = std::clamp((x - x_min_) / cell_ - 0.5, 0.0, static_cast<double>(cols_ - 1));
  const double gy = std::clamp((y_max_ - y) / cell_ - 0.5, 0.0, static_cast<double>(rows_ - 1));
  const int64_t j = std::clamp<int64_t>(static_cast<int64_t>(gx), 0, cols_ - 2);
  const int64_t i = std::clamp<int64_t>(static_cast<int64_t>(gy), 0, rows_ - 2);
  const double fx = gx - static_cast<double>(j), fy = gy - static_cast<double>(i);
  for (int64_t c = 0; c < k_; ++c) {
    const float* p = &fields_[c * rows_ * cols_ + i * cols_ + j];
    out[c] = static_cast<float>((1 - fy) * ((1 - fx) * p[0] + fx * p[1]) + fy * ((1 - fx) * p[cols_] + fx * p[cols_ + 1]));
  }
}

void Heightfield::render(const double* origin, const double* R, const double* rays, int64_t n, double t_max,
                         double* t_out, float* n_out, int32_t* id_out, uint8_t* label_out, float* fields_out,
                         int n_threads, bool with_fields) const {
  const float nan = std::numeric_limits<float>::quiet_NaN();
  parallel_for(n, n_threads, [&](int64_t b, int64_t e) {
    constexpr int64_t kBlock = 256;
    double o[3 * kBlock], d[3 * kBlock];
    for (int64_t s = b; s < e; s += kBlock) {
      const int64_t m = std::min(kBlock, e - s);
      for (int64_t r = 0; r < m; ++r) {
        const double* ray = rays + 3 * (s + r);
        for (int i = 0; i < 3; ++i) {
          o[3 * r + i] = origin[i];
          d[3 * r + i] = R[3 * i] * ray[0] + R[3 * i + 1] * ray[1] + R[3 * i + 2] * ray[2];
        }
      }
      cast_range(o - 3 * s, d - 3 * s, s, s + m, t_max, t_out, n_out, id_out);
      for (int64_t r = s; r < s + m; ++r) {
        const int64_t kk = with_fields ? k_ : 0;
        float* f = fields_out + r * kk;
        const int32_t id = id_out[r];
        if (id < 0 || kk == 0) {
          for (int64_t c = 0; c < kk; ++c) f[c] = nan;
          label_out[r] = 0;
          continue;
        }
        const double* dr = d + 3 * (r - s);
        const double x = origin[0] + t_out[r] * dr[0], y = origin[1] + t_out[r] * dr[1],
                     z = origin[2] + t_out[r] * dr[2];
        if (id == 0) {
          sample_at(x, y, f);
          const int64_t col = std::clamp<int64_t>(static_cast<int64_t>(std::floor((x - x_min_) / cell_)), 0, cols_ - 1);
          const int64_t row = std::clamp<int64_t>(static_cast<int64_t>(std::floor((y_max_ - y) / cell_)), 0, rows_ - 1);
          label_out[r] = label_[row * cols_ + col];
        } else {
          sample_at(x + 0.71 * z, y + 1.31 * z, f);
          label_out[r] = 0;
        }
      }
    }
  });
}

void shade_rgb(const float* table, int64_t n_mat, int64_t c, const uint8_t* label, const float* fields, int64_t k,
               const float* normals, const int32_t* ids, int64_t n, const double* sun, double ambient, double exposure,
               const float* lut, int64_t n_lut, const float* sky, const float* noise, uint8_t* out, int n_threads) {
  parallel_for(n, n_threads, [&](int64_t b, int64_t e) {
    for (int64_t r = b; r < e; ++r) {
      for (int64_t ch = 0; ch < c; ++ch) {
        double lin;
        if (ids[r] < 0) {
          lin = sky[ch];
        } else {
          const int64_t m = std::min<int64_t>(label[r], n_mat - 1);
          const float* f = fields + r * k;
          const double m1 = std::clamp(std::isfinite(f[1]) ? f[1] : 0.0f, 0.0f, 1.0f);
          const double m2 = std::clamp(std::isfinite(f[2]) ? f[2] : 0.0f, 0.0f, 1.0f);
          const double alb = std::isfinite(f[3]) ? f[3] : 0.0;
          const float* T = table + m * 3 * c;
          const float* nr = normals + 3 * r;
          const double ndl = std::max(0.0, nr[0] * sun[0] + nr[1] * sun[1] + nr[2] * sun[2]);
          lin = (T[ch] + m1 * T[c + ch] + m2 * T[2 * c + ch]) * alb * (ambient + (1.0 - ambient) * ndl) * exposure;
        }
        const int64_t idx = std::clamp<int64_t>(static_cast<int64_t>(lin * static_cast<double>(n_lut - 1)), 0, n_lut - 1);
        const double v = lut[idx] + noise[r * c + ch] + 0.5;
        out[r * c + ch] = static_cast<uint8_t>(std::clamp(v, 0.0, 255.0));
      }
    }
  });
}

void sample_fields(const float* fields, int64_t k, int64_t rows, int64_t cols, double x_min, double y_max,
                   double cell, const double* xy, int64_t n, float* out, int n_threads) {
  const float nan = std::numeric_limits<float>::quiet_NaN();
  parallel_for(n, n_threads, [&](int64_t b, int64_t e) {
    for (int64_t r = b; r < e; ++r) {
      const double gx = (xy[2 * r] - x_min) / cell - 0.5, gy = (y_max - xy[2 * r + 1]) / cell - 0.5;
      if (!(gx >= -0.5 && gy >= -0.5 && gx <= cols - 0.5 && gy <= rows - 0.5)) {
        for (int64_t c = 0; c < k; ++c) out[r * k + c] = nan;
        continue;
      }
      const double cgx = std::clamp(gx, 0.0, static_cast<double>(cols - 1));
      const double cgy = std::clamp(gy, 0.0, static_cast<double>(rows - 1));
      const int64_t j = std::clamp<int64_t>(static_cast<int64_t>(cgx), 0, cols - 2);
      const int64_t i = std::clamp<int64_t>(static_cast<int64_t>(cgy), 0, rows - 2);
      const double fx = cgx - static_cast<double>(j), fy = cgy - static_cast<double>(i);
      for (int64_t c = 0; c < k; ++c) {
        const float* p = fields + c * rows * cols + i * cols + j;
        out[r * k + c] = static_cast<float>((1 - fy) * ((1 - fx) * p[0] + fx * p[1]) +
                                            fy * ((1 - fx) * p[cols] + fx * p[cols + 1]));
      }
    }
  });
}

}  // namespace groundmap
