"""``--source-option KEY=VALUE``: a reader's options from the command line (a KITTI drive's colour pair and
Velodyne height, a bag's vehicle frame), typed by the reader's own signature, typos named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from groundmap.cli.main import main
from groundmap.io.kitti import KITTI_VELO_HEIGHT_M, write_kitti_raw


@pytest.fixture(scope="module")
def kitti_drive(sim_recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return Path(write_kitti_raw(sim_recording, tmp_path_factory.mktemp("kitti"), kind="sync"))


def _height_m(drive: Path, capsys: pytest.CaptureFixture[str], *options: str) -> float:
    args = ["rig", "show", str(drive), "--json"]
    for o in options:
        args += ["--source-option", o]
    assert main(args) == 0
    return float(json.loads(capsys.readouterr().out)["stereo"]["mount"]["height_m"])


def test_a_typed_source_option_reaches_the_reader(kitti_drive: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The vehicle origin sits velo_height_m below the Velodyne: 0.5 m more puts the camera 0.5 m higher."""
    base = _height_m(kitti_drive, capsys)
    higher = _height_m(kitti_drive, capsys, f"velo_height_m={KITTI_VELO_HEIGHT_M + 0.5}")
    assert higher - base == pytest.approx(0.5, abs=1e-9)


def test_run_reads_the_colour_pair_when_asked(kitti_drive: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = [
        "run",
        str(kitti_drive),
        "-o",
        str(out),
        "-q",
        "--set",
        "run.max_stereo_frames=3",
        "--set",
        "run.figures=false",
    ]
    assert main([*args, "--source-option", "cameras=color"]) == 0
    doc = json.loads((out / "run.json").read_text())
    assert doc["rig_source"].endswith("(image_02/image_03)")
    assert doc["complete"] is True
    # A _sync drive's OXTS is the images' rate (here 7.5 Hz): the vibration layer is said to be coarse, once.
    (slow,) = [r for r in doc["warning_records"] if r["code"] == "vibration.imu_rate_low"]
    assert slow["count"] == 1 and slow["message"].startswith("the IMU stream runs at 7.5 Hz")


def test_a_128_hz_imu_gets_no_rate_warning(sim_run: Path) -> None:
    doc = json.loads((sim_run / "run.json").read_text())
    assert "vibration.imu_rate_low" not in {r["code"] for r in doc["warning_records"]}


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (
            "camera=color",
            "a KITTI raw drive takes no source option 'camera' (did you mean 'cameras'?); it takes: cameras, "
            "velo_height_m, imu_limits",
        ),
        ("velo_height_m=high", "source option velo_height_m: expected float, got 'high'"),
        (
            "imu_limits=16",
            "source option imu_limits: cannot be given as text (it is not a number or a name); use the Python API",
        ),
    ],
)
def test_a_bad_source_option_is_one_line_naming_it(
    kitti_drive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str, message: str
) -> None:
    out = tmp_path / "out"
    assert main(["run", str(kitti_drive), "-o", str(out), "-q", "--source-option", option]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"groundmap: error: {kitti_drive}: {message}"]
    assert not out.exists()


def test_a_source_option_without_a_value_is_a_usage_error(
    kitti_drive: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["info", str(kitti_drive), "--source-option", "cameras"]) == 1
    assert (
        capsys.readouterr().err.strip()
        == "groundmap: error: --source-option 'cameras': expected KEY=VALUE, e.g. cameras=color"
    )
