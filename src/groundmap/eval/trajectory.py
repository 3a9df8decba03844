"""Trajectory metrics against ground truth (the TUM trajectory files are :mod:`groundmap.io.tum`).

- :func:`relative_errors`: the KITTI odometry metric (Geiger et al. 2012, ``devkit/cpp/evaluate_odometry.cpp``):
  for every start frame (every ``step_frames``) and every sub-sequence length L, find the first frame whose
  distance travelled along the *true* path exceeds the start's by L, compare the true and estimated relative
  poses between the two, and divide the translation error by L (reported in %) and the rotation angle by L
  (deg/m). KITTI uses L = 100..800 m; groundmap's runs are 10-30 m, so the lengths are a parameter, with
  default :data:`DEFAULT_LENGTHS_M` = 2, 4, 6, 8, 10 m.
- :func:`absolute_trajectory_error`: RMSE of position differences after an optional alignment (none, SE(3)
  or Sim(3), Umeyama 1991 closed form; Horn's method gives the same rotation).

Trajectories are associated by stamp: the truth is interpolated (SLERP) at the estimate's stamps, and
estimate stamps outside the truth's span are left out.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from groundmap.errors import InputError
from groundmap.geometry import FloatArray, OutOfRange, Trajectory, invert

__all__ = [
    "DEFAULT_LENGTHS_M",
    "AbsoluteError",
    "Alignment",
    "RelativeErrors",
    "absolute_trajectory_error",
    "associate",
    "relative_errors",
    "umeyama",
]

DEFAULT_LENGTHS_M: tuple[float, ...] = (2.0, 4.0, 6.0, 8.0, 10.0)


class Alignment(StrEnum):
    """How the estimate is aligned to the truth before the absolute trajectory error."""

    NONE = "none"  # both already share the world frame (groundmap: the vehicle at the first frame)
    SE3 = "se3"  # best rotation + translation (Umeyama without scale)
    SIM3 = "sim3"  # ... and scale (monocular methods)


@dataclass(frozen=True)
class RelativeErrors:
    """KITTI-style relative errors.

    translation_pct / rotation_deg_per_m: means over all (start, length) pairs, as KITTI reports them.
    per_length: {L: (translation %, rotation deg/m, number of pairs)}; lengths with no pair are left out.
    """

    translation_pct: float
    rotation_deg_per_m: float
    n_pairs: int
    per_length: dict[float, tuple[float, float, int]]


@dataclass(frozen=True)
class AbsoluteError:
    """Position error after alignment: RMSE, mean, median and max (m), plus the alignment used."""

    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float
    n_poses: int
    truth_from_estimate: FloatArray  # (4, 4) the alignment (a similarity when scale != 1)
    scale: float


def associate(truth: Trajectory, estimate: Trajectory) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int64]]:
    """Truth interpolated at the estimate's stamps inside the truth's span: ((M,4,4) truth, (M,4,4) estimate, t_ns)."""
    T, inside = truth.interpolate_with_mask(estimate.t_ns, OutOfRange.NAN)
    if not np.any(inside):
        raise InputError(
            f"trajectory evaluation: the estimate's stamps [{estimate.t_ns[0]}, {estimate.t_ns[-1]}] ns "
            f"do not overlap the truth's [{truth.t_ns[0]}, {truth.t_ns[-1]}] ns"
        )
    return T[inside], estimate.world_from_body[inside], estimate.t_ns[inside]


def relative_errors(
    truth: Trajectory, estimate: Trajectory, lengths_m: tuple[float, ...] = DEFAULT_LENGTHS_M, step_frames: int = 1
) -> RelativeErrors:
    """KITTI-style relative translation (%) and rotation (deg/m) errors over sub-sequences of ``lengths_m``.

    truth / estimate: trajectories ``world_from_body`` (their worlds may differ: only relative poses are used).
    step_frames: spacing of the start frames (KITTI uses 10 at 10 Hz; 1 uses every frame).
    Raises InputError when the path is shorter than every length.
    """
    if not lengths_m or any(not (L > 0) for L in lengths_m):
        raise InputError(f"relative_errors: lengths_m must be positive lengths in m, got {lengths_m}")
    if step_frames < 1:
        raise InputError(f"relative_errors: step_frames must be >= 1, got {step_frames}")
    gt, est, _ = associate(truth, estimate)
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    starts = np.arange(0, gt.shape[0], step_frames)
    t_errs: list[npt.NDArray[np.float64]] = []
    r_errs: list[npt.NDArray[np.float64]] = []
    per_length: dict[float, tuple[float, float, int]] = {}
    for L in lengths_m:  # a handful of lengths; everything inside is vectorised over start frames
        ends = np.searchsorted(dist, dist[starts] + L, side="left")
        ok = ends < gt.shape[0]
        if not np.any(ok):
            continue
        s, e = starts[ok], ends[ok]
        rel_gt = invert(gt[s]) @ gt[e]
        rel_est = invert(est[s]) @ est[e]
        err = invert(rel_est) @ rel_gt
        t_err = np.linalg.norm(err[:, :3, 3], axis=1) / L
        r_err = np.degrees(np.linalg.norm(Rotation.from_matrix(err[:, :3, :3]).as_rotvec(), axis=1)) / L
        per_length[float(L)] = (float(100.0 * t_err.mean()), float(r_err.mean()), int(t_err.size))
        t_errs.append(t_err)
        r_errs.append(r_err)
    if not t_errs:
        raise InputError(
            f"relative_errors: the true path is {dist[-1]:.2f} m long, shorter than every sub-sequence "
            f"length {tuple(lengths_m)} m; pass shorter lengths_m"
        )
    t_all = np.concatenate(t_errs)
    r_all = np.concatenate(r_errs)
    return RelativeErrors(float(100.0 * t_all.mean()), float(r_all.mean()), int(t_all.size), per_length)


def umeyama(src: FloatArray, dst: FloatArray, with_scale: bool = False) -> tuple[FloatArray, float]:
    """Similarity ``dst ~ s R src + t`` minimising squared error (Umeyama 1991). src, dst: (N, 3).

    Returns the 4x4 ``dst_from_src`` (rotation and translation; the scale is applied to the rotation block
    when ``with_scale``) and the scale.
    """
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise InputError(f"umeyama: need two (N, 3) point sets with N >= 3, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / src.shape[0]
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = float(np.mean(np.sum(xs**2, axis=1)))
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    T = np.eye(4)
    T[:3, :3] = scale * R
    T[:3, 3] = mu_d - scale * R @ mu_s
    return T, scale


def absolute_trajectory_error(
    truth: Trajectory, estimate: Trajectory, alignment: Alignment | str = Alignment.NONE
) -> AbsoluteError:
    """Absolute trajectory error (m) of positions, after the chosen alignment of the estimate onto the truth."""
    align = Alignment(alignment)
    gt, est, _ = associate(truth, estimate)
    p_gt, p_est = gt[:, :3, 3], est[:, :3, 3]
    T, scale = np.eye(4), 1.0
    if align is not Alignment.NONE:
        if p_gt.shape[0] < 3:
            raise InputError(
                f"absolute_trajectory_error: {align.value} alignment needs >= 3 poses, got {p_gt.shape[0]}"
            )
        T, scale = umeyama(p_est, p_gt, with_scale=align is Alignment.SIM3)
    aligned = p_est @ T[:3, :3].T + T[:3, 3]
    e = np.linalg.norm(aligned - p_gt, axis=1)
    return AbsoluteError(
        float(np.sqrt(np.mean(e**2))), float(e.mean()), float(np.median(e)), float(e.max()), int(e.size), T, scale
    )
