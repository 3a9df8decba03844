"""Frame-to-frame motion from 3D-2D stereo correspondences: RANSAC, then reprojection refinement in both images.

Geometry is the rectified stereo pair of :class:`groundmap.stereo.rectify.StereoRectification`: both images
share ``K_rect``, the right camera sits ``baseline_m`` along +x of the left one, so a point ``X`` (left rectified
optical frame, metres) projects to ``K X / Z`` in the left image and ``K (X - [B, 0, 0]) / Z`` in the right one.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from groundmap.geometry import FloatArray

BoolArray = npt.NDArray[np.bool_]


def triangulate(
    uv_left: npt.NDArray[Any], uv_right: npt.NDArray[Any], K: FloatArray, baseline_m: float, doffs_px: float = 0.0
) -> FloatArray:
    """(N, 2) rectified left/right pixels -> (N, 3) float64 points in the left rectified frame (m).

    Uses the mean row of both images and ``z = f B / (d + doffs)``; callers keep ``d + doffs`` positive
    (``doffs_px``: the right principal point's offset, 0 for pairs rectified by groundmap).
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ul = uv_left[:, 0].astype(np.float64)
    d = ul - uv_right[:, 0].astype(np.float64) + doffs_px
    v = 0.5 * (uv_left[:, 1].astype(np.float64) + uv_right[:, 1].astype(np.float64))
    z = fx * baseline_m / d
    return np.stack([(ul - cx) * z / fx, (v - cy) * z / fy, z], axis=1)


def project_stereo(
    X: FloatArray, K: FloatArray, baseline_m: float, doffs_px: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """(N, 3) points in the left rectified frame -> ((N, 2) left pixels, (N, 2) right pixels)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = X[:, 2]
    v = fy * X[:, 1] / z + cy
    ul = fx * X[:, 0] / z + cx
    ur = fx * (X[:, 0] - baseline_m) / z + cx + doffs_px
    return np.stack([ul, v], axis=1), np.stack([ur, v], axis=1)


def apply(T: FloatArray, X: FloatArray) -> FloatArray:
    """Apply a 4x4 transform to (N, 3) points."""
    return X @ T[:3, :3].T + T[:3, 3]


def scale_motion(b_from_a: FloatArray, factor: float) -> FloatArray:
    """The motion ``b_from_a`` scaled in time: rotation angle and translation both times ``factor``.

    Used by the constant-velocity model (a step of ``dt`` from a step measured over ``dt0`` is the old step
    scaled by ``dt / dt0``). Exact for motions along a straight line, first-order otherwise.
    """
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(b_from_a[:3, :3]).as_rotvec() * factor).as_matrix()
    out[:3, 3] = b_from_a[:3, 3] * factor
    return out


def average_motion(a: FloatArray, b: FloatArray) -> FloatArray:
    """The mid-point of two nearby rigid motions: a @ exp(log(a^-1 b) / 2)."""
    d = np.linalg.solve(a, b)
    half = np.eye(4)
    half[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(d[:3, :3]).as_rotvec() / 2).as_matrix()
    half[:3, 3] = d[:3, 3] / 2
    return a @ half


def stereo_residuals(
    T: FloatArray,
    X: FloatArray,
    uv_left: FloatArray,
    uv_right: FloatArray,
    K: FloatArray,
    baseline_m: float,
    doffs_px: float = 0.0,
) -> FloatArray:
    """(N, 4) reprojection residuals (left u, v, right u, v; px) of points ``X`` moved by ``T`` (cur_from_prev)."""
    Xc = apply(T, X)
    pl, pr = project_stereo(Xc, K, baseline_m, doffs_px)
    return np.concatenate([pl - uv_left, pr - uv_right], axis=1)


def refine_stereo(
    T0: FloatArray,
    X: FloatArray,
    uv_left: FloatArray,
    uv_right: FloatArray,
    K: FloatArray,
    baseline_m: float,
    huber_px: float = 1.0,
    iterations: int = 8,
    doffs_px: float = 0.0,
) -> FloatArray:
    """Minimise the reprojection error in both images over the 6-DoF motion ``T`` (Gauss-Newton, Huber weights).

    X: (N, 3) points in the previous left rectified frame; uv_left / uv_right: (N, 2) their pixels in the
    current rectified pair. Returns the refined 4x4 ``cur_from_prev``. Vectorised: one (6, 6) solve per iteration.
    """
    T = T0.copy()
    fx, fy = K[0, 0], K[1, 1]
    n = X.shape[0]
    for _ in range(iterations):
        Xc = apply(T, X)
        x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
        if np.any(z <= 1e-6):
            break
        iz = 1.0 / z
        r = stereo_residuals(T, X, uv_left, uv_right, K, baseline_m, doffs_px).reshape(n, 4)
        # d(pixel)/d(Xc): rows u_l, v, u_r, v_r
        J_proj = np.zeros((n, 4, 3))
        J_proj[:, 0, 0] = fx * iz
        J_proj[:, 0, 2] = -fx * x * iz * iz
        J_proj[:, 1, 1] = fy * iz
        J_proj[:, 1, 2] = -fy * y * iz * iz
        J_proj[:, 2, 0] = fx * iz
        J_proj[:, 2, 2] = -fx * (x - baseline_m) * iz * iz
        J_proj[:, 3] = J_proj[:, 1]
        # d(Xc)/d(xi) for T <- exp(xi) T, xi = (omega, v): d Xc = -[Xc]x omega + v
        J_pt = np.zeros((n, 3, 6))
        J_pt[:, 0, 1], J_pt[:, 0, 2] = z, -y
        J_pt[:, 1, 0], J_pt[:, 1, 2] = -z, x
        J_pt[:, 2, 0], J_pt[:, 2, 1] = y, -x
        J_pt[:, :, 3:] = np.eye(3)
        J = np.einsum("nij,njk->nik", J_proj, J_pt).reshape(4 * n, 6)
        rf = r.reshape(-1)
        a = np.abs(rf)
        w = np.where(a <= huber_px, 1.0, huber_px / np.maximum(a, 1e-12))
        H = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ rf
        try:
            xi = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        dT = np.eye(4)
        dT[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
        dT[:3, 3] = xi[3:]
        T = dT @ T
        if np.linalg.norm(xi) < 1e-10:
            break
    return T


def ransac_pnp(
    X: FloatArray,
    uv_left: FloatArray,
    K: FloatArray,
    guess: FloatArray | None,
    reproj_px: float,
    iterations: int,
    confidence: float,
) -> tuple[FloatArray | None, BoolArray]:
    """RANSAC motion from (N, 3) previous-frame points and their (N, 2) current left pixels (cv2.solvePnPRansac).

    Returns ``cur_from_prev`` (4x4) or None when no consensus, and the (N,) inlier mask.
    """
    n = X.shape[0]
    mask = np.zeros(n, bool)
    if n < 6:
        return None, mask
    use_guess = guess is not None
    rvec0 = cv2.Rodrigues(guess[:3, :3])[0] if guess is not None else np.zeros((3, 1))
    tvec0 = guess[:3, 3].reshape(3, 1).copy() if guess is not None else np.zeros((3, 1))
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X.reshape(-1, 1, 3),
            uv_left.astype(np.float64).reshape(-1, 1, 2),
            K,
            None,
            rvec0,
            tvec0,
            useExtrinsicGuess=use_guess,
            iterationsCount=iterations,
            reprojectionError=reproj_px,
            confidence=confidence,
            flags=cv2.SOLVEPNP_AP3P,
        )
    except cv2.error:
        return None, mask
    if not ok or inl is None or len(inl) < 6:
        return None, mask
    mask[inl.reshape(-1)] = True
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T, mask


def _proj_jac(Xc: FloatArray, fx: float, fy: float) -> FloatArray:
    """(N, 2, 3) d(u, v)/d(Xc) of the pinhole projection."""
    iz = 1.0 / Xc[:, 2]
    J = np.zeros((Xc.shape[0], 2, 3))
    J[:, 0, 0] = fx * iz
    J[:, 0, 2] = -fx * Xc[:, 0] * iz * iz
    J[:, 1, 1] = fy * iz
    J[:, 1, 2] = -fy * Xc[:, 1] * iz * iz
    return J


def refine_two_view(
    T0: FloatArray,
    X0: FloatArray,
    key_left: FloatArray,
    key_right: FloatArray,
    cur_left: FloatArray,
    cur_right: FloatArray,
    K: FloatArray,
    baseline_m: float,
    huber_px: float = 1.0,
    iterations: int = 3,
    doffs_px: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """Two-view stereo bundle adjustment: the motion ``T`` (cur_from_key) and every point together.

    Minimises the reprojection error of (N, 3) points ``X0`` (keyframe left rectified frame, m; refined too) in
    all four images: ``key_left``, ``key_right``, ``cur_left``, ``cur_right`` (N, 2) rectified pixels. Unlike
    :func:`refine_stereo`, which holds the keyframe's triangulated points fixed, the points' stereo noise is
    not taken for truth (errors-in-variables), which removes a bias of the motion. Gauss-Newton with Huber
    weights; the points are eliminated by the Schur complement (vectorised (N, 3, 3) blocks, one (6, 6) solve
    per iteration). Returns the refined 4x4 ``cur_from_key`` and the refined (N, 3) points.
    """
    T = T0.copy()
    X = X0.copy()
    fx, fy = K[0, 0], K[1, 1]
    n = X.shape[0]
    b = np.array([baseline_m, 0.0, 0.0])
    obs = np.concatenate([key_left, key_right, cur_left, cur_right], axis=1).reshape(n, 4, 2)
    for _ in range(iterations):
        Xc = apply(T, X)
        if np.any(X[:, 2] <= 1e-6) or np.any(Xc[:, 2] <= 1e-6):
            break
        kl, kr = project_stereo(X, K, baseline_m, doffs_px)
        cl, cr = project_stereo(Xc, K, baseline_m, doffs_px)
        r = np.stack([kl, kr, cl, cr], axis=1) - obs  # (n, 4, 2)
        Jk_l = _proj_jac(X, fx, fy)
        Jk_r = _proj_jac(X - b, fx, fy)
        Jc_l = _proj_jac(Xc, fx, fy)
        Jc_r = _proj_jac(Xc - b, fx, fy)
        R = T[:3, :3]
        Jp = np.stack([Jk_l, Jk_r, Jc_l @ R, Jc_r @ R], axis=1).reshape(n, 8, 3)  # d r / d X
        J_pt = np.zeros((n, 3, 6))
        J_pt[:, 0, 1], J_pt[:, 0, 2] = Xc[:, 2], -Xc[:, 1]
        J_pt[:, 1, 0], J_pt[:, 1, 2] = -Xc[:, 2], Xc[:, 0]
        J_pt[:, 2, 0], J_pt[:, 2, 1] = Xc[:, 1], -Xc[:, 0]
        J_pt[:, :, 3:] = np.eye(3)
        Jm = np.zeros((n, 8, 6))
        Jm[:, 4:6] = Jc_l @ J_pt
        Jm[:, 6:8] = Jc_r @ J_pt
        rf = r.reshape(n, 8)
        a = np.abs(rf)
        w = np.where(a <= huber_px, 1.0, huber_px / np.maximum(a, 1e-12))
        Jpw_t = (Jp * w[:, :, None]).transpose(0, 2, 1)  # (n, 3, 8)
        Jmw_t = (Jm * w[:, :, None]).transpose(0, 2, 1)  # (n, 6, 8)
        Hpp = Jpw_t @ Jp + 1e-12 * np.eye(3)
        Hmp = Jmw_t @ Jp  # (n, 6, 3)
        gp = (Jpw_t @ rf[:, :, None])[:, :, 0]
        gm = (Jmw_t @ rf[:, :, None])[:, :, 0]
        Hmm = Jmw_t.transpose(1, 0, 2).reshape(6, -1) @ Jm.reshape(-1, 6)
        try:
            Hpp_inv = np.linalg.inv(Hpp)
        except np.linalg.LinAlgError:
            break
        M = Hmp @ Hpp_inv  # (n, 6, 3)
        S = Hmm - (M.transpose(1, 0, 2).reshape(6, -1) @ Hmp.transpose(0, 2, 1).reshape(-1, 6))
        g = gm.sum(axis=0) - (M.transpose(1, 0, 2).reshape(6, -1) @ gp.reshape(-1))
        try:
            xi = -np.linalg.solve(S + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        dX = -(Hpp_inv @ (gp + (Hmp.transpose(0, 2, 1) @ xi))[:, :, None])[:, :, 0]
        dT = np.eye(4)
        dT[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
        dT[:3, 3] = xi[3:]
        T = dT @ T
        X = X + dX
        if np.linalg.norm(xi) < 1e-10:
            break
    return T, X
