"""The simulator benchmark runs (on a tiny input)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from conftest import load_benchmark


def test_bench_sim_quick_runs_and_reports_seconds_per_simulated_second(capsys: pytest.CaptureFixture[str]) -> None:
    path = Path(__file__).parents[1] / "benchmarks" / "bench_sim.py"
    mod: Any = load_benchmark(path)
    assert mod.main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "per simulated s" in out and "demo" in out


def test_simulate_cli_writes_a_recording_that_info_reads(tmp_path: Path) -> None:
    from groundmap.cli.main import main

    out = tmp_path / "rec"
    assert main(["simulate", str(out), "--scenario", "paved", "--duration-s", "0.4", "--quiet"]) == 0
    assert (out / "truth" / "map.yaml").is_file() and (out / "rig.yaml").is_file()
    assert main(["info", str(out)]) == 0
    assert main(["simulate", str(out), "--duration-s", "0.4", "--quiet"]) == 1  # exists: one-line error
