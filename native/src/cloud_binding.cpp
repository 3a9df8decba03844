// Bindings of cloud.hpp and pointmap.hpp (issue 15, item 2), registered from PYBIND11_MODULE by bind_cloud(m).
// Wrapped by typed Python functions in groundmap.stereo.points and groundmap.mapping.pointmap; not public API.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>  // take()'s column groups

#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

#include "cloud.hpp"
#include "pixel_inputs.hpp"
#include "pointmap.hpp"

namespace py = pybind11;

namespace {

using F64 = py::array_t<double, py::array::c_style | py::array::forcecast>;
using F32 = py::array_t<float, py::array::c_style | py::array::forcecast>;
using U8 = py::array_t<uint8_t, py::array::c_style | py::array::forcecast>;

py::tuple pixel_points(F32 disparity, double fb, double doffs_px, double d_min, double max_depth_m,
                       bool has_max_depth, bool compare_f32, F64 left_from_pixel, F64 vehicle_from_pixel, U8 image,
                       F32 map_x, F32 map_y, int n_threads) {
  const auto [h, w] = groundmap::binding::disparity_size(disparity);
  if (left_from_pixel.size() != 9 || vehicle_from_pixel.size() != 12)
    throw std::invalid_argument("left_from_pixel (3, 3), vehicle_from_pixel (3, 4)");
  const int channels = groundmap::binding::image_channels(image, h, w);
  groundmap::binding::check_maps(map_x, map_y, h, w);
  const groundmap::PixelRule rule{fb, doffs_px, d_min, max_depth_m, has_max_depth, compare_f32};
  std::vector<uint8_t> keep(static_cast<size_t>(h * w));
  std::vector<int64_t> row_start(static_cast<size_t>(h) + 1, 0);
  {
    py::gil_scoped_release release;
    groundmap::count_valid_pixels(disparity.data(), h, w, rule, keep.data(), row_start.data() + 1, n_threads);
    for (py::ssize_t r = 0; r < h; ++r) row_start[r + 1] += row_start[r];
  }
  const py::ssize_t n = static_cast<py::ssize_t>(row_start[h]);
  py::array_t<double> p_left({n, py::ssize_t{3}}), p_vehicle({n, py::ssize_t{3}}), raw({n, py::ssize_t{2}});
  py::array_t<uint8_t> rgb({n, py::ssize_t{3}});
  py::array_t<int64_t> index(n);
  groundmap::PixelOutputs out{p_left.mutable_data(), p_vehicle.mutable_data(), rgb.mutable_data(), raw.mutable_data(),
                              index.mutable_data()};
  {
    py::gil_scoped_release release;
    groundmap::fill_pixel_points(disparity.data(), h, w, rule, keep.data(), row_start.data(), left_from_pixel.data(),
                                 vehicle_from_pixel.data(), image.data(), channels, map_x.data(), map_y.data(), out,
                                 n_threads);
  }
  return py::make_tuple(p_left, p_vehicle, rgb, raw, index);
}

// The (H, W) uint8 keep mask of the valid pixels and the (H + 1,) int64 first point of each row: computed once per
// frame, then each per-pixel array is filled alone (pixel_fill) when a consumer asks for it.
py::tuple pixel_valid(F32 disparity, double fb, double doffs_px, double d_min, double max_depth_m, bool has_max_depth,
                      bool compare_f32, int n_threads) {
  const auto [h, w] = groundmap::binding::disparity_size(disparity);
  const groundmap::PixelRule rule{fb, doffs_px, d_min, max_depth_m, has_max_depth, compare_f32};
  py::array_t<uint8_t> keep({h, w});
  py::array_t<int64_t> row_start(h + 1);
  int64_t* rs = row_start.mutable_data();
  {
    py::gil_scoped_release release;
    rs[0] = 0;
    groundmap::count_valid_pixels(disparity.data(), h, w, rule, keep.mutable_data(), rs + 1, n_threads);
    for (py::ssize_t r = 0; r < h; ++r) rs[r + 1] += rs[r];
  }
  return py::make_tuple(keep, row_start);
}

// One per-pixel array of the valid pixels (pixel_valid's keep and row_start): "points_left", "points_vehicle",
// "rgb", "pixel_raw" or "pixel_index".
py::array pixel_fill(const std::string& which, F32 disparity, double fb, double doffs_px, U8 keep,
                     py::array_t<int64_t, py::array::c_style | py::array::forcecast> row_start, F64 left_from_pixel,
                     F64 vehicle_from_pixel, U8 image, F32 map_x, F32 map_y, int n_threads) {
  const auto [h, w] = groundmap::binding::disparity_size(disparity);
  if (keep.ndim() != 2 || keep.shape(0) != h || keep.shape(1) != w || row_start.ndim() != 1 ||
      row_start.shape(0) != h + 1)
    throw std::invalid_argument("keep (H, W) and row_start (H + 1,) of the disparity's size");
  if (left_from_pixel.size() != 9 || vehicle_from_pixel.size() != 12)
    throw std::invalid_argument("left_from_pixel (3, 3), vehicle_from_pixel (3, 4)");
  const int channels = groundmap::binding::image_channels(image, h, w);
  groundmap::binding::check_maps(map_x, map_y, h, w);
  groundmap::PixelRule rule;  // fill only needs the depth of a kept pixel
  rule.fb = fb;
  rule.doffs_px = doffs_px;
  const py::ssize_t n = static_cast<py::ssize_t>(row_start.data()[h]);
  groundmap::PixelOutputs out;
  py::array result;
  if (which == "points_left" || which == "points_vehicle") {
    py::array_t<double> a({n, py::ssize_t{3}});
    (which == "points_left" ? out.points_left : out.points_vehicle) = a.mutable_data();
    result = a;
  } else if (which == "rgb") {
    py::array_t<uint8_t> a({n, py::ssize_t{3}});
    out.rgb = a.mutable_data();
    result = a;
  } else if (which == "pixel_raw") {
    py::array_t<double> a({n, py::ssize_t{2}});
    out.pixel_raw = a.mutable_data();
    result = a;
  } else if (which == "pixel_index") {
    py::array_t<int64_t> a(n);
    out.pixel_index = a.mutable_data();
    result = a;
  } else {
    throw std::invalid_argument("pixel_fill: unknown array " + which);
  }
  {
    py::gil_scoped_release release;
    groundmap::fill_pixel_points(disparity.data(), h, w, rule, keep.data(), row_start.data(), left_from_pixel.data(),
                                 vehicle_from_pixel.data(), image.data(), channels, map_x.data(), map_y.data(), out,
                                 n_threads);
  }
  return result;
}

// pixel_valid's pixels whose raw left row is in [v_min, v_max]: (raw pixel (M, 2), left frame point (M, 3)).
py::tuple pixel_band(F32 disparity, double fb, double doffs_px, U8 keep, F64 left_from_pixel, F32 map_x, F32 map_y,
                     double v_min, double v_max, int n_threads) {
  const auto [h, w] = groundmap::binding::disparity_size(disparity);
  if (keep.ndim() != 2 || keep.shape(0) != h || keep.shape(1) != w || map_x.ndim() != 2 || map_y.ndim() != 2 ||
      map_x.shape(0) != h || map_x.shape(1) != w || map_y.shape(0) != h || map_y.shape(1) != w)
    throw std::invalid_argument("keep, map_x, map_y must have shape (H, W) of the disparity's size");
  if (left_from_pixel.size() != 9) throw std::invalid_argument("left_from_pixel must have shape (3, 3)");
  groundmap::PixelRule rule;  // only the depth of a kept pixel is needed
  rule.fb = fb;
  rule.doffs_px = doffs_px;
  std::vector<int64_t> row_start(static_cast<size_t>(h) + 1, 0);
  {
    py::gil_scoped_release release;
    groundmap::count_band_pixels(keep.data(), map_y.data(), h, w, v_min, v_max, row_start.data() + 1, n_threads);
    for (py::ssize_t r = 0; r < h; ++r) row_start[r + 1] += row_start[r];
  }
  const auto n = static_cast<py::ssize_t>(row_start[h]);
  py::array_t<double> raw({n, py::ssize_t{2}}), points({n, py::ssize_t{3}});
  double *raw_p = raw.mutable_data(), *points_p = points.mutable_data();
  {
    py::gil_scoped_release release;
    groundmap::fill_band_pixels(disparity.data(), h, w, rule, keep.data(), map_x.data(), map_y.data(), v_min, v_max,
                                row_start.data(), left_from_pixel.data(), raw_p, points_p, n_threads);
  }
  return py::make_tuple(raw, points);
}

py::tuple grid_to_arrays(const groundmap::VoxelGrid& r, int64_t k) {
  const auto m = static_cast<py::ssize_t>(r.count.size());
  py::array_t<double> xyz({m, py::ssize_t{3}});
  py::array_t<float> attrs({m, static_cast<py::ssize_t>(k)});
  py::array_t<int64_t> count(m);
  if (m > 0) {
    std::memcpy(xyz.mutable_data(), r.xyz.data(), r.xyz.size() * sizeof(double));
    if (k > 0) std::memcpy(attrs.mutable_data(), r.attrs.data(), r.attrs.size() * sizeof(float));
    std::memcpy(count.mutable_data(), r.count.data(), r.count.size() * sizeof(int64_t));
  }
  return py::make_tuple(xyz, attrs, count);
}

void check_voxel_input(const F64& xyz, const py::array& attrs, double voxel_m) {
  if (xyz.ndim() != 2 || xyz.shape(1) != 3) throw std::invalid_argument("xyz must have shape (N, 3)");
  if (attrs.ndim() != 2 || attrs.shape(0) != xyz.shape(0))
    throw std::invalid_argument("attrs must have shape (N, K) with the same N as xyz");
  if (!(voxel_m > 0.0)) throw std::invalid_argument("voxel_m must be > 0");
}

py::tuple voxel_grid_f32(F64 xyz, F32 attrs, double voxel_m, int n_threads) {
  check_voxel_input(xyz, attrs, voxel_m);
  const int64_t n = xyz.shape(0), k = attrs.shape(1);
  groundmap::VoxelGrid r;
  {
    py::gil_scoped_release release;
    r = groundmap::voxel_grid_f32(xyz.data(), attrs.data(), n, k, voxel_m, n_threads);
  }
  return grid_to_arrays(r, k);
}

py::tuple voxel_grid_u8(F64 xyz, U8 attrs, double voxel_m, int n_threads) {
  check_voxel_input(xyz, attrs, voxel_m);
  const int64_t n = xyz.shape(0), k = attrs.shape(1);
  groundmap::VoxelGrid r;
  {
    py::gil_scoped_release release;
    r = groundmap::voxel_grid_u8(xyz.data(), attrs.data(), n, k, voxel_m, n_threads);
  }
  return grid_to_arrays(r, k);
}

py::array_t<double> knn_distances(F64 xyz, int k, int n_threads) {
  if (xyz.ndim() != 2 || xyz.shape(1) != 3) throw std::invalid_argument("xyz must have shape (N, 3)");
  if (k < 1 || xyz.shape(0) <= k) throw std::invalid_argument("knn_distances needs 1 <= k < N");
  const py::ssize_t n = xyz.shape(0);
  py::array_t<double> dist({n, static_cast<py::ssize_t>(k)});
  {
    py::gil_scoped_release release;
    groundmap::knn_distances(xyz.data(), n, k, dist.mutable_data(), n_threads);
  }
  return dist;
}

py::tuple pointmap_add(groundmap::PointMapCore& core, F64 p, F64 w, F32 A, F64 lo, F64 hi, bool merge) {
  if (p.ndim() != 2 || p.shape(1) != 3) throw std::invalid_argument("points must have shape (N, 3)");
  const py::ssize_t n = p.shape(0);
  if (w.ndim() != 1 || w.shape(0) != n) throw std::invalid_argument("weights must have shape (N,)");
  if (A.ndim() != 2 || A.shape(0) != n || A.shape(1) != core.n_cols())
    throw std::invalid_argument("attributes must have shape (N, n_cols) of the map");
  if (lo.size() != 3 || hi.size() != 3) throw std::invalid_argument("lo, hi must have shape (3,)");
  groundmap::MergeCounts c;
  {
    py::gil_scoped_release release;
    c = core.add(p.data(), w.data(), A.data(), n, lo.data(), hi.data(), merge);
  }
  return py::make_tuple(c.n_overlap_map, c.n_overlap_new, c.n_cells_merged);
}

py::tuple pointmap_result(const groundmap::PointMapCore& core) {
  std::vector<double> xyz, w;
  std::vector<float> A;
  {
    py::gil_scoped_release release;
    core.result(xyz, w, A);
  }
  const auto n = static_cast<py::ssize_t>(w.size());
  py::array_t<double> out_xyz({n, py::ssize_t{3}}), out_w(n);
  py::array_t<float> out_A({n, static_cast<py::ssize_t>(core.n_cols())});
  if (n > 0) {
    std::memcpy(out_xyz.mutable_data(), xyz.data(), xyz.size() * sizeof(double));
    std::memcpy(out_w.mutable_data(), w.data(), w.size() * sizeof(double));
    if (!A.empty()) std::memcpy(out_A.mutable_data(), A.data(), A.size() * sizeof(float));
  }
  return py::make_tuple(out_xyz, out_w, out_A);
}

// The map emptied into arrays (PointMapCore::take): (xyz (N, 3) float64, count (N,) float32, [(N, width) float32
// per (c0, width) group]). The arrays are allocated before the copy but only touched as the tiles are freed.
py::tuple pointmap_take(groundmap::PointMapCore& core, const std::vector<std::pair<int64_t, int64_t>>& groups) {
  const int64_t k = core.n_cols();
  std::vector<int64_t> c0, width;
  for (const auto& g : groups) {
    if (g.first < 0 || g.second < 1 || g.first + g.second > k)
      throw std::invalid_argument("take: column group (" + std::to_string(g.first) + ", " + std::to_string(g.second) +
                                  ") outside the map's " + std::to_string(k) + " columns");
    c0.push_back(g.first);
    width.push_back(g.second);
  }
  const auto n = static_cast<py::ssize_t>(core.size());
  py::array_t<double> out_xyz({n, py::ssize_t{3}});
  py::array_t<float> out_count(n);
  py::list out_attrs;
  std::vector<float*> dst;
  for (const int64_t w : width) {
    py::array_t<float> a({n, static_cast<py::ssize_t>(w)});
    dst.push_back(a.mutable_data());
    out_attrs.append(a);
  }
  double* xyz = out_xyz.mutable_data();
  float* count = out_count.mutable_data();
  {
    py::gil_scoped_release release;
    core.take(xyz, count, c0.data(), width.data(), dst.data(), static_cast<int64_t>(dst.size()));
  }
  return py::make_tuple(out_xyz, out_count, out_attrs);
}

void bind_pointmap(py::module_& m) {
  py::class_<groundmap::PointMapCore>(m, "PointMapCore")
      .def(py::init<double, double, double>(), py::arg("cell_m"), py::arg("tile_m"), py::arg("z_tolerance_m") = 0.0)
      .def("add_columns", &groundmap::PointMapCore::add_columns, py::arg("width"))
      .def("add", &pointmap_add, py::arg("points"), py::arg("weights"), py::arg("attributes"), py::arg("lo"),
           py::arg("hi"), py::arg("merge"))
      .def("result", &pointmap_result)
      .def("take", &pointmap_take, py::arg("groups"))
      .def("set_spill", &groundmap::PointMapCore::set_spill, py::arg("dir"), py::arg("after_adds"))
      .def("spill_stats",
           [](const groundmap::PointMapCore& core) {
             const auto s = core.spill_stats();
             py::dict d;
             d["tiles"] = s.tiles;
             d["tiles_spilled"] = s.tiles_spilled;
             d["points_spilled"] = s.points_spilled;
             d["spills"] = s.spills;
             d["reloads"] = s.reloads;
             d["bytes_written"] = s.bytes_written;
             d["bytes_read"] = s.bytes_read;
             return d;
           })
      .def("__len__", &groundmap::PointMapCore::size)
      .def_property_readonly("n_cols", &groundmap::PointMapCore::n_cols);
}

}  // namespace

