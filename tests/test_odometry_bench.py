"""The odometry benchmark script runs end to end on a tiny input (speed itself is not asserted)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from conftest import load_benchmark

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_odometry.py"


def test_the_odometry_benchmark_runs_in_quick_mode(capsys: pytest.CaptureFixture[str]) -> None:
    mod: Any = load_benchmark(BENCH)
    assert mod.main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "frames/s" in out and "KITTI-style" in out
