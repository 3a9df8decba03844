"""A seeded synthetic stereo scene with exact truth: textured flat ground plus box obstacles, ray-cast.

For tests and benchmarks of the stereo stage when no simulator recording is at hand: every pixel of both raw
cameras is ray-cast (distortion handled by ``cv2.undistortPoints``) against the ground ``z_vehicle = 0`` and
axis-aligned boxes standing on it; the texture is multi-scale value noise attached to the surface, so both
cameras see the same surface. The truth disparity is ray-cast for the rectified left pixels of
:meth:`StereoRectification.from_rig`, the geometry the matcher works in.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.ndimage import map_coordinates

from groundmap.errors import InputError
from groundmap.geometry import FloatArray, invert
from groundmap.rig import CameraModel, CameraModelName, Rig, StereoRig
from groundmap.stereo.rectify import StereoRectification


@dataclass(frozen=True)
class Box:
    """An axis-aligned obstacle standing on the ground, in the vehicle frame (m)."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    height_m: float


@dataclass(frozen=True, eq=False)
class SyntheticPair:
    """left, right: raw (H, W, 3) RGB uint8; disparity_px: (H, W) float32 truth in rectified left geometry (NaN
    where a ray hits nothing); obstacle_mask / ground_mask: (H, W) bool, what each rectified left pixel sees."""

    left: npt.NDArray[np.uint8]
    right: npt.NDArray[np.uint8]
    disparity_px: npt.NDArray[np.float32]
    obstacle_mask: npt.NDArray[np.bool_]
    ground_mask: npt.NDArray[np.bool_]


def demo_rig(
    width_px: int = 640,
    height_px: int = 480,
    focal_px: float | None = None,
    baseline_m: float = 0.12,
    camera_height_m: float = 1.0,
    pitch_down_deg: float = 20.0,
) -> Rig:
    """A forward-looking stereo camera tilted down, without distortion (focal default: 0.78 * width)."""
    f = 0.78 * width_px if focal_px is None else focal_px
    K = np.array([[f, 0.0, (width_px - 1) / 2], [0.0, f, (height_px - 1) / 2], [0.0, 0.0, 1.0]])
    left = CameraModel(width_px, height_px, K, np.zeros(5), name="left")
    right = CameraModel(width_px, height_px, K, np.zeros(5), name="right")
    right_from_left = np.eye(4)
    right_from_left[0, 3] = -baseline_m
    # optical (x right, y down, z forward) -> vehicle (x forward, y left, z up), then pitch the nose down.
    R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    a = np.radians(pitch_down_deg)
    Ry = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    vehicle_from_left = np.eye(4)
    vehicle_from_left[:3, :3] = Ry @ R0
    vehicle_from_left[:3, 3] = [0.3, baseline_m / 2, camera_height_m]
    return Rig(vehicle_from_left=vehicle_from_left, stereo=StereoRig(left, right, right_from_left), name="demo")


class _Texture:
    """Colour value noise on 2-D surface coordinates (m), three octaves mixed differently per channel, seeded."""

    def __init__(self, seed: int, n: int = 1024) -> None:
        rng = np.random.default_rng(seed)
        self.grids = [rng.random((n, n), dtype=np.float32) for _ in range(3)]
        self.cells_m = (0.012, 0.04, 0.15)
        self.mix = np.array([[0.5, 0.3, 0.2], [0.35, 0.45, 0.2], [0.45, 0.2, 0.35]])  # (channel, octave)

    def __call__(self, s: FloatArray, t: FloatArray, tint: tuple[float, float, float]) -> FloatArray:
        octaves = np.stack(
            [
                map_coordinates(grid, np.stack([t / cell, s / cell]), order=1, mode="grid-wrap")
                for grid, cell in zip(self.grids, self.cells_m, strict=True)
            ],
            axis=1,
        )
        return np.asarray((octaves @ self.mix.T) * np.asarray(tint) * 255.0, dtype=np.float64)


