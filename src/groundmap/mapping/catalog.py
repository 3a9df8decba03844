"""The top-view layers a run can write: one record per layer with its file name, unit and description.

The pipeline, the GeoTIFF writer, the report and the evaluation all take a layer's unit and description from
here, so a layer is named and described in one place.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LayerInfo:
    name: str  # file stem under OUT/layers/ (multi-band reflectance layers add _red/_green/_blue)
    unit: str
    description: str
    categorical: bool = False  # class indices (uint8, 255 = none) written with a colour table


LAYERS: dict[str, LayerInfo] = {
    info.name: info
    for info in (
        LayerInfo("elevation", "m", "ground height above the world origin (z up), mean per cell"),
        LayerInfo("rgb", "8-bit sRGB", "mean colour of the stereo points per cell"),
        LayerInfo("density", "points/m^2", "stereo map points per square metre"),
        LayerInfo("thermal", "degC", "surface temperature from the thermal camera, mean per cell"),
        LayerInfo("ndvi", "1", "NDVI of the cell's mean VIS-NIR spectrum (670/800 nm)"),
        LayerInfo(
            "visnir_false_colour",
            "reflectance",
            "VIS-NIR false colour: means of the first, second and last third of the bands",
        ),
        LayerInfo(
            "vibration_rms", "m/s^2", "RMS vertical dynamic acceleration of the IMU samples taken over each cell"
        ),
        LayerInfo(
            "terrain_class",
            "class",
            "terrain class (or unsupervised cluster) of the patches whose footprints covered the cell "
            "(255: none; names in changes.json terrain.names)",
            categorical=True,
        ),
        LayerInfo("terrain_probability", "1", "probability of the cell's terrain class (mean over its patches)"),
    )
}
