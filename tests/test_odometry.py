"""Stereo visual odometry on a synthetic ray-cast sequence with known poses, and its failure behaviour."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundmap.errors import InputError
from groundmap.eval.trajectory import relative_errors
from groundmap.geometry import Trajectory, invert, make_transform, rotation_angle_deg
from groundmap.odometry import (
    MotionSource,
    OdometryConfig,
    OdometryStatus,
    StereoOdometry,
    SyntheticSequence,
)
from groundmap.odometry.features import Pyramid, detect_scored, klt
from groundmap.odometry.motion import (
    apply,
    project_stereo,
    ransac_pnp,
    refine_stereo,
    refine_two_view,
    scale_motion,
    stereo_residuals,
    triangulate,
)
from groundmap.odometry.stereo import (
    _warped,
    _warped_windows,
    fit_ground_plane,
    ground_homographies,
    stereo_homography,
)
from groundmap.odometry.synthetic import simple_stereo_rig
from groundmap.stereo.rectify import StereoRectification

N_FRAMES = 16


@pytest.fixture(scope="module")
def seq() -> SyntheticSequence:
    return SyntheticSequence.make(
        duration_s=(N_FRAMES - 1) / 7.5,
        rate_hz=7.5,
        seed=3,
        width_px=320,
        height_px=240,
        focal_px=280.0,
        baseline_m=0.08,
        speed_mps=0.8,
    )


@pytest.fixture(scope="module")
def pairs(seq: SyntheticSequence) -> list[tuple[int, np.ndarray, np.ndarray]]:
    return list(seq.pairs())


def run(seq: SyntheticSequence, pairs: list[tuple[int, np.ndarray, np.ndarray]], **kw: object) -> StereoOdometry:
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left, **kw)  # type: ignore[arg-type]
    for t, left, right in pairs:
        vo.update(t, left, right)
    return vo


def test_odometry_follows_the_true_path_of_a_synthetic_sequence(seq, pairs) -> None:
    vo = run(seq, pairs)
    traj = vo.result()
    assert len(traj) == N_FRAMES
    assert np.allclose(traj.world_from_body[0], np.eye(4))
    assert all(s.status is OdometryStatus.OK for s in vo.steps)
    assert all(s.n_inliers > 100 and s.rms_px < 0.5 for s in vo.steps[1:])
    err = relative_errors(seq.truth, traj, lengths_m=(0.5, 1.0, 1.5))
    assert err.translation_pct < 1.0
    assert err.rotation_deg_per_m < 0.2  # 320x240 images over 0.5-1.5 m: the bar on the simulator is separate
    # end-point error after ~1.6 m of driving
    truth = invert(seq.truth.world_from_body[0]) @ seq.truth.world_from_body[-1]
    assert np.linalg.norm(truth[:3, 3] - traj.world_from_body[-1][:3, 3]) < 0.01


def test_a_blank_frame_is_predicted_with_constant_velocity_and_tracking_recovers(seq, pairs) -> None:
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    steps = []
    for i, (t, left, right) in enumerate(pairs[:8]):
        blank = i == 4
        steps.append(vo.update(t, np.zeros_like(left) if blank else left, np.zeros_like(right) if blank else right))
    blank = steps[4]
    assert blank.status is OdometryStatus.PREDICTED
    assert blank.source is MotionSource.CONSTANT_VELOCITY
    assert blank.reason
    assert steps[5].status is OdometryStatus.PREDICTED  # nothing to track from a blank keyframe
    assert steps[6].status is OdometryStatus.OK
    # the predicted step is the previous motion again
    assert np.allclose(blank.previous_from_current, steps[3].previous_from_current, atol=1e-9)
    truth = invert(seq.truth.world_from_body[0]) @ seq.truth.world_from_body[7]
    assert np.linalg.norm(truth[:3, 3] - steps[7].world_from_vehicle[:3, 3]) < 0.03


def test_an_external_odometry_trajectory_bridges_frames_the_images_fail_on(seq, pairs) -> None:
    truth = Trajectory(seq.truth.t_ns, invert(seq.truth.world_from_body[0]) @ seq.truth.world_from_body)
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left, external_odometry=truth)
    steps = []
    for i, (t, left, right) in enumerate(pairs[:6]):
        flat = i == 3  # a uniform grey frame: no texture at all
        steps.append(vo.update(t, np.full_like(left, 90) if flat else left, np.full_like(right, 90) if flat else right))
    assert steps[3].source is MotionSource.EXTERNAL
    true_step = invert(truth.world_from_body[2]) @ truth.world_from_body[3]
    assert np.allclose(steps[3].previous_from_current, true_step, atol=1e-9)


def test_external_poses_streamed_up_to_the_next_pair_bridge_a_frame_as_the_whole_trajectory_does(seq, pairs) -> None:
    """The pipeline runs the odometry on a pair when the next pair arrives: the PoseSample messages received by
    then bracket the frame, so the streamed buffer gives the same step as the whole trajectory."""
    from groundmap.odometry.external import PoseBuffer
    from groundmap.types import PoseSample

    truth = Trajectory(seq.truth.t_ns, invert(seq.truth.world_from_body[0]) @ seq.truth.world_from_body)
    buffer = PoseBuffer()
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left, external_odometry=buffer)
    samples = iter(range(len(truth)))
    pending = next(samples)
    steps = []
    for i, (t, left, right) in enumerate(pairs[:6]):
        t_next = pairs[i + 1][0]
        while pending is not None and truth.t_ns[pending] <= t_next:  # what has arrived when pair i + 1 does
            assert buffer.add(PoseSample(int(truth.t_ns[pending]), truth.world_from_body[pending]))
            pending = next(samples, None)
        flat = i == 3
        steps.append(vo.update(t, np.full_like(left, 90) if flat else left, np.full_like(right, 90) if flat else right))
    assert steps[3].source is MotionSource.EXTERNAL
    true_step = invert(truth.world_from_body[2]) @ truth.world_from_body[3]
    assert np.allclose(steps[3].previous_from_current, true_step, atol=1e-9)
    assert not buffer.add(PoseSample(int(truth.t_ns[0]), truth.world_from_body[0]))  # out of order: refused


def test_a_long_run_of_blank_frames_is_reported_lost_and_never_raises(seq, pairs) -> None:
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left, OdometryConfig(max_predicted_frames=2))
    t0, left, right = pairs[0]
    vo.update(t0, left, right)
    blank = np.zeros_like(left)
    statuses = [vo.update(t0 + k * 133_333_333, blank, blank).status for k in range(1, 6)]
    assert statuses == [OdometryStatus.PREDICTED] * 2 + [OdometryStatus.LOST] * 3
    assert vo.health()["lost"] == 3


def test_a_blank_first_frame_gives_no_motion_source(seq, pairs) -> None:
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    blank = np.zeros_like(pairs[0][1])
    vo.update(pairs[0][0], blank, blank)
    step = vo.update(pairs[1][0], blank, blank)
    assert step.source is MotionSource.NONE
    assert np.allclose(step.world_from_vehicle, np.eye(4))


def test_a_dropped_frame_is_flagged_as_a_gap_and_still_measured(seq, pairs) -> None:
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    keep = [0, 1, 2, 3, 4, 6, 7]  # frame 5 dropped
    steps = [vo.update(*pairs[i]) for i in keep]
    assert [s.gap for s in steps] == [False, False, False, False, False, True, False]
    assert steps[5].status is OdometryStatus.OK
    assert steps[5].dt_s == pytest.approx(2 / 7.5, abs=1e-6)
    truth = invert(seq.truth.world_from_body[0]) @ seq.truth.world_from_body[7]
    assert np.linalg.norm(truth[:3, 3] - steps[-1].world_from_vehicle[:3, 3]) < 0.01


def test_rgb_images_are_accepted_and_converted(seq, pairs) -> None:
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    t, left, right = pairs[0]
    step = vo.update(t, np.dstack([left] * 3), np.dstack([right] * 3))
    assert step.n_features > 100


def test_malformed_inputs_raise_input_errors(seq, pairs) -> None:
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    t, left, right = pairs[0]
    with pytest.raises(InputError, match="rectified"):
        vo.update(t, left[:-1], right)
    with pytest.raises(InputError, match="uint8"):
        vo.update(t, left.astype(np.float32), right)
    vo.update(t, left, right)
    with pytest.raises(InputError, match="not after"):
        vo.update(t, left, right)
    with pytest.raises(InputError, match="no frame"):
        StereoOdometry(seq.rectification).result()
    with pytest.raises(InputError, match="min_inliers"):
        OdometryConfig(min_inliers=3)
    with pytest.raises(InputError, match="gap_factor"):
        OdometryConfig(gap_factor=1.0)


# ------------------------------------------------------------------------------------------ building blocks
def test_detection_keeps_one_corner_per_bucket_and_none_on_a_blank_image() -> None:
    rng = np.random.default_rng(0)
    img = (rng.random((96, 128)) * 255).astype(np.uint8)
    pts = detect_scored(img, 16, 4, 1e-4, 0.0)[0]
    assert pts.shape == (6 * 8, 2) and pts.dtype == np.float32
    buckets = set(map(tuple, (pts // 16).astype(int).tolist()))
    assert len(buckets) == 48
    assert detect_scored(np.zeros((96, 128), np.uint8), 16, 4, 1e-4, 0.0)[0].shape == (0, 2)


def test_klt_finds_a_known_subpixel_shift() -> None:
    import cv2

    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur(rng.random((200, 200)).astype(np.float32) * 255, (0, 0), 2.0)
    M = np.float32([[1, 0, 2.3], [0, 1, -1.6]])
    moved = cv2.warpAffine(base, M, (200, 200), flags=cv2.INTER_CUBIC)
    pts = np.array([[60.0, 60.0], [100.0, 120.0], [140.0, 90.0]], np.float32)
    q, ok = klt(Pyramid.build(base.astype(np.uint8), 15, 2), Pyramid.build(moved.astype(np.uint8), 15, 2), pts)
    assert ok.all()
    assert np.allclose(q - pts, [2.3, -1.6], atol=0.1)


def _stereo_points(n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(2)
    X = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1, 1.5, n), rng.uniform(2, 8, n)], axis=1)
    K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    return X, K


def test_triangulation_inverts_stereo_projection() -> None:
    X, K = _stereo_points()
    pl, pr = project_stereo(X, K, 0.1)
    assert np.allclose(triangulate(pl.astype(np.float32), pr.astype(np.float32), K, 0.1), X, rtol=1e-4)
    pl, pr = project_stereo(X, K, 0.1, doffs_px=12.5)  # right principal point 12.5 px further right
    assert np.allclose(pl[:, 1], pr[:, 1])
    assert np.allclose(triangulate(pl, pr, K, 0.1, doffs_px=12.5), X, rtol=1e-9)


def test_ransac_and_stereo_refinement_recover_a_known_motion_despite_outliers() -> None:
    X, K = _stereo_points()
    T = make_transform(Rotation.from_rotvec([0.01, -0.03, 0.005]).as_matrix(), [0.02, -0.01, -0.12])
    pl, pr = project_stereo((T[:3, :3] @ X.T).T + T[:3, 3], K, 0.1)
    rng = np.random.default_rng(3)
    pl += rng.normal(0, 0.05, pl.shape)
    pr += rng.normal(0, 0.05, pr.shape)
    pl[:30] += rng.uniform(5, 20, (30, 2))  # 15 % gross outliers
    T0, inl = ransac_pnp(X, pl, K, None, 2.0, 200, 0.999)
    assert T0 is not None
    assert not inl[:30].any() and inl[30:].mean() > 0.9
    T1 = refine_stereo(T0, X[inl], pl[inl], pr[inl], K, 0.1)
    assert rotation_angle_deg(T1[:3, :3].T @ T[:3, :3]) < 0.01
    assert np.linalg.norm(T1[:3, 3] - T[:3, 3]) < 1e-3
    assert np.sqrt(np.mean(stereo_residuals(T1, X[inl], pl[inl], pr[inl], K, 0.1) ** 2)) < 0.07


def test_ransac_reports_no_consensus_on_too_few_points() -> None:
    X, K = _stereo_points(5)
    T, inl = ransac_pnp(X, project_stereo(X, K, 0.1)[0], K, None, 1.0, 50, 0.99)
    assert T is None and not inl.any()


def test_scaling_a_motion_scales_its_angle_and_translation() -> None:
    T = make_transform(Rotation.from_rotvec([0.0, 0.0, 0.1]).as_matrix(), [0.5, 0.1, 0.0])
    S = scale_motion(T, 2.0)
    assert rotation_angle_deg(S[:3, :3]) == pytest.approx(2 * np.degrees(0.1))
    assert np.allclose(S[:3, 3], [1.0, 0.2, 0.0])
    assert np.allclose(scale_motion(T, 1.0), T)


def _ground_points(n: int, rng: np.random.Generator) -> np.ndarray:
    """Points of the plane y = 1 m - 0.3 z (a camera 1 m above ground, tilted), left rectified frame."""
    x = rng.uniform(-1.0, 1.0, n)
    z = rng.uniform(1.5, 4.0, n)
    return np.stack([x, 1.0 - 0.3 * z, z], axis=1)


def test_the_ground_plane_fit_ignores_points_off_the_plane() -> None:
    rng = np.random.default_rng(4)
    X = _ground_points(300, rng)
    X[:30, 1] -= 0.4  # a box standing on the ground
    plane = fit_ground_plane(X)
    assert plane is not None
    n, d = plane
    expected = np.array([0.0, 1.0, 0.3]) / np.hypot(1.0, 0.3)
    assert np.allclose(n, expected, atol=1e-9) and d == pytest.approx(1.0 / np.hypot(1.0, 0.3), abs=1e-9)
    assert fit_ground_plane(X[:5]) is None


def test_ground_homographies_map_plane_points_between_frames_and_cameras() -> None:
    K = np.array([[560.0, 0.0, 320.0], [0.0, 560.0, 240.0], [0.0, 0.0, 1.0]])
    B = 0.04
    X = _ground_points(50, np.random.default_rng(5))
    n, d = fit_ground_plane(X) or (np.zeros(3), 0.0)
    T = make_transform(Rotation.from_euler("xyz", [1.5, -0.8, 0.4], degrees=True).as_matrix(), [0.01, -0.02, -0.11])
    Hl, Hr = ground_homographies(T, n, d, K, B, doffs_px=0.7)
    kl, kr = project_stereo(X, K, B, 0.7)
    cl, cr = project_stereo(apply(T, X), K, B, 0.7)

    def h(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
        p: np.ndarray = np.c_[uv, np.ones(len(uv))] @ H.T
        out: np.ndarray = p[:, :2] / p[:, 2:]
        return out

    assert np.abs(h(Hl, kl) - cl).max() < 1e-9
    assert np.abs(h(Hr, kr) - cr).max() < 1e-9
    assert np.abs(h(stereo_homography(n, d, K, B, 0.7), kl) - kr).max() < 1e-9


def test_two_view_adjustment_removes_the_pitch_bias_that_noisy_keyframe_points_cause() -> None:
    # zero-mean stereo noise makes the keyframe's triangulated depths noisy; holding those points fixed
    # (refine_stereo, errors in variables) biases the pitch of the motion, refining points and motion together
    # in all four images (refine_two_view) does not. Mean over 20 seeded trials of 800 ground points.
    K = np.array([[560.0, 0.0, 320.0], [0.0, 560.0, 240.0], [0.0, 0.0, 1.0]])
    B = 0.04
    rng = np.random.default_rng(6)
    T = make_transform(Rotation.from_euler("x", 2.0, degrees=True).as_matrix(), [0.0, 0.03, -0.1])
    err_fixed, err_ba = [], []
    for _ in range(20):
        X = _ground_points(800, rng)
        kl, kr = project_stereo(X, K, B)
        cl, cr = project_stereo(apply(T, X), K, B)
        kl, kr, cl, cr = (o + rng.normal(0.0, 0.2, o.shape) for o in (kl, kr, cl, cr))
        T_fixed = refine_stereo(T, triangulate(kl, kr, K, B), cl, cr, K, B)
        T_ba, X_ba = refine_two_view(T_fixed, triangulate(kl, kr, K, B), kl, kr, cl, cr, K, B, iterations=5)
        assert X_ba.shape == X.shape
        err_fixed.append(Rotation.from_matrix((invert(T) @ T_fixed)[:3, :3]).as_rotvec(degrees=True))
        err_ba.append(Rotation.from_matrix((invert(T) @ T_ba)[:3, :3]).as_rotvec(degrees=True))
    pitch_fixed = float(np.mean(err_fixed, axis=0)[0])
    pitch_ba = float(np.mean(err_ba, axis=0)[0])
    assert pitch_fixed < -0.008  # measured -0.012 deg (std of one trial 0.004)
    assert abs(pitch_ba) < 0.003  # measured 0.0000 deg


def test_detection_on_a_pyramid_level_keeps_the_bucket_grid_in_full_resolution_pixels() -> None:
    rng = np.random.default_rng(7)
    img = cv2.GaussianBlur((rng.random((192, 256)) * 255).astype(np.uint8), (0, 0), 1.0)
    full = detect_scored(img, 16, 8, 1e-4, 0.0)[0]
    coarse = detect_scored(img, 16, 8, 1e-4, 0.0, level=1)[0]
    assert coarse.shape == full.shape == (12 * 16, 2)
    assert np.all(coarse % 2 == 0)  # pyrDown pixel j is centred on full-resolution pixel 2 j
    assert set(map(tuple, (coarse // 16).astype(int).tolist())) == set(map(tuple, (full // 16).astype(int).tolist()))


def test_warping_only_the_klt_windows_tracks_like_warping_the_whole_image() -> None:
    rng = np.random.default_rng(8)
    base = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.float32), (0, 0), 1.5)
    img = np.clip(128 + 3 * (base - base.mean()), 0, 255).astype(np.uint8)
    H = np.array([[1.02, 0.01, -2.5], [0.002, 1.05, 6.0], [1e-5, 1.5e-4, 1.0]])
    moved = cv2.warpPerspective(img, H, (320, 240), flags=cv2.INTER_LINEAR)
    pts = detect_scored(img, 16, 24, 1e-4, 0.0)[0]
    src, dst = Pyramid.build(img, 7, 0), Pyramid.build(moved, 7, 0)
    full, start_full = _warped(src, H, pts)
    tiles, start_tiles = _warped_windows(src, H, pts)
    assert tiles.image.shape == img.shape and tiles.max_level == 0
    seed = start_full + np.float32(0.6)  # KLT has to move the points
    q_full, ok_full = klt(full, dst, start_full, seed, 0)
    q_tiles, ok_tiles = klt(tiles, dst, start_tiles, seed, 0)
    both = ok_full & ok_tiles
    assert both.mean() > 0.9
    assert np.median(np.abs(q_full[both] - q_tiles[both])) < 1e-3  # same pixels: the same tracks
    assert np.median(np.linalg.norm(q_tiles[both] - start_full[both], axis=1)) < 0.05  # and the right ones


def test_a_sudden_stop_far_from_the_one_level_prediction_is_still_measured(seq, pairs) -> None:
    # at speed the prediction is good, so tracking runs on one pyramid level; a stop puts every feature a whole
    # step (tens of px) away from its seed, far outside a 7 px window: the frame must still be measured
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    for p in pairs[:6]:
        vo.update(*p)
    assert vo._seed_err_px < vo.config.klt_single_level_seed_px  # one level was in use
    t, left, right = pairs[5]
    steps = [vo.update(t + k * 133_333_333, left, right) for k in (1, 2)]  # the same images again: standing still
    assert all(s.status is OdometryStatus.OK for s in steps)
    assert all(np.linalg.norm(s.previous_from_current[:3, 3]) < 1e-3 for s in steps)


# ------------------------------------------------------------------------- tracks, thresholds, any mount
def test_tracks_keep_their_ids_across_keyframes_and_new_corners_fill_only_empty_buckets(seq, pairs) -> None:
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    keys = []
    for p in pairs[:10]:
        vo.update(*p)
        if vo._key is not None and (not keys or vo._key is not keys[-1]):
            keys.append(vo._key)
    assert len(keys) >= 3  # two-frame keyframes: several hand-overs
    for a, b in itertools.pairwise(keys):
        ids_a, ids_b = a.tracks.track_id, b.tracks.track_id
        assert np.unique(ids_b).size == ids_b.size
        shared = np.isin(ids_b, ids_a)
        assert shared.mean() > 0.5  # most of the next keyframe's features are the old tracks, not re-detected
        assert np.all(b.tracks.age[shared] >= 2) and np.all(b.tracks.age[~shared] == 1)
        assert np.all(ids_b[~shared] > ids_a.max())  # new corners get new ids
        # at most one near track per bucket: new corners went only where no kept track was
        cells = (b.tracks.uv_left // vo.config.bucket_px).astype(int)
        near = b.tracks.uv_left[:, 0] - b.tracks.uv_right[:, 0] >= vo._K[0, 0] / vo.config.far_depth_baselines
        assert np.unique(cells[near], axis=0).shape[0] == int(near.sum())
    assert max(int(k.tracks.age.max()) for k in keys) >= 3


def test_a_dark_frame_still_gives_features_and_is_measured(seq, pairs) -> None:
    # 6 % exposure (mean grey 7): Shi-Tomasi scores drop ~300x, below the old absolute threshold (1e-4) everywhere
    dark = [(t, (left * 0.06).astype(np.uint8), (right * 0.06).astype(np.uint8)) for t, left, right in pairs[:6]]
    old = detect_scored(dark[0][1], 16, 8, 1e-4, 0.002)[0]
    assert old.shape[0] == 0
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    steps = [vo.update(*p) for p in dark]
    assert steps[0].n_features > 200
    assert all(s.status is OdometryStatus.OK for s in steps)
    truth = invert(seq.truth.world_from_body[0]) @ seq.truth.world_from_body[5]
    assert np.linalg.norm(truth[:3, 3] - steps[-1].world_from_vehicle[:3, 3]) < 0.02
    # a uniform image still has none (the floor rejects a score of 0)
    assert detect_scored(np.full((96, 128), 90, np.uint8), 16, 4, 1e-7, 0.002, local_quality=0.02)[0].shape == (0, 2)


def test_a_dark_region_beside_a_bright_one_keeps_its_corners() -> None:
    rng = np.random.default_rng(9)
    img = cv2.GaussianBlur((rng.random((128, 256)) * 255).astype(np.float32), (0, 0), 1.0)
    img[:, :128] *= 0.05  # the left half in deep shadow: its scores are 400x lower than the right half's
    img = img.astype(np.uint8)
    pts = detect_scored(img, 16, 4, 1e-7, 0.0, local_quality=0.02, region_buckets=2)[0]
    # the 6 x 8 buckets more than two buckets from the bright half are judged by their own region
    assert np.count_nonzero(pts[:, 0] < 96) >= 0.8 * 6 * 8  # measured 40 of 48
    old = detect_scored(img, 16, 4, 1e-4, 0.002)[0]  # absolute and image-wide thresholds: none there
    assert np.count_nonzero(old[:, 0] < 96) == 0 and np.count_nonzero(old[:, 0] >= 128) == 8 * 8


def _street_pairs(n: int, speed_m: float = 0.3) -> tuple[StereoRectification, np.ndarray, list, Trajectory]:
    """A forward-looking level camera driving between two textured facades towards a far wall: no ground seen.

    Ray cast against three planes (facades x = -3 m and x = +3 m, a wall z = 60 m; camera optical frame = world
    at the start), textured by smooth noise looked up by the hit point's in-plane coordinates (1 px = 2 cm).
    """
    w, h, f, B = 320, 240, 300.0, 0.3
    rig = simple_stereo_rig(w, h, f, B)
    rect = StereoRectification.from_rig(rig)
    rng = np.random.default_rng(11)
    tex = cv2.GaussianBlur(rng.standard_normal((1024, 1024)).astype(np.float32), (0, 0), 1.5)
    tex = np.clip(128 + 55 * tex / tex.std(), 0, 255).astype(np.float32)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - (w - 1) / 2) / f, (v - (h - 1) / 2) / f, np.ones_like(u)], axis=-1)
    planes = [(0, -3.0, (2, 1)), (0, 3.0, (2, 1)), (2, 60.0, (0, 1))]  # (axis, position, texture axes)
    poses, out = [], []
    for k in range(n):
        yaw = np.radians(0.4) * k  # turning slowly right
        R = Rotation.from_euler("y", yaw).as_matrix()
        c = np.array([0.2 * np.sin(0.3 * k), 0.0, speed_m * k])
        T = make_transform(R, c)  # world_from_camera (left)
        poses.append(T)
        imgs = []
        for dx in (0.0, B):
            o = c + R @ np.array([dx, 0.0, 0.0])
            d = rays @ R.T
            best_t = np.full((h, w), np.inf)
            mx, my = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
            for axis, pos, (a1, a2) in planes:
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = (pos - o[axis]) / d[..., axis]
                hit = np.isfinite(t) & (t > 0) & (t < best_t)
                P = o + t[..., None] * d
                best_t = np.where(hit, t, best_t)
                mx = np.where(hit, (P[..., a1] * 50.0) % 1024, mx).astype(np.float32)
                my = np.where(hit, (P[..., a2] * 50.0 + 512) % 1024, my).astype(np.float32)
            imgs.append(cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).astype(np.uint8))
        out.append((1_000_000_000 + k * 100_000_000, imgs[0], imgs[1]))
    t_ns = np.array([p[0] for p in out], np.int64)
    return rect, np.eye(4), out, Trajectory(t_ns, np.stack(poses))


def test_a_forward_looking_view_of_facades_without_ground_is_tracked() -> None:
    rect, V, pairs, truth = _street_pairs(12)
    vo = StereoOdometry(rect, V)
    steps = [vo.update(*p) for p in pairs]
    assert all(s.status is OdometryStatus.OK for s in steps), [s.reason for s in steps]
    assert not vo._key.plane_ok  # the facades are no ground plane: no warps
    est = vo.result()
    end = invert(truth.world_from_body[0]) @ truth.world_from_body[-1]
    assert np.linalg.norm(est.world_from_body[-1][:3, 3] - end[:3, 3]) < 0.05 * np.linalg.norm(end[:3, 3])
    assert rotation_angle_deg(est.world_from_body[-1][:3, :3].T @ end[:3, :3]) < 0.15  # measured 0.07 over 3.3 m
    assert all(s.n_inliers >= 40 for s in steps[1:])
    assert max(int(vo._key.tracks.age.max()), 0) >= 3  # tracks lived across keyframes


def test_a_weak_consensus_is_searched_again_and_the_best_supported_motion_kept(seq, pairs, monkeypatch) -> None:
    """A step whose first tracking finds a small consistent wrong set (what a seed a turn away gives on a repeated
    pattern) is tracked again from the other seeds, and the hypothesis with the most inliers wins; with the rule
    off the wrong motion is kept (the jolt re-track, which would also catch this one, is off)."""
    bad_frame = 6
    real_visual = StereoOdometry._visual

    def misled(self, key, cur, guess, dt, seeded=True):  # type: ignore[no-untyped-def]
        out = real_visual(self, key, cur, guess, dt, seeded)
        if len(self.steps) == bad_frame and not getattr(self, "_misled", False) and out[0] is not None:
            self._misled = True  # only the first hypothesis of that frame: 30 inliers, turned by 2 degrees
            wrong = make_transform(Rotation.from_euler("y", 2.0, degrees=True).as_matrix(), [0, 0, 0]) @ out[0]
            return (wrong, out[1], 30, out[3], out[4], out[5])
        return out

    monkeypatch.setattr(StereoOdometry, "_visual", misled)
    errors = {}
    for ratio in (0.5, 0.0):
        vo = run(
            seq,
            pairs[: bad_frame + 1],
            config=OdometryConfig(weak_inlier_ratio=ratio, retrack_deg=0.0, max_accel_mps2=0.0),
        )
        truth = invert(seq.truth.world_from_body[bad_frame - 1]) @ seq.truth.world_from_body[bad_frame]
        errors[ratio] = rotation_angle_deg((invert(truth) @ vo.steps[bad_frame].previous_from_current)[:3, :3])
        assert vo.health()["searched_again"] == (1 if ratio else 0) and vo.steps[bad_frame].searched_again == bool(
            ratio
        )
    assert errors[0.0] > 1.0  # kept the wrong turn
    assert errors[0.5] < 0.05  # searched again: the true motion, with its hundreds of inliers


def test_the_acceleration_bound_allows_stamp_jitter_and_flags_an_aliased_displacement(seq) -> None:
    """At 25 m/s and 10 Hz a stamp 8 ms late moves the frame 0.2 m from the model's prediction: allowed; a car at
    8 m/s measured standing still (one window period of a facade grid aliased) is not."""
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    dt = 0.1
    for speed, measured, ok in ((25.0, 25.0 * (dt + 0.008), True), (8.0, 0.0, False), (8.0, 8.0 * dt - 0.1, True)):
        model = make_transform(None, [0.0, 0.0, -speed * dt])  # cur_from_prev: the camera moved forward (z)
        vo._velocity = (model, dt)
        assert vo._plausible(make_transform(None, [0.0, 0.0, -measured]), model, dt) is ok, (speed, measured)
    off = StereoOdometry(seq.rectification, seq.vehicle_from_left, OdometryConfig(max_accel_mps2=0.0))
    off._velocity = (model, dt)
    assert off._plausible(make_transform(None, [0.0, 0.0, 0.0]), model, dt)  # the test switched off
