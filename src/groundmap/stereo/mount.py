"""Where the stereo camera sits over the ground, and what that means for the map (docs/stereo.md "Mount geometry").

One home for the mount's geometry, used by the stereo configuration's ``auto`` values
(:func:`resolve_stereo_config`) and by ``groundmap rig show``: the ground plane ``z_vehicle = ground_height_m``
seen from a camera frame (``vehicle_from_cam``), the camera's height and pitch above it, the horizon row, the
image's ground footprint and the depth at which a disparity error gives a stated height error.

Height error of a ground point (derivation in docs/stereo.md): depth ``z = f B / d`` so a disparity error
``dd`` moves the point along its ray by ``dz = z**2 dd / (f B)`` in depth. A point on the ray ``p = z r``
(``r = K^-1 [u, v, 1]``, ``r_z = 1``) rises by ``n . r`` per metre of depth, and on the ground ``n . p = -h``
(camera ``h`` above it) gives ``|n . r| = h / z``: the height error is ``dh = h z dd / (f B)``, linear in depth.
Through the image centre (``r`` the optical axis) ``|n . r| = sin(pitch)`` and this is the familiar
``z**2 dd sin(pitch) / (f B)`` with ``z = h / sin(pitch)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from groundmap.errors import ConfigError, InputError
from groundmap.geometry import FloatArray, invert
from groundmap.rig import Rig
from groundmap.stereo.config import AUTO, StereoConfig
from groundmap.stereo.rectify import StereoRectification

#: The disparity error the automatic depth limit is stated for (px): a good sub-pixel matcher's typical error on
#: textured ground (docs/stereo.md measures 0.03-0.10 px).
DISPARITY_ERROR_PX = 0.1
#: ``max_depth_m: auto`` is never shorter than this (the fixed limit before it): the rover's 2 cm depth is 4.45 m
#: (demo profile) while its image sees ground to 4.54 m, and without the floor its run would change (3 % fewer
#: map cells, the farthest, at 2.0-2.25 cm height error). The target only ever extends the limit, for a car or
#: a tractor whose target depth is tens of metres; set a number to go below it.
AUTO_MIN_MAX_DEPTH_M = 5.0
#: ``max_depth_m: auto`` never reaches farther than the farthest flat ground the image sees times this (when the
#: horizon is out of view): along a ray nothing beyond its ground point can be seen (it would be under the
#: ground), so a longer limit only keeps noise, and it cost the paper rig 12-22 % more CPU a run for 0.04 % more
#: map points (11.1 m against 5.0; docs/stereo.md). 1.1 is ~1 deg of pitch or rising ground at the top row.
AUTO_FARTHEST_GROUND_MARGIN = 1.1
#: ``max_disparity_px: auto`` never searches less than this (today's fixed range): with the ground band the full
#: range is searched only at quarter resolution (16 candidates), so a narrower one saves next to nothing, and the
#: rover keeps its figures.
AUTO_MIN_MAX_DISPARITY_PX = 64


@dataclass(frozen=True, eq=False)
class MountGeometry:
    """A camera over the ground plane.

    K: (3, 3) intrinsics of the images matched (rectified for a stereo rig); size_px (width, height);
    vehicle_from_cam (4, 4): the camera's optical frame in the vehicle frame (z up); focal_px, baseline_m: of
    the stereo pair (baseline 0 = a single camera); ground_height_m: the ground plane ``z_vehicle`` of it.
    normal_cam: (3,) unit normal of the ground pointing up, in the camera frame; camera_height_m: the camera
    centre's height above the ground plane (<= 0: not above it).
    """

    K: FloatArray
    size_px: tuple[int, int]
    vehicle_from_cam: FloatArray
    focal_px: float
    baseline_m: float
    doffs_px: float = 0.0
    ground_height_m: float = 0.0

    @classmethod
    def from_rectification(
        cls, rect: StereoRectification, vehicle_from_left: FloatArray, ground_height_m: float = 0.0
    ) -> MountGeometry:
        """The rectified left camera (the images the matcher sees) of a rig mounted at ``vehicle_from_left``."""
        vehicle_from_rect = np.asarray(vehicle_from_left, np.float64) @ invert(rect.rect_from_left)
        return cls(
            np.asarray(rect.K_rect, np.float64),
            rect.size_px,
            vehicle_from_rect,
            rect.focal_px,
            rect.baseline_m,
            rect.doffs_px,
            ground_height_m,
        )

    @classmethod
    def from_rig(cls, rig: Rig, ground_height_m: float = 0.0) -> MountGeometry:
        """The rig's rectified left camera; raises InputError when the rig has no stereo pair."""
        if rig.stereo is None:
            raise InputError("the rig has no stereo section: no mount geometry for the stereo map")
        return cls.from_rectification(StereoRectification.from_rig(rig.stereo), rig.vehicle_from_left, ground_height_m)

    # ------------------------------------------------------------------ the plane
    @property
    def normal_cam(self) -> FloatArray:
        return np.asarray(self.vehicle_from_cam[2, :3], np.float64)  # vehicle e_z in the camera frame

    @property
    def camera_height_m(self) -> float:
        return float(self.vehicle_from_cam[2, 3] - self.ground_height_m)

    @property
    def is_above_ground(self) -> bool:
        return self.camera_height_m > 0

    @property
    def pitch_down_deg(self) -> float:
        """Angle of the optical axis below the ground plane (positive: looking down)."""
        return float(np.degrees(np.arcsin(np.clip(-self.normal_cam[2], -1.0, 1.0))))

    @property
    def roll_deg(self) -> float:
        """Rotation of the image rows about the optical axis against the ground plane (positive: the image's
        right side lower)."""
        n = self.normal_cam
        return float(np.degrees(np.arctan2(-n[0], -n[1]))) + 0.0  # no "-0.00"

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical fields of view of the matched images (from K and the size)."""
        w, h = self.size_px
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        hfov = np.degrees(np.arctan(cx / fx + 0.0) + np.arctan((w - cx) / fx))
        vfov = np.degrees(np.arctan(cy / fy) + np.arctan((h - cy) / fy))
        return float(hfov), float(vfov)

    def _slope(self, u: FloatArray, v: FloatArray) -> FloatArray:
        """``n . K^-1 [u, v, 1]``: the rise of the pixel's ray per metre of depth (< 0: towards the ground)."""
        rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(self.K).T
        return np.asarray(rays @ self.normal_cam, np.float64)

    def horizon_row_px(self) -> float | None:
        """Image row of the ground plane's horizon at the principal column (None: the horizon is parallel to
        the columns, e.g. a camera looking straight down); rows below it see the ground."""
        a = np.linalg.inv(self.K).T @ self.normal_cam  # slope = a . (u, v, 1)
        if abs(a[1]) < 1e-12:
            return None
        return float(-(a[0] * self.K[0, 2] + a[2]) / a[1])

    def ground_depth_m(self, u: FloatArray, v: FloatArray, height_m: float = 0.0) -> FloatArray:
        """Depth along the optical axis where pixel (u, v) sees the plane ``height_m`` above the ground; NaN at or
        above that plane's horizon (and for a camera not above the plane)."""
        s = self._slope(np.asarray(u, np.float64), np.asarray(v, np.float64))
        c = -(self.camera_height_m - height_m)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = c / s
        return np.where((s < 0) & (c < 0), z, np.nan)

    def farthest_ground_depth_m(self) -> float | None:
        """The largest depth at which a pixel of the image sees the flat ground (None: the horizon is in view,
        the ground reaches to infinity). The farthest ground is on the image's border: its edges suffice."""
        w, h = self.size_px
        u = np.concatenate([np.arange(w, dtype=np.float64), np.zeros(h), np.full(h, w - 1.0)])
        v = np.concatenate([np.zeros(w), np.arange(h, dtype=np.float64), np.arange(h, dtype=np.float64)])
        z = self.ground_depth_m(u, v)
        return float(np.max(z)) if np.all(np.isfinite(z)) else None

    def row_within_depth(self, max_depth_m: float, height_m: float) -> int:
        """The first image row where some pixel sees a point at most ``height_m`` above the ground within
        ``max_depth_m`` (rows above it cannot contribute to a map of that depth); the image height if none."""
        w, h = self.size_px
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        z = self.ground_depth_m(u, v, min(height_m, 0.95 * self.camera_height_m))
        with np.errstate(invalid="ignore"):
            ok = np.any(z <= max_depth_m, axis=1)
        return int(np.argmax(ok)) if np.any(ok) else h

    # ------------------------------------------------------------------ errors
    def height_error_m(self, depth_m: float, disparity_error_px: float = DISPARITY_ERROR_PX) -> float:
        """Height error of a ground point at ``depth_m`` from a disparity error: ``h z dd / (f B)``."""
        return float(self.camera_height_m * depth_m * disparity_error_px / (self.focal_px * self.baseline_m))

    def depth_for_height_error(self, target_m: float, disparity_error_px: float = DISPARITY_ERROR_PX) -> float:
        """Depth at which ``disparity_error_px`` gives ``target_m`` of height error on the ground."""
        if not self.is_above_ground or self.baseline_m <= 0:
            raise InputError(
                f"the left camera is not above the ground plane (height {self.camera_height_m:.3f} m) or there "
                "is no baseline: no depth for a height error"
            )
        return float(target_m * self.focal_px * self.baseline_m / (self.camera_height_m * disparity_error_px))

    # ------------------------------------------------------------------ footprint
    def ground_footprint(self, max_depth_m: float | None = None) -> dict[str, Any]:
        """The flat ground the image sees (up to ``max_depth_m`` when given): its corners in the vehicle frame
        (near left, near right, far right, far left; (x, y) m), the nearest and farthest ground ahead along the
        principal column (x in the vehicle frame) and the widths of the near and far edges. ``far_*`` is None
        when the image reaches the horizon and no depth limit is given."""
        w, h = self.size_px
        if not self.is_above_ground:
            raise InputError(f"the left camera is not above the ground plane (height {self.camera_height_m:.3f} m)")
        near_v = float(h - 1)
        horizon = self.horizon_row_px()
        top = 0.0
        if horizon is not None and horizon > top:
            top = horizon + 1.0
        if max_depth_m is not None:
            top = max(top, float(self.row_within_depth(max_depth_m, 0.0)))
        far_v: float | None = top if top < near_v else None
        if far_v is not None and max_depth_m is None and horizon is not None and horizon >= 0:
            far_v = None  # the horizon is in view: the ground reaches to infinity

        def corner(u: float, v: float) -> FloatArray:
            z = float(self.ground_depth_m(np.array([u]), np.array([v]))[0])
            if max_depth_m is not None and np.isfinite(z):
                z = min(z, max_depth_m)
            p = np.linalg.inv(self.K) @ np.array([u, v, 1.0]) * z
            return np.asarray((self.vehicle_from_cam @ np.append(p, 1.0))[:2], np.float64)

        cx = float(self.K[0, 2])
        near = [corner(0.0, near_v), corner(w - 1.0, near_v)]
        far = [corner(w - 1.0, far_v), corner(0.0, far_v)] if far_v is not None else []
        near_x = float(corner(cx, near_v)[0])
        far_x = float(corner(cx, far_v)[0]) if far_v is not None else None
        return {
            "corners_vehicle_m": [c.tolist() for c in near + far],
            "near_x_m": near_x,
            "far_x_m": far_x,
            "near_width_m": float(np.linalg.norm(near[1] - near[0])),
            "far_width_m": float(np.linalg.norm(far[1] - far[0])) if far else None,
        }


