from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from groundmap.cli.main import main
from groundmap.errors import OutputError, RecordingError, StampError
from groundmap.io import FolderWriter, open_recording
from groundmap.types import ImuSample, Sensor, StereoPair, ThermalFrame, VisNirLine

PERIOD_STEREO = 133_333_333
PERIOD_IMU = 7_812_500


def write_recording(path: Path, rig, n_frames: int = 6, *, with_quat: bool = True) -> dict:
    rng = np.random.default_rng(1)
    truth: dict = {"left": [], "thermal": [], "visnir": [], "imu_accel": []}
    wl = rig.visnir.wavelengths_nm
    with FolderWriter(path, rig, nominal_rates_hz={"left": 7.5, "right": 7.5, "imu": 128.0}) as w:
        t0 = 1_700_000_000_000_000_000
        for i in range(n_frames):
            left = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
            right = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
            w.add_stereo(t0 + i * PERIOD_STEREO, left, right)
            truth["left"].append(left)
        for i in range(2 * n_frames):
            counts = rng.integers(900, 1500, (120, 160), dtype=np.uint16)
            w.add_thermal(t0 + i * PERIOD_STEREO // 2 + 10_000, counts)
            truth["thermal"].append(counts)
        for i in range(3 * n_frames):
            refl = rng.random((64, wl.size))
            w.add_visnir(t0 + i * PERIOD_IMU + 5_000, refl, wl)
            truth["visnir"].append(refl)
        for i in range(16 * n_frames):
            a = rng.normal(size=3) + np.array([0.0, 0.0, 9.81])
            w.add_imu(t0 + i * PERIOD_IMU, rng.normal(size=3) * 0.01, a, [1.0, 0, 0, 0] if with_quat else None)
            truth["imu_accel"].append(a)
        w.add_odometry(t0, np.eye(4))
        w.add_odometry(t0 + 10**9, np.eye(4))
    return truth


def test_recording_round_trips_every_stream(rig, tmp_path):
    rec_path = tmp_path / "rec"
    truth = write_recording(rec_path, rig)
    rec = open_recording(rec_path)
    assert rec.sensors == {Sensor.STEREO, Sensor.THERMAL, Sensor.VISNIR, Sensor.IMU, Sensor.ODOMETRY}
    pairs = list(rec.stereo_pairs())
    assert len(pairs) == 6
    assert np.array_equal(pairs[3].left.load(), truth["left"][3])
    frames = list(rec.thermal_frames())
    assert frames[5].counts.load().dtype == np.uint16
    assert np.array_equal(frames[5].counts.load(), truth["thermal"][5])
    lines = list(rec.visnir_lines())
    assert lines[7].reflectance.shape == (64, 16)
    assert np.allclose(lines[7].reflectance, truth["visnir"][7], atol=0.5e-4 + 1e-7)
    imu = rec.imu()
    assert imu is not None and imu.quat_wxyz is not None
    assert np.allclose(imu.accel_mps2, truth["imu_accel"], atol=1e-6)
    assert rec.odometry() is not None
    assert rec.rig is not None and rec.rig.to_dict() == rig.to_dict()


def test_messages_are_time_ordered_on_the_common_clock(rig, tmp_path):
    write_recording(tmp_path / "rec", rig)
    rec = open_recording(tmp_path / "rec")
    msgs = list(rec.messages())
    stamps = [m.t_ns for m in msgs]
    assert stamps == sorted(stamps)
    kinds = {type(m) for m in msgs}
    assert {StereoPair, ThermalFrame, VisNirLine, ImuSample} <= kinds
    # Clock offsets of the rig are applied: the first thermal message is shifted by its offset.
    raw = rec.streams["thermal"].t_ns[0]
    first_thermal = next(m for m in msgs if isinstance(m, ThermalFrame))
    assert first_thermal.t_ns == raw + rig.clock_offset_ns("thermal")


def test_messages_can_be_limited_to_some_sensors(rig, tmp_path):
    write_recording(tmp_path / "rec", rig)
    rec = open_recording(tmp_path / "rec")
    assert {type(m) for m in rec.messages([Sensor.IMU])} == {ImuSample}


def test_imu_without_quaternion_reads_as_none(rig, tmp_path):
    write_recording(tmp_path / "rec", rig, with_quat=False)
    imu = open_recording(tmp_path / "rec").imu()
    assert imu is not None and imu.quat_wxyz is None and imu.accel_mps2.shape == (96, 3)


def test_writer_refuses_to_overwrite_and_leaves_no_partial_folder_on_error(rig, tmp_path):
    write_recording(tmp_path / "rec", rig, n_frames=1)
    with pytest.raises(OutputError, match="holds an earlier recording; pass --overwrite"):
        FolderWriter(tmp_path / "rec", rig)
    with pytest.raises(RuntimeError), FolderWriter(tmp_path / "other", rig) as w:
        w.add_imu(0, [0, 0, 0], [0, 0, 9.81])
        raise RuntimeError("interrupted")
    assert not (tmp_path / "other").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]  # no staging folder left


