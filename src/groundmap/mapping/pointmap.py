"""The world point map: successive clouds merged with a box grid filter (MATLAB ``pcmerge`` semantics).

For every new cloud (already in the world frame):

1. the **overlap box** is the intersection of the map's and the cloud's axis-aligned bounding boxes;
2. the map points and the new points inside it are grouped into cubic cells of ``cell_m``;
3. each occupied cell becomes **one point**: the weighted mean position and the weighted mean of every
   attribute of the points in it, the weight of a point being the number of raw points it already stands for
   (a new point counts 1, or its ``count`` attribute when given), so a cell seen in 20 frames is not pulled
   towards the 21st more than the 21st deserves;
4. points outside the overlap box, map or new, are kept untouched.

With a z tolerance (``z_tolerance_m``, config ``map.merge_z_tolerance_m``), step 2 changes for the new points
whose own cube holds no map point: such a point joins the map point of its xy column nearest in height when that
is at most the tolerance away (it takes that point's cube), and the overlap box reaches the tolerance beyond both
boxes in height. Without it, the same ground seen again after the odometry drifted a few millimetres in height
falls into new cubes under or over the ones it has (a loop driven for 10 minutes held 1.7x the points of its
first minute for 3 % more area: docs/performance.md, Memory); with it the map's points follow the mapped area.

One difference from MATLAB, on purpose: cells are aligned to multiples of ``cell_m`` in the world frame, not to
the corner of each overlap box, so successive merges fall into the same cells and a surface seen in many frames
does not drift or blur from one merge to the next. Inside the map the density is at most one point per cell,
so memory grows with the mapped area (surface / cell_m^2), not with the number of frames.

Attributes are named float32 arrays, (N,) or (N, K) (``rgb``, ``temperature_degc``, ``ndvi``, band indexes...);
NaN means "no value" and is left out of that attribute's mean. A cloud without an attribute the map has gets
NaN for it, and a new attribute gets NaN for the points already in the map. The weight of each map point is
returned as the ``count`` attribute.

Storage is a dictionary of square xy tiles (``tile_m``): a merge touches only the tiles its overlap box
covers (the box lies inside the new cloud's bounding box), so the cost of one ``add`` depends on the size of the
new cloud, not on the size of the map. Cells use keys of 21 bits per axis: +-10 km from the world origin at 1 cm
cells. The tiles live in the compiled core when it is built (``method="native"``: points of a tile in place,
cells summed in one hash pass); ``method="numpy"`` is the reference, with the same points in the same order.

**Spilled tiles** (native only; ``spill_after_adds``, config ``map.spill_tiles`` and ``map.spill_after_frames``): a
tile that no merge has moved points out of or appended to for that many clouds is written to a file of the spill
folder (``spill_dir``: the run's staging folder, or a temporary folder) and its memory freed; a merge whose overlap
box reaches its points, or that appends to it, reads it back first. Its points keep their order, so every result is
the one of the map kept in RAM, while the memory follows the tiles near the vehicle (the ground its clouds reach),
not the whole map: a looping run keeps the laps' map on disk. :meth:`take` reads the spilled tiles back one at a
time; :meth:`close` removes the folder (and a finalizer does, if nobody calls it).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import shutil
import tempfile
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from groundmap import native
from groundmap.errors import InputError
from groundmap.types import Float32Array, FloatArray

COUNT = "count"


@dataclass(frozen=True)
class MergeStats:
    """What one :meth:`PointMap.add` did: points in, points of the map before/after, overlap-box points."""

    n_new: int
    n_before: int
    n_after: int
    n_overlap_map: int
    n_overlap_new: int
    n_cells_merged: int


@dataclass(frozen=True, eq=False)
class PointMapResult:
    """The map as arrays: ``points_world`` (N, 3) float64 m; ``attributes`` name -> (N,) or (N, K) float32."""

    points_world: FloatArray
    attributes: dict[str, Float32Array]

    def __len__(self) -> int:
        return int(self.points_world.shape[0])


_KEY_BITS = 21
_KEY_HALF = 1 << (_KEY_BITS - 1)

# the native core's spill I/O errors: "groundmap.spill errno=N PATH" (PointMapCore's spill_error)
_SPILL_ERROR = re.compile(r"^groundmap\.spill errno=(?P<errno>\d+) (?P<path>.*)$")


@contextlib.contextmanager
def _spill_errors() -> Iterator[None]:
    """The core's spill-file errors as the OSError they are (a full disk: the run names its output and the reason)."""
    try:
        yield
    except RuntimeError as err:
        m = _SPILL_ERROR.match(str(err))
        if m is None:
            raise
        code = int(m["errno"])
        raise OSError(code, os.strerror(code), m["path"]) from None


