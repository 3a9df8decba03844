"""The bag-reading benchmark runs on a tiny input (its speed is measured by running it in full, not here)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from conftest import load_benchmark

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_bag.py"


def test_bag_benchmark_runs_quick_and_reports_throughput_for_every_format() -> None:
    mod: Any = load_benchmark(BENCH)
    out = mod.main(["--quick"])
    for fmt in ("rosbag1", "rosbag2", "mcap"):
        assert out[f"{fmt}_size_mb"] > 0
        assert out[f"{fmt}_mb_per_s"] > 0 and out[f"{fmt}_msgs_per_s"] > 0
        # 0.25 s at 7.5 / 15 / 128 / 128 Hz: 1 stereo pair, 3 thermal frames, 32 lines, 32 IMU samples.
        assert round(out[f"{fmt}_msgs_per_s"] * (out[f"{fmt}_open_s"] + out[f"{fmt}_read_s"])) == 68
