"""Ground patches along the vehicle path: the ground under the vehicle's footprint over N stereo frames.

A patch (paper, "Multi-modal ground estimation") stitches the ground under the vehicle's body over
``frames_per_patch`` consecutive stereo frames (default 4): its region is the union of the footprint rectangles
(``footprint_length_m`` x ``footprint_width_m``, centred ``footprint_offset_x_m`` ahead of the vehicle origin,
axis-aligned in the vehicle frame: x forward, y left) at those frames' poses. With the paper's 0.54 m x 0.70 m
chassis at 0.8 m/s and 7.5 Hz that is about 0.86 m x 0.70 m.

- Points: the camera sees a patch's ground from a distance, before the vehicle gets there. Every frame's world
  points (with their colour, temperature and NDVI) are kept in a corridor buffer; when the patch is complete the
  buffered points inside its region are its points (several frames' views of the same ground: the stitching).
- IMU: the vertical dynamic acceleration samples taken while the vehicle drove over it, i.e. with stamps from
  its first frame up to the first frame of the next patch (patches tile time), optionally only those taken
  while the vehicle moved at ``min_speed_mps`` or faster (speed from the frame poses). Each sample is located
  on the trajectory the frame poses make (linear / SLERP interpolation).
- Emission: a patch is emitted by the first frame at which the vehicle footprint no longer overlaps its region
  (the vehicle has left it) and the next patch has started (so every IMU sample over it has arrived). Its
  ``emitted_ns`` is that frame's stamp: the moment a detector could know the patch, which is the stamp a
  change found on it carries. With ``emit=EmitRule.IMU_COMPLETE`` a patch is emitted as soon as its IMU
  window has closed (at the next patch's first frame): for pose-only (IMU + odometry) runs, where there are no
  points to wait for and waiting for the footprint to clear would only delay every detection.

Feed it in stamp order (``add_imu`` for samples before a frame's stamp before that ``add_frame``); with no
stereo, :func:`frames_from_trajectory` turns external odometry into pose-only frames by distance travelled.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.estimation.features import (
    DEFAULT_MIN_IMU_SAMPLES,
    DEFAULT_MIN_POINTS,
    FeatureVector,
    patch_features,
)
from groundmap.geometry import FloatArray, OutOfRange, Trajectory, check_array, check_transform


class EmitRule(StrEnum):
    """When a completed patch is emitted."""

    AUTO = "auto"  # footprint-left when patches have points (stereo), imu-complete when they are pose-only
    FOOTPRINT_LEFT = "footprint-left"  # the vehicle footprint no longer overlaps the patch (the rule)
    IMU_COMPLETE = "imu-complete"  # as soon as its IMU window has closed (the next patch started): pose-only runs

    def resolve(self, with_points: bool) -> EmitRule:
        """The rule to apply: AUTO waits for the footprint to clear only when there are points to wait for."""
        if self is not EmitRule.AUTO:
            return self
        return EmitRule.FOOTPRINT_LEFT if with_points else EmitRule.IMU_COMPLETE


@dataclass(frozen=True)
class PatchConfig:
    """How patches are cut. Lengths in metres, in the vehicle frame (x forward, y left)."""

    frames_per_patch: int = 4
    footprint_length_m: float = 0.54  # the paper's chassis, 0.54 m x 0.70 m
    footprint_width_m: float = 0.70
    footprint_offset_x_m: float = 0.0  # footprint centre ahead of the vehicle origin
    min_points: int = DEFAULT_MIN_POINTS
    min_imu_samples: int = DEFAULT_MIN_IMU_SAMPLES
    min_speed_mps: float = 0.0  # IMU samples taken slower than this are not used (0: all are used)
    corridor_ahead_m: float = 6.0  # points further ahead than this (vehicle x) are not buffered: seen again nearer
    emit: EmitRule = EmitRule.AUTO

    def __post_init__(self) -> None:
        if int(self.frames_per_patch) < 1:
            raise InputError(f"frames_per_patch must be >= 1, got {self.frames_per_patch}")
        if not (self.footprint_length_m > 0 and self.footprint_width_m > 0):
            raise InputError(
                f"footprint must have positive size, got {self.footprint_length_m} m x {self.footprint_width_m} m"
            )
        if self.min_speed_mps < 0:
            raise InputError(f"min_speed_mps must be >= 0, got {self.min_speed_mps}")


@dataclass(frozen=True, eq=False)
class Patch:
    """One emitted ground patch.

    ``start_ns``: stamp of its first frame; ``end_ns``: stamp of the next patch's first frame (its IMU window is
    ``[start_ns, end_ns)``); ``emitted_ns``: stamp of the frame at which the vehicle had left it.
    ``center_m``: (3,) world position of the centre of its region; ``features``: the 21 features.
    """

    id: int
    start_ns: int
    end_ns: int
    emitted_ns: int
    center_m: FloatArray
    n_frames: int
    n_points: int
    n_imu: int
    features: FeatureVector
    frame_poses: FloatArray = field(repr=False)  # (frames_per_patch, 4, 4) world_from_vehicle
    speed_mps: float = float("nan")  # mean speed over [start_ns, end_ns): path length of the frame poses / time
    #: per visual group ("colour", "thermal", "ndvi"): the fraction of the patch region's COVERAGE_CELL_M cells
    #: holding at least one point with that attribute (how much of its ground was seen; NaN without points)
    coverage: dict[str, float] = field(default_factory=dict)

    @property
    def reasons(self) -> dict[str, str]:
        return self.features.reasons


def _footprint_corners(cfg: PatchConfig) -> FloatArray:
    hl, hw, ox = cfg.footprint_length_m / 2, cfg.footprint_width_m / 2, cfg.footprint_offset_x_m
    return np.array([[ox - hl, -hw], [ox + hl, -hw], [ox + hl, hw], [ox - hl, hw]])


def _rect_world(T: FloatArray, corners: FloatArray) -> FloatArray:
    """(4, 2) xy corners of a footprint at pose T (world_from_vehicle), projected on the world xy plane."""
    return corners @ T[:2, :2].T + T[:2, 3]


def _rects_overlap(a: FloatArray, b: FloatArray) -> bool:
    """Separating-axis test for two convex quadrilaterals given as (4, 2) corner arrays."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))):
            return False
    return True


