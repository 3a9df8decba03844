"""``groundmap mosaic``: the layers of several runs of one field on one grid in one CRS (issue 19, docs/mosaic.md).

Reads run folders as ``groundmap run`` writes them (run.json, layers/*.tif with a CRS, cloud.ply and trajectory.tum
where present), resamples every layer of every run onto one north-up grid covering the union of the runs (the first
run's CRS or ``crs``; the finest input cell or ``cell_m``) and combines them cell by cell:

- ``density`` is summed (the union's points per m^2);
- the layers made of the stereo points (``rgb``, ``thermal``) are weighted by the run's observations in the cell,
  n = density x cell area;
- ``elevation`` by the inverse variance of each run's cell mean, n / s^2, with s the spread (standard deviation)
  of the run's points in its own cell, measured from its cloud.ply (no run writes an elevation spread layer; a run
  without cloud.ply gives weight n, said in the record);
- every other layer (VIS-NIR, NDVI, vibration: no per-cell count is written for them) with equal weight per run.

The time of each contribution is kept: per cell the set of runs seen (``run_mask``, bit i = run i), their number,
the run with most observations and the start time of the latest run; ``runs.csv`` is the table of runs (index,
folder, start time, CRS). ``offsets.csv``/``offsets.json``: for every run and layer, how far it disagrees with the
other runs where both have data (median, MAD of the differences, overlap area), and per pair of runs.

All of FIELD_DIR is written as one transaction (groundmap.atomic.StagedOutput): a bad input or an interrupt leaves
no FIELD_DIR behind.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rasterio
from matplotlib.figure import Figure as MplFigure
from plyfile import PlyData
from rasterio.crs import CRS
from rasterio.errors import RasterioError
from rasterio.transform import Affine
from rasterio.warp import Resampling, calculate_default_transform, reproject, transform_bounds

from groundmap import __version__
from groundmap.atomic import StagedOutput, atomic_path, atomic_write_text
from groundmap.errors import InputError
from groundmap.io.writers import write_json
from groundmap.mapping.catalog import LAYERS
from groundmap.mapping.grid import MapGeometry
from groundmap.report.figures import DEFAULT_CMAPS, LayerView, figure_png, layer_image_png, layers_figure, save_png
from groundmap.report.html import Figure, Section, write_report

FloatArray = npt.NDArray[np.float64]

#: What marks a folder as an earlier mosaic (``--overwrite`` replaces only such a folder).
MOSAIC_MARKERS = ("mosaic.json",)
#: Bits of the run_mask layer (uint32): one per run.
MAX_RUNS = 32
#: The largest grid mosaicked (each layer is held whole for every run: 8 bytes a cell a run).
MAX_CELLS = 100_000_000
#: The largest side of a figure, in cells.
MAX_FIGURE_CELLS = 3000
#: Layers weighted by the stereo points observed in the cell (made of those points).
POINT_LAYERS = ("elevation", "rgb", "thermal")
#: Layers whose values mean something only within their run: the terrain clusters of a run without a model are
#: numbered by that run's own clustering (cluster 2 of one run is not cluster 2 of another), and their probability.
PER_RUN_LAYERS = frozenset(n for n, info in LAYERS.items() if info.categorical) | {"terrain_probability"}
#: Floor of a cell's elevation spread (m): stereo points of a flat cell may agree to far below the depth noise, and
#: a zero spread would give that run all the weight.
MIN_ELEVATION_STD_M = 0.001
#: Provenance layers the mosaic adds (name -> unit, description).
PROVENANCE = {
    "n_runs": ("runs", "number of runs with data in the cell"),
    "run_mask": ("bits", "bit i set: run i (runs.csv) has data in the cell"),
    "dominant_run": ("run index", "the run with the most observations in the cell (-1: none)"),
    "latest_start_s": ("s (UNIX)", "start time of the latest run with data in the cell"),
    "elevation_se": ("m", "standard error of the mosaicked elevation (1/sqrt of the summed inverse variances)"),
}
#: The layers of the report's overview figure.
OVERVIEW = ("rgb", "elevation", "density", "thermal", "ndvi", "n_runs")
_LAYER_ORDER = ("rgb", "elevation", "density", "thermal", "ndvi", "vibration_rms")


@dataclass(frozen=True)
class LayerFile:
    """One GeoTIFF of a run: its path, unit, grid and CRS."""

    name: str
    path: Path
    unit: str
    bands: int
    crs: CRS
    transform: Affine
    shape: tuple[int, int]

    @property
    def cell_m(self) -> float:
        """The cell's width (a rotated grid's too: map.origin with a heading other than east)."""
        return float(math.hypot(self.transform.a, self.transform.d))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        t, (rows, cols) = self.transform, self.shape
        xs = [t.c, t.c + t.a * cols + t.b * rows, t.c + t.b * rows, t.c + t.a * cols]
        ys = [t.f, t.f + t.d * cols + t.e * rows, t.f + t.e * rows, t.f + t.d * cols]
        return (min(xs), min(ys), max(xs), max(ys))


@dataclass(frozen=True)
class RunInput:
    """One run folder as the mosaic reads it."""

    index: int
    path: Path
    layers: dict[str, LayerFile]
    start_t_s: float | None  # first stamp of trajectory.tum (the recording's clock: UNIX seconds for most sources)
    duration_s: float | None
    vertical_offset_m: float  # added to the elevation: the ENU origin's ellipsoidal height with GNSS, else 0
    cloud: Path | None
    geometry: MapGeometry | None  # the run's own grid in its world frame (the layers' "geometry" tag)

    @property
    def crs(self) -> CRS:
        return next(iter(self.layers.values())).crs

    @property
    def start_utc(self) -> str:
        if self.start_t_s is None:
            return ""
        return datetime.fromtimestamp(self.start_t_s, UTC).isoformat(timespec="milliseconds")


@dataclass(frozen=True)
class Grid:
    """The mosaic's north-up grid in ``crs``: top-left corner (x0, y1), square cells of ``cell_m``."""

    crs: CRS
    x0: float
    y1: float
    cell_m: float
    rows: int
    cols: int

    @property
    def transform(self) -> Affine:
        return Affine(self.cell_m, 0.0, self.x0, 0.0, -self.cell_m, self.y1)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    def geometry(self) -> MapGeometry:
        """The grid as a MapGeometry in CRS metres (for the report's figures)."""
        return MapGeometry(self.x0, self.y1, self.cell_m, self.rows, self.cols)

    def to_dict(self) -> dict[str, Any]:
        return {
            "crs": self.crs.to_string(),
            "x_min": self.x0,
            "y_max": self.y1,
            "cell_m": self.cell_m,
            "rows": self.rows,
            "cols": self.cols,
        }


