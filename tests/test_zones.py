"""`groundmap zones` (issue 21, deliverable 3): management zones of a simulated field with two soils recover them
(>= 90 % of the cells in the right zone), the criterion picks two zones, the agreed ZONES.gpkg/.tif/.json, the
minimum-area merging, and the CLI's one-line messages."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyogrio
import pytest
import rasterio
from rasterio.transform import Affine
from typer.testing import CliRunner

from conftest import load_benchmark
from groundmap.cli import zones as zones_cli
from groundmap.cli.main import app, main
from groundmap.eval.zones import fraction_right, zone_truth
from groundmap.prescription.zones import PALETTE, merge_small_pieces, preview_png, zones_from_folder

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def field(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The two-soils field (demo profile, its default 20.5 s: three lanes with U-turns), run with RTK GNSS."""
    root = tmp_path_factory.mktemp("two-soils")
    rec, out = root / "rec", root / "run"
    args = ["simulate", str(rec), "--scenario", "two-soils", "--seed", "7", "--gnss", "rtk-fixed"]
    assert main([*args, "--disparity-every", "1000"]) == 0
    assert main(["run", str(rec), "-o", str(out), "--set", "run.figures=false", "--quiet"]) == 0
    return rec, out


def test_two_zones_recover_the_two_soils(field, tmp_path):
    rec, run = field
    assert set(np.unique(np.load(rec / "truth" / "soils.npy"))) == {1, 2}
    out = tmp_path / "zones.gpkg"
    doc = zones_from_folder(run, out, zones=2)
    assert doc["k"] == 2 and doc["layers"] == ["ndvi", "elevation", "thermal"]
    assert fraction_right(out.with_suffix(".tif"), rec) >= 0.90  # issue 21's bar
    # the sandy knoll (drier, thinner sward) is the lower-NDVI zone 1 and the warmer one
    z1, z2 = doc["zones"]
    assert z1["ndvi_mean"] < z2["ndvi_mean"] and z1["thermal_mean"] > z2["thermal_mean"]
    zl, s = zone_truth(out.with_suffix(".tif"), rec)
    assert np.mean(s[zl == 1] == 2) > 0.8


