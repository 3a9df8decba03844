"""Top-view map layers: point attributes rasterised onto one :class:`MapGeometry`.

Every layer is float32 with NaN where a cell has no data, row 0 = largest y (``groundmap.mapping.grid``).
Inputs are world-frame points ``points_world_m`` (N, 3) float (x, y, z in m, world = vehicle frame at the
first pose, z up) and one attribute per point; points outside the grid or with a NaN attribute are ignored.

Layers (name: unit):

- ``elevation``: m, mean (or max / min) z per cell;
- ``rgb``: (rows, cols, 3) mean colour in 0..255 (float32; :func:`rgb_to_uint8` for an image);
- ``density``: points per m^2;
- ``thermal``: degrees C, mean per cell;
- ``ndvi``: unitless -1..1, mean per cell of the per-point NDVI;
- ``visnir_false_colour``: (rows, cols, 3) reflectance fraction, the paper's thirds-of-the-bands colour;
- :class:`CellSpectra`: the mean spectrum of every cell with data, stored compactly (flat cell index +
  (K, B) means + counts) so that any other index can be computed later, e.g. ``cells.ndvi()``;
- :class:`CellBands`: what the ``ndvi`` and ``visnir_false_colour`` layers need of those mean spectra, five
  channels per cell (:class:`groundmap.fusion.spectral.LayerBands`), built frame by frame in O(new points) by a
  :class:`CellBandAccumulator`. A run keeps this one, not the 301-band spectra (which no output uses).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.fusion.spectral import (
    CHANNELS,
    LayerBands,
    check_wavelengths,
    false_colour,
    false_colour_from_channels,
    ndvi,
    ndvi_from_channels,
)
from groundmap.geometry import check_array
from groundmap.mapping.grid import MapGeometry, rasterize_mean
from groundmap.types import FloatArray, IntArray

Float32Layer = npt.NDArray[np.float32]


class ElevationStatistic(StrEnum):
    MEAN = "mean"
    MAX = "max"
    MIN = "min"


def _points(points_world_m: npt.ArrayLike) -> npt.NDArray[np.float64]:
    return check_array(points_world_m, (None, 3), "points_world_m")


def _values(values: npt.ArrayLike, n: int, name: str, trailing: tuple[int | None, ...] = ()) -> npt.NDArray[Any]:
    v = np.asarray(values)
    if (
        v.ndim != 1 + len(trailing)
        or v.shape[0] != n
        or any(t is not None and t != s for t, s in zip(trailing, v.shape[1:], strict=False))
    ):
        want = ", ".join(["N", *("B" if t is None else str(t) for t in trailing)])
        raise InputError(f"{name}: expected shape ({want}) with N = {n} points, got {v.shape}")
    return v


def flat_cells(geometry: MapGeometry, points_world_m: npt.ArrayLike) -> tuple[IntArray, npt.NDArray[np.bool_]]:
    """Flat cell index ``row * cols + col`` (N,) int64 of each point and the (N,) mask of points inside the grid."""
    p = _points(points_world_m)
    r, c, inside = geometry.cell_of(p[:, 0], p[:, 1])
    return r * geometry.cols + c, inside


def rasterize_elevation(
    geometry: MapGeometry, points_world_m: npt.ArrayLike, statistic: ElevationStatistic | str = ElevationStatistic.MEAN
) -> Float32Layer:
    """Elevation layer (rows, cols) float32 in m: mean, max or min of the points' z per cell."""
    p = _points(points_world_m)
    stat = ElevationStatistic(statistic)
    if stat is ElevationStatistic.MEAN:
        return rasterize_mean(geometry, p[:, 0], p[:, 1], p[:, 2])
    flat, inside = flat_cells(geometry, p)
    ok = inside & np.isfinite(p[:, 2])
    n = geometry.rows * geometry.cols
    if stat is ElevationStatistic.MAX:
        acc = np.full(n, -np.inf)
        np.maximum.at(acc, flat[ok], p[ok, 2])
    else:
        acc = np.full(n, np.inf)
        np.minimum.at(acc, flat[ok], p[ok, 2])
    acc[~np.isfinite(acc)] = np.nan
    return acc.astype(np.float32).reshape(geometry.shape)


