"""Maps for any mount (issue 17, item 3): the mount geometry, ``auto`` depth limit and search, the rows skipped,
``groundmap rig show`` / ``rig export``, and a simulated car run mapping the road ahead."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import rasterio
import yaml
from matplotlib.path import Path as Polygon

from groundmap.cli.main import main
from groundmap.errors import ConfigError
from groundmap.eval.score_run import Truth, evaluate_run
from groundmap.geometry import OutOfRange, invert, make_transform
from groundmap.io.tum import read_tum
from groundmap.mapping.grid import MapGeometry
from groundmap.pipeline_config import PIPELINE_STEREO, PipelineConfig
from groundmap.rig import Rig
from groundmap.runner import run_recording
from groundmap.sim import simulate
from groundmap.sim.rigs import get_profile, make_rig
from groundmap.stereo import NativeSgm, StereoProcessor
from groundmap.stereo.band import ground_band_search
from groundmap.stereo.mount import (
    AUTO_FARTHEST_GROUND_MARGIN,
    AUTO_MIN_MAX_DEPTH_M,
    MountGeometry,
    resolve_stereo_config,
)
from groundmap.stereo.rectify import StereoRectification

DEMO = make_rig(get_profile("demo"))
CAR = make_rig(get_profile("car"))


def _resolved(rig: Rig) -> tuple[StereoRectification, float, int]:
    assert rig.stereo is not None
    rect = StereoRectification.from_rig(rig.stereo)
    c = resolve_stereo_config(PIPELINE_STEREO, rect, rig.vehicle_from_left)
    assert isinstance(c.max_depth_m, float) and isinstance(c.max_disparity_px, int)
    return rect, c.max_depth_m, c.max_disparity_px


def test_the_height_error_of_a_ground_point_is_h_z_dd_over_f_b() -> None:
    """Triangulate a ground point seen by the car rig with its disparity 0.1 px off: its height moves by
    h z dd / (f B) (docs/stereo.md "Mount geometry"), at the image centre and off to a corner."""
    m = MountGeometry.from_rig(CAR)
    fb = m.focal_px * m.baseline_m
    for u, v in ((m.K[0, 2], 250.0), (100.0, 360.0), (1100.0, 180.0)):
        z = float(m.ground_depth_m(np.array([u]), np.array([v]))[0])
        ray = np.linalg.inv(m.K) @ np.array([u, v, 1.0])
        d = fb / z
        p_moved = ray * fb / (d - 0.1)  # 0.1 px less disparity: farther along the same ray
        dh = abs(float(m.normal_cam @ (p_moved - ray * z)))
        assert dh == pytest.approx(m.height_error_m(z, 0.1), rel=0.01)  # first order in dd: 0.1/d < 1 %
        assert m.height_error_m(z, 0.1) == pytest.approx(m.camera_height_m * z * 0.1 / fb, rel=1e-12)


def test_auto_resolves_from_the_rig_and_keeps_the_rover_at_its_old_values() -> None:
    _, depth, max_d = _resolved(DEMO)
    assert (depth, max_d) == (AUTO_MIN_MAX_DEPTH_M, 64)  # 4.45 m for 2 cm: the floor keeps 5.0
    # The paper rig's 2 cm depth is 11.1 m, but its image sees ground only to 4.54 m (1 m up, 35 deg down): the
    # limit stops at 1.1x that, and the floor keeps today's 5.0 m.
    paper = make_rig(get_profile("paper"))
    m_paper = MountGeometry.from_rig(paper)
    assert m_paper.depth_for_height_error(0.02) == pytest.approx(0.02 * 1390 * 0.04 / 0.1, rel=0.01)
    farthest = m_paper.farthest_ground_depth_m()
    assert farthest is not None and AUTO_FARTHEST_GROUND_MARGIN * farthest < AUTO_MIN_MAX_DEPTH_M
    w = m_paper.size_px[0]
    corners = m_paper.ground_depth_m(np.array([0.0, w - 1.0]), np.array([0.0, 0.0]))
    assert farthest == pytest.approx(float(np.max(corners)), rel=1e-12)  # a plane's farthest point: a top corner
    _, depth, max_d = _resolved(paper)
    assert (depth, max_d) == (AUTO_MIN_MAX_DEPTH_M, 64)
    assert MountGeometry.from_rig(CAR).farthest_ground_depth_m() is None  # the horizon is in view: no cap
    rect, depth, max_d = _resolved(CAR)
    fb = rect.focal_px * rect.baseline_m
    assert depth == pytest.approx(0.02 * fb / (1.65 * 0.1), rel=1e-9)  # 47.0 m
    m = MountGeometry.from_rig(CAR)
    nearest = float(np.min(m.ground_depth_m(np.arange(1242.0), np.full(1242, 374.0))))
    assert max_d == 16 * math.ceil((fb / nearest + 4.0) / 16) == 96


def test_auto_needs_the_camera_above_the_ground() -> None:
    assert DEMO.stereo is not None
    rig = DEMO.replace(vehicle_from_left=make_transform(DEMO.vehicle_from_left[:3, :3], [0.2, 0.0, 0.0]))
    with pytest.raises(ConfigError) as err:
        StereoProcessor(rig, PIPELINE_STEREO)
    assert str(err.value) == (
        "stereo.max_depth_m: auto needs the left camera above the ground plane (it is 0.000 m above "
        "z_vehicle = 0.0 m: check rig.vehicle_from_left, or set stereo.max_depth_m to a number)"
    )
    StereoProcessor(
        rig, PIPELINE_STEREO.replace(max_depth_m=5.0, max_disparity_px=64, ground_band=False, ground_roi=False)
    )


def test_rows_that_cannot_contribute_are_not_searched() -> None:
    """The car's rows above the first one where a point 0.5 m above the ground can be within 47 m are skipped
    (that row computed by hand from the pitch); none of the rover's."""
    rect, depth, _ = _resolved(CAR)
    proc = StereoProcessor(CAR, PIPELINE_STEREO)
    first = int(np.argmax(proc.search.active_rows))
    m = MountGeometry.from_rectification(rect, CAR.vehicle_from_left)
    # the highest such point: 1.15 m below the camera at depth 47 m, i.e. atan(1.15 / 47) below the optical axis
    # tilted 5 deg (about: the rectification turns the axis by a fraction of a degree)
    v_hand = m.K[1, 2] - m.K[1, 1] * math.tan(math.radians(5.0) - math.atan(1.15 / depth))
    assert abs(first - v_hand) < 6
    assert not np.any(proc.search.active_rows[:first]) and np.all(proc.search.active_rows[first:])
    assert np.all(StereoProcessor(DEMO, PIPELINE_STEREO).search.active_rows)


