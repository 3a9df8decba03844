"""The simulator's ray caster: typed wrappers over the native heightfield scene (native/src/raycast.hpp).

A :class:`RaycastScene` is the terrain heightfield plus analytic obstacles; it casts rays, looks up the surface
fields where they hit, and renders colour images in one native pass with a :class:`Shading`. How an obstacle
looks (its texture lookup, endmember mix, albedo and temperature) is defined once, in C++; the VIS-NIR path,
which casts rays of many poses at once, applies the same rules through :func:`obstacle_texture_xy` and
:func:`obstacle_look`. Every call takes ``n_threads`` (default: the machine's cores); results do not depend on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.native import DEFAULT_THREADS, core
from groundmap.types import Float32Array, FloatArray

#: Ray parameter beyond which a ray counts as a miss, unless a caller says otherwise.
DEFAULT_T_MAX = 50.0
#: Obstacle patterns (native ObstaclePattern): the terrain texture lookup, or a building facade (boxes).
PATTERN_TEXTURE = 0
PATTERN_FACADE = 1


@dataclass(frozen=True, eq=False)
class Shading:
    """How camera hits become colours (native ``Shading``), checked and handed to the core once.

    table: (M, 3, C) float32 per-material linear endmember-mix coefficients (c0, c1, c2) per channel; sun: (3,)
    unit vector (world) towards the sun; ambient: share of the light that does not depend on the normal;
    exposure: linear gain; lut: (L,) float32 tone curve over linear [0, 1] -> DN; sky: (C,) linear colour of misses.
    A pixel's colour is lut[(c0 + mix1 c1 + mix2 c2) albedo (ambient + (1 - ambient) max(0, n.sun)) exposure]
    plus its noise.
    """

    table: Float32Array
    sun: FloatArray
    ambient: float
    exposure: float
    lut: Float32Array
    sky: Float32Array
    _core: Any = field(init=False, repr=False)

    def __post_init__(self) -> None:
        table = np.ascontiguousarray(self.table, np.float32)
        if table.ndim != 3 or table.shape[1] != 3:
            raise InputError(f"Shading: table must have shape (M, 3, C), got {table.shape}")
        sky = np.ascontiguousarray(self.sky, np.float32).reshape(-1)
        if sky.shape != (table.shape[2],):
            raise InputError(f"Shading: sky must have shape ({table.shape[2]},), got {sky.shape}")
        sun = np.ascontiguousarray(self.sun, np.float64).reshape(-1)
        lut = np.ascontiguousarray(self.lut, np.float32).reshape(-1)
        if sun.shape != (3,) or lut.size < 1:
            raise InputError(
                f"Shading: sun must have shape (3,) and lut at least one entry, got {sun.shape}, {lut.shape}"
            )
        for name, value in (("table", table), ("sky", sky), ("sun", sun), ("lut", lut)):
            object.__setattr__(self, name, value)
        object.__setattr__(
            self, "_core", core().Shading(table, sun, float(self.ambient), float(self.exposure), lut, sky)
        )

    @property
    def n_channels(self) -> int:
        return int(self.table.shape[2])


class RaycastScene:
    """A heightfield terrain (cell-centre samples on a ``MapGeometry``-style grid) plus analytic obstacles.

    heights_m: (rows, cols) float32 terrain heights; cell (r, c) centre is x = x_min_m + (c + 0.5) cell_m,
    y = y_max_m - (r + 0.5) cell_m (row 0 = largest y), heights bilinear between centres.
    cylinders: (K, 8) float64 rows [p0 xyz, p1 xyz, radius, id]; boxes: (K, 16) rows [centre xyz, half-extents xyz,
    world_from_box rotation (9, row-major), id]; ids are positive ints (0 is the terrain).
    """

    def __init__(
        self,
        heights_m: npt.ArrayLike,
        x_min_m: float,
        y_max_m: float,
        cell_m: float,
        cylinders: npt.ArrayLike | None = None,
        boxes: npt.ArrayLike | None = None,
    ) -> None:
        native = core()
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
        self._hf = native.Heightfield(h, self.x_min_m, self.y_max_m, self.cell_m)
        cyl = np.zeros((0, 8)) if cylinders is None else np.asarray(cylinders, dtype=np.float64).reshape(-1, 8)
        box = np.zeros((0, 16)) if boxes is None else np.asarray(boxes, dtype=np.float64).reshape(-1, 16)
        self._hf.set_obstacles(cyl, box)

    def set_fields(self, fields: npt.ArrayLike, label: npt.ArrayLike) -> None:
        """Attach (K, rows, cols) float32 surface fields and a (rows, cols) uint8 label grid (same grid).

        Columns in the order of :data:`groundmap.sim.terrain.FIELD_NAMES` (height, mix1, mix2, albedo, temperature).
        """
        f = np.ascontiguousarray(fields, dtype=np.float32)
        lab = np.ascontiguousarray(label, dtype=np.uint8)
        if f.ndim != 3 or f.shape[1:] != self.heights_m.shape or lab.shape != self.heights_m.shape:
            raise InputError(
                f"RaycastScene.set_fields: fields {f.shape} / label {lab.shape} do not match the "
                f"heights {self.heights_m.shape}"
            )
        self._hf.set_fields(f, lab)
        self.n_fields = f.shape[0]

    def set_obstacle_looks(
        self, material: npt.ArrayLike, temperature_degc: npt.ArrayLike, pattern: npt.ArrayLike | None = None
    ) -> None:
        """What each obstacle id is made of: (max id + 1,) material labels and own temperatures (degC), by id.

        :meth:`render` and :meth:`render_rgb` give an obstacle hit this label and derive its fields from them
        (native/src/raycast.hpp, ``obstacle_albedo`` and friends); ids without an entry get label 0 and 0 degC.
        ``pattern`` (same shape, uint8; None = all :data:`PATTERN_TEXTURE`): :data:`PATTERN_FACADE` gives a box
        the native facade look (plaster and a grid of windows in the box's own coordinates) in the camera
        renders; the VIS-NIR path (:func:`obstacle_look`) keeps the texture look.
        """
        m = np.ascontiguousarray(material, dtype=np.uint8).reshape(-1)
        t = np.ascontiguousarray(temperature_degc, dtype=np.float32).reshape(-1)
        p = np.zeros(0, np.uint8) if pattern is None else np.ascontiguousarray(pattern, dtype=np.uint8).reshape(-1)
        if m.shape != t.shape or (p.size and p.shape != m.shape):
            raise InputError(
                f"RaycastScene.set_obstacle_looks: material {m.shape}, temperature_degc {t.shape} and pattern "
                f"{p.shape} differ"
            )
        self._hf.set_obstacle_looks(m, t, p)

    def render(
        self,
        world_from_cam: npt.ArrayLike,
        rays_cam: npt.ArrayLike,
        t_max: float = DEFAULT_T_MAX,
        n_threads: int = DEFAULT_THREADS,
        with_fields: bool = True,
    ) -> tuple[FloatArray, Float32Array, npt.NDArray[np.int32], npt.NDArray[np.uint8], Float32Array]:
        """Cast camera rays (N, 3) (camera frame) from the pose ``world_from_cam`` (4, 4) and look up the surface.

        Returns t (N,) (ray parameter: depth along the camera z when rays have z = 1; NaN = miss), normals
        (N, 3) float32 (world), ids (N,) int32, labels (N,) uint8 (terrain label, the obstacle's material from
        :meth:`set_obstacle_looks`, 0 for misses) and the attached fields (N, K) float32 at the hit (obstacles:
        from a texture lookup by the rules of native/src/raycast.hpp); ``with_fields=False`` skips the lookup
        (labels 0, fields (N, 0)).
        """
        T = np.asarray(world_from_cam, dtype=np.float64)
        r = np.ascontiguousarray(rays_cam, dtype=np.float64).reshape(-1, 3)
        out = self._hf.render(
            np.ascontiguousarray(T[:3, 3]),
            np.ascontiguousarray(T[:3, :3]),
            r,
            float(t_max),
            int(n_threads),
            bool(with_fields),
        )
        return out[0], out[1], out[2], out[3], out[4]

    def render_depth(
        self,
        world_from_cam: npt.ArrayLike,
        rays_cam: npt.ArrayLike,
        t_max: float = DEFAULT_T_MAX,
        n_threads: int = DEFAULT_THREADS,
    ) -> FloatArray:
        """Only the ray parameters t (N,) of :meth:`render` (NaN = miss), without normals or surface lookup."""
        T = np.asarray(world_from_cam, dtype=np.float64)
        r = np.ascontiguousarray(rays_cam, dtype=np.float64).reshape(-1, 3)
        out: FloatArray = self._hf.render_depth(
            np.ascontiguousarray(T[:3, 3]), np.ascontiguousarray(T[:3, :3]), r, float(t_max), int(n_threads)
        )
        return out

    def render_rgb(
        self,
        world_from_cam: npt.ArrayLike,
        rays_cam: npt.ArrayLike,
        shading: Shading,
        noise: npt.ArrayLike,
        t_max: float = DEFAULT_T_MAX,
        n_threads: int = DEFAULT_THREADS,
    ) -> npt.NDArray[np.uint8]:
        """Colour image of camera rays in one pass: :meth:`render` then :func:`shade_rgb`, without the
        intermediate arrays. Needs :meth:`set_fields` (K >= 4). noise: (N, C) float32 DN added after the tone
        curve. Returns (N, C) uint8.
        """
        if self.n_fields < 4:
            raise InputError("RaycastScene.render_rgb: attach the fields first (set_fields with K >= 4)")
        T = np.asarray(world_from_cam, dtype=np.float64)
        r = np.ascontiguousarray(rays_cam, dtype=np.float64).reshape(-1, 3)
        out: npt.NDArray[np.uint8] = self._hf.render_rgb(
            np.ascontiguousarray(T[:3, 3]),
            np.ascontiguousarray(T[:3, :3]),
            r,
            float(t_max),
            shading._core,
            np.ascontiguousarray(noise, np.float32),
            int(n_threads),
        )
        return out

    def cast(
        self,
        origins: npt.ArrayLike,
        dirs: npt.ArrayLike,
        t_max: float = DEFAULT_T_MAX,
        n_threads: int = DEFAULT_THREADS,
    ) -> tuple[FloatArray, Float32Array, npt.NDArray[np.int32]]:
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


def sample_fields(
    fields: npt.ArrayLike,
    x_min_m: float,
    y_max_m: float,
    cell_m: float,
    xy_m: npt.ArrayLike,
    n_threads: int = DEFAULT_THREADS,
) -> Float32Array:
    """Bilinear samples of (K, rows, cols) float32 fields (grid as in :class:`RaycastScene`) at (N, 2) points.

    Returns (N, K) float32; NaN for points more than half a cell outside the grid.
    """
    native = core()
    f = np.ascontiguousarray(fields, dtype=np.float32)
    if f.ndim != 3 or f.shape[1] < 2 or f.shape[2] < 2:
        raise InputError(f"sample_fields: fields must have shape (K, rows >= 2, cols >= 2), got {f.shape}")
    xy = np.ascontiguousarray(xy_m, dtype=np.float64).reshape(-1, 2)
    out: Float32Array = native.sample_fields(f, float(x_min_m), float(y_max_m), float(cell_m), xy, int(n_threads))
    return out


def shade_rgb(
    shading: Shading,
    label: npt.ArrayLike,
    fields: npt.ArrayLike,
    normals: npt.ArrayLike,
    ids: npt.ArrayLike,
    noise: npt.ArrayLike,
    n_threads: int = DEFAULT_THREADS,
) -> npt.NDArray[np.uint8]:
    """Colours (N, C) uint8 of camera hits, as :meth:`RaycastScene.render_rgb` shades them.

    label (N,) uint8; fields (N, K >= 4) float32 (columns 1, 2 mix drivers, 3 albedo); normals (N, 3) float32
    world; ids (N,) int32 (< 0 = sky); noise (N, C) float32 DN added after the tone curve.
    """
    out: npt.NDArray[np.uint8] = core().shade_rgb(
        shading._core,
        np.ascontiguousarray(label, np.uint8),
        np.ascontiguousarray(fields, np.float32),
        np.ascontiguousarray(normals, np.float32),
        np.ascontiguousarray(ids, np.int32),
        np.ascontiguousarray(noise, np.float32),
        int(n_threads),
    )
    return out


def obstacle_mix() -> float:
    """The endmember mix drivers (mix1 = mix2) of every obstacle hit."""
    return float(core().obstacle_mix)


def obstacle_texture_xy(points: npt.ArrayLike) -> FloatArray:
    """(N, 2) world points where the terrain's fields are looked up as the texture of obstacle hits (N, 3)."""
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    out: FloatArray = core().obstacle_texture_xy(p)
    return out


def obstacle_look(texture_albedo: npt.ArrayLike, z_m: npt.ArrayLike, own_degc: float) -> tuple[FloatArray, FloatArray]:
    """Albedo and temperature (degC) (N,) float64 of obstacle hits from their texture albedo and height z (N,)
    and the obstacle's own temperature."""
    a = np.ascontiguousarray(texture_albedo, dtype=np.float64).reshape(-1)
    z = np.ascontiguousarray(z_m, dtype=np.float64).reshape(-1)
    if a.shape != z.shape:
        raise InputError(f"obstacle_look: texture_albedo {a.shape} and z_m {z.shape} differ")
    albedo, degc = core().obstacle_look(a, z, float(own_degc))
    return albedo, degc
