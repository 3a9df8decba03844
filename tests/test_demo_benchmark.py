from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from conftest import load_benchmark


@pytest.mark.slow
def test_demo_benchmark_quick_mode_times_every_step(capsys):
    path = Path(__file__).parents[1] / "benchmarks" / "bench_demo.py"
    mod: Any = load_benchmark(path)
    assert mod.main(["--quick"]) == 0
    out = capsys.readouterr().out
    for step in ("simulate", "run", "eval", "total"):
        assert step in out
