"""The odometry's compiled kernels (native/src/odometry_kernels.cpp) against the numpy code they replace, and the
KLT of a subset of points against KLT of all (the exactness claims of the issue 18 cost work)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from groundmap import native
from groundmap.odometry import OdometryConfig, StereoOdometry, SyntheticSequence
from groundmap.odometry.features import Pyramid, detect_scored, klt, klt_where
from groundmap.odometry.motion import refine_two_view
from groundmap.odometry.stereo import _two_view, _warped_windows

pytestmark = pytest.mark.skipif(not native.available(), reason="compiled core not built")


def _texture(seed: int, shape: tuple[int, int] = (240, 320)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur((rng.random(shape) * 255).astype(np.float32), (0, 0), 1.5)
    return np.clip(128 + 3 * (base - base.mean()), 0, 255).astype(np.uint8)


@pytest.mark.parametrize(
    "H",
    [
        np.array([[1.02, 0.01, -2.5], [0.002, 1.05, 6.0], [1e-5, 1.5e-4, 1.0]]),  # perspective (ground warp)
        np.array([[0.97, -0.02, 3.25], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),  # affine (stereo warp)
    ],
)
def test_native_window_maps_give_the_numpy_mosaic_bit_for_bit(H: np.ndarray) -> None:
    img = _texture(8)
    pts = detect_scored(img, 16, 12, 1e-4, 0.0)[0] + np.float32(0.37)
    src = Pyramid.build(img, 7, 0)
    ref, start_ref = _warped_windows(src, H, pts, False)
    out, start = _warped_windows(src, H, pts, True)
    assert np.array_equal(out.image, ref.image)
    assert np.array_equal(start, start_ref)
    assert np.count_nonzero(out.image) > 0.5 * pts.shape[0] * 100  # the tiles were written, not left blank


def test_native_two_view_adjustment_equals_numpy_to_rounding() -> None:
    rng = np.random.default_rng(3)
    n = 800
    X = np.stack([rng.uniform(-1, 1, n), rng.uniform(0.5, 1.5, n), rng.uniform(1.5, 3.0, n)], axis=1)
    K = np.array([[700.0, 0, 320], [0, 700.0, 240], [0, 0, 1]])
    B, doffs = 0.04, 2.5
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.002, -0.001, 0.003]))[0]
    T[:3, 3] = [0.01, 0.0, -0.1]

    def pixels(Xc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]
        ur = K[0, 0] * (Xc[:, 0] - B) / Xc[:, 2] + K[0, 2] + doffs
        return np.stack([u, v], 1) + rng.normal(0, 0.3, (n, 2)), np.stack([ur, v], 1) + rng.normal(0, 0.3, (n, 2))

    kl, kr = pixels(X)
    cl, cr = pixels(X @ T[:3, :3].T + T[:3, 3])
    kl[:20] += 15.0  # gross outliers: the Huber weights matter
    X0 = X + rng.normal(0, 0.01, X.shape)
    T_ref, X_ref = refine_two_view(np.eye(4), X0, kl, kr, cl, cr, K, B, 1.0, doffs_px=doffs)
    T_nat, X_nat = _two_view(True, np.eye(4), X0, kl, kr, cl, cr, K, B, 1.0, doffs_px=doffs)
    assert np.abs(T_nat - T_ref).max() < 1e-12
    assert np.abs(X_nat - X_ref).max() < 1e-9
    assert np.abs(T_nat - T).max() < 2e-3  # and it did converge towards the truth (from the identity)


def test_klt_of_a_subset_equals_klt_of_all_points() -> None:
    img = _texture(5)
    moved = np.roll(img, (2, 3), axis=(0, 1))
    pts = detect_scored(img, 16, 12, 1e-4, 0.0)[0]
    seed = pts + np.float32([3.4, 1.7])
    src, dst = Pyramid.build(img, 7, 0), Pyramid.build(moved, 7, 0)
    q_all, ok_all = klt(src, dst, pts, seed, 0)
    where = np.arange(pts.shape[0]) % 3 != 0
    q, ok = klt_where(src, dst, pts, seed, 0, where)
    assert np.array_equal(q[where], q_all[where]) and np.array_equal(ok[where], ok_all[where])
    assert not ok[~where].any() and np.array_equal(q[~where], seed[~where])


def test_odometry_with_native_kernels_equals_the_opencv_and_numpy_path() -> None:
    seq = SyntheticSequence.make(
        duration_s=9 / 7.5, rate_hz=7.5, seed=3, width_px=320, height_px=240, focal_px=280.0, baseline_m=0.08
    )
    pairs = list(seq.pairs())
    runs = {}
    for klt_native, refine_native in ((False, False), (True, False), (True, True)):
        config = OdometryConfig(native_klt=klt_native, native_refine=refine_native)
        vo = StereoOdometry(seq.rectification, seq.vehicle_from_left, config)
        for t, left, right in pairs:
            vo.update(t, left, right)
        runs[klt_native, refine_native] = np.stack([s.world_from_vehicle for s in vo.steps])
        assert all(s.n_inliers > 50 for s in vo.steps[1:])
    assert np.array_equal(runs[True, False], runs[False, False])  # KLT and window maps: the same bits
    assert np.abs(runs[True, True] - runs[False, False]).max() < 1e-9  # the refinement: to rounding


def test_native_one_level_klt_tracks_like_opencv() -> None:
    img = _texture(11, (300, 400))
    H = np.array([[1.01, 0.004, -1.2], [0.002, 0.995, 0.8], [0.0, 0.0, 1.0]])
    moved = cv2.warpAffine(img, H[:2], (400, 300), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    pts = detect_scored(img, 12, 2, 1e-4, 0.0)[0] + np.float32(0.3)  # border 2: some source windows at the edge
    truth = cv2.perspectiveTransform(pts.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
    seed = (truth + 1.2).astype(np.float32)
    src, dst = Pyramid.build(img, 7, 0), Pyramid.build(moved, 7, 0)
    q_cv, ok_cv = klt(src, dst, pts, seed, 0, use_native=False)
    q_nat, ok_nat = klt(src, dst, pts, seed, 0, use_native=True)
    assert np.mean(ok_cv == ok_nat) > 0.995
    both = ok_cv & ok_nat
    assert both.mean() > 0.8
    assert np.percentile(np.abs(q_nat[both] - q_cv[both]), 99) < 1e-3
    assert np.median(np.linalg.norm(q_nat[both] - truth[both], axis=1)) < 0.05  # and the right place
    # edge windows went to OpenCV: the same results there bit for bit
    corner = np.floor(pts - 3.0)  # the window's first pixel; its derivatives need one more pixel around it
    edge = (corner < 1).any(axis=1) | (corner[:, 0] + 8 >= 400) | (corner[:, 1] + 8 >= 300)
    assert edge.any() and np.array_equal(q_nat[edge], q_cv[edge])


def test_native_klt_refuses_non_finite_points_like_opencv() -> None:
    img = _texture(2)
    src = dst = Pyramid.build(img, 7, 0)
    pts = np.array([[100.0, 100.0], [np.nan, 50.0], [120.0, 80.0], [150.0, 90.0]], np.float32)
    guess = np.array([[100.5, 100.0], [60.0, 50.0], [np.inf, 80.0], [150.0, 90.5]], np.float32)
    q_cv, ok_cv = klt(src, dst, pts, guess, 0, use_native=False)
    q_nat, ok_nat = klt(src, dst, pts, guess, 0, use_native=True)
    assert ok_nat.tolist() == ok_cv.tolist() == [True, False, False, True]
    assert np.array_equal(q_nat[ok_nat], q_cv[ok_cv])
