"""Fixed-lag windowed stereo bundle adjustment over the last K keyframes (issue 18, deliver 2).

Geometry and conventions are those of :mod:`groundmap.odometry.motion`: rectified stereo, both images share one
pinhole ``(fx, fy, cx, cy)``, the right camera sits ``baseline_m`` along +x of the left one, so a point ``Xc``
(left rectified optical frame, metres) is seen at ``u_left = fx x / z + cx``, ``u_right = u_left - fx B / z`` and
``v = fy y / z + cy`` in both images. Poses are ``camera_from_world`` (4x4, the left rectified camera), updated as
``T <- exp(xi) T`` with ``xi = (omega, v)``, as in ``refine_two_view``.

API (engineer B's integration codes against it)::

    ba = SlidingWindowBA(fx, fy, cx, cy, baseline_m, WindowConfig(keyframes=7))
    ba.add_keyframe(kf_id, camera_from_world_guess, track_ids, uv_left, uv_right)   # rectified pixels
    refined = ba.optimize()          # {kf_id: (4, 4) camera_from_world} of every keyframe in the window
    ids, points_world = ba.points()  # the triangulated / refined tracks, for inspection
    kf_ids, track_ids = ba.outliers()  # observations the last optimize() left above outlier_px: tracks to drop
    ba.stats                         # WindowStats of the last optimize(): points, observations, outliers, cost

* A track id seen in several keyframes links them. A track's point is triangulated (``z = fx B / d``) the first
  time it has at least ``min_observations`` observations in the window: from each observation with that
  keyframe's current pose, keeping the candidate that best explains all the track's observations (errors
  truncated at ``outlier_px``; ties to the largest disparity, the best-conditioned depth). From then on it is
  refined and carried.
* Fixed lag: adding the ``keyframes + 1``-th keyframe drops the oldest; points no keyframe in the window sees are
  dropped with it. Cost per ``optimize()`` is therefore bounded by K and the tracks per keyframe.
* Gauge: the oldest keyframe in the window is held fixed at its current estimate (the refined one once it has been
  in a window); stereo fixes the scale. Instead of a marginalisation prior, the last ``fixed_observers``
  keyframes that left the window keep their observations of the window's points, with their poses fixed
  (conditioning, as ORB-SLAM's local BA does with its fixed keyframes): exact, no linearisation frozen into a
  prior, and it costs only point-block terms. Refinement of the API: ``WindowConfig`` has more fields than the
  brief's four (all defaulted); ``stats``, ``outliers()``, ``poses()`` and ``keyframe_ids`` were added.
* Guesses: ``camera_from_world_guess`` must be in the same world as the poses ``optimize()`` returns, i.e. the
  front end's relative motion composed onto the last refined keyframe pose.
* Residuals per observation (px): ``u_left``, ``u_right`` and ``sqrt(2) (v - (v_left + v_right) / 2)`` -- the
  same least-squares cost as both images' rows separately (the two rows share the prediction ``v``; they differ
  by a constant), one row fewer, and exactly GTSAM's ``GenericStereoFactor3D`` with sigmas (1, 1, 1/sqrt 2), which
  the comparison in docs/odometry.md used. Robust loss: Huber on the observation's residual norm
  (``huber_px``); after the first iteration observations above ``outlier_px`` get weight 0 (re-decided each
  iteration), so a gross outlier pulls nothing once the poses are close.
* Solver: Levenberg-Marquardt, points eliminated by the Schur complement. The per-point 3x3 blocks and the
  per-observation 6x3 couplings are written out component by component over (n,) arrays (numpy's batched
  products over thousands of tiny matrices cost far more); the camera-point coupling is laid out densely as
  (K-1, 6, 3, points), so the reduced camera system is one ``(6(K-1), 3P) @ (3P, 6(K-1))`` product.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from groundmap import native
from groundmap.errors import InputError
from groundmap.geometry import FloatArray

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

_SQRT2 = float(np.sqrt(2.0))
_MIN_Z_M = 1e-6  # a point this close to (or behind) a camera gives no usable observation this iteration


@dataclass(frozen=True)
class WindowConfig:
    """Settings of :class:`SlidingWindowBA`.

    keyframes: K, the window length (the oldest is held fixed, so K - 1 poses are optimised).
    huber_px: Huber threshold on each observation's residual norm (px).
    iterations: Levenberg-Marquardt iterations per ``optimize()`` (a rejected step counts as one).
    min_observations: a track enters the adjustment once that many keyframes in the window see it.
    outlier_px: after the first iteration, observations whose residual norm exceeds this get weight 0.
    min_disparity_px: a track is triangulated only from an observation with at least this disparity (px).
    fixed_observers: keyframes that left the window whose observations still constrain its points (poses fixed).
    initial_damping: Levenberg-Marquardt's first lambda (Marquardt scaling: the diagonal times 1 + lambda).
    backend: "native" (the compiled core's solver, window_ba.cpp), "numpy" (the same algorithm step for step,
        slower) or "auto" (native when the core is built).
    """

    keyframes: int = 7
    huber_px: float = 1.0
    iterations: int = 5
    min_observations: int = 2
    outlier_px: float = 5.0
    min_disparity_px: float = 0.25
    fixed_observers: int = 7
    initial_damping: float = 1e-4
    backend: str = "auto"

    def __post_init__(self) -> None:
        if self.keyframes < 2:
            raise InputError(f"WindowConfig.keyframes must be at least 2, got {self.keyframes}")
        if self.backend not in ("auto", "native", "numpy"):
            raise InputError(f"WindowConfig.backend must be 'auto', 'native' or 'numpy', got {self.backend!r}")
        if self.fixed_observers < 0:
            raise InputError(f"WindowConfig.fixed_observers must be >= 0, got {self.fixed_observers}")
        if self.iterations < 0:
            raise InputError(f"WindowConfig.iterations must be >= 0, got {self.iterations}")
        if self.min_observations < 2:
            raise InputError(f"WindowConfig.min_observations must be at least 2, got {self.min_observations}")
        for name in ("huber_px", "outlier_px", "min_disparity_px", "initial_damping"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"WindowConfig.{name} must be a positive finite number, got {value}")


@dataclass(frozen=True)
class WindowStats:
    """What the last ``optimize()`` did."""

    keyframes: int = 0
    points: int = 0
    observations: int = 0
    outliers: int = 0  # observations above ``outlier_px`` after the last iteration
    iterations: int = 0
    initial_cost: float = 0.0  # robust cost (px^2 units, Huber) before and after
    final_cost: float = 0.0
    rms_px: float = 0.0  # RMS residual of the observations below ``outlier_px``, after


@dataclass
class _Keyframe:
    kf_id: int
    camera_from_world: FloatArray
    track_ids: IntArray  # sorted
    u_left: FloatArray  # (N,) contiguous columns: what the solver reads
    u_right: FloatArray
    v_mean: FloatArray  # mean of the left and right rows


def _so3_exp(omega: FloatArray) -> FloatArray:
    return np.asarray(cv2.Rodrigues(np.asarray(omega, dtype=np.float64).reshape(3, 1))[0], dtype=np.float64)


def _check_pixels(name: str, uv: npt.NDArray[Any], n: int) -> FloatArray:
    a = np.asarray(uv)
    if a.ndim != 2 or a.shape != (n, 2):
        raise InputError(f"SlidingWindowBA.add_keyframe: {name} must have shape ({n}, 2), got {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise InputError(f"SlidingWindowBA.add_keyframe: {name} must be numeric, got dtype {a.dtype}")
    out = np.ascontiguousarray(a, dtype=np.float64)
    bad = ~np.isfinite(out).all(axis=1)
    if bad.any():
        raise InputError(
            f"SlidingWindowBA.add_keyframe: {name} has {int(bad.sum())} non-finite rows (first: row "
            f"{int(np.argmax(bad)) + 1})"
        )
    return out


class SlidingWindowBA:
    """Fixed-lag stereo bundle adjustment over the last ``config.keyframes`` keyframes (module docstring)."""

    def __init__(
        self, fx: float, fy: float, cx: float, cy: float, baseline_m: float, config: WindowConfig | None = None
    ) -> None:
        for name, value in (("fx", fx), ("fy", fy), ("baseline_m", baseline_m)):
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"SlidingWindowBA: {name} must be a positive finite number, got {value}")
        for name, value in (("cx", cx), ("cy", cy)):
            if not np.isfinite(value):
                raise InputError(f"SlidingWindowBA: {name} must be finite, got {value}")
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        self.baseline_m = float(baseline_m)
        self.config = config if config is not None else WindowConfig()
        self._window: deque[_Keyframe] = deque()
        # keyframes that left the window: their observations still constrain the window's points, their poses
        # fixed (conditioning instead of marginalising: exact, no linearisation frozen in a prior)
        self._departed: deque[_Keyframe] = deque()
        # every track some keyframe in the window sees: sorted ids, world position, whether it has one
        self._point_ids: IntArray = np.zeros(0, np.int64)
        self._points_world: FloatArray = np.zeros((0, 3))
        self._has_point: BoolArray = np.zeros(0, bool)
        self._seen_by: IntArray = np.zeros(0, np.int64)  # how many keyframes in the window see each track
        self.stats = WindowStats()
        self._outliers: tuple[IntArray, IntArray] = (np.zeros(0, np.int64), np.zeros(0, np.int64))

    # ------------------------------------------------------------------ input
    @property
    def keyframe_ids(self) -> list[int]:
        """Ids of the keyframes in the window, oldest first."""
        return [kf.kf_id for kf in self._window]

    def add_keyframe(
        self,
        kf_id: int,
        camera_from_world_guess: npt.NDArray[Any],
        track_ids: npt.NDArray[Any],
        uv_left: npt.NDArray[Any],
        uv_right: npt.NDArray[Any],
    ) -> None:
        """Add a keyframe (rectified pixels of its stereo-matched tracks); drops the oldest beyond K."""
        T = np.asarray(camera_from_world_guess)
        if T.shape != (4, 4) or not np.issubdtype(T.dtype, np.number):
            raise InputError(
                f"SlidingWindowBA.add_keyframe: camera_from_world_guess must be a numeric (4, 4), got {T.shape}"
            )
        T = np.array(T, dtype=np.float64)
        if not np.isfinite(T).all():
            raise InputError("SlidingWindowBA.add_keyframe: camera_from_world_guess has non-finite entries")
        R = T[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0 or np.any(T[3] != (0, 0, 0, 1)):
            raise InputError("SlidingWindowBA.add_keyframe: camera_from_world_guess is not a rigid transform")
        ids = np.asarray(track_ids)
        if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
            raise InputError(
                f"SlidingWindowBA.add_keyframe: track_ids must be a 1-D integer array, got shape {ids.shape} "
                f"dtype {ids.dtype}"
            )
        ids = ids.astype(np.int64)
        n = ids.shape[0]
        ul = _check_pixels("uv_left", uv_left, n)
        ur = _check_pixels("uv_right", uv_right, n)
        order = np.argsort(ids, kind="stable")
        if n > 1 and np.any(ids[order[1:]] == ids[order[:-1]]):
            dup = ids[order[1:]][ids[order[1:]] == ids[order[:-1]]][0]
            raise InputError(f"SlidingWindowBA.add_keyframe: track id {int(dup)} appears twice in keyframe {kf_id}")
        kf_id = int(kf_id)
        if self._window and kf_id <= self._window[-1].kf_id:
            raise InputError(
                f"SlidingWindowBA.add_keyframe: keyframe ids must increase, got {kf_id} after {self._window[-1].kf_id}"
            )
        # sorted by track id: merging with the point table is a searchsorted
        kf = _Keyframe(kf_id, T, ids[order], ul[order, 0], ur[order, 0], 0.5 * (ul[order, 1] + ur[order, 1]))
        self._window.append(kf)
        self._add_tracks(kf.track_ids)
        while len(self._window) > self.config.keyframes:
            gone = self._window.popleft()
            self._departed.append(gone)
            self._drop_tracks(gone.track_ids)
        while len(self._departed) > self.config.fixed_observers:
            self._departed.popleft()

    def _add_tracks(self, ids: IntArray) -> None:
        """Count one more window keyframe for each of ``ids`` (sorted); new tracks enter the table unplaced."""
        pos = np.searchsorted(self._point_ids, ids)
        known = pos < self._point_ids.size
        known[known] = self._point_ids[pos[known]] == ids[known]
        self._seen_by[pos[known]] += 1
        new, at = ids[~known], pos[~known]  # inserting at sorted positions keeps the table sorted
        self._point_ids = np.insert(self._point_ids, at, new)
        self._points_world = np.insert(self._points_world, at, 0.0, axis=0)
        self._has_point = np.insert(self._has_point, at, False)
        self._seen_by = np.insert(self._seen_by, at, 1)

    def _drop_tracks(self, ids: IntArray) -> None:
        """One window keyframe fewer for each of ``ids``; tracks no keyframe in the window sees leave the table."""
        self._seen_by[np.searchsorted(self._point_ids, ids)] -= 1
        keep = self._seen_by > 0
        if not keep.all():
            self._point_ids = self._point_ids[keep]
            self._points_world = self._points_world[keep]
            self._has_point = self._has_point[keep]
            self._seen_by = self._seen_by[keep]

    # ------------------------------------------------------------------ output
    def points(self) -> tuple[IntArray, FloatArray]:
        """(ids (P,) int64, points_world (P, 3) float64) of the tracks triangulated so far in the window."""
        return self._point_ids[self._has_point].copy(), self._points_world[self._has_point].copy()

    def outliers(self) -> tuple[IntArray, IntArray]:
        """(kf_ids, track_ids) of the observations the last ``optimize()`` left above ``outlier_px`` (or behind
        their camera): tracks the front end may drop."""
        return self._outliers[0].copy(), self._outliers[1].copy()

    def poses(self) -> dict[int, FloatArray]:
        """The window's current ``camera_from_world`` estimates (copies), oldest first."""
        return {kf.kf_id: kf.camera_from_world.copy() for kf in self._window}

    # ------------------------------------------------------------------ solve
    def _observations(self) -> tuple[IntArray, IntArray, FloatArray, FloatArray, FloatArray]:
        """(cam (n,), point index (n,), u_left, u_right, v_mean) of every observation, grouped by camera."""
        cams, pts, ul, ur, vm = [], [], [], [], []
        n_dep = len(self._departed)
        n_table = self._point_ids.size
        for k, kf in enumerate([*self._departed, *self._window]):
            idx = np.searchsorted(self._point_ids, kf.track_ids)
            if k < n_dep:  # a departed keyframe's tracks that no keyframe in the window sees any more are gone
                keep = idx < n_table
                keep[keep] = self._point_ids[idx[keep]] == kf.track_ids[keep]
                idx = idx[keep]
                cams.append(np.full(idx.size, k, np.int64))
                pts.append(idx)
                ul.append(kf.u_left[keep])
                ur.append(kf.u_right[keep])
                vm.append(kf.v_mean[keep])
            else:
                cams.append(np.full(idx.size, k, np.int64))
                pts.append(idx)
                ul.append(kf.u_left)
                ur.append(kf.u_right)
                vm.append(kf.v_mean)
        return (
            np.concatenate(cams),
            np.concatenate(pts),
            np.concatenate(ul),
            np.concatenate(ur),
            np.concatenate(vm),
        )

    def _triangulate_new(
        self, cam: IntArray, pt: IntArray, ul: FloatArray, ur: FloatArray, vm: FloatArray, active: BoolArray
    ) -> None:
        """Give every active track without a position one: triangulated from each of its observations, the
        candidate that best explains all of them (reprojection error truncated at ``outlier_px``; ties to the
        largest disparity, the best-conditioned depth). Taking the largest disparity alone would prefer gross
        outliers (a wrong match's disparity is as often too large as too small), and a point placed by an
        outlier makes its good observations look like outliers."""
        need = active & ~self._has_point
        sel = np.flatnonzero(need[pt])
        if sel.size == 0:
            return
        sel = sel[np.argsort(pt[sel], kind="stable")]  # grouped by point
        o_cam, o_pt, o_ul, o_ur, o_vm = cam[sel], pt[sel], ul[sel], ur[sel], vm[sel]
        n = sel.size
        d = o_ul - o_ur
        ok_d = d >= self.config.min_disparity_px
        z = self.fx * self.baseline_m / np.where(ok_d, d, 1.0)
        Xc = np.stack([(o_ul - self.cx) * z / self.fx, (o_vm - self.cy) * z / self.fy, z], axis=1)
        poses = np.stack([kf.camera_from_world for kf in [*self._departed, *self._window]])
        T = poses[o_cam]  # camera_from_world; world = R^T (Xc - t)
        Xw = np.einsum("nji,nj->ni", T[:, :3, :3], Xc - T[:, :3, 3])
        # every (candidate i, observation j) pair of the same point
        first = np.ones(n, bool)
        first[1:] = o_pt[1:] != o_pt[:-1]
        starts = np.flatnonzero(first)
        sizes = np.diff(np.append(starts, n))
        group = np.cumsum(first) - 1
        m = sizes[group]
        ci = np.repeat(np.arange(n), m)
        cj = np.repeat(starts[group], m) + (np.arange(ci.size) - np.repeat(np.cumsum(m) - m, m))
        Tj = T[cj]
        P = np.einsum("nij,nj->ni", Tj[:, :3, :3], Xw[ci]) + Tj[:, :3, 3]
        zj = P[:, 2]
        front = zj > _MIN_Z_M
        izj = 1.0 / np.where(front, zj, 1.0)
        u = self.fx * P[:, 0] * izj + self.cx
        e0 = u - o_ul[cj]
        e1 = u - self.fx * self.baseline_m * izj - o_ur[cj]
        e2 = _SQRT2 * (self.fy * P[:, 1] * izj + self.cy - o_vm[cj])
        gate2 = self.config.outlier_px**2
        err2 = np.where(front, np.minimum(e0 * e0 + e1 * e1 + e2 * e2, gate2), gate2)
        cost = np.bincount(ci, err2, n)
        cost = np.where(ok_d, cost, np.inf)
        # per point: the lowest cost (rounded, so that noise-free ties go to the larger disparity)
        order = np.lexsort((-d, np.round(cost, 6), o_pt))
        head = np.ones(n, bool)
        head[1:] = o_pt[order[1:]] != o_pt[order[:-1]]
        best = order[head]
        best = best[ok_d[best]]
        self._points_world[o_pt[best]] = Xw[best]
        self._has_point[o_pt[best]] = True

    def optimize(self) -> dict[int, FloatArray]:
        """Refine the window's poses and points; returns ``{kf_id: camera_from_world}`` of every keyframe in it."""
        cfg = self.config
        n_kf = len(self._window)
        if n_kf < 2:
            self.stats = WindowStats(keyframes=n_kf)
            self._outliers = (np.zeros(0, np.int64), np.zeros(0, np.int64))
            return self.poses()
        cam, pt, ul, ur, vm = self._observations()
        counts = np.bincount(pt, minlength=self._point_ids.size)
        active = counts >= cfg.min_observations
        self._triangulate_new(cam, pt, ul, ur, vm, active)
        active &= self._has_point
        use = active[pt]
        cam, pt, ul, ur, vm = cam[use], pt[use], ul[use], ur[use], vm[use]
        # compact point indices 0..P-1 over the active points
        act_idx = np.flatnonzero(active)
        remap = np.full(self._point_ids.size, -1, np.int64)
        remap[act_idx] = np.arange(act_idx.size)
        p_idx = remap[pt]
        X = self._points_world[act_idx].copy()
        n_dep = len(self._departed)
        poses = np.stack([kf.camera_from_world for kf in [*self._departed, *self._window]])
        problem = _Problem(
            self.fx, self.fy, self.cx, self.cy, self.baseline_m, cam, p_idx, ul, ur, vm, n_dep + n_kf,
            act_idx.size, n_fixed=n_dep + 1,
        )  # fmt: skip
        use_native = cfg.backend == "native" or (cfg.backend == "auto" and native.available())
        poses, X, st = problem.solve_native(poses, X, cfg) if use_native else problem.solve(poses, X, cfg)
        for k, kf in enumerate(self._window):
            kf.camera_from_world = poses[n_dep + k]
        self._points_world[act_idx] = X
        valid = st.pop("valid")
        kf_ids = np.array([kf.kf_id for kf in [*self._departed, *self._window]], np.int64)
        bad = ~valid
        self._outliers = (kf_ids[cam[bad]], self._point_ids[act_idx[p_idx[bad]]])
        self.stats = WindowStats(keyframes=n_kf, points=int(act_idx.size), observations=int(cam.size), **st)
        return self.poses()