def rasterize_bands(geometry: MapGeometry, points_world_m: npt.ArrayLike, values: npt.ArrayLike) -> Float32Layer:
    """Per-cell mean of a (N, C) attribute: (rows, cols, C) float32, NaN where a cell has none.

    A point whose attribute has any NaN is left out of every band (so the bands of a cell share one count).
    """
    p = _points(points_world_m)
    v = _values(values, p.shape[0], "values", (None,)).astype(np.float64)
    flat, inside = flat_cells(geometry, p)
    ok = inside & np.all(np.isfinite(v), axis=1)
    n = geometry.rows * geometry.cols
    k = np.bincount(flat[ok], minlength=n)
    out = np.full((n, v.shape[1]), np.nan, dtype=np.float32)
    has = k > 0
    for b in range(v.shape[1]):  # a few bands, each one vectorised bincount
        s = np.bincount(flat[ok], weights=v[ok, b], minlength=n)
        out[has, b] = (s[has] / k[has]).astype(np.float32)
    return out.reshape(*geometry.shape, v.shape[1])


def rasterize_rgb(geometry: MapGeometry, points_world_m: npt.ArrayLike, rgb: npt.ArrayLike) -> Float32Layer:
    """Colour layer (rows, cols, 3) float32: mean R, G, B (0..255) of the points' uint8 colours per cell."""
    p = _points(points_world_m)
    c = _values(rgb, p.shape[0], "rgb", (3,))
    return rasterize_bands(geometry, p, c)


def rgb_to_uint8(rgb_layer: npt.ArrayLike, nodata: int = 0) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
    """An (rows, cols, 3) float colour layer as an RGB uint8 image (``nodata`` where empty) and its (rows, cols)
    valid mask."""
    layer = np.asarray(rgb_layer, dtype=np.float32)
    if layer.ndim != 3 or layer.shape[2] != 3:
        raise InputError(f"rgb_layer: expected (rows, cols, 3), got {layer.shape}")
    valid = np.all(np.isfinite(layer), axis=2)
    img = np.full(layer.shape, nodata, dtype=np.uint8)
    img[valid] = np.clip(np.rint(layer[valid]), 0, 255).astype(np.uint8)
    return img, valid


def rasterize_density(geometry: MapGeometry, points_world_m: npt.ArrayLike) -> Float32Layer:
    """Point density (rows, cols) float32 in points per m^2; NaN in cells without points."""
    flat, inside = flat_cells(geometry, points_world_m)
    k = np.bincount(flat[inside], minlength=geometry.rows * geometry.cols).astype(np.float64)
    out = np.where(k > 0, k / geometry.cell_m**2, np.nan)
    return out.astype(np.float32).reshape(geometry.shape)


def rasterize_thermal(
    geometry: MapGeometry, points_world_m: npt.ArrayLike, temperature_degc: npt.ArrayLike
) -> Float32Layer:
    """Thermal layer (rows, cols) float32 in degrees C: mean of the points' temperatures (NaN ignored)."""
    p = _points(points_world_m)
    t = _values(temperature_degc, p.shape[0], "temperature_degc")
    return rasterize_mean(geometry, p[:, 0], p[:, 1], t)


def rasterize_ndvi(geometry: MapGeometry, points_world_m: npt.ArrayLike, ndvi_values: npt.ArrayLike) -> Float32Layer:
    """NDVI layer (rows, cols) float32: mean of per-point NDVI (from :func:`groundmap.fusion.spectral.ndvi`)."""
    p = _points(points_world_m)
    v = _values(ndvi_values, p.shape[0], "ndvi_values")
    return rasterize_mean(geometry, p[:, 0], p[:, 1], v)


def rasterize_visnir_false_colour(
    geometry: MapGeometry, points_world_m: npt.ArrayLike, spectra: npt.ArrayLike
) -> Float32Layer:
    """False-colour layer (rows, cols, 3) float32 reflectance: per-cell mean of the points' false colour
    (means of the first, second and last third of the bands; ``spectra`` (N, B))."""
    p = _points(points_world_m)
    s = _values(spectra, p.shape[0], "spectra", (None,))
    return rasterize_bands(geometry, p, false_colour(s))