def _euroc(tmp_path: Path) -> Path:
    """A tiny real-layout EuRoC folder: mav0/cam0, cam1 (gray PNG), imu0, each with sensor.yaml."""
    root = tmp_path / "MH_tiny" / "mav0"
    rng = np.random.default_rng(2)
    for cam in ("cam0", "cam1"):
        (root / cam / "data").mkdir(parents=True)
        rows = ["#timestamp [ns],filename"]
        for i in range(4):
            t = 1403636579763555584 + i * 50_000_000
            cv2.imwrite(str(root / cam / "data" / f"{t}.png"), rng.integers(0, 255, (48, 64), dtype=np.uint8))
            rows.append(f"{t},{t}.png")
        (root / cam / "data.csv").write_text("\n".join(rows) + "\n")
        y_m = 0.0 if cam == "cam0" else 0.11  # cam1 11 cm to the side, as on EuRoC's VI-sensor
        (root / cam / "sensor.yaml").write_text(
            "sensor_type: camera\ncomment: VI-Sensor cam0 (MT9M034)\nT_BS:\n  cols: 4\n  rows: 4\n"
            f"  data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, {y_m}, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]\n"
            "rate_hz: 20\nresolution: [752, 480]\ncamera_model: pinhole\n"
            "intrinsics: [458.654, 457.296, 367.215, 248.375]\ndistortion_model: radial-tangential\n"
            "distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]\n"
        )
    (root / "imu0").mkdir()
    rows = [
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
        "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
    ]
    for i in range(40):
        t = 1403636579758555392 + i * 5_000_000
        rows.append(
            f"{t},-0.099134701513277898,0.14730578886832138,0.02722713633111154,"
            "8.1476917083333333,-0.37592158333333331,-2.4026292499999999"
        )
    (root / "imu0" / "data.csv").write_text("\n".join(rows) + "\n")
    (root / "imu0" / "sensor.yaml").write_text("sensor_type: imu\nrate_hz: 200\n")
    return root.parent


def test_euroc_layout_reads_as_it_is(tmp_path):
    rec = open_recording(_euroc(tmp_path))
    # The rig comes from cam0/cam1 sensor.yaml (tests/test_rig_from_data.py checks its values).
    assert rec.rig is not None and rec.rig.stereo is not None and rec.rig.imu is None
    assert rec.rig.stereo.baseline_m == pytest.approx(0.11)
    pairs = list(rec.stereo_pairs())
    assert len(pairs) == 4
    assert pairs[0].left.load().shape == (48, 64)
    imu = rec.imu()
    assert imu is not None and len(imu) == 40 and imu.quat_wxyz is None
    assert imu.accel_mps2[0, 0] == pytest.approx(8.1476917083333333)
    rates = {s.name: (s.rate_hz, s.nominal_rate_hz) for s in rec.summary()}
    assert rates["imu"][0] == pytest.approx(200.0) and rates["imu"][1] == 200.0
    assert rates["left"][0] == pytest.approx(20.0)


