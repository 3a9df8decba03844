"""The fixed-lag windowed stereo bundle adjustment (groundmap.odometry.window) on synthetic keyframe tracks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundmap import native
from groundmap.errors import InputError
from groundmap.geometry import FloatArray
from groundmap.odometry.motion import refine_two_view, triangulate
from groundmap.odometry.synthetic_window import SyntheticWindow
from groundmap.odometry.window import SlidingWindowBA, WindowConfig


def _perturb(T: FloatArray, rng: np.random.Generator, rot_rad: float = 0.01, trans_m: float = 0.05) -> FloatArray:
    d = np.eye(4)
    d[:3, :3] = Rotation.from_rotvec(rng.normal(0, rot_rad, 3)).as_matrix()
    d[:3, 3] = rng.normal(0, trans_m, 3)
    return d @ T


def _ba(sw: SyntheticWindow, **cfg: float) -> SlidingWindowBA:
    return SlidingWindowBA(sw.fx, sw.fy, sw.cx, sw.cy, sw.baseline_m, WindowConfig(**cfg))  # type: ignore[arg-type]


def _pose_errors(est: FloatArray, truth: FloatArray) -> tuple[float, float]:
    """(rotation deg, camera position m) errors of est against truth (camera_from_world both)."""
    d = est[:3, :3] @ truth[:3, :3].T
    c_est = -est[:3, :3].T @ est[:3, 3]
    c_true = -truth[:3, :3].T @ truth[:3, 3]
    return float(np.degrees(Rotation.from_matrix(d).magnitude())), float(np.linalg.norm(c_est - c_true))


def test_noiseless_window_converges_to_the_truth() -> None:
    sw = SyntheticWindow.make(n_keyframes=7, tracks_per_keyframe=400, noise_px=0.0, seed=1)
    ba = _ba(sw, iterations=20)
    rng = np.random.default_rng(0)
    for k, kf in enumerate(sw.keyframes):
        guess = sw.camera_from_world[k] if k == 0 else _perturb(sw.camera_from_world[k], rng)
        ba.add_keyframe(k, guess, kf.track_ids, kf.uv_left, kf.uv_right)
    out = ba.optimize()
    assert sorted(out) == list(range(7))
    for k, T in out.items():
        assert np.abs(T - sw.camera_from_world[k]).max() < 1e-9
    ids, X = ba.points()
    assert ids.size > 400
    assert np.abs(X - sw.points_world[ids]).max() < 1e-7
    assert ba.stats.rms_px < 1e-6


def test_the_oldest_keyframe_is_held_fixed() -> None:
    sw = SyntheticWindow.make(n_keyframes=4, tracks_per_keyframe=300, noise_px=0.3, seed=2)
    ba = _ba(sw)
    rng = np.random.default_rng(1)
    first = _perturb(sw.camera_from_world[0], rng)
    for k, kf in enumerate(sw.keyframes):
        guess = first if k == 0 else _perturb(sw.camera_from_world[k], rng)
        ba.add_keyframe(k, guess, kf.track_ids, kf.uv_left, kf.uv_right)
    out = ba.optimize()
    np.testing.assert_array_equal(out[0], first)
    assert not np.array_equal(out[1], sw.camera_from_world[1])


def _run_sequence(
    sw: SyntheticWindow, keyframes: int, huber_px: float = 1.0
) -> tuple[list[FloatArray], list[FloatArray], SlidingWindowBA]:
    """Chained two-view estimates and the sliding window seeded by them, as the front end would use it."""
    K = np.array([[sw.fx, 0, sw.cx], [0, sw.fy, sw.cy], [0, 0, 1.0]])
    chained = [sw.camera_from_world[0].copy()]
    windowed = [sw.camera_from_world[0].copy()]
    ba = _ba(sw, keyframes=keyframes, huber_px=huber_px)
    kf0 = sw.keyframes[0]
    ba.add_keyframe(0, windowed[0], kf0.track_ids, kf0.uv_left, kf0.uv_right)
    for k in range(1, len(sw.keyframes)):
        a, b = sw.keyframes[k - 1], sw.keyframes[k]
        _common, ia, ib = np.intersect1d(a.track_ids, b.track_ids, return_indices=True)
        X0 = triangulate(a.uv_left[ia], a.uv_right[ia], K, sw.baseline_m)
        cur_from_key, _ = refine_two_view(
            np.eye(4), X0, a.uv_left[ia], a.uv_right[ia], b.uv_left[ib], b.uv_right[ib], K, sw.baseline_m,
            huber_px=huber_px, iterations=10,
        )  # fmt: skip
        chained.append(cur_from_key @ chained[-1])
        ba.add_keyframe(k, cur_from_key @ windowed[-1], b.track_ids, b.uv_left, b.uv_right)
        assert len(ba.keyframe_ids) <= keyframes
        out = ba.optimize()
        windowed.append(out[k])
        for j, T in out.items():  # the window's refinements of older keyframes are their latest estimates
            windowed[j] = T
    return chained, windowed, ba


def test_the_window_drifts_less_than_chained_two_view() -> None:
    """20 keyframes, 300 tracks each (0.3 px noise, tracks living ~5 keyframes): the end pose of the window,
    seeded by the two-view motions, against the chained two-view bundle adjustments (mean of 3 runs)."""
    errs = []
    for seed in (3, 4, 5):
        sw = SyntheticWindow.make(n_keyframes=20, tracks_per_keyframe=300, noise_px=0.3, seed=seed, mean_life=5.0)
        chained, windowed, ba = _run_sequence(sw, keyframes=7)
        assert ba.keyframe_ids == list(range(13, 20))
        errs.append(
            [
                *_pose_errors(chained[-1], sw.camera_from_world[-1]),
                *_pose_errors(windowed[-1], sw.camera_from_world[-1]),
            ]
        )
    rot_c, pos_c, rot_w, pos_w = np.mean(errs, axis=0)
    assert rot_w < 0.8 * rot_c, (rot_w, rot_c)
    assert pos_w < pos_c, (pos_w, pos_c)


def test_gross_outliers_are_down_weighted() -> None:
    clean = SyntheticWindow.make(n_keyframes=7, tracks_per_keyframe=600, noise_px=0.3, seed=5)
    dirty = SyntheticWindow.make(n_keyframes=7, tracks_per_keyframe=600, noise_px=0.3, outlier_frac=0.05, seed=5)
    assert 0.03 < np.mean(np.concatenate([kf.outlier for kf in dirty.keyframes[1:]])) < 0.07
    errors = []
    for sw in (clean, dirty):
        ba = _ba(sw)
        rng = np.random.default_rng(0)
        for k, kf in enumerate(sw.keyframes):
            guess = sw.camera_from_world[k] if k == 0 else _perturb(sw.camera_from_world[k], rng)
            ba.add_keyframe(k, guess, kf.track_ids, kf.uv_left, kf.uv_right)
        out = ba.optimize()
        errors.append(max(_pose_errors(out[k], sw.camera_from_world[k])[1] for k in out))
        rms = ba.stats.rms_px
        assert rms < 0.35
        # the tracks reported as outliers are those with a planted outlier (moved more than the 5 px gate); of a
        # track seen twice, either observation may be the one flagged (two views cannot tell which is wrong)
        kf_ids, track_ids = ba.outliers()
        assert kf_ids.size == track_ids.size == ba.stats.outliers
        in_window = set(ba.points()[0].tolist())
        planted = {int(t) for kf in sw.keyframes for t in kf.track_ids[kf.outlier]} & in_window
        found = set(track_ids.tolist())
        if sw is clean:
            assert len(found) < 0.002 * len(in_window)
        else:
            assert len(found & planted) > 0.9 * len(planted), (len(found & planted), len(planted))
            assert len(found - planted) < 0.005 * len(in_window), len(found - planted)
    # with 5 % gross outliers the poses stay within 2x of the clean window's error (and within 2 cm here)
    assert errors[1] < max(2.0 * errors[0], 0.005), errors
    assert errors[1] < 0.02


def test_plain_least_squares_is_ruined_by_the_same_outliers() -> None:
    """The check above means something: without the robust loss the same outliers move the poses far more."""
    sw = SyntheticWindow.make(n_keyframes=7, tracks_per_keyframe=600, noise_px=0.3, outlier_frac=0.05, seed=5)
    errs = []
    for huber, gate in ((1.0, 5.0), (1e6, 1e6)):
        ba = _ba(sw, huber_px=huber, outlier_px=gate, iterations=10)
        for k, kf in enumerate(sw.keyframes):
            ba.add_keyframe(k, sw.camera_from_world[k], kf.track_ids, kf.uv_left, kf.uv_right)
        out = ba.optimize()
        errs.append(max(_pose_errors(out[k], sw.camera_from_world[k])[1] for k in out))
    assert errs[1] > 3 * errs[0], errs


def test_the_fixed_lag_keeps_at_most_k_keyframes_and_drops_their_points() -> None:
    sw = SyntheticWindow.make(n_keyframes=12, tracks_per_keyframe=200, noise_px=0.0, seed=6)
    ba = _ba(sw, keyframes=5)
    for k, kf in enumerate(sw.keyframes):
        ba.add_keyframe(k, sw.camera_from_world[k], kf.track_ids, kf.uv_left, kf.uv_right)
        ba.optimize()
        assert ba.keyframe_ids == list(range(max(0, k - 4), k + 1))
        assert set(ba.optimize()) == set(ba.keyframe_ids)
    ids, _ = ba.points()
    in_window = np.unique(np.concatenate([kf.track_ids for kf in sw.keyframes[-5:]]))
    assert np.isin(ids, in_window).all()
    assert ba.stats.keyframes == 5


def test_a_single_keyframe_is_returned_unchanged() -> None:
    sw = SyntheticWindow.make(n_keyframes=1, tracks_per_keyframe=50, seed=7)
    ba = _ba(sw)
    kf = sw.keyframes[0]
    ba.add_keyframe(3, sw.camera_from_world[0], kf.track_ids, kf.uv_left, kf.uv_right)
    out = ba.optimize()
    assert list(out) == [3]
    np.testing.assert_array_equal(out[3], sw.camera_from_world[0])


def test_bad_input_raises_input_error() -> None:
    ba = SlidingWindowBA(700.0, 700.0, 600.0, 180.0, 0.54)
    T = np.eye(4)
    ids = np.arange(3, dtype=np.int64)
    uv = np.ones((3, 2))
    with pytest.raises(InputError, match=r"uv_left must have shape \(3, 2\), got \(2, 2\)"):
        ba.add_keyframe(0, T, ids, uv[:2], uv)
    with pytest.raises(InputError, match=r"uv_right has 1 non-finite rows \(first: row 2\)"):
        bad = uv.copy()
        bad[1, 0] = np.nan
        ba.add_keyframe(0, T, ids, uv, bad)
    with pytest.raises(InputError, match="must be a numeric \\(4, 4\\)"):
        ba.add_keyframe(0, np.eye(3), ids, uv, uv)
    with pytest.raises(InputError, match="non-finite entries"):
        Tn = T.copy()
        Tn[0, 3] = np.inf
        ba.add_keyframe(0, Tn, ids, uv, uv)
    with pytest.raises(InputError, match="not a rigid transform"):
        ba.add_keyframe(0, np.diag([2.0, 1, 1, 1]), ids, uv, uv)
    with pytest.raises(InputError, match="track id 1 appears twice"):
        ba.add_keyframe(0, T, np.array([0, 1, 1]), uv, uv)
    with pytest.raises(InputError, match="1-D integer"):
        ba.add_keyframe(0, T, np.array([0.0, 1.0, 2.0]), uv, uv)
    ba.add_keyframe(5, T, ids, uv, uv)
    with pytest.raises(InputError, match="keyframe ids must increase, got 5 after 5"):
        ba.add_keyframe(5, T, ids, uv, uv)
    with pytest.raises(InputError, match="baseline_m must be a positive finite number"):
        SlidingWindowBA(700.0, 700.0, 600.0, 180.0, 0.0)
    with pytest.raises(InputError, match="keyframes must be at least 2"):
        WindowConfig(keyframes=1)
    with pytest.raises(InputError, match="huber_px must be a positive finite"):
        WindowConfig(huber_px=float("nan"))


@pytest.mark.skipif(not native.available(), reason="the compiled core is not built")
def test_the_compiled_solver_equals_the_numpy_one() -> None:
    sw = SyntheticWindow.make(n_keyframes=9, tracks_per_keyframe=300, noise_px=0.3, outlier_frac=0.05, seed=8)
    results = []
    for backend in ("numpy", "native"):
        ba = _ba(sw, keyframes=6, fixed_observers=2, backend=backend)  # type: ignore[arg-type]
        rng = np.random.default_rng(2)
        for k, kf in enumerate(sw.keyframes):
            guess = sw.camera_from_world[k] if k == 0 else _perturb(sw.camera_from_world[k], rng)
            ba.add_keyframe(k, guess, kf.track_ids, kf.uv_left, kf.uv_right)
            out = ba.optimize()
        results.append((out, ba.points(), ba.stats))
    (out_a, (ids_a, X_a), st_a), (out_b, (ids_b, X_b), st_b) = results
    assert sorted(out_a) == sorted(out_b) == list(range(3, 9))
    for k in out_a:
        assert np.abs(out_a[k] - out_b[k]).max() < 1e-9
    np.testing.assert_array_equal(ids_a, ids_b)
    assert np.abs(X_a - X_b).max() < 1e-6
    assert st_a.iterations == st_b.iterations
    assert st_a.outliers == st_b.outliers
    assert st_a.final_cost == pytest.approx(st_b.final_cost, rel=1e-9)


def test_config_rejects_an_unknown_backend() -> None:
    with pytest.raises(InputError, match="backend must be 'auto', 'native' or 'numpy', got 'gtsam'"):
        WindowConfig(backend="gtsam")