@dataclass(frozen=True, eq=False)
class CellSpectra:
    """Mean spectrum of every map cell that has VIS-NIR data, stored compactly (only those K cells).

    ``cell_index`` (K,) int64 flat cell ``row * cols + col``, sorted; ``count`` (K,) int64 points per cell;
    ``sum`` (K, B) float32 sum of the reflectance of those points (accumulated in float64, stored in float32 to
    halve the size: 300 bands over 100 000 cells is 120 MB); ``wavelengths_nm`` (B,). ``mean`` gives
    the (K, B) float32 mean spectra. Two stores on the same geometry merge exactly (:meth:`merge`), so the
    store can be built frame by frame.
    """

    geometry: MapGeometry
    wavelengths_nm: npt.NDArray[np.float64]
    cell_index: IntArray
    count: IntArray
    sum: npt.NDArray[np.float32]

    @classmethod
    def empty(cls, geometry: MapGeometry, wavelengths_nm: npt.ArrayLike) -> CellSpectra:
        wl = check_wavelengths(wavelengths_nm)
        return cls(geometry, wl, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, wl.size), np.float32))

    @classmethod
    def from_points(
        cls, geometry: MapGeometry, points_world_m: npt.ArrayLike, spectra: npt.ArrayLike, wavelengths_nm: npt.ArrayLike
    ) -> CellSpectra:
        """Accumulate (N, B) spectra at (N, 3) world points; points outside or with a NaN band are left out."""
        wl = check_wavelengths(wavelengths_nm)
        p = _points(points_world_m)
        s = _values(spectra, p.shape[0], "spectra", (wl.size,))
        if not np.issubdtype(s.dtype, np.floating):
            s = s.astype(np.float32)
        flat, inside = flat_cells(geometry, p)
        ok = inside & np.all(np.isfinite(s), axis=1)
        return cls._reduce(geometry, wl, flat[ok], np.ones(int(ok.sum()), np.int64), s[ok])

    @classmethod
    def _reduce(
        cls,
        geometry: MapGeometry,
        wl: npt.NDArray[np.float64],
        cells: IntArray,
        counts: IntArray,
        sums: npt.NDArray[Any],
    ) -> CellSpectra:
        if cells.size == 0:
            return cls.empty(geometry, wl)
        order = np.argsort(cells, kind="stable")
        c = cells[order]
        starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
        return cls(
            geometry,
            wl,
            c[starts],
            np.add.reduceat(counts[order], starts),
            np.add.reduceat(sums[order], starts, axis=0, dtype=np.float64).astype(np.float32),
        )

    def merge(self, other: CellSpectra) -> CellSpectra:
        """The store of both point sets (same geometry and bands)."""
        if (
            other.geometry != self.geometry
            or other.wavelengths_nm.shape != self.wavelengths_nm.shape
            or not np.allclose(other.wavelengths_nm, self.wavelengths_nm)
        ):
            raise InputError("CellSpectra.merge: stores differ in map geometry or bands")
        return self._reduce(
            self.geometry,
            self.wavelengths_nm,
            np.concatenate([self.cell_index, other.cell_index]),
            np.concatenate([self.count, other.count]),
            np.concatenate([self.sum, other.sum]),
        )

    def regrid(self, geometry: MapGeometry) -> CellSpectra:
        """The same spectra on another grid (each stored cell goes to the cell holding its centre; cells that
        fall together are pooled, cells outside are dropped). With grids aligned to multiples of the same cell
        size, as :meth:`MapGeometry.covering` makes them, cells map one to one and nothing changes."""
        g = self.geometry
        r, c = self.rows_cols
        x = g.x_min_m + (c + 0.5) * g.cell_m
        y = g.y_max_m - (r + 0.5) * g.cell_m
        rows, cols, inside = geometry.cell_of(x, y)
        flat = (rows * geometry.cols + cols)[inside].astype(np.int64)
        return self._reduce(geometry, self.wavelengths_nm, flat, self.count[inside], self.sum[inside])

    def __len__(self) -> int:
        return int(self.cell_index.size)

    @property
    def mean(self) -> npt.NDArray[np.float32]:
        """(K, B) float32 mean reflectance per stored cell."""
        return (self.sum.astype(np.float64) / np.maximum(self.count, 1)[:, None]).astype(np.float32)

    @property
    def rows_cols(self) -> tuple[IntArray, IntArray]:
        """(K,) rows and (K,) columns of the stored cells."""
        return self.cell_index // self.geometry.cols, self.cell_index % self.geometry.cols

    def to_layer(self, values: npt.ArrayLike) -> Float32Layer:
        """Scatter per-cell values (K,) or (K, C) into a (rows, cols[, C]) float32 NaN-nodata layer."""
        v = np.asarray(values, dtype=np.float32)
        if v.shape[:1] != (len(self),):
            raise InputError(f"values: expected one row per stored cell ({len(self)}), got shape {v.shape}")
        n = self.geometry.rows * self.geometry.cols
        out = np.full((n, *v.shape[1:]), np.nan, dtype=np.float32)
        out[self.cell_index] = v
        return out.reshape(*self.geometry.shape, *v.shape[1:])

    def index_layer(
        self, index: Callable[[npt.NDArray[np.float32], npt.NDArray[np.float64]], npt.ArrayLike]
    ) -> Float32Layer:
        """Any spectral index of the mean spectra as a layer: ``index(mean (K, B), wavelengths_nm (B,))``."""
        return self.to_layer(index(self.mean, self.wavelengths_nm))

    def ndvi(self, width_nm: float = 0.0) -> Float32Layer:
        """NDVI of each cell's mean spectrum, (rows, cols) float32."""
        return self.to_layer(ndvi(self.mean, self.wavelengths_nm, width_nm))

    def false_colour(self) -> Float32Layer:
        """False colour of each cell's mean spectrum, (rows, cols, 3) float32."""
        return self.to_layer(false_colour(self.mean))

    def count_layer(self) -> Float32Layer:
        """Points per cell (rows, cols) float32, NaN where none."""
        return self.to_layer(self.count.astype(np.float32))