@dataclass
class _Tile:
    xyz: FloatArray
    w: FloatArray
    A: Float32Array


class PointMap:
    """A world point map fed cloud by cloud with :meth:`add` (box grid merge), read with :meth:`result`.

    cell_m: edge of the merge cells in metres (the paper's "cells of specified size"; 1 cm keeps ground detail).
    tile_m: edge of the storage tiles (a performance knob only; results do not depend on it).
    method: "native" (tiles in the compiled core), "numpy" (the reference) or "auto" (native when built): the
    same points in the same order, means equal to float64 rounding.
    spill_after_adds: native only; > 0 writes a tile to disk once that many :meth:`add` calls have left it alone
    (read back when touched again: the same results, see the module docs). spill_dir: the folder for its files
    (created if missing, and then removed by :meth:`close`); None: a new temporary folder.
    """

    def __init__(
        self,
        cell_m: float = 0.01,
        *,
        z_tolerance_m: float = 0.0,
        tile_m: float = 1.0,
        method: Literal["auto", "native", "numpy"] = "auto",
        spill_after_adds: int = 0,
        spill_dir: str | Path | None = None,
    ) -> None:
        if not (np.isfinite(cell_m) and cell_m > 0):
            raise InputError(f"PointMap: cell_m must be a positive length in m, got {cell_m!r}")
        if not (np.isfinite(z_tolerance_m) and z_tolerance_m >= 0):
            raise InputError(f"PointMap: z_tolerance_m must be a length >= 0 in m, got {z_tolerance_m!r}")
        if not (np.isfinite(tile_m) and tile_m >= cell_m):
            raise InputError(f"PointMap: tile_m must be a length >= cell_m ({cell_m} m), got {tile_m!r}")
        self.cell_m = float(cell_m)
        self.z_tolerance_m = float(z_tolerance_m)
        self.tile_m = float(tile_m)
        self._tiles: dict[tuple[int, int], _Tile] = {}
        self._n_cols = 0
        self._columns: dict[str, tuple[int, int, bool]] = {}  # name -> (first column, width, was 1-D)
        self._lo = np.full(3, np.inf)
        self._hi = np.full(3, -np.inf)
        self._n = 0
        self.n_added = 0
        if method == "auto":
            method = "native" if native.available() else "numpy"
        if method not in ("native", "numpy"):
            raise InputError(f"PointMap: method must be 'auto', 'native' or 'numpy', got {method!r}")
        self.method = method
        self._core: Any = (
            native.core().PointMapCore(self.cell_m, self.tile_m, self.z_tolerance_m) if method == "native" else None
        )
        if isinstance(spill_after_adds, bool) or not isinstance(spill_after_adds, int) or spill_after_adds < 0:
            raise InputError(f"PointMap: spill_after_adds must be an integer >= 0, got {spill_after_adds!r}")
        self.spill_dir: Path | None = None
        self._spill_cleanup: weakref.finalize[Any, PointMap] | None = None
        if spill_after_adds > 0 and self._core is not None:
            if spill_dir is None:
                self.spill_dir = Path(tempfile.mkdtemp(prefix="groundmap-map-tiles-"))
                owned = True
            else:
                self.spill_dir = Path(spill_dir)
                owned = not self.spill_dir.exists()
                self.spill_dir.mkdir(parents=True, exist_ok=True)
            if owned:  # the files go with the core (its destructor); the folder with this
                self._spill_cleanup = weakref.finalize(self, shutil.rmtree, self.spill_dir, ignore_errors=True)
            self._core.set_spill(str(self.spill_dir), spill_after_adds)

    def __len__(self) -> int:
        return len(self._core) if self._core is not None else self._n

    def spill_stats(self) -> dict[str, int]:
        """Tiles now (``tiles``, ``tiles_spilled``, ``points_spilled``) and since the start (``spills``,
        ``reloads``, ``bytes_written``, ``bytes_read``); all 0 without spilling."""
        if self._core is None:
            keys = ("tiles_spilled", "points_spilled", "spills", "reloads", "bytes_written", "bytes_read")
            return {"tiles": len(self._tiles), **dict.fromkeys(keys, 0)}
        return {str(k): int(v) for k, v in self._core.spill_stats().items()}

    def close(self) -> None:
        """Stop spilling and remove the spill folder (when this made it); the map itself is kept only if nothing
        was spilled. For the end of a run: after :meth:`take`, or when it gives up."""
        if self._core is not None and self.spill_dir is not None:
            if self._core.spill_stats()["tiles_spilled"] == 0:
                self._core.set_spill("", 0)
            else:  # files about to go: the map is gone with them
                self._core = native.core().PointMapCore(self.cell_m, self.tile_m, self.z_tolerance_m)
                self._core.add_columns(self._n_cols)
                self._lo, self._hi = np.full(3, np.inf), np.full(3, -np.inf)
        if self._spill_cleanup is not None:
            self._spill_cleanup()

    @property
    def attribute_names(self) -> tuple[str, ...]:
        return tuple(self._columns)

    # ------------------------------------------------------------------ input
    def _prepare(
        self, points_world: npt.ArrayLike, attrs: dict[str, npt.ArrayLike] | None
    ) -> tuple[FloatArray, FloatArray, Float32Array]:
        p = np.asarray(points_world, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise InputError(f"PointMap.add: points_world must have shape (N, 3), got {p.shape}")
        n = p.shape[0]
        attrs = dict(attrs or {})
        w = np.ones(n)
        if COUNT in attrs:
            w = np.asarray(attrs.pop(COUNT), dtype=np.float64).reshape(-1)
            if w.shape != (n,) or not np.all(np.isfinite(w) & (w > 0)):
                raise InputError(f"PointMap.add: '{COUNT}' must be (N,) positive weights for the {n} points")
        cols: dict[str, Float32Array] = {}
        for name, value in attrs.items():
            a = np.asarray(value, dtype=np.float32)
            if a.ndim not in (1, 2) or a.shape[0] != n:
                raise InputError(
                    f"PointMap.add: attribute '{name}' must be (N,) or (N, K) with N = {n}, got shape {a.shape}"
                )
            if name in self._columns:
                _, width, flat = self._columns[name]
                if (a.ndim == 1) != flat or (a.ndim == 2 and a.shape[1] != width):
                    raise InputError(
                        f"PointMap.add: attribute '{name}' has shape {a.shape[1:]} per point, the map "
                        f"holds {'()' if flat else (width,)}"
                    )
            cols[name] = a.reshape(n, -1)
        for name, a in cols.items():
            if name not in self._columns:
                self._add_column(name, a.shape[1], np.asarray(attrs[name]).ndim == 1)
        A = np.full((n, self._n_cols), np.nan, np.float32)
        for name, a in cols.items():
            c0, width, _ = self._columns[name]
            A[:, c0 : c0 + width] = a
        finite = np.all(np.isfinite(p), axis=1)
        if finite.all():  # the usual case: no copies
            return p, w, A
        return p[finite], w[finite], A[finite]

    def _add_column(self, name: str, width: int, flat: bool) -> None:
        c0 = self._n_cols
        self._columns[name] = (c0, width, flat)
        self._n_cols += width
        if self._core is not None:
            self._core.add_columns(width)
            return
        for tile in self._tiles.values():  # once per new attribute name, not per cloud
            grown = np.full((tile.A.shape[0], self._n_cols), np.nan, np.float32)
            grown[:, :c0] = tile.A
            tile.A = grown

    # ------------------------------------------------------------------ merge
    def add(self, points_world: npt.ArrayLike, attrs: dict[str, npt.ArrayLike] | None = None) -> MergeStats:
        """Merge a cloud: points_world (N, 3) in the world frame (m); attrs name -> (N,) or (N, K) values.

        A ``count`` entry in ``attrs`` gives the weight (raw points represented) of each new point.
        Non-finite points are dropped. Returns what the merge did.
        """
        p, w, A = self._prepare(points_world, attrs)
        n_before = len(self)
        self.n_added += 1
        if p.shape[0] == 0:
            return MergeStats(0, n_before, n_before, 0, 0, 0)
        lo_new, hi_new = p.min(axis=0), p.max(axis=0)
        lo, hi = np.maximum(self._lo, lo_new), np.minimum(self._hi, hi_new)
        # the overlap box reaches the z tolerance beyond both boxes in height: a cloud drifted up or down by up to
        # the tolerance still meets the map's points it may join (no change with the plain box grid)
        lo[2] -= self.z_tolerance_m
        hi[2] += self.z_tolerance_m
        self._lo = np.minimum(self._lo, lo_new)
        self._hi = np.maximum(self._hi, hi_new)
        if self._core is not None:
            merge = not (n_before == 0 or np.any(lo > hi))
            with _spill_errors():
                n_map, n_new, n_cells = self._core.add(p, w, A, lo, hi, merge)
            return MergeStats(p.shape[0], n_before, len(self), int(n_map), int(n_new), int(n_cells))
        if n_before == 0 or np.any(lo > hi):
            self._distribute(p, w, A)
            return MergeStats(p.shape[0], n_before, self._n, 0, 0, 0)
        got_xyz, got_w, got_A = [], [], []
        t0 = np.floor(lo[:2] / self.tile_m).astype(int)
        t1 = np.floor(hi[:2] / self.tile_m).astype(int)
        for key in [k for k in self._tiles if t0[0] <= k[0] <= t1[0] and t0[1] <= k[1] <= t1[1]]:
            tile = self._tiles[key]  # a loop over the few tiles the box touches, not over points
            inside = np.all((tile.xyz >= lo) & (tile.xyz <= hi), axis=1)
            if not np.any(inside):
                continue
            got_xyz.append(tile.xyz[inside])
            got_w.append(tile.w[inside])
            got_A.append(tile.A[inside])
            out = ~inside
            tile.xyz, tile.w, tile.A = tile.xyz[out], tile.w[out], tile.A[out]
        n_overlap_map = sum(x.shape[0] for x in got_xyz)
        self._n -= n_overlap_map
        in_new = np.all((p >= lo) & (p <= hi), axis=1)
        g_xyz = np.concatenate([*got_xyz, p[in_new]])
        m_xyz, m_w, m_A = self._cell_means(
            g_xyz,
            np.concatenate([*got_w, w[in_new]]),
            np.concatenate([*got_A, A[in_new]]),
            self._cells(g_xyz, n_overlap_map),
        )
        self._distribute(
            np.concatenate([m_xyz, p[~in_new]]), np.concatenate([m_w, w[~in_new]]), np.concatenate([m_A, A[~in_new]])
        )
        return MergeStats(p.shape[0], n_before, self._n, n_overlap_map, int(in_new.sum()), int(m_w.size))

    def _distribute(self, p: FloatArray, w: FloatArray, A: Float32Array) -> None:
        """Append points to their tiles (grouped by one sort, then one concatenation per tile)."""
        if p.shape[0] == 0:
            return
        txy = np.floor(p[:, :2] * (1.0 / self.tile_m)).astype(np.int64)
        tile_key = txy[:, 0] * (1 << 32) + txy[:, 1]  # unique per tile while |tile index| < 2^31
        order = np.argsort(tile_key, kind="stable")
        ks = tile_key[order]
        txy = txy[order]
        change = np.flatnonzero(ks[1:] != ks[:-1]) + 1
        bounds = np.concatenate([[0], change, [p.shape[0]]])
        ps, ws, As = p[order], w[order], A[order]
        for a, b in itertools.pairwise(bounds):  # one iteration per tile
            tk = (int(txy[a, 0]), int(txy[a, 1]))
            tile = self._tiles.get(tk)
            if tile is None:
                self._tiles[tk] = _Tile(ps[a:b], ws[a:b], As[a:b])
            else:
                tile.xyz = np.concatenate([tile.xyz, ps[a:b]])
                tile.w = np.concatenate([tile.w, ws[a:b]])
                tile.A = np.concatenate([tile.A, As[a:b]])
        self._n += p.shape[0]

    def _cells(self, xyz: FloatArray, n_map: int) -> npt.NDArray[np.int64]:
        """(N, 3) cell indexes (offset by 2^20) of the overlap box's points: the map's first ``n_map``, then the new.

        With a z tolerance, a new point whose own cube holds no map point joins the map point of its xy column
        nearest in z when that is at most ``z_tolerance_m`` away (its cell index z becomes that point's): the same
        ground seen again with the odometry's height drift is merged into the cubes it already has instead of
        opening a new layer of cubes under or over them. Ties go to the lower map point.
        """
        ijk = np.floor(xyz / self.cell_m).astype(np.int64) + _KEY_HALF
        if self.z_tolerance_m <= 0 or n_map == 0 or n_map == xyz.shape[0]:
            return ijk
        col = ijk[:, 0] | (ijk[:, 1] << _KEY_BITS)
        z = xyz[:, 2]
        order = np.lexsort((z[:n_map], col[:n_map]))  # the map's points by column, then height
        m_col, m_z, m_iz = col[:n_map][order], z[:n_map][order], ijk[:n_map, 2][order]
        n_col, n_z = col[n_map:], z[n_map:]
        start = np.searchsorted(m_col, n_col, side="left")  # each new point's column in the sorted map points
        end = np.searchsorted(m_col, n_col, side="right")
        # lower_bound of each new point's height in its column's run of map heights (a binary search, vectorised:
        # as many steps as the tallest column's points need, ~5)
        lo, hi = start.copy(), end.copy()
        while True:
            active = lo < hi
            if not np.any(active):
                break
            mid = (lo + hi) // 2
            go = active & (m_z[np.minimum(mid, m_z.size - 1)] < n_z)
            lo = np.where(go, mid + 1, lo)
            hi = np.where(active & ~go, mid, hi)
        at = lo
        has = end > start
        below = has & (at > start)
        above = has & (at < end)
        i_below = np.where(below, at - 1, 0)
        i_above = np.where(above, np.minimum(at, m_z.size - 1), 0)
        n_iz = ijk[n_map:, 2]
        own = (below & (m_iz[i_below] == n_iz)) | (above & (m_iz[i_above] == n_iz))
        d_below = np.where(below, n_z - m_z[i_below], np.inf)
        d_above = np.where(above, m_z[i_above] - n_z, np.inf)
        take_below = d_below <= d_above
        nearest = np.where(take_below, d_below, d_above)
        join = ~own & (nearest <= self.z_tolerance_m)
        ijk[n_map:, 2] = np.where(join, np.where(take_below, m_iz[i_below], m_iz[i_above]), n_iz)
        return ijk

    def _cell_means(
        self, xyz: FloatArray, w: FloatArray, A: Float32Array, ijk: npt.NDArray[np.int64]
    ) -> tuple[FloatArray, FloatArray, Float32Array]:
        """Weighted per-cell means of positions and attributes (numpy: one sort, then bincounts).

        ijk: (N, 3) cell indexes of the points (offset by 2^20, :meth:`_cells`). Returns (M, 3) float64 positions,
        (M,) float64 total weights, (M, K) float32 attributes; NaN values are left out of their attribute's mean
        (NaN when a cell has none).
        """
        if xyz.shape[0] == 0:  # an overlap box widened by the z tolerance may hold no point
            return np.zeros((0, 3)), np.zeros(0), np.zeros((0, A.shape[1]), np.float32)
        key = ijk[:, 0] | (ijk[:, 1] << _KEY_BITS) | (ijk[:, 2] << (2 * _KEY_BITS))
        _, inv = np.unique(key, return_inverse=True)
        inv = inv.reshape(-1)
        m = int(inv.max()) + 1
        W: FloatArray = np.bincount(inv, weights=w, minlength=m).astype(np.float64)
        sums = np.stack([np.bincount(inv, weights=w * xyz[:, d], minlength=m) for d in range(3)], axis=1)
        out_xyz: FloatArray = sums.astype(np.float64) / W[:, None]
        out_A = np.full((m, A.shape[1]), np.nan, np.float32)
        for j in range(A.shape[1]):  # one pass per attribute column
            a = A[:, j].astype(np.float64)
            f = np.isfinite(a)
            if not np.any(f):
                continue
            den: FloatArray
            if np.all(f):
                num, den = np.bincount(inv, weights=w * a, minlength=m), W
            else:
                num = np.bincount(inv[f], weights=w[f] * a[f], minlength=m)
                den = np.bincount(inv[f], weights=w[f], minlength=m).astype(np.float64)
            with np.errstate(invalid="ignore", divide="ignore"):
                out_A[:, j] = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
        return out_xyz, W, out_A

    # ------------------------------------------------------------------ output
    def result(self) -> PointMapResult:
        """The map: (N, 3) float64 world points and float32 attributes (plus ``count``, the raw points per point)."""
        if self._core is not None:
            with _spill_errors():
                xyz, w, A = self._core.result()
        else:
            tiles = [self._tiles[k] for k in sorted(self._tiles)]
            xyz = np.concatenate([t.xyz for t in tiles]) if tiles else np.zeros((0, 3))
            w = np.concatenate([t.w for t in tiles]) if tiles else np.zeros(0)
            A = np.concatenate([t.A for t in tiles]) if tiles else np.zeros((0, self._n_cols), np.float32)
        attrs: dict[str, Float32Array] = {}
        for name, (c0, width, flat) in self._columns.items():
            a = A[:, c0 : c0 + width]
            attrs[name] = (a[:, 0] if flat else a).copy()
        attrs[COUNT] = w.astype(np.float32)
        return PointMapResult(xyz, attrs)

    def take(self) -> PointMapResult:
        """:meth:`result` (the same arrays, the same order), emptying the map as it is read out.

        Each tile is freed once copied, so the map is held about once (tiles shrinking as the arrays fill), where
        :meth:`result` holds the tiles beside the arrays (and, natively, a vector copy while it reads): the end of
        a run's mapping. The attribute names stay; the map can be fed again.
        """
        groups = [(c0, width) for c0, width, _ in self._columns.values()]
        if self._core is not None:
            with _spill_errors():
                xyz, count, cols = self._core.take(groups)
        else:
            n = self._n
            xyz = np.empty((n, 3))
            count = np.empty(n, np.float32)
            cols = [np.empty((n, width), np.float32) for _, width in groups]
            at = 0
            for key in sorted(self._tiles):  # tile order, as result(); one tile at a time
                tile = self._tiles.pop(key)
                m = tile.w.shape[0]
                xyz[at : at + m] = tile.xyz
                count[at : at + m] = tile.w
                for (c0, width), col in zip(groups, cols, strict=True):
                    col[at : at + m] = tile.A[:, c0 : c0 + width]
                at += m
            self._n = 0
        self._lo = np.full(3, np.inf)
        self._hi = np.full(3, -np.inf)
        attrs: dict[str, Float32Array] = {}
        for (name, (_, _, flat)), col in zip(self._columns.items(), cols, strict=True):
            attrs[name] = col.reshape(-1) if flat else col  # (N, 1) -> (N,): a view of the same memory
        attrs[COUNT] = count
        return PointMapResult(xyz, attrs)
