from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from conftest import load_benchmark

BENCH = Path(__file__).parents[1] / "benchmarks" / "bench_memory.py"


def test_laps_repeat_the_first_lap_shifted_by_the_lap_period_up_to_the_duration(monkeypatch):
    mod: Any = load_benchmark(BENCH)
    monkeypatch.setattr(mod, "LAP_NS", 1_000_000_000)
    rows = [(mod.START_NS + i * 100_000_000, f"f{i}") for i in range(-5, 400)]
    laps = mod._lap_rows(rows, 2.55)
    stamps = [t for _, t, _ in laps]
    assert len(laps) == 26 and stamps == sorted(set(stamps))  # 10 rows a lap: 2 laps and 6 rows of the third
    assert [rows[i][1] for i, _, _ in laps[:12]] == [f"f{i}" for i in (*range(10), 0, 1)]
    assert all(t == rows[i][0] + (k // 10) * 1_000_000_000 for k, (i, t, _) in enumerate(laps))


@pytest.mark.slow
def test_memory_benchmark_quick_mode_reports_peak_rss_per_minute_and_per_square_metre(tmp_path, capsys):
    """The quick mode runs in CI so the memory benchmark cannot rot (issue 16)."""
    mod: Any = load_benchmark(BENCH)
    out = tmp_path / "mem.json"
    assert mod.main(["--quick", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    (run,) = doc["runs"]
    assert doc["scenario"] == "loop" and 0.03 < run["recorded_min"] < 0.06
    assert run["peak_rss_mib"] > 50 and run["mb_per_recorded_min"] > 0
    assert 1.0 < run["mapped_area_m2"] < 100.0 and run["mb_per_mapped_m2"] > 0
    assert "MB per m^2" in capsys.readouterr().out