def _reduce_cells(cells: IntArray, counts: IntArray, sums: npt.NDArray[Any]) -> tuple[IntArray, IntArray, FloatArray]:
    """Pool rows with the same flat cell: sorted unique cells (K,), summed counts (K,), summed (K, C) float64."""
    order = np.argsort(cells, kind="stable")
    c = cells[order]
    starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
    return (
        c[starts],
        np.add.reduceat(counts[order], starts),
        np.add.reduceat(sums[order], starts, axis=0, dtype=np.float64),
    )


@dataclass(frozen=True, eq=False)
class CellBands:
    """Per-cell sums of the VIS-NIR layers' channels (``fusion.spectral.CHANNELS``: NDVI's red and NIR window
    means, the false colour's three thirds), for the K cells with data.

    ``cell_index`` (K,) int64 flat ``row * cols + col``, sorted; ``count`` (K,) int64 points per cell; ``sum``
    (K, 5) float64 sums of the points' channel means (reflectance); ``bands`` the band runs they were taken
    over. The channels are linear in the spectrum, so :meth:`ndvi` and :meth:`false_colour` equal those of the
    cell's mean spectrum (``CellSpectra.ndvi(width)`` / ``.false_colour()`` of the same points), at 6 numbers a
    cell instead of 302.
    """

    geometry: MapGeometry
    bands: LayerBands
    cell_index: IntArray
    count: IntArray
    sum: FloatArray

    @classmethod
    def empty(cls, geometry: MapGeometry, bands: LayerBands) -> CellBands:
        z = np.zeros(0, np.int64)
        return cls(geometry, bands, z, z.copy(), np.zeros((0, len(CHANNELS))))

    @classmethod
    def from_points(
        cls, geometry: MapGeometry, points_world_m: npt.ArrayLike, channels: npt.ArrayLike, bands: LayerBands
    ) -> CellBands:
        """Accumulate (N, 5) channels (``bands.channels``) at (N, 3) world points; points outside or with a NaN
        channel are left out."""
        acc = CellBandAccumulator(geometry, bands)
        acc.add(points_world_m, channels)
        return acc.result()

    def merge(self, other: CellBands) -> CellBands:
        """The store of both point sets (same geometry and bands)."""
        if other.geometry != self.geometry or other.bands != self.bands:
            raise InputError("CellBands.merge: stores differ in map geometry or bands")
        c, n, s = _reduce_cells(
            np.concatenate([self.cell_index, other.cell_index]),
            np.concatenate([self.count, other.count]),
            np.concatenate([self.sum, other.sum]),
        )
        return CellBands(self.geometry, self.bands, c, n, s)

    def regrid(self, geometry: MapGeometry) -> CellBands:
        """The same cells on another grid (as :meth:`CellSpectra.regrid`: one to one between aligned grids)."""
        g = self.geometry
        r, c = self.cell_index // g.cols, self.cell_index % g.cols
        rows, cols, inside = geometry.cell_of(g.x_min_m + (c + 0.5) * g.cell_m, g.y_max_m - (r + 0.5) * g.cell_m)
        flat = (rows * geometry.cols + cols)[inside].astype(np.int64)
        if flat.size == 0:
            return CellBands.empty(geometry, self.bands)
        cells, n, s = _reduce_cells(flat, self.count[inside], self.sum[inside])
        return CellBands(geometry, self.bands, cells, n, s)

    def __len__(self) -> int:
        return int(self.cell_index.size)

    @property
    def mean(self) -> FloatArray:
        """(K, 5) float64 mean channels per stored cell."""
        return self.sum / np.maximum(self.count, 1)[:, None]

    def to_layer(self, values: npt.ArrayLike) -> Float32Layer:
        """Scatter per-cell values (K,) or (K, C) into a (rows, cols[, C]) float32 NaN-nodata layer."""
        v = np.asarray(values, dtype=np.float32)
        if v.shape[:1] != (len(self),):
            raise InputError(f"values: expected one row per stored cell ({len(self)}), got shape {v.shape}")
        out = np.full((self.geometry.rows * self.geometry.cols, *v.shape[1:]), np.nan, dtype=np.float32)
        out[self.cell_index] = v
        return out.reshape(*self.geometry.shape, *v.shape[1:])

    def ndvi(self, width_nm: float | None = None) -> Float32Layer:
        """NDVI of each cell's mean spectrum, (rows, cols) float32. The window is the one the channels were summed
        over (``bands.width_nm``); asking for another raises InputError (the bands are gone)."""
        if width_nm is not None and not np.isclose(width_nm, self.bands.width_nm):
            raise InputError(
                f"CellBands.ndvi: the channels were summed over {self.bands.width_nm:g} nm windows, not {width_nm:g} nm"
            )
        return self.to_layer(ndvi_from_channels(self.mean))

    def false_colour(self) -> Float32Layer:
        """False colour of each cell's mean spectrum, (rows, cols, 3) float32."""
        return self.to_layer(false_colour_from_channels(self.mean))

    def count_layer(self) -> Float32Layer:
        """Points per cell (rows, cols) float32, NaN where none."""
        return self.to_layer(self.count.astype(np.float32))


