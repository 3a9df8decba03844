// Windowed stereo bundle adjustment (groundmap.odometry.window): Levenberg-Marquardt over the free keyframe poses
// and the points, the points eliminated by the Schur complement. The same algorithm, step for step, as the numpy
// fallback in window.py (_Problem.solve); see that module for the conventions. Plain loops over observations:
// the per-observation 3x6 / 3x3 Jacobians and the per-point 3x3 blocks live in registers, which is what numpy
// cannot do (its version spends most of its time on temporaries of (n,) arrays).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

namespace py = pybind11;

namespace {

constexpr double kSqrt2 = 1.4142135623730951;
constexpr double kMinZ = 1e-6;  // = window._MIN_Z_M

struct Problem {
  double fx, fy, cx, cy, fb;
  int64_t n_cams, n_fixed, n_pts, n_obs;
  const int64_t* cam;
  const int64_t* pt;
  const double* ul;
  const double* ur;
  const double* vm;
  std::vector<int64_t> start, order;  // observations of each point (CSR)
  int64_t max_obs_per_point = 0;
};

// poses: n_cams x 12 (R row-major, then t): camera_from_world
void residuals(const Problem& p, const double* pose, const double* X, double* r, uint8_t* ok, double* norm) {
  for (int64_t o = 0; o < p.n_obs; ++o) {
    const double* T = pose + 12 * p.cam[o];
    const double* x = X + 3 * p.pt[o];
    const double xc = T[0] * x[0] + T[1] * x[1] + T[2] * x[2] + T[9];
    const double yc = T[3] * x[0] + T[4] * x[1] + T[5] * x[2] + T[10];
    const double zc = T[6] * x[0] + T[7] * x[1] + T[8] * x[2] + T[11];
    const bool good = zc > kMinZ;
    const double iz = good ? 1.0 / zc : 1.0;
    const double u = p.fx * xc * iz + p.cx;
    double* ro = r + 3 * o;
    ro[0] = u - p.ul[o];
    ro[1] = u - p.fb * iz - p.ur[o];
    ro[2] = kSqrt2 * (p.fy * yc * iz + p.cy - p.vm[o]);
    ok[o] = good ? 1 : 0;
    norm[o] = std::sqrt(ro[0] * ro[0] + ro[1] * ro[1] + ro[2] * ro[2]);
  }
}

// Huber cost over the valid observations; weights (0 for invalid) when w is not null
double robust(const std::vector<double>& norm, const std::vector<uint8_t>& valid, double huber, double* w) {
  double cost = 0.0;
  for (size_t o = 0; o < norm.size(); ++o) {
    const double n = norm[o];
    const bool quad = n <= huber;
    if (valid[o]) cost += quad ? 0.5 * n * n : huber * (n - 0.5 * huber);
    if (w) w[o] = valid[o] ? (quad ? 1.0 : huber / std::max(n, 1e-12)) : 0.0;
  }
  return cost;
}

// Solve A x = b in place (A: n x n row-major, destroyed), Gaussian elimination with partial pivoting
bool solve_dense(std::vector<double>& A, std::vector<double>& b, int64_t n) {
  for (int64_t k = 0; k < n; ++k) {
    int64_t piv = k;
    double best = std::abs(A[k * n + k]);
    for (int64_t i = k + 1; i < n; ++i)
      if (std::abs(A[i * n + k]) > best) best = std::abs(A[i * n + k]), piv = i;
    if (!(best > 0.0) || !std::isfinite(best)) return false;
    if (piv != k) {
      for (int64_t j = 0; j < n; ++j) std::swap(A[k * n + j], A[piv * n + j]);
      std::swap(b[k], b[piv]);
    }
    const double inv = 1.0 / A[k * n + k];
    for (int64_t i = k + 1; i < n; ++i) {
      const double f = A[i * n + k] * inv;
      if (f == 0.0) continue;
      for (int64_t j = k; j < n; ++j) A[i * n + j] -= f * A[k * n + j];
      b[i] -= f * b[k];
    }
  }
  for (int64_t k = n - 1; k >= 0; --k) {
    double s = b[k];
    for (int64_t j = k + 1; j < n; ++j) s -= A[k * n + j] * b[j];
    b[k] = s / A[k * n + k];
  }
  return true;
}

struct System {
  std::vector<double> Hpp, gp, Hcc, gc, Hcp;  // Hpp: 6 per point (00 01 02 11 12 22); Hcp: 18 per observation
};

void build(const Problem& p, const double* pose, const double* X, const std::vector<double>& r,
           const std::vector<double>& w, System& s) {
  const int64_t nf = p.n_fixed, nc = p.n_cams - nf, m = 6 * nc;
  s.Hpp.assign(6 * p.n_pts, 0.0);
  s.gp.assign(3 * p.n_pts, 0.0);
  s.Hcc.assign(m * m, 0.0);
  s.gc.assign(m, 0.0);
  s.Hcp.assign(18 * p.n_obs, 0.0);
  double acc_H[36] = {0}, acc_g[6] = {0};
  int64_t acc_cam = -1;
  auto flush = [&]() {
    if (acc_cam < 0) return;
    const int64_t k = acc_cam - nf;
    for (int i = 0; i < 6; ++i) {
      for (int j = 0; j < 6; ++j) s.Hcc[(6 * k + i) * m + 6 * k + j] += acc_H[6 * i + j];
      s.gc[6 * k + i] += acc_g[i];
    }
    std::fill(acc_H, acc_H + 36, 0.0);
    std::fill(acc_g, acc_g + 6, 0.0);
  };
  for (int64_t o = 0; o < p.n_obs; ++o) {
    const double wo = w[o];
    if (wo == 0.0) continue;
    const int64_t c = p.cam[o];
    const double* T = pose + 12 * c;
    const double* x = X + 3 * p.pt[o];
    const double xc = T[0] * x[0] + T[1] * x[1] + T[2] * x[2] + T[9];
    const double yc = T[3] * x[0] + T[4] * x[1] + T[5] * x[2] + T[10];
    const double zc = T[6] * x[0] + T[7] * x[1] + T[8] * x[2] + T[11];
    const double iz = 1.0 / zc;  // w > 0 only for observations in front of their camera
    const double au = p.fx * iz, c0 = -p.fx * xc * iz * iz, c1 = c0 + p.fb * iz * iz;
    const double b2 = kSqrt2 * p.fy * iz, c2 = -kSqrt2 * p.fy * yc * iz * iz;
    const double abc[3][3] = {{au, 0.0, c0}, {au, 0.0, c1}, {0.0, b2, c2}};
    const double* ro = &r[3 * o];
    double Jp[3][3], Jc[3][6];
    for (int q = 0; q < 3; ++q) {
      const double a = abc[q][0], b = abc[q][1], cc = abc[q][2];
      for (int j = 0; j < 3; ++j) Jp[q][j] = a * T[j] + b * T[3 + j] + cc * T[6 + j];
      Jc[q][0] = cc * yc - b * zc;
      Jc[q][1] = a * zc - cc * xc;
      Jc[q][2] = b * xc - a * yc;
      Jc[q][3] = a;
      Jc[q][4] = b;
      Jc[q][5] = cc;
    }
    double* H = &s.Hpp[6 * p.pt[o]];
    double* g = &s.gp[3 * p.pt[o]];
    for (int q = 0; q < 3; ++q) {
      const double* J = Jp[q];
      const double wr = wo * ro[q];
      H[0] += wo * J[0] * J[0];
      H[1] += wo * J[0] * J[1];
      H[2] += wo * J[0] * J[2];
      H[3] += wo * J[1] * J[1];
      H[4] += wo * J[1] * J[2];
      H[5] += wo * J[2] * J[2];
      g[0] += wr * J[0];
      g[1] += wr * J[1];
      g[2] += wr * J[2];
    }
    if (c < nf) continue;
    if (c != acc_cam) {  // observations come grouped by camera: accumulate its block locally, flush on change
      flush();
      acc_cam = c;
    }
    double* Hx = &s.Hcp[18 * o];
    for (int q = 0; q < 3; ++q) {
      const double wr = wo * ro[q];
      const double* J = Jc[q];
      for (int i = 0; i < 6; ++i) {
        const double wJ = wo * J[i];
        acc_g[i] += wr * J[i];
        for (int j = 0; j < 6; ++j) acc_H[6 * i + j] += wJ * J[j];
        for (int j = 0; j < 3; ++j) Hx[3 * i + j] += wJ * Jp[q][j];
      }
    }
  }
  flush();
}

// Schur-complement solve of the damped system; false when singular
bool solve_damped(const Problem& p, const System& s, double lam, std::vector<double>& dcam, std::vector<double>& dX,
                  std::vector<double>& inv) {
  const int64_t nf = p.n_fixed, nc = p.n_cams - nf, m = 6 * nc;
  inv.assign(9 * p.n_pts, 0.0);
  for (int64_t q = 0; q < p.n_pts; ++q) {
    const double* H = &s.Hpp[6 * q];
    const double a00 = H[0] * (1 + lam) + 1e-12, a11 = H[3] * (1 + lam) + 1e-12, a22 = H[5] * (1 + lam) + 1e-12;
    const double a01 = H[1], a02 = H[2], a12 = H[4];
    const double c00 = a11 * a22 - a12 * a12, c01 = a02 * a12 - a01 * a22, c02 = a01 * a12 - a02 * a11;
    const double det = a00 * c00 + a01 * c01 + a02 * c02;
    if (!(std::isfinite(det) && det > 1e-30 * std::max(a00 * a11 * a22, 1e-300))) continue;  // inverse 0
    const double id = 1.0 / det;
    double* I = &inv[9 * q];
    I[0] = c00 * id, I[1] = c01 * id, I[2] = c02 * id;
    I[4] = (a00 * a22 - a02 * a02) * id;
    I[5] = (a01 * a02 - a00 * a12) * id;
    I[8] = (a00 * a11 - a01 * a01) * id;
    I[3] = I[1], I[6] = I[2], I[7] = I[5];
  }
  std::vector<double> S(s.Hcc), g(s.gc);
  for (int64_t i = 0; i < m; ++i) S[i * m + i] += lam * s.Hcc[i * m + i] + 1e-12;
  std::vector<double> M(18 * p.max_obs_per_point);
  for (int64_t q = 0; q < p.n_pts; ++q) {
    const double* I = &inv[9 * q];
    const double* gq = &s.gp[3 * q];
    const int64_t b0 = p.start[q], b1 = p.start[q + 1];
    for (int64_t a = b0; a < b1; ++a) {
      const int64_t o = p.order[a];
      if (p.cam[o] < nf) continue;
      const double* Hx = &s.Hcp[18 * o];
      double* Ma = &M[18 * (a - b0)];
      for (int i = 0; i < 6; ++i)
        for (int j = 0; j < 3; ++j)
          Ma[3 * i + j] = Hx[3 * i] * I[j] + Hx[3 * i + 1] * I[3 + j] + Hx[3 * i + 2] * I[6 + j];
      const int64_t ka = p.cam[o] - nf;
      for (int i = 0; i < 6; ++i) g[6 * ka + i] -= Ma[3 * i] * gq[0] + Ma[3 * i + 1] * gq[1] + Ma[3 * i + 2] * gq[2];
      // pairs (a, b >= a) of this point's observations: S_ab -= M_a Hcp_b^T, and its transpose into S_ba
      for (int64_t b = a; b < b1; ++b) {
        const int64_t ob = p.order[b];
        if (p.cam[ob] < nf) continue;
        const int64_t kb = p.cam[ob] - nf;
        const double* Hb = &s.Hcp[18 * ob];
        double blk[36];
        for (int i = 0; i < 6; ++i)
          for (int j = 0; j < 6; ++j)
            blk[6 * i + j] = Ma[3 * i] * Hb[3 * j] + Ma[3 * i + 1] * Hb[3 * j + 1] + Ma[3 * i + 2] * Hb[3 * j + 2];
        double* Sab = &S[(6 * ka) * m + 6 * kb];
        for (int i = 0; i < 6; ++i)
          for (int j = 0; j < 6; ++j) Sab[i * m + j] -= blk[6 * i + j];
        if (b == a) continue;
        double* Sba = &S[(6 * kb) * m + 6 * ka];
        for (int i = 0; i < 6; ++i)
          for (int j = 0; j < 6; ++j) Sba[j * m + i] -= blk[6 * i + j];
      }
    }
  }
  if (!solve_dense(S, g, m)) return false;
  dcam.resize(m);
  for (int64_t i = 0; i < m; ++i) {
    dcam[i] = -g[i];
    if (!std::isfinite(dcam[i])) return false;
  }
  dX.assign(3 * p.n_pts, 0.0);
  for (int64_t q = 0; q < p.n_pts; ++q) {
    double rhs[3] = {s.gp[3 * q], s.gp[3 * q + 1], s.gp[3 * q + 2]};
    for (int64_t a = p.start[q]; a < p.start[q + 1]; ++a) {
      const int64_t o = p.order[a];
      if (p.cam[o] < nf) continue;
      const double* Hx = &s.Hcp[18 * o];
      const double* d = &dcam[6 * (p.cam[o] - nf)];
      for (int j = 0; j < 3; ++j)
        for (int i = 0; i < 6; ++i) rhs[j] += Hx[3 * i + j] * d[i];
    }
    const double* I = &inv[9 * q];
    for (int i = 0; i < 3; ++i) dX[3 * q + i] = -(I[3 * i] * rhs[0] + I[3 * i + 1] * rhs[1] + I[3 * i + 2] * rhs[2]);
  }
  return true;
}

// T <- exp(xi) T for every free pose, xi = (omega, v); Rodrigues' formula
void update_poses(const Problem& p, const std::vector<double>& pose, const std::vector<double>& dcam,
                  std::vector<double>& out) {
  out = pose;
  for (int64_t c = p.n_fixed; c < p.n_cams; ++c) {
    const double* xi = &dcam[6 * (c - p.n_fixed)];
    const double th = std::sqrt(xi[0] * xi[0] + xi[1] * xi[1] + xi[2] * xi[2]);
    double R[9];
    if (th < 1e-300) {
      const double I[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
      std::memcpy(R, I, sizeof R);
    } else {
      const double kx = xi[0] / th, ky = xi[1] / th, kz = xi[2] / th, cs = std::cos(th), sn = std::sin(th),
                   v = 1 - cs;
      const double Rr[9] = {cs + kx * kx * v,      kx * ky * v - kz * sn, kx * kz * v + ky * sn,
                            ky * kx * v + kz * sn, cs + ky * ky * v,      ky * kz * v - kx * sn,
                            kz * kx * v - ky * sn, kz * ky * v + kx * sn, cs + kz * kz * v};
      std::memcpy(R, Rr, sizeof R);
    }
    const double* T = &pose[12 * c];
    double* U = &out[12 * c];
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) U[3 * i + j] = R[3 * i] * T[j] + R[3 * i + 1] * T[3 + j] + R[3 * i + 2] * T[6 + j];
      U[9 + i] = R[3 * i] * T[9] + R[3 * i + 1] * T[10] + R[3 * i + 2] * T[11] + xi[3 + i];
    }
  }
}