# ------------------------------------------------------------------ bad input
def test_missing_recording_folder_is_a_recording_error(tmp_path):
    with pytest.raises(RecordingError, match="does not exist"):
        open_recording(tmp_path / "missing")


def test_folder_without_streams_says_what_is_expected(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match="no sensor streams"):
        open_recording(tmp_path / "empty")


def test_stream_folder_without_data_csv_names_the_folder(tmp_path):
    (tmp_path / "r" / "imu0").mkdir(parents=True)
    with pytest.raises(RecordingError, match=r"imu0: stream folder has no data.csv"):
        open_recording(tmp_path / "r")


def test_malformed_csv_names_file_and_line(tmp_path):
    root = _euroc(tmp_path)
    csv = root / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines[5] = "1403636579783555392,0.1,abc,0.2,1,2,3"
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match=r"imu0/data.csv: line 6: malformed numeric values"):
        open_recording(root)
    lines[5] = "14036365797835x,0.1,0.1,0.2,1,2,3"
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match=r"data.csv: line 6: timestamp"):
        open_recording(root)
    lines[5] = "1403636579783555392,0.1"
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match=r"line 6: expected at least 7"):
        open_recording(root)


@pytest.mark.parametrize(("kind", "match"), [("reorder", "non-monotonic"), ("duplicate", "duplicate")])
def test_bad_stamps_are_refused_by_strict_open_and_reported_by_lenient_open(tmp_path, kind, match):
    root = _euroc(tmp_path)
    csv = root / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    if kind == "reorder":
        lines[10], lines[11] = lines[11], lines[10]
    else:
        lines[11] = lines[10]
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(StampError, match=match) as info:
        open_recording(root)
    assert "imu0/data.csv" in str(info.value)
    rec = open_recording(root, strict=False)
    assert any(i.kind.value == match and i.stream == "imu" for i in rec.issues)


def test_gap_in_stamps_is_a_warning_not_an_error(tmp_path):
    root = _euroc(tmp_path)
    csv = root / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    del lines[10:20]
    csv.write_text("\n".join(lines) + "\n")
    rec = open_recording(root)
    gaps = [i for i in rec.issues if i.kind.value == "gap"]
    assert len(gaps) == 1 and not gaps[0].is_error and "11.0 periods" in gaps[0].detail


