"""The stereo stage's configuration: one frozen record, every default written once, here.

Defaults are tuned for outdoor ground seen by a forward-looking, downward-tilted stereo camera at 640x480 and
checked on the real Middlebury 2014 "Motorcycle" pair (docs/stereo.md gives the numbers and how they were
measured). Penalties are given per channel and per block pixel, so they keep their meaning when the block size
or the number of colour channels changes: OpenCV's ``P1 = p1 * channels * block_size_px**2``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from groundmap.config import section_from_dict, section_to_dict
from groundmap.errors import ConfigError
from groundmap.stereo.points import KnnMethod

#: The value of a key that follows from the rig (``max_depth_m``, ``max_disparity_px``): resolved by
#: :func:`groundmap.stereo.mount.resolve_stereo_config` when the stage is built for a rig.
AUTO = "auto"


class SgbmMode(StrEnum):
    """OpenCV StereoSGBM aggregation modes."""

    SGBM = "sgbm"  # 5 directions, single pass
    HH = "hh"  # full 8-direction Hirschmuller 2008 (most memory: W*H*D costs)
    THREE_WAY = "3way"  # 3 directions, multithreaded: fastest
    HH4 = "hh4"  # 4 directions


@dataclass(frozen=True)
class StereoConfig:
    """Disparity matcher, ground band, point filters. ``from_dict``/``to_dict`` for YAML.

    Matcher (OpenCV StereoSGBM semantics):
      backend: name in ``groundmap.stereo.BACKENDS``.
      mode: one of :class:`SgbmMode` values.
      min_disparity_px / max_disparity_px: full search range [min, max] (the count is rounded up to 16).
        max_disparity_px: auto = the disparity of the nearest ground the image sees plus band_above_px, the range a
        multiple of 16, at least 64 (docs/stereo.md "Mount geometry").
      block_size_px: odd matching block edge.
      p1, p2: smoothness penalties per channel and block pixel for a 1 px / larger disparity change (p2 > p1).
      uniqueness_ratio_pct: best cost must beat the second best by this many percent.
      speckle_window_px / speckle_range_px: connected regions smaller than the window whose disparity varies by
        at most the range are removed (0 window = off).
      disp12_max_diff_px: left-right consistency tolerance in px (< 0 = off).
      prefilter_cap: clip of the x-derivative prefilter.
      pad_left: pad both images on the left by the search range so the left image's first columns get a
        disparity too (OpenCV leaves a band of ``min+num`` columns invalid otherwise).
    Ground band (item 3 of issue 4):
      ground_band: search each row only around the ground plane's expected disparity.
      ground_roi: skip rows that are entirely above the ground's horizon (their disparity is NaN), and with a
        depth limit the rows where no point up to band_obstacle_height_m above the ground can lie within
        max_depth_m (ground only: taller things in those rows are not matched).
      ground_height_m: height of the ground plane in the vehicle frame (z up).
      band_below_px: room below the ground disparity (farther than the ground: holes, slope, pitch).
      band_obstacle_height_m: the band reaches up to the disparity of a point this high above the ground.
      band_above_px: extra margin above that.
      band_strip_rows: granularity of the strips (rows) the band is matched in, one OpenCV call per strip;
        band_overlap_rows: context rows matched above and below each strip.
      band_edge_fraction: if more than this fraction of a strip's valid pixels sit at the band's upper edge
        (something taller or closer than the band allows), the strip is matched again over the full range.
    Native matcher (``backend: native-sgm``, docs/stereo.md "Native SGM"; census costs are 0..31 per pixel):
      native_p1 / native_p2: path penalties of a 1 px / larger disparity step; native_p2_edge: > 0 lowers p2
        across grey steps to ``p2 * e / (e + step)``, 0 = constant.
      native_uniqueness_pct / native_lr_max_diff_px: uniqueness ratio and left-right tolerance (< 0 = off) of the
        native matcher (the speckle filter is speckle_window_px / speckle_range_px, as for OpenCV).
      native_widen_margin_px: with the ground band, each pixel searches the span of the disparities a
        quarter-resolution full-range pass finds within 2 coarse pixels, plus this margin each side (the ground
        band [d_ground - band_below_px, d_ground + band_above_px] where that pass found nothing).
      native_paths: aggregation paths, 3 (down, left-right, right-left) or 5 (also the two down diagonals).
      native_band_uniqueness_pct / native_band_lr_max_diff_px: uniqueness and left-right tolerance of the fine
        pass of the ground band (stricter than the full search's: within narrow ranges fewer candidates compete
        in the left-right check).
      native_median_px: 0 (off), 3 or 5: median filter of the native disparity (after the speckle filter). One
        pixel's census costs alone set its sub-pixel position, so neighbours scatter (0.10 px pixel-to-pixel
        against OpenCV's 0.03 with its 5x5 block cost): 60 % more voxels, each a noisy thermal / VIS-NIR sample.
    Resolution:
      match_scale: the pair is matched at this fraction of its size (within (0, 1]; 1 = full size, 0.5 = half
        the width and height, a quarter of the pixels): the full-size rectified images are area-downscaled for
        the matcher and the points are triangulated with the scaled camera (same depth, docs/stereo.md "Matching
        at reduced scale"); the odometry and the full-size rectified images it reads are unchanged. The
        matcher's pixel keys (max_disparity_px, band_*_px, speckle_*_px, native_*_px) are pixels of the matched
        images; max_depth_m: auto is the full-size camera's.
    Points:
      max_depth_m: drop points farther than this along the optical axis (None = keep all; auto = the depth where a
        0.1 px disparity error gives target_height_error_m of height error on the ground, from the rig's mount:
        ``target * f * B / (camera height * 0.1 px)``, at least 5 m, docs/stereo.md "Mount geometry";
        `groundmap rig show` prints it).
      target_height_error_m: the height error max_depth_m: auto is stated for.
      voxel_m: voxel edge of the thinning grid (positions and attributes are averaged per voxel).
      outlier_k / outlier_std_ratio: statistical filter on the voxelised cloud: a point is kept when its mean
        distance to its k nearest neighbours is at most mean + std_ratio * std over the cloud.
      outlier_knn: k-NN implementation of that filter (:class:`KnnMethod`: native, the compiled core's exact grid
        search on all cores, pykdtree, or scipy cKDTree on all cores): same result.
    """

    backend: str = "opencv-sgbm"
    mode: SgbmMode = SgbmMode.THREE_WAY
    min_disparity_px: int = 0
    max_disparity_px: int | str = 64
    block_size_px: int = 5
    p1: float = 4.0
    p2: float = 16.0
    uniqueness_ratio_pct: int = 10
    speckle_window_px: int = 100
    speckle_range_px: int = 2
    disp12_max_diff_px: int = 1
    prefilter_cap: int = 63
    pad_left: bool = True
    ground_band: bool = False
    ground_roi: bool = False
    ground_height_m: float = 0.0
    band_below_px: float = 4.0
    band_obstacle_height_m: float = 0.5
    band_above_px: float = 4.0
    band_strip_rows: int = 16
    band_overlap_rows: int = 8
    band_edge_fraction: float = 0.001
    native_p1: int = 12
    native_p2: int = 128
    native_p2_edge: int = 8
    native_uniqueness_pct: int = 3
    native_lr_max_diff_px: int = 2
    native_widen_margin_px: float = 3.0
    native_paths: int = 3
    native_band_uniqueness_pct: int = 20
    native_band_lr_max_diff_px: int = 1
    native_median_px: int = 5
    match_scale: float = 1.0
    max_depth_m: float | str | None = 5.0
    target_height_error_m: float = 0.02
    voxel_m: float = 0.02
    outlier_k: int = 8
    outlier_std_ratio: float = 2.0
    outlier_knn: KnnMethod = KnnMethod.NATIVE

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"stereo.{name}: {why}, got {getattr(self, name)!r}")

        for name, kind in (("mode", SgbmMode), ("outlier_knn", KnnMethod)):
            try:  # a plain string (Python callers) becomes the member
                object.__setattr__(self, name, kind(getattr(self, name)))
            except ValueError as err:
                raise bad(name, f"must be one of {[m.value for m in kind]}") from err
        if self.block_size_px < 1 or self.block_size_px % 2 == 0:
            raise bad("block_size_px", "must be an odd number >= 1")
        if isinstance(self.max_disparity_px, str):
            if self.max_disparity_px != AUTO:
                raise bad("max_disparity_px", f"must be an integer or {AUTO!r}")
        elif self.max_disparity_px <= self.min_disparity_px:
            raise bad("max_disparity_px", f"must be larger than min_disparity_px ({self.min_disparity_px})")
        if not (0 <= self.p1 < self.p2):
            raise bad("p2", f"must be larger than p1 ({self.p1}) and p1 >= 0")
        if not 0 <= self.uniqueness_ratio_pct <= 100:
            raise bad("uniqueness_ratio_pct", "must be within 0..100")
        if self.speckle_window_px < 0 or self.speckle_range_px < 0:
            raise bad("speckle_window_px", "speckle window and range must be >= 0")
        if not 1 <= self.prefilter_cap <= 63:
            raise bad("prefilter_cap", "must be within 1..63")
        if self.band_below_px < 0 or self.band_above_px < 0:
            raise bad("band_below_px", "band margins must be >= 0")
        if self.band_obstacle_height_m < 0:
            raise bad("band_obstacle_height_m", "must be >= 0")
        if self.band_strip_rows < 1 or self.band_overlap_rows < 0:
            raise bad("band_strip_rows", "strip rows must be >= 1 and overlap >= 0")
        if not 0 < self.band_edge_fraction <= 1:
            raise bad("band_edge_fraction", "must be within (0, 1]")
        if not 0 <= self.native_p1 < self.native_p2 <= 4096:
            raise bad("native_p2", f"must be larger than native_p1 ({self.native_p1}) and at most 4096, p1 >= 0")
        if self.native_p2_edge < 0:
            raise bad("native_p2_edge", "must be >= 0 (0 = constant p2)")
        if not 0 <= self.native_uniqueness_pct <= 99:
            raise bad("native_uniqueness_pct", "must be within 0..99")
        if not 0 <= self.native_band_uniqueness_pct <= 99:
            raise bad("native_band_uniqueness_pct", "must be within 0..99")
        if self.native_paths not in (3, 5):
            raise bad("native_paths", "must be 3 (down, left-right, right-left) or 5 (also the two down diagonals)")
        if self.native_median_px not in (0, 3, 5):
            raise bad("native_median_px", "must be 0 (off), 3 or 5")
        if not self.native_widen_margin_px >= 0:
            raise bad("native_widen_margin_px", "must be >= 0")
        if isinstance(self.match_scale, bool) or not (
            isinstance(self.match_scale, (int, float)) and 0.0 < self.match_scale <= 1.0
        ):
            raise bad("match_scale", "must be a number within (0, 1], e.g. 0.5 (1 = full resolution)")
        if isinstance(self.max_depth_m, str):
            if self.max_depth_m != AUTO:
                raise bad("max_depth_m", f"must be a number > 0, {AUTO!r} or None")
        elif self.max_depth_m is not None and not self.max_depth_m > 0:
            raise bad("max_depth_m", f"must be a number > 0, {AUTO!r} or None")
        if not self.target_height_error_m > 0:
            raise bad("target_height_error_m", "must be > 0")
        if not self.voxel_m >= 0:
            raise bad("voxel_m", "must be >= 0 (0 = no voxel grid)")
        if self.outlier_k < 0:
            raise bad("outlier_k", "must be >= 0 (0 = no statistical filter)")
        if not self.outlier_std_ratio > 0:
            raise bad("outlier_std_ratio", "must be > 0")

    @property
    def is_resolved(self) -> bool:
        """No ``auto`` value is left (the matcher can be built)."""
        return AUTO not in (self.max_depth_m, self.max_disparity_px)

    @property
    def depth_limit_m(self) -> float | None:
        """max_depth_m of a resolved configuration (None = no limit)."""
        if isinstance(self.max_depth_m, str):
            raise ConfigError("stereo.max_depth_m: auto is resolved from the rig (StereoProcessor) before use")
        return self.max_depth_m

    @property
    def num_disparities(self) -> int:
        """OpenCV's numDisparities: the search length rounded up to a multiple of 16."""
        if isinstance(self.max_disparity_px, str):
            raise ConfigError("stereo.max_disparity_px: auto is resolved from the rig (StereoProcessor) before use")
        n = self.max_disparity_px - self.min_disparity_px
        return int(-(-n // 16) * 16)

    def replace(self, **changes: Any) -> StereoConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return section_to_dict(self)

    @classmethod
    def from_dict(cls, d: Any, where: str = "stereo") -> StereoConfig:
        """Build from a mapping; missing keys take the defaults, unknown keys and wrong types raise ConfigError."""
        return section_from_dict(cls, d, where)
