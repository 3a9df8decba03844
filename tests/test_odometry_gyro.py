"""The gyro as the odometry's rotation prior, the odometry's health measures and its fallback codes."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from groundmap.cli.main import app
from groundmap.errors import InputError
from groundmap.eval.score_run import evaluate_run
from groundmap.geometry import invert
from groundmap.odometry import OdometryConfig, StereoOdometry, SyntheticSequence
from groundmap.odometry.gyro import GyroConfig, GyroIssue, GyroPrior
from groundmap.odometry.health import Failure, FallbackReason, fallback_counts, reason_code
from groundmap.pipeline_config import PipelineConfig
from groundmap.rig import ImuMount, Rig
from groundmap.runner import run_recording


def _rate_samples(gyro: GyroPrior, w: np.ndarray, t0_ns: int, t1_ns: int, hz: float = 200.0) -> None:
    for t in np.arange(t0_ns, t1_ns + 1, int(1e9 / hz)):
        gyro.add(int(t), w)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(a.T @ b)[0])))


def test_a_constant_rate_integrates_to_its_rotation_in_the_left_camera_frame() -> None:
    # IMU z (up) is the camera's -y (a camera looking forward, x right, y down): a left turn about the IMU's z
    left_from_imu = np.eye(4)
    left_from_imu[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    gyro = GyroPrior(left_from_imu)
    w = np.array([0.0, 0.0, 0.5])
    _rate_samples(gyro, w, 0, 400_000_000)
    R, issue = gyro.rotation(100_000_000, 233_333_333)  # 0.1333 s between samples' stamps
    assert issue is GyroIssue.NONE and R is not None
    expected = left_from_imu[:3, :3] @ cv2.Rodrigues(w * 0.133333333)[0] @ left_from_imu[:3, :3].T
    assert _angle_deg(R, expected) < 1e-4
    # about the camera's -y axis by 0.0667 rad
    rotvec = cv2.Rodrigues(R)[0].ravel()
    np.testing.assert_allclose(rotvec, [0.0, -0.5 * 0.133333333, 0.0], atol=1e-7)


def test_gaps_and_saturation_refuse_the_prior_and_are_counted() -> None:
    gyro = GyroPrior(np.eye(4), GyroConfig(max_gap_s=0.02, saturation_radps=10.0))
    _rate_samples(gyro, np.array([0.1, 0.0, 0.0]), 0, 100_000_000)
    _rate_samples(gyro, np.array([0.1, 0.0, 0.0]), 150_000_000, 300_000_000)  # 50 ms without a sample
    assert gyro.rotation(20_000_000, 80_000_000)[1] is GyroIssue.NONE
    assert gyro.rotation(80_000_000, 160_000_000) == (None, GyroIssue.GAP)
    assert gyro.rotation(250_000_000, 400_000_000) == (None, GyroIssue.GAP)  # the IMU ends at 300 ms
    gyro.add(310_000_000, np.array([0.0, 10.0, 0.0]))
    _rate_samples(gyro, np.array([0.1, 0.0, 0.0]), 315_000_000, 400_000_000)
    assert gyro.rotation(300_000_000, 330_000_000) == (None, GyroIssue.SATURATED)
    assert gyro.counts[GyroIssue.GAP] == 2 and gyro.counts[GyroIssue.SATURATED] == 1 and gyro.n_used == 1


def test_repeated_disagreement_switches_the_prior_off() -> None:
    gyro = GyroPrior(np.eye(4), GyroConfig(max_disagreement_deg=0.5, max_disagreeing_frames=3))
    _rate_samples(gyro, np.zeros(3), 0, 1_000_000_000)
    assert gyro.check(0.1) is GyroIssue.NONE
    assert gyro.check(2.0) is GyroIssue.DISAGREES
    assert gyro.check(0.2) is GyroIssue.NONE  # not in a row: the count restarts
    assert [gyro.check(2.0) for _ in range(3)] == [GyroIssue.DISAGREES, GyroIssue.DISAGREES, GyroIssue.OFF]
    assert gyro.rotation(0, 100_000_000) == (None, GyroIssue.OFF)
    assert gyro.counts[GyroIssue.DISAGREES] == 4


def _sequence() -> SyntheticSequence:
    return SyntheticSequence.make(
        duration_s=6 / 7.5, rate_hz=7.5, width_px=320, height_px=240, focal_px=280.0, baseline_m=0.08, speed_mps=0.8
    )


def test_a_true_rotation_prior_seeds_the_odometry_and_its_error_is_reported() -> None:
    seq = _sequence()
    truth = seq.truth.interpolate(np.asarray([t for t, _, _ in seq.pairs()]))
    left_from_vehicle = invert(seq.vehicle_from_left)
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    plain = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    for k, (t, left, right) in enumerate(seq.pairs()):
        prior = None
        if k:
            prev_from_cur_left = left_from_vehicle @ invert(truth[k - 1]) @ truth[k] @ seq.vehicle_from_left
            prior = prev_from_cur_left[:3, :3]
        step = vo.update(t, left, right, rotation_prior_left=prior)
        plain.update(t, left, right)
        if k:
            assert step.status.value == "ok" and step.fallback is FallbackReason.NONE
            assert step.prior_error_deg < 0.05  # the measured rotation is the true one
            assert step.information is not None and step.information.shape == (6, 6)
            np.testing.assert_allclose(step.information, step.information.T, rtol=1e-9, atol=1e-6)
            assert np.linalg.eigvalsh(step.information)[0] > 0
            sig_rot_deg, sig_t_m = step.sigmas
            assert 0 < sig_rot_deg < 0.5 and 0 < sig_t_m < 0.05
    assert all(np.isnan(s.prior_error_deg) for s in plain.steps)
    drift = np.linalg.norm(vo.result().world_from_body[-1][:3, 3] - plain.result().world_from_body[-1][:3, 3])
    assert drift < 0.01  # a good prior seeds the same motion


def test_a_malformed_rotation_prior_is_refused() -> None:
    seq = _sequence()
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    pairs = list(seq.pairs())
    vo.update(*pairs[0])
    with pytest.raises(InputError, match=r"rotation_prior_left must be a \(3, 3\) rotation matrix"):
        vo.update(*pairs[1], rotation_prior_left=2 * np.eye(3))


def test_a_blank_frame_falls_back_with_a_code_and_no_information() -> None:
    seq = _sequence()
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left, OdometryConfig())
    pairs = list(seq.pairs())
    for p in pairs[:3]:
        vo.update(*p)
    t, left, right = pairs[3]
    step = vo.update(t, np.zeros_like(left), np.zeros_like(right))
    assert step.status.value == "predicted" and step.information is None
    assert step.fallback is not FallbackReason.NONE and step.fallback is reason_code(step.reason)
    assert fallback_counts(vo.steps) == {step.fallback.value: 1}


def test_a_blank_frame_with_a_gyro_prior_takes_its_rotation() -> None:
    seq = _sequence()
    vo = StereoOdometry(seq.rectification, seq.vehicle_from_left)
    pairs = list(seq.pairs())
    for p in pairs[:3]:
        vo.update(*p)
    t, left, right = pairs[3]
    prior = cv2.Rodrigues(np.array([0.0, 0.02, 0.0]))[0]  # the left camera turned 1.15 deg about its y axis
    step = vo.update(t, np.zeros_like(left), np.zeros_like(right), rotation_prior_left=prior)
    assert step.status.value == "predicted" and step.source.value == "gyro"
    left_motion = invert(seq.vehicle_from_left) @ step.previous_from_current @ seq.vehicle_from_left
    assert _angle_deg(left_motion[:3, :3], prior) < 1e-6


def test_failure_reasons_keep_their_text_and_carry_a_code() -> None:
    f = Failure(FallbackReason.NO_CONSENSUS, "RANSAC found no consensus")
    assert f == "RANSAC found no consensus" and reason_code(f) is FallbackReason.NO_CONSENSUS
    assert reason_code("") is FallbackReason.NONE and reason_code("something else") is FallbackReason.OTHER


def test_the_gyro_config_is_an_odometry_section_with_checked_values() -> None:
    cfg = PipelineConfig().updated({"odometry": {"gyro": {"prior": False}}}, "test")
    assert cfg.odometry.gyro.prior is False
    with pytest.raises(InputError, match=r"odometry\.gyro: max_gap_s must be > 0"):
        GyroConfig(max_gap_s=0.0)


def test_a_run_reports_fallbacks_gyro_use_and_eval_counts_them(sim_recording: Path, sim_run: Path) -> None:
    doc = json.loads((sim_run / "run.json").read_text())
    odo = doc["odometry"]
    assert odo["fallbacks"] == {} or sum(odo["fallbacks"].values()) == odo["predicted"] + odo["lost"]
    assert odo["gyro_prior_frames"] == odo["frames"] - 1  # the recording has an IMU: every step was seeded by it
    assert odo["median_gyro_prior_error_deg"] < 0.1
    assert odo["searched_again_frames"] == 0  # no weak consensus with the gyro's seeds on the rover
    assert 0 < odo["median_sigma_rotation_deg"] < 0.1
    assert "Visual odometry health" in (sim_run / "report.html").read_text()
    metrics = evaluate_run(sim_run, sim_recording, write=False)
    tr = metrics["trajectory"]
    assert tr["fallback_frames"] == odo["predicted"] + odo["lost"] and tr["fallbacks"] == odo["fallbacks"]
    assert tr["odometry_frames"] == odo["frames"] and "ate_rmse_m" in tr and "translation_error_pct" in tr


def test_eval_prints_the_fallbacks_by_reason(sim_recording: Path, sim_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "trajectory.tum").write_bytes((sim_run / "trajectory.tum").read_bytes())
    doc = json.loads((sim_run / "run.json").read_text())
    doc["odometry"].update(predicted=3, lost=1, fallbacks={"no_consensus": 3, "few_temporal_matches": 1})
    (run / "run.json").write_text(json.dumps(doc))
    res = CliRunner().invoke(app, ["eval", str(run), "--truth", str(sim_recording)], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "4 of" in res.output and "no_consensus: 3, few_temporal_matches: 1" in res.output


def test_a_misplaced_imu_is_said_as_gyro_disagreement(sim_recording: Path, tmp_path: Path) -> None:
    rig = Rig.load(sim_recording / "rig.yaml")
    assert rig.imu is not None
    turned = rig.imu.vehicle_from_imu.copy()
    turned[:3, :3] = turned[:3, :3] @ cv2.Rodrigues(np.array([0.0, 0.0, np.pi / 2]))[0]  # mounted 90 deg off
    rig.replace(imu=ImuMount(turned)).save(tmp_path / "rig.yaml")
    cfg = PipelineConfig().updated(
        {"odometry": {"gyro": {"max_disagreement_deg": 0.05, "max_disagreeing_frames": 3}}, "run": {"figures": False}},
        "test",
    )
    doc = run_recording(sim_recording, tmp_path / "out", rig_path=tmp_path / "rig.yaml", config=cfg, progress=False)
    codes = {r["code"]: r for r in doc["warning_records"]}
    assert "odometry.gyro_prior_off" in codes, sorted(codes)
    # three in a row: two said as disagreements, the third as the switch-off
    assert codes["odometry.gyro_disagrees"]["count"] == 2 and codes["odometry.gyro_prior_off"]["count"] == 1
    assert doc["odometry"]["gyro_prior_frames"] == 3  # seeded until it was switched off
