"""Synthetic keyframe tracks with known poses for the windowed bundle adjustment's tests and benchmark.

A forward-driving rectified stereo camera (a car's view: points from a few metres to far away, spread over the
image) sees 3D points; every point is a track that lives for a few keyframes. Observations are the true stereo
projections plus Gaussian pixel noise, and a chosen fraction of gross outliers (displaced by 5-40 px).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from groundmap.geometry import FloatArray


@dataclass(frozen=True, eq=False)
class KeyframeTracks:
    """One keyframe's stereo observations (rectified pixels) of its tracks."""

    track_ids: npt.NDArray[np.int64]
    uv_left: FloatArray
    uv_right: FloatArray
    outlier: npt.NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class SyntheticWindow:
    """True ``camera_from_world`` per keyframe, the true world points (row = track id) and the observations."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    camera_from_world: FloatArray  # (K, 4, 4)
    points_world: FloatArray  # (tracks, 3)
    keyframes: list[KeyframeTracks]

    @classmethod
    def make(
        cls,
        n_keyframes: int = 7,
        tracks_per_keyframe: int = 600,
        noise_px: float = 0.3,
        outlier_frac: float = 0.0,
        seed: int = 0,
        step_m: float = 1.0,
        width_px: int = 1242,
        height_px: int = 375,
        focal_px: float = 718.0,
        baseline_m: float = 0.54,
        mean_life: float = 4.0,
        min_depth_m: float = 3.0,
        max_depth_m: float = 60.0,
    ) -> SyntheticWindow:
        """A KITTI-like window by default: 1242x375, f = 718 px, 0.54 m baseline, 1 m between keyframes."""
        rng = np.random.default_rng(seed)
        fx = fy = focal_px
        cx, cy = (width_px - 1) / 2, (height_px - 1) / 2
        # camera path: forward along the optical z, gentle yaw and pitch wobble (camera_from_world)
        poses = np.tile(np.eye(4), (n_keyframes, 1, 1))
        world_from_cam = np.eye(4)
        for k in range(1, n_keyframes):
            d = np.eye(4)  # cam_{k-1} <- cam_k motion
            d[:3, :3] = Rotation.from_rotvec(rng.normal(0, [0.002, 0.02, 0.002])).as_matrix()
            d[:3, 3] = [rng.normal(0, 0.02), rng.normal(0, 0.01), step_m]
            world_from_cam = world_from_cam @ d
            poses[k] = np.linalg.inv(world_from_cam)
        # tracks: every keyframe tops the visible tracks up to tracks_per_keyframe with new ones (random pixel,
        # depth uniform in [min_depth_m, max_depth_m]); a track ends after a geometric number of keyframes
        # (mean ``mean_life``) or when it leaves the image
        points: list[FloatArray] = []
        death: list[npt.NDArray[np.int64]] = []
        alive_ids = np.zeros(0, np.int64)
        n_total = 0
        keyframes = []
        for k in range(n_keyframes):
            Xw_all = np.concatenate(points) if points else np.zeros((0, 3))
            ends = np.concatenate(death) if death else np.zeros(0, np.int64)
            ids = alive_ids[ends[alive_ids] > k]
            P = Xw_all[ids] @ poses[k, :3, :3].T + poses[k, :3, 3]
            zc = P[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                ul = fx * P[:, 0] / zc + cx
                vv = fy * P[:, 1] / zc + cy
                ur = ul - fx * baseline_m / zc
            inside = (zc > 0.5) & (ul >= 0) & (ul <= width_px - 1) & (ur >= 0) & (vv >= 0) & (vv <= height_px - 1)
            ids, ul, ur, vv = ids[inside], ul[inside], ur[inside], vv[inside]
            n_new = max(tracks_per_keyframe - ids.size, 0)
            u = rng.uniform(0, width_px - 1, n_new)
            v = rng.uniform(0, height_px - 1, n_new)
            z = rng.uniform(min_depth_m, max_depth_m, n_new)
            u_r = u - fx * baseline_m / z
            ok = u_r >= 0  # seen in the right image too
            u, v, z = u[ok], v[ok], z[ok]
            Xc = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1)
            R, t = poses[k, :3, :3], poses[k, :3, 3]
            points.append((Xc - t) @ R)
            death.append(k + rng.geometric(1.0 / mean_life, u.size).astype(np.int64) + 1)
            new_ids = np.arange(n_total, n_total + u.size, dtype=np.int64)
            n_total += u.size
            alive_ids = np.concatenate([ids, new_ids])
            ids = alive_ids
            ul = np.concatenate([ul, u])
            ur = np.concatenate([ur, u - fx * baseline_m / z])
            vv = np.concatenate([vv, v])
            m = ids.size
            uv_l = np.stack([ul, vv], axis=1) + rng.normal(0, noise_px, (m, 2))
            uv_r = np.stack([ur, vv], axis=1) + rng.normal(0, noise_px, (m, 2))
            out = rng.random(m) < outlier_frac
            if k == 0:
                out[:] = False  # the fixed keyframe's points are inliers; outliers are in the moving ones
            n_out = int(out.sum())
            shift = rng.uniform(5, 40, n_out) * np.exp(1j * rng.uniform(0, 2 * np.pi, n_out))
            uv_l[out] += np.stack([shift.real, shift.imag], axis=1)
            uv_r[out] += np.stack([shift.real, shift.imag], axis=1) + rng.normal(0, 3.0, (n_out, 2))
            keyframes.append(KeyframeTracks(ids, uv_l, uv_r, out))
        Xw = np.concatenate(points)
        return cls(fx, fy, cx, cy, baseline_m, poses, Xw, keyframes)
