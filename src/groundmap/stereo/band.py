"""Where the ground can be in disparity: a per-row search band from the rig's mounting.

A plane ``n . p = c`` in the rectified left frame (``c < 0`` when the camera is above it) has, at rectified
pixel (u, v), depth ``z = c / (n . K^-1 [u, v, 1])`` and so disparity
``d(u, v) = f B / z - doffs = (f B / c) (n . K^-1 [u, v, 1]) - doffs``: linear in u and v. The ground is the
plane ``z_vehicle = ground_height_m``. A point ``H`` above the ground lies on the parallel plane
``c' = c + H`` (H < camera height), whose disparity at the same pixel is ``(d + doffs) c / (c + H) - doffs``:
obstacles are *closer* than the ground behind them at the same row, so the band reaches far above the ground
disparity and only a little below it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.geometry import FloatArray, invert
from groundmap.stereo.config import StereoConfig
from groundmap.stereo.mount import MountGeometry
from groundmap.stereo.rectify import StereoRectification

IntRows = npt.NDArray[np.int32]


@dataclass(frozen=True, eq=False)
class GroundPlane:
    """The ground plane in the rectified left frame: unit normal ``normal_rect`` (3,) towards the camera's side
    and offset ``offset_m`` such that ``normal_rect . p_rect = offset_m`` on the ground (< 0: camera above)."""

    normal_rect: FloatArray
    offset_m: float

    @property
    def camera_height_m(self) -> float:
        return -self.offset_m

    @classmethod
    def from_rig(
        cls, rect: StereoRectification, vehicle_from_left: FloatArray, ground_height_m: float = 0.0
    ) -> GroundPlane:
        """Ground ``z_vehicle = ground_height_m`` seen from the rectified left camera."""
        vehicle_from_rect = vehicle_from_left @ invert(rect.rect_from_left)
        R = vehicle_from_rect[:3, :3]
        t = vehicle_from_rect[:3, 3]
        normal = R[2, :].copy()  # e_z of the vehicle frame, expressed in the rectified frame
        offset = float(ground_height_m - t[2])
        if offset >= 0:
            raise InputError(
                f"ground band: the left camera is not above the ground (height {-offset:.3f} m over "
                f"z_vehicle = {ground_height_m} m); check rig.vehicle_from_left or ground_height_m"
            )
        return cls(normal, offset)

    def disparity_px(self, rect: StereoRectification) -> npt.NDArray[np.float64]:
        """(H, W) float64 expected ground disparity per rectified left pixel; NaN above the horizon."""
        w, h = rect.size_px
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(rect.K_rect).T
        s = rays @ self.normal_rect  # < 0 below the horizon
        inv_z = s / self.offset_m
        d = rect.focal_px * rect.baseline_m * inv_z - rect.doffs_px
        return np.where(inv_z > 0, d, np.nan)


@dataclass(frozen=True, eq=False)
class DisparitySearch:
    """Per-row disparity search range of the rectified left image: rows with ``hi < lo`` are skipped (NaN).

    lo_px, hi_px: (H,) int32 inclusive bounds in px.
    ground_disparity_px: with the ground band, (H, W) float32 expected ground disparity of each pixel (NaN above
    the horizon), for backends that search per pixel (native-sgm); None = search the rows' ranges.
    """

    lo_px: IntRows
    hi_px: IntRows
    ground_disparity_px: npt.NDArray[np.float32] | None = None

    @classmethod
    def full(cls, height_px: int, config: StereoConfig) -> DisparitySearch:
        lo = np.full(height_px, config.min_disparity_px, np.int32)
        return cls(lo, lo + np.int32(config.num_disparities - 1))

    @property
    def active_rows(self) -> npt.NDArray[np.bool_]:
        return self.hi_px >= self.lo_px

    def candidates(self) -> int:
        """Number of (pixel row, disparity) pairs searched per image column."""
        return int(np.sum(np.maximum(self.hi_px - self.lo_px + 1, 0)))


def ground_band_search(
    rect: StereoRectification, vehicle_from_left: FloatArray, config: StereoConfig
) -> DisparitySearch:
    """The per-row search of ``config.ground_band`` / ``config.ground_roi`` (see the module docstring).

    Rows below the horizon search ``[min_u(d_g) - band_below_px, max_u(d_obstacle) + band_above_px]``, clipped to
    the full range, where ``d_obstacle`` is the disparity of a point ``band_obstacle_height_m`` above the ground.
    Rows crossing or above the horizon search the full range, or are skipped with ``ground_roi``. With
    ``ground_roi`` and a depth limit, rows above the first one where a point up to ``band_obstacle_height_m``
    above the ground can lie within ``max_depth_m`` are skipped too (:meth:`MountGeometry.row_within_depth`).
    """
    h = rect.size_px[1]
    full = DisparitySearch.full(h, config)
    if not (config.ground_band or config.ground_roi):
        return full
    plane = GroundPlane.from_rig(rect, vehicle_from_left, config.ground_height_m)
    d_ground = plane.disparity_px(rect)
    below_horizon = np.all(np.isfinite(d_ground), axis=1)
    above_horizon = np.all(~np.isfinite(d_ground), axis=1)
    lo = full.lo_px.copy()
    hi = full.hi_px.copy()
    if config.ground_band:
        rows = below_horizon
        dg = d_ground[rows]
        c = plane.offset_m
        obstacle_h = min(config.band_obstacle_height_m, 0.95 * plane.camera_height_m)
        d_obst = (dg + rect.doffs_px) * c / (c + obstacle_h) - rect.doffs_px
        band_lo = np.floor(dg.min(axis=1) - config.band_below_px)
        band_hi = np.ceil(d_obst.max(axis=1) + config.band_above_px)
        lo[rows] = np.clip(band_lo, full.lo_px[0], full.hi_px[0]).astype(np.int32)
        hi[rows] = np.clip(band_hi, full.lo_px[0], full.hi_px[0]).astype(np.int32)
    first_row = 0
    if config.ground_roi:
        # Skip rows wholly above the horizon, keeping a margin of rows for obstacles that rise above it.
        first_row = int(np.argmax(~above_horizon)) if np.any(~above_horizon) else h
    max_depth_m = config.depth_limit_m
    if config.ground_roi and max_depth_m is not None:
        mount = MountGeometry.from_rectification(rect, vehicle_from_left, config.ground_height_m)
        first_row = max(first_row, mount.row_within_depth(max_depth_m, config.band_obstacle_height_m))
    skip = np.arange(h) < first_row
    lo[skip] = 0
    hi[skip] = -1
    ground = d_ground.astype(np.float32) if config.ground_band else None
    return DisparitySearch(lo, hi, ground)
