from __future__ import annotations

import numpy as np
import pytest

from groundmap.errors import ConfigError, InputError
from groundmap.io.writers import GeoOrigin, write_geotiff, write_json, write_ply
from groundmap.mapping.config import MapConfig
from groundmap.mapping.grid import MapGeometry, rasterize_mean
from groundmap.mapping.vibration_layer import rasterize_vibration_rms
from groundmap.pipeline_config import PipelineConfig, parse_assignment
from groundmap.report.figures import LayerView, layers_figure
from groundmap.report.html import Figure, Section, render


def test_geotiff_layer_keeps_values_nan_nodata_name_unit_and_geometry(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    g = MapGeometry(-1.0, 2.0, 0.05, 40, 60)
    a = np.random.default_rng(0).random((40, 60)).astype(np.float32)
    a[3, 4] = np.nan
    write_geotiff(tmp_path / "elevation.tif", a, g, name="elevation", unit="m", description="test")
    with rasterio.open(tmp_path / "elevation.tif") as src:
        b = src.read(1)
        assert src.dtypes == ("float32",)
        assert src.descriptions == ("elevation",)
        assert src.tags()["unit"] == "m" and src.tags(1)["unit"] == "m"
        assert src.transform.c == -1.0 and src.transform.f == 2.0 and src.transform.a == 0.05
        assert src.transform.e == -0.05
        # The cell centre of (row 3, col 4) maps back to the world point it came from.
        x, y = src.xy(3, 4)
        assert (x, y) == pytest.approx((-1.0 + 4.5 * 0.05, 2.0 - 3.5 * 0.05))
    assert np.isnan(b[3, 4]) and np.allclose(b[~np.isnan(b)], a[~np.isnan(a)])


def test_rgb_geotiff_is_three_uint8_bands(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    g = MapGeometry(0.0, 1.0, 0.1, 10, 10)
    rgb = np.random.default_rng(1).integers(0, 255, (10, 10, 3), dtype=np.uint8)
    write_geotiff(tmp_path / "rgb.tif", rgb, g, name="rgb", unit="8-bit")
    with rasterio.open(tmp_path / "rgb.tif") as src:
        assert src.count == 3 and src.dtypes == ("uint8",) * 3
        assert np.array_equal(np.moveaxis(src.read(), 0, -1), rgb)


def test_geotiff_with_origin_is_georeferenced(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    g = MapGeometry(0.0, 1.0, 0.1, 10, 10)
    o = GeoOrigin("EPSG:32633", 500000.0, 4500000.0, heading_deg=90.0)  # world x = east
    write_geotiff(tmp_path / "e.tif", np.zeros((10, 10), np.float32), g, name="e", unit="m", origin=o)
    with rasterio.open(tmp_path / "e.tif") as src:
        assert src.crs.to_epsg() == 32633
        x, y = src.transform @ (0, 0)
        assert (x, y) == pytest.approx((500000.0, 4500001.0))


def test_geotiff_refuses_a_layer_of_the_wrong_shape(tmp_path):
    with pytest.raises(InputError, match="does not match the map geometry"):
        write_geotiff(tmp_path / "x.tif", np.zeros((3, 3)), MapGeometry(0, 1, 0.1, 4, 4), name="x", unit="m")
    assert not list(tmp_path.iterdir())


def test_ply_has_xyz_colour_and_every_attribute(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    rng = np.random.default_rng(2)
    xyz = rng.normal(size=(100, 3))
    rgb = rng.integers(0, 255, (100, 3)).astype(np.float32)
    temp = rng.normal(20, 3, 100).astype(np.float32)
    attrs = {"rgb": rgb, "temperature_degc": temp, "spec": rng.random((100, 2))}
    assert write_ply(tmp_path / "c.ply", xyz, attrs) == 100
    ply = plyfile.PlyData.read(str(tmp_path / "c.ply"))
    v = ply["vertex"]
    names = [p.name for p in v.properties]
    assert names == ["x", "y", "z", "red", "green", "blue", "temperature_degc", "spec_0", "spec_1"]
    assert not ply.text
    assert np.allclose(v["x"], xyz[:, 0], atol=1e-6) and np.array_equal(v["red"], rgb[:, 0].astype(np.uint8))
    assert np.allclose(v["temperature_degc"], temp)


def test_json_writes_nan_as_null(tmp_path):
    import json

    write_json(tmp_path / "a.json", {"x": float("nan"), "y": np.float32(2.5), "z": [np.int64(3)]})
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": None, "y": 2.5, "z": [3]}


def test_rasterize_mean_averages_per_cell_and_leaves_empty_cells_nan():
    g = MapGeometry(0.0, 1.0, 0.5, 2, 2)
    r = rasterize_mean(g, [0.1, 0.2, 0.7, 5.0], [0.9, 0.8, 0.1, 0.0], [1.0, 3.0, 7.0, 100.0])
    assert r[0, 0] == pytest.approx(2.0) and r[1, 1] == pytest.approx(7.0)
    assert np.isnan(r[0, 1]) and np.isnan(r[1, 0])


def test_vibration_layer_is_rms_of_samples_under_the_footprint():
    g = MapGeometry.covering(-1.0, -1.0, 3.0, 1.0, 0.05)
    n = 200
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, 0, 3] = np.linspace(0.0, 2.0, n)  # drive 2 m along x
    a = np.where(np.arange(n) % 2 == 0, 0.1, -0.1)
    rms, count = rasterize_vibration_rms(g, T, a, 0.54, 0.70)
    r, c, _ = g.cell_of(np.array([1.0]), np.array([0.0]))
    assert rms[r[0], c[0]] == pytest.approx(0.1)
    assert count[r[0], c[0]] == pytest.approx(0.54 / 2.0 * n, rel=0.1)
    # Beyond the footprint's half width (0.35 m) nothing was placed.
    r, c, _ = g.cell_of(np.array([1.0]), np.array([0.5]))
    assert np.isnan(rms[r[0], c[0]]) and count[r[0], c[0]] == 0


def test_config_refuses_unknown_keys_and_wrong_types():
    with pytest.raises(ConfigError, match=r"config: map: unknown key\(s\) \['cel_m'\]"):
        PipelineConfig.from_dict({"map": {"cel_m": 0.1}})
    with pytest.raises(ConfigError, match="expected a number"):
        PipelineConfig.from_dict({"map": {"cell_m": "big"}})
    with pytest.raises(ConfigError, match=r"config: unknown key\(s\) \['mapp'\]"):
        PipelineConfig.from_dict({"mapp": {}})
    with pytest.raises(ConfigError, match=r"config: estimation.patch.emit: 'later' is not one of"):
        PipelineConfig.from_dict({"estimation": {"patch": {"emit": "later"}}})
    with pytest.raises(ConfigError, match=r"config: estimation.detector.feature: unknown key\(s\) \['treshold'\]"):
        PipelineConfig.from_dict({"estimation": {"detector": {"feature": {"treshold": 5}}}})
    with pytest.raises(ConfigError, match="must be > 0"):
        MapConfig(cell_m=0.0)


def test_a_section_given_in_part_keeps_the_runs_defaults_for_the_rest():
    run_default = PipelineConfig().stereo
    assert run_default.backend == "native-sgm" and run_default.ground_band  # the run's, not StereoConfig()'s
    part = PipelineConfig.from_dict({"stereo": {"max_depth_m": 4.0}})
    assert part.stereo == run_default.replace(max_depth_m=4.0)
    old = PipelineConfig.from_dict({"stereo": {"backend": "opencv-sgbm", "ground_band": False}}).stereo
    assert (old.backend, old.ground_band) == ("opencv-sgbm", False)


def test_a_configuration_of_the_old_layout_says_where_its_keys_moved(tmp_path):
    old = tmp_path / "old.yaml"
    old.write_text("estimation:\n  threshold: 5\nfusion:\n  footprint_width_m: 0.6\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"estimation.threshold is now estimation.detector.feature.threshold"):
        PipelineConfig.load(old)


def test_effective_config_round_trips_through_yaml(tmp_path):
    c = PipelineConfig.from_dict(
        {"map": {"cell_m": 0.05, "origin": {"crs": "EPSG:32633", "easting_m": 1.0}}, "run": {"stereo_every": 2}}
    )
    c.save(tmp_path / "config.yaml")
    c2 = PipelineConfig.load(tmp_path / "config.yaml")
    assert c2.to_dict() == c.to_dict()
    assert c2.map.cell_m == 0.05 and c2.map.origin is not None and c2.map.origin.crs == "EPSG:32633"


def test_report_is_self_contained_html():
    g = MapGeometry(0.0, 1.0, 0.1, 10, 20)
    png = layers_figure([LayerView("elevation", np.random.default_rng(0).random((10, 20)), "m")], g)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    page = render("t", [Section("s", ["<b>p</b>"], [(("a", "b"), [(1, 2.5)])], [Figure("f1", png, "cap <x>")])])
    assert "data:image/png;base64," in page and "cap &lt;x&gt;" in page
    assert "http://" not in page and "https://" not in page and "<script" not in page


def test_configuration_doc_lists_the_current_defaults():
    from pathlib import Path

    from groundmap.pipeline_config import configuration_doc

    doc = Path(__file__).parents[1] / "docs" / "configuration.md"
    assert doc.read_text() == configuration_doc(), (
        "regenerate: python -c 'from groundmap.pipeline_config import "
        'configuration_doc; open("docs/configuration.md", "w").write(configuration_doc())\''
    )


def test_visnir_bands_without_670_or_800_nm_skip_the_layer_with_a_message(rig):
    from groundmap.pipeline import Pipeline
    from groundmap.plan import plan_stages
    from groundmap.rig import VisNirScanner
    from groundmap.stage import Stage
    from groundmap.types import Sensor

    narrow = rig.replace(visnir=VisNirScanner(64, np.linspace(400.0, 650.0, 16), [10.0, 4.7], [150.0, 0.0]))
    sensors = {Sensor.STEREO, Sensor.VISNIR, Sensor.THERMAL}
    plan = plan_stages(sensors, narrow, PipelineConfig())
    assert not plan[Stage.VISNIR].used and plan[Stage.THERMAL].used
    assert "670" in plan[Stage.VISNIR].reason and "400.0-650.0 nm" in plan[Stage.VISNIR].reason
    p = Pipeline(narrow, sensors=sensors)
    assert p.visnir is None and p.thermal is not None
    assert any(w.startswith("visnir: skipped") for w in p.warnings.result())


def test_the_plan_says_why_each_stage_cannot_run(rig):
    """plan_stages is pure: every stage is planned, each skip with the reason a user can act on."""
    from groundmap.plan import plan_stages
    from groundmap.rig import Rig
    from groundmap.stage import Stage
    from groundmap.types import Sensor

    full = plan_stages(set(Sensor), rig, PipelineConfig())
    assert list(full) == list(Stage) and all(s.used for s in full.values())
    pose_only = plan_stages({Sensor.IMU, Sensor.ODOMETRY}, Rig(name="none"), PipelineConfig())
    assert [s for s, st in pose_only.items() if st.used] == [Stage.ODOMETRY, Stage.VIBRATION, Stage.ESTIMATION]
    assert pose_only[Stage.ODOMETRY].sensor is Sensor.ODOMETRY
    assert pose_only[Stage.STEREO].reason == "no stereo stream in the recording"
    imu_only = plan_stages({Sensor.IMU}, Rig(name="none"), PipelineConfig())
    assert (
        not imu_only[Stage.VIBRATION].used
        and "neither stereo nor external odometry" in imu_only[Stage.VIBRATION].reason
    )
    no_rig = plan_stages({Sensor.STEREO, Sensor.THERMAL}, Rig(name="none"), PipelineConfig())
    assert no_rig[Stage.STEREO].reason == "the rig has no stereo section"
    assert "calibrate thermal-stereo" in no_rig[Stage.THERMAL].reason


def test_a_set_error_names_the_assignment_and_the_key_once():
    text = "stereo.match_scale=2"
    with pytest.raises(ConfigError) as err:
        PipelineConfig().updated(parse_assignment(text), f"--set {text}")
    assert str(err.value) == (
        "--set stereo.match_scale=2: stereo.match_scale: must be a number within (0, 1], e.g. 0.5 "
        "(1 = full resolution), got 2.0"
    )
    text = "estimation.detector.feature.threshold=-3"
    with pytest.raises(ConfigError) as err:
        PipelineConfig().updated(parse_assignment(text), f"--set {text}")
    assert str(err.value).startswith(f"--set {text}: estimation.detector.feature: CUSUM threshold")
