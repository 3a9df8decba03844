"""Issue 5's accuracy bar, measured with the real estimator on simulated runs (demo profile) against truth/.

The runs are short here (4 s, 3.2 m, simulated in the test) so the suite stays usable; set
GROUNDMAP_ODOMETRY_RUNS to a folder holding longer ``tour`` and ``grass-to-paved`` recordings (made with
``groundmap simulate``) to measure on those instead. docs/odometry.md lists the numbers on 15-25 s runs.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from groundmap.eval.trajectory import DEFAULT_LENGTHS_M, RelativeErrors, relative_errors
from groundmap.io.folder import FolderRecording
from groundmap.io.tum import read_tum
from groundmap.odometry import OdometryStatus, StereoOdometry
from groundmap.stereo.rectify import StereoRectification

pytestmark = pytest.mark.slow

SCENARIOS = ("tour", "grass-to-paved")
DURATION_S = 4.0


@pytest.fixture(scope="module")
def measured(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[RelativeErrors, list[OdometryStatus]]]:
    runs = os.environ.get("GROUNDMAP_ODOMETRY_RUNS")
    out: dict[str, tuple[RelativeErrors, list[OdometryStatus]]] = {}
    for name in SCENARIOS:
        if runs:
            path = Path(runs) / name
        else:
            from groundmap.sim import simulate

            path = simulate(
                tmp_path_factory.mktemp("vo") / name, scenario=name, duration_s=DURATION_S, profile="demo", seed=5
            )
        rec = FolderRecording(path)
        # The odometry stage as the pipeline drives it, on the rectified pairs alone (no SGM: not needed here).
        assert rec.rig is not None and rec.rig.stereo is not None
        rect = StereoRectification.from_rig(rec.rig.stereo)
        vo = StereoOdometry(rect, rec.rig.vehicle_from_left)
        for pair in rec.stereo_pairs():
            vo.update(pair.t_ns, *rect.rectify(pair.left.load(), pair.right.load()))
        traj, steps = vo.result(), vo.steps
        truth = read_tum(rec.root / "truth" / "poses.tum")
        length = float(np.sum(np.linalg.norm(np.diff(traj.world_from_body[:, :3, 3], axis=0), axis=1)))
        lengths = tuple(L for L in DEFAULT_LENGTHS_M if length > L) or (1.0, 2.0, 3.0)
        out[name] = (relative_errors(truth, traj, lengths_m=lengths), [s.status for s in steps])
    return out


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_frame_of_a_simulated_run_is_tracked(measured, scenario: str) -> None:
    _, statuses = measured[scenario]
    assert statuses and all(s is OdometryStatus.OK for s in statuses)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_translation_error_on_a_simulated_run_is_at_most_one_percent(measured, scenario: str) -> None:
    err, _ = measured[scenario]
    assert err.translation_pct <= 1.0


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_rotation_error_on_a_simulated_run_is_at_most_a_hundredth_of_a_degree_per_metre(
    measured, scenario: str
) -> None:
    err, _ = measured[scenario]
    assert err.rotation_deg_per_m <= 0.01