def in_footprint(
    points_world: npt.ArrayLike, world_from_vehicle: npt.ArrayLike, config: PatchConfig
) -> npt.NDArray[np.bool_]:
    """(N,) bool: which (N, 3) world points lie inside the footprint (in xy of the vehicle frame) at that pose."""
    p = check_array(points_world, (None, 3), "points_world")
    T = check_transform(world_from_vehicle, "world_from_vehicle")
    return _in_footprint(p, T, config)


def _in_footprint(p: FloatArray, T: FloatArray, config: PatchConfig) -> npt.NDArray[np.bool_]:
    """:func:`in_footprint` of checked (N, 3) float64 points and a checked pose."""
    q = (p - T[:3, 3]) @ T[:3, :3]  # vehicle frame: R^T (p - t)
    hl, hw = config.footprint_length_m / 2, config.footprint_width_m / 2
    return (np.abs(q[:, 0] - config.footprint_offset_x_m) <= hl) & (np.abs(q[:, 1]) <= hw)


#: Cell size of the coverage grid (:attr:`Patch.coverage`): a few times the stereo point spacing on the ground at
#: the near range, so a seen cell always holds points, and small against a patch (~300 cells).
COVERAGE_CELL_M = 0.05


#: Width of the bins a frame's corridor points are sorted into along the longer side of their xy box, so that a
#: patch looks only at the bins its box overlaps (a frame's points serve ~15 patches; most bins are far away).
_BIN_M = 0.25


