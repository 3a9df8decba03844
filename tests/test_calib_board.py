"""Board model and detection: parsing, canonical numbering across detectors and polarities, failure paths."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from groundmap.calib import Board, Polarity, detect_board
from groundmap.calib.board import _canonical, coverage, to_gray_u8
from groundmap.calib.synthetic import example_cameras, random_board_poses, render_board_gray
from groundmap.errors import InputError
from groundmap.io.images import read_image

DATA = Path(__file__).parent / "data" / "opencv_stereo_checkerboard"


def test_board_parses_inner_corners_and_rejects_nonsense() -> None:
    b = Board.parse("9x6", 0.025)
    assert (b.cols, b.rows, b.square_m, b.pattern_size, b.n_corners) == (9, 6, 0.025, (9, 6), 54)
    obj = b.object_points()
    assert obj.shape == (54, 3) and obj.dtype == np.float32
    np.testing.assert_allclose(obj[1], [0.025, 0, 0]) and np.testing.assert_allclose(obj[9], [0, 0.025, 0])
    for bad in ("9", "9x", "axb", "9x6x2"):
        with pytest.raises(InputError, match="COLSxROWS"):
            Board.parse(bad, 0.025)
    with pytest.raises(InputError, match="positive"):
        Board(9, 6, 0.0)
    with pytest.raises(InputError, match="2x2"):
        Board(1, 6, 0.02)


def test_both_detectors_number_the_real_board_the_same_way() -> None:
    """SB and the classic detector number the real left01 view from opposite ends; canonical order agrees."""
    import cv2

    gray = to_gray_u8(read_image(DATA / "left01.jpg"))
    board = Board(9, 6, 0.025)
    ok, classic = cv2.findChessboardCorners(gray, board.pattern_size)
    ok_sb, sb = cv2.findChessboardCornersSB(gray, board.pattern_size)
    assert ok and ok_sb
    assert np.linalg.norm(classic[0] - sb[0]) > 100  # raw OpenCV: opposite ends
    a = _canonical(classic.reshape(-1, 2), gray, board)
    b = _canonical(sb.reshape(-1, 2), gray, board)
    assert np.abs(a - b).max() < 1.0  # the same physical corner gets the same number
    det = detect_board(gray, board)
    assert det is not None and np.abs(det.corners_px - b).max() < 1.0


def test_an_inverted_view_gets_the_numbering_of_the_board_turned_round() -> None:
    cams = example_cameras()
    board = Board(9, 6, 0.04)
    rng = np.random.default_rng(2)
    T = random_board_poses([(cams["left"], np.eye(4))], board, 1, rng, distance_m=(0.5, 0.6))[0]
    img = render_board_gray(cams["left"], board, T, rng)
    normal = detect_board(img, board)
    inverted = detect_board(255 - img, board, Polarity.THERMAL)
    assert normal is not None and inverted is not None
    # The renderer puts a black square at corner 0: the visible view keeps that numbering ...
    uv, _ = cams["left"].project(board.object_points().astype(np.float64) @ T[:3, :3].T + T[:3, 3])
    assert np.abs(normal.corners_px - uv).max() < 0.5
    # ... and inverting the colours is a 180-degree turn of the colouring: the numbering runs from the other end.
    assert np.abs(inverted.corners_px[::-1] - uv).max() < 0.5
    assert np.abs(inverted.reversed().corners_px - normal.corners_px).max() < 0.5


def test_no_board_gives_none_and_bad_images_raise() -> None:
    board = Board(9, 6, 0.025)
    assert detect_board(np.full((120, 160), 90, np.uint8), board) is None
    assert detect_board(np.full((120, 160), 1200, np.uint16), board, Polarity.THERMAL) is None
    with pytest.raises(InputError, match="expected"):
        detect_board(np.zeros((4, 4, 4, 4), np.uint8), board)


def test_thermal_counts_are_stretched_to_eight_bits() -> None:
    counts = (1200 + np.arange(100, dtype=np.uint16).reshape(10, 10)).astype(np.uint16)
    g = to_gray_u8(counts)
    assert g.dtype == np.uint8 and g.shape == (10, 10) and g.min() == 0 and g.max() == 255


def test_coverage_counts_the_swept_area_and_names_the_empty_regions() -> None:
    square = np.array([[0, 0], [319, 0], [319, 239], [0, 239]], np.float32)
    frac, missing = coverage([square], (320, 240))
    assert frac == pytest.approx(1.0, abs=0.02) and missing == []
    top_left = np.array([[0, 0], [100, 0], [100, 80], [0, 80]], np.float32)
    frac, missing = coverage([top_left], (320, 240))
    assert frac == pytest.approx(1 / 9, abs=0.03)
    assert "top-left" not in missing and "bottom-right" in missing and len(missing) == 8


def test_saddle_refinement_halves_the_corner_error_of_small_thermal_boards() -> None:
    """On finely rendered 160x120 heated boards (no noise), cornerSubPix alone leaves a per-view systematic
    error; the saddle fit brings the corners at least 1.5x closer to the true projections (measured: 0.058 ->
    0.026 px radial RMS)."""
    from groundmap.calib.board import _detect_at_scale
    from groundmap.calib.synthetic import render_board_thermal
    from groundmap.sim.calibration import THERMAL_BOARD, covering_board_views
    from groundmap.sim.rigs import get_profile, make_rig

    rig = make_rig(get_profile("demo"))
    assert rig.thermal is not None and rig.stereo is not None
    cam, board = rig.thermal.camera, Board(9, 6, 0.05)
    rng = np.random.default_rng(3)
    poses = covering_board_views(
        9, THERMAL_BOARD, cam, rig.thermal.thermal_from_left, [(rig.stereo.left, np.eye(4))], rng, (0.75, 1.6), 45.0
    )
    obj = board.object_points()

    def rms_to_truth(corners: np.ndarray, truth: np.ndarray) -> float:  # either numbering
        return min(float(np.sqrt(np.mean(np.sum((c - truth) ** 2, axis=1)))) for c in (corners, corners[::-1]))

    saddle, subpix = [], []
    for T in poses:
        T_t = rig.thermal.thermal_from_left @ T
        img = render_board_thermal(
            cam,
            board,
            T_t,
            rng,
            noise_counts=0.0,
            blur_px=0.6,
            supersample=16,
            cold_counts=1000,
            hot_counts=2200,
            background_counts=800,
        )
        truth, _ = cam.project(obj @ T_t[:3, :3].T + T_t[:3, 3])
        det = detect_board(img, board, Polarity.THERMAL)
        plain = _detect_at_scale(to_gray_u8(img), board, Polarity.THERMAL, 2)
        assert det is not None and det.method.endswith("/saddle") and plain is not None
        saddle.append(rms_to_truth(det.corners_px, truth))
        subpix.append(rms_to_truth(plain[0], truth))
    rms_saddle, rms_subpix = (float(np.sqrt(np.mean(np.square(e)))) for e in (saddle, subpix))
    assert rms_saddle < rms_subpix / 1.5, (rms_saddle, rms_subpix)
