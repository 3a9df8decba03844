"""How much to trust a visual-odometry step: why the images failed (a code, so counts do not parse text) and the
information the final refinement had about the motion.

:class:`FallbackReason` names why a frame's motion did not come from its images; :class:`Failure` is the reason
as the odometry says it (a ``str``, the one-line text) carrying its code. :func:`motion_information` is the
6x6 Gauss-Newton information ``J^T W J`` of the stereo reprojection residuals in both images at the final
motion (unit pixel noise, Huber weights), so ``inv(information) * rms_px**2`` is the motion's covariance.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from enum import StrEnum
from typing import Protocol

import numpy as np

from groundmap.geometry import FloatArray


class FallbackReason(StrEnum):
    """Why a frame's motion did not come from its images (``""``: it did)."""

    NONE = ""
    FEW_KEYFRAME_FEATURES = "few_keyframe_features"  # the keyframe had too few stereo matches (dark, blank view)
    FEW_TEMPORAL_MATCHES = "few_temporal_matches"  # too few tracks survived the circular check
    NO_CONSENSUS = "no_consensus"  # RANSAC found no motion most tracks agree on
    FEW_INLIERS = "few_inliers"  # the refinement kept too few inliers
    HIGH_RMS = "high_rms"  # the inliers' reprojection RMS is too large
    IMPLAUSIBLE_MOTION = "implausible_motion"  # faster or turning faster than the vehicle can
    OTHER = "other"  # a reason the odometry gave without a code


class Failure(str):
    """A failure as the odometry says it (the text) with its code: ``Failure(FallbackReason.X, "text")``.

    A ``str``, so code that shows or compares the reason keeps working; :func:`reason_code` reads the code."""

    code: FallbackReason

    def __new__(cls, code: FallbackReason, text: str) -> Failure:
        self = super().__new__(cls, text)
        self.code = code
        return self


def reason_code(reason: str) -> FallbackReason:
    """The code of a step's reason: its own for a :class:`Failure`, NONE for ``""``, else OTHER."""
    if isinstance(reason, Failure):
        return reason.code
    return FallbackReason.NONE if not reason else FallbackReason.OTHER


class _HasFallback(Protocol):
    @property
    def fallback(self) -> FallbackReason: ...


def fallback_counts(steps: Iterable[_HasFallback]) -> dict[str, int]:
    """``{reason code: frames}`` of the steps whose motion did not come from their images, most frequent first."""
    counts = Counter(s.fallback.value for s in steps if s.fallback is not FallbackReason.NONE)
    return dict(counts.most_common())


def motion_information(
    cur_from_prev: FloatArray,
    X: FloatArray,
    uv_left: FloatArray,
    uv_right: FloatArray,
    K: FloatArray,
    baseline_m: float,
    huber_px: float,
    doffs_px: float = 0.0,
) -> FloatArray:
    """(6, 6) Gauss-Newton information of the motion from the stereo reprojection residuals in both images.

    Parameters ``xi = (omega [rad], v [m])`` of ``T <- exp(xi) T`` (rectified left frame, the perturbation
    :func:`~groundmap.odometry.motion.refine_stereo` solves for), unit pixel noise, Huber weights at
    ``huber_px`` on the residuals at ``cur_from_prev``. X: (N, 3) keyframe points, uv_*: (N, 2) their pixels now.
    Its smallest eigenvalues show the directions the images hardly constrain (far points: translation along
    the view; one patch of ground: rotation against translation)."""
    Xc = X @ cur_from_prev[:3, :3].T + cur_from_prev[:3, 3]
    z = Xc[:, 2]
    ok = np.isfinite(z) & (z > 1e-6)
    Xc, ul, ur = Xc[ok], uv_left[ok], uv_right[ok]
    if Xc.shape[0] == 0:
        return np.zeros((6, 6))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y, iz = Xc[:, 0], Xc[:, 1], 1.0 / Xc[:, 2]
    u_l = fx * x * iz + cx
    v = fy * y * iz + cy
    u_r = u_l - fx * baseline_m * iz + doffs_px
    residuals = np.stack([u_l - ul[:, 0], v - ul[:, 1], u_r - ur[:, 0], v - ur[:, 1]])  # (4, N)
    zero = np.zeros_like(x)
    # d(pixel)/d(Xc) per image row: (d/dx, d/dy, d/dz); d Xc = -[Xc]x omega + v
    rows = (
        (fx * iz, zero, -(u_l - cx) * iz),
        (zero, fy * iz, -(v - cy) * iz),
        (fx * iz, zero, -(u_l - cx) * iz + fx * baseline_m * iz * iz),
    )
    z_ = Xc[:, 2]
    J = np.empty((4, 6, x.size))
    for k, (a, b, c) in enumerate(rows):
        J[k] = [c * y - b * z_, a * z_ - c * x, b * x - a * y, a, b, c]
    J[3] = J[1]
    a_r = np.abs(residuals)
    w = np.where(a_r <= huber_px, 1.0, huber_px / np.maximum(a_r, 1e-12))  # (4, N)
    Jf = J.transpose(1, 0, 2).reshape(6, -1)
    info: FloatArray = (Jf * w.reshape(-1)) @ Jf.T
    return info


def motion_sigmas(information: FloatArray, rms_px: float) -> tuple[float, float]:
    """(rotation deg, translation m): the standard deviation along the worst-constrained direction of each block
    of the motion's covariance ``inv(information) * rms_px**2`` (NaN when singular or not measured)."""
    if not np.all(np.isfinite(information)) or not np.isfinite(rms_px):
        return float("nan"), float("nan")
    try:
        cov = np.linalg.inv(information) * max(rms_px, 1e-3) ** 2
    except np.linalg.LinAlgError:
        return float("nan"), float("nan")
    rot = float(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3])[-1], 0.0)))
    trans = float(np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:])[-1], 0.0)))
    return float(np.degrees(rot)), trans
