"""One stereo pair -> rectified images, disparity, per-pixel 3-D points and a filtered cloud in the vehicle frame.

``StereoProcessor(rig, config).process(left_rgb, right_rgb)`` runs: rectify -> disparity (backend, optionally
banded to the ground) -> points in the raw left optical frame -> vehicle frame -> voxel grid -> statistical
outlier filter. The per-point arrays are those of every valid pixel *before* filtering, so later stages (VIS-NIR
fusion) can index them by pixel; they are computed when first asked for (:class:`PixelArrays`): with the compiled
core the voxel grid comes straight from the disparity image. The filtered cloud is what the point map merges.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.errors import ConfigError, InputError, RigError
from groundmap.geometry import FloatArray, check_transform
from groundmap.rig import Rig
from groundmap.stereo.backends import DisparityBackend, make_backend
from groundmap.stereo.band import DisparitySearch, ground_band_search
from groundmap.stereo.config import AUTO, StereoConfig
from groundmap.stereo.mount import resolve_stereo_config
from groundmap.stereo.points import PixelArrays, disparity_voxel_grid, statistical_outlier_filter, voxel_grid
from groundmap.stereo.rectify import StereoRectification
from groundmap.types import UInt8Image


@dataclass(frozen=True, eq=False)
class StereoResult:
    """Everything one pair gives. N = valid pixels (before filtering), M = points of the filtered cloud.

    left_rect, right_rect: (H, W, 3) or (H, W) uint8 rectified images (RGB) at full size (what the odometry reads).
    disparity_px: (h, w) float32 rectified-left disparity in px, NaN = invalid, ``x_right = x_left - d``, in the
    matched geometry (``StereoProcessor.match_rect``: (H, W) unless ``stereo.match_scale`` < 1), as are the
    rectified pixels of ``pixels`` (``pixel_left_raw_px`` is always of the full-size raw left image).
    pixels: the per-pixel arrays (:class:`PixelArrays`), each computed on first use and read through:
    points_left_m (N, 3) float64, raw left optical frame; points_vehicle_m (N, 3) float64, vehicle frame;
    rgb (N, 3) uint8 colour of each point; pixel_index (N,) int64 flat index ``v * W + u`` of each point's
    rectified left pixel (``pixel_rect_px`` (N, 2) float64 (u, v) is derived from it);
    pixel_left_raw_px (N, 2) float64 (u, v) where each point falls in the raw (distorted) left image.
    cloud_vehicle_m: (M, 3) float64 voxel means that passed the outlier filter; cloud_rgb: (M, 3) uint8;
    cloud_count: (M,) int64 raw points per voxel.
    reason: "" when points were produced, else why the result is empty.
    timings_ms: wall-clock milliseconds per step (rectify, downscale when match_scale < 1, disparity, points,
    voxel, outliers); cpu_ms: the
    process CPU time of the same steps (all threads), steadier than wall time on a shared machine. With the
    compiled core "points" only sets up the lazy per-pixel arrays and "voxel" is the one pass from disparity to
    voxel means; without it (or with ``voxel_m`` 0) "points" computes every per-pixel array.
    """

    left_rect: UInt8Image
    right_rect: UInt8Image
    disparity_px: npt.NDArray[np.float32]
    pixels: PixelArrays
    cloud_vehicle_m: FloatArray
    cloud_rgb: UInt8Image
    cloud_count: npt.NDArray[np.int64]
    reason: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)
    cpu_ms: dict[str, float] = field(default_factory=dict)

    @property
    def points_left_m(self) -> FloatArray:
        return self.pixels.points_left_m

    @property
    def points_vehicle_m(self) -> FloatArray:
        return self.pixels.points_vehicle_m

    @property
    def rgb(self) -> UInt8Image:
        return self.pixels.rgb

    @property
    def pixel_index(self) -> npt.NDArray[np.int64]:
        return self.pixels.pixel_index

    @property
    def pixel_left_raw_px(self) -> FloatArray:
        return self.pixels.pixel_left_raw_px

    @property
    def n_points(self) -> int:
        """Valid pixels (N), without computing any per-pixel array."""
        return self.pixels.n_points

    @cached_property
    def pixel_rect_px(self) -> FloatArray:
        """(N, 2) float64 (u, v) of each point in the rectified left image (computed once, on first use)."""
        w = self.disparity_px.shape[1]
        v, u = np.divmod(self.pixel_index, w)
        return np.stack([u, v], axis=1).astype(np.float64)

    @property
    def is_empty(self) -> bool:
        return self.pixels.n_points == 0

    @property
    def density(self) -> float:
        """Fraction of rectified left pixels with a valid disparity."""
        return float(np.isfinite(self.disparity_px).mean()) if self.disparity_px.size else 0.0


class _StepClock:
    """Wall and process-CPU milliseconds per named step."""

    def __init__(self) -> None:
        self.wall_ms: dict[str, float] = {}
        self.cpu_ms: dict[str, float] = {}
        self._t = time.perf_counter()
        self._c = time.process_time()

    def lap(self, name: str) -> None:
        t, c = time.perf_counter(), time.process_time()
        self.wall_ms[name] = (t - self._t) * 1e3
        self.cpu_ms[name] = (c - self._c) * 1e3
        self._t, self._c = t, c


#: The smallest matched image side ``stereo.match_scale`` may give.
MIN_MATCH_SIZE_PX = 32


def _resolve(
    config: StereoConfig, rect: StereoRectification, match_rect: StereoRectification, vehicle_from_left: FloatArray
) -> StereoConfig:
    """``config`` resolved for the matched geometry, except ``max_depth_m: auto``, which is the full-size
    camera's: the map covers the same ground at any matching scale (the height error there grows as 1/scale)."""
    if match_rect is rect or config.max_depth_m != AUTO:
        return resolve_stereo_config(config, match_rect, vehicle_from_left)
    depth = resolve_stereo_config(config, rect, vehicle_from_left).max_depth_m
    return resolve_stereo_config(config.replace(max_depth_m=depth), match_rect, vehicle_from_left)


