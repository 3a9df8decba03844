"""The end of a run's mapping: one :class:`MapGeometry` over everything mapped, and every top-view layer on it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from groundmap.geometry import FloatArray, Trajectory
from groundmap.mapping import layers as lay
from groundmap.mapping.catalog import LAYERS
from groundmap.mapping.config import MapConfig
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.terrain_layer import rasterize_terrain
from groundmap.mapping.vibration_layer import rasterize_vibration_rms

Layer = tuple[npt.NDArray[np.generic], str]  # (rows, cols[, bands]) values and their unit


def map_geometry(
    points_world_m: FloatArray, trajectory: Trajectory | None, config: MapConfig, footprint_width_m: float
) -> MapGeometry | None:
    """The grid covering the map points and the driven path (robust to a few far outliers), None if empty."""
    # One axis at a time, from the columns (no (N, 2) copies): the same percentiles as over the (N, 2) array, with
    # 8 bytes a point of scratch for the finish step where the map is the largest thing held.
    path = trajectory.world_from_body[:, :2, 3] if trajectory is not None else np.zeros((0, 2))
    if points_world_m.shape[0] == 0 and path.shape[0] == 0:
        return None
    finite = np.isfinite(points_world_m[:, 0]) & np.isfinite(points_world_m[:, 1])
    path_finite = np.all(np.isfinite(path), axis=1)
    n = int(np.count_nonzero(finite)) + int(np.count_nonzero(path_finite))
    if n == 0:
        return None
    lo, hi = np.zeros(2), np.zeros(2)
    for d in range(2):
        axis = np.concatenate([points_world_m[finite, d], path[path_finite, d]])
        if n > 1000:
            lo[d], hi[d] = np.percentile(axis, [0.05, 99.95], overwrite_input=True)
        else:
            lo[d], hi[d] = axis.min(), axis.max()
    fp = max(config.corridor_half_width_m, footprint_width_m)
    return MapGeometry.covering(lo[0] - fp, lo[1] - fp, hi[0] + fp, hi[1] + fp, config.cell_m, config.margin_m)


@dataclass(frozen=True, eq=False)
class LayerInputs:
    """What the layers are made of. ``temperature``: whether the points carry a used thermal temperature;
    ``spectra``: per-cell VIS-NIR spectra (None: no VIS-NIR); ``imu_*``: vibration samples with the vehicle
    pose at each; ``footprint_*``: the chassis under which they are spread."""

    points_world_m: FloatArray
    rgb: npt.NDArray[np.generic]  # (N, 3) 0..255
    temperature_degc: npt.NDArray[np.generic] | None  # (N,) degC
    spectra: lay.CellSpectra | lay.CellBands | None
    ndvi_width_nm: float
    imu_world_from_vehicle: FloatArray
    imu_accel_z_mps2: FloatArray
    footprint_length_m: float
    footprint_width_m: float
    #: per patch: (P, n, 4, 4) footprint poses, (P,) class (-1: none), (P,) probability; None: no terrain layer
    terrain: tuple[FloatArray, npt.NDArray[np.int64], FloatArray] | None = None


def map_layers(g: MapGeometry, inputs: LayerInputs, config: MapConfig) -> dict[str, Layer]:
    """Every layer the inputs support, by name (``mapping.catalog.LAYERS``), on the grid ``g``."""

    def unit(name: str) -> str:
        return LAYERS[name].unit

    out: dict[str, Layer] = {}
    pts = inputs.points_world_m
    if pts.shape[0]:
        out.update({name: (layer, unit(name)) for name, layer in _point_layers(g, inputs, config).items()})
    if inputs.spectra is not None:
        cells = inputs.spectra.regrid(g)
        out["ndvi"] = (cells.ndvi(inputs.ndvi_width_nm), unit("ndvi"))
        out["visnir_false_colour"] = (cells.false_colour(), unit("visnir_false_colour"))
    if inputs.imu_accel_z_mps2.size:
        rms, _ = rasterize_vibration_rms(
            g,
            inputs.imu_world_from_vehicle,
            inputs.imu_accel_z_mps2,
            inputs.footprint_length_m,
            inputs.footprint_width_m,
        )
        out["vibration_rms"] = (rms, unit("vibration_rms"))
    if inputs.terrain is not None and inputs.terrain[1].size:
        cls, prob = rasterize_terrain(g, *inputs.terrain, inputs.footprint_length_m, inputs.footprint_width_m)
        out["terrain_class"] = (cls, unit("terrain_class"))
        out["terrain_probability"] = (prob, unit("terrain_probability"))
    return out


POINT_CHUNK = 1 << 17  # points rasterised at a time: ~10 MB of scratch, whatever the map's size


def _point_layers(g: MapGeometry, inputs: LayerInputs, config: MapConfig) -> dict[str, npt.NDArray[np.generic]]:
    """The elevation, rgb, density (and thermal) layers of the map points, summed per cell chunk by chunk.

    The same layers as ``lay.rasterize_elevation`` / ``rasterize_rgb`` / ``rasterize_density`` /
    ``rasterize_thermal`` over the whole map (the same points and counts per cell; sums of cells split between
    chunks added in two parts, equal to float64 rounding), with each point's cell computed once for every layer
    and scratch for one chunk, not for the whole map (they held ~60 bytes a point each at once).
    """
    pts = inputs.points_world_m
    n_pts = pts.shape[0]
    rgb = np.asarray(inputs.rgb)
    lay._values(rgb, n_pts, "rgb", (3,))
    temp = None if inputs.temperature_degc is None else lay._values(inputs.temperature_degc, n_pts, "temperature_degc")
    stat = lay.ElevationStatistic(config.elevation_statistic)
    n = g.rows * g.cols
    k_all = np.zeros(n, np.int64)
    k_z, s_z = np.zeros(n, np.int64), np.zeros(n)
    ext_z = np.full(n, -np.inf if stat is lay.ElevationStatistic.MAX else np.inf)
    k_rgb, s_rgb = np.zeros(n, np.int64), np.zeros((3, n))
    k_t, s_t = np.zeros(n, np.int64), np.zeros(n)
    for a in range(0, n_pts, POINT_CHUNK):
        p = pts[a : a + POINT_CHUNK]
        r, c, inside = g.cell_of(p[:, 0], p[:, 1])
        flat = r * g.cols + c
        k_all += np.bincount(flat[inside], minlength=n)
        z = p[:, 2]
        ok = inside & np.isfinite(z)
        if stat is lay.ElevationStatistic.MEAN:
            s_z += np.bincount(flat[ok], weights=z[ok], minlength=n)
            k_z += np.bincount(flat[ok], minlength=n)
        elif stat is lay.ElevationStatistic.MAX:
            np.maximum.at(ext_z, flat[ok], z[ok])
        else:
            np.minimum.at(ext_z, flat[ok], z[ok])
        v = rgb[a : a + POINT_CHUNK].astype(np.float64)
        ok = inside & np.all(np.isfinite(v), axis=1)
        k_rgb += np.bincount(flat[ok], minlength=n)
        for b in range(3):
            s_rgb[b] += np.bincount(flat[ok], weights=v[ok, b], minlength=n)
        if temp is not None:
            t = np.asarray(temp[a : a + POINT_CHUNK], dtype=np.float64)
            ok = inside & np.isfinite(t)
            s_t += np.bincount(flat[ok], weights=t[ok], minlength=n)
            k_t += np.bincount(flat[ok], minlength=n)

    def mean(s: FloatArray, k: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        out = np.full(n, np.nan, dtype=np.float32)
        has = k > 0
        out[has] = (s[has] / k[has]).astype(np.float32)
        return out.reshape(g.shape)

    if stat is lay.ElevationStatistic.MEAN:
        elevation = mean(s_z, k_z)
    else:
        ext_z[~np.isfinite(ext_z)] = np.nan
        elevation = ext_z.astype(np.float32).reshape(g.shape)
    colour = np.full((n, 3), np.nan, dtype=np.float32)
    has = k_rgb > 0
    for b in range(3):
        colour[has, b] = (s_rgb[b][has] / k_rgb[has]).astype(np.float32)
    density = np.where(k_all > 0, k_all.astype(np.float64) / g.cell_m**2, np.nan)
    out: dict[str, npt.NDArray[np.generic]] = {
        "elevation": elevation,
        "rgb": lay.rgb_to_uint8(colour.reshape(*g.shape, 3))[0],
        "density": density.astype(np.float32).reshape(g.shape),
    }
    if temp is not None:
        out["thermal"] = mean(s_t, k_t)
    return out
