"""benchmarks/bench_calib.py runs on a small input (few views) and scores its rig against the simulator's."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from conftest import load_benchmark

BENCH = Path(__file__).parent.parent / "benchmarks" / "bench_calib.py"


@pytest.mark.slow
def test_the_calibration_benchmark_runs_quick_and_scores_every_section(capsys: pytest.CaptureFixture[str]) -> None:
    mod: Any = load_benchmark(BENCH)
    assert mod.main(["--quick"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["quick"] is True
    for key in (
        "left_f_rel",
        "right_from_left_rot_deg",
        "thermal_from_left_t_m",
        "scan_line_px",
        "vehicle_from_left_t_m",
    ):
        assert key in doc["bars"]
    assert doc["bars"]["scan_line_px"]["met"] is True
    assert doc["bars"]["vehicle_from_left_rot_deg"]["met"] is True
