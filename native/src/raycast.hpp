// Ray casting of a heightfield terrain with analytic obstacles (the simulator's renderer core).
#pragma once
#include <algorithm>
#include <array>
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <memory>
#include <vector>

namespace groundmap {

// Columns of the surface fields attached with Heightfield::set_fields (groundmap.sim.terrain.FIELD_NAMES).
enum Field : int64_t { kHeight = 0, kMix1 = 1, kMix2 = 2, kAlbedo = 3, kTemperature = 4 };

// How an obstacle looks: the one definition of these rules (render() applies them; the simulator's VIS-NIR path,
// which casts in Python, calls them through the binding). The surface fields at an obstacle hit (x, y, z) come
// from a texture lookup into the terrain's fields at obstacle_texture_xy(x, y, z); then mix1 = mix2 =
// kObstacleMix, albedo = obstacle_albedo(texture albedo) and temperature = obstacle_temperature(the obstacle's
// own temperature, texture albedo, z). T is float in the renderer, double in the VIS-NIR path.
constexpr float kObstacleMix = 0.5f;
inline void obstacle_texture_xy(double x, double y, double z, double& tx, double& ty) {
  tx = x + 0.71 * z;
  ty = y + 1.31 * z;
}
template <class T>
inline T obstacle_albedo(T texture_albedo) {
  return std::clamp(T(0.75) + T(0.5) * (texture_albedo - T(0.75)), T(0.4), T(1.6));
}
template <class T>
inline T obstacle_temperature(T own_degc, T texture_albedo, T z) {
  return own_degc + T(0.6) * (texture_albedo - T(1)) + T(0.2) * z;
}

// Obstacle surface patterns (set_obstacle_looks' pattern, per id). kPatternTexture: the terrain texture lookup
// above. kPatternFacade (boxes only): a building's face in its own coordinates, u along the face and h above the
// box's bottom: rendered plaster (value noise at 6 and 25 cm) with a regular grid of windows (1.2 m x 1.4 m,
// every 2.8 m along, storeys of 3 m, sill 0.9 m; dark glass in a light 8 cm frame): the long-lived, far and
// repetitive structure a car's cameras see in a street. Its albedo replaces obstacle_albedo().
enum ObstaclePattern : uint8_t { kPatternTexture = 0, kPatternFacade = 1 };
double facade_albedo(double u, double h, int32_t id);

// How camera hits become colours (shade_rgb below): per material the linear endmember-mix coefficients
// table (n_mat, 3, c) (c0, c1, c2 per channel), the unit sun direction, the ambient share, the exposure, a tone
// curve lut (over linear [0, 1] -> DN) and the sky's linear colour (c,).
struct Shading {
  Shading(std::vector<float> table, int64_t n_mat, int64_t c, const double* sun, double ambient, double exposure,
          std::vector<float> lut, std::vector<float> sky);
  std::vector<float> table;
  int64_t n_mat, c;
  double sun[3];
  double ambient, exposure;
  std::vector<float> lut;
  std::vector<float> sky;
};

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
  // What each obstacle id is made of: material[id] (its terrain label) and its own temperature_degc[id], n_ids
  // entries (ids beyond get material 0 and 0 degC).
  void set_obstacle_looks(std::vector<uint8_t> material, std::vector<float> temperature_degc,
                          std::vector<uint8_t> pattern = {});
  // Cast n camera rays d = R ray (R row-major world_from_cam rotation) from one origin, and look up what they hit:
  // t, normal, id as in cast(); label (the terrain label, the obstacle's material, 0 for misses); fields (n, k)
  // sampled at the hit (for obstacles the texture lookup and the rules of obstacle_albedo() and friends above).
  // Misses get NaN fields.
  void render(const double* origin, const double* R, const double* rays, int64_t n, double t_max, double* t_out,
              float* n_out, int32_t* id_out, uint8_t* label_out, float* fields_out, int n_threads,
              bool with_fields = true) const;
  // Only the ray parameter t of render() (NaN = no hit): no normals, no surface lookup.
  void render_depth(const double* origin, const double* R, const double* rays, int64_t n, double t_max,
                    double* t_out, int n_threads) const;
  // Colour camera image in one pass: render() as above, then shaded exactly as shade_rgb() below, noise (n, c)
  // DN added after the tone curve. Output uint8 (n, c).
  void render_rgb(const double* origin, const double* R, const double* rays, int64_t n, double t_max,
                  const Shading& shading, const float* noise, uint8_t* out, int n_threads) const;
  int64_t n_fields() const { return k_; }
  int64_t rows() const { return rows_; }
  int64_t cols() const { return cols_; }

 private:
  static constexpr int64_t kBlock = 256;  // rays per render block
  void render_block(const double* origin, const double* R, const double* rays, int64_t m, double t_max,
                    double* t_out, float* n_out, int32_t* id_out, uint8_t* label_out, float* fields_out,
                    bool with_fields) const;
  void apply_obstacle_look(int32_t id, double z, uint8_t& label, float* f) const;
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
  std::vector<uint8_t> obstacle_material_, obstacle_pattern_;
  std::vector<int64_t> box_of_id_;  // index into box_ of each obstacle id (-1: not a box)
  std::vector<float> obstacle_degc_;
  // Bounding spheres (centre xyz, radius^2) of the obstacles: most rays miss them, and the sphere test is cheap.
  std::vector<std::array<double, 4>> cyl_bound_, box_bound_;
};

// Colour of camera hits: per pixel the material's linear endmember mix c0 + mix1 c1 + mix2 c2 (fields columns
// kMix1, kMix2), times the albedo (column kAlbedo), Lambertian shading (ambient + (1 - ambient) max(0, n.sun)) and
// exposure, through the tone curve plus noise (n, c); misses (id < 0) get the sky colour. Output uint8 (n, c).
void shade_rgb(const Shading& shading, const uint8_t* label, const float* fields, int64_t k, const float* normals,
               const int32_t* ids, int64_t n, const float* noise, uint8_t* out, int n_threads);

// Bilinear samples of k float32 fields (k, rows, cols) at n world points (x, y) on the same grid convention.
// Points outside the grid get NaN.
void sample_fields(const float* fields, int64_t k, int64_t rows, int64_t cols, double x_min, double y_max,
                   double cell, const double* xy, int64_t n, float* out, int n_threads);

}  // namespace groundmap
