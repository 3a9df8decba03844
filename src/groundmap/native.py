"""Typed wrappers over the private compiled core ``groundmap._native``."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError, NativeUnavailableError

try:
    from groundmap import _native  # type: ignore[attr-defined]
except ImportError as err:  # pragma: no cover - only when the package was not built
    _native = None
    _IMPORT_ERROR: ImportError | None = err
else:
    _IMPORT_ERROR = None


_UNAVAILABLE = "groundmap's compiled core is not available ({}); reinstall groundmap"


def available() -> bool:
    return _native is not None


def abi_version() -> int:
    if _native is None:
        raise NativeUnavailableError(_UNAVAILABLE.format(_IMPORT_ERROR))
    return int(_native.abi_version)


def voxel_average(
    xyz: npt.ArrayLike, attrs: npt.ArrayLike | None, voxel_m: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """Mean position and attributes of the points in each cubic voxel of edge ``voxel_m`` (metres).

    xyz: (N, 3) positions; attrs: (N, K) per-point attributes (NaN = missing, left out of that mean).
    Returns (M, 3) float64 means, (M, K) float32 means and (M,) int64 counts, voxels in order of first point.
    """
    if _native is None:
        raise NativeUnavailableError(_UNAVAILABLE.format(_IMPORT_ERROR))
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"voxel_average: xyz must have shape (N, 3), got {p.shape}")
    a = np.zeros((p.shape[0], 0), np.float32) if attrs is None else np.asarray(attrs, dtype=np.float32)
    if a.ndim == 1:
        a = a[:, None]
    if a.shape[0] != p.shape[0]:
        raise InputError(f"voxel_average: attrs has {a.shape[0]} rows, xyz has {p.shape[0]}")
    if not voxel_m > 0:
        raise InputError(f"voxel_average: voxel_m must be > 0, got {voxel_m}")
    out_xyz, out_attrs, count = _native.voxel_average(p, a, float(voxel_m))
    return out_xyz, out_attrs, count


def _require_native() -> None:
    if _native is None:
        raise NativeUnavailableError(f"groundmap's compiled core is not available ({_IMPORT_ERROR}); "
                                     "reinstall groundmap")


class RaycastScene:
    """A heightfield terrain (cell-centre samples on a ``MapGeometry``-style grid) plus analytic obstacles.

    heights_m: (rows, cols) float32 terrain heights; cell (r, c) centre is x = x_min_m + (c + 0.5) cell_m,
    y = y_max_m - (r + 0.5) cell_m (row 0 = largest y), heights bilinear between centres.
    cylinders: (K, 8) float64 rows [p0 xyz, p1 xyz, radius, id]; boxes: (K, 16) rows [centre xyz, half-extents xyz,
    world_from_box rotation (9, row-major), id]; ids are positive ints (0 is the terrain).
    """

    def __init__(self, heights_m: npt.ArrayLike, x_min_m: float, y_max_m: float, cell_m: float,
                 cylinders: npt.ArrayLike | None = None, boxes: npt.ArrayLike | None = None) -> None:
        _require_native()
        h = np.ascontiguousarray(heights_m, dtype=np.float32)
        if h.ndim != 2 or h.shape[0] < 2 or h.shape[1] < 2:
            raise InputError(f"RaycastScene: heights must have shape (rows >= 2, cols >= 2), got {h.shape}")
        if not np.all(np.isfinite(h)):
            raise InputError("RaycastScene: heights must be finite")
        if not cell_m > 0:
            raise InputError(f"RaycastScene: cell_m must be > 0, got {cell_m}")
        self.heights_m = h
        self.n_fields = 0
        self.x_min_m, self.y_max_m, self.cell_m = float(x_min_m), float(y_max_m), float(cell_m)
        self._hf = _native.Heightfield(h, self.x_min_m, self.y_max_m, self.cell_m)
        cyl = np.zeros((0, 8)) if cylinders is None else np.asarray(cylinders, dtype=np.float64).reshape(-1, 8)
        box = np.zeros((0, 16)) if boxes is None else np.asarray(boxes, dtype=np.float64).reshape(-1, 16)
        self._hf.set_obstacles(cyl, box)

    def set_fields(self, fields: npt.ArrayLike, label: npt.ArrayLike) -> None:
        """Attach (K, rows, cols) float32 surface fields and a (rows, cols) uint8 label grid (same grid)."""
        f = np.ascontiguousarray(fields, dtype=np.float32)
        lab = np.ascontiguousarray(label, dtype=np.uint8)
        if f.ndim != 3 or f.shape[1:] != self.heights_m.shape or lab.shape != self.heights_m.shape:
            raise InputError(f"RaycastScene.set_fields: fields {f.shape} / label {lab.shape} do not match the "
                             f"heights {self.heights_m.shape}")
        self._hf.set_fields(f, lab)
        self.n_fields = f.shape[0]

    def render(self, world_from_cam: npt.ArrayLike, rays_cam: npt.ArrayLike, t_max: float = 50.0,
               n_threads: int = 2, with_fields: bool = True
               ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float32], npt.NDArray[np.int32],
                          npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
        """Cast camera rays (N, 3) (camera frame) from the pose ``world_from_cam`` (4, 4) and look up the surface.

        Returns t (N,) (ray parameter: depth along the camera z when rays have z = 1; NaN = miss), normals
        (N, 3) float32 (world), ids (N,) int32, terrain labels (N,) uint8 (0 for obstacles and misses) and the
        attached fields (N, K) float32 at the hit (obstacles: a texture lookup at (x + 0.71 z, y + 1.31 z));
        ``with_fields=False`` skips the lookup (labels 0, fields (N, 0)).
        """
        T = np.asarray(world_from_cam, dtype=np.float64)
        r = np.ascontiguousarray(rays_cam, dtype=np.float64).reshape(-1, 3)
        out = self._hf.render(np.ascontiguousarray(T[:3, 3]), np.ascontiguousarray(T[:3, :3]), r, float(t_max),
                              int(n_threads), bool(with_fields))
        return out[0], out[1], out[2], out[3], out[4]

    def render_depth(self, world_from_cam: npt.ArrayLike, rays_cam: npt.ArrayLike, t_max: float = 50.0,
                     n_threads: int = 2) -> npt.NDArray[np.float64]:
        """Only the ray parameters t (N,) of :meth:`render` (NaN = miss), without normals or surface lookup."""
        T = np.asarray(world_from_cam, dtype=np.float64)
        r = np.ascontiguousarray(rays_cam, dtype=np.float64).reshape(-1, 3)
        out: npt.NDArray[np.float64] = self._hf.render_depth(np.ascontiguousarray(T[:3, 3]),
                                                             np.ascontiguousarray(T[:3, :3]), r, float(t_max),
                                                             int(n_threads))
        return out

    def render_rgb(self, world_from_cam: npt.ArrayLike, rays_cam: npt.ArrayLike, t_max: float,
                   obstacle_material: npt.ArrayLike, table: npt.ArrayLike, sun: npt.ArrayLike, ambient: float,
                   exposure: float, lut: npt.ArrayLike, sky: npt.ArrayLike, noise: npt.ArrayLike,
                   n_threads: int = 2) -> npt.NDArray[np.uint8]:
        """Colour image of camera rays in one pass: :meth:`render` then :func:`shade_rgb`, without the
        intermediate arrays. Needs :meth:`set_fields` (K >= 4: mix1, mix2, albedo in columns 1-3).

        obstacle_material: (max id + 1,) uint8 label of each obstacle id (its hits get an even endmember mix and
        albedo clip(0.75 + 0.5 (texture albedo - 0.75), 0.4, 1.6)); other arguments as :func:`shade_rgb`.
        Returns (N, C) uint8.
        """
        if self.n_fields < 4:
            raise InputError("RaycastScene.render_rgb: attach the fields first (set_fields with K >= 4)")
        T = np.asarray(world_from_cam, dtype=np.float64)
        r = np.ascontiguousarray(rays_cam, dtype=np.float64).reshape(-1, 3)
        out: npt.NDArray[np.uint8] = self._hf.render_rgb(
            np.ascontiguousarray(T[:3, 3]), np.ascontiguousarray(T[:3, :3]), r, float(t_max),
            np.ascontiguousarray(obstacle_material, np.uint8), np.ascontiguousarray(table, np.float32),
            np.ascontiguousarray(sun, np.float64), float(ambient), float(exposure),
            np.ascontiguousarray(lut, np.float32), np.ascontiguousarray(sky, np.float32),
            np.ascontiguousarray(noise, np.float32), int(n_threads))
        return out

    def cast(self, origins: npt.ArrayLike, dirs: npt.ArrayLike, t_max: float = 50.0, n_threads: int = 2
             ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float32], npt.NDArray[np.int32]]:
        """First hits of rays ``origins + t * dirs`` ((N, 3) float64 each, world frame, dirs need not be unit).

        Returns t (N,) float64 (NaN = no hit before ``t_max``), unit normals (N, 3) float32 and hit ids (N,) int32
        (0 terrain, the obstacle id, -1 none).
        """
        o = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.ascontiguousarray(dirs, dtype=np.float64).reshape(-1, 3)
        if o.shape != d.shape:
            raise InputError(f"RaycastScene.cast: origins {o.shape} and dirs {d.shape} differ")
        t, nrm, ids = self._hf.cast(o, d, float(t_max), int(n_threads))
        return t, nrm, ids


def sample_fields(fields: npt.ArrayLike, x_min_m: float, y_max_m: float, cell_m: float, xy_m: npt.ArrayLike,
                  n_threads: int = 2) -> npt.NDArray[np.float32]:
    """Bilinear samples of (K, rows, cols) float32 fields (grid as in :class:`RaycastScene`) at (N, 2) points.

    Returns (N, K) float32; NaN for points more than half a cell outside the grid.
    """
    _require_native()
    f = np.ascontiguousarray(fields, dtype=np.float32)
    if f.ndim != 3 or f.shape[1] < 2 or f.shape[2] < 2:
        raise InputError(f"sample_fields: fields must have shape (K, rows >= 2, cols >= 2), got {f.shape}")
    xy = np.ascontiguousarray(xy_m, dtype=np.float64).reshape(-1, 2)
    out: npt.NDArray[np.float32] = _native.sample_fields(f, float(x_min_m), float(y_max_m), float(cell_m), xy,
                                                         int(n_threads))
    return out


def shade_rgb(table: npt.ArrayLike, label: npt.ArrayLike, fields: npt.ArrayLike, normals: npt.ArrayLike,
              ids: npt.ArrayLike, sun: npt.ArrayLike, ambient: float, exposure: float, lut: npt.ArrayLike,
              sky: npt.ArrayLike, noise: npt.ArrayLike, n_threads: int = 2) -> npt.NDArray[np.uint8]:
    """Colours (N, C) uint8 of camera hits (see native/src/raycast.hpp ``shade_rgb``).

    table: (M, 3, C) float32 per-material endmember-mix coefficients (c0, c1, c2) per channel; label (N,) uint8;
    fields (N, K >= 4) float32 (columns 1, 2 mix drivers, 3 albedo); normals (N, 3) float32 world; ids (N,) int32
    (< 0 = sky); sun (3,) unit vector; lut (L,) float32 tone curve over linear [0, 1] -> DN; sky (C,) linear
    colour; noise (N, C) float32 DN added after the tone curve.
    """
    _require_native()
    out: npt.NDArray[np.uint8] = _native.shade_rgb(
        np.ascontiguousarray(table, np.float32), np.ascontiguousarray(label, np.uint8),
        np.ascontiguousarray(fields, np.float32), np.ascontiguousarray(normals, np.float32),
        np.ascontiguousarray(ids, np.int32), np.ascontiguousarray(sun, np.float64), float(ambient), float(exposure),
        np.ascontiguousarray(lut, np.float32), np.ascontiguousarray(sky, np.float32),
        np.ascontiguousarray(noise, np.float32), int(n_threads))
    return out