@dataclass
class OffsetStats:
    """How far a run's layer disagrees with another (or with the weighted mean of all others) where both have data."""

    layer: str
    run: int
    against: str  # "others" or the other run's index
    n_cells: int
    overlap_m2: float
    median: float | None
    mad: float | None  # median absolute deviation from the median (not scaled)
    mean: float | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "layer": self.layer,
            "run": self.run,
            "against": self.against,
            "n_cells": self.n_cells,
            "overlap_m2": self.overlap_m2,
            "median": self.median,
            "mad": self.mad,
            "mean": self.mean,
        }


@dataclass
class MosaicResult:
    grid: Grid
    runs: list[RunInput]
    layers: dict[str, tuple[npt.NDArray[Any], str]]  # name -> (array on the grid, unit)
    offsets: list[OffsetStats]
    weighting: dict[str, str]
    notes: list[str] = field(default_factory=list)
    differences: dict[int, FloatArray] = field(default_factory=dict)  # run -> its elevation minus the others'


# ------------------------------------------------------------------------------------------------------ inputs
def _unit_of(ds: Any) -> str:
    return str(ds.tags(1).get("unit") or ds.tags().get("unit") or "")


def read_run(path: Path, index: int) -> RunInput:
    """A run folder's layers and records; :class:`InputError` naming the file for anything the mosaic cannot use."""
    run_json = path / "run.json"
    if not path.is_dir():
        raise InputError(f"{path}: no such run folder")
    if not run_json.is_file():
        raise InputError(f"{run_json}: missing (not a `groundmap run` output folder)")
    try:
        doc = json.loads(run_json.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"{run_json}: not a readable run record ({err})") from err
    if not isinstance(doc, dict) or doc.get("complete") is not True:
        raise InputError(f'{run_json}: not a complete run record (no "complete": true)')
    tifs = sorted((path / "layers").glob("*.tif"))
    if not tifs:
        raise InputError(f"{path / 'layers'}: no layer GeoTIFFs (*.tif)")
    layers: dict[str, LayerFile] = {}
    tag_geometry: str | None = None
    for tif in tifs:
        try:
            with rasterio.open(tif) as ds:
                ds.read(1, window=((0, 1), (0, 1)))  # a truncated file fails here, not halfway through the mosaic
                lf = LayerFile(tif.stem, tif, _unit_of(ds), ds.count, ds.crs, ds.transform, (ds.height, ds.width))
                tag_geometry = tag_geometry or ds.tags().get("geometry")
        except (RasterioError, OSError) as err:
            raise InputError(f"{tif}: not a readable GeoTIFF ({str(err).splitlines()[0]})") from err
        if lf.crs is None:
            raise InputError(
                f"{path}: the layers have no CRS ({tif.name}); georeference the run with GNSS or map.origin "
                "(docs/configuration.md)"
            )
        if not lf.crs.is_projected:
            raise InputError(f"{tif}: CRS {lf.crs.to_string()} is not projected (metres); the mosaic needs one")
        if lf.name == "rgb" and lf.bands != 3:
            raise InputError(f"{tif}: rgb has {lf.bands} bands, 3 expected")
        if lf.name != "rgb" and lf.bands != 1:
            raise InputError(f"{tif}: {lf.bands} bands, 1 expected")
        layers[lf.name] = lf
    crs = {lf.crs for lf in layers.values()}
    if len(crs) > 1:
        raise InputError(f"{path}: its layers are in different CRSs ({', '.join(sorted(c.to_string() for c in crs))})")
    start, duration = _start_time(path / "trajectory.tum"), doc.get("recording_duration_s")
    geo = doc.get("georeference")
    vertical = 0.0
    if isinstance(geo, dict) and isinstance(geo.get("enu_origin"), dict):
        vertical = float(geo["enu_origin"].get("altitude_m", 0.0))
    geometry = None
    if tag_geometry:
        try:
            geometry = MapGeometry.from_dict(json.loads(tag_geometry))
        except (InputError, json.JSONDecodeError):
            geometry = None
    cloud = path / "cloud.ply"
    return RunInput(
        index,
        path,
        layers,
        start,
        float(duration) if isinstance(duration, int | float) else None,
        vertical,
        cloud if cloud.is_file() else None,
        geometry,
    )


