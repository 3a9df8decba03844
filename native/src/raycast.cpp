#include "raycast.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <cstring>
#include <new>
#include <thread>
#if defined(__linux__)
#include <sys/mman.h>
#endif
#if defined(_WIN32)
#include <malloc.h>
#endif

#if defined(__GNUC__) || defined(__clang__)
#define GM_PREFETCH(p) __builtin_prefetch(p)
#else
#define GM_PREFETCH(p) ((void)(p))
#endif

namespace groundmap {

template <class T>
void GridArray<T>::reset(size_t n) {
  constexpr size_t kAlign = size_t{2} << 20;
  const size_t bytes = std::max<size_t>(kAlign, (n * sizeof(T) + kAlign - 1) / kAlign * kAlign);
#if defined(_WIN32)
  void* p = _aligned_malloc(bytes, kAlign);
#else
  void* p = std::aligned_alloc(kAlign, bytes);
#endif
  if (p == nullptr) throw std::bad_alloc();
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  madvise(p, bytes, MADV_HUGEPAGE);  // advice only: ignored where huge pages are off
#endif
  p_.reset(static_cast<T*>(p));
  n_ = n;
}
template <class T>
void GridArray<T>::Free::operator()(T* p) const {
#if defined(_WIN32)
  _aligned_free(p);
#else
  std::free(p);
#endif
}
template class GridArray<float>;
template class GridArray<uint8_t>;

namespace {
constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kEps = 1e-9;

inline double dot3(const double* a, const double* b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

// floor() as an integer without a libm call (the default x86-64 target has no SSE4.1 round instruction).
inline int64_t ffloor(double x) {
  const auto i = static_cast<int64_t>(x);
  return static_cast<double>(i) > x ? i - 1 : i;
}

// Split [0, n) over n_threads threads in chunks taken in turn from a shared counter: the cost per item varies a
// lot across an image (far, grazing rays march longer), so fixed halves left one thread idle. Items are
// independent, so results do not depend on the split.
template <class F>
void parallel_for(int64_t n, int n_threads, F f) {
  n_threads = std::max(1, std::min<int>(n_threads, static_cast<int>(std::max<int64_t>(1, n / 2048))));
  if (n_threads == 1) {
    f(int64_t{0}, n);
    return;
  }
  constexpr int64_t kChunk = 1024;
  std::atomic<int64_t> next{0};
  auto work = [&] {
    for (int64_t b = next.fetch_add(kChunk); b < n; b = next.fetch_add(kChunk)) f(b, std::min(n, b + kChunk));
  };
  std::vector<std::thread> pool;
  for (int k = 1; k < n_threads; ++k) pool.emplace_back(work);
  work();  // the calling thread works too
  for (auto& th : pool) th.join();
}

// The cells of size S (in patch units) that the ray (ax + bx t, ay + by t) crosses for t in [ta, tb], in order,
// within the cell index ranges [i_lo, i_hi] x [j_lo, j_hi]: visit(i, j, t_in, t_out) for each until it returns true.
// Incremental (Amanatides-Woo) stepping; a point on a cell boundary belongs to the cell the ray enters.
template <class Visit>
inline bool dda(const Ray& r, int64_t S, int64_t i_lo, int64_t i_hi, int64_t j_lo, int64_t j_hi, double ta, double tb,
                Visit&& visit) {
  const double Sd = static_cast<double>(S), inv = 1.0 / Sd;  // S is a power of two: exact
  const bool mx = r.ibx != 0.0, my = r.iby != 0.0;
  const double nx = mx ? std::copysign(1e-7, r.bx) : 0.0, ny = my ? std::copysign(1e-7, r.by) : 0.0;
  int64_t j = std::clamp<int64_t>(ffloor((r.ax + r.bx * ta + nx) * inv), j_lo, j_hi);
  int64_t i = std::clamp<int64_t>(ffloor((r.ay + r.by * ta + ny) * inv), i_lo, i_hi);
  const int64_t sj = r.bx > 0 ? 1 : -1, si = r.by > 0 ? 1 : -1;
  double tmx = mx ? ((static_cast<double>(j + (r.bx > 0 ? 1 : 0)) * Sd) - r.ax) * r.ibx : kInf;
  double tmy = my ? ((static_cast<double>(i + (r.by > 0 ? 1 : 0)) * Sd) - r.ay) * r.iby : kInf;
  const double dtx = mx ? Sd * std::abs(r.ibx) : kInf, dty = my ? Sd * std::abs(r.iby) : kInf;
  double t = ta;
  for (;;) {
    const double t_out = std::min(std::min(tmx, tmy), tb);
    if (visit(i, j, t, std::max(t, t_out))) return true;
    if (t_out >= tb) return false;
    if (tmx < tmy) {
      j += sj;
      tmx += dtx;
      if (j < j_lo || j > j_hi) return false;
    } else {
      i += si;
      tmy += dty;
      if (i < i_lo || i > i_hi) return false;
    }
    t = std::max(t, t_out);
  }
}

// Whether the ray o + t d (t > 0) can meet the sphere (centre s[0..2], radius^2 s[3]): false only when it surely
// does not (starts outside and moves away, or its line passes outside).
inline bool may_hit(const double* s, const double* o, const double* d) {
  const double w[3] = {o[0] - s[0], o[1] - s[1], o[2] - s[2]};
  const double b = dot3(w, d), c = dot3(w, w) - s[3];
  if (c > 0.0 && b > 0.0) return false;
  return b * b - dot3(d, d) * c >= 0.0;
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
                         double cell)
    : rows_(rows), cols_(cols), x_min_(x_min), y_max_(y_max), cell_(cell), inv_cell_(1.0 / cell) {
  if (rows_ < 2 || cols_ < 2) throw std::invalid_argument("heightfield needs at least 2x2 cells");
  if (static_cast<int64_t>(heights.size()) != rows_ * cols_) throw std::invalid_argument("heights size mismatch");
  h_.reset(heights.size());
  std::memcpy(h_.data(), heights.data(), heights.size() * sizeof(float));
  if (!(cell_ > 0.0)) throw std::invalid_argument("cell must be > 0");
  zmin_ = std::numeric_limits<float>::infinity();
  zmax_ = -zmin_;
  for (const float v : heights) {
    if (!std::isfinite(v)) throw std::invalid_argument("heights must be finite");
    zmin_ = std::min(zmin_, v);
    zmax_ = std::max(zmax_, v);
  }
  // Block maxima for the traversal: the largest corner height of the patches in each kFine x kFine and
  // kCoarse x kCoarse block of patches (patch (i, j) has corners (i..i+1, j..j+1)).
  const int64_t pr = rows_ - 1, pc = cols_ - 1;
  const auto block_max = [&](int64_t S, int64_t& nr, int64_t& nc) {
    nr = (pr + S - 1) / S;
    nc = (pc + S - 1) / S;
    std::vector<float> m(static_cast<size_t>(nr * nc), -std::numeric_limits<float>::infinity());
    for (int64_t r = 0; r < rows_; ++r) {
      // A grid point is a corner of the patches of rows r - 1 and r: blocks (r - 1) / S and r / S.
      const int64_t b0 = std::max<int64_t>(0, (r - 1) / S), b1 = std::min(nr - 1, r / S);
      for (int64_t c = 0; c < cols_; ++c) {
        const float v = h_[r * cols_ + c];
        const int64_t c0 = std::max<int64_t>(0, (c - 1) / S), c1 = std::min(nc - 1, c / S);
        for (int64_t bi = b0; bi <= b1; ++bi)
          for (int64_t bj = c0; bj <= c1; ++bj) m[bi * nc + bj] = std::max(m[bi * nc + bj], v);
      }
    }
    return m;
  };
  max_fine_ = block_max(kFine, frows_, fcols_);
  max_coarse_ = block_max(kCoarse, crows_, ccols_);
}

void Heightfield::set_obstacles(std::vector<Cylinder> cyl, std::vector<Box> box) {
  cyl_ = std::move(cyl);
  box_ = std::move(box);
  cyl_bound_.clear();
  box_bound_.clear();
  for (const auto& c : cyl_) {
    const double a[3] = {c.p1[0] - c.p0[0], c.p1[1] - c.p0[1], c.p1[2] - c.p0[2]};
    const double r = std::sqrt(0.25 * dot3(a, a) + c.radius * c.radius) * (1.0 + 1e-9) + 1e-9;
    cyl_bound_.push_back({0.5 * (c.p0[0] + c.p1[0]), 0.5 * (c.p0[1] + c.p1[1]), 0.5 * (c.p0[2] + c.p1[2]), r * r});
  }
  box_of_id_.clear();
  for (size_t k = 0; k < box_.size(); ++k) {
    const auto& b = box_[k];
    const double r = std::sqrt(dot3(b.half, b.half)) * (1.0 + 1e-9) + 1e-9;
    box_bound_.push_back({b.centre[0], b.centre[1], b.centre[2], r * r});
    if (b.id >= 0) {
      if (static_cast<size_t>(b.id) >= box_of_id_.size()) box_of_id_.resize(static_cast<size_t>(b.id) + 1, -1);
      box_of_id_[static_cast<size_t>(b.id)] = static_cast<int64_t>(k);
    }
  }
}

namespace {
// Value noise in [-1, 1]: hashed lattice values, smoothstep-bilinear between them.
inline double lattice(int64_t ix, int64_t iy, uint32_t salt) {
  uint64_t h = static_cast<uint64_t>(ix) * 0x9E3779B97F4A7C15ull ^ static_cast<uint64_t>(iy) * 0xC2B2AE3D27D4EB4Full ^
               (static_cast<uint64_t>(salt) << 32);
  h ^= h >> 29;
  h *= 0xBF58476D1CE4E5B9ull;
  h ^= h >> 32;
  return static_cast<double>(h & 0xFFFFFF) / static_cast<double>(0x800000) - 1.0;
}
inline double value_noise(double x, double y, uint32_t salt) {
  const int64_t ix = ffloor(x), iy = ffloor(y);
  double fx = x - static_cast<double>(ix), fy = y - static_cast<double>(iy);
  fx = fx * fx * (3.0 - 2.0 * fx);
  fy = fy * fy * (3.0 - 2.0 * fy);
  const double a = lattice(ix, iy, salt), b = lattice(ix + 1, iy, salt), c = lattice(ix, iy + 1, salt),
               d = lattice(ix + 1, iy + 1, salt);
  return (1 - fy) * ((1 - fx) * a + fx * b) + fy * ((1 - fx) * c + fx * d);
}
}  // namespace

double facade_albedo(double u, double h, int32_t id) {
  const uint32_t salt = static_cast<uint32_t>(id) * 2654435761u;
  const double plaster = 1.0 + 0.09 * value_noise(u / 0.06, h / 0.06, salt) +
                         0.10 * value_noise(u / 0.25, h / 0.25, salt + 1) + 0.06 * value_noise(u / 1.5, h / 1.5, salt + 2);
  const double offset = 0.7 * (lattice(id, 7, salt) + 1.0);  // each building's window grid starts elsewhere
  const double su = u + offset - 2.8 * std::floor((u + offset) / 2.8), sh = h - 3.0 * std::floor(h / 3.0);
  const double du = std::min(su - 0.8, 2.0 - su), dh = std::min(sh - 0.9, 2.3 - sh);  // > 0 inside the window
  const double inside = std::min(du, dh);
  if (h < 0.3 || inside < 0.0) return plaster;
  if (inside < 0.08) return 1.35 + 0.05 * value_noise(u / 0.1, h / 0.1, salt + 3);  // the frame
  // glass: dark, with slow reflections of the street
  return 0.28 + 0.10 * value_noise(u / 0.7, h / 0.5, salt + 4) + 0.04 * value_noise(u / 0.08, h / 0.08, salt + 5);
}

double Heightfield::h_grid(double gx, double gy) const {
  const int64_t j = std::clamp<int64_t>(ffloor(gx), 0, cols_ - 2);
  const int64_t i = std::clamp<int64_t>(ffloor(gy), 0, rows_ - 2);
  const double fx = gx - static_cast<double>(j), fy = gy - static_cast<double>(i);
  const float* p = &h_[i * cols_ + j];
  return (1 - fy) * ((1 - fx) * p[0] + fx * p[1]) + fy * ((1 - fx) * p[cols_] + fx * p[cols_ + 1]);
}

double Heightfield::height(double x, double y) const {
  return h_grid((x - x_min_) * inv_cell_ - 0.5, (y_max_ - y) * inv_cell_ - 0.5);
}

// First parameter s in [0, s_end] where the ray z0 + dz s (grid direction (bx, by) from the patch-local point
// (u0, v0)) meets the bilinear patch with corners h00 (u=0, v=0), h01 (u=1), h10 (v=1), h11: along the ray the
// patch height is a quadratic in s, so the crossing is solved exactly. Returns false if the ray stays above.
bool Heightfield::hit_patch(int64_t i, int64_t j, double u0, double v0, double bx, double by, double z0, double dz,
                            double s_end, double& s_hit) const {
  const float* p = &h_[i * cols_ + j];
  const double h00 = p[0], h01 = p[1], h10 = p[cols_], h11 = p[cols_ + 1];
  const double P = h01 - h00, Q = h10 - h00, E = h00 - h01 - h10 + h11;
  const double f0 = z0 - (h00 + P * u0 + Q * v0 + E * u0 * v0);
  if (f0 <= 0.0) {
    s_hit = 0.0;
    return true;
  }
  const double f1 = dz - (P * bx + Q * by + E * (u0 * by + v0 * bx));
  const double f2 = -E * bx * by;
  // f(s) = f0 + f1 s + f2 s^2 with f0 > 0: the first root in (0, s_end]. With both ends above, a concave or
  // linear f (f2 <= 0) or a convex one rising from the start (f1 >= 0) has none: no square root needed.
  const double fe = f0 + s_end * (f1 + f2 * s_end);
  if (fe > 0.0 && (f2 <= 0.0 || f1 >= 0.0)) return false;
  const double disc = f1 * f1 - 4.0 * f2 * f0;
  if (disc < 0.0) return false;  // (a convex f that never reaches 0)
  const double sq = std::sqrt(disc);
  // The smaller positive root in the cancellation-free form (f1 >= 0 here implies f2 < 0).
  double s = f1 < 0.0 ? 2.0 * f0 / (sq - f1) : (f1 + sq) / (-2.0 * f2);
  if (!(s <= s_end)) {
    if (!(fe <= 0.0)) return false;
    s = s_end;  // rounding: f changes sign inside, so the root is at the end
  }
  s_hit = std::max(s, 0.0);
  return true;
}

bool Heightfield::cast_terrain(const double* o, const double* d, double t_lim, double& t_hit, int64_t& pi,
                               int64_t& pj, double& pu, double& pv) const {
  // (Reciprocals once per ray: divisions dominated the per-ray cost.)
  const double ax = (o[0] - x_min_) * inv_cell_ - 0.5, bx = d[0] * inv_cell_;
  const double ay = (y_max_ - o[1]) * inv_cell_ - 0.5, by = -d[1] * inv_cell_;
  const bool mx = std::abs(bx) >= 1e-12, my = std::abs(by) >= 1e-12;
  const Ray ray{ax, ay, bx, by, mx ? 1.0 / bx : 0.0, my ? 1.0 / by : 0.0};
  double t0 = 0.0, t1 = t_lim;
  // The band of heights.
  if (std::abs(d[2]) < kEps) {
    if (o[2] > zmax_ + 1e-4 || o[2] < zmin_ - 1e-4) return false;
  } else {
    // The band is padded a little so that a flat terrain (zmin == zmax) still brackets the hit.
    const double idz = 1.0 / d[2];
    double ta = (zmax_ + 1e-4 - o[2]) * idz, tb = (zmin_ - 1e-4 - o[2]) * idz;
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta);
    t1 = std::min(t1, tb);
  }
  // The grid domain in grid coordinates.
  const double gmax[2] = {static_cast<double>(cols_ - 1), static_cast<double>(rows_ - 1)};
  const double as[2] = {ax, ay}, ibs[2] = {ray.ibx, ray.iby};
  const bool ms[2] = {mx, my};
  for (int k = 0; k < 2; ++k) {
    if (!ms[k]) {
      if (as[k] < 0.0 || as[k] > gmax[k]) return false;
    } else {
      double ta = (0.0 - as[k]) * ibs[k], tb = (gmax[k] - as[k]) * ibs[k];
      if (ta > tb) std::swap(ta, tb);
      t0 = std::max(t0, ta);
      t1 = std::min(t1, tb);
    }
  }
  if (!(t0 < t1)) return false;
  // (A ray starting under the surface passes every block test and stops at its first patch, s = 0.)
  // Three nested 2-D DDAs: coarse blocks, fine blocks, single bilinear patches. A block whose largest height is
  // below the ray over the block is skipped whole. The ray is above the surface at the start of every segment
  // (else an earlier patch reported the crossing), so the test is exact and a nearer rise is never missed; the
  // patches left are solved exactly (hit_patch).
  const int64_t pr = rows_ - 1, pc = cols_ - 1;
  const auto zlow = [&](double ta, double tb) { return std::min(o[2] + d[2] * ta, o[2] + d[2] * tb); };
  return dda(ray, kCoarse, 0, (pr - 1) / kCoarse, 0, (pc - 1) / kCoarse, t0, t1,
             [&](int64_t I, int64_t J, double ta, double tb) {
    if (zlow(ta, tb) > max_coarse_[I * ccols_ + J]) return false;
    const int64_t r = kCoarse / kFine;
    return dda(ray, kFine, I * r, std::min((I + 1) * r, frows_) - 1, J * r, std::min((J + 1) * r, fcols_) - 1, ta, tb,
               [&](int64_t fi, int64_t fj, double fa, double fb) {
      if (zlow(fa, fb) > max_fine_[fi * fcols_ + fj]) return false;
      return dda(ray, 1, fi * kFine, std::min((fi + 1) * kFine, pr) - 1, fj * kFine, std::min((fj + 1) * kFine, pc) - 1,
                 fa, fb, [&](int64_t i, int64_t j, double pa, double pb) {
        const float* p = &h_[i * cols_ + j];
        const double za = o[2] + d[2] * pa;
        if (std::min(za, o[2] + d[2] * pb) > std::max(std::max(p[0], p[1]), std::max(p[cols_], p[cols_ + 1])))
          return false;
        double s = 0.0;
        const double u0 = ax + bx * pa - static_cast<double>(j), v0 = ay + by * pa - static_cast<double>(i);
        if (!hit_patch(i, j, u0, v0, bx, by, za, d[2], pb - pa, s)) return false;
        t_hit = pa + s;
        pi = i;
        pj = j;
        pu = std::clamp(u0 + bx * s, 0.0, 1.0);
        pv = std::clamp(v0 + by * s, 0.0, 1.0);
        return true;
      });
    });
  });
}

void Heightfield::cast_range(const double* o, const double* d, int64_t begin, int64_t end, double t_max,
                             double* t_out, float* n_out, int32_t* id_out, PatchHit* ph_out) const {
  for (int64_t r = begin; r < end; ++r) {
    const double* orr = o + 3 * r;
    const double* dr = d + 3 * r;
    double best = t_max, nrm[3] = {0, 0, 1}, tmp[3] = {0, 0, 0};
    int32_t id = -1;
    for (size_t k = 0; k < cyl_.size(); ++k) {
      if (!may_hit(cyl_bound_[k].data(), orr, dr)) continue;
      const Cylinder& c = cyl_[k];
      const double t = hit_cylinder(c, orr, dr, tmp);
      if (t < best) {
        best = t;
        id = c.id;
        std::copy(tmp, tmp + 3, nrm);
      }
    }
    for (size_t k = 0; k < box_.size(); ++k) {
      if (!may_hit(box_bound_[k].data(), orr, dr)) continue;
      const Box& b = box_[k];
      const double t = hit_box(b, orr, dr, tmp);
      if (t < best) {
        best = t;
        id = b.id;
        std::copy(tmp, tmp + 3, nrm);
      }
    }
    double th = 0.0, fx = 0.0, fy = 0.0;
    int64_t i = 0, j = 0;
    if (cast_terrain(orr, dr, best, th, i, j, fx, fy)) {
      best = th;
      id = 0;
      if (ph_out != nullptr) ph_out[r] = PatchHit{i, j, fx, fy};
      if (n_out == nullptr) {  // depth only
        t_out[r] = best;
        id_out[r] = id;
        continue;
      }
      // Analytic gradient of the bilinear patch holding the hit.
      if (k_ > 0) {  // render() looks the fields up here next: start fetching the patch's cache lines now
        const float* q = &fields_[(i * cols_ + j) * k_];
        GM_PREFETCH(q);
        GM_PREFETCH(q + 2 * k_ - 1);
        GM_PREFETCH(q + cols_ * k_);
        GM_PREFETCH(q + (cols_ + 2) * k_ - 1);
      }
      const float* p = &h_[i * cols_ + j];
      const double dgx = (1 - fy) * (p[1] - p[0]) + fy * (p[cols_ + 1] - p[cols_]);
      const double dgy = (1 - fx) * (p[cols_] - p[0]) + fx * (p[cols_ + 1] - p[1]);
      const double dhdx = dgx * inv_cell_, dhdy = -dgy * inv_cell_;
      nrm[0] = -dhdx;
      nrm[1] = -dhdy;
      nrm[2] = 1.0;
    }
    if (id < 0) {
      t_out[r] = std::numeric_limits<double>::quiet_NaN();
      if (n_out != nullptr) n_out[3 * r] = n_out[3 * r + 1] = n_out[3 * r + 2] = 0.0f;
    } else if (n_out == nullptr) {
      t_out[r] = best;
    } else {
      const double inn = 1.0 / std::sqrt(dot3(nrm, nrm));
      t_out[r] = best;
      for (int c = 0; c < 3; ++c) n_out[3 * r + c] = static_cast<float>(nrm[c] * inn);
    }
    id_out[r] = id;
  }
}

void Heightfield::cast(const double* o, const double* d, int64_t n, double t_max, double* t_out, float* n_out,
                       int32_t* id_out, int n_threads) const {
  parallel_for(n, n_threads,
               [&](int64_t b, int64_t e) { cast_range(o, d, b, e, t_max, t_out, n_out, id_out); });
}

void Heightfield::set_fields(const float* fields, int64_t k, const uint8_t* label) {
  if (k < 1) throw std::invalid_argument("fields: need at least one");
  // Stored interleaved, (rows, cols, k): a hit's bilinear lookup of all k fields touches two cache lines
  // instead of 2 k scattered ones. Copied straight from the caller's (k, rows, cols) array.
  const int64_t n = rows_ * cols_;
  fields_.reset(static_cast<size_t>(k * n));
  for (int64_t q = 0; q < n; ++q)
    for (int64_t c = 0; c < k; ++c) fields_[q * k + c] = fields[c * n + q];
  label_.reset(static_cast<size_t>(n));
  std::memcpy(label_.data(), label, static_cast<size_t>(n));
  k_ = k;
}

void Heightfield::sample_at(double x, double y, float* out) const {
  const double gx = std::clamp((x - x_min_) * inv_cell_ - 0.5, 0.0, static_cast<double>(cols_ - 1));
  const double gy = std::clamp((y_max_ - y) * inv_cell_ - 0.5, 0.0, static_cast<double>(rows_ - 1));
  const int64_t j = std::clamp<int64_t>(static_cast<int64_t>(gx), 0, cols_ - 2);
  const int64_t i = std::clamp<int64_t>(static_cast<int64_t>(gy), 0, rows_ - 2);
  const double fx = gx - static_cast<double>(j), fy = gy - static_cast<double>(i);
  const float* p00 = &fields_[(i * cols_ + j) * k_];
  const float *p01 = p00 + k_, *p10 = p00 + cols_ * k_, *p11 = p10 + k_;
  for (int64_t c = 0; c < k_; ++c)
    out[c] = static_cast<float>((1 - fy) * ((1 - fx) * p00[c] + fx * p01[c]) + fy * ((1 - fx) * p10[c] + fx * p11[c]));
}

void Heightfield::render_block(const double* origin, const double* R, const double* rays, int64_t m, double t_max,
                               double* t_out, float* n_out, int32_t* id_out, uint8_t* label_out, float* fields_out,
                               bool with_fields) const {
  const float nan = std::numeric_limits<float>::quiet_NaN();
  double o[3 * kBlock], d[3 * kBlock];
  for (int64_t r = 0; r < m; ++r) {
    const double* ray = rays + 3 * r;
    for (int i = 0; i < 3; ++i) {
      o[3 * r + i] = origin[i];
      d[3 * r + i] = R[3 * i] * ray[0] + R[3 * i + 1] * ray[1] + R[3 * i + 2] * ray[2];
    }
  }
  PatchHit ph[kBlock];
  cast_range(o, d, 0, m, t_max, t_out, n_out, id_out, ph);
  const int64_t kk = with_fields ? k_ : 0;
  for (int64_t r = 0; r < m; ++r) {
    float* f = fields_out + r * kk;
    const int32_t id = id_out[r];
    if (id < 0 || kk == 0) {
      for (int64_t c = 0; c < kk; ++c) f[c] = nan;
      label_out[r] = 0;
      continue;
    }
    if (id == 0) {  // straight from the patch the hit was solved in: fields bilinear, label of the nearest cell
      const PatchHit& h = ph[r];
      const double fx = h.u, fy = h.v;
      const float* p00 = &fields_[(h.i * cols_ + h.j) * k_];
      const float *p01 = p00 + k_, *p10 = p00 + cols_ * k_, *p11 = p10 + k_;
      for (int64_t c = 0; c < k_; ++c)
        f[c] = static_cast<float>((1 - fy) * ((1 - fx) * p00[c] + fx * p01[c]) + fy * ((1 - fx) * p10[c] + fx * p11[c]));
      label_out[r] = label_[(h.i + (fy >= 0.5 ? 1 : 0)) * cols_ + h.j + (fx >= 0.5 ? 1 : 0)];
    } else {
      const double* dr = d + 3 * r;
      const double x = origin[0] + t_out[r] * dr[0], y = origin[1] + t_out[r] * dr[1],
                   z = origin[2] + t_out[r] * dr[2];
      double tx = 0.0, ty = 0.0;
      obstacle_texture_xy(x, y, z, tx, ty);
      sample_at(tx, ty, f);
      apply_obstacle_look(id, z, label_out[r], f);
      const size_t uid = static_cast<size_t>(id);
      if (uid < obstacle_pattern_.size() && obstacle_pattern_[uid] == kPatternFacade && uid < box_of_id_.size() &&
          box_of_id_[uid] >= 0 && k_ > kAlbedo) {
        const Box& b = box_[static_cast<size_t>(box_of_id_[uid])];
        const double w[3] = {x - b.centre[0], y - b.centre[1], z - b.centre[2]};
        double loc[3];
        for (int i = 0; i < 3; ++i) loc[i] = b.R[0 * 3 + i] * w[0] + b.R[1 * 3 + i] * w[1] + b.R[2 * 3 + i] * w[2];
        // the face hit: along the box's y faces u runs along x, on its x faces along y (roof: along x)
        const bool x_face = std::abs(loc[0]) / b.half[0] > std::abs(loc[1]) / b.half[1];
        const double u = x_face ? loc[1] + b.half[1] + 2.0 * b.half[0] : loc[0] + b.half[0];
        f[kAlbedo] = static_cast<float>(facade_albedo(u, loc[2] + b.half[2], id));
      }
    }
  }
}

void Heightfield::set_obstacle_looks(std::vector<uint8_t> material, std::vector<float> temperature_degc,
                                     std::vector<uint8_t> pattern) {
  if (material.size() != temperature_degc.size())
    throw std::invalid_argument("obstacle looks: material and temperature_degc differ in length");
  if (!pattern.empty() && pattern.size() != material.size())
    throw std::invalid_argument("obstacle looks: pattern and material differ in length");
  obstacle_material_ = std::move(material);
  obstacle_degc_ = std::move(temperature_degc);
  obstacle_pattern_ = std::move(pattern);
}

void Heightfield::apply_obstacle_look(int32_t id, double z, uint8_t& label, float* f) const {
  const bool known = id >= 0 && static_cast<size_t>(id) < obstacle_material_.size();
  label = known ? obstacle_material_[static_cast<size_t>(id)] : 0;
  if (k_ <= kAlbedo) return;
  const float texture_albedo = f[kAlbedo];
  f[kMix1] = f[kMix2] = kObstacleMix;
  f[kAlbedo] = obstacle_albedo(texture_albedo);
  if (k_ > kTemperature)
    f[kTemperature] = obstacle_temperature(known ? obstacle_degc_[static_cast<size_t>(id)] : 0.0f, texture_albedo,
                                           static_cast<float>(z));
}

void Heightfield::render(const double* origin, const double* R, const double* rays, int64_t n, double t_max,
                         double* t_out, float* n_out, int32_t* id_out, uint8_t* label_out, float* fields_out,
                         int n_threads, bool with_fields) const {
  const int64_t kk = with_fields ? k_ : 0;
  parallel_for(n, n_threads, [&](int64_t b, int64_t e) {
    for (int64_t s = b; s < e; s += kBlock)
      render_block(origin, R, rays + 3 * s, std::min(kBlock, e - s), t_max, t_out + s, n_out + 3 * s, id_out + s,
                   label_out + s, fields_out + s * kk, with_fields);
  });
}

void Heightfield::render_depth(const double* origin, const double* R, const double* rays, int64_t n, double t_max,
                               double* t_out, int n_threads) const {
  parallel_for(n, n_threads, [&](int64_t b, int64_t e) {
    double o[3 * kBlock], d[3 * kBlock];
    int32_t id[kBlock];
    for (int64_t s = b; s < e; s += kBlock) {
      const int64_t m = std::min(kBlock, e - s);
      for (int64_t r = 0; r < m; ++r) {
        const double* ray = rays + 3 * (s + r);
        for (int i = 0; i < 3; ++i) {
          o[3 * r + i] = origin[i];
          d[3 * r + i] = R[3 * i] * ray[0] + R[3 * i + 1] * ray[1] + R[3 * i + 2] * ray[2];
        }
      }
      cast_range(o, d, 0, m, t_max, t_out + s, nullptr, id);
    }
  });
}

Shading::Shading(std::vector<float> table_, int64_t n_mat_, int64_t c_, const double* sun_, double ambient_,
                 double exposure_, std::vector<float> lut_, std::vector<float> sky_)
    : table(std::move(table_)), n_mat(n_mat_), c(c_), sun{sun_[0], sun_[1], sun_[2]}, ambient(ambient_),
      exposure(exposure_), lut(std::move(lut_)), sky(std::move(sky_)) {
  if (n_mat < 1 || c < 1 || static_cast<int64_t>(table.size()) != n_mat * 3 * c)
    throw std::invalid_argument("shading: table must have shape (M >= 1, 3, C >= 1)");
  if (static_cast<int64_t>(sky.size()) != c) throw std::invalid_argument("shading: sky must have C entries");
  if (lut.empty()) throw std::invalid_argument("shading: the tone curve needs at least one entry");
}

namespace {
// One camera pixel's colour (see shade_rgb in raycast.hpp).
inline void shade_one(const Shading& s, uint8_t label, const float* f, const float* nr, int32_t id,
                      const float* noise, uint8_t* out) {
  const int64_t c = s.c, n_lut = static_cast<int64_t>(s.lut.size());
  for (int64_t ch = 0; ch < c; ++ch) {
    double lin;
    if (id < 0) {
      lin = s.sky[ch];
    } else {
      const int64_t m = std::min<int64_t>(label, s.n_mat - 1);
      const double m1 = std::clamp(std::isfinite(f[kMix1]) ? f[kMix1] : 0.0f, 0.0f, 1.0f);
      const double m2 = std::clamp(std::isfinite(f[kMix2]) ? f[kMix2] : 0.0f, 0.0f, 1.0f);
      const double alb = std::isfinite(f[kAlbedo]) ? f[kAlbedo] : 0.0;
      const float* T = s.table.data() + m * 3 * c;
      const double ndl = std::max(0.0, nr[0] * s.sun[0] + nr[1] * s.sun[1] + nr[2] * s.sun[2]);
      lin = (T[ch] + m1 * T[c + ch] + m2 * T[2 * c + ch]) * alb * (s.ambient + (1.0 - s.ambient) * ndl) * s.exposure;
    }
    const int64_t idx = std::clamp<int64_t>(static_cast<int64_t>(lin * static_cast<double>(n_lut - 1)), 0, n_lut - 1);
    const double v = s.lut[idx] + noise[ch] + 0.5;
    out[ch] = static_cast<uint8_t>(std::clamp(v, 0.0, 255.0));
  }
}
}  // namespace

void Heightfield::render_rgb(const double* origin, const double* R, const double* rays, int64_t n, double t_max,
                             const Shading& shading, const float* noise, uint8_t* out, int n_threads) const {
  if (k_ <= kAlbedo) throw std::invalid_argument("render_rgb needs the fields attached (K >= 4)");
  const int64_t c = shading.c;
  parallel_for(n, n_threads, [&](int64_t b, int64_t e) {
    double t[kBlock];
    float nrm[3 * kBlock];
    int32_t id[kBlock];
    uint8_t label[kBlock];
    std::vector<float> fields(static_cast<size_t>(kBlock * k_));
    for (int64_t s = b; s < e; s += kBlock) {
      const int64_t m = std::min(kBlock, e - s);
      render_block(origin, R, rays + 3 * s, m, t_max, t, nrm, id, label, fields.data(), true);
      for (int64_t r = 0; r < m; ++r)
        shade_one(shading, label[r], fields.data() + r * k_, nrm + 3 * r, id[r], noise + (s + r) * c,
                  out + (s + r) * c);
    }
  });
}

void shade_rgb(const Shading& shading, const uint8_t* label, const float* fields, int64_t k, const float* normals,
               const int32_t* ids, int64_t n, const float* noise, uint8_t* out, int n_threads) {
  const int64_t c = shading.c;
  parallel_for(n, n_threads, [&](int64_t b, int64_t e) {
    for (int64_t r = b; r < e; ++r)
      shade_one(shading, label[r], fields + r * k, normals + 3 * r, ids[r], noise + r * c, out + r * c);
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
