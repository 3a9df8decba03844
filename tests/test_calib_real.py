"""Stereo calibration on OpenCV's real checkerboard set (tests/data/opencv_stereo_checkerboard, 9x6, 25 mm)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from groundmap.calib import Board, CalibrationFailedError, calibrate_stereo
from groundmap.cli.main import main
from groundmap.io.images import read_image
from groundmap.rig import Rig, VisNirScanner

DATA = Path(__file__).parent / "data" / "opencv_stereo_checkerboard"
REFERENCE_BASELINE_M = 0.0836  # README: cv2.stereoCalibrate on all 13 pairs


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    """Run the CLI once on the real set, into a rig that already holds a VIS-NIR section (must survive)."""
    out = tmp_path_factory.mktemp("real")
    rig_path = out / "rig.yaml"
    Rig(visnir=VisNirScanner(64, np.linspace(400, 1000, 8), [1.0, 2.0], [100.0]), name="keep-me").save(rig_path)
    report = out / "stereo.json"
    code = main(
        [
            "calibrate",
            "stereo",
            "--left",
            str(DATA / "left*.jpg"),
            "--right",
            str(DATA / "right*.jpg"),
            "--board",
            "9x6",
            "--square-m",
            "0.025",
            "--rig",
            str(rig_path),
            "--report",
            str(report),
        ]
    )
    assert code == 0
    return rig_path, report, ""


def test_stereo_on_the_real_set_meets_the_rms_and_baseline_bars(calibrated: tuple[Path, Path, str]) -> None:
    _, report_path, _ = calibrated
    report = json.loads(report_path.read_text())
    assert report["ok"] is True
    assert report["rms_px"] <= 0.5
    assert report["baseline_m"] == pytest.approx(REFERENCE_BASELINE_M, rel=0.01)
    assert report["views_used"] == 13 and report["views_total"] == 13
    assert len(report["per_view"]) == 13
    assert all(0 < v["rms_px"] < 1.0 for v in report["per_view"])
    # README reference intrinsics of the left camera (fx ~536, cx ~342.4, cy ~235.5), within 0.5 %.
    assert report["left_fx_px"] == pytest.approx(536.1, rel=0.005)
    assert report["left_cx_px"] == pytest.approx(342.4, rel=0.005)
    assert report["left_cy_px"] == pytest.approx(235.5, rel=0.005)
    assert report["rotation_deg"] == pytest.approx(0.31, abs=0.3)


def test_the_written_rig_is_what_rig_load_reads_and_keeps_other_sections(calibrated: tuple[Path, Path, str]) -> None:
    rig_path, report_path, _ = calibrated
    rig = Rig.load(rig_path)
    report = json.loads(report_path.read_text())
    assert rig.stereo is not None
    assert rig.stereo.baseline_m == pytest.approx(report["baseline_m"], rel=1e-12)
    assert rig.stereo.left.size_px == (640, 480)
    assert rig.stereo.right_from_left[0, 3] < 0  # the right camera is on the +x side of the left one
    assert rig.visnir is not None and rig.visnir.n_pixels == 64 and rig.name == "keep-me"


def test_the_report_flags_the_uncovered_image_corners_of_the_real_set(calibrated: tuple[Path, Path, str]) -> None:
    report = json.loads(calibrated[1].read_text())
    assert 0.3 < report["coverage"]["left"] < 0.6
    assert any("poor coverage of the left image" in a for a in report["advice"])


def test_no_matching_images_gives_one_clear_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        [
            "calibrate",
            "stereo",
            "--left",
            str(tmp_path / "nothing*.png"),
            "--right",
            str(DATA / "right*.jpg"),
            "--board",
            "9x6",
            "--square-m",
            "0.025",
            "--rig",
            str(tmp_path / "rig.yaml"),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and "no images match" in err[0] and "nothing*.png" in err[0]
    assert not (tmp_path / "rig.yaml").exists()


def test_mismatched_left_and_right_counts_give_one_clear_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(
        [
            "calibrate",
            "stereo",
            "--left",
            str(DATA / "left0*.jpg"),
            "--right",
            str(DATA / "right*.jpg"),
            "--board",
            "9x6",
            "--square-m",
            "0.025",
            "--rig",
            str(tmp_path / "rig.yaml"),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and "9 left images" in err[0] and "13 right images" in err[0]


def test_a_board_found_in_no_view_gives_one_line_and_a_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report = tmp_path / "r.json"
    code = main(
        [
            "calibrate",
            "stereo",
            "--left",
            str(DATA / "left01.jpg"),
            "--right",
            str(DATA / "right01.jpg"),
            "--board",
            "12x9",
            "--square-m",
            "0.025",
            "--rig",
            str(tmp_path / "rig.yaml"),
            "--report",
            str(report),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and "board 12x9 not found" in err[0] and "INNER corners" in err[0]
    doc = json.loads(report.read_text())
    assert doc["ok"] is False
    assert doc["rejected"] == [
        {"name": "left01.jpg|right01.jpg", "reason": "board 12x9 not found in the left and right images"}
    ]
    assert not (tmp_path / "rig.yaml").exists()


def test_too_few_views_is_refused_with_advice() -> None:
    pairs = [
        (p.name, read_image(p), read_image(DATA / p.name.replace("left", "right")))
        for p in sorted(DATA.glob("left0[12].jpg"))
    ]
    with pytest.raises(CalibrationFailedError, match=r"only 2 usable pairs.*need at least 3") as info:
        calibrate_stereo(pairs, Board(9, 6, 0.025))
    assert info.value.report.views_total == 2