void bind_cloud(py::module_& m) {
  m.def("pixel_points", &pixel_points, py::arg("disparity"), py::arg("fb"), py::arg("doffs_px"), py::arg("d_min"),
        py::arg("max_depth_m"), py::arg("has_max_depth"), py::arg("compare_f32"), py::arg("left_from_pixel"),
        py::arg("vehicle_from_pixel"), py::arg("image"), py::arg("map_x"), py::arg("map_y"), py::arg("n_threads"));
  m.def("pixel_valid", &pixel_valid, py::arg("disparity"), py::arg("fb"), py::arg("doffs_px"), py::arg("d_min"),
        py::arg("max_depth_m"), py::arg("has_max_depth"), py::arg("compare_f32"), py::arg("n_threads"));
  m.def("pixel_fill", &pixel_fill, py::arg("which"), py::arg("disparity"), py::arg("fb"), py::arg("doffs_px"),
        py::arg("keep"), py::arg("row_start"), py::arg("left_from_pixel"), py::arg("vehicle_from_pixel"),
        py::arg("image"), py::arg("map_x"), py::arg("map_y"), py::arg("n_threads"));
  m.def("pixel_band", &pixel_band, py::arg("disparity"), py::arg("fb"), py::arg("doffs_px"), py::arg("keep"),
        py::arg("left_from_pixel"), py::arg("map_x"), py::arg("map_y"), py::arg("v_min"), py::arg("v_max"),
        py::arg("n_threads"));
  m.def("voxel_grid_f32", &voxel_grid_f32, py::arg("xyz"), py::arg("attrs"), py::arg("voxel_m"), py::arg("n_threads"));
  m.def("voxel_grid_u8", &voxel_grid_u8, py::arg("xyz"), py::arg("attrs"), py::arg("voxel_m"), py::arg("n_threads"));
  m.def("knn_distances", &knn_distances, py::arg("xyz"), py::arg("k"), py::arg("n_threads"));
  bind_pointmap(m);
}
