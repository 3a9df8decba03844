// Private binding: groundmap._native. Wrapped by typed Python functions (groundmap.native); not public API.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cstring>
#include <stdexcept>

#include "voxel.hpp"

namespace py = pybind11;

namespace {

py::tuple voxel_average(py::array_t<double, py::array::c_style | py::array::forcecast> xyz,
                        py::array_t<float, py::array::c_style | py::array::forcecast> attrs, double voxel_m) {
  if (xyz.ndim() != 2 || xyz.shape(1) != 3) throw std::invalid_argument("xyz must have shape (N, 3)");
  if (attrs.ndim() != 2 || attrs.shape(0) != xyz.shape(0))
    throw std::invalid_argument("attrs must have shape (N, K) with the same N as xyz");
  if (!(voxel_m > 0.0)) throw std::invalid_argument("voxel_m must be > 0");
  const int64_t n = xyz.shape(0), k = attrs.shape(1);
  groundmap::VoxelResult r;
  {
    py::gil_scoped_release release;
    r = groundmap::voxel_average(xyz.data(), attrs.data(), n, k, voxel_m);
  }
  const auto m = static_cast<py::ssize_t>(r.count.size());
  py::array_t<double> out_xyz({m, py::ssize_t{3}});
  py::array_t<float> out_attrs({m, static_cast<py::ssize_t>(k)});
  py::array_t<int64_t> out_count(m);
  if (m > 0) {
    std::memcpy(out_xyz.mutable_data(), r.xyz.data(), r.xyz.size() * sizeof(double));
    if (k > 0) std::memcpy(out_attrs.mutable_data(), r.attrs.data(), r.attrs.size() * sizeof(float));
    std::memcpy(out_count.mutable_data(), r.count.data(), r.count.size() * sizeof(int64_t));
  }
  return py::make_tuple(out_xyz, out_attrs, out_count);
}

}  // namespace

PYBIND11_MODULE(_native, m) {
  m.doc() = "groundmap native kernels (private)";
  m.attr("abi_version") = 1;
  m.def("voxel_average", &voxel_average, py::arg("xyz"), py::arg("attrs"), py::arg("voxel_m"));
}
