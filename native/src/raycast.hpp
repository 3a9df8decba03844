// Ray casting of a heightfield terrain with analytic obstacles (the simulator's renderer core).
#pragma once
#include <cstdint>
#include <vector>

namespace groundmap {

// A heightfield sampled at cell centres: cell (r, c) centre is x = x_min + (c + 0.5) cell, y = y_max - (r + 0.5) cell,
// heights interpolated bilinearly between centres. Obstacles are finite cylinders (any axis) and oriented boxes.
struct Cylinder {
  double p0[3], p1[3], radius;
  int32_t id;
};
struct Box {
  double centre[3], half[3];
  double R[9];  // world_from_box rotation, row-major
  int32_t id;
};

class Heightfield {
 public:
  Heightfield(std::vector<float> heights, int64_t rows, int64_t cols, double x_min, double y_max, double cell,
              int64_t tile);
  void set_obstacles(std::vector<Cylinder> cyl, std::vector<Box> box);
  // Cast n rays (origins, directions: (n, 3) row-major, directions need not be unit). Outputs: t (ray parameter,
  // NaN = no hit), normal (n, 3) unit, id (0 terrain, obstacle id, -1 none). Threads split the rays.
  void cast(const double* o, const double* d, int64_t n, double t_max, double* t_out, float* n_out, int32_t* id_out,
            int n_threads) const;
  double height(double x, double y) const;

 private:
  void cast_range(const double* o, const double* d, int64_t begin, int64_t end, double t_max, double* t_out,
                  float* n_out, int32_t* id_out) const;
  bool cast_terrain(const double* o, const double* d, double t_lim, double& t_hit) const;
  double h_grid(double gx, double gy) const;  // bilinear in grid coordinates
  std::vector<float> h_;
  int64_t rows_, cols_;
  double x_min_, y_max_, cell_;
  int64_t tile_, trows_, tcols_;
  std::vector<float> tmin_, tmax_;
  float zmin_, zmax_;
  std::vector<Cylinder> cyl_;
  std::vector<Box> box_;
};

// Bilinear samples of k float32 fields (k, rows, cols) at n world points (x, y) on the same grid convention.
// Points outside the grid get NaN.
void sample_fields(const float* fields, int64_t k, int64_t rows, int64_t cols, double x_min, double y_max,
                   double cell, const double* xy, int64_t n, float* out, int n_threads);

}  // namespace groundmap