def _check_image(img: object, name: str) -> UInt8Image:
    if not isinstance(img, np.ndarray):
        raise InputError(f"{name} image: expected a numpy array, got {type(img).__name__}")
    if img.size == 0:
        raise InputError(f"{name} image is empty (shape {img.shape})")
    if img.dtype != np.uint8:
        raise InputError(f"{name} image: expected uint8 RGB or gray, got dtype {img.dtype}; scale it to 0..255 first")
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise InputError(f"{name} image: expected shape (H, W) or (H, W, 3), got {img.shape}")
    return np.ascontiguousarray(img)


class StereoProcessor:
    """Stereo stage of one rig; build once, call :meth:`process` per pair (results do not depend on earlier pairs).

    rig: needs ``rig.stereo`` (or pass ``rectification`` for an already rectified pair) and
    ``rig.vehicle_from_left``. The ground band (``config.ground_band``/``ground_roi``) and the ``auto`` values
    (``max_depth_m``, ``max_disparity_px``) need the left camera above the ground plane of the vehicle frame;
    ``self.config`` holds them resolved (:func:`groundmap.stereo.mount.resolve_stereo_config`).
    ``self.rect`` is the full-size rectification (the odometry's), ``self.match_rect`` the matched one
    (``config.match_scale``).
    """

    def __init__(
        self,
        rig: Rig,
        config: StereoConfig | None = None,
        *,
        rectification: StereoRectification | None = None,
        backend: DisparityBackend | None = None,
    ) -> None:
        config = config if config is not None else StereoConfig()
        if rectification is None:
            if rig.stereo is None:
                raise RigError("the rig has no stereo section; the stereo stage needs both cameras' calibration")
            rectification = StereoRectification.from_rig(rig.stereo)
        self.rig = rig
        self.rect = rectification
        self.vehicle_from_left = check_transform(rig.vehicle_from_left, "rig.vehicle_from_left")
        #: the geometry the pair is matched and triangulated in (``self.rect`` unless ``config.match_scale`` < 1)
        self.match_rect = rectification.scaled(config.match_scale)
        w, h = self.match_rect.size_px
        if min(w, h) < MIN_MATCH_SIZE_PX:
            raise ConfigError(
                f"stereo.match_scale: {config.match_scale:g} of {rectification.size_px[0]}x"
                f"{rectification.size_px[1]} px gives {w}x{h} px to match; need at least {MIN_MATCH_SIZE_PX} px a side"
            )
        self.config = _resolve(config, self.rect, self.match_rect, self.vehicle_from_left)
        self.backend = backend if backend is not None else make_backend(self.config)
        self.search: DisparitySearch = ground_band_search(self.match_rect, self.vehicle_from_left, self.config)

    @classmethod
    def for_rectified(
        cls,
        size_px: tuple[int, int],
        focal_px: float,
        baseline_m: float,
        cx_px: float | None = None,
        cy_px: float | None = None,
        doffs_px: float = 0.0,
        config: StereoConfig | None = None,
        vehicle_from_left: FloatArray | None = None,
    ) -> StereoProcessor:
        """A processor for an already rectified pair (no remap); the vehicle frame defaults to the left camera."""
        rect = StereoRectification.identity(size_px, focal_px, baseline_m, cx_px, cy_px, doffs_px)
        rig = Rig(vehicle_from_left=np.eye(4) if vehicle_from_left is None else vehicle_from_left)
        return cls(rig, config, rectification=rect)

    def disparity(self, left_rect: UInt8Image, right_rect: UInt8Image) -> npt.NDArray[np.float32]:
        """Rectified pair -> (H, W) float32 disparity (NaN invalid) with this processor's search."""
        return self.backend.compute(left_rect, right_rect, self.search)

    def process(self, left_rgb: UInt8Image, right_rgb: UInt8Image) -> StereoResult:
        """Raw left/right images ((H, W, 3) RGB or (H, W) gray uint8, the rig's size) -> :class:`StereoResult`.

        Raises InputError for images of the wrong size, dtype or shape; an untextured (constant) pair or one
        with no valid disparity gives an empty result whose ``reason`` says why.
        """
        left = _check_image(left_rgb, "left")
        right = _check_image(right_rgb, "right")
        if left.ndim != right.ndim:
            raise InputError(f"left image has shape {left.shape}, right {right.shape}: both colour or both gray")
        c = self.config
        max_depth_m = c.depth_limit_m
        clock = _StepClock()
        left_r, right_r = self.rect.rectify(left, right)
        clock.lap("rectify")
        for name, img in (("left", left_r), ("right", right_r)):
            if int(img.max()) == int(img.min()):
                return self._empty(
                    left_r,
                    right_r,
                    f"{name} image is constant (value {int(img.min())}): "
                    "no texture to match; check exposure and lens cap",
                    clock,
                )
        left_m, right_m = self._match_images(left_r, right_r)
        if self.match_rect is not self.rect:
            clock.lap("downscale")
        disp = self.disparity(left_m, right_m)
        clock.lap("disparity")
        rect = self.match_rect
        pixels = PixelArrays(rect, disp, left_m, max_depth_m, self.vehicle_from_left)
        if pixels.native and c.voxel_m > 0:  # the grid straight from the disparity; per-pixel arrays when asked
            clock.lap("points")
            cloud, cloud_attr, count, n_points = disparity_voxel_grid(
                rect, disp, left_m, max_depth_m, self.vehicle_from_left, c.voxel_m
            )
        else:
            p_vehicle, rgb, n_points = pixels.points_vehicle_m, pixels.rgb, pixels.n_points
            clock.lap("points")
            if c.voxel_m > 0:
                cloud, cloud_attr, count = voxel_grid(p_vehicle, rgb, c.voxel_m)
            else:
                cloud, cloud_attr, count = p_vehicle, rgb.astype(np.float32), np.ones(len(p_vehicle), np.int64)
        if n_points == 0:
            why = "no pixel has a valid disparity (untextured or mismatched pair, or max_disparity_px too small)"
            if max_depth_m is not None and bool(np.any(np.isfinite(disp))):
                why = f"no valid pixel is within max_depth_m = {max_depth_m:g} m (see `groundmap rig show`)"
            elif max_depth_m is not None and not bool(np.any(self.search.active_rows)):
                # ground_roi matched no row: none can see ground (or an obstacle on it) within the depth limit
                why = (
                    f"no valid pixel is within max_depth_m = {max_depth_m:g} m: no image row sees ground that near "
                    "(see `groundmap rig show`)"
                )
            return self._empty(left_r, right_r, why, clock, disp, left_m)
        clock.lap("voxel")
        if c.outlier_k > 0:
            keep = statistical_outlier_filter(cloud, c.outlier_k, c.outlier_std_ratio, knn=c.outlier_knn, workers=-1)
            cloud, cloud_attr, count = cloud[keep], cloud_attr[keep], count[keep]
        clock.lap("outliers")
        cloud_rgb = np.clip(np.rint(cloud_attr), 0, 255).astype(np.uint8)
        return StereoResult(
            left_r,
            right_r,
            disp,
            pixels,
            cloud,
            cloud_rgb,
            count,
            "",
            clock.wall_ms,
            clock.cpu_ms,
        )

    def _match_images(self, left_r: UInt8Image, right_r: UInt8Image) -> tuple[UInt8Image, UInt8Image]:
        """The rectified pair at the matching scale: area averages of the full-size rectified images (the
        odometry reads those, so they are made anyway; one ``cv2.resize`` a side costs less than a second remap,
        with the same accuracy, docs/stereo.md "Matching at reduced scale")."""
        if self.match_rect is self.rect:
            return left_r, right_r
        size = self.match_rect.size_px
        return (
            np.asarray(cv2.resize(left_r, size, interpolation=cv2.INTER_AREA), np.uint8),
            np.asarray(cv2.resize(right_r, size, interpolation=cv2.INTER_AREA), np.uint8),
        )

    def _empty(
        self,
        left_r: UInt8Image,
        right_r: UInt8Image,
        reason: str,
        clock: _StepClock,
        disp: npt.NDArray[np.float32] | None = None,
        left_m: UInt8Image | None = None,
    ) -> StereoResult:
        if left_m is None:
            left_m = self._match_images(left_r, right_r)[0]
        if disp is None:
            disp = np.full(left_m.shape[:2], np.nan, np.float32)
        return StereoResult(
            left_r,
            right_r,
            disp,
            PixelArrays.empty(self.match_rect, left_m),
            np.zeros((0, 3)),
            np.zeros((0, 3), np.uint8),
            np.zeros(0, np.int64),
            reason,
            clock.wall_ms,
            clock.cpu_ms,
        )