@dataclass(frozen=True, eq=False)
class _Chunk:
    """The corridor points one frame contributed (world xyz, RGB, temperature, NDVI; NaN where absent), sorted
    by bin of ``_BIN_M`` along ``axis`` (0: x, 1: y); ``order``: each row's index in the frame's order (the
    order a patch's points keep), ``bin_start``: (bins + 1,) row offsets of the bins."""

    pts: FloatArray
    rgb: FloatArray
    temp: FloatArray
    ndvi: FloatArray
    lo_xy: FloatArray
    hi_xy: FloatArray
    axis: int
    order: npt.NDArray[np.intp]
    bin_start: npt.NDArray[np.intp]

    @staticmethod
    def binned(pts: FloatArray, rgb: FloatArray, temp: FloatArray, ndvi: FloatArray) -> _Chunk:
        # per column: a strided (N, 2) reduction along axis 0 is ~20x slower in numpy (same values)
        x, y = pts[:, 0], pts[:, 1]
        lo, hi = np.array([x.min(), y.min()]), np.array([x.max(), y.max()])
        axis = int(np.argmax(hi - lo))
        # coordinates >= lo: truncation is the floor; int16 lets numpy's stable sort be a radix sort
        bins = ((pts[:, axis] - lo[axis]) / _BIN_M).astype(np.int64)
        n_bins = int(bins.max()) + 1
        order = np.argsort(bins.astype(np.int16) if n_bins < 2**15 else bins, kind="stable")
        bin_start = np.searchsorted(bins[order], np.arange(n_bins + 1), side="left")

        def take(a: FloatArray) -> FloatArray:
            return np.take(a, order, axis=0)  # rows by index: ~4x faster than a[order] for (N, 3)

        return _Chunk(take(pts), take(rgb), take(temp), take(ndvi), lo, hi, axis, order, bin_start)

    def rows_near(self, lo_xy: FloatArray, hi_xy: FloatArray) -> slice:
        """The rows of the bins that [lo_xy, hi_xy] overlaps along ``axis``: every row inside the box is there
        (the bin of a coordinate grows with it)."""
        a, n_bins = self.axis, self.bin_start.size - 1
        b0 = int(np.clip(np.floor((lo_xy[a] - self.lo_xy[a]) / _BIN_M), 0, n_bins - 1))
        b1 = int(np.clip(np.floor((hi_xy[a] - self.lo_xy[a]) / _BIN_M), 0, n_bins - 1))
        return slice(int(self.bin_start[b0]), int(self.bin_start[b1 + 1]))

    def corners(self) -> FloatArray:
        (x0, y0), (x1, y1) = self.lo_xy, self.hi_xy
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


@dataclass(frozen=True, eq=False)
class PointSet:
    """Some of a frame's world points (N, 3) with their attributes, each None where this set has none:
    rgb (N, 3), temperature_degc (N,), ndvi (N,) (see :meth:`PatchBuilder.add_frame`)."""

    points_world: npt.ArrayLike
    rgb: npt.ArrayLike | None = None
    temperature_degc: npt.ArrayLike | None = None
    ndvi: npt.ArrayLike | None = None


@dataclass
class _Pending:
    id: int
    t_ns: list[int]
    poses: list[FloatArray]
    end_ns: int | None = None


