// Argument checks shared by the bindings that take a disparity image and its per-pixel inputs (cloud_binding.cpp,
// disparity_voxels_binding.cpp): one wording of each error, whichever kernel is called.
#pragma once

#include <pybind11/numpy.h>

#include <stdexcept>
#include <utility>

namespace groundmap::binding {

namespace py = pybind11;

// (H, W) of a disparity, which must be 2-D.
inline std::pair<py::ssize_t, py::ssize_t> disparity_size(const py::array& disparity) {
  if (disparity.ndim() != 2) throw std::invalid_argument("disparity must have shape (H, W)");
  return {disparity.shape(0), disparity.shape(1)};
}

// Channels (1 or 3) of an image that must be (H, W) or (H, W, 3), the disparity's size.
inline int image_channels(const py::array& image, py::ssize_t h, py::ssize_t w) {
  const int channels = image.ndim() == 2 ? 1 : (image.ndim() == 3 ? static_cast<int>(image.shape(2)) : 0);
  if (channels == 0 || image.shape(0) != h || image.shape(1) != w || (channels != 1 && channels != 3))
    throw std::invalid_argument("image must have shape (H, W) or (H, W, 3) of the disparity's size");
  return channels;
}

// The rectified-to-raw remap tables, (H, W) each.
inline void check_maps(const py::array& map_x, const py::array& map_y, py::ssize_t h, py::ssize_t w) {
  if (map_x.ndim() != 2 || map_y.ndim() != 2 || map_x.shape(0) != h || map_x.shape(1) != w || map_y.shape(0) != h ||
      map_y.shape(1) != w)
    throw std::invalid_argument("map_x, map_y must have shape (H, W) of the disparity's size");
}

}  // namespace groundmap::binding
