"""KITTI-style relative errors, absolute trajectory error with alignment, and TUM files."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundmap.errors import InputError, RecordingError
from groundmap.eval.trajectory import Alignment, absolute_trajectory_error, relative_errors, umeyama
from groundmap.geometry import Trajectory, make_transform
from groundmap.io.tum import format_tum, parse_tum, read_tum, write_tum


def straight(n: int = 101, step_m: float = 0.1, t0_ns: int = 1_750_000_000_000_000_000) -> Trajectory:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * step_m
    return Trajectory(t0_ns + np.arange(n, dtype=np.int64) * 100_000_000, T)


def test_identical_trajectories_have_zero_error() -> None:
    gt = straight()
    r = relative_errors(gt, gt)
    assert r.translation_pct == pytest.approx(0.0, abs=1e-9)
    assert r.rotation_deg_per_m == pytest.approx(0.0, abs=1e-9)
    assert sorted(r.per_length) == [2.0, 4.0, 6.0, 8.0, 10.0]


def test_a_one_percent_scale_error_reads_as_one_percent_translation_error() -> None:
    gt = straight()
    est_T = gt.world_from_body.copy()
    est_T[:, :3, 3] *= 1.01
    r = relative_errors(gt, Trajectory(gt.t_ns, est_T))
    # KITTI divides by the nominal length L; the pair spans the first frame at >= L, so slightly more
    assert r.translation_pct == pytest.approx(1.0, rel=0.01)
    assert r.n_pairs == sum(n for *_, n in r.per_length.values())
    assert r.per_length[10.0][2] == 1  # only the first frame starts a full 10 m sub-sequence


def test_a_steady_heading_drift_reads_as_its_rate_in_degrees_per_metre() -> None:
    gt = straight(step_m=0.1)
    est_T = gt.world_from_body.copy()
    drift_deg_per_m = 0.02
    yaw = np.radians(drift_deg_per_m * np.arange(len(gt)) * 0.1)
    est_T[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    r = relative_errors(gt, Trajectory(gt.t_ns, est_T), lengths_m=(2.0, 5.0))
    assert r.rotation_deg_per_m == pytest.approx(drift_deg_per_m, rel=0.02)


def test_the_estimate_is_associated_by_stamp_and_its_world_may_differ() -> None:
    gt = straight()
    offset = make_transform(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [5.0, -2.0, 1.0])
    est = Trajectory(gt.t_ns[::2] + 1, offset @ gt.world_from_body[::2])  # every other frame, 1 ns late
    r = relative_errors(gt, est, lengths_m=(2.0, 4.0))
    assert r.translation_pct < 1e-6 and r.rotation_deg_per_m < 1e-9


def test_relative_errors_refuse_paths_shorter_than_every_length_and_bad_parameters() -> None:
    gt = straight(n=11)
    with pytest.raises(InputError, match="shorter than every"):
        relative_errors(gt, gt, lengths_m=(2.0, 4.0))
    with pytest.raises(InputError, match="lengths_m"):
        relative_errors(gt, gt, lengths_m=(0.0,))
    with pytest.raises(InputError, match="step_frames"):
        relative_errors(gt, gt, step_frames=0)
    later = Trajectory(gt.t_ns + 10**12, gt.world_from_body)
    with pytest.raises(InputError, match="overlap"):
        relative_errors(gt, later)


def test_absolute_error_aligns_a_moved_copy_to_zero_and_sim3_recovers_the_scale() -> None:
    gt = Trajectory(straight().t_ns, straight().world_from_body.copy())
    gt.world_from_body[:, 1, 3] = np.sin(np.arange(len(gt)) * 0.1)  # not a straight line: rotation is observable
    offset = make_transform(Rotation.from_euler("xyz", [3, -5, 40], degrees=True).as_matrix(), [1.0, 2.0, 3.0])
    moved = Trajectory(gt.t_ns, offset @ gt.world_from_body)
    assert absolute_trajectory_error(gt, moved, Alignment.NONE).rmse_m > 1.0
    assert absolute_trajectory_error(gt, moved, "se3").rmse_m < 1e-9
    scaled_T = moved.world_from_body.copy()
    scaled_T[:, :3, 3] *= 0.5
    a = absolute_trajectory_error(gt, Trajectory(gt.t_ns, scaled_T), Alignment.SIM3)
    assert a.rmse_m < 1e-9 and a.scale == pytest.approx(2.0)
    with pytest.raises(InputError, match="umeyama"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))


def test_tum_files_round_trip_nanosecond_stamps_and_poses(tmp_path) -> None:
    rng = np.random.default_rng(0)
    n = 20
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=1).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3))
    t = 1_750_000_000_123_456_789 + np.cumsum(rng.integers(1, 10**8, n))
    traj = Trajectory(t, T)
    path = write_tum(tmp_path / "sub" / "est.tum", traj)
    back = read_tum(path)
    assert np.array_equal(back.t_ns, traj.t_ns)
    assert np.allclose(back.world_from_body, traj.world_from_body, atol=1e-8)
    first = path.read_text().splitlines()[1].split()
    assert len(first) == 8 and first[0] == f"{t[0] // 10**9}.{t[0] % 10**9:09d}"
    assert not list((tmp_path / "sub").glob("*.part"))


def test_tum_parsing_accepts_evo_style_text_and_reports_bad_lines() -> None:
    text = "# comment\n1.5 0 0 0 0 0 0 1\n2.25e0 1 0 0 0 0 0.7071068 0.7071068\n"
    traj = parse_tum(text)
    assert traj.t_ns.tolist() == [1_500_000_000, 2_250_000_000]
    assert np.allclose(
        traj.world_from_body[1][:3, :3], Rotation.from_euler("z", 90, degrees=True).as_matrix(), atol=1e-6
    )
    with pytest.raises(RecordingError, match="line 2: expected 8"):
        parse_tum("# x\n1.0 0 0 0 0 0 1\n")
    with pytest.raises(RecordingError, match="not a number"):
        parse_tum("1.0 a 0 0 0 0 0 1\n")
    with pytest.raises(RecordingError, match="no poses"):
        parse_tum("# only a header\n")
    assert format_tum(traj).startswith("# timestamp tx ty tz qx qy qz qw\n")


def test_reading_a_missing_tum_file_names_it(tmp_path) -> None:
    with pytest.raises(RecordingError, match="does not exist"):
        read_tum(tmp_path / "nope.tum")
