"""Intrinsic calibration of one camera and of the stereo pair (OpenCV calibrateCamera / stereoCalibrate).

Views are ``(name, image)`` pairs (any iterable, so images can load lazily); images are RGB uint8, gray uint8
or thermal uint16 counts. Outputs are :class:`groundmap.rig.CameraModel` / :class:`groundmap.rig.StereoRig`
(camera optical frames, ``right_from_left`` in metres) and a :class:`CalibrationReport`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.calib.board import Board, Detection, Polarity, coverage, detect_board
from groundmap.calib.report import GOOD_RMS_PX, RECOMMENDED_VIEWS, CalibrationReport, ViewError, fail
from groundmap.geometry import make_transform, rotation_angle_deg
from groundmap.rig import CameraModel, StereoRig
from groundmap.types import FloatArray

MIN_VIEWS = 3
OUTLIER_FACTOR = 3.0  # a view whose RMS exceeds this many times the median (and OUTLIER_MIN_PX) is dropped
OUTLIER_MIN_PX = 1.0


@dataclass(frozen=True, eq=False)
class DetectedView:
    name: str
    detection: Detection


BOARD_NOT_FOUND_ADVICE = (
    "check that --board gives the INNER corners as COLSxROWS (a board of 10x7 squares is "
    "9x6), that the whole board is inside the image, in focus and not over-exposed"
)


def detect_views(
    views: Iterable[tuple[str, npt.NDArray[Any]]],
    board: Board,
    report: CalibrationReport,
    polarity: Polarity = Polarity.VISIBLE,
    camera: str = "",
) -> list[DetectedView]:
    """Detect the board in every view; views without it are recorded in ``report.rejected``."""
    found: list[DetectedView] = []
    size: tuple[int, int] | None = None
    for name, image in views:
        report.views_total += 1
        det = detect_board(image, board, polarity)
        if det is None:
            report.reject(name, f"board {board.label} not found" + (f" in the {camera} image" if camera else ""))
            continue
        if size is not None and det.image_size_px != size:
            report.reject(name, f"image size {det.image_size_px} differs from the first view's {size}")
            continue
        size = det.image_size_px
        found.append(DetectedView(name, det))
    return found


def _check_found(report: CalibrationReport, found: int, camera: str, board: Board) -> None:
    what = f"{camera} " if camera else ""
    if found == 0:
        raise fail(
            report, f"board {board.label} not found in any of {report.views_total} {what}views", BOARD_NOT_FOUND_ADVICE
        )
    if found < MIN_VIEWS:
        raise fail(
            report,
            f"only {found} usable {what}views (need at least {MIN_VIEWS})",
            f"record at least {RECOMMENDED_VIEWS} views with the board at different places, distances and tilts",
        )


def _obj(board: Board, n: int) -> list[npt.NDArray[np.float32]]:
    o = board.object_points()
    return [o] * n


def calibrate_detections(
    dets: list[DetectedView],
    board: Board,
    report: CalibrationReport,
    camera: str,
    flags: int = 0,
    reject_outliers: bool = True,
) -> CameraModel:
    """calibrateCamera on detected views; drops outlier views once; fills report figures for ``camera``."""
    _check_found(report, len(dets), camera, board)
    size = dets[0].detection.image_size_px
    views = list(dets)
    for attempt in range(2):
        obj = _obj(board, len(views))
        img = [v.detection.corners_px.reshape(-1, 1, 2) for v in views]
        K0: Any = None
        out: Any = cv2.calibrateCameraExtended(obj, img, size, K0, K0, flags=flags)
        rms, K, dist = out[0], out[1], out[2]
        per_view = np.asarray(out[7], dtype=np.float64).reshape(-1)
        limit = max(OUTLIER_FACTOR * float(np.median(per_view)), OUTLIER_MIN_PX)
        bad = per_view > limit
        if attempt == 1 or not reject_outliers or not np.any(bad) or int((~bad).sum()) < MIN_VIEWS:
            break
        for v, e in zip(views, per_view, strict=True):
            if e > limit:
                report.reject(v.name, f"{camera} reprojection error {e:.2f} px is an outlier (> {limit:.2f} px)")
        views = [v for v, b in zip(views, bad, strict=True) if not b]
    model = CameraModel(size[0], size[1], np.asarray(K, np.float64), _dist(dist, flags), name=camera)
    cov, missing = coverage([v.detection.corners_px for v in views], size)
    report.coverage[camera] = cov
    report.uncovered[camera] = missing
    report.figures[f"{camera}_rms_px"] = float(rms)
    report.figures[f"{camera}_views_used"] = len(views)
    report.figures[f"{camera}_fx_px"], report.figures[f"{camera}_fy_px"] = model.fx_px, model.fy_px
    report.figures[f"{camera}_cx_px"], report.figures[f"{camera}_cy_px"] = model.cx_px, model.cy_px
    report.figures[f"{camera}_dist"] = model.dist.tolist()
    report.figures[f"{camera}_image_size_px"] = list(size)
    if not report.views:
        report.views = [ViewError(v.name, float(e), v.detection.method) for v, e in zip(views, per_view, strict=True)]
        report.rms_px = float(rms)
    return model


def _advise_common(report: CalibrationReport, n_used: int) -> None:
    if n_used < RECOMMENDED_VIEWS:
        report.advise(f"only {n_used} views used: {RECOMMENDED_VIEWS} or more give stabler intrinsics")
    if report.rms_px is not None and report.rms_px > GOOD_RMS_PX:
        report.advise(f"RMS {report.rms_px:.2f} px is high: check the square size, board flatness and motion blur")
    report.check_coverage()


def distortion_flags(k3: bool = False, flags: int = 0, tangential: bool = True) -> int:
    """OpenCV calibration flags: k3 is fixed at 0 unless asked for (as in Bouguet's toolbox, which the paper
    used: with boards that do not reach the image corners k3 is poorly determined and trades off against f);
    ``tangential=False`` holds p1 = p2 = 0 (small sensors, where they trade off against the principal point)."""
    flags = flags if k3 else flags | cv2.CALIB_FIX_K3
    return flags if tangential else flags | cv2.CALIB_ZERO_TANGENT_DIST


def calibrate_camera(
    views: Iterable[tuple[str, npt.NDArray[Any]]],
    board: Board,
    *,
    camera: str = "camera",
    polarity: Polarity = Polarity.VISIBLE,
    k3: bool = False,
    tangential: bool = True,
    flags: int = 0,
    step: str = "camera",
) -> tuple[CameraModel, CalibrationReport]:
    """Intrinsics (K, radtan distortion k1 k2 p1 p2 k3, k3 = 0 unless ``k3``) of one camera from board views."""
    flags = distortion_flags(k3, flags, tangential)
    report = CalibrationReport(step)
    dets = detect_views(views, board, report, polarity, camera)
    model = calibrate_detections(dets, board, report, camera, flags)
    report.figures["detected_views"] = len(dets)
    _advise_common(report, len(report.views))
    report.ok = True
    return model, report


def calibrate_stereo(
    pairs: Iterable[tuple[str, npt.NDArray[Any], npt.NDArray[Any]]], board: Board, *, k3: bool = False, flags: int = 0
) -> tuple[StereoRig, CalibrationReport]:
    """The stereo pair from simultaneous checkerboard views ``(name, left, right)``.

    Each camera is first calibrated alone on every view where it found the board, then ``stereoCalibrate``
    refines both jointly with ``right_from_left`` on the views where both did. The report's figures hold
    ``baseline_m``, ``right_from_left_t_m``, ``rotation_deg`` and the per-camera intrinsics.
    """
    flags = distortion_flags(k3, flags)
    report = CalibrationReport("stereo")
    left_dets: list[DetectedView] = []
    right_dets: list[DetectedView] = []
    both: list[tuple[str, Detection, Detection]] = []
    size: tuple[int, int] | None = None
    for name, left, right in pairs:
        report.views_total += 1
        dl, dr = detect_board(left, board), detect_board(right, board)
        if dl is not None and dr is not None and dl.image_size_px != dr.image_size_px:
            raise fail(
                report,
                f"{name}: left image is {dl.image_size_px} but right is {dr.image_size_px}",
                "give images of one stereo camera pair (both the same size)",
            )
        s = (dl or dr).image_size_px if (dl or dr) is not None else None  # type: ignore[union-attr]
        if s is not None and size is not None and s != size:
            report.reject(name, f"image size {s} differs from the first view's {size}")
            continue
        size = size or s
        if dl is not None:
            left_dets.append(DetectedView(name, dl))
        if dr is not None:
            right_dets.append(DetectedView(name, dr))
        if dl is None or dr is None:
            which = (
                "left and right images"
                if dl is None and dr is None
                else ("left image" if dl is None else "right image")
            )
            report.reject(name, f"board {board.label} not found in the {which}")
            continue
        both.append((name, dl, dr))
    if not both:
        raise fail(
            report,
            f"board {board.label} not found in both images of any of {report.views_total} pairs",
            BOARD_NOT_FOUND_ADVICE,
        )
    if len(both) < MIN_VIEWS:
        raise fail(
            report,
            f"only {len(both)} usable pairs show the board in both images (need at least {MIN_VIEWS})",
            f"record at least {RECOMMENDED_VIEWS} pairs with the whole board visible to both cameras",
        )
    mono_report = CalibrationReport("stereo")
    left_model = calibrate_detections(left_dets, board, mono_report, "left", flags)
    right_model = calibrate_detections(right_dets, board, mono_report, "right", flags)
    report.figures.update(mono_report.figures)
    report.coverage, report.uncovered = mono_report.coverage, mono_report.uncovered
    report.rejected += mono_report.rejected
    assert size is not None
    views = both
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-6)
    for attempt in range(2):
        obj = _obj(board, len(views))
        il = [v[1].corners_px.reshape(-1, 1, 2) for v in views]
        ir = [v[2].corners_px.reshape(-1, 1, 2) for v in views]
        out: Any = cv2.stereoCalibrateExtended(
            obj,
            il,
            ir,
            left_model.K.copy(),
            left_model.dist.copy(),
            right_model.K.copy(),
            right_model.dist.copy(),
            size,
            np.eye(3),
            np.zeros((3, 1)),
            flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS,
            criteria=crit,
        )
        rms, K1, D1, K2, D2, R, T = out[:7]
        per_view = np.sqrt(np.mean(np.asarray(out[-1], dtype=np.float64).reshape(-1, 2) ** 2, axis=1))
        limit = max(OUTLIER_FACTOR * float(np.median(per_view)), OUTLIER_MIN_PX)
        bad = per_view > limit
        if attempt == 1 or not np.any(bad) or int((~bad).sum()) < MIN_VIEWS:
            break
        for v, e in zip(views, per_view, strict=True):
            if e > limit:
                report.reject(v[0], f"stereo reprojection error {e:.2f} px is an outlier (> {limit:.2f} px)")
        views = [v for v, b in zip(views, bad, strict=True) if not b]
    R = _orthonormal(np.asarray(R, dtype=np.float64))
    stereo = StereoRig(
        CameraModel(size[0], size[1], np.asarray(K1, np.float64), _dist(D1, flags), name="left"),
        CameraModel(size[0], size[1], np.asarray(K2, np.float64), _dist(D2, flags), name="right"),
        make_transform(R, np.asarray(T, dtype=np.float64).reshape(3)),
    )
    report.rms_px = float(rms)
    report.views = [
        ViewError(n, float(e), f"{dl.method} | {dr.method}") for (n, dl, dr), e in zip(views, per_view, strict=True)
    ]
    f = report.figures
    f["baseline_m"] = stereo.baseline_m
    f["right_from_left_t_m"] = stereo.right_from_left[:3, 3].tolist()
    f["rotation_deg"] = rotation_angle_deg(stereo.right_from_left[:3, :3])
    for cam, model in (("left", stereo.left), ("right", stereo.right)):
        f[f"{cam}_fx_px"], f[f"{cam}_fy_px"] = model.fx_px, model.fy_px
        f[f"{cam}_cx_px"], f[f"{cam}_cy_px"] = model.cx_px, model.cy_px
        f[f"{cam}_dist"] = model.dist.tolist()
    f["pairs_used"] = len(views)
    _advise_common(report, len(views))
    if stereo.right_from_left[0, 3] > 0:
        report.advise(
            "the right camera is to the LEFT of the left camera (T_x > 0): the --left and --right "
            "images are probably swapped"
        )
    report.ok = True
    return stereo, report


def _dist(dist: Any, flags: int) -> FloatArray:
    """OpenCV returns up to 14 coefficients; the rig keeps 5 (k1 k2 p1 p2 k3) or 8 with the rational model."""
    d = np.asarray(dist, dtype=np.float64).reshape(-1)
    n = 8 if flags & cv2.CALIB_RATIONAL_MODEL else 5
    return np.concatenate([d, np.zeros(max(0, n - d.size))])[:n]


def _orthonormal(R: FloatArray) -> FloatArray:
    """Nearest rotation (SVD), removing the ~1e-9 drift of OpenCV's Rodrigues round trips."""
    U, _, Vt = np.linalg.svd(R)
    out: FloatArray = U @ np.diag([1.0, 1.0, float(np.linalg.det(U @ Vt))]) @ Vt
    return out
