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


def _so3_exp(omega: npt.ArrayLike) -> FloatArray:
    """(3, 3) rotation matrix of a rotation vector (Rodrigues' formula; cv2.Rodrigues is the same, cheaper)."""
    return np.asarray(cv2.Rodrigues(np.asarray(omega, dtype=np.float64).reshape(3, 1))[0], dtype=np.float64)


def _motion_rows(a: FloatArray, b: FloatArray, c: FloatArray, Xc: FloatArray) -> list[FloatArray]:
    """The six columns d(pixel)/d(xi) of one image row from its projection derivatives ``(a, b, c)`` =
    d(pixel)/d(Xc) (each (N,)) and the moved points Xc (N, 3), for ``T <- exp(xi) T``, ``xi = (omega, v)``:
    ``d Xc = -[Xc]x omega + v``.

    Written out instead of a batched (N, 2, 3) @ (N, 3, 6) product: numpy's einsum / matmul over millions of tiny
    matrices costs more than the whole rest of the refinement.
    """
    x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    return [c * y - b * z, a * z - c * x, b * x - a * y, a, b, c]


def _huber_weights(r: FloatArray, huber_px: float) -> FloatArray:
    a = np.abs(r)
    return np.where(a <= huber_px, 1.0, huber_px / np.maximum(a, 1e-12))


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
    current rectified pair. Returns the refined 4x4 ``cur_from_prev``. Vectorised: one (6, 6) solve per iteration,
    the Jacobian written out per column (no batched small-matrix products).
    """
    T = T0.copy()
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    n = X.shape[0]
    zero = np.zeros(n)
    J = np.empty((6, 4, n))  # d(pixel)/d(xi): parameter, image row (u_l, v, u_r, v_r), point
    r = np.empty((4, n))
    for _ in range(iterations):
        Xc = apply(T, X)
        x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
        if np.any(z <= 1e-6):
            break
        iz = 1.0 / z
        u_l = fx * x * iz + cx
        v = fy * y * iz + cy
        r[0] = u_l - uv_left[:, 0]
        r[1] = v - uv_left[:, 1]
        r[2] = u_l - fx * baseline_m * iz + doffs_px - uv_right[:, 0]
        r[3] = v - uv_right[:, 1]
        a_u, a_v = fx * iz, fy * iz
        c_ul, c_v = -(u_l - cx) * iz, -(v - cy) * iz
        c_ur = c_ul + fx * baseline_m * iz * iz
        for k, (a, b, c) in enumerate(((a_u, zero, c_ul), (zero, a_v, c_v), (a_u, zero, c_ur))):
            for i, col in enumerate(_motion_rows(a, b, c, Xc)):
                J[i, k] = col
        J[:, 3] = J[:, 1]
        Jf = J.reshape(6, 4 * n)
        rf = r.reshape(-1)
        Jw = Jf * _huber_weights(rf, huber_px)
        H = Jw @ Jf.T
        g = Jw @ rf
        try:
            xi = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        dT = np.eye(4)
        dT[:3, :3] = _so3_exp(xi[:3])
        dT[:3, 3] = xi[3:]
        T = dT @ T
        if np.linalg.norm(xi) < 1e-8:  # 1e-8 rad / m: 1e-5 px at 1400 px focal length; further steps change nothing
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
    weights; the points are eliminated by the Schur complement (one (6, 6) solve per iteration). Every per-point
    block (the 3x3 point block, its inverse, the 6x3 coupling) is written out component by component over (N,)
    arrays: batched products and inverses of millions of tiny matrices cost far more in numpy. Returns the refined
    4x4 ``cur_from_key`` and the refined (N, 3) points.
    """
    T = T0.copy()
    X = X0.copy()
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    n = X.shape[0]
    zero = np.zeros(n)
    for _ in range(iterations):
        R, t = T[:3, :3], T[:3, 3]
        Xc = X @ R.T + t
        if np.any(X[:, 2] <= 1e-6) or np.any(Xc[:, 2] <= 1e-6):
            break
        # Residuals and derivatives of the 8 image rows of every point: keyframe left u, v, right u, v (the right
        # v equals the left one: rectified), then the same in the current pair. Each row is (N,) arrays.
        izk, izc = 1.0 / X[:, 2], 1.0 / Xc[:, 2]
        xk, yk, xc, yc = X[:, 0], X[:, 1], Xc[:, 0], Xc[:, 1]
        vk = fy * yk * izk + cy
        vc = fy * yc * izc + cy
        res = [
            fx * xk * izk + cx - key_left[:, 0],
            vk - key_left[:, 1],
            fx * (xk - baseline_m) * izk + cx + doffs_px - key_right[:, 0],
            vk - key_right[:, 1],
            fx * xc * izc + cx - cur_left[:, 0],
            vc - cur_left[:, 1],
            fx * (xc - baseline_m) * izc + cx + doffs_px - cur_right[:, 0],
            vc - cur_right[:, 1],
        ]
        w = [_huber_weights(ri, huber_px) for ri in res]
        # d(pixel)/d(point in the frame it is seen from) as (a, b, c); u rows have b = 0, v rows a = 0
        au_k, av_k = fx * izk, fy * izk
        au_c, av_c = fx * izc, fy * izc
        d_cam = [
            (au_k, zero, -fx * xk * izk * izk),
            (zero, av_k, -fy * yk * izk * izk),
            (au_k, zero, -fx * (xk - baseline_m) * izk * izk),
            (zero, av_k, -fy * yk * izk * izk),
            (au_c, zero, -fx * xc * izc * izc),
            (zero, av_c, -fy * yc * izc * izc),
            (au_c, zero, -fx * (xc - baseline_m) * izc * izc),
            (zero, av_c, -fy * yc * izc * izc),
        ]
        # d r / d X: keyframe rows directly, current rows through Xc = R X + t (row vector times R)
        Jp = [
            (a, b, c) if k < 4 else tuple(a * R[0, j] + b * R[1, j] + c * R[2, j] for j in range(3))
            for k, (a, b, c) in enumerate(d_cam)
        ]
        Jm = [_motion_rows(a, b, c, Xc) for a, b, c in d_cam[4:]]  # d r / d xi, current rows only
        # point blocks: Hpp (symmetric 3x3), gp (3)
        Hpp = [[np.zeros(n) for _ in range(3)] for _ in range(3)]
        gp = [np.zeros(n) for _ in range(3)]
        for k in range(8):
            wk, Jk, rk = w[k], Jp[k], res[k]
            for i in range(3):
                wJi = wk * Jk[i]
                gp[i] += wJi * rk
                for j in range(i, 3):
                    Hpp[i][j] += wJi * Jk[j]
        for i in range(3):
            Hpp[i][i] = Hpp[i][i] + 1e-12
            for j in range(i):
                Hpp[i][j] = Hpp[j][i]
        # motion-point coupling Hmp (6x3 per point), motion gradient and the summed motion block
        Hmp = [[np.zeros(n) for _ in range(3)] for _ in range(6)]
        gm = np.zeros(6)
        Jm_all = np.empty((4 * n, 6))
        w_all = np.empty(4 * n)
        r_all = np.empty(4 * n)
        for q in range(4):
            k = 4 + q
            wk, Jk, rk, Mq = w[k], Jp[k], res[k], Jm[q]
            for i in range(6):
                wMi = wk * Mq[i]
                for j in range(3):
                    Hmp[i][j] += wMi * Jk[j]
                Jm_all[q * n : (q + 1) * n, i] = Mq[i]
            w_all[q * n : (q + 1) * n] = wk
            r_all[q * n : (q + 1) * n] = rk
        Jmw = Jm_all * w_all[:, None]
        Hmm = Jmw.T @ Jm_all
        gm = Jmw.T @ r_all
        # inverse of the symmetric 3x3 point blocks (adjugate / determinant)
        a00, a01, a02 = Hpp[0]
        a11, a12, a22 = Hpp[1][1], Hpp[1][2], Hpp[2][2]
        c00 = a11 * a22 - a12 * a12
        c01 = a02 * a12 - a01 * a22
        c02 = a01 * a12 - a02 * a11
        det = a00 * c00 + a01 * c01 + a02 * c02
        if not np.all(np.isfinite(det)) or np.any(det == 0.0):
            break
        idet = 1.0 / det
        inv = [
            [c00 * idet, c01 * idet, c02 * idet],
            [c01 * idet, (a00 * a22 - a02 * a02) * idet, (a01 * a02 - a00 * a12) * idet],
            [c02 * idet, (a01 * a02 - a00 * a12) * idet, (a00 * a11 - a01 * a01) * idet],
        ]
        # M = Hmp Hpp^-1 (6x3 per point); Schur complement S = Hmm - sum M Hmp^T, g = gm - sum M gp
        M = np.empty((6, 3, n))
        for i in range(6):
            for j in range(3):
                M[i, j] = Hmp[i][0] * inv[0][j] + Hmp[i][1] * inv[1][j] + Hmp[i][2] * inv[2][j]
        Hmp_a = np.asarray(Hmp)  # (6, 3, n)
        S = Hmm - M.reshape(6, -1) @ Hmp_a.reshape(6, -1).T
        g = gm - M.reshape(6, -1) @ np.asarray(gp).reshape(-1)
        try:
            xi = -np.linalg.solve(S + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        # back-substitution of the points: dX = -Hpp^-1 (gp + Hmp^T xi)
        rhs = [gp[j] + np.tensordot(xi, Hmp_a[:, j], axes=1) for j in range(3)]
        dX = np.stack([-(inv[i][0] * rhs[0] + inv[i][1] * rhs[1] + inv[i][2] * rhs[2]) for i in range(3)], axis=1)
        dT = np.eye(4)
        dT[:3, :3] = _so3_exp(xi[:3])
        dT[:3, 3] = xi[3:]
        T = dT @ T
        X = X + dX
        if np.linalg.norm(xi) < 1e-10:
            break
    return T, X
