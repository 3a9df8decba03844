"""Plausibility at every reader (issue 16): what a reader would misread is refused in one line naming the file
(and line, 1-based, as an editor numbers it), what it can drop is dropped and counted, and ``info --check``
opens every image and header to say what ``run`` would stop on or skip."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from groundmap.cli.main import main
from groundmap.errors import RecordingError, StampError
from groundmap.io import FolderWriter, open_recording
from groundmap.io.bag import BagRecording
from groundmap.io.base import ImuLimits, StampIssueKind
from groundmap.io.folder import FolderRecording
from groundmap.io.images import read_image
from test_bag import T0, BagBuilder
from test_recording import write_recording

RANGE = "beyond the sensor range (|accel| > 156.9 m/s^2 or |gyro| > 34.91 rad/s on an axis)"


def _imu_recording(path: Path, accel: np.ndarray, *, odometry: bool = False) -> Path:
    """IMU only (t = 1 ms steps from 1 s), gyro zero; optionally a standing external odometry."""
    with FolderWriter(path, None, nominal_rates_hz={"imu": 1000.0}) as w:
        for i, a in enumerate(accel):
            w.add_imu(10**9 + i * 10**6, [0.0, 0.0, 0.0], a)
        if odometry:
            for i in range(0, len(accel), 10):
                T = np.eye(4)
                T[0, 3] = 0.001 * i
                w.add_odometry(10**9 + i * 10**6, T)
    return path


def _gravity(n: int) -> np.ndarray:
    return np.tile([0.0, 0.0, 9.81], (n, 1))


def _one_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str]:
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return rc, err[0]


# ---------------------------------------------------------------------- IMU
def test_one_huge_imu_sample_is_rejected_as_an_outlier_and_counted(tmp_path):
    """One sample of 1e30 gave vibration_rms 1.07e29; now it is dropped, and said once with its line."""
    a = _gravity(50)
    a[9, 2] = 1e30  # data row 10: line 11 of data.csv (the header is line 1)
    rec = open_recording(_imu_recording(tmp_path / "rec", a))
    imu = rec.imu()
    assert imu is not None and len(imu) == 49 and np.abs(imu.accel_mps2).max() < 10.0
    [issue] = [i for i in rec.issues if i.kind is StampIssueKind.OUTLIER]
    assert str(issue) == f"imu: outlier at line 11: 1 of 50 IMU sample(s) {RANGE} rejected as outliers"
    assert issue.count == 1


def test_the_sensor_range_is_configurable(tmp_path):
    a = _gravity(50)
    a[20, 0] = 60.0  # 6 g: inside the default 16 g, outside a 4 g sensor
    path = _imu_recording(tmp_path / "rec", a)
    assert len(FolderRecording(path).imu()) == 50
    rec = FolderRecording(path, imu_limits=ImuLimits(accel_mps2=4 * 9.80665))
    assert len(rec.imu()) == 49
    assert [i.index for i in rec.issues if i.kind is StampIssueKind.OUTLIER] == [22]


def test_many_samples_beyond_the_range_are_a_unit_error_not_outliers(tmp_path, capsys):
    a = _gravity(50)
    a[:, 2] = 9.81 * 1000  # mm/s^2 or mg read as m/s^2
    path = _imu_recording(tmp_path / "rec", a)
    rc, line = _one_line(capsys, ["info", str(path)])
    assert (rc, line) == (
        1,
        f"groundmap: error: {path}/imu0/data.csv: 50 of 50 IMU samples are {RANGE}, first at line 2: too many for "
        "outliers; check the units (gyro rad/s, accel m/s^2) and the column order",
    )


def test_accelerations_in_g_are_one_line_and_exit_1(tmp_path, capsys):
    path = _imu_recording(tmp_path / "rec", _gravity(20) / 9.81)
    rc, line = _one_line(capsys, ["info", str(path)])
    assert (rc, line) == (
        1,
        f"groundmap: error: {path}/imu0/data.csv: IMU accelerations have a median magnitude of 1 m/s^2 over 20 "
        "samples, where gravity alone gives 9.81 (the accelerometer looks like it is in g: groundmap needs m/s^2); "
        "check the unit and the column order (t_ns, gyro xyz, accel xyz)",
    )


def test_an_imu_column_missing_is_one_line_and_exit_1(tmp_path, capsys):
    path = _imu_recording(tmp_path / "rec", _gravity(20))
    csv = path / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join([lines[0], *(",".join(ln.split(",")[:-1]) for ln in lines[1:])]) + "\n")
    rc, line = _one_line(capsys, ["info", str(path)])
    assert (rc, line) == (
        1,
        f"groundmap: error: {csv}: line 2: expected at least 7 comma-separated values, got 6",
    )


def test_a_quaternion_on_some_rows_only_is_one_line_and_exit_1(tmp_path, capsys):
    path = _imu_recording(tmp_path / "rec", _gravity(20))
    csv = path / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join([lines[0], *(ln + (",1,0,0,0" if i % 2 else "") for i, ln in enumerate(lines[1:]))]))
    rc, line = _one_line(capsys, ["info", str(path)])
    assert (rc, line) == (
        1,
        f"groundmap: error: {csv}: IMU rows have 7, 11 columns; every row must have 7 (t_ns, gyro xyz rad/s, "
        "accel xyz m/s^2) or 11 (and the orientation quaternion w, x, y, z)",
    )


def _bag_imu(b: BagBuilder, t_ns: int, accel: tuple[float, float, float], quat: bool) -> None:
    T = b.ts.types
    v = T["geometry_msgs/msg/Vector3"]
    cov = np.zeros(9)
    cov[0] = 0.0 if quat else -1.0
    b.add(
        "/imu/data",
        "sensor_msgs/msg/Imu",
        t_ns,
        T["sensor_msgs/msg/Imu"](
            header=b.header(t_ns),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=cov,
            angular_velocity=v(x=0.0, y=0.0, z=0.0),
            angular_velocity_covariance=cov,
            linear_acceleration=v(x=accel[0], y=accel[1], z=accel[2]),
            linear_acceleration_covariance=cov,
        ),
    )


def test_bag_imu_readers_make_the_same_checks(tmp_path, capsys):
    b = BagBuilder(tmp_path / "out.bag")
    for i in range(30):
        _bag_imu(b, T0 + i * 10**6, (1e30 if i == 4 else 0.0, 0.0, 9.81), quat=i < 15)
    rec = BagRecording(b.close())
    assert len(rec.imu()) == 29 and rec.imu().quat_wxyz is None
    said = [str(i) for i in rec.issues]
    assert f"imu: outlier at message 5: topic /imu/data: 1 of 30 IMU sample(s) {RANGE} rejected as outliers" in said
    assert "imu: skipped: topic /imu/data: only 15 of 30 samples carry an orientation; orientations dropped" in said
    b = BagBuilder(tmp_path / "g.bag")
    for i in range(30):
        _bag_imu(b, T0 + i * 10**6, (0.0, 0.0, 1.0), quat=False)
    path = b.close()
    rc, line = _one_line(capsys, ["info", str(path)])
    assert (rc, line) == (
        1,
        f"groundmap: error: {path}: topic /imu/data: IMU accelerations have a median magnitude of 1 m/s^2 over 30 "
        "samples, where gravity alone gives 9.81 (the accelerometer looks like it is in g: groundmap needs m/s^2); "
        "check the unit and the column order (t_ns, gyro xyz, accel xyz)",
    )


# ---------------------------------------------------------------------- lost data
@pytest.fixture
def rec23(rig, tmp_path) -> Path:
    write_recording(tmp_path / "rec", rig, n_frames=23)
    return tmp_path / "rec"


def _issues(path: Path) -> dict[str, list[dict]]:
    doc = json.loads(_stdout(["info", str(path), "--json"]))
    return {s["name"]: s["issues"] for s in doc["streams"]}


def _stdout(argv: list[str]) -> str:
    from typer.testing import CliRunner

    from groundmap.cli.main import app

    r = CliRunner().invoke(app, argv)
    return r.stdout


def test_a_cut_cam0_csv_reports_the_images_it_loses(rec23, capsys):
    """cam0/data.csv cut to 11 rows: 12 left images were never read and 12 right images never paired."""
    csv = rec23 / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:12]) + "\n")  # header + 11 rows
    first_lost = lines[12].split(",")[1]
    rec = open_recording(rec23)
    said = [str(i) for i in rec.issues]
    assert (
        f"left: unlisted: cam0/data/ holds 12 file(s) that cam0/data.csv does not list; they are not read (first: "
        f"{first_lost})" in said
    )
    assert (
        "right: unpaired at line 13: 12 of 23 right images have no left image within 5.0 ms and are not used "
        f"(first: {first_lost.removesuffix('.png')} ns)" in said
    )
    assert main(["info", str(rec23)]) == 0  # warnings, not errors
    assert said[0] in capsys.readouterr().out.splitlines()
    issues = _issues(rec23)
    assert [(i["kind"], i["count"]) for i in issues["left"]] == [("unlisted", 12)]
    assert [(i["kind"], i["row"], i["unit"], i["count"]) for i in issues["right"]] == [("unpaired", 13, "line", 12)]


def test_a_header_only_cam0_csv_beside_full_cam1_is_one_clear_line(rec23, capsys):
    csv = rec23 / "cam0" / "data.csv"
    csv.write_text(csv.read_text().splitlines()[0] + "\n")
    rc, line = _one_line(capsys, ["info", str(rec23)])
    assert (rc, line) == (
        1,
        f"groundmap: error: {csv}: lists no images while cam1/data.csv lists 23: without left images there is no "
        "stereo (restore cam0/data.csv: one 't_ns,filename' row per image in cam0/data/)",
    )
    csv.write_text("")
    assert _one_line(capsys, ["info", str(rec23)])[0] == 1


def test_stamp_problems_name_the_line_of_data_csv(rig, tmp_path):
    write_recording(tmp_path / "rec", rig)
    csv = tmp_path / "rec" / "thermal0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines[3] = lines[2]  # data rows 2 and 3 (lines 3 and 4) the same
    csv.write_text("\n".join(lines) + "\n")
    stamp = lines[2].split(",")[0]
    with pytest.raises(StampError) as info:
        open_recording(tmp_path / "rec")
    assert str(info.value) == f"{csv}: duplicate stamp at line 4: stamp {stamp} ns repeated"


# ---------------------------------------------------------------------- info --check
def test_info_check_opens_every_image_and_says_what_run_would_skip(rec23, capsys):
    right = sorted((rec23 / "cam1" / "data").iterdir())[3]
    right.write_bytes(b"garbage")
    thermal = sorted((rec23 / "thermal0" / "data").iterdir())
    for f in thermal[:3]:
        cv2.imwrite(str(f), np.zeros((120, 160), np.uint8))  # an 8-bit preview, not radiometric counts
    assert main(["info", str(rec23)]) == 0
    assert "run would" not in capsys.readouterr().out  # without --check no image is opened
    assert main(["info", str(rec23), "--check"]) == 0  # skips only: run would finish
    out = capsys.readouterr().out.splitlines()
    assert f"run would skip: stereo: {right}: image file is corrupt or not an image OpenCV can decode" in out
    assert (
        f"run would skip: thermal: {thermal[0]}: thermal image is uint8 with shape (120, 160); the rig's "
        "radiometric model needs one-channel 16-bit counts (uint16) (3 in all)" in out
    )
    doc = json.loads(_stdout(["info", str(rec23), "--check", "--json"]))
    assert [(c["severity"], c["stream"], c["count"]) for c in doc["check"]] == [
        ("skip", "stereo", 1),
        ("skip", "thermal", 3),
    ]
    assert doc["ok"] is True


def test_info_check_exits_1_on_what_run_would_stop_on(rec23, capsys):
    rig = yaml.safe_load((rec23 / "rig.yaml").read_text())
    rig["stereo"]["left"]["width_px"] = rig["stereo"]["right"]["width_px"] = 640
    (rec23 / "rig.yaml").write_text(yaml.safe_dump(rig))
    assert main(["info", str(rec23), "--check"]) == 1
    first = sorted((rec23 / "cam0" / "data").iterdir())[0]
    assert (
        f"run would stop: stereo: {first}: image is 320x240 px, the rig's stereo cameras 640x240; is this the "
        "recording's rig? (46 in all)" in capsys.readouterr().out.splitlines()
    )


def test_info_check_exits_1_on_a_vis_nir_header_run_would_stop_on(rec23, capsys):
    hdr = rec23 / "visnir0" / "cube.hdr"
    text = hdr.read_text()
    start = text.index("wavelength =")
    hdr.write_text(text[:start] + text[text.index("}", start) + 1 :])
    assert main(["info", str(rec23), "--check"]) == 1
    assert (
        f"run would stop: visnir: {hdr}: ENVI header has no 'wavelength' list; VIS-NIR bands need wavelengths in nm"
        in capsys.readouterr().out.splitlines()
    )
    assert main(["info", str(rec23)]) == 0  # what info without --check cannot see


# ---------------------------------------------------------------------- third-party noise
def _png_with_chunk(kind: bytes, data: bytes, good_crc: bool) -> bytes:
    ok, buf = cv2.imencode(".png", np.arange(64, dtype=np.uint8).reshape(8, 8))
    assert ok
    b = buf.tobytes()
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF if good_crc else 0
    chunk = struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)
    return b[:33] + chunk + b[33:]  # after the signature and IHDR


@pytest.mark.parametrize(
    ("kind", "data", "good_crc"),
    [(b"iCCP", b"ICC\x00\x00" + zlib.compress(b"x" * 200), True), (b"tEXt", b"Comment\x00hello", False)],
)
def test_libpng_warnings_about_metadata_do_not_reach_the_terminal(tmp_path, capfd, kind, data, good_crc):
    """libpng printed 'libpng warning: iCCP: too short' / 'tEXt: CRC error' to stderr from inside OpenCV."""
    path = tmp_path / "x.png"
    path.write_bytes(_png_with_chunk(kind, data, good_crc))
    raw = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED)
    assert "libpng warning" in capfd.readouterr().err  # the noise is real
    img = read_image(path)
    assert capfd.readouterr().err == ""
    assert np.array_equal(img, raw)


def test_a_damaged_png_is_our_one_line_not_libpngs(tmp_path, capfd):
    """A flipped byte in the pixel data made libpng print 'libpng error: bad adaptive filter value' raw."""
    ok, buf = cv2.imencode(".png", np.random.default_rng(1).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    assert ok
    b = bytearray(buf.tobytes())
    idat = b.index(b"IDAT")
    b[idat + 40] ^= 0xFF
    path = tmp_path / "x.png"
    path.write_bytes(bytes(b))
    cv2.imdecode(np.frombuffer(bytes(b), np.uint8), cv2.IMREAD_UNCHANGED)
    assert "libpng error" in capfd.readouterr().err  # the noise is real
    with pytest.raises(RecordingError) as err:
        read_image(path)
    assert str(err.value) == f"{path}: image file is damaged: PNG chunk 'IDAT' at byte {idat - 4} fails its CRC check"
    assert capfd.readouterr().err == ""
    path.write_bytes(buf.tobytes()[: len(buf) // 2])  # cut short: libpng said 'PNG input buffer is incomplete'
    with pytest.raises(RecordingError, match="PNG file is truncated"):
        read_image(path)
    assert capfd.readouterr().err == ""


def test_run_quiet_still_prints_each_warning_once_with_its_count(tmp_path, capsys):
    a = _gravity(400) + np.random.default_rng(0).normal(0, 0.3, (400, 3))
    a[9, 2] = 1e30
    path = _imu_recording(tmp_path / "rec", a, odometry=True)
    assert main(["run", str(path), "-o", str(tmp_path / "out"), "-q"]) == 0
    err = capsys.readouterr().err
    assert f"warning: {path}: imu: outlier at line 11: 1 of 400 IMU sample(s) {RANGE} rejected as outliers" in err
    doc = json.loads((tmp_path / "out" / "run.json").read_text())
    assert any("outlier at line 11" in w for w in doc["warnings"])
    with pytest.raises(RecordingError):  # and the reader refuses an IMU that is all outliers
        open_recording(_imu_recording(tmp_path / "bad", _gravity(5) * 1e6))
