"""The odometry benchmark script runs end to end on a tiny input (speed itself is not asserted)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from conftest import load_benchmark

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_odometry.py"
PARTS = (
    "pyramids",
    "features",
    "stereo",
    "temporal",
    "RANSAC",
    "refinement",
    "information",
    "window",
    "KLT",
    "warps",
    "other",
)


def test_the_odometry_benchmark_runs_in_quick_mode(capsys: pytest.CaptureFixture[str]) -> None:
    mod: Any = load_benchmark(BENCH)
    assert mod.main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "frames/s" in out and "KITTI-style" in out
    # every part the table names is still a function of the odometry (the table must follow the code)
    assert "parts not found" not in out
    line = next(x for x in out.splitlines() if "CPU ms per frame by part" in x)
    found = dict(re.findall(r"(\w+) (-?\d+\.\d+)", line.split(":", 1)[1]))
    assert tuple(found) == PARTS
    assert all(float(found[p]) > 0 for p in ("features", "stereo", "temporal", "RANSAC", "refinement", "KLT"))


def test_the_benchmark_seeds_by_the_gyro_and_compares_without(
    sim_recording: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mod: Any = load_benchmark(BENCH)
    assert mod.main([str(sim_recording), "--frames", "6", "--against", "gyro.prior=false"]) == 0
    out = capsys.readouterr().out
    assert "gyro prior: 5 steps seeded" in out and "refused / misleading: none" in out
    assert "against gyro.prior=false" in out and out.count("KITTI-style") == 2
    with pytest.raises(SystemExit, match=r"OdometryConfig has no field 'gyro\.nope'"):
        mod.config_with(["gyro.nope=1"])