def _start_time(tum: Path) -> float | None:
    """The first stamp of a TUM trajectory (s), None without one."""
    try:
        with tum.open(encoding="utf-8") as fh:
            for line in fh:
                s = line.strip()
                if s and not s.startswith("#"):
                    return float(s.split()[0])
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return None


def check_units(runs: Sequence[RunInput]) -> dict[str, str]:
    """The unit of every layer name; :class:`InputError` when two runs give one layer different units."""
    units: dict[str, tuple[str, Path]] = {}
    for run in runs:
        for name, lf in run.layers.items():
            if name in units and units[name][0] != lf.unit:
                first, where = units[name]
                raise InputError(
                    f"{lf.path}: unit {lf.unit!r}, but {where} has {first!r}; layers of different units are not "
                    "mosaicked"
                )
            units.setdefault(name, (lf.unit, lf.path))
    return {k: v[0] for k, v in units.items()}


# ------------------------------------------------------------------------------------------------------- grid
def mosaic_grid(runs: Sequence[RunInput], crs: CRS | None = None, cell_m: float | None = None) -> Grid:
    """The north-up grid in ``crs`` (default: the first run's) covering every run's layers, at ``cell_m`` (default:
    the finest input cell, measured in ``crs``), aligned to the first run's grid so that runs on it are copied."""
    target = crs or runs[0].crs
    if not target.is_projected:
        raise InputError(f"--crs {target.to_string()}: not a projected CRS (metres); the mosaic needs one")
    lo_x, lo_y, hi_x, hi_y = math.inf, math.inf, -math.inf, -math.inf
    finest = math.inf
    anchor: tuple[float, float] | None = None
    for run in runs:
        for lf in run.layers.values():
            if lf.crs == target:
                b, cell = lf.bounds, lf.cell_m
                corner = (lf.transform.c, lf.transform.f)
            else:
                b = transform_bounds(lf.crs, target, *lf.bounds, densify_pts=21)
                t, _, _ = calculate_default_transform(lf.crs, target, lf.shape[1], lf.shape[0], *lf.bounds)
                cell = float(abs(t.a))
                corner = (b[0], b[3])
            lo_x, lo_y, hi_x, hi_y = min(lo_x, b[0]), min(lo_y, b[1]), max(hi_x, b[2]), max(hi_y, b[3])
            finest = min(finest, cell)
            anchor = anchor or corner
    cell = float(cell_m) if cell_m is not None else finest
    if not (cell > 0 and math.isfinite(cell)):
        raise InputError(f"--cell-m {cell_m}: must be a positive number of metres")
    assert anchor is not None
    ax, ay = anchor
    eps = 1e-6  # cell fractions: corners that agree to a micrometre are the same corner
    x0 = ax + math.floor((lo_x - ax) / cell + eps) * cell
    y1 = ay + math.ceil((hi_y - ay) / cell - eps) * cell
    cols = max(1, math.ceil((hi_x - x0) / cell - eps))
    rows = max(1, math.ceil((y1 - lo_y) / cell - eps))
    if rows * cols > MAX_CELLS:
        raise InputError(
            f"the runs span {cols * cell:.0f} x {rows * cell:.0f} m, {rows * cols / 1e6:.0f} M cells of {cell:g} m "
            f"(at most {MAX_CELLS / 1e6:.0f} M): not one field? (check their CRSs, or pass a coarser --cell-m)"
        )
    return Grid(target, x0, y1, cell, rows, cols)


def _aligned_offset(lf: LayerFile, grid: Grid) -> tuple[int, int] | None:
    """(row, col) of the layer's top-left cell in the grid when the layer lies on it exactly (same CRS and cell,
    corner on a grid corner): then resampling is a copy. None otherwise."""
    t = lf.transform
    if abs(t.b) > 1e-9 * grid.cell_m or abs(t.d) > 1e-9 * grid.cell_m:
        return None  # a rotated grid
    if lf.crs != grid.crs or abs(t.a - grid.cell_m) > 1e-9 * grid.cell_m or abs(t.e + grid.cell_m) > 1e-9 * grid.cell_m:
        return None
    c, r = (t.c - grid.x0) / grid.cell_m, (grid.y1 - t.f) / grid.cell_m
    if abs(c - round(c)) > 1e-6 or abs(r - round(r)) > 1e-6:
        return None
    return round(r), round(c)


