"""Warnings a person can read: a warning that repeats (every stereo frame, every thermal frame) is said once as it
happens and once, aggregated, at the end, with its code, count, the total it is out of, first and last stamp
and what to do; run.json keeps them structured (issue 17, item 5)."""

from __future__ import annotations

import json
import re

import pytest

from groundmap.cli.main import main
from groundmap.io import open_recording
from groundmap.stage import RunWarning, WarningLog
from groundmap.types import Sensor

T0 = 1_750_000_000_000_000_000


def _no_depth(t_ns: int) -> RunWarning:
    return RunWarning(
        f"stereo frame at {t_ns} ns: no valid pixel is within max_depth_m = 5.0 m",
        "stereo.no_valid_pixel_within_depth",
        t_ns,
        "set stereo.max_depth_m or see `groundmap rig show`",
        "stereo frames",
        "had no valid pixel within max_depth_m = 5.0 m",
    )


def test_a_coded_warning_is_counted_with_its_stamps_and_out_of_its_total() -> None:
    heard: list[str] = []
    log = WarningLog(heard.append)
    for k in range(399):
        log.warn(_no_depth(T0 + 100_000_000 + k * 133_333_333))
    log.warn("thermal: skipped (no thermal stream in the recording)")  # a plain line still works: no code, no stamp
    log.start_ns = T0
    log.totals["stereo frames"] = 399
    assert heard == [  # the first of each kind, as it happens, once
        f"stereo frame at {T0 + 100_000_000} ns: no valid pixel is within max_depth_m = 5.0 m; "
        "set stereo.max_depth_m or see `groundmap rig show`",
        "thermal: skipped (no thermal stream in the recording)",
    ]
    assert log.result() == [
        "399 of 399 stereo frames had no valid pixel within max_depth_m = 5.0 m (first at 0.10 s, last at 53.17 s); "
        "set stereo.max_depth_m or see `groundmap rig show`",
        "thermal: skipped (no thermal stream in the recording)",
    ]
    depth, skipped = (r.to_dict() for r in log.records())
    assert depth["code"] == "stereo.no_valid_pixel_within_depth"
    assert (depth["count"], depth["out_of"]) == (399, 399)
    assert (depth["first_t_ns"], depth["last_t_ns"]) == (T0 + 100_000_000, T0 + 100_000_000 + 398 * 133_333_333)
    assert depth["hint"] == "set stereo.max_depth_m or see `groundmap rig show`"
    assert skipped["code"] == "warning" and skipped["count"] == 1 and skipped["first_t_ns"] is None


def test_an_uncoded_warning_that_repeats_says_how_often_and_when() -> None:
    log = WarningLog()
    for k in range(3):
        log.warn(RunWarning(f"odometry at {T0 + k} ns: too few inliers ({10 + k} < 20)", t_ns=T0 + k * 500_000_000))
    log.start_ns = T0
    assert log.result() == [
        f"odometry at {T0} ns: too few inliers (10 < 20) (3 times in all, first at 0.00 s, last at 1.00 s; "
        "this is the first)"
    ]


def test_a_count_larger_than_its_total_gives_no_total() -> None:
    """A sentence "5 of 3 frames" cannot be true: the total is left out rather than said wrong."""
    log = WarningLog()
    for k in range(5):
        log.warn(_no_depth(T0 + k))
    log.totals["stereo frames"] = 3
    (record,) = log.records()
    assert record.out_of is None and record.message.startswith("5 stereo frames had no valid pixel")


@pytest.mark.parametrize("quiet", [True, False])
def test_a_warning_on_every_stereo_frame_is_printed_once_aggregated(sim_recording, tmp_path, capsys, quiet) -> None:
    """A depth limit no pixel is within (a car rig with the rover's 5 m, here 5 cm on the demo rig) warns on every
    frame: the run says it once as it comes (not with --quiet) and once at the end, counted out of all frames."""
    out = tmp_path / "out"
    args = ["run", str(sim_recording), "-o", str(out), "--set", "stereo.max_depth_m=0.05"]
    assert main(args + (["-q"] if quiet else [])) == 0
    err = capsys.readouterr().err
    doc = json.loads((out / "run.json").read_text())
    n_frames = len(list((sim_recording / "cam0" / "data").glob("*.png")))
    (stereo,) = [s for s in doc["stages"] if s["name"] == "stereo"]
    assert stereo["count"] == n_frames > 5

    (rec,) = [r for r in doc["warning_records"] if r["code"] == "stereo.no_valid_pixel_within_depth"]
    assert (rec["count"], rec["out_of"]) == (n_frames, n_frames)
    assert rec["hint"] == "set stereo.max_depth_m or see `groundmap rig show`"
    stamps = [int(m.t_ns) for m in open_recording(sim_recording).messages({Sensor.STEREO})]  # common clock
    assert len(stamps) == n_frames
    assert (rec["first_t_ns"], rec["last_t_ns"]) == (stamps[0], stamps[-1])
    first_s, last_s = rec["first_s"], rec["last_s"]
    assert 0 <= first_s < last_s <= doc["recording_duration_s"]

    line = (
        f"{n_frames} of {n_frames} stereo frames had no valid pixel within max_depth_m = 0.05 m "
        f"(first at {first_s:.2f} s, last at {last_s:.2f} s); set stereo.max_depth_m or see `groundmap rig show`"
    )
    assert line in doc["warnings"]
    printed = err.splitlines()
    assert printed.count(f"warning: {line}") == 1  # the aggregated line, once
    per_frame = [ln for ln in printed if re.match(r"warning: stereo frame at \d+ ns: no valid pixel", ln)]
    assert len(per_frame) == (0 if quiet else 1)  # the first occurrence as it came, once; never 15 copies
    assert len([ln for ln in printed if "no valid pixel" in ln]) == (1 if quiet else 2)
    if not quiet:  # the report shows the table of warnings
        html = (out / "report.html").read_text()
        assert "stereo.no_valid_pixel_within_depth" in html and "what to do" in html
