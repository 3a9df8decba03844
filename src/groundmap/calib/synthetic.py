"""Seeded synthetic calibration views with known answers (tests, docs, benchmarks).

Boards are drawn by projecting every square's outline (edges subdivided, so lens distortion bends them) with
``cv2.projectPoints`` through a known camera, filling the polygons at ``supersample`` times the resolution and
averaging down (anti-aliased edges), then blurring and adding noise. Thermal views are low-contrast 16-bit
counts, with the black or the white squares the hot ones.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from groundmap.calib.board import Board
from groundmap.geometry import invert, make_transform
from groundmap.rig import CameraModel
from groundmap.types import FloatArray

EDGE_STEPS = 4  # segments per square edge


def _project(camera: CameraModel, camera_from_board: FloatArray, pts_board: FloatArray) -> FloatArray:
    p_cam = pts_board @ camera_from_board[:3, :3].T + camera_from_board[:3, 3]
    uv, _ = camera.project(p_cam)
    return uv


def board_fractions(
    camera: CameraModel, board: Board, camera_from_board: FloatArray, *, supersample: int = 4
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Per pixel, the fraction covered by black squares and by white (squares and margin): two (H, W) float32.

    The board has a white margin of one square around its squares; the square at the board frame's origin
    (next to inner corner 0, at x, y in [-s, 0]) is black.
    """
    s, S = board.square_m, int(supersample)
    w, h = camera.size_px
    n_sq_x, n_sq_y = board.cols + 1, board.rows + 1
    t = np.linspace(0.0, 1.0, EDGE_STEPS + 1)[:-1]

    def outline(x0: float, y0: float, x1: float, y1: float) -> FloatArray:
        xs = np.concatenate([x0 + (x1 - x0) * t, np.full(t.size, x1), x1 - (x1 - x0) * t, np.full(t.size, x0)])
        ys = np.concatenate([np.full(t.size, y0), y0 + (y1 - y0) * t, np.full(t.size, y1), y1 - (y1 - y0) * t])
        return np.stack([xs, ys, np.zeros_like(xs)], axis=1)

    big = np.zeros((h * S, w * S), dtype=np.uint8)  # 0 off board, 1 black, 2 white
    shift = 4

    def fill(poly_board: FloatArray, value: int) -> None:
        uv = _project(camera, camera_from_board, poly_board)
        if not np.all(np.isfinite(uv)):
            return
        pts = np.rint(((uv + 0.5) * S - 0.5) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(big, [pts], value, lineType=cv2.LINE_8, shift=shift)

    # Squares span board x in [-s, cols*s] (cols+1 of them), y in [-s, rows*s]; the margin is one more square.
    fill(outline(-2 * s, -2 * s, n_sq_x * s, n_sq_y * s), 2)
    for i in range(n_sq_y):
        for j in range(n_sq_x):
            if (i + j) % 2 == 0:
                fill(outline((j - 1) * s, (i - 1) * s, j * s, i * s), 1)
    black = np.asarray(cv2.resize((big == 1).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA), np.float32)
    white = np.asarray(cv2.resize((big == 2).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA), np.float32)
    return black, white


def _shade(
    fr: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]], black: float, white: float, background: float
) -> npt.NDArray[np.float32]:
    b, w = fr
    out: npt.NDArray[np.float32] = (background * (1.0 - b - w) + black * b + white * w).astype(np.float32)
    return out


def render_board_gray(
    camera: CameraModel,
    board: Board,
    camera_from_board: FloatArray,
    rng: np.random.Generator,
    *,
    black: float = 30.0,
    white: float = 220.0,
    background: float = 120.0,
    blur_px: float = 0.7,
    noise: float = 2.0,
    supersample: int = 4,
) -> npt.NDArray[np.uint8]:
    """A visible-camera view (H, W) uint8 of the board at ``camera_from_board`` (4x4, metres)."""
    img = _shade(board_fractions(camera, board, camera_from_board, supersample=supersample), black, white, background)
    if blur_px > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur_px), np.float32)
    img = img + rng.normal(0.0, noise, img.shape).astype(np.float32)
    out: npt.NDArray[np.uint8] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return out


