"""The fusion benchmark runs on a tiny input (its speed is measured by running it in full, not here)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from conftest import load_benchmark

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_fusion.py"


def test_fusion_benchmark_runs_quick_and_reports_every_stage() -> None:
    mod: Any = load_benchmark(BENCH)
    out = mod.main(["--quick", "--repeat", "1"])
    assert set(out) == {"thermal_s", "visnir_index_s", "visnir_lines_s", "ndvi_s", "layer_thermal_s", "cell_spectra_s"}
    assert all(v > 0 for v in out.values())
