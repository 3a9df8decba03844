// Odometry kernels (issue 18, the cost at 1600x1200): the two-view stereo bundle adjustment of
// groundmap.odometry.motion.refine_two_view and the remap maps of groundmap.odometry.stereo._warped_windows.
// Registered from PYBIND11_MODULE by bind_odometry(m). Both do what the numpy code does, step for step: the maps
// bit for bit (the same float32 operations, then OpenCV's own float -> fixed-point conversion of cv2.remap), the
// adjustment to rounding (sums in another order). Single-threaded: a frame's work is ~1 ms here, below what
// starting threads is worth; the GIL is released so the pipeline's other stages run meanwhile.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <thread>
#include <stdexcept>
#include <vector>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

namespace py = pybind11;

namespace {

using F64 = py::array_t<double, py::array::c_style | py::array::forcecast>;
using F32 = py::array_t<float, py::array::c_style | py::array::forcecast>;

// OpenCV's cvRound(float) on x86 (cvtss2si: round half to even; INT_MIN for NaN and out of range), so the fixed-
// point maps equal the ones cv2.remap derives from float maps itself.
inline int round_like_opencv(float v) {
#if defined(__SSE2__)
  return _mm_cvtss_si32(_mm_set_ss(v));
#else
  if (!(std::fabs(v) < 2147483520.0f)) return std::numeric_limits<int>::min();
  return static_cast<int>(std::nearbyint(v));
#endif
}

inline int16_t saturate_short(int v) {
  return static_cast<int16_t>(std::min(std::max(v, -32768), 32767));
}

// The fixed-point maps (CV_16SC2 xy, CV_16UC1 interpolation index) of the tile mosaic: pixel (r * tile + gy,
// p * tile + gx) of tile k = r * per_row + p samples source (base[k, 0] + grid[0, gy, gx], base[k, 1] + grid[1])
// / (base[k, 2] + grid[2]) -- the float32 arithmetic _warped_windows did in numpy, then cv2.remap's conversion
// (INTER_BITS 5: 32 sub-pixel steps per axis).
py::tuple warp_window_maps(F32 base, F32 grid, int rows, int per_row) {
  if (base.ndim() != 2 || base.shape(1) != 3) throw std::invalid_argument("base must have shape (M, 3)");
  if (grid.ndim() != 3 || grid.shape(0) != 3 || grid.shape(1) != grid.shape(2))
    throw std::invalid_argument("grid must have shape (3, tile, tile)");
  if (rows < 0 || per_row < 0 || base.shape(0) < static_cast<py::ssize_t>(rows) * per_row)
    throw std::invalid_argument("base must hold rows * per_row tiles");
  const int tile = static_cast<int>(grid.shape(1));
  const py::ssize_t H = static_cast<py::ssize_t>(rows) * tile, W = static_cast<py::ssize_t>(per_row) * tile;
  py::array_t<int16_t> xy({H, W, py::ssize_t{2}});
  py::array_t<uint16_t> a({H, W});
  const float* b = base.data();
  const float* g = grid.data();
  int16_t* pxy = xy.mutable_data();
  uint16_t* pa = a.mutable_data();
  {
    py::gil_scoped_release release;
    const int tt = tile * tile;
    // one image row at a time: the map values first (a plain loop the compiler vectorises: the divisions are
    // most of the cost), then the rounding and packing
    std::vector<float> mx(static_cast<size_t>(W)), my(static_cast<size_t>(W));
    for (int r = 0; r < rows; ++r)
      for (int gy = 0; gy < tile; ++gy) {
        const py::ssize_t row = static_cast<py::ssize_t>(r) * tile + gy;
        int16_t* oxy = pxy + row * W * 2;
        uint16_t* oa = pa + row * W;
        for (int p = 0; p < per_row; ++p) {
          const float* bk = b + (static_cast<py::ssize_t>(r) * per_row + p) * 3;
          const float* g0 = g + gy * tile;
          const float* g1 = g0 + tt;
          const float* g2 = g0 + 2 * tt;
          float* ox = mx.data() + static_cast<py::ssize_t>(p) * tile;
          float* oy = my.data() + static_cast<py::ssize_t>(p) * tile;
          for (int gx = 0; gx < tile; ++gx) {
            const float den = bk[2] + g2[gx];
            ox[gx] = (bk[0] + g0[gx]) / den;
            oy[gx] = (bk[1] + g1[gx]) / den;
          }
        }
        py::ssize_t c0 = 0;
#if defined(__SSE2__)
        // four at a time: cvtps2dq rounds as cvtss2si does (the MXCSR mode, 0x80000000 when out of range)
        const __m128 k32 = _mm_set1_ps(32.0f);
        for (; c0 + 4 <= W; c0 += 4) {
          alignas(16) int sx4[4], sy4[4];
          _mm_store_si128(reinterpret_cast<__m128i*>(sx4), _mm_cvtps_epi32(_mm_mul_ps(_mm_loadu_ps(&mx[c0]), k32)));
          _mm_store_si128(reinterpret_cast<__m128i*>(sy4), _mm_cvtps_epi32(_mm_mul_ps(_mm_loadu_ps(&my[c0]), k32)));
          for (int l = 0; l < 4; ++l) {
            const py::ssize_t c = c0 + l;
            oxy[2 * c] = saturate_short(sx4[l] >> 5);
            oxy[2 * c + 1] = saturate_short(sy4[l] >> 5);
            oa[c] = static_cast<uint16_t>((sy4[l] & 31) * 32 + (sx4[l] & 31));
          }
        }
#endif
        for (py::ssize_t c = c0; c < W; ++c) {
          const int sx = round_like_opencv(mx[c] * 32.0f), sy = round_like_opencv(my[c] * 32.0f);
          oxy[2 * c] = saturate_short(sx >> 5);
          oxy[2 * c + 1] = saturate_short(sy >> 5);
          oa[c] = static_cast<uint16_t>((sy & 31) * 32 + (sx & 31));
        }
      }
  }
  return py::make_tuple(xy, a);
}

// cv2.Rodrigues of a rotation vector (the same formula).
void so3_exp(const double w[3], double R[9]) {
  const double theta = std::sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
  if (theta < std::numeric_limits<double>::epsilon()) {
    for (int i = 0; i < 9; ++i) R[i] = (i % 4 == 0) ? 1.0 : 0.0;
    return;
  }
  const double c = std::cos(theta), s = std::sin(theta), c1 = 1.0 - c;
  const double x = w[0] / theta, y = w[1] / theta, z = w[2] / theta;
  R[0] = c + c1 * x * x;     R[1] = c1 * x * y - s * z; R[2] = c1 * x * z + s * y;
  R[3] = c1 * x * y + s * z; R[4] = c + c1 * y * y;     R[5] = c1 * y * z - s * x;
  R[6] = c1 * x * z - s * y; R[7] = c1 * y * z + s * x; R[8] = c + c1 * z * z;
}

// Solve the 6x6 system A x = b (Gaussian elimination, partial pivoting, as LAPACK's dgesv); false if singular.
bool solve6(double A[36], double b[6], double x[6]) {
  for (int k = 0; k < 6; ++k) {
    int p = k;
    for (int i = k + 1; i < 6; ++i)
      if (std::fabs(A[i * 6 + k]) > std::fabs(A[p * 6 + k])) p = i;
    if (A[p * 6 + k] == 0.0) return false;
    if (p != k) {
      for (int j = 0; j < 6; ++j) std::swap(A[k * 6 + j], A[p * 6 + j]);
      std::swap(b[k], b[p]);
    }
    for (int i = k + 1; i < 6; ++i) {
      const double f = A[i * 6 + k] / A[k * 6 + k];
      for (int j = k; j < 6; ++j) A[i * 6 + j] -= f * A[k * 6 + j];
      b[i] -= f * b[k];
    }
  }
  for (int i = 5; i >= 0; --i) {
    double s = b[i];
    for (int j = i + 1; j < 6; ++j) s -= A[i * 6 + j] * x[j];
    x[i] = s / A[i * 6 + i];
  }
  for (int i = 0; i < 6; ++i)
    if (!std::isfinite(x[i])) return false;
  return true;
}

inline double huber_weight(double r, double h) {
  const double a = std::fabs(r);
  return a <= h ? 1.0 : h / std::max(a, 1e-12);
}

// refine_two_view (groundmap/odometry/motion.py) per point in one pass: residuals of the 8 image rows, Huber
// weights, the point block, its adjugate inverse, the motion coupling and the Schur complement; one 6x6 solve
// per iteration, then the points' back-substitution.
py::tuple two_view_ba(F64 T0, F64 X0, F64 key_left, F64 key_right, F64 cur_left, F64 cur_right, double fx, double fy,
                      double cx, double cy, double baseline_m, double huber_px, int iterations, double doffs_px) {
  if (T0.ndim() != 2 || T0.shape(0) != 4 || T0.shape(1) != 4) throw std::invalid_argument("T0 must be (4, 4)");
  if (X0.ndim() != 2 || X0.shape(1) != 3) throw std::invalid_argument("X0 must be (N, 3)");
  const py::ssize_t n = X0.shape(0);
  for (const F64* uv : {&key_left, &key_right, &cur_left, &cur_right})
    if (uv->ndim() != 2 || uv->shape(0) != n || uv->shape(1) != 2)
      throw std::invalid_argument("pixel arrays must be (N, 2) with the points' N");
  py::array_t<double> T_out({4, 4});
  py::array_t<double> X_out({n, py::ssize_t{3}});
  double* T = T_out.mutable_data();
  double* X = X_out.mutable_data();
  std::copy(T0.data(), T0.data() + 16, T);
  std::copy(X0.data(), X0.data() + 3 * n, X);
  const double *kl = key_left.data(), *kr = key_right.data(), *cl = cur_left.data(), *cr = cur_right.data();
  {
    py::gil_scoped_release release;
    const double B = baseline_m;
    // per point, kept for the back-substitution: the inverse point block (6 of the symmetric 3x3), Hmp (18), gp (3)
    std::vector<double> inv(6 * n), hmp(18 * n), gpv(3 * n);
    for (int it = 0; it < iterations; ++it) {
      const double R[9] = {T[0], T[1], T[2], T[4], T[5], T[6], T[8], T[9], T[10]};
      const double t[3] = {T[3], T[7], T[11]};
      bool bad = false;
      for (py::ssize_t i = 0; i < n && !bad; ++i) {
        const double* p = X + 3 * i;
        const double zc = R[6] * p[0] + R[7] * p[1] + R[8] * p[2] + t[2];
        if (p[2] <= 1e-6 || zc <= 1e-6) bad = true;
      }
      if (bad) break;
      double Hmm[36] = {0}, gm[6] = {0}, S[36], g[6];
      bool singular = false;
      for (py::ssize_t i = 0; i < n; ++i) {
        const double* p = X + 3 * i;
        const double xk = p[0], yk = p[1], zk = p[2];
        const double xc = R[0] * xk + R[1] * yk + R[2] * zk + t[0];
        const double yc = R[3] * xk + R[4] * yk + R[5] * zk + t[1];
        const double zc = R[6] * xk + R[7] * yk + R[8] * zk + t[2];
        const double izk = 1.0 / zk, izc = 1.0 / zc;
        const double vk = fy * yk * izk + cy, vc = fy * yc * izc + cy;
        const double res[8] = {
            fx * xk * izk + cx - kl[2 * i],
            vk - kl[2 * i + 1],
            fx * (xk - B) * izk + cx + doffs_px - kr[2 * i],
            vk - kr[2 * i + 1],
            fx * xc * izc + cx - cl[2 * i],
            vc - cl[2 * i + 1],
            fx * (xc - B) * izc + cx + doffs_px - cr[2 * i],
            vc - cr[2 * i + 1],
        };
        const double au_k = fx * izk, av_k = fy * izk, au_c = fx * izc, av_c = fy * izc;
        // d(pixel)/d(point in the frame it is seen from): (a, b, c); u rows b = 0, v rows a = 0
        const double dc[8][3] = {
            {au_k, 0.0, -fx * xk * izk * izk},
            {0.0, av_k, -fy * yk * izk * izk},
            {au_k, 0.0, -fx * (xk - B) * izk * izk},
            {0.0, av_k, -fy * yk * izk * izk},
            {au_c, 0.0, -fx * xc * izc * izc},
            {0.0, av_c, -fy * yc * izc * izc},
            {au_c, 0.0, -fx * (xc - B) * izc * izc},
            {0.0, av_c, -fy * yc * izc * izc},
        };
        double Hpp[9] = {0}, gp[3] = {0}, Hmp[18] = {0};
        for (int k = 0; k < 8; ++k) {
          const double w = huber_weight(res[k], huber_px);
          double Jp[3];
          const double a = dc[k][0], b = dc[k][1], c = dc[k][2];
          if (k < 4) {
            Jp[0] = a; Jp[1] = b; Jp[2] = c;
          } else {
            for (int j = 0; j < 3; ++j) Jp[j] = a * R[j] + b * R[3 + j] + c * R[6 + j];
          }
          for (int r = 0; r < 3; ++r) {
            gp[r] += w * Jp[r] * res[k];
            for (int s = r; s < 3; ++s) Hpp[r * 3 + s] += w * Jp[r] * Jp[s];
          }
          if (k >= 4) {
            // d r / d xi for T <- exp(xi) T: d Xc = -[Xc]x omega + v
            const double Jm[6] = {c * yc - b * zc, a * zc - c * xc, b * xc - a * yc, a, b, c};
            for (int r = 0; r < 6; ++r) {
              const double wm = w * Jm[r];
              for (int j = 0; j < 3; ++j) Hmp[r * 3 + j] += wm * Jp[j];
              for (int s = r; s < 6; ++s) Hmm[r * 6 + s] += wm * Jm[s];  // upper triangle (symmetric)
              gm[r] += wm * res[k];
            }
          }
        }
        const double a00 = Hpp[0] + 1e-12, a01 = Hpp[1], a02 = Hpp[2];
        const double a11 = Hpp[4] + 1e-12, a12 = Hpp[5], a22 = Hpp[8] + 1e-12;
        const double c00 = a11 * a22 - a12 * a12, c01 = a02 * a12 - a01 * a22, c02 = a01 * a12 - a02 * a11;
        const double det = a00 * c00 + a01 * c01 + a02 * c02;
        if (!std::isfinite(det) || det == 0.0) singular = true;
        const double id = 1.0 / det;
        double* iv = inv.data() + 6 * i;  // 00 01 02 11 12 22
        iv[0] = c00 * id; iv[1] = c01 * id; iv[2] = c02 * id;
        iv[3] = (a00 * a22 - a02 * a02) * id; iv[4] = (a01 * a02 - a00 * a12) * id; iv[5] = (a00 * a11 - a01 * a01) * id;
        std::copy(Hmp, Hmp + 18, hmp.data() + 18 * i);
        std::copy(gp, gp + 3, gpv.data() + 3 * i);
      }
      if (singular) break;
      for (int r = 0; r < 6; ++r)
        for (int c = 0; c < r; ++c) Hmm[r * 6 + c] = Hmm[c * 6 + r];
      std::copy(Hmm, Hmm + 36, S);
      std::copy(gm, gm + 6, g);
      for (py::ssize_t i = 0; i < n; ++i) {
        const double* iv = inv.data() + 6 * i;
        const double Iv[9] = {iv[0], iv[1], iv[2], iv[1], iv[3], iv[4], iv[2], iv[4], iv[5]};
        const double* Hm = hmp.data() + 18 * i;
        const double* gp = gpv.data() + 3 * i;
        for (int r = 0; r < 6; ++r) {
          double M[3];
          for (int j = 0; j < 3; ++j) M[j] = Hm[r * 3] * Iv[j] + Hm[r * 3 + 1] * Iv[3 + j] + Hm[r * 3 + 2] * Iv[6 + j];
          for (int s = r; s < 6; ++s) S[r * 6 + s] -= M[0] * Hm[s * 3] + M[1] * Hm[s * 3 + 1] + M[2] * Hm[s * 3 + 2];
          g[r] -= M[0] * gp[0] + M[1] * gp[1] + M[2] * gp[2];
        }
      }
      for (int r = 0; r < 6; ++r)
        for (int c = 0; c < r; ++c) S[r * 6 + c] = S[c * 6 + r];
      for (int r = 0; r < 6; ++r) {
        S[r * 7] += 1e-9;
        g[r] = -g[r];
      }
      double xi[6];
      if (!solve6(S, g, xi)) break;
      for (py::ssize_t i = 0; i < n; ++i) {
        const double* iv = inv.data() + 6 * i;
        const double Iv[9] = {iv[0], iv[1], iv[2], iv[1], iv[3], iv[4], iv[2], iv[4], iv[5]};
        const double* Hm = hmp.data() + 18 * i;
        const double* gp = gpv.data() + 3 * i;
        double rhs[3];
        for (int j = 0; j < 3; ++j) {
          double s = gp[j];
          for (int r = 0; r < 6; ++r) s += xi[r] * Hm[r * 3 + j];
          rhs[j] = s;
        }
        for (int j = 0; j < 3; ++j) X[3 * i + j] -= Iv[j * 3] * rhs[0] + Iv[j * 3 + 1] * rhs[1] + Iv[j * 3 + 2] * rhs[2];
      }
      double dR[9];
      so3_exp(xi, dR);
      double Tn[16];
      const double dT[16] = {dR[0], dR[1], dR[2], xi[3], dR[3], dR[4], dR[5], xi[4],
                             dR[6], dR[7], dR[8], xi[5], 0.0,   0.0,   0.0,   1.0};
      for (int r = 0; r < 4; ++r)
        for (int c = 0; c < 4; ++c) {
          double s = 0.0;
          for (int k = 0; k < 4; ++k) s += dT[r * 4 + k] * T[k * 4 + c];
          Tn[r * 4 + c] = s;
        }
      std::copy(Tn, Tn + 16, T);
      double nx = 0.0;
      for (int r = 0; r < 6; ++r) nx += xi[r] * xi[r];
      if (std::sqrt(nx) < 1e-10) break;
    }
  }
  return py::make_tuple(T_out, X_out);
}


// refine_stereo (groundmap/odometry/motion.py): Gauss-Newton with Huber weights on the reprojection error of fixed
// points in both current images (rows u_left, v, u_right, v again), one 6x6 solve per iteration, stopping at a
// step under 1e-8 (rad / m) or after `iterations`.
py::array_t<double> stereo_gauss_newton(F64 T0, F64 X, F64 uv_left, F64 uv_right, double fx, double fy, double cx,
                                        double cy, double baseline_m, double huber_px, int iterations,
                                        double doffs_px) {
  if (T0.ndim() != 2 || T0.shape(0) != 4 || T0.shape(1) != 4) throw std::invalid_argument("T0 must be (4, 4)");
  if (X.ndim() != 2 || X.shape(1) != 3) throw std::invalid_argument("X must be (N, 3)");
  const py::ssize_t n = X.shape(0);
  for (const F64* uv : {&uv_left, &uv_right})
    if (uv->ndim() != 2 || uv->shape(0) != n || uv->shape(1) != 2)
      throw std::invalid_argument("pixel arrays must be (N, 2) with the points' N");
  py::array_t<double> T_out({4, 4});
  double* T = T_out.mutable_data();
  std::copy(T0.data(), T0.data() + 16, T);
  const double *P = X.data(), *ul = uv_left.data(), *ur = uv_right.data();
  {
    py::gil_scoped_release release;
    const double fB = fx * baseline_m;
    for (int it = 0; it < iterations; ++it) {
      const double R[9] = {T[0], T[1], T[2], T[4], T[5], T[6], T[8], T[9], T[10]};
      const double t[3] = {T[3], T[7], T[11]};
      bool bad = false;
      double H[36] = {0}, g[6] = {0};
      for (py::ssize_t i = 0; i < n; ++i) {
        const double* p = P + 3 * i;
        const double x = R[0] * p[0] + R[1] * p[1] + R[2] * p[2] + t[0];
        const double y = R[3] * p[0] + R[4] * p[1] + R[5] * p[2] + t[1];
        const double z = R[6] * p[0] + R[7] * p[1] + R[8] * p[2] + t[2];
        if (z <= 1e-6) {
          bad = true;
          break;
        }
        const double iz = 1.0 / z;
        const double u_l = fx * x * iz + cx, v = fy * y * iz + cy;
        const double res[4] = {u_l - ul[2 * i], v - ul[2 * i + 1], u_l - fB * iz + doffs_px - ur[2 * i],
                               v - ur[2 * i + 1]};
        const double a_u = fx * iz, a_v = fy * iz;
        const double c_ul = -(u_l - cx) * iz, c_v = -(v - cy) * iz, c_ur = c_ul + fB * iz * iz;
        const double abc[4][3] = {{a_u, 0.0, c_ul}, {0.0, a_v, c_v}, {a_u, 0.0, c_ur}, {0.0, a_v, c_v}};
        for (int k = 0; k < 4; ++k) {
          const double a = abc[k][0], b = abc[k][1], c = abc[k][2];
          const double Jm[6] = {c * y - b * z, a * z - c * x, b * x - a * y, a, b, c};
          const double w = huber_weight(res[k], huber_px);
          for (int r = 0; r < 6; ++r) {
            const double wj = w * Jm[r];
            for (int q = r; q < 6; ++q) H[r * 6 + q] += wj * Jm[q];
            g[r] += wj * res[k];
          }
        }
      }
      if (bad) break;
      for (int r = 0; r < 6; ++r) {
        for (int q = 0; q < r; ++q) H[r * 6 + q] = H[q * 6 + r];
        H[r * 7] += 1e-9;
        g[r] = -g[r];
      }
      double xi[6];
      if (!solve6(H, g, xi)) break;
      double dR[9];
      so3_exp(xi, dR);
      const double dT[16] = {dR[0], dR[1], dR[2], xi[3], dR[3], dR[4], dR[5], xi[4],
                             dR[6], dR[7], dR[8], xi[5], 0.0,   0.0,   0.0,   1.0};
      double Tn[16];
      for (int r = 0; r < 4; ++r)
        for (int c = 0; c < 4; ++c) {
          double sum = 0.0;
          for (int k = 0; k < 4; ++k) sum += dT[r * 4 + k] * T[k * 4 + c];
          Tn[r * 4 + c] = sum;
        }
      std::copy(Tn, Tn + 16, T);
      double nx = 0.0;
      for (int r = 0; r < 6; ++r) nx += xi[r] * xi[r];
      if (std::sqrt(nx) < 1e-8) break;
    }
  }
  return T_out;
}

}  // namespace

