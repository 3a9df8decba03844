// Ray casting of a heightfield terrain with analytic obstacles (the simulator's renderer core).
#pragma once
#include <cstddef>
#include <array>
#include <cstdint>
#include <cstdlib>
#include <memory>
#include <vector>

namespace groundmap {

// A fixed-size array for the big per-cell grids, on 2 MB-aligned memory that the kernel is asked to back with
// huge pages where it can (camera rays walk across grid rows: with 4 KB pages nearly every lookup missed the TLB).
template <class T>
class GridArray {
 public:
  void reset(size_t n);  // n default-initialised elements
  T* data() { return p_.get(); }
  const T* data() const { return p_.get(); }
  T& operator[](size_t i) { return p_.get()[i]; }
  const T& operator[](size_t i) const { return p_.get()[i]; }
  size_t size() const { return n_; }

 private:
  struct Free {
    void operator()(T* p) const;
  };
  std::unique_ptr<T, Free> p_;
  size_t n_ = 0;
};

// A heightfield sampled at cell centres: cell (r, c) centre is x = x_min + (c + 0.5) cell, y = y_max - (r + 0.5) cell,
// heights interpolated bilinearly between centres. Obstacles are finite cylinders (any axis) and oriented boxes.
struct Cylinder {
  double p0[3], p1[3], radius;
  int32_t id;
};
// A ray in grid coordinates: (ax + bx t, ay + by t) in cells (x along columns, y along rows); ibx = 1 / bx and
// iby = 1 / by (0 where the component is 0: no motion along that axis).
struct Ray {
  double ax, ay, bx, by, ibx, iby;
};
struct Box {
  double centre[3], half[3];
  double R[9];  // world_from_box rotation, row-major
  int32_t id;
};

class Heightfield {
 public:
  Heightfield(std::vector<float> heights, int64_t rows, int64_t cols, double x_min, double y_max, double cell);
  void set_obstacles(std::vector<Cylinder> cyl, std::vector<Box> box);
  // Cast n rays (origins, directions: (n, 3) row-major, directions need not be unit). Outputs: t (ray parameter,
  // NaN = no hit), normal (n, 3) unit, id (0 terrain, obstacle id, -1 none). Threads split the rays.
  void cast(const double* o, const double* d, int64_t n, double t_max, double* t_out, float* n_out, int32_t* id_out,
            int n_threads) const;
  double height(double x, double y) const;
  // Attach k float32 fields (k, rows, cols) and a uint8 label grid (rows, cols) on the heightfield's grid.
  void set_fields(const float* fields, int64_t k, const uint8_t* label);  // fields (k, rows, cols), label (rows, cols)
  // Cast n camera rays d = R ray (R row-major world_from_cam rotation) from one origin, and look up what they hit:
  // t, normal, id as in cast(); label (terrain label, 0 for obstacles and misses); fields (n, k) sampled at the hit
  // (for obstacles at (x + 0.71 z, y + 1.31 z) clamped to the grid: a texture lookup). Misses get NaN fields.
  void render(const double* origin, const double* R, const double* rays, int64_t n, double t_max, double* t_out,
              float* n_out, int32_t* id_out, uint8_t* label_out, float* fields_out, int n_threads,
              bool with_fields = true) const;
  // Only the ray parameter t of render() (NaN = no hit): no normals, no surface lookup.
  void render_depth(const double* origin, const double* R, const double* rays, int64_t n, double t_max,
                    double* t_out, int n_threads) const;
  // Colour camera image in one pass: render() as above, obstacles given their material (obstacle_material[id],
  // n_ids entries), mix 0.5 / 0.5 and albedo clip(0.75 + 0.5 (texture albedo - 0.75), 0.4, 1.6), then shaded
  // exactly as shade_rgb() below. Output uint8 (n, c).
  void render_rgb(const double* origin, const double* R, const double* rays, int64_t n, double t_max,
                  const uint8_t* obstacle_material, int64_t n_ids, const float* table, int64_t n_mat, int64_t c,
                  const double* sun, double ambient, double exposure, const float* lut, int64_t n_lut,
                  const float* sky, const float* noise, uint8_t* out, int n_threads) const;
  int64_t n_fields() const { return k_; }
  int64_t rows() const { return rows_; }
  int64_t cols() const { return cols_; }

 private:
  static constexpr int64_t kBlock = 256;  // rays per render block
  void render_block(const double* origin, const double* R, const double* rays, int64_t m, double t_max,
                    double* t_out, float* n_out, int32_t* id_out, uint8_t* label_out, float* fields_out,
                    bool with_fields) const;
  // Where a terrain hit lies: patch (i, j) and the patch-local point (u, v) in [0, 1]^2.
  struct PatchHit {
    int64_t i, j;
    double u, v;
  };
  // n_out may be nullptr: no normals computed; ph_out (optional) gets the patch of every terrain hit.
  void cast_range(const double* o, const double* d, int64_t begin, int64_t end, double t_max, double* t_out,
                  float* n_out, int32_t* id_out, PatchHit* ph_out = nullptr) const;
  // First terrain hit before t_lim: t_hit, and the patch (i, j) holding it with the hit's patch-local (u, v).
  bool cast_terrain(const double* o, const double* d, double t_lim, double& t_hit, int64_t& pi, int64_t& pj,
                    double& pu, double& pv) const;
  bool hit_patch(int64_t i, int64_t j, double u0, double v0, double bx, double by, double z0, double dz, double s_end,
                 double& s_hit) const;
  double h_grid(double gx, double gy) const;  // bilinear in grid coordinates
  GridArray<float> h_;
  int64_t rows_, cols_;
  double x_min_, y_max_, cell_, inv_cell_;
  // Block maxima of the patch corner heights for the traversal (kFine and kCoarse patches a side).
  static constexpr int64_t kFine = 4;
  static constexpr int64_t kCoarse = 32;  // a multiple of kFine
  std::vector<float> max_fine_, max_coarse_;
  int64_t frows_ = 0, fcols_ = 0, crows_ = 0, ccols_ = 0;
  float zmin_, zmax_;
  void sample_at(double x, double y, float* out) const;
  GridArray<float> fields_;
  GridArray<uint8_t> label_;
  int64_t k_ = 0;
  std::vector<Cylinder> cyl_;
  std::vector<Box> box_;
  // Bounding spheres (centre xyz, radius^2) of the obstacles: most rays miss them, and the sphere test is cheap.
  std::vector<std::array<double, 4>> cyl_bound_, box_bound_;
};

// Colour of camera hits: per pixel the material's linear endmember mix c0 + mix1 c1 + mix2 c2 (table: (M, 3, C),
// fields columns 1, 2 = mix1, mix2, column 3 = albedo), times albedo, Lambertian shading (ambient + (1 - ambient)
// max(0, n.sun)) and exposure, through a tone curve lut (L entries over [0, 1]) plus noise (n, C); misses (id < 0)
// get the sky colour. Output uint8 (n, C).
void shade_rgb(const float* table, int64_t n_mat, int64_t c, const uint8_t* label, const float* fields, int64_t k,
               const float* normals, const int32_t* ids, int64_t n, const double* sun, double ambient, double exposure,
               const float* lut, int64_t n_lut, const float* sky, const float* noise, uint8_t* out, int n_threads);

// Bilinear samples of k float32 fields (k, rows, cols) at n world points (x, y) on the same grid convention.
// Points outside the grid get NaN.
void sample_fields(const float* fields, int64_t k, int64_t rows, int64_t cols, double x_min, double y_max,
                   double cell, const double* xy, int64_t n, float* out, int n_threads);

}  // namespace groundmap
