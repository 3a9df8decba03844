"""Where a run's world frame sits on the Earth (issue 19): the record every georeferenced output reads.

With GNSS the world frame of the map is the local east-north-up (ENU) tangent frame at the first fix (WGS84
ellipsoid, z up along the ellipsoid normal). ``enu_from_world`` places the run's world frame in it (the identity
when the pipeline already works in ENU); ``crs`` is the projected CRS the layers are written in (the field's UTM
zone by default, ``--crs`` otherwise). Without GNSS a run has no :class:`Georeference` (``map.origin`` is the
manual fallback) and writes exactly what it wrote before.

This module is a core record: numpy only, no projection library (the writers and the fusion stage use pyproj).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from groundmap.types import FloatArray


@dataclass(frozen=True)
class GeodeticPoint:
    """A WGS84 position: latitude and longitude in degrees, ellipsoidal height in metres."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float

    def to_dict(self) -> dict[str, float]:
        return {"latitude_deg": self.latitude_deg, "longitude_deg": self.longitude_deg, "altitude_m": self.altitude_m}


@dataclass(frozen=True, eq=False)
class Georeference:
    """The run's world frame on the Earth: the ENU tangent frame's geodetic origin, the world's pose in it, the CRS
    of the outputs."""

    enu_origin: GeodeticPoint
    crs: str  # e.g. "EPSG:32633": the projected CRS the layers, patches and trajectory are written in
    enu_from_world: FloatArray = field(default_factory=lambda: np.eye(4))

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame": "ENU tangent frame at the first GNSS fix (WGS84)",
            "enu_origin": self.enu_origin.to_dict(),
            "crs": self.crs,
            "enu_from_world": np.asarray(self.enu_from_world, dtype=np.float64).tolist(),
        }
