"""``groundmap mosaic``: synthetic run folders (GeoTIFF layers written here) mosaicked, the weights, the coverage,
the offsets and the provenance asserted numerically; the CLI's one-line errors exact, and no FIELD_DIR left behind."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import rasterio
from plyfile import PlyData, PlyElement
from rasterio.transform import Affine
from rasterio.warp import Resampling, calculate_default_transform, reproject

from groundmap.cli.main import main
from groundmap.mosaic import MIN_ELEVATION_STD_M, mosaic_runs

CELL = 0.1
E0, N0 = 500_000.0, 5_000_000.0  # the top-left corner of run A's grid (EPSG:32633)


def _tif(path: Path, arr: np.ndarray, transform: Affine, crs: str | None, unit: str, geometry: dict | None = None):
    path.parent.mkdir(parents=True, exist_ok=True)
    bands = np.moveaxis(arr, -1, 0) if arr.ndim == 3 else arr[None].astype(np.float32)
    profile = {
        "driver": "GTiff",
        "height": bands.shape[1],
        "width": bands.shape[2],
        "count": bands.shape[0],
        "dtype": "uint8" if arr.ndim == 3 else "float32",
        "transform": transform,
    }
    if arr.ndim == 2:
        profile["nodata"] = float("nan")
    if crs is not None:
        profile["crs"] = crs
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(bands)
        dst.update_tags(unit=unit, **({"geometry": json.dumps(geometry)} if geometry else {}))
        dst.update_tags(1, unit=unit)


def make_run(
    root: Path,
    name: str,
    *,
    col0: int,
    cols: int,
    rows: int = 6,
    elevation: float | np.ndarray = 1.0,
    density: float | np.ndarray = 100.0,
    thermal: float = 20.0,
    start_s: float = 1_750_000_000.0,
    crs: str | None = "EPSG:32633",
    units: dict[str, str] | None = None,
    cloud_std_m: float | None = None,
) -> Path:
    """A run folder as `groundmap run` writes it, with layers on the grid of run A shifted by ``col0`` cells east.

    ``cloud_std_m``: also a cloud.ply whose points spread by that much in z about the elevation in every cell."""
    run = root / name
    u = {"elevation": "m", "density": "points/m^2", "thermal": "degC", "rgb": "8-bit sRGB", **(units or {})}
    t = Affine(CELL, 0.0, E0 + col0 * CELL, 0.0, -CELL, N0)
    shape = (rows, cols)
    elev = np.broadcast_to(np.asarray(elevation, dtype=np.float64), shape).copy()
    dens = np.broadcast_to(np.asarray(density, dtype=np.float64), shape).copy()
    geometry = {"x_min_m": 0.0, "y_max_m": rows * CELL, "cell_m": CELL, "rows": rows, "cols": cols}
    _tif(run / "layers" / "elevation.tif", elev, t, crs, u["elevation"], geometry)
    _tif(run / "layers" / "density.tif", dens, t, crs, u["density"], geometry)
    _tif(run / "layers" / "thermal.tif", np.where(np.isfinite(dens), thermal, np.nan), t, crs, u["thermal"], geometry)
    rgb = np.zeros((*shape, 3), np.uint8)
    rgb[np.isfinite(dens)] = (100, 150, 50)
    _tif(run / "layers" / "rgb.tif", rgb, t, crs, u["rgb"], geometry)
    (run / "trajectory.tum").write_text(f"# timestamp tx ty tz qx qy qz qw\n{start_s:.9f} 0 0 0 0 0 0 1\n")
    (run / "run.json").write_text(json.dumps({"complete": True, "recording_duration_s": 3.0}))
    if cloud_std_m is not None:
        # Two points per cell at the cell centre, elevation +- std/sqrt(2)*sqrt(2)/... : sample std = cloud_std_m
        r, c = np.nonzero(np.isfinite(elev) & np.isfinite(dens))
        x = (c + 0.5) * CELL
        y = rows * CELL - (r + 0.5) * CELL
        z = elev[r, c]
        half = cloud_std_m / np.sqrt(2.0)  # two points at z +- h have a sample std of h * sqrt(2)
        pts = np.zeros(2 * r.size, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
        pts["x"], pts["y"], pts["z"] = np.repeat(x, 2), np.repeat(y, 2), np.ravel(np.column_stack([z - half, z + half]))
        PlyData([PlyElement.describe(pts, "vertex")], text=False).write(str(run / "cloud.ply"))
    return run


def _read(path: Path) -> np.ndarray:
    with rasterio.open(path) as ds:
        return ds.read(1)


def test_coverage_is_the_union_and_weights_are_the_observations(tmp_path):
    a = make_run(tmp_path, "a", col0=0, cols=10, elevation=1.00, density=100.0, thermal=20.0, start_s=1000.0)
    b = make_run(tmp_path, "b", col0=6, cols=10, elevation=1.04, density=300.0, thermal=24.0, start_s=2000.0)
    out = tmp_path / "field"
    doc = mosaic_runs([a, b], out, report=False)
    assert doc["complete"] and doc["grid"]["cols"] == 16 and doc["grid"]["rows"] == 6
    with rasterio.open(out / "layers" / "elevation.tif") as ds:
        assert ds.crs.to_string() == "EPSG:32633"
        assert ds.transform == Affine(CELL, 0.0, E0, 0.0, -CELL, N0)
        elev = ds.read(1)
    thermal, density = _read(out / "layers" / "thermal.tif"), _read(out / "layers" / "density.tif")
    n_runs, mask = _read(out / "layers" / "n_runs.tif"), _read(out / "layers" / "run_mask.tif")
    dominant, latest = _read(out / "layers" / "dominant_run.tif"), _read(out / "layers" / "latest_start_s.tif")
    # coverage: every cell of the union (columns 0..15), none outside
    assert np.isfinite(elev).all() and (n_runs >= 1).all()
    only_a, both, only_b = np.s_[:, :6], np.s_[:, 6:10], np.s_[:, 10:]
    # one run only: that run's value
    assert np.allclose(elev[only_a], 1.00) and np.allclose(elev[only_b], 1.04)
    assert np.allclose(thermal[only_a], 20.0) and np.allclose(thermal[only_b], 24.0)
    # both: the observation-weighted mean (100 vs 300 points/m^2), density summed
    assert np.allclose(thermal[both], (20.0 * 100 + 24.0 * 300) / 400)
    assert np.allclose(elev[both], (1.00 * 100 + 1.04 * 300) / 400, atol=1e-6)  # no cloud: observations only
    assert np.allclose(density[both], 400.0) and np.allclose(density[only_a], 100.0)
    # provenance
    assert (mask[only_a] == 1).all() and (mask[both] == 3).all() and (mask[only_b] == 2).all()
    assert (n_runs[both] == 2).all() and (dominant[both] == 1).all() and (dominant[only_a] == 0).all()
    assert np.allclose(latest[only_a], 1000.0) and np.allclose(latest[both], 2000.0)
    assert any("no cloud.ply" in n for n in doc["notes"])
    runs_csv = (out / "runs.csv").read_text().splitlines()
    assert runs_csv[0].startswith("index,run,start_t_s,start_utc")
    assert runs_csv[1].split(",")[-1] == str(6 * 10) and runs_csv[2].split(",")[2] == "2000.000000"


def test_offsets_median_mad_and_overlap(tmp_path):
    bumps = np.zeros((6, 10))
    bumps[0, :] = 0.5  # one row of outliers in B: the median and MAD do not see them, the mean does
    a = make_run(tmp_path, "a", col0=0, cols=10, elevation=1.0)
    b = make_run(tmp_path, "b", col0=4, cols=10, elevation=1.02 + bumps)
    doc = mosaic_runs([a, b], tmp_path / "field", report=False)
    off = {(o["layer"], o["run"], o["against"]): o for o in doc["offsets"]}
    ob, oa, pair = off["elevation", 1, "others"], off["elevation", 0, "others"], off["elevation", 0, "1"]
    assert ob["n_cells"] == 36 and ob["overlap_m2"] == pytest.approx(36 * CELL**2)
    assert ob["median"] == pytest.approx(0.02, abs=1e-6) and ob["mad"] == pytest.approx(0.0, abs=1e-6)
    assert ob["mean"] == pytest.approx(0.02 + 0.5 * 6 / 36, abs=1e-6)
    assert oa["median"] == pytest.approx(-0.02, abs=1e-6) and pair["median"] == pytest.approx(-0.02, abs=1e-6)
    assert off["thermal", 1, "others"]["median"] == pytest.approx(0.0)
    assert ("rgb_luminance", 1, "others") in off and ("density", 1, "others") not in off
    csv_rows = (tmp_path / "field" / "offsets.csv").read_text().splitlines()
    assert csv_rows[0] == "layer,run,against,n_cells,overlap_m2,median,mad,mean"
    assert "elevation,1,others,36,0.36,0.02,0,0.103333" in csv_rows


def test_elevation_weighted_by_observations_and_spread(tmp_path):
    # Same observations; B's points spread 3x as much: B's weight is 1/9 of A's.
    a = make_run(tmp_path, "a", col0=0, cols=4, elevation=1.0, cloud_std_m=0.01)
    b = make_run(tmp_path, "b", col0=0, cols=4, elevation=1.1, cloud_std_m=0.03)
    doc = mosaic_runs([a, b], tmp_path / "field", report=False)
    elev = _read(tmp_path / "field" / "layers" / "elevation.tif")
    assert np.allclose(elev, (1.0 * 9 + 1.1 * 1) / 10, atol=1e-5)
    se = _read(tmp_path / "field" / "layers" / "elevation_se.tif")
    n = 100.0 * CELL**2  # observations in a cell
    assert np.allclose(se, 1 / np.sqrt(n / 0.01**2 + n / 0.03**2), rtol=1e-3)
    assert doc["notes"] == [] and "n / s^2" in doc["weighting"]["elevation"]
    assert MIN_ELEVATION_STD_M < 0.01


def test_runs_in_other_crs_and_off_grid_are_reprojected(tmp_path):
    a = make_run(tmp_path, "a", col0=0, cols=20, rows=20, elevation=2.0, thermal=10.0)
    # B: the same ground as a half-cell-shifted UTM grid, then as Web Mercator (reprojected here with GDAL)
    b = make_run(tmp_path, "b_utm", col0=0, cols=20, rows=20, elevation=2.0, thermal=30.0)
    src_t = Affine(CELL, 0.0, E0 + 0.5 * CELL, 0.0, -CELL, N0 - 0.5 * CELL)
    merc = tmp_path / "b"
    for layer in ("elevation", "density", "thermal"):
        with rasterio.open(b / "layers" / f"{layer}.tif") as ds:
            data = ds.read(1)
        t, w, h = calculate_default_transform(
            "EPSG:32633", "EPSG:3857", 20, 20, *rasterio.transform.array_bounds(20, 20, src_t)
        )
        dst = np.full((h, w), np.nan, np.float32)
        reproject(data, dst, src_transform=src_t, src_crs="EPSG:32633", dst_transform=t, dst_crs="EPSG:3857",
                  src_nodata=np.nan, dst_nodata=np.nan, resampling=Resampling.nearest)  # fmt: skip
        _tif(
            merc / "layers" / f"{layer}.tif",
            dst,
            t,
            "EPSG:3857",
            {"elevation": "m", "density": "points/m^2", "thermal": "degC"}[layer],
        )
    (merc / "run.json").write_text(json.dumps({"complete": True}))
    doc = mosaic_runs([a, merc], tmp_path / "field", report=False)
    assert doc["grid"]["crs"] == "EPSG:32633"
    assert doc["grid"]["cell_m"] == pytest.approx(CELL)  # the finest: A's (Mercator cells are ~1.4x larger)
    thermal = _read(tmp_path / "field" / "layers" / "thermal.tif")
    elev = _read(tmp_path / "field" / "layers" / "elevation.tif")
    mask = _read(tmp_path / "field" / "layers" / "run_mask.tif")
    inner = mask == 3
    assert inner.sum() > 300  # B lands on A: the overlap is most of the 400 cells
    assert np.allclose(elev[np.isfinite(elev)], 2.0, atol=1e-5)
    # equal densities: the mean of 10 and 30 where both, each alone elsewhere
    assert np.allclose(thermal[inner], 20.0, atol=0.2)
    assert np.allclose(thermal[mask == 1], 10.0) and np.allclose(thermal[mask == 2], 30.0, atol=1e-4)
    covered = np.isfinite(thermal)
    assert (covered == (mask > 0)).all()


def test_cli_writes_the_field_folder_and_report(tmp_path, capsys):
    a = make_run(tmp_path, "a", col0=0, cols=10, elevation=1.0)
    b = make_run(tmp_path, "b", col0=5, cols=10, elevation=1.01)
    out = tmp_path / "field"
    assert main(["mosaic", str(a), str(b), "--out", str(out), "-q"]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}: 2 runs, 15 x 6 cells of 0.1 m in EPSG:32633" in printed
    assert "run 1: elevation offset to the others +1.00 cm median, MAD 0.00 cm over 0.30 m^2" in printed
    doc = json.loads((out / "mosaic.json").read_text())
    assert doc["complete"] is True
    html = (out / "report.html").read_text()
    assert 'data-figure="layers"' in html and 'data-figure="elevation-offsets"' in html
    assert (out / "figures" / "elevation-offsets-hist.png").is_file()
    # a second call is refused without --overwrite, replaces the mosaic with it
    assert main(["mosaic", str(a), str(b), "--out", str(out), "-q"]) == 1
    assert (
        capsys.readouterr().err.strip()
        == f"groundmap: error: {out}: holds an earlier mosaic; pass --overwrite to replace it"
    )
    assert main(["mosaic", str(a), str(b), "--out", str(out), "-q", "--overwrite", "--no-report"]) == 0


def _no_output(out: Path) -> bool:
    return not out.exists() and not any(".groundmap-staging-" in p.name for p in out.parent.iterdir())


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("no_run_json", "{a}/run.json: missing (not a `groundmap run` output folder)"),
        ("no_layers", "{a}/layers: no layer GeoTIFFs (*.tif)"),
        (
            "no_crs",
            "{a}: the layers have no CRS (density.tif); georeference the run with GNSS or map.origin "
            "(docs/configuration.md)",
        ),
        (
            "units",
            "{b}/layers/thermal.tif: unit 'K', but {a}/layers/thermal.tif has 'degC'; layers of different units are "
            "not mosaicked",
        ),
        ("corrupt", "{b}/layers/elevation.tif: not a readable GeoTIFF"),
        ("twice", "{a}: given twice (as {a})"),
        ("crs", "--crs EPSG:4326: not a projected CRS (metres); the mosaic needs one"),
        ("cell", "--cell-m 0.0: must be a positive number of metres"),
        (
            "far",
            "the runs span 2000000 x 1 m, 120 M cells of 0.1 m (at most 100 M): not one field? (check their CRSs, "
            "or pass a coarser --cell-m)",
        ),
    ],
)
def test_bad_input_is_one_line_naming_the_file_and_nothing_is_written(tmp_path, capsys, case, message):
    a = make_run(tmp_path, "a", col0=0, cols=4, crs=None if case == "no_crs" else "EPSG:32633")
    b = make_run(tmp_path, "b", col0=2, cols=4, units={"thermal": "K"} if case == "units" else None)
    extra: list[str] = []
    if case == "no_run_json":
        (a / "run.json").unlink()
    elif case == "no_layers":
        for f in (a / "layers").iterdir():
            f.unlink()
    elif case == "corrupt":
        p = b / "layers" / "elevation.tif"
        p.write_bytes(p.read_bytes()[:300])
    elif case == "crs":
        extra = ["--crs", "EPSG:4326"]
    elif case == "cell":
        extra = ["--cell-m", "0"]
    elif case == "far":  # B 2000 km east of A (a wrong easting in its map.origin)
        b = make_run(tmp_path, "b2", col0=20_000_000, cols=4)
    runs = [str(a), str(a)] if case == "twice" else [str(a), str(b)]
    out = tmp_path / "field"
    assert main(["mosaic", *runs, "--out", str(out), "-q", *extra]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    expected = "groundmap: error: " + message.format(a=a, b=b)
    assert err == expected if case != "corrupt" else err.startswith(expected + " (")
    assert _no_output(out)


def test_a_rotated_run_is_resampled_north_up_and_gnss_heights_share_a_datum(tmp_path):
    # A: north-up. B: the same ground as a grid rotated 30 deg (map.origin heading 60), heights relative to an ENU
    # origin 0.25 m lower than A's (run.json georeference): on one datum they agree.
    a = make_run(tmp_path, "a", col0=0, cols=20, rows=20, elevation=1.0)
    b = make_run(tmp_path, "b", col0=0, cols=10, rows=10, elevation=1.25)
    rot = Affine.translation(E0 + 1.0, N0 - 1.0) @ Affine.rotation(30.0) @ Affine.scale(CELL, -CELL)
    for layer in ("elevation", "density", "thermal", "rgb"):
        p = b / "layers" / f"{layer}.tif"
        with rasterio.open(p) as ds:
            data, profile = ds.read(), ds.profile
        profile["transform"] = rot
        with rasterio.open(p, "w", **profile) as dst:
            dst.write(data)
            dst.update_tags(
                1, unit={"elevation": "m", "density": "points/m^2", "thermal": "degC", "rgb": "8-bit sRGB"}[layer]
            )
    (b / "run.json").write_text(
        json.dumps({"complete": True, "georeference": {"enu_origin": {"altitude_m": -0.25}, "crs": "EPSG:32633"}})
    )
    doc = mosaic_runs([a, b], tmp_path / "field", report=False)
    assert doc["runs"][1]["vertical_offset_m"] == -0.25
    with rasterio.open(tmp_path / "field" / "layers" / "elevation.tif") as ds:
        assert ds.transform.b == 0.0 and ds.transform.d == 0.0  # north up
        elev = ds.read(1)
    mask = _read(tmp_path / "field" / "layers" / "run_mask.tif")
    assert (mask == 3).sum() > 50
    assert np.allclose(elev[np.isfinite(elev)], 1.0, atol=1e-5)
    off = next(o for o in doc["offsets"] if o["layer"] == "elevation" and o["run"] == 1 and o["against"] == "others")
    assert off["median"] == pytest.approx(0.0, abs=1e-6)


def _window(rec: Path, out: Path, t0_s: float, t1_s: float) -> None:
    """The recording cut to [t0, t1) s from its first stereo frame: CSV rows kept, images linked, VIS-NIR cube cut
    (until the simulator has a two-passes scenario: two passes over the same ground from one drive)."""
    first = int((rec / "cam0" / "data.csv").read_text().splitlines()[1].split(",")[0])
    lo, hi = first + int(t0_s * 1e9), first + int(t1_s * 1e9)
    out.mkdir(parents=True)
    shutil.copy(rec / "rig.yaml", out / "rig.yaml")
    for s in ("cam0", "cam1", "thermal0", "imu0", "visnir0"):
        (out / s).mkdir()
        shutil.copy(rec / s / "sensor.yaml", out / s / "sensor.yaml")
        lines = (rec / s / "data.csv").read_text().splitlines()
        # the IMU from a little before the first frame: the run levels its world frame with the attitude there
        start = lo - (50_000_000 if s == "imu0" else 0)
        keep = [row for row in lines[1:] if start <= int(row.split(",")[0]) < hi]
        if s == "visnir0":
            hdr = (rec / s / "cube.hdr").read_text()
            dims = {k: int(re.search(rf"^{k} = (\d+)", hdr, re.M)[1]) for k in ("samples", "bands", "lines")}  # type: ignore[index]
            cube = np.fromfile(rec / s / "cube.bil", dtype="<u2").reshape(-1, dims["bands"], dims["samples"])
            cube[[int(row.split(",")[1]) for row in keep]].tofile(out / s / "cube.bil")
            (out / s / "cube.hdr").write_text(hdr.replace(f"lines = {dims['lines']}", f"lines = {len(keep)}"))
            keep = [f"{row.split(',')[0]},{k}" for k, row in enumerate(keep)]
        elif (rec / s / "data").is_dir():
            (out / s / "data").mkdir()
            for row in keep:
                name = row.split(",")[1]
                (out / s / "data" / name).symlink_to((rec / s / "data" / name).resolve())
        (out / s / "data.csv").write_text("\n".join([lines[0], *keep]) + "\n")


def _truth_pose(poses: np.ndarray, t_s: float) -> tuple[np.ndarray, float]:
    """Position and yaw (rad) of the true vehicle pose at ``t_s`` (TUM rows), linearly interpolated."""
    i = int(np.searchsorted(poses[:, 0], t_s))
    a, b = poses[i - 1], poses[i]
    f = (t_s - a[0]) / (b[0] - a[0])
    qx, qy, qz, qw = a[4:8]
    return a[1:4] + f * (b[1:4] - a[1:4]), float(np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy**2 + qz**2)))


@pytest.mark.slow
def test_two_passes_of_a_simulated_recording_agree_in_their_overlap(sim_recording, tmp_path):
    """Issue 19's bar on what exists today: two overlapping windows of one simulated drive, each a run of its own
    (its own world frame at its first pose), the second georeferenced from the true pose at its start (an exact
    'rtk-fixed' origin): the elevation offset in the overlap <= 2 cm median, the coverage the union of the runs."""
    from groundmap.pipeline_config import PipelineConfig
    from groundmap.runner import run_recording

    runs = []
    origin = {"crs": "EPSG:32633", "easting_m": E0, "northing_m": N0, "heading_deg": 90.0}
    poses = np.loadtxt(sim_recording / "truth" / "poses.tum", comments="#")
    for name, (t0, t1) in {"a": (0.0, 1.3), "b": (0.6, 2.1)}.items():
        _window(sim_recording, tmp_path / f"rec_{name}", t0, t1)
        if name == "b":  # B's world frame (its first pose, levelled) in A's, from the truth
            t_a = float((runs[0] / "trajectory.tum").read_text().splitlines()[1].split()[0])
            first_b = int((tmp_path / "rec_b" / "cam0" / "data.csv").read_text().splitlines()[1].split(",")[0])
            t_b = (
                t_a
                + (first_b - int((tmp_path / "rec_a" / "cam0" / "data.csv").read_text().splitlines()[1].split(",")[0]))
                * 1e-9
            )
            (pa, ya), (pb, yb) = _truth_pose(poses, t_a), _truth_pose(poses, t_b)
            d = pb - pa
            c, s = np.cos(-ya), np.sin(-ya)
            origin = {**origin, "easting_m": E0 + c * d[0] - s * d[1], "northing_m": N0 + s * d[0] + c * d[1],
                      "heading_deg": 90.0 - np.degrees(yb - ya)}  # fmt: skip
        cfg = PipelineConfig().updated({"map": {"origin": origin}, "run": {"figures": False}}, "test")
        run_recording(tmp_path / f"rec_{name}", tmp_path / f"run_{name}", config=cfg, progress=False)
        runs.append(tmp_path / f"run_{name}")
    out = tmp_path / "field"
    doc = mosaic_runs(runs, out, report=False)
    off = next(o for o in doc["offsets"] if o["layer"] == "elevation" and o["run"] == 1 and o["against"] == "others")
    assert off["overlap_m2"] > 2.0
    assert abs(off["median"]) <= 0.02
    with rasterio.open(out / "layers" / "elevation.tif") as m:
        mosaic, transform, crs = m.read(1), m.transform, m.crs
    union = np.zeros(mosaic.shape, dtype=bool)
    for run in runs:
        with rasterio.open(run / "layers" / "elevation.tif") as src:
            dst = np.full(mosaic.shape, np.nan, np.float32)
            reproject(src.read(1), dst, src_transform=src.transform, src_crs=src.crs, dst_transform=transform,
                      dst_crs=crs, src_nodata=np.nan, dst_nodata=np.nan, resampling=Resampling.nearest)  # fmt: skip
            union |= np.isfinite(dst)
    assert (np.isfinite(mosaic) == union).all()