class _Problem:
    """One window's least-squares problem: observations (cam, point, pixels); camera 0 fixed."""

    def __init__(
        self,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        baseline_m: float,
        cam: IntArray,
        pt: IntArray,
        ul: FloatArray,
        ur: FloatArray,
        vm: FloatArray,
        n_cams: int,
        n_points: int,
        n_fixed: int = 1,
    ) -> None:
        self.fx, self.fy, self.cx, self.cy, self.fb = fx, fy, cx, cy, fx * baseline_m
        self.cam, self.pt, self.ul, self.ur, self.vm = cam, pt, ul, ur, vm
        self.n_cams, self.n_points, self.n_fixed = n_cams, n_points, n_fixed
        # observations are grouped by camera (built keyframe by keyframe): slice bounds per camera
        self.bounds = np.searchsorted(cam, np.arange(n_cams + 1))

    def _camera_points(self, poses: FloatArray, X: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        R = poses[self.cam, :3, :3]  # (n, 3, 3)
        t = poses[self.cam, :3, 3]
        Xo = X[self.pt]
        Xc = R[:, :, 0] * Xo[:, 0:1] + R[:, :, 1] * Xo[:, 1:2] + R[:, :, 2] * Xo[:, 2:3] + t
        return Xc[:, 0], Xc[:, 1], Xc[:, 2], R

    def residuals(self, poses: FloatArray, X: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
        x, y, z, _ = self._camera_points(poses, X)
        ok = z > _MIN_Z_M
        iz = 1.0 / np.where(ok, z, 1.0)
        u = self.fx * x * iz + self.cx
        r0 = u - self.ul
        r1 = u - self.fb * iz - self.ur
        r2 = _SQRT2 * (self.fy * y * iz + self.cy - self.vm)
        return r0, r1, r2, ok

    def solve_native(
        self, poses0: FloatArray, X0: FloatArray, cfg: WindowConfig
    ) -> tuple[FloatArray, FloatArray, dict[str, Any]]:
        """:meth:`solve` in the compiled core (GIL released)."""
        poses, X, it_done, initial_cost, final_cost, n_valid, sum_sq, valid = native.core().window_ba_solve(
            poses0, X0, self.cam, self.pt, self.ul, self.ur, self.vm, self.n_fixed, self.fx, self.fy, self.cx,
            self.cy, self.fb, cfg.huber_px, cfg.outlier_px, cfg.iterations, cfg.initial_damping,
        )  # fmt: skip
        st = {
            "outliers": int(self.cam.size - n_valid),
            "iterations": int(it_done),
            "initial_cost": float(initial_cost),
            "final_cost": float(final_cost),
            "rms_px": float(np.sqrt(sum_sq / max(3 * n_valid, 1))),
            "valid": np.asarray(valid, dtype=bool),
        }
        return np.asarray(poses, dtype=np.float64), np.asarray(X, dtype=np.float64), st

    @staticmethod
    def _robust(norm: FloatArray, valid: BoolArray, huber: float) -> tuple[float, FloatArray]:
        """Huber cost and IRLS weights of residual norms; invalid observations cost a constant and weigh 0."""
        quad = norm <= huber
        rho = np.where(quad, 0.5 * norm * norm, huber * (norm - 0.5 * huber))
        w = np.where(quad, 1.0, huber / np.maximum(norm, 1e-12))
        return float(np.sum(np.where(valid, rho, 0.0))), np.where(valid, w, 0.0)

    def solve(
        self, poses0: FloatArray, X0: FloatArray, cfg: WindowConfig
    ) -> tuple[FloatArray, FloatArray, dict[str, Any]]:
        poses, X = poses0.copy(), X0.copy()
        fx, fy, fb = self.fx, self.fy, self.fb
        nf = self.n_fixed
        nc, npt_, n = self.n_cams - nf, self.n_points, self.cam.size
        free = self.cam >= nf
        cam_f = self.cam[free] - nf
        pt_f = self.pt[free]
        lam = cfg.initial_damping
        r0, r1, r2, ok = self.residuals(poses, X)
        norm = np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        valid = ok
        cost, w = self._robust(norm, valid, cfg.huber_px)
        initial_cost = cost
        it_done = 0
        need_system = True
        zero = np.zeros(n)
        for it in range(cfg.iterations):
            it_done = it + 1
            if need_system:
                if it > 0:
                    valid = ok & (norm <= cfg.outlier_px)
                    cost, w = self._robust(norm, valid, cfg.huber_px)
                x, y, z, R = self._camera_points(poses, X)
                iz = 1.0 / np.where(ok, z, 1.0)
                # d(residual row)/d(Xc) as (a, b, c); rows: u_left, u_right, sqrt2 * v
                a_u = fx * iz
                c0 = -fx * x * iz * iz
                c1 = c0 + fb * iz * iz
                b2 = _SQRT2 * fy * iz
                c2 = -_SQRT2 * fy * y * iz * iz
                rows = ((a_u, zero, c0, r0), (a_u, zero, c1, r1), (zero, b2, c2, r2))
                # point Jacobians (through R) and camera Jacobians (d Xc = -[Xc]x omega + v) per row
                Jp = []
                Jc = []
                for a, b, c, _r in rows:
                    Jp.append([a * R[:, 0, j] + b * R[:, 1, j] + c * R[:, 2, j] for j in range(3)])
                    Jc.append([c * y - b * z, a * z - c * x, b * x - a * y, a, b, c])
                # per-point blocks (6 unique) and gradient
                Hpp = np.zeros((3, 3, npt_))
                gp = np.zeros((3, npt_))
                for q in range(3):
                    rq = rows[q][3]
                    for i in range(3):
                        wJ = w * Jp[q][i]
                        gp[i] += np.bincount(self.pt, wJ * rq, npt_)
                        for j in range(i, 3):
                            Hpp[i, j] += np.bincount(self.pt, wJ * Jp[q][j], npt_)
                for i in range(3):
                    for j in range(i):
                        Hpp[i, j] = Hpp[j, i]
                # camera blocks and gradient, camera by camera (observations are grouped by camera)
                Jc_a = np.asarray(Jc)  # (3 rows, 6, n)
                rr = np.stack([r0, r1, r2])  # (3, n)
                Hcc = np.zeros((6 * nc, 6 * nc))
                gc = np.zeros(6 * nc)
                for k in range(nf, self.n_cams):
                    s0, s1 = self.bounds[k], self.bounds[k + 1]
                    A = Jc_a[:, :, s0:s1].transpose(1, 0, 2).reshape(6, -1)
                    Aw = A * np.tile(w[s0:s1], 3)
                    sl = slice(6 * (k - nf), 6 * (k - nf + 1))
                    Hcc[sl, sl] = Aw @ A.T
                    gc[sl] = Aw @ rr[:, s0:s1].reshape(-1)
                # camera-point coupling per free observation (6x3)
                Hcp = np.zeros((6, 3, int(free.sum())))
                for q in range(3):
                    wq = w[free]
                    for i in range(6):
                        wJc = wq * Jc[q][i][free]
                        for j in range(3):
                            Hcp[i, j] += wJc * Jp[q][j][free]
                need_system = False
            # damped system (Marquardt: diagonal scaled by 1 + lambda)
            step = self._solve_damped(Hpp, gp, Hcc, gc, Hcp, cam_f, pt_f, nc, npt_, lam)
            if step is None:
                break
            dcam, dX = step
            new_poses = poses.copy()
            for k in range(nf, self.n_cams):
                xi = dcam[6 * (k - nf) : 6 * (k - nf + 1)]
                dT = np.eye(4)
                dT[:3, :3] = _so3_exp(xi[:3])
                dT[:3, 3] = xi[3:]
                new_poses[k] = dT @ poses[k]
            new_X = X + dX
            nr0, nr1, nr2, nok = self.residuals(new_poses, new_X)
            nnorm = np.sqrt(nr0 * nr0 + nr1 * nr1 + nr2 * nr2)
            new_cost, _ = self._robust(nnorm, valid & nok, cfg.huber_px)
            # an observation that went behind its camera invalidates the step (its cost would vanish)
            if new_cost < cost and not np.any(valid & ~nok):
                old_cost = cost
                poses, X = new_poses, new_X
                r0, r1, r2, ok, norm = nr0, nr1, nr2, nok, nnorm
                cost, w = self._robust(norm, valid, cfg.huber_px)
                lam = max(lam * 0.1, 1e-12)
                need_system = True
                # converged: the cost moved by rounding only, or the step is below 1e-10 rad / m
                if old_cost - new_cost <= 1e-12 * old_cost or float(np.abs(dcam).max(initial=0.0)) < 1e-10:
                    break
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        final_valid = ok & (norm <= cfg.outlier_px)
        final_cost, _ = self._robust(norm, final_valid, cfg.huber_px)
        nv = int(final_valid.sum())
        rms = float(np.sqrt(np.sum(np.where(final_valid, norm * norm, 0.0)) / max(3 * nv, 1)))
        st = {
            "outliers": int(n - nv),
            "iterations": it_done,
            "initial_cost": initial_cost,
            "final_cost": final_cost,
            "rms_px": rms,
            "valid": final_valid,
        }
        return poses, X, st

    @staticmethod
    def _solve_damped(
        Hpp: FloatArray,
        gp: FloatArray,
        Hcc: FloatArray,
        gc: FloatArray,
        Hcp: FloatArray,
        cam_f: IntArray,
        pt_f: IntArray,
        nc: int,
        npt_: int,
        lam: float,
    ) -> tuple[FloatArray, FloatArray] | None:
        """Schur-complement solve of the damped normal equations; None when singular."""
        # damped point blocks and their inverses (adjugate / determinant, component-wise)
        a00 = Hpp[0, 0] * (1 + lam) + 1e-12
        a11 = Hpp[1, 1] * (1 + lam) + 1e-12
        a22 = Hpp[2, 2] * (1 + lam) + 1e-12
        a01, a02, a12 = Hpp[0, 1], Hpp[0, 2], Hpp[1, 2]
        c00 = a11 * a22 - a12 * a12
        c01 = a02 * a12 - a01 * a22
        c02 = a01 * a12 - a02 * a11
        det = a00 * c00 + a01 * c01 + a02 * c02
        good = np.isfinite(det) & (det > 1e-30 * np.maximum(a00 * a11 * a22, 1e-300))
        idet = np.where(good, 1.0 / np.where(good, det, 1.0), 0.0)
        inv = np.empty((3, 3, npt_))
        inv[0, 0], inv[0, 1], inv[0, 2] = c00 * idet, c01 * idet, c02 * idet
        inv[1, 1] = (a00 * a22 - a02 * a02) * idet
        inv[1, 2] = (a01 * a02 - a00 * a12) * idet
        inv[2, 2] = (a00 * a11 - a01 * a01) * idet
        inv[1, 0], inv[2, 0], inv[2, 1] = inv[0, 1], inv[0, 2], inv[1, 2]
        # M = Hcp Hpp^-1 per free observation (6x3), component by component
        inv_o = inv[:, :, pt_f]
        M = np.empty_like(Hcp)
        for j in range(3):
            M[:, j] = Hcp[:, 0] * inv_o[0, j] + Hcp[:, 1] * inv_o[1, j] + Hcp[:, 2] * inv_o[2, j]
        # dense couplings (free cams, 6, 3, points): each (cam, point) pair is one observation, so the reduced
        # camera system is one product S = Hcc - sum_p B_p Hpp^-1 B_p^T
        B = np.zeros((nc, 6, 3, npt_))
        B[cam_f, :, :, pt_f] = Hcp.transpose(2, 0, 1)
        W = np.zeros((nc, 6, 3, npt_))
        W[cam_f, :, :, pt_f] = M.transpose(2, 0, 1)
        Bf = B.reshape(6 * nc, 3 * npt_)
        S = Hcc - W.reshape(6 * nc, 3 * npt_) @ Bf.T
        S[np.diag_indices_from(S)] += lam * np.diag(Hcc) + 1e-12
        ig = np.stack([inv[i, 0] * gp[0] + inv[i, 1] * gp[1] + inv[i, 2] * gp[2] for i in range(3)])
        g = gc - Bf @ ig.reshape(-1)
        try:
            dcam = -np.linalg.solve(S, g)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(dcam)):
            return None
        # back-substitution: dX = -Hpp^-1 (gp + Hcp^T dcam)
        dc = dcam.reshape(nc, 6)
        rhs = gp.copy()
        if cam_f.size:
            dco = dc[cam_f].T  # (6, n)
            for j in range(3):
                contrib = sum(Hcp[i, j] * dco[i] for i in range(6))
                rhs[j] += np.bincount(pt_f, contrib, npt_)
        dX = np.stack([-(inv[i, 0] * rhs[0] + inv[i, 1] * rhs[1] + inv[i, 2] * rhs[2]) for i in range(3)], axis=1)
        return dcam, dX
