"""Scoring management zones against a simulated field's true soils (``truth/soils.npy`` of the two-soils scenario).

A zone raster (ZONES.tif, in a map CRS) and the truth (a grid in the simulator's world frame) meet through the
geodesy of ``truth/georef.json``: every zoned cell's centre goes from the CRS to WGS84, to the ENU frame of the
truth's origin and to the world frame, and is looked up in the soil grid. No resampling, so a cell is scored on the
soil under its centre.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import numpy.typing as npt
import rasterio

from groundmap.errors import InputError
from groundmap.geo import GeodeticPoint, crs_to_geodetic, geodetic_to_enu
from groundmap.mapping.grid import MapGeometry
from groundmap.yamlio import load_yaml


def zone_truth(zones_tif: Path, recording: Path) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64]]:
    """(zone, true soil) of every zoned cell (soil 0: the centre is off the truth's grid or on no soil)."""
    truth = Path(recording) / "truth"
    soils_path = truth / "soils.npy"
    if not soils_path.exists():
        raise InputError(f"{soils_path}: no true soils (only the two-soils scenario writes them)")
    geo = json.loads((truth / "georef.json").read_text())
    grid = MapGeometry.from_dict(load_yaml((truth / "map.yaml").read_text())["geometry"])
    soils = np.load(soils_path)
    with rasterio.open(zones_tif) as ds:
        z, t, crs = ds.read(1), ds.transform, ds.crs.to_string()
    r, c = np.nonzero(z > 0)
    x, y = t @ (c + 0.5, r + 0.5)
    o = geo["enu_origin"]
    lla = crs_to_geodetic(crs, np.stack([x, y, np.zeros_like(x)], axis=1))
    enu = geodetic_to_enu(GeodeticPoint(o["latitude_deg"], o["longitude_deg"], o["altitude_m"]), lla)
    T = np.asarray(geo["enu_from_world"])
    world = (enu - T[:3, 3]) @ T[:3, :3]
    rr, cc, inside = grid.cell_of(world[:, 0], world[:, 1])
    return z[r, c], np.where(inside, soils[rr, cc], 0).astype(np.int64)


def fraction_right(zones_tif: Path, recording: Path) -> float:
    """Share of the zoned cells on a soil that are in the right zone, under the best assignment of each zone to a
    soil (a zone is right for the soil most of its cells lie on, so k > 2 zones are not penalised for splitting a
    soil, only for mixing two)."""
    z, s = zone_truth(zones_tif, recording)
    z, s = z[s > 0], s[s > 0]
    if z.size == 0:
        raise InputError(f"{zones_tif}: no zoned cell lies on the true soils of {recording}")
    soils = np.unique(s)
    right = sum(max(int(np.sum(s[z == k] == v)) for v in soils) for k in np.unique(z))
    return float(right) / z.size