// ---------------------------------------------------------------------------------------------------------- KLT
// One-level Lucas-Kanade tracking of groundmap.odometry.features.klt (max_level 0), the algorithm of OpenCV's
// calcOpticalFlowPyrLK step for step: Scharr derivatives of the source, bilinear weights in 14-bit fixed point,
// the source window scaled by 32, integer sums of the image differences, the same 2x2 solve, stopping rule
// (criteria count and epsilon, the oscillation test) and minimum-eigenvalue test. What it leaves out is the
// whole-image work OpenCV's binding repeats in every call: copying both images into bordered buffers and the
// Scharr derivative image of the full source (1600x1200: 2 MP of derivatives for 7300 windows of 49 pixels);
// here each window's 9x9 derivatives are computed from the source directly. The sums are float, added in
// OpenCV's order (for a 7-pixel window its vector loop never runs: the scalar loop, row by row), so the tracks
// are OpenCV's bit for bit on x86-64 (tests/test_odometry_native.py; this file is built without FP contraction).
// Status per point: 1 tracked, 0 lost (OpenCV's status 0), 2 not handled: the source window (with the
// derivative's 1-pixel ring) is not inside the image, where OpenCV reads its reflected border; the caller tracks
// those with OpenCV.
namespace {

inline int reflect101(int i, int n) {
  if (n == 1) return 0;
  while (i < 0 || i >= n) i = i < 0 ? -i : 2 * n - 2 - i;
  return i;
}

inline int cv_round_f(float v) { return round_like_opencv(v); }

struct KltParams {
  int win;
  int max_count;
  double eps2;
  float min_eig;
};

template <int WC>
void klt_points(const uint8_t* I, const uint8_t* J, int rows, int cols, const float* pts, const float* guess,
                float* out, uint8_t* status, py::ssize_t begin, py::ssize_t end, const KltParams& kp) {
  // WC > 0: the window size as a compile-time constant (7, the odometry's), so the window loops unroll
  const int w = WC > 0 ? WC : kp.win, W_BITS = 14;
  const float FLT_SCALE = 1.f / (1 << 20);
  const float half = (w - 1) * 0.5f;
  std::vector<int16_t> Ib(w * w), Ixb(w * w), Iyb(w * w);
  // derivatives of the (w + 1) x (w + 1) source block the bilinear weights read
  std::vector<int> dx((w + 1) * (w + 1)), dy((w + 1) * (w + 1));
  for (py::ssize_t i = begin; i < end; ++i) {
    const float px = pts[2 * i] - half, py_ = pts[2 * i + 1] - half;
    out[2 * i] = guess[2 * i];
    out[2 * i + 1] = guess[2 * i + 1];
    // not finite (no int conversion of a NaN here) or near the border: OpenCV's (it says lost for NaN itself)
    if (!(std::fabs(px) < 1e9f && std::fabs(py_) < 1e9f)) {
      status[i] = 2;
      continue;
    }
    if (!(std::fabs(guess[2 * i]) < 1e9f && std::fabs(guess[2 * i + 1]) < 1e9f)) {
      status[i] = 0;  // OpenCV: the first iteration's window is off the image
      continue;
    }
    const int ix = static_cast<int>(std::floor(px)), iy = static_cast<int>(std::floor(py_));
    if (ix < 1 || iy < 1 || ix + w + 1 >= cols || iy + w + 1 >= rows) {
      status[i] = 2;
      continue;
    }
    float a = px - ix, b = py_ - iy;
    int iw00 = cv_round_f((1.f - a) * (1.f - b) * (1 << W_BITS));
    int iw01 = cv_round_f(a * (1.f - b) * (1 << W_BITS));
    int iw10 = cv_round_f((1.f - a) * b * (1 << W_BITS));
    int iw11 = (1 << W_BITS) - iw00 - iw01 - iw10;
    for (int y = 0; y <= w; ++y) {
      const uint8_t* r0 = I + static_cast<py::ssize_t>(iy + y - 1) * cols + ix;
      const uint8_t* r1 = r0 + cols;
      const uint8_t* r2 = r1 + cols;
      for (int x = 0; x <= w; ++x) {
        const int t0m = (r0[x - 1] + r2[x - 1]) * 3 + r1[x - 1] * 10, t0p = (r0[x + 1] + r2[x + 1]) * 3 + r1[x + 1] * 10;
        const int t1m = r2[x - 1] - r0[x - 1], t1c = r2[x] - r0[x], t1p = r2[x + 1] - r0[x + 1];
        dx[y * (w + 1) + x] = static_cast<int16_t>(t0p - t0m);
        dy[y * (w + 1) + x] = static_cast<int16_t>((t1p + t1m) * 3 + t1c * 10);
      }
    }
    float iA11 = 0.f, iA12 = 0.f, iA22 = 0.f;
    for (int y = 0; y < w; ++y) {
      const uint8_t* s = I + static_cast<py::ssize_t>(iy + y) * cols + ix;
      const int* dxr = dx.data() + y * (w + 1);
      const int* dyr = dy.data() + y * (w + 1);
      for (int x = 0; x < w; ++x) {
        const int ival = (s[x] * iw00 + s[x + 1] * iw01 + s[x + cols] * iw10 + s[x + cols + 1] * iw11 + (1 << 8)) >> 9;
        const int ixv = (dxr[x] * iw00 + dxr[x + 1] * iw01 + dxr[x + w + 1] * iw10 + dxr[x + w + 2] * iw11 +
                         (1 << (W_BITS - 1))) >> W_BITS;
        const int iyv = (dyr[x] * iw00 + dyr[x + 1] * iw01 + dyr[x + w + 1] * iw10 + dyr[x + w + 2] * iw11 +
                         (1 << (W_BITS - 1))) >> W_BITS;
        Ib[y * w + x] = static_cast<int16_t>(ival);
        Ixb[y * w + x] = static_cast<int16_t>(ixv);
        Iyb[y * w + x] = static_cast<int16_t>(iyv);
        iA11 += static_cast<float>(ixv * ixv);
        iA12 += static_cast<float>(ixv * iyv);
        iA22 += static_cast<float>(iyv * iyv);
      }
    }
    const float A11 = iA11 * FLT_SCALE, A12 = iA12 * FLT_SCALE, A22 = iA22 * FLT_SCALE;
    float D = A11 * A22 - A12 * A12;
    const float min_eig = (A22 + A11 - std::sqrt((A11 - A22) * (A11 - A22) + 4.f * A12 * A12)) / (2 * w * w);
    if (min_eig < kp.min_eig || D < std::numeric_limits<float>::epsilon()) {
      status[i] = 0;
      continue;
    }
    D = 1.f / D;
    float nx = guess[2 * i] - half, ny = guess[2 * i + 1] - half;
    float pdx = 0.f, pdy = 0.f;
    uint8_t st = 1;
    for (int j = 0; j < kp.max_count; ++j) {
      const int jx = static_cast<int>(std::floor(nx)), jy = static_cast<int>(std::floor(ny));
      if (jx < -w || jx >= cols || jy < -w || jy >= rows) {
        st = 0;
        break;
      }
      a = nx - jx;
      b = ny - jy;
      iw00 = cv_round_f((1.f - a) * (1.f - b) * (1 << W_BITS));
      iw01 = cv_round_f(a * (1.f - b) * (1 << W_BITS));
      iw10 = cv_round_f((1.f - a) * b * (1 << W_BITS));
      iw11 = (1 << W_BITS) - iw00 - iw01 - iw10;
      float ib1 = 0.f, ib2 = 0.f;
      const bool inside = jx >= 0 && jy >= 0 && jx + w < cols && jy + w < rows;
      for (int y = 0; y < w; ++y) {
        if (inside) {
          const uint8_t* s = J + static_cast<py::ssize_t>(jy + y) * cols + jx;
          for (int x = 0; x < w; ++x) {
            const int jv = (s[x] * iw00 + s[x + 1] * iw01 + s[x + cols] * iw10 + s[x + cols + 1] * iw11 + (1 << 8)) >> 9;
            const int diff = jv - Ib[y * w + x];
            ib1 += static_cast<float>(diff * Ixb[y * w + x]);
            ib2 += static_cast<float>(diff * Iyb[y * w + x]);
          }
        } else {  // OpenCV's bordered image: reflected (BORDER_REFLECT_101)
          const py::ssize_t y0 = reflect101(jy + y, rows), y1 = reflect101(jy + y + 1, rows);
          for (int x = 0; x < w; ++x) {
            const int x0 = reflect101(jx + x, cols), x1 = reflect101(jx + x + 1, cols);
            const int jv = (J[y0 * cols + x0] * iw00 + J[y0 * cols + x1] * iw01 + J[y1 * cols + x0] * iw10 +
                            J[y1 * cols + x1] * iw11 + (1 << 8)) >> 9;
            const int diff = jv - Ib[y * w + x];
            ib1 += static_cast<float>(diff * Ixb[y * w + x]);
            ib2 += static_cast<float>(diff * Iyb[y * w + x]);
          }
        }
      }
      const float b1 = ib1 * FLT_SCALE, b2 = ib2 * FLT_SCALE;
      const float ddx = (A12 * b2 - A22 * b1) * D, ddy = (A12 * b1 - A11 * b2) * D;
      nx += ddx;
      ny += ddy;
      out[2 * i] = nx + half;
      out[2 * i + 1] = ny + half;
      if (static_cast<double>(ddx) * ddx + static_cast<double>(ddy) * ddy <= kp.eps2) break;
      if (j > 0 && std::fabs(ddx + pdx) < 0.01f && std::fabs(ddy + pdy) < 0.01f) {
        out[2 * i] -= ddx * 0.5f;
        out[2 * i + 1] -= ddy * 0.5f;
        break;
      }
      pdx = ddx;
      pdy = ddy;
    }
    if (st == 1) {  // OpenCV's error pass drops a point whose window ends outside its bordered image
      const int fx = static_cast<int>(std::floor(out[2 * i] - half)), fy = static_cast<int>(std::floor(out[2 * i + 1] - half));
      if (fx < -w || fx >= cols || fy < -w || fy >= rows) st = 0;
    }
    status[i] = st;
  }
}

using U8 = py::array_t<uint8_t, py::array::c_style | py::array::forcecast>;

py::tuple klt_level0(U8 src, U8 dst, F32 pts, F32 guess, int win, int max_count, double eps, double min_eig,
                     int n_threads) {
  if (src.ndim() != 2 || dst.ndim() != 2 || src.shape(0) != dst.shape(0) || src.shape(1) != dst.shape(1))
    throw std::invalid_argument("src and dst must be (H, W) images of one size");
  if (pts.ndim() != 2 || pts.shape(1) != 2 || guess.ndim() != 2 || guess.shape(1) != 2 ||
      guess.shape(0) != pts.shape(0))
    throw std::invalid_argument("pts and guess must be (N, 2)");
  if (win < 3 || win % 2 == 0) throw std::invalid_argument("win must be odd and >= 3");
  const py::ssize_t n = pts.shape(0);
  py::array_t<float> out({n, py::ssize_t{2}});
  py::array_t<uint8_t> status(n);
  const KltParams kp{win, std::min(std::max(max_count, 0), 100), std::min(std::max(eps, 0.0), 10.0) *
                                                                      std::min(std::max(eps, 0.0), 10.0),
                     static_cast<float>(min_eig)};
  const int rows = static_cast<int>(src.shape(0)), cols = static_cast<int>(src.shape(1));
  const uint8_t *I = src.data(), *J = dst.data();
  const float *p = pts.data(), *g = guess.data();
  float* o = out.mutable_data();
  uint8_t* s = status.mutable_data();
  {
    py::gil_scoped_release release;
    // threads only split the points (each point's result is its own): the same output for any count
    const int t = static_cast<int>(std::max<py::ssize_t>(1, std::min<py::ssize_t>(n_threads, n / 1000)));
    auto* fn = kp.win == 7 ? &klt_points<7> : &klt_points<0>;
    if (t <= 1) {
      fn(I, J, rows, cols, p, g, o, s, 0, n, kp);
    } else {
      std::vector<std::thread> pool;
      for (int k = 0; k < t; ++k)
        pool.emplace_back(fn, I, J, rows, cols, p, g, o, s, n * k / t, n * (k + 1) / t, std::cref(kp));
      for (auto& th : pool) th.join();
    }
  }
  return py::make_tuple(out, status);
}

}  // namespace

void bind_odometry(py::module_& m) {
  m.def("warp_window_maps", &warp_window_maps, py::arg("base"), py::arg("grid"), py::arg("rows"), py::arg("per_row"));
  m.def("two_view_ba", &two_view_ba, py::arg("T0"), py::arg("X0"), py::arg("key_left"), py::arg("key_right"),
        py::arg("cur_left"), py::arg("cur_right"), py::arg("fx"), py::arg("fy"), py::arg("cx"), py::arg("cy"),
        py::arg("baseline_m"), py::arg("huber_px"), py::arg("iterations"), py::arg("doffs_px"));
  m.def("stereo_gauss_newton", &stereo_gauss_newton, py::arg("T0"), py::arg("X"), py::arg("uv_left"),
        py::arg("uv_right"), py::arg("fx"), py::arg("fy"), py::arg("cx"), py::arg("cy"), py::arg("baseline_m"),
        py::arg("huber_px"), py::arg("iterations"), py::arg("doffs_px"));
  m.def("klt_level0", &klt_level0, py::arg("src"), py::arg("dst"), py::arg("pts"), py::arg("guess"), py::arg("win"),
        py::arg("max_count"), py::arg("eps"), py::arg("min_eig"), py::arg("n_threads"));
}
