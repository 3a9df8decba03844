"""The world frame in the output CRS (issue 19): what a georeferenced run grids its layers on.

With a :class:`groundmap.geo.Georeference` the layers are gridded on the axes of the projected CRS (north up,
cells at multiples of ``map.cell_m`` in easting/northing, so the runs of one field share one grid), not on the
world frame's axes. :class:`MapProjection` takes world points there exactly:

    world --(enu_from_world)--> ENU at the origin --(numpy)--> ECEF (WGS84) --(pyproj)--> easting, northing,
    ellipsoidal height

The ENU -> ECEF step is a rigid motion (the tangent frame's rotation and the origin's ECEF position); the rest is
one vectorised PROJ call per chunk of points. The cheaper local similarity (easting/northing = origin + scale x
rotation by the meridian convergence, both at the origin) was measured and is not used for points: 2.9 mm off at
100 m from the origin, 15 mm at 500 m, 21 mm at 700 m (UTM 33N, 48.2 N 16.37 E), over the 1 mm bar; the exact
path costs 0.57 CPU-us a point (1.1 CPU-s for 2 M points). Heights are WGS84 ellipsoidal heights, not the ENU
up (which drops below the ellipsoid by d^2 / 2R: 2 mm at 160 m, 8 cm at 1 km).

Two things are moved by the local rotation at the origin instead (:meth:`MapProjection.poses`): the orientation
of a vehicle pose, which only turns the footprint the vibration layer spreads a sample over (the convergence
changes by ~1.6e-4 rad a km: 0.06 mm at a 0.35 m footprint corner), and nothing else. The VIS-NIR cells, summed
on a world-anchored grid while driving, are resampled nearest-neighbour onto the CRS grid (:func:`resample_cells`):
each CRS cell takes the world cell its centre falls in, a displacement of at most half a cell diagonal (1.4 cm
at 2 cm cells, 0.77 cm on average) and no pooling, so NDVI values are the world cells' own.
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar

import numpy as np
import numpy.typing as npt
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from groundmap.errors import InputError
from groundmap.geo import Georeference
from groundmap.geometry import FloatArray, OutOfRange, Trajectory
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.layers import CellBands, CellSpectra

#: WGS84 geocentric (ECEF, m) and geographic 3D (lon, lat, ellipsoidal height with always_xy).
ECEF_CRS = "EPSG:4978"
GEODETIC_3D_CRS = "EPSG:4979"
#: Points projected at a time: ~25 MB of float64 scratch whatever the map's size.
PROJECT_CHUNK = 1 << 20

Cells = TypeVar("Cells", CellBands, CellSpectra)


def projected_crs(name: str) -> CRS:
    """The CRS named ``name`` (``EPSG:32633``, WKT, PROJ string), which must be a projected one in metres."""
    try:
        crs = CRS.from_user_input(name)
    except CRSError as err:
        raise InputError(f"CRS {name!r}: not a CRS PROJ knows ({err})") from err
    if not crs.is_projected:
        raise InputError(f"CRS {name!r}: not a projected CRS (the layers need easting/northing in metres)")
    unit = crs.axis_info[0].unit_name if crs.axis_info else ""
    if unit not in ("metre", "meter"):
        raise InputError(f"CRS {name!r}: its axes are in {unit!r}, not metres")
    return crs


def ecef_from_enu(latitude_deg: float, longitude_deg: float, ecef_origin_m: npt.ArrayLike) -> FloatArray:
    """(4, 4) ECEF from the ENU tangent frame at a geodetic latitude/longitude whose ECEF position is given."""
    lat, lon = np.radians(latitude_deg), np.radians(longitude_deg)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    T = np.eye(4)
    # columns: east, north, up in ECEF
    T[:3, :3] = np.array([[-so, -sl * co, cl * co], [co, -sl * so, cl * so], [0.0, cl, sl]])
    T[:3, 3] = np.asarray(ecef_origin_m, dtype=np.float64)
    return T


class MapProjection:
    """World-frame points and poses in the georeference's projected CRS (easting, northing, ellipsoidal height)."""

    def __init__(self, georeference: Georeference) -> None:
        self.georeference = georeference
        self.crs = projected_crs(georeference.crs)
        o = georeference.enu_origin
        to_ecef = Transformer.from_crs(GEODETIC_3D_CRS, ECEF_CRS, always_xy=True)
        origin_ecef = np.array(to_ecef.transform(o.longitude_deg, o.latitude_deg, o.altitude_m), dtype=np.float64)
        enu_from_world = np.asarray(georeference.enu_from_world, dtype=np.float64)
        if enu_from_world.shape != (4, 4) or not np.all(np.isfinite(enu_from_world)):
            raise InputError(f"georeference: enu_from_world must be a finite 4x4 transform, got {enu_from_world.shape}")
        self.ecef_from_world = ecef_from_enu(o.latitude_deg, o.longitude_deg, origin_ecef) @ enu_from_world
        self._world_from_ecef = np.linalg.inv(self.ecef_from_world)
        self._to_crs = Transformer.from_crs(CRS(ECEF_CRS), self.crs.to_3d(), always_xy=True)
        # The local linear map world -> CRS at the world origin (central differences over 1 m): its rotation part
        # turns pose orientations, its scale is the grid length of a ground metre there (UTM's k times the height
        # reduction R / (R + h)).
        e = np.vstack([np.eye(3), -np.eye(3)])
        f = self.points(e)
        J = (f[:3] - f[3:]).T / 2.0  # columns: d(E, N, h) / d(world x, y, z)
        U, _, Vt = np.linalg.svd(J)
        self.crs_from_world_rotation: FloatArray = U @ Vt
        self.scale_factor = float(np.mean(np.linalg.svd(J[:2], compute_uv=False)))  # easting/northing rows
        self.origin_crs_m: FloatArray = self.points(np.zeros((1, 3)))[0]

    @property
    def crs_name(self) -> str:
        """The CRS as the georeference names it (``EPSG:32633``), what the GeoTIFFs and GeoPackages carry."""
        return self.georeference.crs

    @property
    def epsg(self) -> int | None:
        return self.crs.to_epsg()

    @property
    def convergence_deg(self) -> float:
        """The meridian convergence at the origin: the angle from true north to grid north, degrees, clockwise
        (pyproj's ``get_factors`` sign: positive east of a UTM zone's central meridian in the north)."""
        R_enu = np.asarray(self.georeference.enu_from_world, dtype=np.float64)[:3, :3]
        # true north in world coordinates, then in the CRS
        north_crs = self.crs_from_world_rotation @ (R_enu.T @ np.array([0.0, 1.0, 0.0]))
        return float(np.degrees(np.arctan2(-north_crs[0], north_crs[1])))

    def points(self, points_world_m: npt.ArrayLike) -> FloatArray:
        """(N, 3) world points (m) -> (N, 3) easting, northing, ellipsoidal height (m), float64; NaN stays NaN."""
        p = np.asarray(points_world_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise InputError(f"MapProjection.points: expected (N, 3) points, got shape {p.shape}")
        out = np.empty_like(p)
        R, t = self.ecef_from_world[:3, :3], self.ecef_from_world[:3, 3]
        for a in range(0, p.shape[0], PROJECT_CHUNK):
            q = p[a : a + PROJECT_CHUNK] @ R.T + t
            x, y, z = (np.ascontiguousarray(q[:, k]) for k in range(3))
            self._to_crs.transform(x, y, z, inplace=True)
            out[a : a + PROJECT_CHUNK, 0], out[a : a + PROJECT_CHUNK, 1], out[a : a + PROJECT_CHUNK, 2] = x, y, z
        bad = ~np.all(np.isfinite(p), axis=1) | ~np.all(np.isfinite(out), axis=1)
        if bad.any():
            out[bad] = np.nan
        return out

    def to_world(self, points_crs_m: npt.ArrayLike) -> FloatArray:
        """The inverse of :meth:`points`: (N, 3) easting, northing, ellipsoidal height -> (N, 3) world (m)."""
        q = np.asarray(points_crs_m, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 3:
            raise InputError(f"MapProjection.to_world: expected (N, 3) points, got shape {q.shape}")
        x, y, z = (np.array(q[:, k], dtype=np.float64) for k in range(3))
        self._to_crs.transform(x, y, z, direction="INVERSE", inplace=True)
        ecef = np.stack([x, y, z], axis=1)
        world: FloatArray = ecef @ self._world_from_ecef[:3, :3].T + self._world_from_ecef[:3, 3]
        return world

    def poses(self, world_from_body: npt.ArrayLike) -> FloatArray:
        """(N, 4, 4) world poses -> CRS poses: the position exact (:meth:`points`), the orientation turned by the
        local rotation at the origin (grid convergence and the world's heading)."""
        T = np.asarray(world_from_body, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise InputError(f"MapProjection.poses: expected (N, 4, 4) poses, got shape {T.shape}")
        out = np.array(T)
        if T.shape[0]:
            out[:, :3, :3] = self.crs_from_world_rotation @ T[:, :3, :3]
            out[:, :3, 3] = self.points(T[:, :3, 3])
        return out

    def trajectory(self, trajectory: Trajectory | None) -> Trajectory | None:
        """The trajectory's poses in the CRS (:meth:`poses`), same stamps; None stays None."""
        if trajectory is None:
            return None
        return Trajectory(trajectory.t_ns, self.poses(trajectory.world_from_body))


def grid_frame(
    projection: MapProjection | None,
    points_world_m: FloatArray,
    trajectory: Trajectory | None,
    imu_world_from_vehicle: FloatArray,
) -> tuple[FloatArray, Trajectory | None, FloatArray]:
    """What the layers are gridded from, in the frame of the grid: the CRS with a projection, else the world
    frame as they are (the same objects: a run without a georeference grids exactly what it gridded before)."""
    if projection is None:
        return points_world_m, trajectory, imu_world_from_vehicle
    return (
        projection.points(points_world_m),
        projection.trajectory(trajectory),
        projection.poses(imu_world_from_vehicle),
    )


def _dilate(mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """A (rows, cols) mask grown by one cell in all eight directions (separable: rows, then columns)."""
    d = mask.copy()
    d[1:] |= mask[:-1]
    d[:-1] |= mask[1:]
    e = d.copy()
    e[:, 1:] |= d[:, :-1]
    e[:, :-1] |= d[:, 1:]
    return e


def resample_cells(cells: Cells, projection: MapProjection, geometry: MapGeometry, height_world_m: float) -> Cells:
    """World-anchored VIS-NIR cells (:class:`CellBands` or :class:`CellSpectra`) on the CRS grid ``geometry``,
    nearest neighbour: each CRS cell whose centre falls in a world cell with data takes that cell's count and
    sums (a CRS cell's centre is at most half a world cell's diagonal from the data it shows). ``height_world_m``:
    the world z the cells lie at (the ground's; its effect on easting/northing is ~1e-4 of it a km from the
    origin)."""
    src = cells.geometry
    if len(cells) == 0:
        return dataclasses.replace(cells, geometry=geometry)
    r, c = cells.cell_index // src.cols, cells.cell_index % src.cols
    centres = np.stack(
        [src.x_min_m + (c + 0.5) * src.cell_m, src.y_max_m - (r + 0.5) * src.cell_m, np.full(r.shape, height_world_m)],
        axis=1,
    )
    ens = projection.points(centres)
    rows, cols, inside = geometry.cell_of(ens[:, 0], ens[:, 1])
    hit = np.zeros(geometry.rows * geometry.cols, dtype=bool)
    hit[(rows * geometry.cols + cols)[inside]] = True
    # A CRS cell's nearest world cell has its centre within half a diagonal, so it maps at most one cell away.
    candidates = np.flatnonzero(_dilate(hit.reshape(geometry.shape)))
    cr, cc = candidates // geometry.cols, candidates % geometry.cols
    h = float(np.median(ens[:, 2])) if np.isfinite(ens[:, 2]).any() else 0.0
    query = np.stack(
        [
            geometry.x_min_m + (cc + 0.5) * geometry.cell_m,
            geometry.y_max_m - (cr + 0.5) * geometry.cell_m,
            np.full(cr.shape, h),
        ],
        axis=1,
    )
    world = projection.to_world(query)
    sr, sc, s_in = src.cell_of(world[:, 0], world[:, 1])
    flat = sr * src.cols + sc
    pos = np.clip(np.searchsorted(cells.cell_index, flat), 0, len(cells) - 1)
    found = s_in & (cells.cell_index[pos] == flat)
    take = pos[found]
    return dataclasses.replace(
        cells,
        geometry=geometry,
        cell_index=candidates[found].astype(np.int64),
        count=cells.count[take],
        sum=cells.sum[take],
    )


def convex_hull_xy(points_xy: npt.ArrayLike) -> FloatArray:
    """(K, 2) counter-clockwise convex hull (Andrew's monotone chain) of (N >= 1, 2) points, not closed."""
    p = np.unique(np.asarray(points_xy, dtype=np.float64).reshape(-1, 2), axis=0)  # sorted by x, then y
    if p.shape[0] < 3:
        return p

    def chain(pts: FloatArray) -> list[FloatArray]:
        out: list[FloatArray] = []
        for q in pts:  # a few dozen corners a patch: not a hot path
            while len(out) >= 2:
                a, b = out[-2], out[-1]
                if (b[0] - a[0]) * (q[1] - a[1]) - (b[1] - a[1]) * (q[0] - a[0]) > 0:
                    break
                out.pop()
            out.append(q)
        return out

    lower, upper = chain(p), chain(p[::-1])
    return np.asarray(lower[:-1] + upper[:-1])


def footprint_polygons(
    poses: Trajectory,
    start_ns: npt.ArrayLike,
    end_ns: npt.ArrayLike,
    length_m: float,
    width_m: float,
    offset_x_m: float = 0.0,
) -> list[FloatArray]:
    """Each patch's ground as a polygon in the poses' frame (the CRS for :meth:`MapProjection.trajectory`): the
    convex hull of the vehicle footprint rectangles (``length_m`` x ``width_m``, centred ``offset_x_m`` ahead)
    at the poses from its ``start_ns`` up to, not including, its ``end_ns`` (at ``start_ns`` alone when no pose
    falls in between). (K, 2) counter-clockwise rings, one per patch. On a curve the hull covers the inside of
    the bend a little more than the union of the rectangles does."""
    hl, hw = length_m / 2.0, width_m / 2.0
    corners = np.array([[offset_x_m - hl, -hw], [offset_x_m + hl, -hw], [offset_x_m + hl, hw], [offset_x_m - hl, hw]])
    t = poses.t_ns
    out: list[FloatArray] = []
    for a, b in zip(np.asarray(start_ns, np.int64), np.asarray(end_ns, np.int64), strict=True):
        sel = (t >= a) & (t < b)
        T = poses.world_from_body[sel] if sel.any() else poses.interpolate(np.array([a]), OutOfRange.CLAMP)
        xy = (corners @ np.swapaxes(T[:, :2, :2], 1, 2)) + T[:, None, :2, 3]  # (n, 4, 2)
        out.append(convex_hull_xy(xy.reshape(-1, 2)))
    return out
