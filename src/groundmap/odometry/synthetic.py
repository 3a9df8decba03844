"""A seeded synthetic stereo sequence with known poses, for developing and testing visual odometry.

A textured ground plane (z = 0) with a few textured boxes, seen by a rectified stereo pair mounted on a
vehicle that drives a known smooth path. Images are ray cast (vectorised over pixels) at 2x resolution and
area-averaged, so they look like a camera's, not like point samples of the texture.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from groundmap.geometry import FloatArray, Trajectory, make_transform
from groundmap.rig import CameraModel, StereoRig
from groundmap.stereo.rectify import StereoRectification

TEXTURE_CELL_M = 0.01
TEXTURE_SIZE = 2048


def default_vehicle_from_left(height_m: float = 1.0, pitch_down_deg: float = 35.0) -> FloatArray:
    """A forward-looking camera ``height_m`` above the ground, pitched down: optical z forward-down, x right."""
    # optical (x right, y down, z forward) -> vehicle (x forward, y left, z up) for a level camera
    R_level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pitch = Rotation.from_euler("y", pitch_down_deg, degrees=True).as_matrix()  # +y (left) rotation tips x down
    return make_transform(pitch @ R_level, [0.3, 0.0, height_m])


def simple_stereo_rig(
    width_px: int = 320, height_px: int = 240, focal_px: float = 300.0, baseline_m: float = 0.12
) -> StereoRig:
    """An ideal (undistorted, parallel) stereo rig: rectification is the identity."""
    K = np.array([[focal_px, 0.0, (width_px - 1) / 2], [0.0, focal_px, (height_px - 1) / 2], [0.0, 0.0, 1.0]])
    left = CameraModel(width_px, height_px, K, np.zeros(5), name="left")
    right = CameraModel(width_px, height_px, K, np.zeros(5), name="right")
    return StereoRig(left, right, make_transform(t=[-baseline_m, 0.0, 0.0]))


def path_trajectory(
    duration_s: float, rate_hz: float, speed_mps: float = 1.0, yaw_rate_radps: float = 0.15, wobble_deg: float = 1.0
) -> Trajectory:
    """A smooth S-curve at constant speed with small roll/pitch wobble; ``world_from_vehicle`` at each frame."""
    n = round(duration_s * rate_hz) + 1
    t_s = np.arange(n) / rate_hz
    yaw = yaw_rate_radps / 0.4 * np.sin(0.4 * t_s)  # yaw rate oscillates around zero: an S-curve
    fine = np.linspace(0, t_s[-1], 20 * n)
    yaw_f = yaw_rate_radps / 0.4 * np.sin(0.4 * fine)
    step = np.diff(fine, prepend=0.0) * speed_mps
    x = np.cumsum(np.cos(yaw_f) * step)
    y = np.cumsum(np.sin(yaw_f) * step)
    xs, ys = np.interp(t_s, fine, x), np.interp(t_s, fine, y)
    roll = np.radians(wobble_deg) * np.sin(2.1 * t_s)
    pitch = np.radians(wobble_deg) * np.sin(1.3 * t_s + 0.5)
    R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, 0, 3], T[:, 1, 3] = xs, ys
    T[:, 2, 3] = 0.01 * np.sin(3.0 * t_s)
    t_ns = np.round(t_s * 1e9).astype(np.int64) + 1_000_000_000
    return Trajectory(t_ns, T)


@dataclass(frozen=True, eq=False)
class SyntheticScene:
    """Ground texture and boxes ``(x0, y0, x1, y1, height_m)`` in the world frame."""

    texture: npt.NDArray[np.float32]
    boxes: FloatArray

    @classmethod
    def make(cls, seed: int = 0, n_boxes: int = 6, extent_m: float = 15.0) -> SyntheticScene:
        rng = np.random.default_rng(seed)
        noise = rng.standard_normal((TEXTURE_SIZE, TEXTURE_SIZE)).astype(np.float32)
        tex = np.zeros_like(noise)
        pad = 64  # wrap-padding makes the blurred texture periodic: no seams where it repeats
        padded = cv2.copyMakeBorder(noise, pad, pad, pad, pad, cv2.BORDER_WRAP)
        for sigma, gain in ((1.2, 1.0), (4.0, 2.5), (16.0, 6.0)):
            tex += gain * cv2.GaussianBlur(padded, (0, 0), sigma)[pad:-pad, pad:-pad]
        tex = (tex - tex.mean()) / (tex.std() + 1e-9)
        tex = np.clip(128.0 + 40.0 * tex, 0, 255).astype(np.float32)
        cx = rng.uniform(2.0, extent_m, n_boxes)
        cy = rng.uniform(3.5, 5.0, n_boxes) * np.where(rng.random(n_boxes) < 0.5, -1.0, 1.0)  # beside the path
        half = rng.uniform(0.2, 0.5, n_boxes)
        height = rng.uniform(0.3, 1.0, n_boxes)
        boxes = np.stack([cx - half, cy - half, cx + half, cy + half, height], axis=1)
        return cls(tex, boxes)

    def render(
        self, K: FloatArray, size_px: tuple[int, int], world_from_cam: FloatArray, supersample: int = 2
    ) -> npt.NDArray[np.uint8]:
        """Gray uint8 (H, W) image of an ideal pinhole camera (optical frame) at ``world_from_cam``."""
        w, h = size_px
        s = supersample
        u, v = np.meshgrid((np.arange(w * s) + 0.5) / s - 0.5, (np.arange(h * s) + 0.5) / s - 0.5)
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
        d = rays.reshape(-1, 3) @ world_from_cam[:3, :3].T
        o = world_from_cam[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_hit = np.where(d[:, 2] < -1e-9, -o[2] / d[:, 2], np.inf)
            hit_x = o[0] + t_hit * d[:, 0]
            hit_y = o[1] + t_hit * d[:, 1]
            hit_z = np.zeros_like(t_hit)
            inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
            for x0, y0, x1, y1, hz in self.boxes:
                tmin = np.zeros_like(t_hit)
                tmax = np.full_like(t_hit, np.inf)
                for axis, lo, hi in ((0, x0, x1), (1, y0, y1), (2, 0.0, hz)):
                    ta = (lo - o[axis]) * inv[:, axis]
                    tb = (hi - o[axis]) * inv[:, axis]
                    tmin = np.maximum(tmin, np.minimum(ta, tb))
                    tmax = np.minimum(tmax, np.maximum(ta, tb))
                hit = (tmax >= tmin) & (tmin > 0) & (tmin < t_hit)
                if not np.any(hit):
                    continue
                t_hit = np.where(hit, tmin, t_hit)
                hit_x = np.where(hit, o[0] + tmin * d[:, 0], hit_x)
                hit_y = np.where(hit, o[1] + tmin * d[:, 1], hit_y)
                hit_z = np.where(hit, o[2] + tmin * d[:, 2], hit_z)
        far = ~np.isfinite(t_hit) | (t_hit > 60.0)
        # box faces are textured through a sheared coordinate so vertical faces are not streaks
        tx = (hit_x + 0.7 * hit_z) / TEXTURE_CELL_M
        ty = (hit_y - 0.6 * hit_z) / TEXTURE_CELL_M
        tx = np.where(far, 0.0, np.mod(tx, TEXTURE_SIZE)).astype(np.float32).reshape(h * s, w * s)
        ty = np.where(far, 0.0, np.mod(ty, TEXTURE_SIZE)).astype(np.float32).reshape(h * s, w * s)
        img = cv2.remap(self.texture, tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        img[far.reshape(h * s, w * s)] = 200.0
        if s > 1:
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@dataclass(frozen=True, eq=False)
class SyntheticSequence:
    """A rendered stereo sequence: rig, rectification, mount, true trajectory and the scene."""

    rig: StereoRig
    rectification: StereoRectification
    vehicle_from_left: FloatArray
    truth: Trajectory
    scene: SyntheticScene

    @classmethod
    def make(
        cls,
        duration_s: float = 3.0,
        rate_hz: float = 10.0,
        seed: int = 0,
        width_px: int = 320,
        height_px: int = 240,
        focal_px: float = 300.0,
        baseline_m: float = 0.12,
        speed_mps: float = 1.0,
    ) -> SyntheticSequence:
        rig = simple_stereo_rig(width_px, height_px, focal_px, baseline_m)
        return cls(
            rig,
            StereoRectification.from_rig(rig),
            default_vehicle_from_left(),
            path_trajectory(duration_s, rate_hz, speed_mps),
            SyntheticScene.make(seed),
        )

    def pair(self, i: int) -> tuple[int, npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
        """(t_ns, left, right) rectified gray images of frame ``i``."""
        K = self.rectification.K_rect
        world_from_left = self.truth.world_from_body[i] @ self.vehicle_from_left
        left_from_right = make_transform(t=[self.rectification.baseline_m, 0.0, 0.0])
        size = self.rectification.size_px
        return (
            int(self.truth.t_ns[i]),
            self.scene.render(K, size, world_from_left),
            self.scene.render(K, size, world_from_left @ left_from_right),
        )

    def pairs(self) -> Iterator[tuple[int, npt.NDArray[np.uint8], npt.NDArray[np.uint8]]]:
        for i in range(len(self.truth)):
            yield self.pair(i)