def test_truncated_and_corrupt_images_name_the_file(tmp_path):
    root = _euroc(tmp_path)
    files = sorted((root / "mav0" / "cam0" / "data").glob("*.png"))
    data = files[1].read_bytes()
    files[1].write_bytes(data[: len(data) // 2])
    files[2].write_bytes(b"not a png at all")
    files[3].unlink()
    pairs = list(open_recording(root).stereo_pairs())
    with pytest.raises(
        RecordingError,
        match=rf"{files[1].name}: PNG file is (truncated|corrupt)|"
        rf"{files[1].name}: image file is corrupt",
    ):
        pairs[1].left.load()
    with pytest.raises(RecordingError, match=rf"{files[2].name}: image file is corrupt"):
        pairs[2].left.load()
    with pytest.raises(RecordingError, match=rf"{files[3].name}: image file is missing"):
        pairs[3].left.load()


def test_truncated_visnir_cube_is_detected(rig, tmp_path):
    write_recording(tmp_path / "rec", rig, n_frames=2)
    bil = tmp_path / "rec" / "visnir0" / "cube.bil"
    bil.write_bytes(bil.read_bytes()[:100])
    rec = open_recording(tmp_path / "rec")
    with pytest.raises(RecordingError, match="truncated"):
        list(rec.visnir_lines())


def test_invalid_rig_in_recording_is_reported_with_its_path(rig, tmp_path):
    write_recording(tmp_path / "rec", rig, n_frames=1)
    (tmp_path / "rec" / "rig.yaml").write_text("groundmap_rig: 1\nvehicle_from_left: [[2,0,0,0]]\n")
    from groundmap.errors import RigError

    with pytest.raises(RigError, match=r"rig.yaml: vehicle_from_left: expected shape"):
        open_recording(tmp_path / "rec")


# ------------------------------------------------------------------ CLI
def test_info_prints_a_table_of_streams(rig, tmp_path, capsys):
    write_recording(tmp_path / "rec", rig)
    assert main(["info", str(tmp_path / "rec")]) == 0
    out = capsys.readouterr().out
    assert "cam0" in out and "imu0" in out and "visnir0" in out and "stereo pairs: 6" in out


def test_info_json_reports_rates_and_problems(tmp_path, capsys):
    root = _euroc(tmp_path)
    csv = root / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines[11] = lines[10]
    csv.write_text("\n".join(lines) + "\n")
    assert main(["info", str(root), "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    imu = next(s for s in doc["streams"] if s["name"] == "imu")
    assert imu["count"] == 40 and imu["nominal_rate_hz"] == 200.0
    assert imu["issues"][0]["kind"] == "duplicate" and not doc["ok"]


def test_cli_errors_are_one_line_without_traceback(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "groundmap.cli.main", "info", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0
    assert "does not exist" in proc.stderr and "Traceback" not in proc.stderr


def test_installed_console_script_reports_version_and_help():
    exe = Path(sys.executable).with_name("groundmap")
    if not exe.exists():
        pytest.skip("console script not installed next to this interpreter")
    v = subprocess.run([str(exe), "--version"], capture_output=True, text=True, check=True).stdout
    from groundmap import __version__

    assert v.startswith(f"groundmap {__version__}") and "native core ABI" in v
    h = subprocess.run([str(exe), "--help"], capture_output=True, text=True, check=True).stdout
    assert "info" in h


def _imu_csv(rec: Path) -> Path:
    return rec / "imu0" / "data.csv"


def test_an_imu_file_with_a_column_missing_or_a_quaternion_on_some_rows_is_refused(rig, tmp_path):
    """A missing column shifted gyro into accel and dropped coverage, with only 'IMU gives no orientation'."""
    write_recording(tmp_path / "rec", rig)
    csv = _imu_csv(tmp_path / "rec")
    lines = csv.read_text().splitlines()
    good = [ln for ln in lines if not ln.startswith("#")]
    csv.write_text("\n".join([lines[0], *(",".join(ln.split(",")[:-1]) for ln in good)]) + "\n")  # 10 columns
    with pytest.raises(RecordingError, match=r"data.csv: IMU rows have 10 columns; every row must have 7 .* or 11"):
        open_recording(tmp_path / "rec")
    half = [ln if i % 2 else ",".join(ln.split(",")[:7]) for i, ln in enumerate(good)]  # quaternion on half
    csv.write_text("\n".join([lines[0], *half]) + "\n")
    with pytest.raises(RecordingError, match=r"IMU rows have 7, 11 columns"):
        open_recording(tmp_path / "rec")


def test_imu_accelerations_in_g_are_refused_with_the_unit_named(rig, tmp_path):
    write_recording(tmp_path / "rec", rig)
    csv = _imu_csv(tmp_path / "rec")
    lines = csv.read_text().splitlines()
    out = [lines[0]]
    for ln in lines[1:]:
        c = ln.split(",")
        c[4:7] = [f"{float(v) / 9.81:.6g}" for v in c[4:7]]
        out.append(",".join(c))
    csv.write_text("\n".join(out) + "\n")
    with pytest.raises(RecordingError, match=r"median magnitude of 0.99\d* m/s\^2 .* looks like it is in g"):
        open_recording(tmp_path / "rec")
    assert main(["info", str(tmp_path / "rec")]) != 0  # one clean line, no traceback
