// Binding of disparity_voxels.hpp, registered from PYBIND11_MODULE by bind_disparity_voxels(m). Wrapped by
// groundmap.stereo.points.disparity_voxel_grid; not public API.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cstring>
#include <stdexcept>

#include "disparity_voxels.hpp"
#include "pixel_inputs.hpp"

namespace py = pybind11;

namespace {

using F64 = py::array_t<double, py::array::c_style | py::array::forcecast>;
using F32 = py::array_t<float, py::array::c_style | py::array::forcecast>;
using U8 = py::array_t<uint8_t, py::array::c_style | py::array::forcecast>;

py::tuple disparity_voxel_grid(F32 disparity, double fb, double doffs_px, double d_min, double max_depth_m,
                               bool has_max_depth, bool compare_f32, F64 vehicle_from_pixel, U8 image, double voxel_m,
                               int n_threads) {
  const auto [h, w] = groundmap::binding::disparity_size(disparity);
  if (vehicle_from_pixel.size() != 12) throw std::invalid_argument("vehicle_from_pixel must have shape (3, 4)");
  const int channels = groundmap::binding::image_channels(image, h, w);
  if (!(voxel_m > 0.0)) throw std::invalid_argument("voxel_m must be > 0");
  const groundmap::PixelRule rule{fb, doffs_px, d_min, max_depth_m, has_max_depth, compare_f32};
  groundmap::VoxelGrid r;
  int64_t n_points = 0;
  {
    py::gil_scoped_release release;
    r = groundmap::disparity_voxel_grid(disparity.data(), h, w, rule, vehicle_from_pixel.data(), image.data(),
                                        channels, voxel_m, n_threads, n_points);
  }
  const auto m = static_cast<py::ssize_t>(r.count.size());
  py::array_t<double> xyz({m, py::ssize_t{3}});
  py::array_t<float> rgb({m, py::ssize_t{3}});
  py::array_t<int64_t> count(m);
  if (m > 0) {
    std::memcpy(xyz.mutable_data(), r.xyz.data(), r.xyz.size() * sizeof(double));
    std::memcpy(rgb.mutable_data(), r.attrs.data(), r.attrs.size() * sizeof(float));
    std::memcpy(count.mutable_data(), r.count.data(), r.count.size() * sizeof(int64_t));
  }
  return py::make_tuple(xyz, rgb, count, n_points);
}

}  // namespace

void bind_disparity_voxels(py::module_& m) {
  m.def("disparity_voxel_grid", &disparity_voxel_grid, py::arg("disparity"), py::arg("fb"), py::arg("doffs_px"),
        py::arg("d_min"), py::arg("max_depth_m"), py::arg("has_max_depth"), py::arg("compare_f32"),
        py::arg("vehicle_from_pixel"), py::arg("image"), py::arg("voxel_m"), py::arg("n_threads"));
}
