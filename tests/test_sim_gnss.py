"""The simulator's GNSS receiver, the world's geodetic origin and the two-passes field (issue 19, deliverable 5).

The error statistics are measured on fixes written to a recording folder and read back (over a long synthetic
drive, no rendering); one short rendered run checks the whole command, and that adding the GNSS stream changes
no other stream's bytes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundmap.cli.main import main
from groundmap.geo import GeodeticPoint, utm_crs
from groundmap.io import open_recording
from groundmap.io.folder import FolderWriter
from groundmap.sim.gnss import (
    GNSS_CLOCK_OFFSET_NS,
    GNSS_MODELS,
    GeoFrame,
    GnssConfig,
    fix_times,
    simulate_gnss,
)
from groundmap.sim.rigs import get_profile, make_rig
from groundmap.sim.scenario import TWO_PASSES_OFFSET_M, get_scenario
from groundmap.sim.simulate import T0_NS, build_world, ground_coverage, write_gnss
from groundmap.sim.vehicle import Motion
from groundmap.types import FixType, FloatArray


def _drive(duration_s: float, speed_mps: float = 0.8) -> Motion:
    """A straight drive along world x with a gentle left curve, on a 10 Hz grid (only the poses are used)."""
    t = np.arange(-0.5, duration_s + 0.5, 0.01)
    yaw = 0.002 * t
    x, y = np.cumsum(speed_mps * np.cos(yaw)) * 0.01, np.cumsum(speed_mps * np.sin(yaw)) * 0.01
    T = np.tile(np.eye(4), (t.size, 1, 1))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    T[:, 0, 3], T[:, 1, 3] = x, y
    z = np.zeros((t.size, 3))
    return Motion(t, T, T, z, z, np.zeros(t.size, np.uint8), {})


def _record(tmp_path: Path, config: GnssConfig, duration_s: float, seed: int = 5, name: str = "rec") -> Path:
    """A recording folder with only the GNSS stream of ``config`` over a synthetic drive, plus its truth."""
    rig = make_rig(get_profile("demo"), (-0.15, 0.0, 0.65), GNSS_CLOCK_OFFSET_NS)
    writer = FolderWriter(tmp_path / name, rig, nominal_rates_hz={"gnss": config.rate_hz})
    write_gnss(writer, _drive(duration_s), duration_s, rig, config, GeoFrame(), np.random.SeedSequence(seed), T0_NS)
    return writer.close()


def _truth(rec: Path) -> dict[str, np.ndarray]:
    arr = np.genfromtxt(rec / "truth" / "gnss.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    return {k: np.asarray(arr[k]) for k in arr.dtype.names or ()}


def _written_errors(rec: Path) -> tuple[FloatArray, dict[str, np.ndarray]]:
    """(N, 3) ENU error of the fixes read back from gnss0/ against the error-free antenna positions of the truth."""
    track = open_recording(rec).gnss()
    assert track is not None
    truth = _truth(rec)
    assert np.array_equal(track.t_ns, truth["t_ns"])  # the reader applies the rig's GNSS clock offset
    enu = GeoFrame().geodetic_to_enu(np.stack([track.latitude_deg, track.longitude_deg, track.altitude_m], axis=1))
    err = enu - np.stack([truth["east_m"], truth["north_m"], truth["up_m"]], axis=1)
    return err, truth


def _h_rms(err: FloatArray) -> float:
    return float(np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2)))


def test_rtk_fixed_fixes_as_written_have_the_models_error(tmp_path: Path) -> None:
    rec = _record(tmp_path, GnssConfig(fix=FixType.RTK_FIXED), 600.0)
    err, truth = _written_errors(rec)
    assert err.shape[0] == 6000
    assert 0.01 <= _h_rms(err) <= 0.03  # ~2 cm horizontal
    assert 0.015 <= float(np.sqrt(np.mean(err[:, 2] ** 2))) <= 0.045  # ~3 cm vertical
    # the truth's error column is the error that was added (to 1 mm through the 9-decimal lat/lon)
    added = np.stack([truth["err_east_m"], truth["err_north_m"], truth["err_up_m"]], axis=1)
    assert np.max(np.abs(err - added)) < 1e-3
    track = open_recording(rec).gnss()
    assert track is not None
    m = GNSS_MODELS[FixType.RTK_FIXED]
    assert np.allclose(track.covariance_enu_m2[:, 0, 0], m.sigma_h_m**2)
    assert np.allclose(track.covariance_enu_m2[:, 2, 2], m.sigma_v_m**2)
    assert set(track.fix.tolist()) == {FixType.RTK_FIXED.rank}


@pytest.mark.parametrize(
    ("fix", "lo_m", "hi_m"), [(FixType.RTK_FLOAT, 0.1, 0.3), (FixType.DGPS, 0.35, 0.7), (FixType.SINGLE, 1.4, 2.8)]
)
def test_every_fix_type_has_its_size_of_error_and_it_is_time_correlated(fix: FixType, lo_m: float, hi_m: float) -> None:
    """Two simulated hours (the slow parts' time constants are one to two minutes): the horizontal RMS is the
    model's, and the error one second later is nearly the same (not white noise)."""
    t = fix_times(7200.0, 10.0)
    antenna = np.stack([0.8 * t, np.zeros_like(t), np.zeros_like(t)], axis=1)
    fixes = simulate_gnss(antenna, t, GnssConfig(fix=fix), GeoFrame(), np.random.SeedSequence(11))
    err = fixes.error_enu_m
    assert lo_m <= _h_rms(err) <= hi_m
    e = err[:, 0] - err[:, 0].mean()
    lag1s = float(np.sum(e[10:] * e[:-10]) / np.sum(e * e))
    assert lag1s > 0.8
    # written lat/lon/alt are the truth plus the error (pyproj's ENU both ways)
    back = GeoFrame().geodetic_to_enu(fixes.measured_lla)
    assert np.max(np.abs(back - (fixes.antenna_enu_m + err))) < 1e-6


def test_outages_leave_gaps_of_the_asked_length(tmp_path: Path) -> None:
    rec = _record(tmp_path, GnssConfig(fix=FixType.DGPS, outages=((10.0, 30.0), (50.0, 5.0))), 70.0)
    track = open_recording(rec).gnss()
    assert track is not None
    dt_s = np.diff(track.t_ns) * 1e-9
    gaps = np.sort(dt_s[dt_s > 0.15])
    # the step across a gap is its duration plus one fix period
    assert np.allclose(gaps, [5.1, 30.1], atol=1e-6)
    t_s = (track.t_ns - T0_NS) * 1e-9
    assert not np.any((t_s >= 10.0) & (t_s < 40.0)) and not np.any((t_s >= 50.0) & (t_s < 55.0))


def test_jumps_are_there_when_asked_and_change_nothing_else(tmp_path: Path) -> None:
    plain = _record(tmp_path, GnssConfig(fix=FixType.RTK_FIXED), 120.0, name="plain")
    jumpy = _record(tmp_path, GnssConfig(fix=FixType.RTK_FIXED, jumps=3), 120.0, name="jumpy")
    err_p, truth_p = _written_errors(plain)
    err_j, truth_j = _written_errors(jumpy)
    assert not truth_p["jump"].any()
    flag = truth_j["jump"].astype(bool)
    starts = np.flatnonzero(np.diff(np.concatenate([[0], flag.astype(int)])) == 1)
    assert 1 <= starts.size <= 3  # three jumps (two may overlap)
    assert np.all(np.hypot(err_j[flag, 0], err_j[flag, 1]) > 1.9)  # metres, where the noise is centimetres
    assert np.allclose(err_j[~flag], err_p[~flag], atol=1e-6)  # the noise draws do not depend on the jumps
    meta = json.loads((jumpy / "truth" / "gnss.json").read_text())
    assert len(meta["jumps_added"]) == 3


def test_a_fix_type_schedule_drops_rtk_fixed_to_float_and_back(tmp_path: Path) -> None:
    sched = ((20.0, FixType.RTK_FLOAT), (50.0, FixType.RTK_FIXED))
    rec = _record(tmp_path, GnssConfig(fix=FixType.RTK_FIXED, schedule=sched, tau_s=2.0), 80.0)
    err, truth = _written_errors(rec)
    t_s = (truth["t_ns"] - T0_NS) * 1e-9
    floating = (t_s >= 20.0) & (t_s < 50.0)
    assert set(truth["fix"][floating]) == {"rtk-float"} and set(truth["fix"][~floating]) == {"rtk-fixed"}
    assert _h_rms(err[floating]) > 5 * _h_rms(err[~floating])


def test_the_world_is_placed_on_the_earth_consistently() -> None:
    frame = GeoFrame()
    # world x is 30 deg east of north, y 30 deg north of west
    enu = frame.world_to_enu(np.array([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]))
    assert np.allclose(enu, [[5.0, 8.660254, 0.0], [-8.660254, 5.0, 0.0]], atol=1e-6)
    assert frame.crs == "EPSG:32633"
    # truth positions of a field-sized drive: to lat/lon/alt and back within 1 mm (pyproj both ways)
    rng = np.random.default_rng(3)
    world = rng.uniform([-50.0, -50.0, -1.0], [250.0, 50.0, 3.0], (2000, 3))
    lla = frame.world_to_geodetic(world)
    assert np.max(np.abs(frame.geodetic_to_world(lla) - world)) < 1e-3
    # the origin is the origin, and 100 m north is about 0.0009 deg of latitude
    assert np.allclose(frame.world_to_geodetic(np.zeros((1, 3)))[0], [41.0185, 16.8720, 140.0], atol=1e-9)
    north = frame.enu_to_geodetic(np.array([[0.0, 100.0, 0.0]]))[0]
    assert abs((north[0] - 41.0185) * 111_034.0 - 100.0) < 0.2
    assert utm_crs(-33.9, 18.4) == "EPSG:32734" and utm_crs(60.0, -0.5) == "EPSG:32630"


def test_georef_heading_and_origin_are_options(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    other = GeoFrame(GeodeticPoint(52.0, 5.5, 10.0), heading_deg=-100.0)
    assert other.crs == "EPSG:32631"
    assert np.allclose(
        other.world_to_enu(np.array([[1.0, 0.0, 0.0]]))[0], [-0.98480775, -0.17364818, 0.0]
    )  # sin, cos of the azimuth
    code = main(["simulate", str(tmp_path / "x"), "--gnss", "rtk-fixed", "--geo-origin", "41.0,abc"])
    assert code == 1
    assert capsys.readouterr().err.strip() == (
        "groundmap: error: --geo-origin '41.0,abc': expected LAT,LON[,ALT] in degrees and metres"
    )
    code = main(["simulate", str(tmp_path / "x"), "--gnss", "rtk-fixed", "--gnss-outage", "10-30"])
    assert code == 1
    assert capsys.readouterr().err.strip() == (
        "groundmap: error: --gnss-outage '10-30': expected START_S:DURATION_S in seconds, e.g. 10:30"
    )
    code = main(["simulate", str(tmp_path / "x"), "--gnss", "rtk"])
    assert code == 1
    assert capsys.readouterr().err.strip() == (
        "groundmap: error: --gnss 'rtk': unknown fix type (known: none|single|dgps|rtk-float|rtk-fixed)"
    )
    code = main(["simulate", str(tmp_path / "x"), "--pass", "2"])
    assert code == 1
    assert capsys.readouterr().err.strip() == (
        "groundmap: error: --pass 2: scenario grass-to-paved has one pass (use --scenario two-passes)"
    )
    assert not (tmp_path / "x").exists()


def test_two_passes_see_the_same_ground_and_overlap() -> None:
    prof = get_profile("demo")
    rig = make_rig(prof)
    field = get_scenario("two-passes")
    p1, p2 = field.pass_scenario(1), field.pass_scenario(2)
    # opposite directions, 0.5 m apart
    _, y1, yaw1 = p1.path(np.array([0.0, 8.0]), 20.0)
    _, y2, yaw2 = p2.path(np.array([0.0, 8.0]), 20.0)
    assert np.allclose(np.cos(yaw1 - yaw2), -1.0) and np.allclose(y2 - y1, TWO_PASSES_OFFSET_M)
    geo1, seen1 = ground_coverage(p1, 20.0, rig, prof)
    geo2, seen2 = ground_coverage(p2, 20.0, rig, prof)
    assert geo1 == geo2
    overlap = float(np.count_nonzero(seen1 & seen2) / np.count_nonzero(seen1 | seen2))
    assert overlap >= 0.65  # measured 0.71 (each pass sees 83 % of the other's ground)
    # the same terrain: one grid, the same heights, from the same seed; short runs of a 20 s field
    t1, _ = build_world(p1, 1.0, prof.terrain_cell_m, 4, rig, prof)
    t2, m2 = build_world(p2, 1.0, prof.terrain_cell_m, 4, rig, prof)
    assert t1.geometry == t2.geometry
    assert np.array_equal(t1.fields, t2.fields)
    assert np.allclose(m2.world_from_vehicle[512, :2, 3], [21.4, 0.5], atol=1e-9)  # t = 0 of pass 2


@pytest.mark.slow
def test_a_simulated_run_with_gnss_differs_from_one_without_only_by_the_gnss(tmp_path: Path) -> None:
    """Both recordings rendered (1 s, demo): every file of the run without GNSS is byte-identical in the run with
    it, but rig.yaml (the antenna and its clock); the GNSS files are the agreed format."""
    base = tmp_path / "none"
    with_gnss = tmp_path / "rtk"
    assert main(["simulate", str(base), "-s", "tour", "-d", "1", "--seed", "3", "-q"]) == 0
    args = ["simulate", str(with_gnss), "-s", "tour", "-d", "1", "--seed", "3", "-q", "--gnss", "rtk-fixed"]
    assert main([*args, "--gnss-outage", "0.4:0.2"]) == 0
    files = {str(f.relative_to(base)) for f in base.rglob("*") if f.is_file()}
    for name in sorted(files - {"rig.yaml", "truth/rig.yaml"}):
        assert (base / name).read_bytes() == (with_gnss / name).read_bytes(), name
    new = {str(f.relative_to(with_gnss)) for f in with_gnss.rglob("*") if f.is_file()} - files
    assert new == {"gnss0/data.csv", "gnss0/sensor.yaml", "truth/gnss.csv", "truth/gnss.json"}
    assert (with_gnss / "gnss0" / "data.csv").read_text().splitlines()[0] == (
        "#t_ns,latitude_deg,longitude_deg,altitude_m,cov_ee_m2,cov_nn_m2,cov_uu_m2,fix"
    )
    rec = open_recording(with_gnss)
    assert rec.rig.gnss is not None and np.allclose(rec.rig.gnss.lever_arm_vehicle_m, [-0.15, 0.0, 0.65])
    track = rec.gnss()
    assert track is not None and len(track) == 8  # 10 fixes in 1 s, 2 in the outage
    georef = json.loads((with_gnss / "truth" / "georef.json").read_text())
    assert georef["crs"] == "EPSG:32633" and georef["world_x_azimuth_deg"] == 30.0
    # the antenna's truth is the truth pose times the lever arm, on the written stamps' true times
    truth = _truth(with_gnss)
    poses = np.loadtxt(with_gnss / "truth" / "poses.tum")
    k = np.searchsorted(np.rint(poses[:, 0] * 1e9).astype(np.int64) - T0_NS, truth["t_ns"] - T0_NS)
    antenna = poses[k, 1:4] + Rotation.from_quat(poses[k, 4:8]).apply([-0.15, 0.0, 0.65])
    world = np.stack([truth["x_m"], truth["y_m"], truth["z_m"]], axis=1)
    assert np.max(np.linalg.norm(antenna - world, axis=1)) < 0.007  # within a pose step (7.8 ms at 0.8 m/s)
    frame = GeoFrame(GeodeticPoint(**georef["enu_origin"]), georef["world_x_azimuth_deg"])
    lla = np.stack([truth["latitude_deg"], truth["longitude_deg"], truth["altitude_m"]], axis=1)
    assert np.max(np.abs(frame.geodetic_to_world(lla) - world)) < 1e-3
    # the truth poses in UTM: the start at the origin's easting/northing, heading the grid azimuth of world x
    utm = np.loadtxt(with_gnss / "truth" / "poses_utm.csv", delimiter=",", skiprows=1)
    assert utm.shape[0] == poses.shape[0]
    origin = georef["origin_utm_m"]
    assert abs(utm[0, 1] - origin["easting"]) < 1e-3 and abs(utm[0, 2] - origin["northing"]) < 1e-3
    assert abs(utm[0, 6] - georef["world_x_grid_azimuth_deg"]) < 0.1  # 28.77 deg (30 minus the convergence)
