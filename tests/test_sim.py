"""The simulator's truth agrees with its sensors: disparity, NDVI, vibration, change points, rates, determinism."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from groundmap.io.folder import FolderRecording
from groundmap.mapping.grid import MapGeometry
from groundmap.rig import Rig
from groundmap.sim import simulate
from groundmap.sim.render import Renderer
from groundmap.sim.rigs import STREAM_RATES_HZ, get_profile, make_rig
from groundmap.sim.scenario import TARGET_RMS_VERTICAL_ACCEL_MPS2, Material, get_scenario
from groundmap.sim.simulate import T0_NS, build_world
from groundmap.sim.truth import change_points, front_edge_points, rasters, truth_geometry, vibration_rms
from groundmap.stereo.rectify import StereoRectification


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "rec"
    return simulate(out, scenario="grass-to-paved", duration_s=1.2, profile="demo", seed=3)


@pytest.fixture(scope="module")
def world_g2p():  # type: ignore[no-untyped-def]
    """Terrain and motion of an 11 s grass-to-paved run (no rendering) and its truth rasters."""
    rig = make_rig(get_profile("demo"))
    terrain, motion = build_world(get_scenario("grass-to-paved"), 11.0, 0.005, 2, rig)
    geo = truth_geometry(terrain)
    return terrain, motion, geo, rasters(terrain, geo)


def test_every_stream_is_at_its_nominal_rate_within_one_percent(recording: Path) -> None:
    rec = FolderRecording(recording)
    summary = {s.name: s for s in rec.summary()}
    assert set(summary) == {"left", "right", "thermal", "visnir", "imu"}
    for name, s in summary.items():
        assert s.rate_hz is not None
        assert abs(s.rate_hz / STREAM_RATES_HZ[name] - 1.0) < 0.01, (name, s.rate_hz)
        assert not [i for i in s.issues if i.is_error]


def test_reader_recovers_true_time_from_sensor_stamps_and_clock_offsets(recording: Path) -> None:
    rec = FolderRecording(recording)
    index = np.loadtxt(recording / "truth" / "disparity" / "index.csv", delimiter=",", skiprows=1, dtype=np.int64)
    t_pairs = np.array([p.t_ns for p in rec.stereo_pairs()])
    # sensor stamp + offset = true capture time, up to the sub-ms stamp jitter
    assert np.all(np.abs(t_pairs[: index.shape[0]] - index[:, 1]) < 1_000_000)
    assert rec.rig is not None and len(set(rec.rig.clock_offsets_ns.values())) == 4


def test_rig_written_is_the_rig_used_to_render(recording: Path) -> None:
    rig = Rig.load(recording / "rig.yaml")
    assert rig.to_dict() == make_rig(get_profile("demo")).to_dict()
    assert Rig.load(recording / "truth" / "rig.yaml").to_dict() == rig.to_dict()
    # Re-render a truth disparity frame from the reloaded rig: bit-identical.
    terrain, motion = build_world(get_scenario("grass-to-paved"), 1.2, 0.005, 3, rig)
    index = np.loadtxt(recording / "truth" / "disparity" / "index.csv", delimiter=",", skiprows=1, dtype=np.int64)
    stamp, t_ns = index[2]
    pose = motion.interpolate([(t_ns - T0_NS) * 1e-9])[0] @ rig.vehicle_from_left
    again = Renderer(terrain, rig, get_profile("demo")).render_disparity(pose)
    saved = np.load(recording / "truth" / "disparity" / f"{stamp}.npy")
    np.testing.assert_array_equal(again, saved)


def test_warping_right_by_truth_disparity_reproduces_left_on_textured_ground(recording: Path) -> None:
    rig = Rig.load(recording / "rig.yaml")
    assert rig.stereo is not None
    rect = StereoRectification.from_rig(rig.stereo)
    index = np.loadtxt(recording / "truth" / "disparity" / "index.csv", delimiter=",", skiprows=1, dtype=np.int64)
    stamp = int(index[4, 0])
    left = cv2.imread(str(recording / "cam0" / "data" / f"{stamp}.png"))
    right = cv2.imread(str(recording / "cam1" / "data" / f"{stamp}.png"))
    lr, rr = rect.rectify(left, right)
    d = np.load(recording / "truth" / "disparity" / f"{stamp}.npy")
    assert d.dtype == np.float32 and d.shape == lr.shape[:2]
    h, w = d.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    warped = cv2.remap(rr, u - np.nan_to_num(d), v, cv2.INTER_LINEAR)
    ok = np.isfinite(d) & (u - np.nan_to_num(d) > 2) & (u < w - 2)
    ok[:5], ok[-5:] = False, False
    lg = cv2.cvtColor(lr, cv2.COLOR_BGR2GRAY).astype(np.float64)
    err = np.abs(lg - cv2.cvtColor(warped, cv2.COLOR_BGR2GRAY).astype(np.float64))[ok]
    unwarped = np.abs(lg - cv2.cvtColor(rr, cv2.COLOR_BGR2GRAY).astype(np.float64))[ok]
    assert ok.mean() > 0.8
    assert np.median(d[ok]) > 5.0  # ground 1-5 m away at f ~ 556 px, B = 40 mm
    assert err.mean() < 3.5, err.mean()  # sensor noise and interpolation only
    assert err.mean() < 0.4 * unwarped.mean()


def test_truth_rasters_have_the_documented_geometry_and_types(recording: Path) -> None:
    truth = recording / "truth"
    meta = yaml.safe_load((truth / "map.yaml").read_text())
    geo = MapGeometry.from_dict(meta["geometry"])
    mat = np.load(truth / "material.npy")
    assert mat.dtype == np.uint8 and mat.shape == geo.shape
    for name in ("elevation_m", "temperature_degc", "ndvi"):
        arr = np.load(truth / f"{name}.npy")
        assert arr.dtype == np.float32 and arr.shape == geo.shape
    assert meta["materials"][int(Material.GRASS)] == "grass"
    assert set(meta["expected_rms_vertical_accel_mps2"]) == {"grass"}


def test_ndvi_truth_is_above_0_6_on_grass_and_below_0_15_on_paved_road(world_g2p) -> None:  # type: ignore[no-untyped-def]
    _, _, _, r = world_g2p
    mat, nd, temp = r["material"], r["ndvi"], r["temperature_degc"]
    grass, paved = mat == Material.GRASS, mat == Material.PAVED
    assert grass.sum() > 1000 and paved.sum() > 1000
    assert nd[grass].min() > 0.6
    assert nd[paved].max() < 0.15
    assert np.median(temp[paved]) > np.median(temp[grass]) + 3.0  # paved road warmer than grass


def test_visnir_lines_on_grass_give_the_truth_ndvi(recording: Path) -> None:
    rec = FolderRecording(recording)
    cube, scale, wl = rec.visnir_cube()
    lines = np.asarray(cube[:64], dtype=np.float64) / scale  # the first half second: all on grass
    r670 = lines[:, :, int(np.argmin(np.abs(wl - 670)))]
    r800 = lines[:, :, int(np.argmin(np.abs(wl - 800)))]
    nd = (r800 - r670) / (r800 + r670)
    assert np.median(nd) > 0.6


def test_rms_vertical_acceleration_per_material_is_within_ten_percent_of_the_paper() -> None:
    rig = make_rig(get_profile("demo"))
    t = np.arange(0.0, 20.0, 1 / 128)
    found = {}
    for name, dur in (("grass-to-paved", 20.0), ("ploughed", 6.0)):
        _, motion = build_world(get_scenario(name), dur, 0.005, 1, rig)
        found.update(vibration_rms(motion, t[t <= dur]))
    for m, target in TARGET_RMS_VERTICAL_ACCEL_MPS2.items():
        assert abs(found[m.name.lower()] / target - 1.0) < 0.10, (m, found)


def test_recorded_imu_gives_the_truth_vertical_vibration(recording: Path) -> None:
    rec = FolderRecording(recording)
    imu = rec.imu()
    assert imu is not None and imu.quat_wxyz is not None
    from scipy.spatial.transform import Rotation

    q = imu.quat_wxyz
    f_earth = Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], axis=1)).apply(imu.accel_mps2)
    assert abs(np.median(f_earth[:, 2]) - 9.81) < 0.02  # specific force includes gravity, z up
    dyn = f_earth[:, 2] - 9.81
    truth = np.loadtxt(recording / "truth" / "imu_dynamic.csv", delimiter=",", skiprows=1, usecols=1)
    n = min(dyn.size, truth.size)
    assert np.sqrt(np.mean((dyn[:n] - truth[:n]) ** 2)) < 0.012  # accelerometer noise + bias only


def test_change_point_is_where_the_material_raster_changes_under_the_front_edge(world_g2p) -> None:  # type: ignore[no-untyped-def]
    terrain, motion, geo, r = world_g2p
    changes = change_points(terrain, motion, T0_NS, 11.0)
    assert [(c[3], c[4]) for c in changes] == [("grass", "paved")]
    t_change = (changes[0][0] - T0_NS) * 1e-9
    assert abs(t_change - 10.0) < 0.01  # the scenario puts the boundary 10 s ahead of the front edge
    mat = r["material"]

    def under_front_edge(t_s: float) -> set[int]:
        pts = front_edge_points(motion.interpolate([t_s]))[0]
        r, c, inside = geo.cell_of(pts[:, 0], pts[:, 1])
        assert inside.all()
        return {int(v) for v in mat[r, c]}

    assert under_front_edge(t_change - 0.03) == {int(Material.GRASS)}
    assert int(Material.PAVED) in under_front_edge(t_change + 0.03)


def test_same_seed_gives_the_same_recording_and_another_seed_does_not(tmp_path: Path) -> None:
    paths = [simulate(tmp_path / f"r{i}", scenario="tour", duration_s=0.3, seed=s) for i, s in enumerate((5, 5, 6))]

    def digest(p: Path) -> dict[str, bytes]:
        return {str(f.relative_to(p)): f.read_bytes() for f in sorted(p.rglob("*")) if f.is_file()}

    a, b, c = (digest(p) for p in paths)
    assert a == b
    assert len(a) == len(c)  # same streams and counts; stamps (file names) and pixels differ
    assert a["imu0/data.csv"] != c["imu0/data.csv"]


def test_unknown_scenario_profile_and_bad_duration_are_refused(tmp_path: Path) -> None:
    from groundmap.errors import InputError

    with pytest.raises(InputError, match="unknown scenario"):
        simulate(tmp_path / "x", scenario="moon")
    with pytest.raises(InputError, match="unknown profile"):
        simulate(tmp_path / "x", profile="huge")
    with pytest.raises(InputError, match="duration_s"):
        simulate(tmp_path / "x", duration_s=-1.0)
    assert not (tmp_path / "x").exists()
