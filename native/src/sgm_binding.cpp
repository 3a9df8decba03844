// Python binding of the native semi-global matcher (sgm.hpp); wrapped by groundmap.native.sgm_disparity.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <stdexcept>
#include <string>

#include "sgm.hpp"

namespace py = pybind11;

namespace {

using U8 = py::array_t<uint8_t, py::array::c_style | py::array::forcecast>;
using I16 = py::array_t<int16_t, py::array::c_style | py::array::forcecast>;

py::array_t<float> py_sgm_disparity(U8 left, U8 right, I16 lo, I16 hi, int p1, int p2, int p2_edge, int uniqueness_pct,
                                 int disp12_max_diff, int global_lo, int global_hi, int band_rows, int warmup_rows,
                                 int n_threads, int n_paths, py::object lag_out) {
  if (left.ndim() != 2 || right.ndim() != 2 || left.shape(0) != right.shape(0) || left.shape(1) != right.shape(1))
    throw std::invalid_argument("left and right must be grey images of the same shape (H, W)");
  if (lo.ndim() != 2 || hi.ndim() != 2 || lo.shape(0) != left.shape(0) || lo.shape(1) != left.shape(1) ||
      hi.shape(0) != left.shape(0) || hi.shape(1) != left.shape(1))
    throw std::invalid_argument("lo and hi must have the images' shape (H, W)");
  if (left.shape(0) < 1 || left.shape(1) < 1) throw std::invalid_argument("images are empty");
  if (!(0 <= p1 && p1 < p2 && p2 <= 4096)) throw std::invalid_argument("need 0 <= p1 < p2 <= 4096");
  if (!(global_lo <= global_hi && global_lo > -4096 && global_hi < 4096))
    throw std::invalid_argument("need global_lo <= global_hi within (-4096, 4096)");
  if (p2_edge < 0) throw std::invalid_argument("p2_edge must be >= 0");
  if (uniqueness_pct < 0 || uniqueness_pct > 99) throw std::invalid_argument("uniqueness_pct must be within 0..99");
  if (n_paths != 3 && n_paths != 5) throw std::invalid_argument("n_paths must be 3 or 5");
  if (band_rows < 1 || warmup_rows < 0 || n_threads < 1)
    throw std::invalid_argument("band_rows >= 1, warmup_rows >= 0 and n_threads >= 1");
  const int h = static_cast<int>(left.shape(0)), w = static_cast<int>(left.shape(1));
  groundmap::SgmParams P;
  P.p1 = p1;
  P.p2 = p2;
  P.p2_edge = p2_edge;
  P.uniqueness_pct = uniqueness_pct;
  P.disp12_max_diff = disp12_max_diff;
  P.global_lo = global_lo;
  P.global_hi = global_hi;
  P.band_rows = band_rows;
  P.warmup_rows = warmup_rows;
  P.n_threads = n_threads;
  P.n_paths = n_paths;
  py::array_t<float> out({static_cast<py::ssize_t>(h), static_cast<py::ssize_t>(w)});
  float* lag = nullptr;
  if (!lag_out.is_none()) {
    auto a = lag_out.cast<py::array_t<float, py::array::c_style>>();
    if (!a.writeable() || a.ndim() != 2 || a.shape(0) != h || a.shape(1) != w || a.ptr() != lag_out.ptr())
      throw std::invalid_argument("lag_out must be a writeable C-contiguous float32 array of the images' shape");
    lag = a.mutable_data();
  }
  {
    py::gil_scoped_release release;
    groundmap::sgm_disparity(left.data(), right.data(), h, w, lo.data(), hi.data(), P, out.mutable_data(), lag);
  }
  return out;
}

using F32 = py::array_t<float, py::array::c_style>;

F32 writeable_f32(py::object a, const char* name) {
  auto arr = a.cast<F32>();
  if (!arr.writeable() || arr.ndim() != 2 || arr.ptr() != a.ptr())
    throw std::invalid_argument(std::string(name) + " must be a writeable C-contiguous float32 (H, W) array");
  return arr;
}

void py_sgm_speckle(py::object disparity, int invalid_fixed, int max_size, int max_diff, int left_check_max_d,
                    float fill_big, int n_threads) {
  F32 d = writeable_f32(disparity, "disparity");
  if (max_size < 0 || max_diff < 0 || n_threads < 1 || !(fill_big >= 0))
    throw std::invalid_argument("need max_size >= 0, max_diff >= 0, fill_big >= 0 and n_threads >= 1");
  if (invalid_fixed < -32768 || invalid_fixed > 32767) throw std::invalid_argument("invalid_fixed must fit int16");
  groundmap::SpeckleParams P;
  P.invalid_fixed = invalid_fixed;
  P.max_size = max_size;
  P.max_diff = max_diff;
  P.left_check_max_d = left_check_max_d;
  P.fill_big = fill_big;
  P.n_threads = n_threads;
  const int h = static_cast<int>(d.shape(0)), w = static_cast<int>(d.shape(1));
  float* p = d.mutable_data();
  py::gil_scoped_release release;
  groundmap::disparity_speckle(p, h, w, P);
}

void py_sgm_median_restore(py::object median, py::object filled, float big) {
  F32 m = writeable_f32(median, "median");
  auto f = filled.cast<F32>();
  if (f.ndim() != 2 || f.shape(0) != m.shape(0) || f.shape(1) != m.shape(1) || f.ptr() != filled.ptr())
    throw std::invalid_argument("filled must be a C-contiguous float32 array of the median's shape");
  float* pm = m.mutable_data();
  const float* pf = f.data();
  const size_t n = static_cast<size_t>(m.size());
  py::gil_scoped_release release;
  groundmap::median_restore(pm, pf, n, big);
}

}  // namespace

namespace groundmap {

void bind_sgm(py::module_& m) {
  m.def("sgm_disparity", &py_sgm_disparity, py::arg("left"), py::arg("right"), py::arg("lo"), py::arg("hi"),
        py::arg("p1"), py::arg("p2"), py::arg("p2_edge"), py::arg("uniqueness_pct"), py::arg("disp12_max_diff"), py::arg("global_lo"),
        py::arg("global_hi"), py::arg("band_rows"), py::arg("warmup_rows"), py::arg("n_threads"),
        py::arg("n_paths") = 5, py::arg("lag_out") = py::none());
  m.def("sgm_speckle", &py_sgm_speckle, py::arg("disparity"), py::arg("invalid_fixed"), py::arg("max_size"),
        py::arg("max_diff"), py::arg("left_check_max_d"), py::arg("fill_big"), py::arg("n_threads"));
  m.def("sgm_median_restore", &py_sgm_median_restore, py::arg("median"), py::arg("filled"), py::arg("big"));
}

}  // namespace groundmap
