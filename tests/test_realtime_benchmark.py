from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from conftest import load_benchmark


@pytest.mark.slow
def test_realtime_benchmark_quick_mode_reports_rate_cpu_memory_stages_and_accuracy(tmp_path, capsys):
    """The quick mode runs in CI so the paper-profile benchmark cannot rot (issue 15)."""
    mod: Any = load_benchmark(Path(__file__).parents[1] / "benchmarks" / "bench_realtime.py")
    out = tmp_path / "rt.json"
    assert mod.main(["--quick", "--compare-sequential", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["profile"] == "demo" and doc["recorded_s"] > 1.5
    assert doc["real_time_factor"] > 0 and doc["cpu_s"] > 0 and doc["peak_rss_mib"] > 50
    assert {"stereo", "odometry", "thermal", "visnir", "vibration", "estimation"} <= set(doc["stages"])
    assert all(st["cpu_ms_per_input"] > 0 for st in doc["stages"].values())
    assert doc["accuracy"]["elevation_median_abs_error"] < 0.05
    seq = doc["sequential"]
    assert all(seq["identical_files"].values()) and len(seq["identical_files"]) >= 5
    assert 0.5 < seq["concurrent_rss_ratio"] < 3 and seq["peak_rss_mib"] > 50
    assert {st["cpu_clock"] for st in doc["stages"].values()} == {"thread"}
    assert {st["cpu_clock"] for st in seq["stages"].values()} == {"process"}
    assert "real-time factor" in capsys.readouterr().out
