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
from groundmap.mapping.vibration_layer import rasterize_vibration_rms

Layer = tuple[npt.NDArray[np.generic], str]  # (rows, cols[, bands]) values and their unit


def map_geometry(
    points_world_m: FloatArray, trajectory: Trajectory | None, config: MapConfig, footprint_width_m: float
) -> MapGeometry | None:
    """The grid covering the map points and the driven path (robust to a few far outliers), None if empty."""
    xy = [points_world_m[:, :2]] if points_world_m.shape[0] else []
    if trajectory is not None:
        xy.append(trajectory.world_from_body[:, :2, 3])
    if not xy:
        return None
    allxy = np.concatenate(xy)
    allxy = allxy[np.all(np.isfinite(allxy), axis=1)]
    if allxy.shape[0] == 0:
        return None
    lo = np.percentile(allxy, 0.05, axis=0) if allxy.shape[0] > 1000 else allxy.min(axis=0)
    hi = np.percentile(allxy, 99.95, axis=0) if allxy.shape[0] > 1000 else allxy.max(axis=0)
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


def map_layers(g: MapGeometry, inputs: LayerInputs, config: MapConfig) -> dict[str, Layer]:
    """Every layer the inputs support, by name (``mapping.catalog.LAYERS``), on the grid ``g``."""

    def unit(name: str) -> str:
        return LAYERS[name].unit

    out: dict[str, Layer] = {}
    pts = inputs.points_world_m
    if pts.shape[0]:
        out["elevation"] = (lay.rasterize_elevation(g, pts, config.elevation_statistic), unit("elevation"))
        out["rgb"] = (lay.rgb_to_uint8(lay.rasterize_rgb(g, pts, inputs.rgb))[0], unit("rgb"))
        out["density"] = (lay.rasterize_density(g, pts), unit("density"))
        if inputs.temperature_degc is not None:
            out["thermal"] = (lay.rasterize_thermal(g, pts, inputs.temperature_degc), unit("thermal"))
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
    return out