def test_the_native_matcher_runs_only_on_the_rows_searched(tmp_path: Path) -> None:
    """Skipped rows come back NaN and cost nothing: the candidates searched shrink with the rows."""
    rng = np.random.default_rng(3)
    h, w = 160, 200
    left = rng.integers(0, 255, (h, w), dtype=np.uint8)
    right = np.roll(left, -8, axis=1)
    rect = StereoRectification.identity((w, h), 200.0, 0.1)
    cfg = PIPELINE_STEREO.replace(max_depth_m=None, max_disparity_px=32, ground_band=False, ground_roi=False)
    search = ground_band_search(rect, np.eye(4), cfg)
    sgm = NativeSgm(cfg)
    full = sgm.compute(left, right, search)
    n_full = sgm.candidates
    lo, hi = search.lo_px.copy(), search.hi_px.copy()
    hi[:100] = lo[:100] - 1
    part = sgm.compute(left, right, type(search)(lo, hi))
    assert np.all(np.isnan(part[:100]))
    assert np.nanmedian(part[110:, 40:]) == pytest.approx(8.0, abs=0.1)
    assert np.nanmedian(full[110:, 40:]) == pytest.approx(8.0, abs=0.1)
    assert sgm.candidates < 0.6 * n_full  # 60 of 160 rows plus 16 context rows


