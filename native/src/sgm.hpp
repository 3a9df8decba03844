// Semi-global matching with a per-pixel disparity range (groundmap's native stereo matcher).
//
// Cost: centre-symmetric census 9x7 (31 bits) on grey images, Hamming distance. Aggregation: 3 paths (down,
// left-to-right, right-to-left) or 5 (also down-right, down-left) in one top-down sweep, 16-bit path costs in
// 8-lane vectors (GCC/Clang vector extensions: SSE2 on x86-64 baseline, NEON on aarch64, scalar code elsewhere).
// Every pixel searches its own range [lo, hi], its length rounded up to whole blocks of 8 disparities starting
// at any disparity (the slack split below and above); a path cost of the previous pixel outside its range counts
// as infinite, so with one range for every pixel this is ordinary SGM.
// Then winner-take-all with a uniqueness ratio, equiangular sub-pixel, left-right check. A winner at the edge of
// a pixel's range (that is not the edge of the global range) is invalid: the match may lie outside the band.
#pragma once

#include <cstddef>
#include <cstdint>

namespace pybind11 {
class module_;
}

namespace groundmap {

struct SgmParams {
  int p1 = 8;                // penalty of a 1 px disparity change along a path
  int p2 = 64;               // penalty of a larger change (> p1)
  int p2_edge = 0;           // > 0: p2 * e / (e + |grey step|) (at least p1 + 1) between pixels of a path, so
                             // disparity jumps are cheaper across intensity edges; 0 = constant p2
  int uniqueness_pct = 10;   // best must beat every disparity farther than 1 px from it by this many percent
  int disp12_max_diff = 1;   // left-right tolerance in px, < 0 = no check
  int global_lo = 0;         // the global disparity range [global_lo, global_hi] (a pixel's range is clipped)
  int global_hi = 63;
  int band_rows = 96;        // rows are matched in bands of this height (fixed: results do not depend on threads)
  int warmup_rows = 24;      // rows above a band aggregated (not output) so its downward paths start warm
  int n_paths = 5;           // 5 (down, down-right, down-left, left-right, right-left) or 3 (down and the two rows)
  int n_threads = 1;
};

// left, right: (h, w) grey uint8, row-major. lo, hi: (h, w) int16 inclusive range per pixel (hi < lo: skip).
// out: (h, w) float32 disparity of the left image (x_right = x_left - d), NaN = invalid.
// lag_out (optional, (h, w)): where out is valid, the sub-pixel fit of the two row paths alone minus out's (the
// downward paths' lag on surfaces slanted in v, plus noise); NaN elsewhere.
void sgm_disparity(const uint8_t* left, const uint8_t* right, int h, int w, const int16_t* lo, const int16_t* hi,
                   const SgmParams& params, float* out, float* lag_out = nullptr);

struct SpeckleParams {
  int invalid_fixed = -16;   // OpenCV's newVal: the 1/16 px value of an invalid pixel ((global_lo - 1) * 16)
  int max_size = 100;        // regions of at most this many pixels are removed (0: none)
  int max_diff = 32;         // neighbours whose 1/16 px values differ by at most this belong together
  int left_check_max_d = -1; // >= 0: after the filter, invalid where x - d < 0 (the match has no right pixel);
                             // d never exceeds this (the kernel's global_hi), so only columns up to it are checked
  float fill_big = 0.f;      // > 0: invalid pixels become -fill_big / +fill_big on alternate pixels (the input of
                             // the median, see native_sgm.py), else NaN
  int n_threads = 1;
};

// In place on d ((h, w) float32, NaN = invalid): OpenCV's filterSpeckles(round(16 d), invalid_fixed, max_size,
// max_diff) with the pixels it invalidates (and those at invalid_fixed) made invalid; the same pixels, bit for bit.
void disparity_speckle(float* d, int h, int w, const SpeckleParams& params);

// m[i] = NaN where |filled[i]| or |m[i]| > big / 2 (the median's fill, or a window mostly invalid).
void median_restore(float* m, const float* filled, size_t n, float big);

// Python binding of this file's kernels (called from PYBIND11_MODULE).
void bind_sgm(pybind11::module_& m);

}  // namespace groundmap
