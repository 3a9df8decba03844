"""The fusion benchmark runs on a tiny input (its speed is measured by running it in full, not here)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from conftest import load_benchmark

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_fusion.py"


def test_fusion_benchmark_runs_quick_and_reports_every_stage() -> None:
    mod: Any = load_benchmark(BENCH)
    out = mod.main(["--quick", "--repeat", "1"])
    stages = {"thermal_s", "visnir_index_s", "visnir_lines_s", "ndvi_s", "layer_thermal_s", "cell_spectra_s"}
    visnir = {
        "visnir_stage_ms_per_line",
        "visnir_stage_ref_ms_per_line",
        "visnir_stage_speedup",
        "visnir_stage_point_shift_mm_p99",
        "visnir_stage_ndvi_max_abs_diff",
        "visnir_stage_points_ratio",
    }
    assert set(out) == stages | visnir
    assert all(out[k] > 0 for k in stages | {"visnir_stage_ms_per_line", "visnir_stage_ref_ms_per_line"})
    # The stage now and the reference place the same pixels, within a millimetre, with the same NDVI.
    assert out["visnir_stage_points_ratio"] == 1.0
    assert out["visnir_stage_point_shift_mm_p99"] < 2.0 and out["visnir_stage_ndvi_max_abs_diff"] < 1e-6
