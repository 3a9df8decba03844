"""The finish step reads the point map out once (issue 16): take() empties the map into the arrays result() gives,
the point layers and the PLY writer work a chunk at a time and give what they gave over the whole map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from groundmap import native
from groundmap.geometry import Trajectory
from groundmap.io import writers
from groundmap.mapping import layers as lay
from groundmap.mapping import raster
from groundmap.mapping.config import MapConfig
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.pointmap import PointMap

METHODS = ["numpy", pytest.param("native", marks=pytest.mark.skipif(not native.available(), reason="no core"))]


def _fed(method: str, seed: int = 1) -> tuple[PointMap, PointMap]:
    """Two maps fed the same overlapping clouds (one attribute first seen half-way)."""
    rng = np.random.default_rng(seed)
    maps = PointMap(0.05, method=method), PointMap(0.05, method=method)  # type: ignore[arg-type]
    for i in range(12):
        p = rng.normal(size=(3000, 3)) * [2.0, 2.0, 0.1] + [0.3 * i, 0.0, 0.0]
        attrs = {"rgb": rng.integers(0, 256, (3000, 3)), "temperature_degc": rng.normal(20.0, 3.0, 3000)}
        if i >= 6:
            attrs["ndvi"] = rng.uniform(-1, 1, 3000)
        for m in maps:
            m.add(p, attrs)
    return maps


@pytest.mark.parametrize("method", METHODS)
def test_take_gives_the_arrays_of_result_in_the_same_order_and_empties_the_map(method: str) -> None:
    kept, taken = _fed(method)
    want, got = kept.result(), taken.take()
    assert len(taken) == 0 and len(got) == len(want) > 10_000
    assert np.array_equal(got.points_world, want.points_world)
    assert list(got.attributes) == list(want.attributes) == ["rgb", "temperature_degc", "ndvi", "count"]
    for name, a in want.attributes.items():
        b = got.attributes[name]
        assert b.shape == a.shape and b.dtype == a.dtype == np.float32, name
        assert np.array_equal(b, a, equal_nan=True), name
    # the emptied map starts again: a cloud is kept as it is, with the attribute columns it had
    got2 = (taken.add(np.zeros((1, 3)), {"rgb": [[1, 2, 3]]}), taken.take())[1]
    assert len(got2) == 1 and np.isnan(got2.attributes["ndvi"][0]) and got2.attributes["count"][0] == 1.0


def test_native_and_numpy_take_the_same_map() -> None:
    if not native.available():
        pytest.skip("no compiled core")
    a, b = _fed("numpy")[1].take(), _fed("native")[1].take()
    assert np.array_equal(a.points_world, b.points_world)
    assert all(np.allclose(a.attributes[k], b.attributes[k], equal_nan=True, atol=1e-4) for k in a.attributes)


@pytest.mark.parametrize("statistic", ["mean", "max", "min"])
def test_point_layers_in_chunks_equal_the_whole_map_rasterised_at_once(monkeypatch, statistic: str) -> None:
    rng = np.random.default_rng(3)
    n = 5000
    pts = rng.uniform(-1.0, 1.0, (n, 3)) * [1.0, 1.0, 0.2]
    pts[::97] = [50.0, 50.0, 0.0]  # outside the grid
    rgb = rng.uniform(0, 255, (n, 3)).astype(np.float32)
    rgb[::13, 1] = np.nan
    temp = rng.normal(20.0, 2.0, n).astype(np.float32)
    temp[::7] = np.nan
    g = MapGeometry.covering(-1.0, -1.0, 1.0, 1.0, 0.1)
    config = MapConfig(elevation_statistic=lay.ElevationStatistic(statistic))
    inputs = raster.LayerInputs(pts, rgb, temp, None, 0.0, np.zeros((0, 4, 4)), np.zeros(0), 1.0, 1.0)
    monkeypatch.setattr(raster, "POINT_CHUNK", 701)  # 8 chunks, cells split between them
    got = raster.map_layers(g, inputs, config)
    want = {
        "elevation": lay.rasterize_elevation(g, pts, statistic),
        "rgb": lay.rgb_to_uint8(lay.rasterize_rgb(g, pts, rgb))[0],
        "density": lay.rasterize_density(g, pts),
        "thermal": lay.rasterize_thermal(g, pts, temp),
    }
    assert set(got) == set(want)
    for name, w in want.items():
        layer, unit = got[name]
        assert layer.dtype == w.dtype and layer.shape == w.shape and unit, name
        assert np.array_equal(np.isnan(layer.astype(np.float64)), np.isnan(w.astype(np.float64))), name
        assert np.nanmax(np.abs(layer.astype(np.float64) - w)) <= 1e-6 * max(1.0, float(np.nanmax(np.abs(w)))), name


def test_map_geometry_per_axis_is_the_geometry_of_the_points_and_path_together() -> None:
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(20_000, 3)) * [5.0, 2.0, 0.1]
    pts[:20] = [400.0, -300.0, 0.0]  # far outliers the percentiles leave out
    T = np.tile(np.eye(4), (50, 1, 1))
    T[:, 0, 3] = np.linspace(0.0, 12.0, 50)
    T[3, 1, 3] = np.nan
    config = MapConfig()
    got = raster.map_geometry(pts, Trajectory(np.arange(50, dtype=np.int64), T), config, 1.0)
    xy = np.concatenate([pts[:, :2], T[:, :2, 3]])
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    lo, hi = np.percentile(xy, 0.05, axis=0), np.percentile(xy, 99.95, axis=0)
    fp = max(config.corridor_half_width_m, 1.0)
    want = MapGeometry.covering(lo[0] - fp, lo[1] - fp, hi[0] + fp, hi[1] + fp, config.cell_m, config.margin_m)
    assert got == want
    assert raster.map_geometry(np.zeros((0, 3)), None, config, 1.0) is None


def _ply_at_once(path: Path, xyz: np.ndarray, attrs: dict[str, np.ndarray], pos: str, comments: list[str]) -> None:
    """The cloud as the writer wrote it before it streamed: one structured array, plyfile's write."""
    fields = [("x", pos), ("y", pos), ("z", pos), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    fields += [("temperature_degc", "f4"), ("spec_0", "f4"), ("spec_1", "f4")]
    v = np.empty(xyz.shape[0], dtype=fields)
    for i, c in enumerate("xyz"):
        v[c] = xyz[:, i]
    for i, c in enumerate(("red", "green", "blue")):
        v[c] = np.clip(np.rint(attrs["rgb"][:, i]), 0, 255).astype(np.uint8)
    v["temperature_degc"] = attrs["temperature_degc"].astype(np.float32)
    for j in range(2):
        v[f"spec_{j}"] = attrs["spec"][:, j].astype(np.float32)
    el = PlyElement.describe(v, "vertex")
    PlyData([el], text=False, byte_order="<", comments=["groundmap point map", *comments]).write(str(path))


@pytest.mark.parametrize("offset_m", [0.0, 2e4])
def test_the_streamed_ply_is_byte_for_byte_the_cloud_written_at_once(tmp_path, monkeypatch, offset_m: float) -> None:
    rng = np.random.default_rng(5)
    n = 1000
    xyz = rng.normal(size=(n, 3)) + offset_m  # beyond 1e4 m positions are float64
    xyz[17] = np.nan
    attrs = {
        "rgb": rng.uniform(-5, 260, (n, 3)).astype(np.float32),
        "temperature_degc": rng.normal(20.0, 2.0, n),
        "spec": rng.uniform(size=(n, 2)).astype(np.float32),
    }
    monkeypatch.setattr(writers, "PLY_CHUNK", 333)
    assert writers.write_ply(tmp_path / "streamed.ply", xyz, attrs, comments=["frame: world"]) == n
    _ply_at_once(tmp_path / "at_once.ply", xyz, attrs, "f8" if offset_m else "f4", ["frame: world"])
    assert (tmp_path / "streamed.ply").read_bytes() == (tmp_path / "at_once.ply").read_bytes()
    back = PlyData.read(str(tmp_path / "streamed.ply"))["vertex"]
    assert back.count == n and np.allclose(back["x"][:5], xyz[:5, 0])
