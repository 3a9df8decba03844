"""``groundmap zones``: management zones from a field's layers (issue 21, docs/season.md "Management zones").

Input: a folder whose ``layers/*.tif`` are single-band GeoTIFFs on one grid with a projected CRS, as
``groundmap mosaic`` (FIELD_DIR) and ``groundmap run`` (OUT) write them. Steps:

1. the chosen layers (default: ndvi, elevation, thermal, those present), NaN = no data;
2. ``elevation`` detrended: the least-squares plane through its valid cells is subtracted (a field's slope is
   not a soil: zoning raw heights splits a tilted field into its upper and lower half);
3. optional smoothing of each layer before clustering (a NaN-aware Gaussian of ``smooth_m``): per-cell values
   carry sensor noise and plant-scale texture that no zone should follow;
4. the cells where every layer is valid, each layer normalised robustly: (v - median) / IQR;
5. k-means (scikit-learn) on a seeded sample of at most ``MAX_FIT_CELLS`` cells, for k = 2..max_zones (or the
   given k); the number of zones is the k of the largest silhouette (on a sample of ``SILHOUETTE_CELLS``); the
   fuzzy performance index (FPI) and the normalised classification entropy (NCE) of MZA (Fridgen et al. 2004),
   computed from fuzzy memberships to the k-means centres with MZA's exponent 1.3, are reported beside it;
6. every valid cell gets its nearest centre; optionally a majority (mode) filter over ``mode_m`` of the label
   raster;
7. connected pieces (4-connected) smaller than ``min_area_m2`` are merged, smallest first, into the neighbouring
   zone they share the most border with; a small piece with no neighbouring zone (an island in no-data) is
   dropped (zone 0) and counted;
8. zones numbered 1..k by ascending mean NDVI (the first layer's mean without NDVI): zone 1 is the weakest
   growth, stable from run to run of the same field;
9. outputs beside ``out`` (ZONES.gpkg): ZONES.gpkg (layer "zones": one MultiPolygon per zone, columns zone,
   area_m2, n_cells, <layer>_mean, <layer>_std of the input layers as read, unsmoothed, elevation not detrended),
   ZONES.tif (uint8, the layers' grid and CRS, 0 = no zone, colour table), ZONES.json (the record) and ZONES.png
   (a preview).

Every output is written under a temporary name and renamed once all of them are complete.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rasterio
import rasterio.features
from rasterio.crs import CRS
from rasterio.errors import RasterioError
from rasterio.transform import Affine
from scipy import ndimage
from sklearn.cluster import KMeans
from sklearn.metrics import silhouette_score

from groundmap import __version__
from groundmap.errors import InputError, OutputError
from groundmap.io.writers import VectorLayer, write_geopackage
from groundmap.report.figures import LayerView, layer_image_png

FloatArray = npt.NDArray[np.float64]
LabelArray = npt.NDArray[np.int32]

DEFAULT_LAYERS = ("ndvi", "elevation", "thermal")
DEFAULT_MAX_ZONES = 6
#: Upper bound of --zones / --max-zones: ZONES.tif is uint8 and terminals take a few zones, not hundreds.
MAX_ZONES = 32
#: Cells k-means is fitted on (a seeded random sample when there are more): a 100 x 100 m field at 2 cm has 25 M.
MAX_FIT_CELLS = 200_000
#: Cells the silhouette is computed on (it is quadratic in the cells).
SILHOUETTE_CELLS = 4000
#: MZA's default fuzziness exponent (Fridgen et al. 2004) for the FPI / NCE memberships.
FUZZINESS = 1.3
#: Default layer smoothing (Gaussian sigma, m) and mode filter (window side, m): docs/season.md measures them.
DEFAULT_SMOOTH_M = 0.5
DEFAULT_MODE_M = 0.5
DEFAULT_MIN_AREA_M2 = 0.25
SEED = 20260421
#: Zone colours of ZONES.tif / ZONES.png (colour-blind safe, Okabe-Ito), zone 1 first.
PALETTE = (
    (213, 94, 0),
    (0, 114, 178),
    (240, 228, 66),
    (0, 158, 115),
    (204, 121, 167),
    (86, 180, 233),
    (230, 159, 0),
    (120, 120, 120),
)


@dataclass(frozen=True)
class FieldLayers:
    """The chosen layers of a field on their common grid: (L, rows, cols) float64 with NaN as no data."""

    names: tuple[str, ...]
    paths: tuple[Path, ...]
    units: tuple[str, ...]
    values: FloatArray
    crs: CRS
    transform: Affine

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.values.shape[1]), int(self.values.shape[2]))

    @property
    def cell_m(self) -> float:
        return float(math.hypot(self.transform.a, self.transform.d))

    @property
    def cell_area_m2(self) -> float:
        return float(abs(self.transform.a * self.transform.e - self.transform.b * self.transform.d))


@dataclass
class ZonesResult:
    zones: npt.NDArray[np.uint8]  # (rows, cols), 0 = no zone
    k: int
    criterion: list[dict[str, Any]]  # per k tried: silhouette, fpi, nce, inertia
    chosen_by: str
    stats: list[dict[str, Any]]
    plane: dict[str, float] | None  # the elevation plane removed
    merged_pieces: int
    dropped_pieces: int
    clusters_lost: int  # clusters that min-area merging absorbed entirely
    valid_cells: int


# ------------------------------------------------------------------------------------------------------ inputs
def layers_dir(field_dir: Path) -> Path:
    d = Path(field_dir) / "layers"
    if not Path(field_dir).is_dir():
        raise InputError(f"{field_dir}: no such folder (a `groundmap mosaic` FIELD_DIR or a `groundmap run` OUT)")
    if not d.is_dir():
        raise InputError(f"{d}: missing (not a `groundmap mosaic` or `groundmap run` output folder)")
    return d


def read_layers(field_dir: Path, names: Sequence[str] | None = None) -> FieldLayers:
    """The layers ``names`` of ``field_dir/layers`` (None: those of DEFAULT_LAYERS present); InputError naming the
    file for a layer missing, unreadable, multi-band, without a (projected) CRS or on another grid."""
    d = layers_dir(field_dir)
    if names is None:
        chosen = [n for n in DEFAULT_LAYERS if (d / f"{n}.tif").is_file()]
        if not chosen:
            raise InputError(f"{d}: none of the default layers ({', '.join(DEFAULT_LAYERS)}); give --layers")
    else:
        chosen = list(dict.fromkeys(n.strip() for n in names if n.strip()))
        if not chosen:
            raise InputError("--layers: no layer named")
    arrays: list[FloatArray] = []
    paths: list[Path] = []
    units: list[str] = []
    crs: CRS | None = None
    transform: Affine | None = None
    shape: tuple[int, int] | None = None
    for name in chosen:
        path = d / f"{name}.tif"
        if not path.is_file():
            have = ", ".join(sorted(p.stem for p in d.glob("*.tif"))) or "none"
            raise InputError(f"{path}: layer {name!r} missing (layers there: {have})")
        try:
            with rasterio.open(path) as ds:
                if ds.count != 1:
                    raise InputError(f"{path}: {ds.count} bands, zones take single-band layers")
                a = ds.read(1).astype(np.float64)
                nodata = ds.nodata
                this_crs, this_t, this_shape = ds.crs, ds.transform, (ds.height, ds.width)
                unit = str(ds.tags(1).get("unit") or ds.tags().get("unit") or "")
        except RasterioError as err:
            raise InputError(f"{path}: not a readable GeoTIFF ({str(err).splitlines()[0]})") from err
        if this_crs is None:
            raise InputError(f"{path}: no CRS; zones need a georeferenced layer (GNSS or map.origin)")
        if not this_crs.is_projected:
            raise InputError(f"{path}: CRS {this_crs.to_string()} is not projected (metres)")
        if nodata is not None and not math.isnan(nodata):
            a[a == nodata] = np.nan
        if crs is None:
            crs, transform, shape = this_crs, this_t, this_shape
        elif this_crs != crs or this_shape != shape or not this_t.almost_equals(transform, 1e-9):
            raise InputError(f"{path}: not on the grid of {paths[0].name} (zones need the layers on one grid)")
        arrays.append(a)
        paths.append(path)
        units.append(unit)
    assert crs is not None and transform is not None
    return FieldLayers(tuple(chosen), tuple(paths), tuple(units), np.stack(arrays), crs, transform)


# ----------------------------------------------------------------------------------------------- features
def detrend_plane(values: FloatArray, transform: Affine) -> tuple[FloatArray, dict[str, float]]:
    """``values`` minus its least-squares plane z = a x + b y + c over the valid cells (x, y: cell centres in the
    CRS, relative to the grid's corner for conditioning); the plane's slopes in m/m."""
    rows, cols = np.nonzero(np.isfinite(values))
    if rows.size < 3:
        return values.copy(), {"slope_x": 0.0, "slope_y": 0.0, "offset": 0.0}
    cx, cy = cols + 0.5, rows + 0.5
    x = transform.a * cx + transform.b * cy
    y = transform.d * cx + transform.e * cy
    A = np.stack([x, y, np.ones_like(x)], axis=1)
    coef, *_ = np.linalg.lstsq(A, values[rows, cols], rcond=None)
    out = np.full_like(values, np.nan)
    out[rows, cols] = values[rows, cols] - A @ coef
    return out, {"slope_x": float(coef[0]), "slope_y": float(coef[1]), "offset": float(coef[2])}


def smooth_nan(values: FloatArray, sigma_cells: float) -> FloatArray:
    """NaN-aware Gaussian smoothing (normalised convolution): the weighted mean of the valid cells around each
    valid cell; no-data cells stay no data (zones are not extrapolated)."""
    if sigma_cells <= 0:
        return values.copy()
    valid = np.isfinite(values)
    num = ndimage.gaussian_filter(np.where(valid, values, 0.0), sigma_cells, mode="constant", truncate=3.0)
    den = ndimage.gaussian_filter(valid.astype(np.float64), sigma_cells, mode="constant", truncate=3.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den
    out[~valid] = np.nan
    return np.asarray(out, dtype=np.float64)


def robust_normalise(x: FloatArray, names: Sequence[str], where: Sequence[Path]) -> FloatArray:
    """(N, L) features, each column (v - median) / IQR; an InputError for a layer constant over the cells."""
    med = np.median(x, axis=0)
    q1, q3 = np.percentile(x, [25, 75], axis=0)
    iqr = q3 - q1
    for i, v in enumerate(iqr):
        if not v > 0:
            # a tiny spread (half the cells equal) falls back to the standard deviation before giving up
            sd = float(np.std(x[:, i]))
            if not sd > 0:
                raise InputError(f"{where[i]}: layer {names[i]!r} is constant over the common cells")
            iqr[i] = sd
    return np.asarray((x - med) / iqr, dtype=np.float64)


# ------------------------------------------------------------------------------------------------- cluster
def fuzzy_indices(x: FloatArray, centres: FloatArray, m: float = FUZZINESS) -> tuple[float, float]:
    """MZA's fuzziness performance index and normalised classification entropy of fuzzy c-means memberships to
    ``centres`` (Euclidean): u_ik = 1 / sum_j (d_ik / d_jk)^(2/(m-1)); FPI = 1 - (c F - 1)/(c - 1) with
    F = mean_i sum_k u_ik^2; NCE = H / log(c), H = -mean_i sum_k u_ik log u_ik. Both 0 for a crisp partition,
    1 for a fully fuzzy one; smaller is better."""
    c = centres.shape[0]
    d2 = np.maximum(((x[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2), 1e-12)
    # u_ik = d_ik^(-2/(m-1)) / sum_j d_jk^(-2/(m-1)), in logs against overflow at m = 1.3 (exponent -6.7)
    e = -np.log(d2) / (m - 1.0)
    e -= e.max(axis=1, keepdims=True)
    u = np.exp(e)
    u /= u.sum(axis=1, keepdims=True)
    f = float(np.mean(np.sum(u * u, axis=1)))
    h = float(-np.mean(np.sum(u * np.log(np.maximum(u, 1e-300)), axis=1)))
    return 1.0 - (c * f - 1.0) / (c - 1.0), h / math.log(c)


def choose_clusters(
    x: FloatArray, ks: Sequence[int], rng: np.random.Generator
) -> tuple[KMeans, list[dict[str, Any]], int]:
    """k-means for every k of ``ks`` on (a sample of) ``x``; the criterion values per k and the k chosen (the
    largest silhouette; the only k when one is given)."""
    fit = x if x.shape[0] <= MAX_FIT_CELLS else x[rng.choice(x.shape[0], MAX_FIT_CELLS, replace=False)]
    sil_idx = rng.choice(fit.shape[0], min(SILHOUETTE_CELLS, fit.shape[0]), replace=False)
    models: dict[int, KMeans] = {}
    rows: list[dict[str, Any]] = []
    for k in ks:
        km = KMeans(n_clusters=k, n_init=4, random_state=SEED).fit(fit)
        models[k] = km
        lab = km.labels_[sil_idx]
        sil = float(silhouette_score(fit[sil_idx], lab)) if len(np.unique(lab)) > 1 else float("nan")
        fpi, nce = fuzzy_indices(fit[sil_idx], np.asarray(km.cluster_centers_, dtype=np.float64))
        rows.append({"k": k, "silhouette": sil, "fpi": fpi, "nce": nce, "inertia": float(km.inertia_)})
    finite = [r for r in rows if math.isfinite(r["silhouette"])]
    best = int(max(finite, key=lambda r: float(r["silhouette"]))["k"]) if finite else int(ks[0])
    return models[best], rows, best


def mode_filter(labels: LabelArray, k: int, size_cells: int) -> LabelArray:
    """Majority of the labels 1..k in a size x size window around each labelled cell (0 = no data stays 0)."""
    if size_cells <= 1:
        return labels.copy()
    counts = np.stack(
        [ndimage.uniform_filter((labels == z).astype(np.float32), size_cells, mode="constant") for z in range(1, k + 1)]
    )
    out: LabelArray = (np.argmax(counts, axis=0) + 1).astype(np.int32)
    out[labels == 0] = 0
    return out


def merge_small_pieces(labels: LabelArray, min_cells: int) -> tuple[LabelArray, int, int]:
    """Merge the 4-connected pieces of fewer than ``min_cells`` cells into the neighbouring zone they share the
    most border with, smallest first (region merging with a union-find, so a piece that absorbed others counts
    their cells); pieces with no neighbouring zone are dropped (0). Returns (labels, merged, dropped)."""
    if min_cells <= 1:
        return labels.copy(), 0, 0
    pieces = np.zeros(labels.shape, dtype=np.int64)
    n = 0
    for z in np.unique(labels[labels > 0]):
        lab, cnt = ndimage.label(labels == z)
        pieces[lab > 0] = lab[lab > 0] + n
        n += int(cnt)
    if n == 0:
        return labels.copy(), 0, 0
    zone_of = np.zeros(n + 1, dtype=np.int64)
    zone_of[pieces.ravel()] = labels.ravel()
    size = np.bincount(pieces.ravel(), minlength=n + 1).astype(np.int64)
    size[0] = 0
    # border lengths between pieces: every pair of 4-neighbouring cells of two different pieces
    pairs = []
    for a, b in ((pieces[:, :-1], pieces[:, 1:]), (pieces[:-1, :], pieces[1:, :])):
        m = (a != b) & (a > 0) & (b > 0)
        pairs.append(np.stack([a[m], b[m]], axis=1))
    p = np.concatenate(pairs)
    p = np.concatenate([p, p[:, ::-1]])
    uniq, border = np.unique(p, axis=0, return_counts=True)
    start = np.searchsorted(uniq[:, 0], np.arange(n + 2))
    parent = np.arange(n + 1)

    def find(i: int) -> int:
        root = i
        while parent[root] != root:
            root = int(parent[root])
        while parent[i] != root:  # path compression
            parent[i], i = root, int(parent[i])
        return root

    merged = dropped = 0
    small = [int(i) for i in np.argsort(size, kind="stable") if 0 < size[i] < min_cells]
    members: dict[int, list[int]] = {}  # root -> the pieces merged into it (for their borders)
    for piece in small:
        root = find(piece)
        if size[root] >= min_cells:
            continue
        group = members.get(root, [root])
        nb = np.concatenate([uniq[start[g] : start[g + 1], 1] for g in group])
        cnt = np.concatenate([border[start[g] : start[g + 1]] for g in group])
        roots = np.array([find(int(j)) for j in nb], dtype=np.int64)
        keep = roots != root
        if not np.any(keep):
            zone_of[root] = 0
            size[root] = 0
            dropped += 1
            continue
        r_u, r_inv = np.unique(roots[keep], return_inverse=True)
        total = np.bincount(r_inv, weights=cnt[keep])
        target = int(r_u[int(np.argmax(total))])
        parent[root] = target
        size[target] += size[root]
        members[target] = members.get(target, [target]) + group
        members.pop(root, None)
        merged += 1
    roots_all = np.array([find(i) for i in range(n + 1)], dtype=np.int64)
    final = zone_of[roots_all]
    final[0] = 0
    return final[pieces].astype(np.int32), merged, dropped


# --------------------------------------------------------------------------------------------------- zones
def compute_zones(
    layers: FieldLayers,
    *,
    zones: int | None = None,
    max_zones: int = DEFAULT_MAX_ZONES,
    smooth_m: float = DEFAULT_SMOOTH_M,
    mode_m: float = DEFAULT_MODE_M,
    min_area_m2: float = DEFAULT_MIN_AREA_M2,
) -> ZonesResult:
    """The zone raster and its records (module doc, steps 2-8)."""
    if zones is not None and not 1 <= zones <= MAX_ZONES:
        raise InputError(f"--zones {zones}: must be 1 to {MAX_ZONES}")
    if not 2 <= max_zones <= MAX_ZONES:
        raise InputError(f"--max-zones {max_zones}: must be 2 to {MAX_ZONES}")
    for opt, v in (("--smooth-m", smooth_m), ("--mode-m", mode_m), ("--min-area-m2", min_area_m2)):
        if not (v >= 0 and math.isfinite(v)):
            raise InputError(f"{opt} {v}: must be a non-negative number")
    vals = layers.values.copy()
    plane = None
    if "elevation" in layers.names:
        i = layers.names.index("elevation")
        vals[i], plane = detrend_plane(vals[i], layers.transform)
    sigma = smooth_m / layers.cell_m
    feats = np.stack([smooth_nan(v, sigma) for v in vals]) if sigma > 0 else vals
    valid = np.all(np.isfinite(feats), axis=0)
    n_valid = int(np.count_nonzero(valid))
    if n_valid == 0:
        raise InputError(
            f"{layers.paths[0].parent}: no cell has every layer ({', '.join(layers.names)}) valid; choose other "
            "--layers"
        )
    x = robust_normalise(feats[:, valid].T, layers.names, layers.paths)
    rng = np.random.default_rng(SEED)
    labels = np.zeros(layers.shape, dtype=np.int32)
    if zones == 1:
        labels[valid] = 1
        criterion: list[dict[str, Any]] = []
        k, chosen_by = 1, "given"
    else:
        ks = list(range(2, max_zones + 1)) if zones is None else [zones]
        if n_valid < max(ks) * 10:
            raise InputError(f"{layers.paths[0].parent}: {n_valid} common valid cells, too few for {max(ks)} zones")
        model, criterion, k = choose_clusters(x, ks, rng)
        chosen_by = "given" if zones is not None else "largest silhouette"
        labels[valid] = model.predict(x).astype(np.int32) + 1
    mode_cells = round(mode_m / layers.cell_m)
    if mode_cells > 1 and k > 1:
        labels = mode_filter(labels, k, mode_cells | 1)  # odd: the window is centred on the cell
    min_cells = math.ceil(min_area_m2 / layers.cell_area_m2) if min_area_m2 > 0 else 0
    labels, merged, dropped = merge_small_pieces(labels, min_cells)
    # order: ascending mean NDVI (else the first layer) of the raw layer over each zone's cells
    key_layer = layers.names.index("ndvi") if "ndvi" in layers.names else 0
    present = [int(z) for z in np.unique(labels[labels > 0])]
    key = layers.values[key_layer]
    means = [float(np.nanmean(key[labels == z])) if np.any(np.isfinite(key[labels == z])) else np.inf for z in present]
    order = [present[i] for i in np.argsort(means, kind="stable")]
    lut = np.zeros(max(present, default=0) + 1, dtype=np.uint8)
    for new, old in enumerate(order, start=1):
        lut[old] = new
    out = lut[labels]
    stats = zone_stats(out, layers)
    return ZonesResult(out, len(order), criterion, chosen_by, stats, plane, merged, dropped, k - len(order),
                       n_valid)  # fmt: skip


def zone_stats(zones: npt.NDArray[np.uint8], layers: FieldLayers) -> list[dict[str, Any]]:
    """Per zone: zone, area_m2, n_cells and the mean and standard deviation of every input layer (as read)."""
    out = []
    for z in range(1, int(zones.max(initial=0)) + 1):
        m = zones == z
        n = int(np.count_nonzero(m))
        row: dict[str, Any] = {"zone": z, "area_m2": n * layers.cell_area_m2, "n_cells": n}
        for name, v in zip(layers.names, layers.values, strict=True):
            a = v[m]
            a = a[np.isfinite(a)]
            row[f"{name}_mean"] = float(a.mean()) if a.size else float("nan")
            row[f"{name}_std"] = float(a.std()) if a.size else float("nan")
        out.append(row)
    return out


# ---------------------------------------------------------------------------------------------------- output
def _ring_wkb(coords: Sequence[Sequence[float]]) -> bytes:
    xy = np.asarray(coords, dtype="<f8")[:, :2]
    return struct.pack("<I", xy.shape[0]) + xy.tobytes()


def zone_polygons(zones: npt.NDArray[np.uint8], transform: Affine) -> dict[int, bytes]:
    """One ISO WKB MultiPolygon per zone (rasterio.features.shapes of the zone raster: cell-edge outlines, holes
    kept; pieces of one zone that touch at a corner are separate polygons of its MultiPolygon)."""
    polys: dict[int, list[bytes]] = {}
    for geom, value in rasterio.features.shapes(zones, mask=zones > 0, connectivity=4, transform=transform):
        rings = geom["coordinates"]
        body = struct.pack("<BII", 1, 3, len(rings)) + b"".join(_ring_wkb(r) for r in rings)
        polys.setdefault(int(value), []).append(body)
    return {z: struct.pack("<BII", 1, 6, len(p)) + b"".join(p) for z, p in sorted(polys.items())}


def output_paths(out: Path) -> dict[str, Path]:
    out = Path(out)
    if out.suffix.lower() != ".gpkg":
        raise InputError(f"{out}: the zones output is a GeoPackage (-o NAME.gpkg)")
    return {ext: out.with_suffix(f".{ext}") for ext in ("gpkg", "tif", "json", "png")} | {"gpkg": out}


def write_zones_tif(path: Path, zones: npt.NDArray[np.uint8], layers: FieldLayers) -> None:
    rows, cols = zones.shape
    with rasterio.open(
        path, "w", driver="GTiff", height=rows, width=cols, count=1, dtype="uint8", crs=layers.crs,
        transform=layers.transform, nodata=0, compress="deflate",
    ) as ds:  # fmt: skip
        ds.write(zones, 1)
        ds.write_colormap(1, {0: (0, 0, 0, 0)} | {z: (*PALETTE[(z - 1) % len(PALETTE)], 255) for z in range(1, 256)})
        ds.update_tags(layer="zones", unit="zone", software="groundmap", description="management zone (0: none)")


def preview_png(zones: npt.NDArray[np.uint8], cell_m: float) -> bytes:
    """ZONES.png: the zones in ZONES.tif's colours, north up, no zone grey, with a scale bar and a swatch per zone
    (its share of the zoned cells)."""
    step = max(1, math.ceil(max(zones.shape) / 1500))
    z = zones[::step, ::step]
    lut = np.zeros((256, 3), dtype=np.uint8)  # 0 (no zone) stays black: layer_image_png draws it grey
    for i in range(1, 256):
        lut[i] = PALETTE[(i - 1) % len(PALETTE)]
    view = LayerView("zones (colours as ZONES.tif)", lut[z])
    ids, counts = np.unique(zones[zones > 0], return_counts=True)
    total = max(int(counts.sum()), 1)
    swatches = [
        (f"zone {int(i)}: {100.0 * int(c) / total:.0f} %", (int(lut[i, 0]), int(lut[i, 1]), int(lut[i, 2])))
        for i, c in zip(ids, counts, strict=True)
    ]
    return layer_image_png(view, cell_m=cell_m * step, north_up=True, swatches=swatches)


def zones_from_folder(
    field_dir: str | Path,
    out: str | Path,
    *,
    layers: Sequence[str] | None = None,
    zones: int | None = None,
    max_zones: int = DEFAULT_MAX_ZONES,
    smooth_m: float = DEFAULT_SMOOTH_M,
    mode_m: float = DEFAULT_MODE_M,
    min_area_m2: float = DEFAULT_MIN_AREA_M2,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Zones of ``field_dir``'s layers written to ``out`` (ZONES.gpkg) and its siblings; returns ZONES.json."""
    say = log or (lambda s: None)
    paths = output_paths(Path(out))
    if not overwrite:
        for p in paths.values():
            if p.exists():
                raise OutputError(f"{p}: exists (pass --overwrite to replace the zones)")
    fl = read_layers(Path(field_dir), layers)
    res = compute_zones(fl, zones=zones, max_zones=max_zones, smooth_m=smooth_m, mode_m=mode_m,
                        min_area_m2=min_area_m2)  # fmt: skip
    # (said once the zones exist: a refused input gives its one error line only)
    say(
        f"layers {', '.join(fl.names)}: {fl.shape[1]} x {fl.shape[0]} cells of {fl.cell_m:g} m, {res.valid_cells} valid"
    )
    for r in res.criterion:
        say(f"  k={r['k']}: silhouette {r['silhouette']:.3f}, FPI {r['fpi']:.3f}, NCE {r['nce']:.3f}")
    polys = zone_polygons(res.zones, fl.transform)
    doc: dict[str, Any] = {
        "groundmap_version": __version__,
        "input": str(field_dir),
        "layers": list(fl.names),
        "layer_files": [str(p) for p in fl.paths],
        "units": dict(zip(fl.names, fl.units, strict=True)),
        "crs": fl.crs.to_string(),
        "grid": {"transform": list(fl.transform)[:6], "rows": fl.shape[0], "cols": fl.shape[1], "cell_m": fl.cell_m},
        "k": res.k,
        "chosen_by": res.chosen_by,
        "criterion": res.criterion,
        "criterion_rule": "k of the largest silhouette over k = 2..max_zones (FPI, NCE reported, MZA m = 1.3)",
        "clustering": "k-means (scikit-learn, n_init 4) of the robustly normalised layers ((v - median) / IQR)",
        "elevation_detrend": res.plane,
        "smoothing": {"layers_gaussian_sigma_m": smooth_m, "mode_filter_m": mode_m},
        "min_area_m2": min_area_m2,
        "merged_pieces": res.merged_pieces,
        "dropped_pieces": res.dropped_pieces,
        "clusters_absorbed": res.clusters_lost,
        "valid_cells": res.valid_cells,
        "order": "zone 1..k by ascending mean " + ("ndvi" if "ndvi" in fl.names else fl.names[0]),
        "zones": res.stats,
        "outputs": {k: str(p) for k, p in paths.items()},
    }
    tmp = {k: p.with_name(f".{p.name}.tmp-{os.getpid()}") for k, p in paths.items()}
    try:
        for p in paths.values():
            p.parent.mkdir(parents=True, exist_ok=True)
        fields: dict[str, Any] = {
            "zone": np.array([s["zone"] for s in res.stats], dtype=np.int32),
            "area_m2": np.array([s["area_m2"] for s in res.stats], dtype=np.float64),
            "n_cells": np.array([s["n_cells"] for s in res.stats], dtype=np.int64),
        }
        for name in fl.names:
            for stat in ("mean", "std"):
                fields[f"{name}_{stat}"] = np.array([s[f"{name}_{stat}"] for s in res.stats], dtype=np.float64)
        wkb = [polys[s["zone"]] for s in res.stats]
        write_geopackage(tmp["gpkg"], [VectorLayer("zones", "MultiPolygon", wkb, fields)], fl.crs.to_string())
        write_zones_tif(tmp["tif"], res.zones, fl)
        tmp["png"].write_bytes(preview_png(res.zones, fl.cell_m))
        tmp["json"].write_text(json.dumps(doc, indent=1, allow_nan=True) + "\n", encoding="utf-8")
        for k in ("gpkg", "tif", "png", "json"):  # ZONES.json last: its presence says the set is whole
            tmp[k].replace(paths[k])
    finally:
        for p in tmp.values():
            p.unlink(missing_ok=True)
    return doc