def test_rig_show_prints_the_demo_rig_as_computed_by_hand(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "rig.yaml"
    DEMO.save(path)
    assert main(["rig", "show", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    st = doc["stereo"]
    # make_rig: right camera centre at (0.040, 0.0004, -0.0003) m in the left frame; left camera 1.00 m above
    # the ground, pitched 35 deg down (sim/rigs.py)
    assert st["baseline_m"] == pytest.approx(math.sqrt(0.04**2 + 0.0004**2 + 0.0003**2), abs=1e-12)
    assert st["mount"]["height_m"] == pytest.approx(1.00, abs=1e-12)
    assert st["mount"]["pitch_down_deg"] == pytest.approx(35.0, abs=1e-9)
    assert st["mount"]["roll_deg"] == pytest.approx(0.0, abs=1e-9)
    fb = st["focal_px"] * st["baseline_m"]
    for cm, key in ((1, "1 cm"), (2, "2 cm"), (5, "5 cm")):
        assert st["depth_for_height_error_m"][key] == pytest.approx(cm / 100 * fb / (1.0 * 0.1), rel=1e-4)
    assert st["resolved"]["max_depth_m"] == 5.0 and st["resolved"]["max_disparity_px"] == 64
    # the near edge of the ground: the bottom row's ray, 35 + atan((479 - cy) / f) deg down from 1 m
    assert DEMO.stereo is not None
    v = (479 - DEMO.stereo.left.cy_px) / DEMO.stereo.left.fy_px
    assert st["ground_footprint"]["near_x_m"] == pytest.approx(
        0.20 + 1.0 / math.tan(math.radians(35) + math.atan(v)), abs=0.02
    )
    assert main(["rig", "show", str(path)]) == 0
    table = capsys.readouterr().out
    assert "35.00 deg" in table and "1.000 m" in table and "0.0400 m" in table


def test_rig_export_round_trips(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "rec"
    rec.mkdir()
    CAR.save(rec / "rig.yaml")
    (rec / "cam0").mkdir()
    out = tmp_path / "exported.yaml"
    assert main(["rig", "export", str(rec / "rig.yaml"), "-o", str(out)]) == 0
    assert capsys.readouterr().out == f"wrote {out}\n"
    back = Rig.load(out)
    assert back.to_dict() == CAR.to_dict()
    assert main(["rig", "export", str(rec / "rig.yaml"), "-o", str(out)]) == 1
    assert capsys.readouterr().err == f"groundmap: error: {out}: exists (pass --overwrite to replace it)\n"


def test_rig_export_of_a_recording_without_a_rig_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = simulate(tmp_path / "rec", scenario="road", duration_s=0.15, profile="car", seed=1)
    out = tmp_path / "rig.yaml"
    assert main(["rig", "export", str(rec), "-o", str(out)]) == 0
    assert Rig.load(out).to_dict() == Rig.load(rec / "rig.yaml").to_dict()
    (rec / "rig.yaml").unlink()
    capsys.readouterr()
    assert main(["rig", "export", str(rec), "-o", str(tmp_path / "again.yaml")]) == 1
    assert capsys.readouterr().err == (
        f"groundmap: error: {rec}: the recording has no rig (no rig.yaml and no calibration groundmap reads from "
        "it); write one (docs/rig.md) or import a Kalibr / OpenCV file with `groundmap rig export CALIB -o rig.yaml`\n"
    )
    assert not (tmp_path / "again.yaml").exists()


def visible_ground_coverage(run: Path, rec: Path, cell_m: float) -> tuple[float, dict[str, float]]:
    """The fraction of the truth ground cells inside the image's ground footprint within the automatic depth limit
    at some stereo frame (truth pose) that have a map elevation value; and that fraction by the nearest distance
    from which each cell was seen."""
    truth = Truth(rec)
    rig = Rig.load(rec / "rig.yaml")
    rect, limit, _ = _resolved(rig)
    corners = np.asarray(
        MountGeometry.from_rectification(rect, rig.vehicle_from_left).ground_footprint(limit)["corners_vehicle_m"]
    )
    est = read_tum(run / "trajectory.tum")
    w0 = np.asarray(json.loads((run / "run.json").read_text())["world_from_vehicle0"])
    assert truth.trajectory is not None and truth.geometry is not None
    truth_from_run = truth.trajectory.interpolate(est.t_ns[:1], OutOfRange.CLAMP)[0] @ invert(w0)
    g = truth.geometry
    X, Y = g.centres()
    xy = np.stack([X.ravel(), Y.ravel()], axis=1)
    nearest = np.full(xy.shape[0], np.inf)
    for T in truth.trajectory.interpolate(est.t_ns, OutOfRange.CLAMP):
        inside = Polygon(corners @ T[:2, :2].T + T[:2, 3]).contains_points(xy)
        dist = np.hypot(*((xy - T[:2, 3]) @ T[:2, :2]).T)
        nearest = np.where(inside, np.minimum(nearest, dist), nearest)
    elev = truth.raster("elevation_m").ravel()
    ground = np.isfinite(nearest) & np.isfinite(elev) & np.isin(truth.raster("material").ravel(), (1, 2, 3))
    with rasterio.open(run / "layers" / "elevation.tif") as src:
        layer, t = src.read(1), src.transform
        lg = MapGeometry(t.c, t.f, t.a, src.height, src.width)
    assert lg.cell_m == pytest.approx(cell_m)
    q = (
        np.stack([xy[ground, 0], xy[ground, 1], elev[ground], np.ones(int(ground.sum()))], axis=1)
        @ invert(truth_from_run).T
    )
    r, c, inside = lg.cell_of(q[:, 0], q[:, 1])
    has = inside & np.isfinite(layer[r, c])
    by = {}
    nd = nearest[ground]
    for lo, hi in ((0, 15), (15, 25), (25, 35), (35, 50)):
        sel = (nd >= lo) & (nd < hi)
        if sel.any():
            by[f"{lo}-{hi} m"] = float(has[sel].mean())
    return float(has.mean()), by


@pytest.mark.slow
def test_a_simulated_car_maps_the_road_ahead(tmp_path: Path) -> None:
    """2.5 s of the car on the road: a non-empty elevation layer of the ground ahead, scored by eval; coverage of
    the visible ground within the automatic depth limit (47 m) on 10 cm cells (a car's far pixel spans 6.5 cm
    across and its rows 1.9 m along the road: 2 cm cells cannot all be hit out there).

    Bar: at least 97 % of the ground cells seen from within 15 m have a value, at least 50 % of all the visible
    ground within the depth limit (measured 99.5 % and 56 % on 2 s runs; beyond 25 m the matcher's disparity
    error is 0.5-1 px, not the 0.1 px the limit is stated for, and half its pixels are invalid)."""
    rec = simulate(tmp_path / "car", scenario="road", duration_s=2.5, profile="car", seed=1)
    out = tmp_path / "run"
    cfg = PipelineConfig().updated({"map": {"cell_m": 0.1, "merge_cell_m": 0.1}, "run": {"figures": False}}, "test")
    run_recording(rec, out, config=cfg, progress=False)
    doc = json.loads((out / "run.json").read_text())
    assert doc["map_points"] > 100_000
    assert not [w for w in doc["warnings"] if "max_depth_m" in str(w)]
    metrics = evaluate_run(out, rec)
    elevation = metrics["layers"]["elevation"]
    assert elevation["cells_with_data"] > 50_000
    assert elevation["median_abs_error"] < 0.02
    overall, by = visible_ground_coverage(out, rec, 0.1)
    assert by["0-15 m"] >= 0.97, by
    assert overall >= 0.5, (overall, by)


def test_run_json_records_what_the_auto_stereo_keys_resolved_to(sim_run):
    """config.yaml keeps "auto"; run.json says what this rig made of it (the rover: today's 5 m and 64 px)."""
    cfg = yaml.safe_load((sim_run / "config.yaml").read_text())
    assert cfg["stereo"]["max_depth_m"] == "auto" and cfg["stereo"]["max_disparity_px"] == "auto"
    doc = json.loads((sim_run / "run.json").read_text())
    assert doc["stereo_resolved"] == {"max_depth_m": 5.0, "max_disparity_px": 64}