def render_board_thermal(
    camera: CameraModel,
    board: Board,
    camera_from_board: FloatArray,
    rng: np.random.Generator,
    *,
    hot_squares: str = "black",
    cold_counts: float = 1200.0,
    hot_counts: float = 1260.0,
    background_counts: float = 1215.0,
    blur_px: float = 1.0,
    noise_counts: float = 2.0,
    supersample: int = 4,
) -> npt.NDArray[np.uint16]:
    """A thermal view (H, W) uint16 counts: low contrast (60 counts = 6 degC by default), blurred, noisy.

    ``hot_squares="black"``: the black squares absorbed the heat lamp and look bright (inverted polarity).
    """
    lo, hi = (hot_counts, cold_counts) if hot_squares == "black" else (cold_counts, hot_counts)
    img = _shade(board_fractions(camera, board, camera_from_board, supersample=supersample), lo, hi, background_counts)
    if blur_px > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur_px), np.float32)
    img = img + rng.normal(0.0, noise_counts, img.shape).astype(np.float32)
    out: npt.NDArray[np.uint16] = np.clip(np.rint(img), 0, 65535).astype(np.uint16)
    return out


def board_centre(board: Board) -> FloatArray:
    """(3,) centre of the inner-corner grid in the board frame, metres."""
    return np.array([(board.cols - 1) * board.square_m / 2, (board.rows - 1) * board.square_m / 2, 0.0])


def random_board_poses(
    cameras: list[tuple[CameraModel, FloatArray]],
    board: Board,
    n: int,
    rng: np.random.Generator,
    *,
    distance_m: tuple[float, float] = (0.4, 0.9),
    max_tilt_deg: float = 35.0,
    margin_px: float = 0.02,
) -> list[FloatArray]:
    """``n`` poses ``ref_from_board`` (4x4) spread over the image of the first camera, the whole board (with a
    margin of ``margin_px`` times the image width) inside every camera ``(model, cam_from_ref)``."""
    ref_cam = cameras[0][0]
    outer = (
        np.array(
            [[-2, -2, 0], [board.cols + 1, -2, 0], [board.cols + 1, board.rows + 1, 0], [-2, board.rows + 1, 0]],
            dtype=np.float64,
        )
        * board.square_m
    )
    out: list[FloatArray] = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 5000 * n:
            raise RuntimeError("could not place the board in every camera; widen distance_m")
        z = rng.uniform(*distance_m)
        target = np.array([rng.uniform(0.0, 1.0) * ref_cam.width_px, rng.uniform(0.0, 1.0) * ref_cam.height_px])
        ray = np.linalg.solve(ref_cam.K, np.array([target[0], target[1], 1.0]))
        centre_ref = ray / ray[2] * z
        tilt = rng.uniform(-max_tilt_deg, max_tilt_deg, 2)
        R = Rotation.from_euler("xyz", [tilt[0], tilt[1], rng.uniform(-20, 20)], degrees=True).as_matrix()
        T = make_transform(R, centre_ref - R @ board_centre(board))
        ok = True
        for cam, cam_from_ref in cameras:
            uv = _project(cam, cam_from_ref @ T, outer)
            m = margin_px * cam.width_px
            if not (
                np.all(np.isfinite(uv))
                and np.all(uv[:, 0] > m)
                and np.all(uv[:, 0] < cam.width_px - m)
                and np.all(uv[:, 1] > m)
                and np.all(uv[:, 1] < cam.height_px - m)
            ):
                ok = False
                break
        if ok:
            out.append(T)
    return out


def example_cameras() -> dict[str, Any]:
    """Small known cameras for tests: a 320x240 stereo pair (60 mm baseline) and a 160x120 thermal camera."""
    left = CameraModel(
        320,
        240,
        np.array([[300.0, 0, 161.0], [0, 300.0, 118.5], [0, 0, 1]]),
        np.array([-0.12, 0.05, 0, 0, 0]),
        name="left",
    )
    right = CameraModel(
        320,
        240,
        np.array([[302.0, 0, 158.0], [0, 302.0, 121.0], [0, 0, 1]]),
        np.array([-0.1, 0.03, 0, 0, 0]),
        name="right",
    )
    thermal = CameraModel(
        160,
        120,
        np.array([[190.0, 0, 81.0], [0, 190.0, 59.0], [0, 0, 1]]),
        np.array([-0.2, 0.1, 0, 0, 0]),
        name="thermal",
    )
    right_from_left = make_transform(
        Rotation.from_euler("xyz", [0.3, -0.5, 0.2], degrees=True).as_matrix(), [-0.060, 0.0004, 0.001]
    )
    thermal_from_left = make_transform(
        Rotation.from_euler("xyz", [1.0, 2.0, -0.5], degrees=True).as_matrix(), [-0.025, 0.035, -0.004]
    )
    return {
        "left": left,
        "right": right,
        "thermal": thermal,
        "right_from_left": right_from_left,
        "thermal_from_left": thermal_from_left,
        "left_from_thermal": invert(thermal_from_left),
    }
