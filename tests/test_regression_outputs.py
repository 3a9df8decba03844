"""What a run produces does not change unless a change means it to (issue 14's bar, kept as a guard).

The fixtures were made from main before the refactor of issue 14 (commit caa26df) and re-made once by issue 15,
whose native matcher, odometry and VIS-NIR changes alter the outputs on purpose (docs/performance.md gives the
accuracy before and after), and again by issue 18, whose carried tracks, back checks and gyro prior move the
trajectory by 1-2 mm (demo) and 15 mm (tour) with the same changes detected (docs/odometry.md), and by issue
20, whose coverage gate keeps partly seen patches out of the visual CUSUMs (the demo loses one early single-feature
alarm; the tour's all/colour false alarm goes and thermal finds both changes) and whose terrain clusters add two
layers and two patch columns. In the eighth session the 40 s tour became a 25 s one (the same grass, manhole,
paved road, left curve and ploughed soil; CI's 20 minutes), made from the code that had just passed the 40 s
fixture, with
``python tests/regression_snapshot.py RUN_DIR tests/data/regression/NAME.npz``:

- ``demo_seed7.npz``: ``groundmap demo`` (grass-to-paved, 14 s, demo profile, seed 7);
- ``tour25_seed3.npz``: ``groundmap simulate REC --scenario tour --duration-s 25 --seed 3`` then
  ``groundmap run REC --out RUN``.

Every layer (max |diff| <= 1e-6 where finite, same NaN mask), the trajectory (<= 1e-9 m), the patch table and
the changes of ``changes.json`` are compared. The simulator is deterministic (same seed, same bytes), so a
difference is the pipeline's.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from groundmap.runner import run_recording
from groundmap.sim import simulate
from regression_snapshot import differences, load, snapshot

pytestmark = pytest.mark.slow

FIXTURES = Path(__file__).parent / "data" / "regression"


def test_the_demo_run_is_unchanged(demo_run: Path) -> None:
    problems = differences(load(FIXTURES / "demo_seed7.npz"), snapshot(demo_run))
    assert not problems, "\n".join(problems)


def test_a_25_s_tour_run_is_unchanged(tmp_path: Path) -> None:
    rec = simulate(tmp_path / "tour", scenario="tour", duration_s=25.0, profile="demo", seed=3)
    out = tmp_path / "run"
    run_recording(rec, out, progress=False)
    problems = differences(load(FIXTURES / "tour25_seed3.npz"), snapshot(out))
    assert not problems, "\n".join(problems)


def test_the_comparison_sees_a_changed_layer_value() -> None:
    """The bar can fail: one elevation cell moved by 1e-5 m is reported."""
    reference = load(FIXTURES / "demo_seed7.npz")
    changed = dict(reference)
    elev = reference["layer/elevation"].copy()
    row, col = (int(i[0]) for i in (elev[0] == elev[0]).nonzero())
    elev[0, row, col] += 1e-5
    changed["layer/elevation"] = elev
    assert any("layer/elevation" in p for p in differences(reference, changed))


def test_the_comparison_sees_a_changed_alarm_but_not_a_rounding_of_its_position() -> None:
    reference = load(FIXTURES / "demo_seed7.npz")
    changes = json.loads(str(reference["changes"]))
    assert changes, "the demo fixture has changes"
    moved = [dict(c, position_m=[v + 1e-12 for v in c["position_m"]]) for c in changes]
    assert not differences(reference, dict(reference, changes=np.asarray(json.dumps(moved, sort_keys=True))))
    fewer = [dict(changes[0], detectors=changes[0]["detectors"][1:]), *changes[1:]]
    found = differences(reference, dict(reference, changes=np.asarray(json.dumps(fewer, sort_keys=True))))
    assert any("changes.json" in p for p in found)
