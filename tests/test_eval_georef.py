"""`groundmap eval` of a georeferenced run: the fused trajectory and the CRS layers scored absolutely against a
simulated truth on the Earth (truth/georef.json), issue 19's rtk-fixed bar."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rasterio

from groundmap.cli.main import main
from groundmap.eval.score_run import evaluate_run

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def rtk_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("rtk")
    rec, out = root / "rec", root / "run"
    args = ["simulate", str(rec), "--scenario", "tour", "--duration-s", "8", "--seed", "3", "--gnss", "rtk-fixed"]
    assert main(args) == 0
    assert main(["run", str(rec), "-o", str(out), "--set", "run.figures=false"]) == 0
    return rec, out


def test_a_georeferenced_run_is_scored_absolutely_and_meets_the_rtk_bar(rtk_run):
    rec, out = rtk_run
    m = evaluate_run(out, rec, write=False)
    geo = m["trajectory"]["georeferenced"]
    truth_geo = json.loads((rec / "truth" / "georef.json").read_text())
    assert geo["crs"] == truth_geo["crs"] == "EPSG:32633"
    assert geo["ate_horizontal_rmse_m"] <= 0.03  # issue 19: ATE <= 3 cm in UTM (rtk-fixed ~2 cm fixes)
    # the layers, placed through the geodesy with no anchoring, still land on the truth's ground
    assert m["layers"]["elevation"]["median_abs_error"] < 0.02
    with rasterio.open(out / "layers" / "elevation.tif") as src:
        assert src.crs.to_epsg() == 32633
        assert src.transform.b == 0 and src.transform.d == 0 and src.transform.e < 0  # north up
        # the grid lies on the UTM coordinates of the driven ground, around the truth's origin
        o = truth_geo["origin_utm_m"]
        left, bottom, right, top = src.bounds
        assert left - 20 < o["easting"] < right + 20 and bottom - 20 < o["northing"] < top + 20


def test_a_run_without_gnss_is_scored_as_before(tmp_path):
    rec, out = tmp_path / "rec", tmp_path / "run"
    assert main(["simulate", str(rec), "--scenario", "tour", "--duration-s", "2", "--seed", "3"]) == 0
    assert main(["run", str(rec), "-o", str(out), "--set", "run.figures=false"]) == 0
    m = evaluate_run(out, rec, write=False)
    assert "georeferenced" not in m["trajectory"]
    assert np.isfinite(m["trajectory"]["ate_rmse_m"])
