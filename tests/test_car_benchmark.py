"""benchmarks/bench_car.py runs on a tiny car run (its speed is measured by running it in full, not here)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from conftest import load_benchmark

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_car.py"


def test_car_benchmark_runs_quick_and_the_rover_settings_map_nothing() -> None:
    mod: Any = load_benchmark(BENCH)
    out = mod.quick()
    assert out["rover settings (before)"]["points"] < 1000  # 5 m, 0..64 px: the car's ground is out of reach
    assert out["auto (after)"]["points"] > 100_000
    assert out["auto, every row"]["points"] >= out["auto (after)"]["points"]
