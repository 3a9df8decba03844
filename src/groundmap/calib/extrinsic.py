"""Extrinsics from checkerboards: thermal camera to left camera, and left camera to vehicle (the mount).

- ``calibrate_thermal_to_left``: simultaneous views of one (heated) board by the left and the thermal camera;
  with both intrinsics fixed, ``cv2.stereoCalibrate`` solves ``thermal_from_left`` and every board pose by least
  squares on the reprojection errors in both images (the paper's procedure). A thermal board can show inverted
  polarity, which numbers its corners from the other end: both numberings are solved and the consistent one
  (lower RMS) is kept.
- ``calibrate_mount``: views of the board at known poses ``vehicle_from_board`` (board frame as in
  :mod:`groundmap.calib.board`); all corners of all views, put in the vehicle frame, give one PnP problem whose
  least-squares solution (SQPnP start, Levenberg-Marquardt refinement) is ``left_from_vehicle``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from groundmap.calib.board import Board, Detection, Polarity, coverage, detect_board
from groundmap.calib.camera import BOARD_NOT_FOUND_ADVICE, MIN_VIEWS, OUTLIER_FACTOR, OUTLIER_MIN_PX, _orthonormal
from groundmap.calib.report import GOOD_RMS_PX, CalibrationReport, ViewError, fail
from groundmap.errors import InputError
from groundmap.geometry import check_transform, invert, make_transform, rotation_angle_deg
from groundmap.rig import CameraModel
from groundmap.types import FloatArray


def _stereo_fixed(
    obj: list[npt.NDArray[np.float32]],
    ia: list[npt.NDArray[np.float32]],
    ib: list[npt.NDArray[np.float32]],
    a: CameraModel,
    b: CameraModel,
) -> tuple[float, FloatArray, FloatArray]:
    """stereoCalibrate with both intrinsics fixed: (rms_px, b_from_a (4x4), per-view RMS (N,))."""
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-9)
    out: Any = cv2.stereoCalibrateExtended(
        obj,
        [x.reshape(-1, 1, 2) for x in ia],
        [x.reshape(-1, 1, 2) for x in ib],
        a.K.copy(),
        a.dist.copy(),
        b.K.copy(),
        b.dist.copy(),
        a.size_px,
        np.eye(3),
        np.zeros((3, 1)),
        flags=cv2.CALIB_FIX_INTRINSIC,
        criteria=crit,
    )
    rms, R, T = out[0], out[5], out[6]
    per_view = np.sqrt(np.mean(np.asarray(out[-1], dtype=np.float64).reshape(-1, 2) ** 2, axis=1))
    return float(rms), make_transform(_orthonormal(np.asarray(R, np.float64)), np.asarray(T).reshape(3)), per_view


def _joint_refine(
    obj: npt.NDArray[np.float32],
    il: list[npt.NDArray[np.float32]],
    it: list[npt.NDArray[np.float32]],
    left: CameraModel,
    thermal: CameraModel,
    thermal_from_left: FloatArray,
) -> tuple[CameraModel, FloatArray, float, FloatArray]:
    """Least squares over the thermal intrinsics (fx fy cx cy k1 k2 p1 p2), ``thermal_from_left`` and every
    board pose, with the left camera fixed: each board pose is pinned by the sharper left view, so the small
    thermal image's intrinsics are far better determined than by thermal views alone.

    Returns the refined thermal camera, ``thermal_from_left``, the RMS over both images and per-view RMS (N,).
    """
    n = len(il)
    m = obj.shape[0]
    poses = []
    for uv in il:
        _, rv, tv = cv2.solvePnP(
            obj, uv.reshape(-1, 1, 2).astype(np.float64), left.K, left.dist, flags=cv2.SOLVEPNP_IPPE
        )
        rv, tv = cv2.solvePnPRefineLM(obj, uv.reshape(-1, 1, 2).astype(np.float64), left.K, left.dist, rv, tv)
        poses.append(np.concatenate([np.asarray(rv).reshape(3), np.asarray(tv).reshape(3)]))
    d0 = np.concatenate([thermal.dist, np.zeros(max(0, 5 - thermal.dist.size))])[:5]
    full0 = np.concatenate(
        [
            [thermal.fx_px, thermal.fy_px, thermal.cx_px, thermal.cy_px],
            d0[:4],
            Rotation.from_matrix(thermal_from_left[:3, :3]).as_rotvec(),
            thermal_from_left[:3, 3],
            np.concatenate(poses),
        ]
    )
    # Every parameter is free: holding p1 p2 at the thermal step's 0 was measured worse on the simulator's set
    # (0.41 vs 0.33 deg); the mask stays for parameters a caller wants fixed.
    free = np.ones(full0.size, dtype=bool)
    x0 = full0[free]

    def full(x: FloatArray) -> FloatArray:
        out = full0.copy()
        out[free] = x
        return out

    uv_l = np.stack([u.reshape(-1, 2) for u in il]).astype(np.float64)
    uv_t = np.stack([u.reshape(-1, 2) for u in it]).astype(np.float64)
    objd = obj.astype(np.float64)

    def unpack(xf: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        x = full(xf)
        K = np.array([[x[0], 0.0, x[2]], [0.0, x[1], x[3]], [0.0, 0.0, 1.0]])
        dist = np.concatenate([x[4:8], d0[4:5]])
        R_tl = Rotation.from_rotvec(x[8:11]).as_matrix()
        return K, dist, R_tl, x[11:14], x[14:].reshape(n, 6)

    def residuals(x: FloatArray) -> FloatArray:
        K, dist, R_tl, t_tl, pv = unpack(x)
        out = np.empty((n, 2, m, 2))
        R_lb = Rotation.from_rotvec(pv[:, :3]).as_matrix()
        for i in range(n):
            pl, _ = cv2.projectPoints(objd, pv[i, :3], pv[i, 3:], left.K, left.dist)
            R_tb = R_tl @ R_lb[i]
            pt, _ = cv2.projectPoints(objd, cv2.Rodrigues(R_tb)[0], R_tl @ pv[i, 3:] + t_tl, K, dist)
            out[i, 0] = pl.reshape(-1, 2) - uv_l[i]
            out[i, 1] = pt.reshape(-1, 2) - uv_t[i]
        res: FloatArray = out.reshape(-1)
        return res

    sparsity = lil_matrix((n * 2 * m * 2, full0.size), dtype=np.int8)
    for i in range(n):
        rows_l = slice(i * 4 * m, i * 4 * m + 2 * m)
        rows_t = slice(i * 4 * m + 2 * m, (i + 1) * 4 * m)
        sparsity[rows_l, 14 + 6 * i : 20 + 6 * i] = 1
        sparsity[rows_t, 0:14] = 1
        sparsity[rows_t, 14 + 6 * i : 20 + 6 * i] = 1
    sol = least_squares(
        residuals, x0, jac_sparsity=sparsity.tocsc()[:, np.flatnonzero(free)], x_scale="jac", method="trf", max_nfev=200
    )
    K, dist, R_tl, t_tl, _ = unpack(sol.x)
    r = sol.fun.reshape(n, 2, m, 2)
    per_view = np.sqrt(np.mean(r**2, axis=(1, 2, 3)))
    cam = CameraModel(thermal.width_px, thermal.height_px, K, dist, thermal.model, thermal.name)
    return cam, make_transform(_orthonormal(R_tl), t_tl), float(np.sqrt(np.mean(r**2))), per_view


def calibrate_thermal_to_left(
    views: Iterable[tuple[str, npt.NDArray[Any], npt.NDArray[Any]]],
    board: Board,
    left: CameraModel,
    thermal: CameraModel,
    *,
    refine_thermal_intrinsics: bool = True,
) -> tuple[FloatArray, CameraModel, CalibrationReport]:
    """``thermal_from_left`` (4x4, metres) from simultaneous ``(name, left_image, thermal_counts)`` views.

    ``left`` and ``thermal`` are the calibrated intrinsics (from the stereo and thermal steps). With
    ``refine_thermal_intrinsics`` (default) the thermal intrinsics are refined jointly (:func:`_joint_refine`)
    and returned; otherwise ``thermal`` is returned unchanged.
    """
    report = CalibrationReport("thermal-stereo")
    both: list[tuple[str, Detection, Detection]] = []
    left_found = thermal_found = 0
    for name, left_img, thermal_img in views:
        report.views_total += 1
        dl = detect_board(left_img, board, Polarity.VISIBLE)
        dt = detect_board(thermal_img, board, Polarity.THERMAL)
        left_found += dl is not None
        thermal_found += dt is not None
        for det, cam, want in ((dl, "left", left.size_px), (dt, "thermal", thermal.size_px)):
            if det is not None and det.image_size_px != want:
                raise fail(
                    report,
                    f"{name}: {cam} image is {det.image_size_px} px but the rig's {cam} camera is {want}",
                    f"give the {cam} images the camera was calibrated with",
                )
        if dl is None or dt is None:
            which = (
                "left and thermal images"
                if dl is None and dt is None
                else "left image"
                if dl is None
                else "thermal image"
            )
            report.reject(name, f"board {board.label} not found in the {which}")
            continue
        both.append((name, dl, dt))
    report.figures["left_views_with_board"] = left_found
    report.figures["thermal_views_with_board"] = thermal_found
    if not both:
        raise fail(
            report,
            f"board {board.label} not found in both images of any of {report.views_total} views "
            f"(left found it in {left_found}, thermal in {thermal_found})",
            BOARD_NOT_FOUND_ADVICE + "; heat the board evenly so its squares differ by a few degrees",
        )
    if len(both) < MIN_VIEWS:
        raise fail(
            report,
            f"only {len(both)} views show the board to both cameras (need at least {MIN_VIEWS})",
            "record 8 or more simultaneous views with the board at different places and tilts",
        )
    views_used = both
    best: tuple[float, FloatArray, FloatArray, bool] | None = None
    for attempt in range(2):
        obj = [board.object_points()] * len(views_used)
        il = [v[1].corners_px for v in views_used]
        best = None
        for reverse in (False, True):
            it = [(v[2].reversed() if reverse else v[2]).corners_px for v in views_used]
            rms, T, per_view = _stereo_fixed(obj, il, it, left, thermal)
            if best is None or rms < best[0]:
                best = (rms, T, per_view, reverse)
        assert best is not None
        per_view = best[2]
        limit = max(OUTLIER_FACTOR * float(np.median(per_view)), OUTLIER_MIN_PX)
        bad = per_view > limit
        if attempt == 1 or not np.any(bad) or int((~bad).sum()) < MIN_VIEWS:
            break
        for v, e in zip(views_used, per_view, strict=True):
            if e > limit:
                report.reject(v[0], f"reprojection error {e:.2f} px is an outlier (> {limit:.2f} px)")
        views_used = [v for v, b in zip(views_used, bad, strict=True) if not b]
    assert best is not None
    rms, thermal_from_left, per_view, reversed_ = best
    thermal_out = thermal
    if refine_thermal_intrinsics:
        it = [(v[2].reversed() if reversed_ else v[2]).corners_px for v in views_used]
        refined, T, rms_j, pv_j = _joint_refine(
            board.object_points(), [v[1].corners_px for v in views_used], it, left, thermal, thermal_from_left
        )
        f = report.figures
        f["thermal_fx_px_before"], f["thermal_fx_px"] = thermal.fx_px, refined.fx_px
        f["thermal_cx_px_before"], f["thermal_cx_px"] = thermal.cx_px, refined.cx_px
        f["thermal_cy_px_before"], f["thermal_cy_px"] = thermal.cy_px, refined.cy_px
        f["rms_px_fixed_intrinsics"] = rms
        thermal_out, thermal_from_left, rms, per_view = refined, T, rms_j, pv_j
    report.figures["thermal_intrinsics_refined"] = bool(refine_thermal_intrinsics)
    report.rms_px = rms
    report.views = [
        ViewError(n, float(e), f"{dl.method} | {dt.method}")
        for (n, dl, dt), e in zip(views_used, per_view, strict=True)
    ]
    for cam, dets, size in (
        ("left", [v[1] for v in views_used], left.size_px),
        ("thermal", [v[2] for v in views_used], thermal.size_px),
    ):
        cov, missing = coverage([d.corners_px for d in dets], size)
        report.coverage[cam], report.uncovered[cam] = cov, missing
    report.figures["thermal_from_left"] = thermal_from_left.tolist()
    report.figures["thermal_from_left_t_m"] = thermal_from_left[:3, 3].tolist()
    report.figures["rotation_deg"] = rotation_angle_deg(thermal_from_left[:3, :3])
    report.figures["thermal_corner_numbering_reversed"] = bool(reversed_)
    report.figures["views_used"] = len(views_used)
    if rms > 2 * GOOD_RMS_PX:
        report.advise(
            f"RMS {rms:.2f} px is high: check that the left and thermal images were taken at the same "
            "instant and that the intrinsics in the rig are calibrated"
        )
    # The left intrinsics are fixed here (from the stereo step), and the narrower thermal view bounds the left
    # coverage: only the thermal image's coverage says whether more views are needed.
    report.check_coverage(("thermal",))
    report.ok = True
    return thermal_from_left, thermal_out, report


def calibrate_mount(
    views: Iterable[tuple[str, npt.NDArray[Any], npt.ArrayLike]], board: Board, left: CameraModel
) -> tuple[FloatArray, CalibrationReport]:
    """``vehicle_from_left`` (4x4, metres) from left images of the board at known poses.

    ``views``: ``(name, left_image, vehicle_from_board)`` with ``vehicle_from_board`` a 4x4 transform (metres)
    of the board frame (origin at the first inner corner, x along the rows of corners) in the vehicle frame
    (x forward, y left, z up). One view suffices; several placements constrain the solution better.
    """
    report = CalibrationReport("mount")
    obj_v: list[FloatArray] = []
    img: list[npt.NDArray[np.float32]] = []
    names: list[tuple[str, str]] = []
    for name, image, pose in views:
        report.views_total += 1
        try:
            vehicle_from_board = check_transform(np.asarray(pose, dtype=np.float64), f"{name}: vehicle_from_board")
        except InputError as err:
            raise fail(report, str(err), "give the board pose as a 4x4 rigid transform in metres") from err
        det = detect_board(image, board, Polarity.VISIBLE)
        if det is None:
            report.reject(name, f"board {board.label} not found")
            continue
        if det.image_size_px != left.size_px:
            raise fail(
                report,
                f"{name}: image is {det.image_size_px} px but the rig's left camera is {left.size_px}",
                "give images of the left camera",
            )
        pts = board.object_points().astype(np.float64)
        obj_v.append(pts @ vehicle_from_board[:3, :3].T + vehicle_from_board[:3, 3])
        img.append(det.corners_px)
        names.append((name, det.method))
    if not img:
        raise fail(
            report, f"board {board.label} not found in any of {report.views_total} views", BOARD_NOT_FOUND_ADVICE
        )
    P = np.concatenate(obj_v).reshape(-1, 1, 3)
    uv = np.concatenate(img).astype(np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(P, uv, left.K, left.dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise fail(
            report,
            "PnP found no camera pose for the board corners",
            "check the board poses (metres, vehicle frame) and the board size",
        )
    rvec, tvec = cv2.solvePnPRefineLM(
        P, uv, left.K, left.dist, rvec, tvec, (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12)
    )
    left_from_vehicle = make_transform(
        _orthonormal(np.asarray(cv2.Rodrigues(rvec)[0], np.float64)), np.asarray(tvec, np.float64).reshape(3)
    )
    proj, _ = cv2.projectPoints(P, rvec, tvec, left.K, left.dist)
    err2 = np.sum((proj.reshape(-1, 2) - uv.reshape(-1, 2)) ** 2, axis=1)
    n = board.n_corners
    per_view = np.sqrt(err2.reshape(-1, n).mean(axis=1))
    vehicle_from_left = invert(left_from_vehicle)
    report.rms_px = float(np.sqrt(err2.mean()))
    report.views = [ViewError(nm, float(e), m) for (nm, m), e in zip(names, per_view, strict=True)]
    cov, missing = coverage(img, left.size_px)
    report.coverage["left"], report.uncovered["left"] = cov, missing
    axis = vehicle_from_left[:3, 2]  # the optical axis in the vehicle frame
    report.figures["vehicle_from_left"] = vehicle_from_left.tolist()
    report.figures["left_position_in_vehicle_m"] = vehicle_from_left[:3, 3].tolist()
    report.figures["optical_axis_pitch_down_deg"] = float(np.degrees(np.arcsin(np.clip(-axis[2], -1, 1))))
    depth = (P.reshape(-1, 3) @ left_from_vehicle[:3, :3].T + left_from_vehicle[:3, 3])[:, 2]
    if np.any(depth <= 0):
        raise fail(
            report,
            "the solved camera has board corners behind it",
            "check that the board poses are vehicle_from_board (board frame to vehicle frame), in metres",
        )
    if report.rms_px > 2 * GOOD_RMS_PX:
        report.advise(
            f"RMS {report.rms_px:.2f} px is high: the board poses given do not match the images "
            "(wrong pose, wrong corner numbering or wrong square size)"
        )
    if len(img) == 1:
        report.advise(
            "one view: the mount is as good as that single board pose; add placements at other "
            "distances for a better-conditioned solution"
        )
    report.ok = True
    return vehicle_from_left, report