def resample(lf: LayerFile, grid: Grid, *, categorical: bool = False) -> FloatArray:
    """The layer on the grid as float64 (bands, rows, cols), NaN where it has no data.

    A layer on the grid already (same CRS, cell and alignment) is copied. Otherwise GDAL's warper: bilinear for
    continuous layers (the numbers are means over an area, bilinear keeps their gradients and does not step at cell
    edges), nearest for colours (a mean of neighbouring colours is a colour no one saw) and when
    ``categorical``."""
    try:
        with rasterio.open(lf.path) as ds:
            src = ds.read().astype(np.float64)
            if lf.name == "rgb":  # no nodata in the uint8 colour file: the density says where a colour was seen
                density = lf.path.with_name("density.tif")
                if density.is_file():
                    with rasterio.open(density) as dd:
                        seen = np.isfinite(dd.read(1))
                    if seen.shape == src.shape[1:]:
                        src[:, ~seen] = np.nan
                else:
                    src[:, ~np.any(src > 0, axis=0)] = np.nan
    except (RasterioError, OSError) as err:
        raise InputError(f"{lf.path}: not a readable GeoTIFF ({str(err).splitlines()[0]})") from err
    return _resample_array(src, lf, grid, nearest=categorical or lf.name == "rgb")


def elevation_spread_m(run: RunInput) -> FloatArray | None:
    """Per cell of the run's own grid, the standard deviation of its map points' heights (m; NaN: no point), from
    cloud.ply; None without a cloud or the grid. One point in a cell: the run's median spread of the cells that
    have two or more."""
    if run.cloud is None or run.geometry is None:
        return None
    g = run.geometry
    try:
        vertex = PlyData.read(str(run.cloud), mmap=True)["vertex"].data
        x, y, z = (np.asarray(vertex[k], dtype=np.float64) for k in ("x", "y", "z"))
    except (OSError, ValueError, KeyError, IndexError) as err:
        raise InputError(f"{run.cloud}: not a readable point cloud ({err})") from err
    r, c, inside = g.cell_of(x, y)
    ok = inside & np.isfinite(z)
    flat = (r * g.cols + c)[ok]
    zz = z[ok]
    n = g.rows * g.cols
    k = np.bincount(flat, minlength=n).astype(np.float64)
    s1 = np.bincount(flat, weights=zz, minlength=n)
    mean = np.divide(s1, k, out=np.zeros(n), where=k > 0)
    s2 = np.bincount(flat, weights=(zz - mean[flat]) ** 2, minlength=n)  # about the cell mean: no cancellation
    std = np.full(n, np.nan)
    many = k >= 2
    std[many] = np.sqrt(s2[many] / (k[many] - 1))
    typical = float(np.median(std[many])) if many.any() else MIN_ELEVATION_STD_M
    std[k == 1] = typical
    spread: FloatArray = np.maximum(std, MIN_ELEVATION_STD_M).reshape(g.shape)
    return spread


def _spread_on_grid(run: RunInput, grid: Grid) -> FloatArray | None:
    """The run's elevation spread resampled like its elevation layer."""
    std = elevation_spread_m(run)
    lf = run.layers.get("elevation")
    if std is None or lf is None or std.shape != lf.shape:
        return None
    tmp = LayerFile("elevation_std", lf.path, "m", 1, lf.crs, lf.transform, lf.shape)
    on_grid: FloatArray = _resample_array(std[None], tmp, grid)[0]
    return on_grid


def _resample_array(src: FloatArray, lf: LayerFile, grid: Grid, *, nearest: bool = False) -> FloatArray:
    """(bands, rows, cols) on the layer's grid onto ``grid``: a copy where aligned, else GDAL's warper."""
    out = np.full((src.shape[0], *grid.shape), np.nan)
    off = _aligned_offset(lf, grid)
    if off is not None:
        r, c = off
        rr, cc = min(src.shape[1], grid.rows - r), min(src.shape[2], grid.cols - c)
        out[:, r : r + rr, c : c + cc] = src[:, :rr, :cc]
        return out
    for b in range(src.shape[0]):
        reproject(
            source=src[b],
            destination=out[b],
            src_transform=lf.transform,
            src_crs=lf.crs,
            dst_transform=grid.transform,
            dst_crs=grid.crs,
            src_nodata=np.nan,
            dst_nodata=np.nan,
            resampling=Resampling.nearest if nearest else Resampling.bilinear,
        )
    return out


# ------------------------------------------------------------------------------------------------------ mosaic
def _stats(d: FloatArray, layer: str, run: int, against: str, cell_area_m2: float) -> OffsetStats:
    d = d[np.isfinite(d)]
    if d.size == 0:
        return OffsetStats(layer, run, against, 0, 0.0, None, None, None)
    med = float(np.median(d))
    return OffsetStats(
        layer,
        run,
        against,
        int(d.size),
        float(d.size * cell_area_m2),
        med,
        float(np.median(np.abs(d - med))),
        float(d.mean()),
    )