def _cast(
    origin: FloatArray, dirs: FloatArray, boxes: tuple[Box, ...]
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int64]]:
    """Nearest hit along each ray: (N,) distance t (inf = none), (N, 2) surface coords, (N,) surface id
    (-1 none, 0 ground, 1 + 3*box + axis for box faces)."""
    n = dirs.shape[0]
    t_best = np.full(n, np.inf)
    surface = np.full(n, -1, np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_g = -origin[2] / dirs[:, 2]
    hit = (dirs[:, 2] < 0) & (t_g > 0)
    t_best[hit] = t_g[hit]
    surface[hit] = 0
    for b_i, b in enumerate(boxes):
        lo = np.array([b.x_min_m, b.y_min_m, 0.0])
        hi = np.array([b.x_max_m, b.y_max_m, b.height_m])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - origin) / dirs
            t2 = (hi - origin) / dirs
        tmin_ax = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
        tmax_ax = np.where(np.isnan(t1), np.inf, np.maximum(t1, t2))
        tmin = tmin_ax.max(axis=1)
        tmax = tmax_ax.min(axis=1)
        axis = tmin_ax.argmax(axis=1)
        box_hit = (tmax >= tmin) & (tmin > 0) & (tmin < t_best)
        t_best[box_hit] = tmin[box_hit]
        surface[box_hit] = 1 + 3 * b_i + axis[box_hit]
    p = origin + dirs * np.where(np.isfinite(t_best), t_best, 0.0)[:, None]
    st = np.stack([p[:, 0], p[:, 1]], axis=1)  # ground and box tops: (x, y)
    on_x_face = (surface > 0) & ((surface - 1) % 3 == 0)
    on_y_face = (surface > 0) & ((surface - 1) % 3 == 1)
    st[on_x_face] = np.stack([p[on_x_face, 1], p[on_x_face, 2]], axis=1)
    st[on_y_face] = np.stack([p[on_y_face, 0], p[on_y_face, 2]], axis=1)
    return t_best, st, surface


def _render(
    camera: CameraModel, vehicle_from_cam: FloatArray, boxes: tuple[Box, ...], texture: _Texture, supersample: int
) -> npt.NDArray[np.uint8]:
    w, h = camera.size_px
    k = supersample
    offs = (np.arange(k) + 0.5) / k - 0.5
    u = np.arange(w)[None, :, None, None] + offs[None, None, None, :]  # (1, W, 1, k)
    v = np.arange(h)[:, None, None, None] + offs[None, None, :, None]  # (H, 1, k, 1)
    uv = np.stack(np.broadcast_arrays(u, v), axis=-1).reshape(-1, 1, 2)  # (H * W * k * k, 1, 2)
    if camera.model is CameraModelName.PINHOLE_EQUI:
        norm = cv2.fisheye.undistortPoints(uv, camera.K, camera.dist)
    else:
        norm = cv2.undistortPoints(uv, camera.K, camera.dist)
    rays_cam = np.concatenate([norm.reshape(-1, 2), np.ones((norm.shape[0], 1))], axis=1)
    dirs = rays_cam @ vehicle_from_cam[:3, :3].T
    t, st, surface = _cast(vehicle_from_cam[:3, 3], dirs, boxes)
    col = np.zeros((t.size, 3))
    ground = surface == 0
    obst = surface > 0
    col[ground] = texture(st[ground, 0], st[ground, 1], (0.75, 0.85, 0.55))
    col[obst] = texture(st[obst, 0] + 37.0 * surface[obst], st[obst, 1], (0.9, 0.7, 0.6))
    col[surface < 0] = (150.0, 180.0, 220.0)  # sky
    img = col.reshape(h, w, k * k, 3).mean(axis=2)
    out: npt.NDArray[np.uint8] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return out


def render_pair(rig: Rig, boxes: tuple[Box, ...] = (), seed: int = 0, supersample: int = 2) -> SyntheticPair:
    """Ray-cast a raw stereo pair of ``rig`` (needs ``rig.stereo``) and the rectified-left truth disparity."""
    if rig.stereo is None:
        raise InputError("render_pair: the rig has no stereo cameras")
    if supersample < 1:
        raise InputError(f"render_pair: supersample must be >= 1, got {supersample}")
    texture = _Texture(seed)
    vehicle_from_left = rig.vehicle_from_left
    vehicle_from_right = vehicle_from_left @ invert(rig.stereo.right_from_left)
    left = _render(rig.stereo.left, vehicle_from_left, boxes, texture, supersample)
    right = _render(rig.stereo.right, vehicle_from_right, boxes, texture, supersample)
    rect = StereoRectification.from_rig(rig.stereo)
    w, h = rect.size_px
    dirs = rect.rays_in_left().reshape(-1, 3) @ vehicle_from_left[:3, :3].T
    t, _, surface = _cast(vehicle_from_left[:3, 3], dirs, boxes)
    p_vehicle = vehicle_from_left[:3, 3] + dirs * np.where(np.isfinite(t), t, np.nan)[:, None]
    rect_from_vehicle = rect.rect_from_left @ invert(vehicle_from_left)
    z_rect = p_vehicle @ rect_from_vehicle[2, :3] + rect_from_vehicle[2, 3]
    disp = rect.disparity_from_depth(z_rect).reshape(h, w)
    return SyntheticPair(left, right, disp, (surface > 0).reshape(h, w), (surface == 0).reshape(h, w))
