"""The estimation benchmark runs on a tiny input (its speed is measured by running it in full, not here)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_estimation.py"


def test_the_estimation_benchmark_runs_quick_and_reports_every_stage() -> None:
    spec = importlib.util.spec_from_file_location("bench_estimation", BENCH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(["--quick"])
    assert out["patches"] >= 3
    assert all(out[k] > 0 for k in ("frame_mean_s", "frame_p95_s", "cusum_per_patch_s", "ahrs_per_sample_s"))