def _luminance(rgb: FloatArray) -> FloatArray:
    """Rec. 601 luma of an (3, rows, cols) colour stack: the texture the offsets compare for colour."""
    return np.asarray(0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2], dtype=np.float64)


def build_mosaic(
    runs: Sequence[RunInput], grid: Grid, units: dict[str, str], say: Callable[[str], None] | None = None
) -> MosaicResult:
    """Every layer of the runs on ``grid`` with its weights, the provenance layers and the offsets."""
    log = say or (lambda s: None)
    cell_area = grid.cell_m**2
    n_runs = len(runs)
    notes: list[str] = []
    # Observations per cell and run (density x cell area): the weights of the point layers, and who saw a cell.
    obs = np.zeros((n_runs, *grid.shape))
    has_density = np.zeros(n_runs, dtype=bool)
    seen = np.zeros((n_runs, *grid.shape), dtype=bool)
    layers: dict[str, tuple[npt.NDArray[Any], str]] = {}
    offsets: list[OffsetStats] = []
    weighting: dict[str, str] = {}
    differences: dict[int, FloatArray] = {}
    density_sum = np.zeros(grid.shape)
    for run in runs:
        lf = run.layers.get("density")
        if lf is None:
            continue
        d = resample(lf, grid)[0]
        ok = np.isfinite(d)
        obs[run.index][ok] = d[ok] * cell_area
        density_sum[ok] += d[ok]
        has_density[run.index] = True
        seen[run.index] |= ok
    if has_density.any():
        any_density = np.zeros(grid.shape, dtype=bool)
        for run in runs:
            if has_density[run.index]:
                any_density |= obs[run.index] > 0
        layers["density"] = (np.where(any_density, density_sum, np.nan).astype(np.float32), units.get("density", ""))
        weighting["density"] = "sum of the runs' densities"
    names = sorted({n for r in runs for n in r.layers} - {"density"} - PER_RUN_LAYERS, key=_order)
    if skipped := sorted({n for r in runs for n in r.layers} & PER_RUN_LAYERS):
        notes.append(f"not mosaicked: {', '.join(skipped)} (each run's own unsupervised terrain clusters)")
    se = None
    spread_everywhere = True
    for name in names:
        log(f"mosaic: {name}")
        values: list[FloatArray | None] = []
        weights: list[FloatArray | None] = []
        for run in runs:
            lf = run.layers.get(name)
            if lf is None:
                values.append(None)
                weights.append(None)
                continue
            v = resample(lf, grid)
            if name == "elevation" and run.vertical_offset_m:
                v = v + run.vertical_offset_m
            valid = np.all(np.isfinite(v), axis=0)
            seen[run.index] |= valid
            if name in POINT_LAYERS and has_density[run.index]:
                w = obs[run.index].copy()
                if name == "elevation":
                    spread = _spread_on_grid(run, grid)
                    if spread is None:
                        spread_everywhere = False
                        notes.append(
                            f"run {run.index} ({run.path}): no cloud.ply, its elevation weighted by observations only"
                        )
                    else:
                        # a resampled edge cell may have an elevation but no spread: the run's typical spread there
                        typical = float(np.nanmedian(spread)) if np.isfinite(spread).any() else MIN_ELEVATION_STD_M
                        w = w / np.where(np.isfinite(spread), spread, typical) ** 2
            else:
                w = np.ones(grid.shape)
                spread_everywhere = spread_everywhere and name != "elevation"
            w = np.where(valid & (w > 0), w, 0.0)
            values.append(v)
            weights.append(w)
        weighting[name] = (
            "inverse variance of the cell mean, n / s^2 (n observations, s the points' spread from cloud.ply)"
            if name == "elevation"
            else "observations in the cell (density x cell area)"
            if name in POINT_LAYERS
            else "equal per run (no per-cell count for this layer)"
        )
        bands = next(v.shape[0] for v in values if v is not None)
        s_wv = np.zeros((bands, *grid.shape))
        s_w = np.zeros(grid.shape)
        for vv, ww in zip(values, weights, strict=True):
            if vv is not None and ww is not None:
                s_wv += np.nan_to_num(vv) * ww
                s_w += ww
        has = s_w > 0
        mosaic = np.full((bands, *grid.shape), np.nan)
        mosaic[:, has] = s_wv[:, has] / s_w[has]
        if name == "rgb":
            img = np.zeros((*grid.shape, 3), dtype=np.uint8)
            img[has] = np.clip(np.rint(np.moveaxis(mosaic, 0, -1)[has]), 0, 255).astype(np.uint8)
            layers[name] = (img, units.get(name, ""))
        else:
            layers[name] = (mosaic[0].astype(np.float32), units.get(name, ""))
        if name == "elevation" and spread_everywhere:
            se = np.where(has, 1.0 / np.sqrt(np.where(has, s_w, 1.0)), np.nan)
        offsets.extend(_layer_offsets(name, values, weights, cell_area, differences))
    if se is not None:
        layers["elevation_se"] = (se.astype(np.float32), PROVENANCE["elevation_se"][0])
    layers.update(_provenance(runs, seen, obs, grid))
    return MosaicResult(grid, list(runs), layers, offsets, weighting, notes, differences)


