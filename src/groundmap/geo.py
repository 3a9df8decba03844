"""Where a run's world frame sits on the Earth (issue 19): the record every georeferenced output reads.

With GNSS the world frame of the map is the local east-north-up (ENU) tangent frame at the first fix (WGS84
ellipsoid, z up along the ellipsoid normal). ``enu_from_world`` places the run's world frame in it (the identity
when the pipeline already works in ENU); ``crs`` is the projected CRS the layers are written in (the field's UTM
zone by default, ``--crs`` otherwise). Without GNSS a run has no :class:`Georeference` (``map.origin`` is the
manual fallback) and writes exactly what it wrote before.

The conversions every part needs (the simulator, the fusion stage, the writers, the mosaic) are here once, all of
them pyproj's: PROJ's ``topocentric`` conversion over ECEF between geodetic and ENU (exact, no flat-Earth
approximation), and EPSG:4326 to the output CRS.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import pyproj

from groundmap.errors import InputError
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


@functools.lru_cache(maxsize=16)
def _enu_transformer(lat_deg: float, lon_deg: float, alt_m: float) -> pyproj.Transformer:
    """Geodetic (lon, lat deg, ellipsoidal h m) -> ENU (m) at the origin: geodetic -> ECEF -> tangent frame."""
    return pyproj.Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat_deg!r} +lon_0={lon_deg!r} +h_0={alt_m!r}"
    )


@functools.lru_cache(maxsize=16)
def _crs_transformer(crs: str) -> pyproj.Transformer:
    return pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True)


def _origin_key(origin: GeodeticPoint) -> tuple[float, float, float]:
    return float(origin.latitude_deg), float(origin.longitude_deg), float(origin.altitude_m)


def geodetic_to_enu(origin: GeodeticPoint, lla: npt.ArrayLike) -> FloatArray:
    """(N, 3) latitude_deg, longitude_deg, altitude_m -> (N, 3) east, north, up (m) in the tangent frame at
    ``origin``."""
    g = np.atleast_2d(np.asarray(lla, dtype=np.float64))
    e, n, u = _enu_transformer(*_origin_key(origin)).transform(g[:, 1], g[:, 0], g[:, 2])
    return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=1)


def enu_to_geodetic(origin: GeodeticPoint, enu_m: npt.ArrayLike) -> FloatArray:
    """(N, 3) ENU (m) at ``origin`` -> (N, 3) latitude_deg, longitude_deg, altitude_m (ellipsoidal)."""
    p = np.atleast_2d(np.asarray(enu_m, dtype=np.float64))
    lon, lat, alt = _enu_transformer(*_origin_key(origin)).transform(p[:, 0], p[:, 1], p[:, 2], direction="INVERSE")
    return np.stack([np.asarray(lat), np.asarray(lon), np.asarray(alt)], axis=1)


def geodetic_to_crs(crs: str, lla: npt.ArrayLike) -> FloatArray:
    """(N, 3) latitude_deg, longitude_deg, altitude_m -> (N, 3) the CRS's x, y (easting, northing for UTM) and the
    altitude unchanged (ellipsoidal)."""
    g = np.atleast_2d(np.asarray(lla, dtype=np.float64))
    x, y = _crs_transformer(crs).transform(g[:, 1], g[:, 0])
    return np.stack([np.asarray(x), np.asarray(y), g[:, 2]], axis=1)


def crs_to_geodetic(crs: str, xyz: npt.ArrayLike) -> FloatArray:
    """The inverse of :func:`geodetic_to_crs`."""
    p = np.atleast_2d(np.asarray(xyz, dtype=np.float64))
    lon, lat = _crs_transformer(crs).transform(p[:, 0], p[:, 1], direction="INVERSE")
    return np.stack([np.asarray(lat), np.asarray(lon), p[:, 2]], axis=1)


def utm_crs(latitude_deg: float, longitude_deg: float) -> str:
    """ "EPSG:326NN" / "EPSG:327NN": the WGS84 UTM zone that holds a point, with the grid's two exceptions (zone
    32V widened over south-west Norway, the Svalbard zones 31X-37X); a point on a zone border takes the east zone.
    EPSG's areas of use overlap at the borders and ignore the exceptions, so the zone is computed, not queried."""
    if not (-80.0 <= latitude_deg <= 84.0 and -180.0 <= longitude_deg <= 180.0):
        raise InputError(
            f"no WGS84 UTM zone for latitude {latitude_deg} deg, longitude {longitude_deg} deg "
            "(UTM covers 80 S to 84 N; longitude within [-180, 180])"
        )
    zone = math.floor((longitude_deg + 180.0) / 6.0) % 60 + 1
    if 56.0 <= latitude_deg < 64.0 and 3.0 <= longitude_deg < 12.0:
        zone = 32
    elif latitude_deg >= 72.0 and 0.0 <= longitude_deg < 42.0:
        zone = 31 if longitude_deg < 9.0 else 33 if longitude_deg < 21.0 else 35 if longitude_deg < 33.0 else 37
    return f"EPSG:{(32600 if latitude_deg >= 0 else 32700) + zone}"


def world_to_crs(georef: Georeference, points_world_m: npt.ArrayLike) -> FloatArray:
    """(N, 3) points of the run's world frame -> (N, 3) in ``georef.crs`` (x, y) with the ellipsoidal altitude."""
    p = np.atleast_2d(np.asarray(points_world_m, dtype=np.float64))
    T = np.asarray(georef.enu_from_world, dtype=np.float64)
    return geodetic_to_crs(georef.crs, enu_to_geodetic(georef.enu_origin, p @ T[:3, :3].T + T[:3, 3]))
