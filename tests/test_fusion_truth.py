"""Fusion accuracy against the simulator's truth on the session's short simulated run (truth poses and truth
disparity, so only the fusion stages are measured). The full numbers come from benchmarks/bench_fusion_truth.py
on a tour run (docs/fusion.md)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from conftest import load_benchmark

pytestmark = pytest.mark.slow

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_fusion_truth.py"


def _bench():
    mod: Any = load_benchmark(BENCH)
    return mod


def test_thermal_and_ndvi_layers_match_the_truth_of_a_simulated_run(sim_recording: Path) -> None:
    out = _bench().evaluate(sim_recording, cell_m=0.05, stride=3)
    assert out["thermal_frames_used"] == out["stereo_frames"] > 10
    assert out["visnir_lines_used"] > 0.95 * out["visnir_lines"]
    assert out["thermal_median_abs_err_degc"] < 0.5
    assert out["ndvi_mean_abs_err"] < 0.05
    assert out["thermal_cells"] > 1000 and out["ndvi_cells"] > 300
    # A 2 s run never gets past its first scan line: the corridor beyond it is empty, not "covered".
    assert math.isnan(out["ndvi_corridor_ahead_coverage"]) or out["ndvi_corridor_ahead_coverage"] > 0.9