def _layer_offsets(
    name: str,
    values: list[FloatArray | None],
    weights: list[FloatArray | None],
    cell_area: float,
    differences: dict[int, FloatArray],
) -> list[OffsetStats]:
    """Per run: its layer minus the weighted mean of the other runs where both have data; per pair: the difference.
    Colour is compared as luminance; density is not compared (more points are not a disagreement)."""
    label = "rgb_luminance" if name == "rgb" else name
    scalar = [None if v is None else (_luminance(v) if name == "rgb" else v[0]) for v in values]
    out: list[OffsetStats] = []
    present = [i for i, v in enumerate(scalar) if v is not None]
    if len(present) < 2:
        return out
    pairs = [(i, v, w) for i, (v, w) in enumerate(zip(scalar, weights, strict=True)) if v is not None and w is not None]
    shape = pairs[0][1].shape
    s_wv, s_w, n_valid = np.zeros(shape), np.zeros(shape), np.zeros(shape, dtype=np.int64)
    for _, v, w in pairs:
        s_wv += np.nan_to_num(v) * w
        s_w += w
        n_valid += w > 0
    for i, v, w in pairs:
        mine = w > 0
        both = mine & (n_valid >= 2)
        d = np.full(v.shape, np.nan)
        rest_w = s_w[both] - w[both]
        d[both] = v[both] - (s_wv[both] - v[both] * w[both]) / np.where(rest_w > 0, rest_w, np.nan)
        out.append(_stats(d, label, i, "others", cell_area))
        if name == "elevation":
            differences[i] = d
    for a_idx, (i, vi, wi) in enumerate(pairs):
        for j, vj, wj in pairs[a_idx + 1 :]:
            both = (wi > 0) & (wj > 0)
            out.append(_stats(np.where(both, vi - vj, np.nan), label, i, str(j), cell_area))
    return out


def _provenance(
    runs: Sequence[RunInput], seen: npt.NDArray[np.bool_], obs: FloatArray, grid: Grid
) -> dict[str, tuple[npt.NDArray[Any], str]]:
    bits = (np.uint32(1) << np.arange(len(runs), dtype=np.uint32))[:, None, None]
    mask = np.bitwise_or.reduce(np.where(seen, bits, np.uint32(0)), axis=0).astype(np.uint32)
    count = seen.sum(axis=0).astype(np.uint8)
    # The run with the most observations; where no run has a density, the first run that saw the cell.
    score = np.where(seen, obs + 1e-12, -1.0)
    dominant = np.where(count > 0, np.argmax(score, axis=0), -1).astype(np.int16)
    starts = np.asarray([np.nan if r.start_t_s is None else r.start_t_s for r in runs], dtype=np.float64)
    latest = np.where(seen, starts[:, None, None], -np.inf).max(axis=0)
    latest[~np.isfinite(latest)] = np.nan
    return {
        "n_runs": (count, PROVENANCE["n_runs"][0]),
        "run_mask": (mask, PROVENANCE["run_mask"][0]),
        "dominant_run": (dominant, PROVENANCE["dominant_run"][0]),
        "latest_start_s": (latest, PROVENANCE["latest_start_s"][0]),
    }


def _order(name: str) -> tuple[int, str]:
    return (_LAYER_ORDER.index(name) if name in _LAYER_ORDER else 99, name)


# ------------------------------------------------------------------------------------------------------ outputs
def write_layer(path: Path, arr: npt.NDArray[Any], grid: Grid, *, name: str, unit: str, description: str) -> None:
    """One mosaicked layer as a north-up GeoTIFF in the grid's CRS: float layers float32 NaN nodata (float64 for
    times), rgb 3-band uint8, provenance integers with their own nodata."""
    if arr.ndim == 3:
        bands, dtype, nodata = np.moveaxis(arr, -1, 0), "uint8", None
    elif arr.dtype == np.float64:
        bands, dtype, nodata = arr[None], "float64", float("nan")
    elif arr.dtype.kind == "f":
        bands, dtype, nodata = arr[None].astype(np.float32), "float32", float("nan")
    else:
        bands, dtype = arr[None], str(arr.dtype)
        nodata = -1 if arr.dtype.kind == "i" else None
    profile: dict[str, Any] = {
        "driver": "GTiff",
        "height": grid.rows,
        "width": grid.cols,
        "count": bands.shape[0],
        "dtype": dtype,
        "transform": grid.transform,
        "crs": grid.crs,
        "compress": "deflate",
    }
    if nodata is not None:
        profile["nodata"] = nodata
    with atomic_path(path) as tmp, rasterio.open(tmp, "w", **profile) as dst:
        dst.write(bands)
        dst.update_tags(layer=name, unit=unit, description=description, software="groundmap mosaic")
        for b in range(1, bands.shape[0] + 1):
            dst.update_tags(b, unit=unit)
            dst.set_band_description(b, name if bands.shape[0] == 1 else f"{name} {('red', 'green', 'blue')[b - 1]}")