class PatchBuilder:
    """Streaming patch estimator: ``add_imu`` / ``add_frame`` return the patches completed so far.

    Args:
        config: patch geometry and minimum counts.
    """

    def __init__(self, config: PatchConfig | None = None) -> None:
        self.config = config or PatchConfig()
        self._corners = _footprint_corners(self.config)
        self._next_id = 0
        self._current: _Pending | None = None
        self._waiting: list[_Pending] = []
        self._frame_t: list[int] = []
        self._frame_T: list[FloatArray] = []
        # corridor buffer of points: world xyz and attributes (NaN-filled where absent)
        self._chunks: list[_Chunk] = []  # one per frame: its corridor points, attributes and xy box
        self._has = {"rgb": False, "temperature": False, "ndvi": False, "imu": False, "points": False}
        self._imu_t = np.zeros(0, dtype=np.int64)
        self._imu_a = np.zeros(0)
        self._last_t: int | None = None

    # ------------------------------------------------------------------ input
    def add_imu(self, t_ns: npt.ArrayLike, accel_z_mps2: npt.ArrayLike) -> list[Patch]:
        """Add IMU samples: (M,) int64 stamps (increasing) and (M,) vertical dynamic acceleration, m/s^2.

        Returns the patches this completes (always empty: patches complete on frames; kept for symmetry).
        """
        t = np.atleast_1d(np.asarray(t_ns))
        a = np.atleast_1d(np.asarray(accel_z_mps2, dtype=np.float64))
        if t.ndim != 1 or a.shape != t.shape:
            raise InputError(
                f"add_imu: t_ns and accel_z_mps2 must be (M,) arrays of one length, got {t.shape} and {a.shape}"
            )
        if not np.issubdtype(t.dtype, np.integer):
            raise InputError(f"add_imu: t_ns must be integer nanoseconds, got dtype {t.dtype}")
        if t.size == 0:
            return []
        t = t.astype(np.int64)
        if np.any(np.diff(t) < 0) or (self._imu_t.size and t[0] < self._imu_t[-1]):
            raise InputError("add_imu: IMU stamps must be non-decreasing across calls")
        self._has["imu"] = True
        self._imu_t = np.concatenate([self._imu_t, t])
        self._imu_a = np.concatenate([self._imu_a, a])
        return []

    def add_frame(
        self,
        t_ns: int,
        world_from_vehicle: npt.ArrayLike,
        points_world: npt.ArrayLike | None = None,
        *,
        rgb: npt.ArrayLike | None = None,
        temperature_degc: npt.ArrayLike | None = None,
        ndvi: npt.ArrayLike | None = None,
    ) -> list[Patch]:
        """Add one stereo frame (or a pose-only frame) and return the patches the vehicle has now left.

        Args:
            t_ns: frame stamp, int ns, increasing.
            world_from_vehicle: (4, 4) vehicle pose at ``t_ns``.
            points_world: (N, 3) world points this frame reconstructed (None: a pose-only frame).
            rgb: (N, 3) colour of the points (uint8 RGB or float); None without colour.
            temperature_degc: (N,) point temperatures, NaN where the thermal camera did not see the point.
            ndvi: (N,) point NDVI, NaN where the VIS-NIR line did not cover the point.
        """
        parts = None if points_world is None else [PointSet(points_world, rgb, temperature_degc, ndvi)]
        return self.add_frame_parts(t_ns, world_from_vehicle, parts)

    def add_frame_parts(
        self, t_ns: int, world_from_vehicle: npt.ArrayLike, parts: Sequence[PointSet] | None
    ) -> list[Patch]:
        """:meth:`add_frame` with the frame's points in several sets (e.g. the stereo cloud with colour and
        temperature, the VIS-NIR samples with NDVI): the same as one set of them all in that order, with NaN
        for an attribute a set lacks (None) while another has it, without building that set."""
        t = int(t_ns)
        if self._last_t is not None and t <= self._last_t:
            raise InputError(f"add_frame: frame stamps must increase ({self._last_t} -> {t} ns)")
        T = check_transform(world_from_vehicle, "world_from_vehicle")
        if parts is not None:
            self._buffer_points(T, parts)
        self._last_t = t
        self._frame_t.append(t)
        self._frame_T.append(T)
        n = self.config.frames_per_patch
        if self._current is None or len(self._current.t_ns) == n:
            if self._current is not None:
                self._current.end_ns = t
                self._waiting.append(self._current)
            self._current = _Pending(self._next_id, [], [])
            self._next_id += 1
        self._current.t_ns.append(t)
        self._current.poses.append(T)
        out: list[Patch] = []
        here = _rect_world(T, self._corners)
        imu_complete = self.config.emit.resolve(with_points=parts is not None) is EmitRule.IMU_COMPLETE
        while self._waiting and (
            imu_complete or not any(_rects_overlap(here, _rect_world(P, self._corners)) for P in self._waiting[0].poses)
        ):
            out.append(self._emit(self._waiting.pop(0), t))
        self._prune()
        return out

    def finish(self) -> list[Patch]:
        """End of the recording: emit every completed patch still waiting (the vehicle never left them).

        Their ``emitted_ns`` is the last frame's stamp. The incomplete current patch is dropped.
        """
        out = [self._emit(p, int(self._last_t or 0)) for p in self._waiting]
        self._waiting = []
        return out

    # ------------------------------------------------------------------ internals
    def _buffer_points(self, T: FloatArray, parts: Sequence[PointSet]) -> None:
        self._has["points"] = True
        kept: list[tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = []
        for part in parts:
            p = check_array(part.points_world, (None, 3), "points_world")
            n = p.shape[0]
            # Only the corridor's points are converted and kept: about half of a frame's at the paper's rates.
            keep = np.flatnonzero(self._corridor(T, p))
            c = self._attribute(part.rgb, keep, (n, 3), "rgb", "rgb")
            th = self._attribute(part.temperature_degc, keep, (n,), "temperature_degc", "temperature")
            nd = self._attribute(part.ndvi, keep, (n,), "ndvi", "ndvi")
            if keep.size:
                kept.append((np.take(p, keep, axis=0), c, th, nd))
        if kept:
            pk, ck, tk, nk = (np.concatenate(cols) if len(kept) > 1 else cols[0] for cols in zip(*kept, strict=True))
            self._chunks.append(_Chunk.binned(pk, ck, tk, nk))

    def _attribute(
        self, x: npt.ArrayLike | None, keep: npt.NDArray[np.intp], shape: tuple[int, ...], name: str, key: str
    ) -> FloatArray:
        """The kept rows of one attribute of a point set as float64 (NaN when the set has none)."""
        if x is None:
            return np.full((keep.size, *shape[1:]), np.nan)
        v = np.asarray(x)
        if v.shape != shape:
            raise InputError(f"add_frame: {name} must have shape {shape} to match points_world, got {v.shape}")
        self._has[key] = True
        return np.asarray(np.take(v, keep, axis=0), dtype=np.float64)

    def _corridor(self, T: FloatArray, p: FloatArray) -> npt.NDArray[np.bool_]:
        """(N,) bool: the finite points in the corridor the vehicle body will sweep: |y| within the footprint
        plus half its length (the margin a turn can swing the footprint over), from the footprint's rear to
        ``corridor_ahead_m`` ahead (vehicle frame at pose T)."""
        q = (p - T[:3, 3]) @ T[:3, :3]
        hw, hl = self.config.footprint_width_m / 2, self.config.footprint_length_m / 2
        return (
            (np.abs(q[:, 1]) <= hw + 0.5 * self.config.footprint_length_m)
            & (q[:, 0] >= self.config.footprint_offset_x_m - hl)
            & (q[:, 0] <= self.config.corridor_ahead_m)
            & np.isfinite(p[:, 0])
            & np.isfinite(p[:, 1])
            & np.isfinite(p[:, 2])
        )

    def _prune(self) -> None:
        """Drop buffered points and IMU samples no pending patch can use any more."""
        oldest = self._waiting[0] if self._waiting else self._current
        if oldest is None:
            return
        if self._imu_t.size:
            k = int(np.searchsorted(self._imu_t, oldest.t_ns[0]))
            if k:
                self._imu_t, self._imu_a = self._imu_t[k:], self._imu_a[k:]
        # frames before the oldest pending patch's first frame are not needed to locate its IMU samples
        k = self._frame_t.index(oldest.t_ns[0])
        if k > 1:
            del self._frame_t[: k - 1]
            del self._frame_T[: k - 1]
        if self._chunks:
            # a frame's points go once its whole xy box is behind the oldest pending patch (cheap: 4 corners)
            T0 = oldest.poses[0]
            limit = self.config.footprint_offset_x_m - self.config.footprint_length_m
            self._chunks = [ch for ch in self._chunks if float(np.max((ch.corners() - T0[:2, 3]) @ T0[:2, 0])) >= limit]

    def _emit(self, p: _Pending, emitted_ns: int) -> Patch:
        cfg = self.config
        assert p.end_ns is not None  # a waiting patch always has its end stamp
        poses = np.stack(p.poses)
        # points under any of the patch's footprints (an axis-aligned box around them first: cheap)
        corners = np.concatenate([_rect_world(T, self._corners) for T in p.poses])
        lo_xy, hi_xy = corners.min(axis=0), corners.max(axis=0)
        sel_c, sel_t, sel_n, sel_xy = [], [], [], []
        for ch in self._chunks:
            if np.any(ch.hi_xy < lo_xy) or np.any(ch.lo_xy > hi_xy):
                continue
            rows = ch.rows_near(lo_xy, hi_xy)
            near = ch.pts[rows]
            x, y = near[:, 0], near[:, 1]
            box = np.flatnonzero((x >= lo_xy[0]) & (x <= hi_xy[0]) & (y >= lo_xy[1]) & (y <= hi_xy[1]))
            cand = np.take(near, box, axis=0)
            inside = np.zeros(cand.shape[0], dtype=bool)
            for T in p.poses:
                # only the points no earlier footprint holds (consecutive footprints overlap by ~80 %)
                out_k = np.flatnonzero(~inside)
                inside[out_k] = _in_footprint(np.take(cand, out_k, axis=0), T, cfg)
            idx = rows.start + box[inside]
            idx = idx[np.argsort(ch.order[idx])]  # the frame's order, as the points came
            sel_c.append(np.take(ch.rgb, idx, axis=0))
            sel_t.append(ch.temp[idx])
            sel_n.append(ch.ndvi[idx])
            sel_xy.append(np.take(ch.pts, idx, axis=0)[:, :2])
        pts_rgb = np.concatenate(sel_c) if sel_c else np.zeros((0, 3))
        pts_t = np.concatenate(sel_t) if sel_t else np.zeros(0)
        pts_n = np.concatenate(sel_n) if sel_n else np.zeros(0)
        # IMU samples over the patch: [start, end), optionally only while moving
        lo, hi = np.searchsorted(self._imu_t, [p.t_ns[0], p.end_ns], side="left")
        t_imu, a_imu = self._imu_t[lo:hi], self._imu_a[lo:hi]
        if cfg.min_speed_mps > 0 and t_imu.size:
            t_imu, a_imu = self._moving(t_imu, a_imu)
        n_pts = int(pts_t.size)
        feats = patch_features(
            pts_rgb if self._has["rgb"] else None,
            pts_t if self._has["temperature"] else None,
            pts_n if self._has["ndvi"] else None,
            a_imu if self._has["imu"] else None,
            min_points=cfg.min_points,
            min_imu_samples=cfg.min_imu_samples,
        )
        if not self._has["points"]:
            # a pose-only run has no visual sensor at all: say so rather than "no colour data" thrice
            visual = dict.fromkeys(("colour", "thermal", "ndvi"), "no stereo points")
            feats = FeatureVector(feats.values, {**feats.reasons, **visual})
        pts_xy = np.concatenate(sel_xy) if sel_xy else np.zeros((0, 2))
        seen = {
            "colour": np.all(np.isfinite(pts_rgb), axis=1) if self._has["rgb"] else None,
            "thermal": np.isfinite(pts_t) if self._has["temperature"] else None,
            "ndvi": np.isfinite(pts_n) if self._has["ndvi"] else None,
        }
        coverage = self._coverage(p.poses, lo_xy, hi_xy, pts_xy, seen) if self._has["points"] else {}
        centre_xy = 0.5 * (lo_xy + hi_xy)
        centre = np.array([centre_xy[0], centre_xy[1], float(np.mean(poses[:, 2, 3]))])
        return Patch(
            p.id,
            int(p.t_ns[0]),
            int(p.end_ns),
            int(emitted_ns),
            centre,
            len(p.poses),
            n_pts,
            int(t_imu.size),
            feats,
            poses,
            self._speed(p.t_ns[0], p.end_ns),
            coverage,
        )

    def _coverage(
        self,
        poses: list[FloatArray],
        lo_xy: FloatArray,
        hi_xy: FloatArray,
        xy: FloatArray,
        seen: dict[str, npt.NDArray[np.bool_] | None],
    ) -> dict[str, float]:
        """Per group, the fraction of the region's coverage cells (centres under one of the patch's footprints)
        holding a point with that group's attribute."""
        n = np.maximum(np.ceil((hi_xy - lo_xy) / COVERAGE_CELL_M).astype(np.int64), 1)
        gx, gy = np.meshgrid(
            lo_xy[0] + (np.arange(n[0]) + 0.5) * COVERAGE_CELL_M,
            lo_xy[1] + (np.arange(n[1]) + 0.5) * COVERAGE_CELL_M,
            indexing="ij",
        )
        region = np.zeros(gx.size, dtype=bool)
        for T in poses:
            centres = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, T[2, 3])], axis=1)
            region |= _in_footprint(centres, T, self.config)
        cell = np.clip(((xy - lo_xy) / COVERAGE_CELL_M).astype(np.int64), 0, n - 1)
        flat = cell[:, 0] * n[1] + cell[:, 1]
        out: dict[str, float] = {}
        for group, ok in seen.items():
            if ok is None:
                continue
            occupied = np.bincount(flat[ok], minlength=gx.size) > 0
            out[group] = float(np.count_nonzero(occupied & region) / max(int(np.count_nonzero(region)), 1))
        return out

    def _speed(self, t0: int, t1: int) -> float:
        ft = np.asarray(self._frame_t, dtype=np.int64)
        sel = (ft >= t0) & (ft <= t1)
        if np.count_nonzero(sel) < 2 or t1 <= t0:
            return float("nan")
        pos = np.stack(self._frame_T)[sel, :3, 3]
        return float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1)) / ((t1 - t0) * 1e-9))

    def _moving(self, t_imu: npt.NDArray[np.int64], a_imu: FloatArray) -> tuple[npt.NDArray[np.int64], FloatArray]:
        """Keep the IMU samples taken while the vehicle moved at ``min_speed_mps`` or faster."""
        ft = np.asarray(self._frame_t, dtype=np.int64)
        fp = np.stack(self._frame_T)[:, :3, 3]
        if ft.size < 2:
            return t_imu, a_imu
        seg = np.clip(np.searchsorted(ft, t_imu, side="right") - 1, 0, ft.size - 2)
        dist = np.linalg.norm(fp[seg + 1] - fp[seg], axis=1)
        speed = dist / ((ft[seg + 1] - ft[seg]).astype(np.float64) * 1e-9)
        ok = speed >= self.config.min_speed_mps
        return t_imu[ok], a_imu[ok]


