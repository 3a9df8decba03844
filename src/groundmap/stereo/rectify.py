"""Stereo rectification computed once from the rig (cv2.stereoRectify + initUndistortRectifyMap).

Every later stage works in rectified geometry: the rectified left camera ``rect`` has intrinsics
``K_rect`` (shared by both rectified images, zero-disparity principal points), rotation ``rect_from_left``
from the raw left optical frame, and disparity ``d = x_left - x_right`` relates to depth as ``z = f B / d``.
The simulator's truth disparity is defined in this same geometry.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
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

    @property
    def focal_px(self) -> float:
        return float(self.K_rect[0, 0])

    @classmethod
    def from_rig(cls, stereo: StereoRig, alpha: float = 0.0) -> StereoRectification:
        """alpha=0 keeps only valid pixels (no black borders), as SGM on ground wants."""
        left, right = stereo.left, stereo.right
        R = stereo.right_from_left[:3, :3]
        T = stereo.right_from_left[:3, 3]
        size = left.size_px
        if left.model is CameraModelName.PINHOLE_EQUI:
            R1, R2, P1, P2, Q = cv2.fisheye.stereoRectify(left.K, left.dist, right.K, right.dist, size, R, T,
                                                          flags=cv2.CALIB_ZERO_DISPARITY, balance=alpha)
            m1 = cv2.fisheye.initUndistortRectifyMap(left.K, left.dist, R1, P1, size, cv2.CV_32FC1)
            m2 = cv2.fisheye.initUndistortRectifyMap(right.K, right.dist, R2, P2, size, cv2.CV_32FC1)
        else:
            R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(left.K, left.dist, right.K, right.dist, size, R, T,
                                                        flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
            m1 = cv2.initUndistortRectifyMap(left.K, left.dist, R1, P1, size, cv2.CV_32FC1)
            m2 = cv2.initUndistortRectifyMap(right.K, right.dist, R2, P2, size, cv2.CV_32FC1)
        if abs(P2[1, 3]) > 1e-6 * abs(P2[0, 3]):
            raise InputError("stereo rig is vertically arranged; groundmap expects a horizontal pair (left/right)")
        baseline = float(-P2[0, 3] / P2[0, 0])
        if baseline <= 0:
            raise InputError("stereo rig: the right camera is not to the right of the left one "
                             f"(rectified baseline {baseline:.4f} m); swap left and right")
        rl = np.eye(4)
        rl[:3, :3] = R1
        rr = np.eye(4)
        rr[:3, :3] = R2
        return cls(size, np.asarray(P1[:3, :3], dtype=np.float64), baseline, rl, rr, np.asarray(Q, np.float64),
                   (m1[0], m1[1]), (m2[0], m2[1]))

    def rectify(self, left: npt.NDArray[Any], right: npt.NDArray[Any],
                interpolation: int = cv2.INTER_LINEAR) -> tuple[npt.NDArray[Any], npt.NDArray[Any]]:
        """Raw left/right images (H, W[, 3]) -> rectified images of the same size."""
        w, h = self.size_px
        for name, img in (("left", left), ("right", right)):
            if img.shape[1] != w or img.shape[0] != h:
                raise InputError(f"{name} image is {img.shape[1]}x{img.shape[0]}, the rig says {w}x{h}")
        return (cv2.remap(left, *self.maps_left, interpolation),
                cv2.remap(right, *self.maps_right, interpolation))

    def disparity_from_depth(self, z_rect_m: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Depth along the rectified optical axis (m) -> disparity (px): d = f B / z."""
        z = np.asarray(z_rect_m, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = self.focal_px * self.baseline_m / z
        return np.where(np.isfinite(d) & (z > 0), d, np.nan).astype(np.float32)

    def rays_in_left(self) -> FloatArray:
        """(H, W, 3) unit-free ray directions of every rectified left pixel, in the raw left optical frame."""
        w, h = self.size_px
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        Kinv = np.linalg.inv(self.K_rect)
        rays_rect = np.stack([u, v, np.ones_like(u)], axis=-1) @ Kinv.T
        return rays_rect @ self.rect_from_left[:3, :3]  # R1^T applied to row vectors: left = R1^T rect