def _description(name: str) -> str:
    if name in PROVENANCE:
        return PROVENANCE[name][1]
    base = LAYERS.get(name) or LAYERS.get(name.rsplit("_", 1)[0])
    return f"mosaic: {base.description}" if base else "mosaic layer"


def write_mosaic(result: MosaicResult, out: Path, doc: dict[str, Any]) -> list[str]:
    """Layers, runs.csv, offsets.csv/json into ``out`` (a staging folder). Returns the paths written."""
    written: list[str] = []
    for name, (arr, unit) in result.layers.items():
        p = out / "layers" / f"{name}.tif"
        write_layer(p, arr, result.grid, name=name, unit=unit, description=_description(name))
        written.append(f"layers/{name}.tif")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["index", "run", "start_t_s", "start_utc", "duration_s", "crs", "cell_m", "vertical_offset_m", "cells"])
    seen = result.layers["run_mask"][0]
    for r in result.runs:
        cells = int(np.count_nonzero(seen & np.uint32(1 << r.index)))
        cell = min(lf.cell_m for lf in r.layers.values())
        w.writerow(
            [r.index, str(r.path), "" if r.start_t_s is None else f"{r.start_t_s:.6f}", r.start_utc,
             "" if r.duration_s is None else f"{r.duration_s:.3f}", r.crs.to_string(), f"{cell:g}",
             f"{r.vertical_offset_m:g}", cells]
        )  # fmt: skip
    atomic_write_text(out / "runs.csv", buf.getvalue())
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["layer", "run", "against", "n_cells", "overlap_m2", "median", "mad", "mean"])
    for o in result.offsets:
        w.writerow(
            [o.layer, o.run, o.against, o.n_cells, f"{o.overlap_m2:.6g}"]
            + ["" if v is None else f"{v:.6g}" for v in (o.median, o.mad, o.mean)]
        )
    atomic_write_text(out / "offsets.csv", buf.getvalue())
    write_json(out / "offsets.json", [o.to_dict() for o in result.offsets])
    return [*written, "runs.csv", "offsets.csv", "offsets.json"]


def write_mosaic_report(result: MosaicResult, out: Path, doc: dict[str, Any]) -> None:
    """figures/*.png and report.html: the mosaicked layers, who saw each cell, the elevation offsets."""
    fig_dir = out / "figures"
    g = result.grid.geometry()

    def add(fid: str, png: bytes, caption: str) -> Figure:
        save_png(png, fig_dir / f"{fid}.png")
        return Figure(fid, png, caption)

    summary = Section("Mosaic")
    summary.paragraphs.append(
        f"{len(result.runs)} runs on {result.grid.cols} x {result.grid.rows} cells of "
        f"{result.grid.cell_m * 100:.3g} cm in {result.grid.crs.to_string()}, x {result.grid.x0:.2f}..{g.x_max_m:.2f}, "
        f"y {g.y_min_m:.2f}..{result.grid.y1:.2f} (north up). GeoTIFFs in <code>layers/</code>, the runs in "
        "<code>runs.csv</code>, the offsets in <code>offsets.csv</code>."
    )
    summary.tables.append(
        (
            ("run", "folder", "start (UTC)", "duration [s]", "CRS", "cells seen"),
            [
                (r.index, str(r.path), r.start_utc, r.duration_s or "", r.crs.to_string(),
                 int(np.count_nonzero(result.layers["run_mask"][0] & np.uint32(1 << r.index))))
                for r in result.runs
            ],
        )
    )  # fmt: skip
    summary.tables.append((("layer", "weighting"), sorted(result.weighting.items(), key=lambda kv: _order(kv[0]))))
    for n in result.notes:
        summary.paragraphs.append(f'<span class="warn">{n}</span>')
    # the figures show every step-th cell of a grid larger than MAX_FIGURE_CELLS a side (a PNG's width is limited,
    # and a screen shows no more); the GeoTIFFs have them all
    step = max(1, math.ceil(max(result.grid.shape) / MAX_FIGURE_CELLS))
    views = []
    for name, (arr, unit) in sorted(result.layers.items(), key=lambda kv: _order(kv[0])):
        if name in PROVENANCE and name not in ("n_runs", "dominant_run"):
            continue
        # provenance integers: no run (n_runs 0, dominant_run -1) drawn as no data
        data = np.where(arr > 0 if name == "n_runs" else arr >= 0, arr, np.nan) if name in PROVENANCE else arr
        data = data[::step, ::step]
        vmin, vmax = (-1.0, 1.0) if name == "ndvi" else (None, None)
        views.append(LayerView(name, np.asarray(data, dtype=np.uint8 if arr.ndim == 3 else np.float64), unit,
                               DEFAULT_CMAPS.get(name, "viridis"), vmin, vmax))  # fmt: skip
    lay = Section("Mosaicked layers")
    # matplotlib costs ~0.2 CPU-s a panel on a field's grid: the overview has the main layers, every layer has its
    # own OpenCV image below (milliseconds)
    main = [v for v in views if v.name in OVERVIEW]
    lay.figures.append(
        add("layers", layers_figure(main, g), f"Main layers, x/y in {result.grid.crs.to_string()} metres")
    )
    for v in views:
        lay.figures.append(add(f"layer-{v.name}", layer_image_png(v), f"Layer {v.name}, north up, grey = no data"))
    off = Section("Offsets between runs")
    off.paragraphs.append(
        "Each run's layer minus the weighted mean of the other runs, in the cells both have (median and median "
        "absolute deviation of the differences; colour as luminance); then per pair of runs."
    )
    off.tables.append(
        (
            ("layer", "run", "against", "cells", "overlap [m^2]", "median", "MAD", "mean"),
            [
                (
                    o.layer,
                    o.run,
                    o.against,
                    o.n_cells,
                    o.overlap_m2,
                    *("" if v is None else v for v in (o.median, o.mad, o.mean)),
                )
                for o in result.offsets
            ],
        )
    )
    if result.differences:
        diff_views = []
        for i, d_full in sorted(result.differences.items()):
            d = d_full[::step, ::step]
            a = d[np.isfinite(d)]
            lim = float(np.percentile(np.abs(a), 98)) if a.size else 0.01
            diff_views.append(
                LayerView(f"run {i} elevation - others", d, "m", "RdBu_r", -max(lim, 1e-3), max(lim, 1e-3))
            )
        off.figures.append(
            add("elevation-offsets", layers_figure(diff_views, g), "Elevation of each run minus the others")
        )
        off.figures.append(add("elevation-offsets-hist", _histogram(result.differences), "Elevation differences"))
    write_report(
        out / "report.html",
        "groundmap mosaic report",
        [summary, lay, off],
        meta={"groundmap": __version__, "runs": len(result.runs), "crs": result.grid.crs.to_string()},
    )


