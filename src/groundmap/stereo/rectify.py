"""Stereo rectification computed once from the rig (cv2.stereoRectify + initUndistortRectifyMap).

Every later stage works in rectified geometry: the rectified left camera ``rect`` has intrinsics
``K_rect`` (shared by both rectified images, zero-disparity principal points), rotation ``rect_from_left``
from the raw left optical frame, and disparity ``d = x_left - x_right`` relates to depth as ``z = f B / d``.
The simulator's truth disparity is defined in this same geometry.

Already rectified pairs (Middlebury and the like) use :meth:`StereoRectification.identity`: no remap, and the
right principal point may sit ``doffs_px`` to the right of the left one, so ``z = f B / (d + doffs)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.errors import ImageSizeError, InputError
from groundmap.geometry import FloatArray
from groundmap.rig import CameraModelName, StereoRig


@dataclass(frozen=True, eq=False)
class StereoRectification:
    """Rectification of one stereo rig. Maps are float32 (H, W) for cv2.remap."""

    size_px: tuple[int, int]  # (width, height)
    K_rect: FloatArray  # (3, 3) intrinsics of both rectified images
    baseline_m: float
    rect_from_left: FloatArray  # (4, 4) rotation only: raw left optical -> rectified left optical
    rect_right_from_right: FloatArray  # (4, 4) rotation only
    Q: FloatArray  # (4, 4) OpenCV reprojection matrix
    maps_left: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]] = field(repr=False)
    maps_right: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]] = field(repr=False)
    doffs_px: float = 0.0  # cx_right - cx_left of the rectified pair (0 for pairs rectified here)
    is_identity: bool = False  # images are already rectified: rectify() returns them unchanged
    raw_size_px: tuple[int, int] | None = None  # (width, height) of the raw images when not size_px (scaled())

    @property
    def focal_px(self) -> float:
        return float(self.K_rect[0, 0])

    @classmethod
    def identity(
        cls,
        size_px: tuple[int, int],
        focal_px: float,
        baseline_m: float,
        cx_px: float | None = None,
        cy_px: float | None = None,
        doffs_px: float = 0.0,
    ) -> StereoRectification:
        """Geometry of an already rectified pair: square pixels of ``focal_px``, principal point (cx, cy) of the
        left image (default: the image centre), the right one ``doffs_px`` further right; ``z = f B / (d + doffs)``.
        """
        w, h = (int(v) for v in size_px)
        if w < 1 or h < 1:
            raise InputError(f"rectified pair: image size must be positive, got {w}x{h}")
        if not (np.isfinite(focal_px) and focal_px > 0):
            raise InputError(f"rectified pair: focal_px must be > 0, got {focal_px}")
        if not (np.isfinite(baseline_m) and baseline_m > 0):
            raise InputError(f"rectified pair: baseline_m must be > 0 (right camera to the right), got {baseline_m}")
        cx = (w - 1) / 2.0 if cx_px is None else float(cx_px)
        cy = (h - 1) / 2.0 if cy_px is None else float(cy_px)
        if not (np.isfinite(cx) and np.isfinite(cy) and np.isfinite(doffs_px)):
            raise InputError("rectified pair: cx_px, cy_px and doffs_px must be finite numbers")
        K = np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        Q = np.array(
            [[1.0, 0, 0, -cx], [0, 1.0, 0, -cy], [0, 0, 0, focal_px], [0, 0, 1.0 / baseline_m, doffs_px / baseline_m]]
        )
        return cls(
            (w, h),
            K,
            float(baseline_m),
            np.eye(4),
            np.eye(4),
            Q,
            (u, v),
            (u - np.float32(doffs_px), v),
            float(doffs_px),
            True,
        )

    @classmethod
    def from_rig(cls, stereo: StereoRig, alpha: float = 0.0) -> StereoRectification:
        """alpha=0 keeps only valid pixels (no black borders), as SGM on ground wants."""
        left, right = stereo.left, stereo.right
        R = stereo.right_from_left[:3, :3]
        T = stereo.right_from_left[:3, 3]
        size = left.size_px
        if left.model is CameraModelName.PINHOLE_EQUI:
            R1, R2, P1, P2, Q = cv2.fisheye.stereoRectify(
                left.K, left.dist, right.K, right.dist, size, R, T, flags=cv2.CALIB_ZERO_DISPARITY, balance=alpha
            )
            m1 = cv2.fisheye.initUndistortRectifyMap(left.K, left.dist, R1, P1, size, cv2.CV_32FC1)
            m2 = cv2.fisheye.initUndistortRectifyMap(right.K, right.dist, R2, P2, size, cv2.CV_32FC1)
        else:
            R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
                left.K, left.dist, right.K, right.dist, size, R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha
            )
            m1 = cv2.initUndistortRectifyMap(left.K, left.dist, R1, P1, size, cv2.CV_32FC1)
            m2 = cv2.initUndistortRectifyMap(right.K, right.dist, R2, P2, size, cv2.CV_32FC1)
        if abs(P2[1, 3]) > 1e-6 * abs(P2[0, 3]):
            raise InputError("stereo rig is vertically arranged; groundmap expects a horizontal pair (left/right)")
        baseline = float(-P2[0, 3] / P2[0, 0])
        if baseline <= 0:
            raise InputError(
                "stereo rig: the right camera is not to the right of the left one "
                f"(rectified baseline {baseline:.4f} m); swap left and right"
            )
        rl = np.eye(4)
        rl[:3, :3] = R1
        rr = np.eye(4)
        rr[:3, :3] = R2
        f32 = np.float32
        return cls(
            size,
            np.asarray(P1[:3, :3], dtype=np.float64),
            baseline,
            rl,
            rr,
            np.asarray(Q, np.float64),
            (np.asarray(m1[0], f32), np.asarray(m1[1], f32)),
            (np.asarray(m2[0], f32), np.asarray(m2[1], f32)),
        )

    def scaled(self, scale: float) -> StereoRectification:
        """The same rectified cameras with images ``scale`` times the size (``scale`` in (0, 1]; 1 = self).

        The size is rounded to whole pixels, (w', h'), and the pixel grid is the one ``cv2.resize`` with
        INTER_AREA gives from the full-size rectified images: a pixel's centre u' sits at
        ``u = (u' + 0.5) w / w' - 0.5`` of the full grid, so ``K' = diag(w'/w, h'/h, 1) K`` with the principal
        point moved by the same half-pixel rule, and disparities (and ``doffs``) scale by w'/w: the depth of a
        point is unchanged. The maps sample the *raw* full-size images at those centres (bilinear in the
        full-size maps, which are smooth: far below 1e-3 px off), so ``rectify`` on a scaled rectification is
        one remap that rectifies and downscales, and ``maps_left`` gives each scaled pixel's raw left pixel.
        """
        if not 0 < scale <= 1:
            raise InputError(f"rectification scale must be within (0, 1], got {scale}")
        if scale == 1:
            return self
        w, h = self.size_px
        w2, h2 = max(1, round(w * scale)), max(1, round(h * scale))
        sx, sy = w2 / w, h2 / h
        K = self.K_rect.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        doffs = self.doffs_px * sx
        f, cx, cy, B = float(K[0, 0]), float(K[0, 2]), float(K[1, 2]), self.baseline_m
        Q = np.array([[1.0, 0, 0, -cx], [0, 1.0, 0, -cy], [0, 0, 0, f], [0, 0, 1.0 / B, doffs / B]])
        u = (np.arange(w2, dtype=np.float64) + 0.5) / sx - 0.5
        v = (np.arange(h2, dtype=np.float64) + 0.5) / sy - 0.5

        def resample(m: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
            # bilinear at the scaled centres, in float64 (cv2.remap would round the positions to 1/32 px)
            u0 = np.clip(np.floor(u).astype(np.int64), 0, w - 2) if w > 1 else np.zeros(w2, np.int64)
            v0 = np.clip(np.floor(v).astype(np.int64), 0, h - 2) if h > 1 else np.zeros(h2, np.int64)
            fu = np.clip(u - u0, 0.0, 1.0)[None, :] if w > 1 else np.zeros((1, w2))
            fv = np.clip(v - v0, 0.0, 1.0)[:, None] if h > 1 else np.zeros((h2, 1))
            u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
            a = m.astype(np.float64)
            top = a[v0][:, u0] * (1 - fu) + a[v0][:, u1] * fu
            bottom = a[v1][:, u0] * (1 - fu) + a[v1][:, u1] * fu
            return np.ascontiguousarray(top * (1 - fv) + bottom * fv, dtype=np.float32)

        return StereoRectification(
            (w2, h2),
            K,
            B,
            self.rect_from_left,
            self.rect_right_from_right,
            Q,
            (resample(self.maps_left[0]), resample(self.maps_left[1])),
            (resample(self.maps_right[0]), resample(self.maps_right[1])),
            doffs,
            False,
            self.raw_size_px or self.size_px,
        )

    def rectify(
        self, left: npt.NDArray[Any], right: npt.NDArray[Any], interpolation: int = cv2.INTER_LINEAR
    ) -> tuple[npt.NDArray[Any], npt.NDArray[Any]]:
        """Raw left/right images (H, W[, 3]) -> rectified images of ``size_px`` (the raw size unless scaled)."""
        w, h = self.raw_size_px or self.size_px
        for name, img in (("left", left), ("right", right)):
            if img.shape[1] != w or img.shape[0] != h:
                raise ImageSizeError(f"{name} image is {img.shape[1]}x{img.shape[0]}, the rig says {w}x{h}")
        if self.is_identity:
            return left, right
        return (cv2.remap(left, *self.maps_left, interpolation), cv2.remap(right, *self.maps_right, interpolation))

    def disparity_from_depth(self, z_rect_m: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Depth along the rectified optical axis (m) -> disparity (px): d = f B / z - doffs."""
        z = np.asarray(z_rect_m, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = self.focal_px * self.baseline_m / z - self.doffs_px
        return np.where(np.isfinite(d) & (z > 0), d, np.nan).astype(np.float32)

    def depth_from_disparity(self, disparity_px: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Disparity (px, NaN = invalid) -> depth along the rectified optical axis (m): z = f B / (d + doffs).

        Disparities with ``d + doffs <= 0`` (at or beyond infinity) give NaN.
        """
        d = np.asarray(disparity_px, dtype=np.float64) + self.doffs_px
        with np.errstate(divide="ignore", invalid="ignore"):
            z = self.focal_px * self.baseline_m / d
        return np.where(d > 0, z, np.nan)

    def rays_in_left(self) -> FloatArray:
        """(H, W, 3) unit-free ray directions of every rectified left pixel, in the raw left optical frame."""
        w, h = self.size_px
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        Kinv = np.linalg.inv(self.K_rect)
        rays_rect = np.stack([u, v, np.ones_like(u)], axis=-1) @ Kinv.T
        return rays_rect @ self.rect_from_left[:3, :3]  # R1^T applied to row vectors: left = R1^T rect
