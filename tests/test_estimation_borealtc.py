"""Real data: BorealTC asphalt then sandy loam (vendored excerpt), through the documented commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from groundmap.cli.main import main
from groundmap.errors import RecordingError
from groundmap.fusion.imu import vertical_dynamic_acceleration
from groundmap.io.borealtc import join_runs, read_borealtc_run
from groundmap.io.estimation import read_patch_table
from groundmap.io.folder import FolderRecording

DATA = Path(__file__).parent / "data" / "borealtc"


def test_a_borealtc_run_reads_with_gravity_in_the_accelerometer_and_no_quaternion() -> None:
    run = read_borealtc_run(DATA, "ASPHALT", 3)
    assert len(run.imu) == 3001 and run.imu.quat_wxyz is None
    assert np.mean(run.imu.accel_mps2[:, 2]) == pytest.approx(9.8, abs=0.05)
    az = vertical_dynamic_acceleration(run.imu.t_ns, run.imu.accel_mps2, gyro_radps=run.imu.gyro_radps)
    assert abs(az.mean()) < 0.05 and 0.5 < az.std() < 1.5


def test_joined_runs_are_end_to_end_on_one_clock_with_the_terrain_change_at_the_join() -> None:
    a, b = read_borealtc_run(DATA, "ASPHALT", 3), read_borealtc_run(DATA, "SANDY_LOAM", 8)
    j = join_runs([a, b])
    assert np.all(np.diff(j.imu.t_ns) > 0) and np.all(np.diff(j.wheel_t_ns) > 0)
    assert j.terrain_changes_ns() == [(a.duration_ns + 10_000_000, "ASPHALT", "SANDY_LOAM")]


def test_a_missing_run_names_the_file() -> None:
    with pytest.raises(RecordingError, match=r"imu_42\.csv"):
        read_borealtc_run(DATA, "ASPHALT", 42)


def test_the_documented_commands_detect_the_asphalt_to_sandy_loam_join(tmp_path: Path) -> None:
    rec, out = tmp_path / "rec", tmp_path / "out"
    assert main(["import-borealtc", str(DATA), "--run", "ASPHALT/3", "--run", "SANDY_LOAM/8", "--out", str(rec)]) == 0
    r = FolderRecording(rec)
    assert r.imu() is not None and r.odometry() is not None
    assert main(["vibration", str(rec), "--out", str(out), "--preset", "borealtc-husky", "-q"]) == 0
    doc = json.loads((out / "changes.json").read_text())
    assert doc["attitude"] == "imufusion AHRS"
    delay = doc["score"]["delays_s"][0]
    assert delay is not None and 0.0 <= delay <= 5.0
    cols = read_patch_table(out / "patches.parquet")
    assert np.isfinite(cols["accel_z_rms"]).mean() > 0.9 and np.isnan(cols["c1_mean"]).all()


def test_the_vibration_command_refuses_a_recording_without_odometry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from groundmap.io.folder import FolderWriter

    with FolderWriter(tmp_path / "rec") as w:
        for i in range(5):
            w.add_imu(i * 10_000_000, [0, 0, 0], [0, 0, 9.81])
    assert main(["vibration", str(tmp_path / "rec"), "--out", str(tmp_path / "o")]) == 1
    assert "no external odometry" in capsys.readouterr().err


def test_the_vibration_command_uses_the_imu_quaternion_and_finds_a_synthetic_roughness_step(tmp_path: Path) -> None:
    """Seeded synthetic run: 0.8 m/s, tilted IMU with its quaternion, vibration x4 from t = 20 s."""
    from scipy.spatial.transform import Rotation

    from groundmap.geometry import make_transform, quat_xyzw_to_wxyz
    from groundmap.io.folder import FolderWriter

    rng = np.random.default_rng(21)
    t_ns = np.arange(0, 40_000_000_000, 10_000_000, dtype=np.int64)
    az = rng.normal(0.0, 1.0, t_ns.size) * np.where(t_ns >= 20_000_000_000, 0.4, 0.1)
    rot = Rotation.from_euler("xyz", [5.0, -3.0, 40.0], degrees=True)
    f = rot.inv().apply(np.stack([0 * az, 0 * az, az + 9.81], axis=1))
    q = quat_xyzw_to_wxyz(np.tile(rot.as_quat(), (t_ns.size, 1)))
    with FolderWriter(tmp_path / "rec") as w:
        for k in range(t_ns.size):
            w.add_imu(int(t_ns[k]), [0.0, 0.0, 0.0], f[k], q[k])
        for k in range(0, t_ns.size, 10):
            w.add_odometry(int(t_ns[k]), make_transform(t=[0.8 * t_ns[k] * 1e-9, 0.0, 0.0]))
        (w.truth_dir / "changes.csv").write_text(
            "t_ns,x_m,y_m,from_material,to_material\n20000000000,16.0,0.0,grass,paved\n"
        )
    out = tmp_path / "out"
    # h 8 / reference 6 raises 2 false alarms here: 6 patches of this noise give too small a sigma
    assert main(["vibration", str(tmp_path / "rec"), "--out", str(out), "--preset", "textbook-cusum", "-q"]) == 0
    doc = json.loads((out / "changes.json").read_text())
    assert doc["attitude"] == "imu quaternion"
    assert doc["score"]["false_alarms"] == 0
    assert 0.0 <= doc["score"]["delays_s"][0] <= 1.5
    cols = read_patch_table(out / "patches.parquet")
    early = cols["end_ns"] < 19_000_000_000
    assert np.median(cols["accel_z_rms"][early]) == pytest.approx(0.1, rel=0.15)