def resolve_stereo_config(
    config: StereoConfig, rect: StereoRectification, vehicle_from_left: FloatArray
) -> StereoConfig:
    """``config`` with its ``auto`` values replaced by the rig's (docs/stereo.md "Mount geometry").

    max_depth_m: auto: the depth where a 0.1 px disparity error gives ``target_height_error_m`` on the ground, at
    most :data:`AUTO_FARTHEST_GROUND_MARGIN` times the farthest ground the image sees (no cap with the horizon in
    view), at least :data:`AUTO_MIN_MAX_DEPTH_M`.
    max_disparity_px: auto: the disparity of the nearest ground the image sees (its bottom row) plus
    ``band_above_px``, the range a multiple of 16, at least :data:`AUTO_MIN_MAX_DISPARITY_PX` (something nearer
    than the nearest visible ground is not searched: set a number for that). Raises ConfigError when ``auto``
    cannot be derived (camera not above the ground plane).
    """
    if config.is_resolved:
        return config
    mount = MountGeometry.from_rectification(rect, vehicle_from_left, config.ground_height_m)
    if not mount.is_above_ground:
        key = "max_depth_m" if config.max_depth_m == AUTO else "max_disparity_px"
        raise ConfigError(
            f"stereo.{key}: auto needs the left camera above the ground plane (it is "
            f"{mount.camera_height_m:.3f} m above z_vehicle = {config.ground_height_m} m: check "
            f"rig.vehicle_from_left, or set stereo.{key} to a number)"
        )
    changes: dict[str, Any] = {}
    max_depth = config.max_depth_m
    if max_depth == AUTO:
        target = mount.depth_for_height_error(config.target_height_error_m)
        farthest = mount.farthest_ground_depth_m()
        if farthest is not None:
            target = min(target, AUTO_FARTHEST_GROUND_MARGIN * farthest)
        max_depth = max(AUTO_MIN_MAX_DEPTH_M, target)
        changes["max_depth_m"] = max_depth
    if config.max_disparity_px == AUTO:
        w, h = mount.size_px
        u = np.arange(w, dtype=np.float64)
        z = mount.ground_depth_m(u, np.full(w, h - 1.0))  # the nearest ground is on the bottom row
        nearest = float(np.nanmin(z)) if np.any(np.isfinite(z)) else np.inf
        d_max = mount.focal_px * mount.baseline_m / nearest - mount.doffs_px + config.band_above_px
        lo = config.min_disparity_px
        span = max(AUTO_MIN_MAX_DISPARITY_PX - lo, int(np.ceil(d_max)) - lo)
        changes["max_disparity_px"] = lo + int(-(-span // 16) * 16)
    return dataclasses.replace(config, **changes)