ACCUMULATOR_TILE_CELLS = 64  # a tile is 64 x 64 cells (1.28 m at 2 cm): 200 kB, allocated when first touched
_MAX_DENSE_CELLS = 64 * ACCUMULATOR_TILE_CELLS**2  # one add() bins into one dense block over up to 64 tiles


class CellBandAccumulator:
    """Builds a :class:`CellBands` from frame after frame of points in O(points of the frame): per-cell counts
    and channel sums live in square tiles of the geometry, allocated when a point first falls in them, so
    memory follows the mapped area and nothing already stored is copied when a frame is added (a merge of sorted
    stores re-sorts every stored cell each frame). Sums are float64 in the order the points came, so the same
    points in the same order give the same bits.
    """

    def __init__(self, geometry: MapGeometry, bands: LayerBands, tile_cells: int = ACCUMULATOR_TILE_CELLS) -> None:
        if tile_cells < 1:
            raise InputError(f"tile_cells: must be >= 1, got {tile_cells}")
        self.geometry, self.bands, self.tile = geometry, bands, int(tile_cells)
        self._tile_cols = -(-geometry.cols // self.tile)
        self._tiles: dict[int, tuple[IntArray, FloatArray]] = {}  # key -> (count (T*T,), sums (C, T*T))
        self.n_points = 0

    def add(self, points_world_m: npt.ArrayLike, channels: npt.ArrayLike) -> None:
        """Add (N, 5) channels at (N, 3) world points; points outside the grid or with a NaN channel are left
        out."""
        p = _points(points_world_m)
        ch = _values(channels, p.shape[0], "channels", (len(CHANNELS),)).astype(np.float64, copy=False)
        r, c, inside = self.geometry.cell_of(p[:, 0], p[:, 1])
        ok = inside & np.isfinite(ch).all(axis=1)
        if not ok.all():
            r, c, ch = r[ok], c[ok], ch[ok]
        if r.size == 0:
            return
        self.n_points += int(r.size)
        t = self.tile
        tr, tc = r // t, c // t
        tr0, tc0 = int(tr.min()), int(tc.min())
        ntr, ntc = int(tr.max()) - tr0 + 1, int(tc.max()) - tc0 + 1
        if ntr * ntc * t * t <= _MAX_DENSE_CELLS:
            self._add_block(tr0, tc0, ntr, ntc, r - tr0 * t, c - tc0 * t, ch)
            return
        # Points spread far apart (a stray far point): each tile's points on their own.
        key = tr * self._tile_cols + tc
        keys, inverse = np.unique(key, return_inverse=True)
        for k, kk in enumerate(keys):  # one vectorised pass per tile touched, not per point
            sel = inverse == k
            r0, c0 = divmod(int(kk), self._tile_cols)
            self._add_block(r0, c0, 1, 1, r[sel] - r0 * t, c[sel] - c0 * t, ch[sel])

    def _add_block(
        self, tr0: int, tc0: int, ntr: int, ntc: int, r_local: IntArray, c_local: IntArray, ch: FloatArray
    ) -> None:
        """Bin points (rows/cols relative to tile (tr0, tc0)) over ntr x ntc tiles, then add tile by tile."""
        t = self.tile
        width = ntc * t
        flat = r_local * width + c_local
        size = ntr * t * width
        count = np.bincount(flat, minlength=size).reshape(ntr, t, ntc, t)
        sums = np.stack([np.bincount(flat, weights=ch[:, k], minlength=size) for k in range(ch.shape[1])])
        sums4 = sums.reshape(ch.shape[1], ntr, t, ntc, t)
        for i in range(ntr):  # the few tiles the block spans
            for j in range(ntc):
                block = count[i, :, j, :]
                if not block.any():
                    continue
                key = (tr0 + i) * self._tile_cols + tc0 + j
                tile = self._tiles.get(key)
                if tile is None:
                    tile = (np.zeros(t * t, np.int64), np.zeros((ch.shape[1], t * t)))
                    self._tiles[key] = tile
                tile_count, tile_sums = tile
                tile_count += block.reshape(-1)
                tile_sums += sums4[:, i, :, j, :].reshape(ch.shape[1], -1)

    def result(self) -> CellBands:
        """The cells with data so far, as a :class:`CellBands` (the accumulator can go on adding)."""
        if not self._tiles:
            return CellBands.empty(self.geometry, self.bands)
        t, cells, counts, sums = self.tile, [], [], []
        for key, (n, s) in self._tiles.items():
            local = np.flatnonzero(n)
            tr, tc = divmod(key, self._tile_cols)
            row, col = tr * t + local // t, tc * t + local % t
            cells.append(row * self.geometry.cols + col)
            counts.append(n[local])
            sums.append(s[:, local].T)
        flat = np.concatenate(cells)
        order = np.argsort(flat)
        return CellBands(
            self.geometry, self.bands, flat[order], np.concatenate(counts)[order], np.concatenate(sums)[order]
        )