def frames_from_trajectory(
    trajectory: Trajectory, spacing_m: float, *, min_dt_s: float = 0.0
) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """Pose-only frames for an IMU-only run: a pose every ``spacing_m`` of distance travelled.

    The distance is the path length of the trajectory positions (xy and z), interpolated linearly between
    poses. While the vehicle stands still or turns on the spot no frame is made. ``min_dt_s`` merges frames
    closer in time than that.

    Returns:
        ((F,) int64 stamps, (F, 4, 4) world_from_vehicle poses); the first trajectory pose is the first frame.
    """
    if not spacing_m > 0:
        raise InputError(f"frame spacing must be > 0 m, got {spacing_m}")
    pos = trajectory.world_from_body[:, :3, 3]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
    targets = np.arange(0.0, s[-1] + 1e-12, spacing_m)
    # first stamp at which the path length reaches each target (s is non-decreasing)
    rel = (trajectory.t_ns - trajectory.t_ns[0]).astype(np.float64)
    idx = np.searchsorted(s, targets, side="left")
    idx = np.clip(idx, 1, s.size - 1)
    s0, s1 = s[idx - 1], s[idx]
    frac = np.where(s1 > s0, (targets - s0) / np.where(s1 > s0, s1 - s0, 1.0), 0.0)
    t_rel = rel[idx - 1] + np.clip(frac, 0.0, 1.0) * (rel[idx] - rel[idx - 1])
    t_rel[0] = 0.0
    t = trajectory.t_ns[0] + np.rint(t_rel).astype(np.int64)
    t = np.unique(t)
    if min_dt_s > 0 and t.size > 1:
        keep = [0]
        for i in range(1, t.size):
            if (t[i] - t[keep[-1]]) * 1e-9 >= min_dt_s:
                keep.append(i)
        t = t[keep]
    return t, trajectory.interpolate(t, OutOfRange.CLAMP)


def vehicle_positions(trajectory: Trajectory, t_ns: npt.ArrayLike) -> FloatArray:
    """(M, 3) vehicle positions at the (M,) stamps (clamped to the trajectory's span)."""
    T = trajectory.interpolate(np.asarray(t_ns, dtype=np.int64), OutOfRange.CLAMP)
    return T[:, :3, 3].copy()


__all__ = [
    "EmitRule",
    "Patch",
    "PatchBuilder",
    "PatchConfig",
    "PointSet",
    "frames_from_trajectory",
    "in_footprint",
    "vehicle_positions",
]