def _histogram(differences: dict[int, FloatArray]) -> bytes:
    fig = MplFigure(figsize=(7, 3.5))
    ax = fig.subplots()
    for i, d in sorted(differences.items()):
        a = d[np.isfinite(d)] * 100
        if a.size:
            lo, hi = np.percentile(a, [1, 99])
            ax.hist(
                a,
                bins=80,
                range=(float(lo), float(hi) if hi > lo else float(lo) + 1),
                histtype="step",
                label=f"run {i}",
            )
    ax.set_xlabel("elevation minus the other runs [cm]")
    ax.set_ylabel("cells")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no overlap between the runs", ha="center", transform=ax.transAxes)
    fig.tight_layout()
    return figure_png(fig)


def mosaic_runs(
    run_dirs: Sequence[str | Path],
    out_dir: str | Path,
    *,
    crs: str | None = None,
    cell_m: float | None = None,
    overwrite: bool = False,
    report: bool = True,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Mosaic the runs into ``out_dir`` (one transaction); returns the mosaic.json document."""
    paths = [Path(p) for p in run_dirs]
    if not paths:
        raise InputError("no run folders given")
    if len(paths) > MAX_RUNS:
        raise InputError(f"{len(paths)} runs: at most {MAX_RUNS} are mosaicked at once (the run_mask layer's bits)")
    resolved: dict[Path, Path] = {}
    for p in paths:
        r = p.resolve()
        if r in resolved:
            raise InputError(f"{p}: given twice (as {resolved[r]})")
        resolved[r] = p
    out = Path(out_dir)
    stage = StagedOutput(out, overwrite=overwrite, inputs=paths, markers=MOSAIC_MARKERS, what="mosaic")
    stage.preflight()  # before reading: a mosaic that cannot be written is refused at once
    runs = [read_run(p, i) for i, p in enumerate(paths)]
    units = check_units(runs)
    target = None
    if crs is not None:
        try:
            target = CRS.from_user_input(crs)
        except Exception as err:  # rasterio's CRSError and pyproj's: both mean "not a CRS"
            raise InputError(f"--crs {crs}: not a CRS ({err})") from err
    grid = mosaic_grid(runs, target, cell_m)
    result = build_mosaic(runs, grid, units, log)
    with stage:
        work = stage.path
        doc: dict[str, Any] = {
            "groundmap_version": __version__,
            "inputs": [str(p) for p in paths],
            "output": str(out),
            "grid": grid.to_dict(),
            "runs": [
                {"index": r.index, "run": str(r.path), "start_t_s": r.start_t_s, "start_utc": r.start_utc,
                 "duration_s": r.duration_s, "crs": r.crs.to_string(), "vertical_offset_m": r.vertical_offset_m}
                for r in runs
            ],
            "layers": {k: v[1] for k, v in result.layers.items()},
            "weighting": result.weighting,
            "resampling": "copy where a run lies on the grid; else bilinear (continuous layers), nearest (rgb)",
            "notes": result.notes,
        }  # fmt: skip
        doc["outputs"] = write_mosaic(result, work, doc)
        doc["offsets"] = [o.to_dict() for o in result.offsets]
        if report:
            write_mosaic_report(result, work, doc)
        doc["complete"] = True
        write_json(work / "mosaic.json", doc)  # last: a folder named FIELD_DIR always holds a whole mosaic
    return doc