using F64 = py::array_t<double, py::array::c_style | py::array::forcecast>;
using I64 = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

py::tuple window_ba_solve(F64 poses, F64 points, I64 cam, I64 pt, F64 ul, F64 ur, F64 vm, int64_t n_fixed,
                          double fx, double fy, double cx, double cy, double fb, double huber, double gate,
                          int64_t iterations, double lambda0) {
  if (poses.ndim() != 3 || poses.shape(1) != 4 || poses.shape(2) != 4)
    throw std::invalid_argument("poses must have shape (n, 4, 4)");
  if (points.ndim() != 2 || points.shape(1) != 3) throw std::invalid_argument("points must have shape (P, 3)");
  const int64_t n = cam.size();
  if (cam.ndim() != 1 || pt.ndim() != 1 || pt.size() != n || ul.size() != n || ur.size() != n || vm.size() != n)
    throw std::invalid_argument("cam, pt, ul, ur, vm must be 1-D arrays of one length");
  Problem p{fx, fy, cx, cy, fb, poses.shape(0), n_fixed, points.shape(0), n,
            cam.data(), pt.data(), ul.data(), ur.data(), vm.data(), {}, {}};
  if (n_fixed < 1 || n_fixed >= p.n_cams) throw std::invalid_argument("n_fixed must be in [1, n_cams)");
  for (int64_t o = 0; o < n; ++o)
    if (p.cam[o] < 0 || p.cam[o] >= p.n_cams || p.pt[o] < 0 || p.pt[o] >= p.n_pts)
      throw std::invalid_argument("observation " + std::to_string(o) + " indexes a camera or point out of range");
  std::vector<double> pose(12 * p.n_cams);
  for (int64_t c = 0; c < p.n_cams; ++c)
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) pose[12 * c + 3 * i + j] = poses.at(c, i, j);
      pose[12 * c + 9 + i] = poses.at(c, i, 3);
    }
  std::vector<double> X(points.data(), points.data() + 3 * p.n_pts);
  int it_done = 0;
  double initial_cost = 0, final_cost = 0, sum_sq = 0;
  int64_t n_valid = 0;
  py::array_t<uint8_t> out_valid(n);
  uint8_t* valid_out = out_valid.mutable_data();
  {
    py::gil_scoped_release release;
    p.start.assign(p.n_pts + 1, 0);
    for (int64_t o = 0; o < n; ++o) ++p.start[p.pt[o] + 1];
    for (int64_t q = 0; q < p.n_pts; ++q) {
      p.max_obs_per_point = std::max(p.max_obs_per_point, p.start[q + 1]);
      p.start[q + 1] += p.start[q];
    }
    p.order.resize(n);
    std::vector<int64_t> fill(p.start.begin(), p.start.end() - 1);
    for (int64_t o = 0; o < n; ++o) p.order[fill[p.pt[o]]++] = o;

    std::vector<double> r(3 * n), norm(n), w(n), nr(3 * n), nnorm(n), dcam, dX, inv, new_pose, new_X;
    std::vector<uint8_t> ok(n), nok(n), valid(n), both(n);
    residuals(p, pose.data(), X.data(), r.data(), ok.data(), norm.data());
    valid = ok;
    double cost = robust(norm, valid, huber, w.data());
    initial_cost = cost;
    double lam = lambda0;
    bool need_system = true;
    System s;
    for (int64_t it = 0; it < iterations; ++it) {
      it_done = static_cast<int>(it + 1);
      if (need_system) {
        if (it > 0) {
          for (int64_t o = 0; o < n; ++o) valid[o] = ok[o] && norm[o] <= gate;
          cost = robust(norm, valid, huber, w.data());
        }
        build(p, pose.data(), X.data(), r, w, s);
        need_system = false;
      }
      if (!solve_damped(p, s, lam, dcam, dX, inv)) break;
      update_poses(p, pose, dcam, new_pose);
      new_X = X;
      for (int64_t i = 0; i < 3 * p.n_pts; ++i) new_X[i] += dX[i];
      residuals(p, new_pose.data(), new_X.data(), nr.data(), nok.data(), nnorm.data());
      bool lost = false;
      for (int64_t o = 0; o < n; ++o) {
        both[o] = valid[o] && nok[o];
        lost = lost || (valid[o] && !nok[o]);
      }
      const double new_cost = robust(nnorm, both, huber, nullptr);
      if (new_cost < cost && !lost) {
        const double old_cost = cost;
        pose.swap(new_pose);
        X.swap(new_X);
        r.swap(nr);
        ok.swap(nok);
        norm.swap(nnorm);
        cost = robust(norm, valid, huber, w.data());
        lam = std::max(lam * 0.1, 1e-12);
        need_system = true;
        double step = 0.0;
        for (double d : dcam) step = std::max(step, std::abs(d));
        if (old_cost - new_cost <= 1e-12 * old_cost || step < 1e-10) break;
      } else {
        lam *= 10.0;
        if (lam > 1e8) break;
      }
    }
    for (int64_t o = 0; o < n; ++o) {
      valid[o] = ok[o] && norm[o] <= gate;
      valid_out[o] = valid[o];
      if (valid[o]) ++n_valid, sum_sq += norm[o] * norm[o];
    }
    final_cost = robust(norm, valid, huber, nullptr);
  }
  py::array_t<double> out_poses({p.n_cams, py::ssize_t{4}, py::ssize_t{4}});
  auto P = out_poses.mutable_unchecked<3>();
  for (int64_t c = 0; c < p.n_cams; ++c) {
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) P(c, i, j) = pose[12 * c + 3 * i + j];
      P(c, i, 3) = pose[12 * c + 9 + i];
    }
    P(c, 3, 0) = P(c, 3, 1) = P(c, 3, 2) = 0.0;
    P(c, 3, 3) = 1.0;
  }
  py::array_t<double> out_X({p.n_pts, py::ssize_t{3}});
  if (p.n_pts) std::memcpy(out_X.mutable_data(), X.data(), X.size() * sizeof(double));
  return py::make_tuple(out_poses, out_X, it_done, initial_cost, final_cost, n_valid, sum_sq, out_valid);
}

}  // namespace

void bind_window_ba(py::module_& m) {
  m.def("window_ba_solve", &window_ba_solve, py::arg("poses"), py::arg("points"), py::arg("cam"), py::arg("pt"),
        py::arg("ul"), py::arg("ur"), py::arg("vm"), py::arg("n_fixed"), py::arg("fx"), py::arg("fy"), py::arg("cx"),
        py::arg("cy"), py::arg("fb"), py::arg("huber"), py::arg("gate"), py::arg("iterations"), py::arg("lambda0"));
}
