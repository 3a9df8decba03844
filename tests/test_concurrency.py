"""The concurrent run (stereo matched ahead in a worker thread) gives what the sequential run gives."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from groundmap.pipeline_config import PipelineConfig
from groundmap.runner import run_recording
from regression_snapshot import snapshot

pytestmark = pytest.mark.slow


def _run(recording: Path, out: Path, **run: object) -> dict[str, object]:
    config = PipelineConfig().updated({"run": {**run, "figures": False}}, "test")
    return run_recording(recording, out, config=config, progress=False)


def _same_numbers(a: Path, b: Path) -> None:
    sa, sb = snapshot(a), snapshot(b)
    assert sorted(sa) == sorted(sb)
    for key in sa:
        assert np.array_equal(sa[key], sb[key], equal_nan=sa[key].dtype.kind == "f"), key
    assert (a / "cloud.ply").read_bytes() == (b / "cloud.ply").read_bytes()


@pytest.mark.parametrize("run", [{}, {"stereo_every": 2, "max_stereo_frames": 5}], ids=["all", "every2-max5"])
def test_concurrent_run_equals_the_sequential_run(sim_recording, tmp_path, run):
    seq = _run(sim_recording, tmp_path / "seq", concurrent=False, **run)
    con = _run(sim_recording, tmp_path / "con", concurrent=True, **run)
    _same_numbers(tmp_path / "seq", tmp_path / "con")
    assert con["warnings"] == seq["warnings"]  # said in the same order, counted the same
    counts = {s["name"]: s["count"] for s in seq["stages"]}
    assert {s["name"]: s["count"] for s in con["stages"]} == counts
    assert counts["stereo"] == (5 if run else 15)
    clocks = {s["cpu_clock"] for s in con["stages"]} | {s["cpu_clock"] for s in seq["stages"]}
    assert clocks == {"thread", "process"}


def test_a_broken_pair_is_skipped_with_its_warning_in_order(sim_recording, tmp_path):
    rec = tmp_path / "rec"
    shutil.copytree(sim_recording, rec)
    frames = sorted((rec / "cam0" / "data").glob("*.png"))
    frames[3].write_bytes(b"not a png")
    frames[7].write_bytes(b"")
    seq = _run(rec, tmp_path / "seq", concurrent=False)
    con = _run(rec, tmp_path / "con", concurrent=True)
    assert con["warnings"] == seq["warnings"]
    assert any(frames[3].stem in w for w in con["warnings"])
    _same_numbers(tmp_path / "seq", tmp_path / "con")


def test_the_progress_bar_counts_every_message_the_run_will_take(sim_recording):
    from groundmap.io import open_recording
    from groundmap.runner import progress_total
    from groundmap.types import Sensor

    rec = open_recording(sim_recording)
    for use in (rec.sensors, {Sensor.STEREO}, {Sensor.IMU, Sensor.THERMAL}):
        assert progress_total(rec, use) == sum(1 for _ in rec.messages(use)) > 0