def test_the_criterion_picks_two_zones_and_the_files_are_the_agreed_ones(field, tmp_path):
    rec, run = field
    out = tmp_path / "z" / "ZONES.gpkg"
    r = CliRunner().invoke(app, ["zones", str(run), "--layers", "ndvi,elevation,thermal", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert r.stdout.splitlines()[0] == f"wrote {out}: 2 zones (largest silhouette) of ndvi, elevation, thermal"
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["k"] == 2 and [c["k"] for c in doc["criterion"]] == [2, 3, 4, 5, 6]
    sil = {c["k"]: c["silhouette"] for c in doc["criterion"]}
    assert max(sil, key=sil.__getitem__) == 2
    assert fraction_right(out.with_suffix(".tif"), rec) >= 0.90
    info = pyogrio.read_info(out, layer="zones")
    cols = ["zone", "area_m2", "n_cells"] + [
        f"{n}_{s}" for n in ("ndvi", "elevation", "thermal") for s in ("mean", "std")
    ]
    assert list(info["fields"]) == cols
    assert info["geometry_type"] == "MultiPolygon" and info["features"] == 2
    _, _, _, fields = pyogrio.raw.read(out, layer="zones")
    zone, area, n_cells = fields[0], fields[1], fields[2]
    assert zone.dtype == np.int32 and list(zone) == [1, 2]
    assert n_cells.dtype == np.int64 and area.dtype == np.float64
    with rasterio.open(out.with_suffix(".tif")) as ds, rasterio.open(run / "layers" / "ndvi.tif") as ref:
        assert ds.dtypes[0] == "uint8" and ds.nodata == 0 and ds.crs == ref.crs and ds.transform == ref.transform
        z = ds.read(1)
        assert ds.colormap(1)[1][:3] != ds.colormap(1)[2][:3]
    cell_area = abs(ref.transform.a * ref.transform.e)
    assert np.allclose(area, [np.count_nonzero(z == 1) * cell_area, np.count_nonzero(z == 2) * cell_area])
    assert out.with_suffix(".png").stat().st_size > 0
    # again without --overwrite: refused, nothing changed; with it: replaced
    assert main(["zones", str(run), "-o", str(out), "-q"]) == 1
    assert main(["zones", str(run), "-o", str(out), "-q", "--overwrite", "--zones", "3"]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["k"] == 3


def test_pieces_below_the_minimum_area_are_merged_into_the_neighbour_they_share_most_border_with():
    lab = np.ones((20, 20), dtype=np.int32)
    lab[:, 10:] = 2
    lab[4:6, 2:4] = 2  # 4 cells of zone 2 inside zone 1: merged into 1
    lab[9:11, 9:11] = 3  # 4 cells of zone 3 on the boundary, 2 border cells with zone 1 and 2 with zone 2 ...
    lab[9:11, 11] = 3  # ... now 2 with 1, 4 with 2 (and 6 cells): merged into 2
    lab[15, 0] = 0  # no data stays no data
    out, merged, dropped = merge_small_pieces(lab, 10)
    assert merged == 2 and dropped == 0
    assert np.all(out[4:6, 2:4] == 1) and np.all(out[9:11, 9:12] == 2) and out[15, 0] == 0
    assert np.all(out[:, :9] == np.where(lab[:, :9] == 0, 0, 1))
    # every remaining piece is at least the minimum
    from scipy import ndimage

    for z in (1, 2):
        pieces, _ = ndimage.label(out == z)
        assert np.bincount(pieces.ravel())[1:].min() >= 10
    # an island with no neighbouring zone is dropped and counted
    iso = np.zeros((8, 8), dtype=np.int32)
    iso[1:3, 1:3] = 1
    iso[5:8, :] = 2
    out, merged, dropped = merge_small_pieces(iso, 5)
    assert dropped == 1 and merged == 0 and np.all(out[1:3, 1:3] == 0) and np.all(out[5:8] == 2)


def _tiny_field(root: Path, crs: str | None = "EPSG:32633", names: tuple[str, ...] = ("ndvi", "elevation")) -> Path:
    (root / "layers").mkdir(parents=True)
    rng = np.random.default_rng(1)
    for n in names:
        a = rng.normal(size=(40, 40)).astype(np.float32)
        a[:, 20:] += 5
        with rasterio.open(
            root / "layers" / f"{n}.tif", "w", driver="GTiff", height=40, width=40, count=1, dtype="float32",
            crs=crs, transform=Affine(0.1, 0, 500000, 0, -0.1, 4500000), nodata=np.nan,
        ) as ds:  # fmt: skip
            ds.write(a, 1)
    return root


def test_min_area_leaves_no_zone_piece_below_it(tmp_path):
    root = _tiny_field(tmp_path / "f")
    doc = zones_from_folder(root, tmp_path / "z.gpkg", zones=2, smooth_m=0, mode_m=0, min_area_m2=1.0)
    assert doc["k"] == 2
    from scipy import ndimage

    with rasterio.open(tmp_path / "z.tif") as ds:
        z = ds.read(1)
    for k in (1, 2):
        pieces, _ = ndimage.label(z == k)
        assert np.bincount(pieces.ravel())[1:].min() * 0.01 >= 1.0


def _err(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str]:
    capsys.readouterr()
    rc = main(argv)
    return rc, capsys.readouterr().err.strip()


def test_cli_messages(tmp_path, capsys, monkeypatch):
    good = _tiny_field(tmp_path / "good")
    rc, err = _err(capsys, ["zones", str(good), "--layers", "ndvi,thermal", "-o", str(tmp_path / "a.gpkg")])
    assert rc == 1
    assert err == (
        f"groundmap: error: {good / 'layers' / 'thermal.tif'}: layer 'thermal' missing (layers there: elevation, ndvi)"
    )
    nocrs = _tiny_field(tmp_path / "nocrs", crs=None)
    rc, err = _err(capsys, ["zones", str(nocrs), "-o", str(tmp_path / "b.gpkg")])
    assert rc == 1
    assert err == (
        f"groundmap: error: {nocrs / 'layers' / 'ndvi.tif'}: no CRS; zones need a georeferenced layer (GNSS or "
        "map.origin)"
    )
    disjoint = _tiny_field(tmp_path / "disjoint")
    for name, keep in (("elevation", True), ("ndvi", False)):
        with rasterio.open(disjoint / "layers" / f"{name}.tif", "r+") as ds:
            a = ds.read(1)
            if keep:
                a[:, :] = np.nan
                a[0, 0] = 1.0
            else:
                a[0, 0] = np.nan
            ds.write(a, 1)
    rc, err = _err(capsys, ["zones", str(disjoint), "-o", str(tmp_path / "c.gpkg"), "--smooth-m", "0"])
    assert rc == 1
    assert err == (
        f"groundmap: error: {disjoint / 'layers'}: no cell has every layer (ndvi, elevation) valid; choose other "
        "--layers"
    )
    assert not list(tmp_path.glob("*.gpkg")) and not list(tmp_path.glob(".*tmp*"))
    monkeypatch.setattr(zones_cli.importlib.util, "find_spec", lambda name: None)
    rc, err = _err(capsys, ["zones", str(good), "-o", str(tmp_path / "d.gpkg")])
    assert rc == 2
    assert err == "groundmap zones needs the fmis extra: pip install 'groundmap[fmis]'"


def test_zones_benchmark_sweeps_on_the_field(field):
    """benchmarks/bench_zones.py's sweep on the module's field (its smoke test: the simulation is shared)."""
    mod: Any = load_benchmark(Path(__file__).parents[1] / "benchmarks" / "bench_zones.py")
    rec, run = field
    rows = mod.sweep(rec, run, settings=[(0.5, 0.5)])
    assert [r["given"] for r in rows] == [1.0, 0.0] and rows[0]["zones"] == 2
    assert 0.9 <= rows[0]["right"] <= 1.0


def test_the_preview_names_each_zone_with_its_colour_below_the_map() -> None:
    z = np.zeros((200, 300), np.uint8)
    z[:, :100], z[:, 100:250], z[50:80, 260:290] = 1, 2, 3
    png = cv2.imdecode(np.frombuffer(preview_png(z, 0.5), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    strip = png[-22:]  # the swatch row under the legend strip
    for k in (1, 2, 3):
        assert (strip == np.asarray(PALETTE[k - 1], np.uint8)).all(axis=-1).sum() >= 14 * 14, k
    assert not (strip == np.asarray(PALETTE[3], np.uint8)).all(axis=-1).any()  # no swatch for a zone not there
