"""Patches: footprint selection, stitching over N frames, IMU association, emission when the vehicle has left."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from groundmap.errors import InputError
from groundmap.estimation.features import group_slice
from groundmap.estimation.patches import (
    EmitRule,
    PatchBuilder,
    PatchConfig,
    frames_from_trajectory,
    in_footprint,
)
from groundmap.estimation.vibration import SpeedGate, speed_restarts, vibration_patches
from groundmap.geometry import Trajectory, make_transform
from groundmap.odometry.wheel import wheel_odometry

SPEED = 0.8
RATE_HZ = 7.5
IMU_HZ = 128


def _pose(x: float, yaw: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return make_transform(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), [x, 0.0, 0.0])


def _ground(x0: float, x1: float, n: int, rng: np.random.Generator) -> np.ndarray:
    return np.stack([rng.uniform(x0, x1, n), rng.uniform(-1.5, 1.5, n), np.zeros(n)], axis=1)


def _drive(n_frames: int, colour_change_x: float = 1e9, seed: int = 0):  # type: ignore[no-untyped-def]
    """A vehicle at 0.8 m/s, stereo at 7.5 Hz seeing 1-4 m ahead, IMU at 128 Hz; ground colour changes at x."""
    rng = np.random.default_rng(seed)
    b = PatchBuilder()
    out = []
    t_imu = 0
    dt_imu = int(1e9 / IMU_HZ)
    for k in range(n_frames):
        t = int(k * 1e9 / RATE_HZ)
        x = SPEED * t * 1e-9
        ts = np.arange(t_imu, t, dt_imu, dtype=np.int64)
        pos = SPEED * ts * 1e-9
        b.add_imu(ts, np.where(pos > colour_change_x, 1.0, 0.1) * rng.choice([-1.0, 1.0], ts.size))
        t_imu = int(ts[-1]) + dt_imu if ts.size else t_imu
        pts = _ground(x + 1.0, x + 4.0, 600, rng)
        rgb = np.where(pts[:, :1] > colour_change_x, [[90, 90, 90]], [[40, 160, 40]]) + rng.integers(0, 20, (600, 3))
        temp = 20 + pts[:, 0] * 0.0 + rng.normal(0, 0.5, 600)
        out += b.add_frame(t, _pose(x), pts, rgb=rgb, temperature_degc=temp, ndvi=None)
    return b, out


def test_only_points_under_the_footprint_are_selected() -> None:
    cfg = PatchConfig()
    pts = np.array([[0.26, 0.0, 0.0], [0.28, 0.0, 0.0], [0.0, 0.34, 0.0], [0.0, -0.36, 0.0]])
    np.testing.assert_array_equal(in_footprint(pts, np.eye(4), cfg), [True, False, True, False])
    turned = in_footprint(np.array([[0.0, 0.3, 0.0]]), _pose(0.0, np.pi / 2), cfg)
    assert not turned[0]  # rotated 90 deg: y is now along the 0.54 m length


def test_patches_stitch_four_frames_of_ground_seen_earlier_and_their_imu_samples() -> None:
    _, patches = _drive(60)
    assert len(patches) >= 12
    assert np.isnan(patches[0].features.values[0]) and "too few points" in patches[0].reasons["colour"]
    p = patches[8]  # ground the camera saw for long enough (it looks 1-4 m ahead)
    assert p.n_frames == 4 and p.id == 8
    length = (p.frame_poses[-1, 0, 3] - p.frame_poses[0, 0, 3]) + 0.54
    assert length == pytest.approx(0.86, abs=0.01)  # the paper's ~0.85 m x 0.70 m patch
    assert p.n_points > 500
    dur_s = (p.end_ns - p.start_ns) * 1e-9
    assert p.n_imu == pytest.approx(dur_s * IMU_HZ, abs=1.5)
    assert np.isfinite(p.features.values[group_slice("colour")]).all()
    assert np.isnan(p.features.values[group_slice("ndvi")]).all() and p.reasons["ndvi"] == "no NDVI data"
    assert p.features.values[-1] == pytest.approx(0.1)


def test_a_patch_is_emitted_only_once_the_vehicle_footprint_has_left_it() -> None:
    _, patches = _drive(40)
    for p in patches:
        x_emit = SPEED * p.emitted_ns * 1e-9
        last_front = p.frame_poses[-1, 0, 3] + 0.27
        assert x_emit - 0.27 > last_front - 1e-9  # the rear of the vehicle is past the patch
        assert x_emit - 0.27 <= last_front + SPEED / RATE_HZ + 1e-9  # ...and not a frame later than needed
        assert p.emitted_ns >= p.end_ns


def test_patches_come_out_in_order_and_tile_the_imu_stream() -> None:
    _, patches = _drive(60)
    ids = [p.id for p in patches]
    assert ids == sorted(ids) == list(range(len(ids)))
    for a, b in itertools.pairwise(patches):
        assert a.end_ns == b.start_ns


def test_a_ground_change_shows_in_the_first_patch_whose_footprint_reaches_it() -> None:
    change_x = 3.0
    _, patches = _drive(60, colour_change_x=change_x)
    c1 = np.array([p.features.values[0] for p in patches])
    front = np.array([p.frame_poses[-1, 0, 3] + 0.27 for p in patches])
    rear = np.array([p.frame_poses[0, 0, 3] - 0.27 for p in patches])
    before, after = (front < change_x) & (rear > 1.0), rear > change_x  # (the first metre was never seen)
    assert c1[before].max() < c1[after].min() - 0.3  # grey c1 = atan(1) >> green c1 = atan(40/160)


def test_frames_from_a_trajectory_are_spaced_by_distance_and_skip_standing_still() -> None:
    t = np.arange(0, 11, dtype=np.int64) * 1_000_000_000
    x = np.array([0, 1, 2, 3, 3, 3, 3, 4, 5, 6, 7], dtype=float)
    traj = Trajectory.from_positions_quats(t, np.stack([x, 0 * x, 0 * x], 1), np.tile([1.0, 0, 0, 0], (11, 1)))
    ft, fT = frames_from_trajectory(traj, 0.5)
    np.testing.assert_allclose(fT[:, 0, 3], np.arange(0, 7.01, 0.5), atol=1e-9)
    assert np.all(np.diff(ft) > 0)
    assert not np.any((ft > 3.1e9) & (ft < 5.9e9))


def test_wheel_odometry_integrates_forward_speed_and_yaw_rate() -> None:
    t = np.arange(0, 101, dtype=np.int64) * 10_000_000  # 1 s
    straight = wheel_odometry(t, np.full(101, 0.5), np.full(101, 0.5), track_m=0.5)
    assert straight.world_from_body[-1, 0, 3] == pytest.approx(0.5)
    spin = wheel_odometry(t, np.full(101, -0.25), np.full(101, 0.25), track_m=0.5)
    assert np.allclose(spin.world_from_body[:, :2, 3], 0.0)
    assert np.arctan2(spin.world_from_body[-1, 1, 0], spin.world_from_body[-1, 0, 0]) == pytest.approx(1.0)


def test_the_imu_only_path_gives_vibration_patches_and_drops_samples_taken_standing_still() -> None:
    t_imu = np.arange(0, 20_000_000_000, 10_000_000, dtype=np.int64)
    v = np.where((t_imu > 8e9) & (t_imu < 12e9), 0.0, 0.5)  # stops for 4 s
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.01)])
    traj = Trajectory.from_positions_quats(t_imu, np.stack([x, 0 * x, 0 * x], 1), np.tile([1.0, 0, 0, 0], (x.size, 1)))
    az = np.where(v > 0, 0.2, 5.0) * np.where(np.arange(x.size) % 2, 1.0, -1.0)
    patches = vibration_patches(t_imu, az, traj, config=PatchConfig(min_speed_mps=0.05))
    rms = np.array([p.features.values[-1] for p in patches])
    assert np.allclose(rms[np.isfinite(rms)], 0.2)
    assert all(p.reasons["colour"] == "no stereo points" for p in patches)
    assert np.isnan(patches[0].features.values[0])


def test_bad_inputs_are_rejected_with_what_is_wrong() -> None:
    b = PatchBuilder()
    b.add_frame(10, np.eye(4))
    with pytest.raises(InputError, match="must increase"):
        b.add_frame(10, np.eye(4))
    with pytest.raises(InputError, match="rgb must have shape"):
        b.add_frame(20, np.eye(4), np.zeros((5, 3)), rgb=np.zeros((4, 3)))
    with pytest.raises(InputError, match="integer nanoseconds"):
        b.add_imu(np.array([1.0]), np.array([0.0]))
    with pytest.raises(InputError, match="frames_per_patch"):
        PatchConfig(frames_per_patch=0)
    with pytest.raises(InputError, match="rotation"):
        b.add_frame(30, np.diag([2.0, 1.0, 1.0, 1.0]))


def test_imu_complete_emission_comes_at_the_next_patch_start_not_after_the_footprint_clears() -> None:
    t = np.arange(0, 21, dtype=np.int64) * 100_000_000
    x = 0.08 * np.arange(21)
    patches_left, patches_imu = [], []
    for rule, out in ((EmitRule.FOOTPRINT_LEFT, patches_left), (EmitRule.IMU_COMPLETE, patches_imu)):
        b = PatchBuilder(PatchConfig(emit=rule))
        for k in range(21):
            out.extend(b.add_frame(int(t[k]), _pose(float(x[k]))))
    assert [p.emitted_ns for p in patches_imu] == [p.end_ns for p in patches_imu]
    assert all(a.emitted_ns > b.emitted_ns for a, b in zip(patches_left, patches_imu, strict=False))


def test_a_patch_reports_the_mean_speed_of_its_frames() -> None:
    _, patches = _drive(30)
    assert patches[3].speed_mps == pytest.approx(SPEED)


def test_the_speed_gate_restarts_on_a_speed_step_and_not_on_small_wobble() -> None:
    v = [0.8, 0.82, 0.78, 0.8, 0.4, 0.41, np.nan, 0.39, 0.8]
    assert speed_restarts(v, 0.25).tolist() == [False, False, False, False, True, False, False, False, True]
    with pytest.raises(InputError, match="tolerance"):
        SpeedGate(0.0)
