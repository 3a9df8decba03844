"""Spectra for stereo points: the VIS-NIR scan line mapped onto the stereo cloud (paper, "Integration of stereo
and VIS-NIR data").

The scanner's spatial pixel ``p`` sees the scene point that the left camera sees at raw left pixel
``rig.visnir.line_in_left_px()[p]`` *at the line's stamp*. The stereo cloud nearest in time was taken at a
slightly different stamp, from a slightly different place, so the lookup is motion-compensated:

1. the point under the scanner pixel in the stereo cloud gives a first depth along the scanner pixel's ray;
2. that ray point, in the left frame at the line stamp, is moved to the left frame at the stereo stamp
   (trajectory), projected with the left camera model, and the stereo point under that pixel is taken;
3. step 2 repeats with the new depth (two iterations converge for a vehicle moving centimetres between the
   stamps); a point whose projection at the line stamp lands more than ``radius_px`` away from the scanner
   pixel (an occlusion, a hole) is dropped.

The lookup uses a k-d tree over the stereo points' raw left pixel positions (``StereoResult.pixel_left_raw_px``),
built once per stereo frame and shared by every line associated with it. Lines are stitched along the trajectory
into a :class:`VisNirPoints` set in the world frame, ready for :mod:`groundmap.mapping.layers`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from groundmap.errors import InputError
from groundmap.fusion.thermal import left_motion_between
from groundmap.geometry import OutOfRange, Trajectory, check_array, check_transform
from groundmap.rig import CameraModel, CameraModelName, VisNirScanner
from groundmap.types import BoolArray, Float32Array, FloatArray, IntArray

DEFAULT_RADIUS_PX = 2.0
DEFAULT_SURFACE_RADIUS_PX = 15.0
SURFACE_THIN = 12  # depth_at fits every 12th stereo point
SURFACE_MAX_SHIFT_REL = 0.02  # a fit moving the point by more than 2 % of its range straddles a depth edge


class PixelPointIndex:
    """Stereo points indexed by their raw left-image pixel: ``query`` returns the point under a pixel.

    ``pixel_left_raw_px`` (N, 2) float (u, v) raw (distorted) left pixels of the points ``points_left_m``
    (N, 3) in the raw left optical frame; rows with a NaN are left out.
    """

    def __init__(self, pixel_left_raw_px: npt.ArrayLike, points_left_m: npt.ArrayLike) -> None:
        px = check_array(pixel_left_raw_px, (None, 2), "pixel_left_raw_px")
        pts = check_array(points_left_m, (px.shape[0], 3), "points_left_m")
        good = np.all(np.isfinite(px), axis=1) & np.all(np.isfinite(pts), axis=1)
        self.pixel_px: FloatArray = px[good]
        self.points_left_m: FloatArray = pts[good]
        self._tree = cKDTree(self.pixel_px) if self.pixel_px.shape[0] else None
        self._sparse: tuple[cKDTree, FloatArray, FloatArray] | None = None

    def __len__(self) -> int:
        return int(self.points_left_m.shape[0])

    def depth_at(self, uv_px: npt.ArrayLike, radius_px: float = DEFAULT_SURFACE_RADIUS_PX, k: int = 64) -> FloatArray:
        """The stereo surface's depth (z, m) at each (Q, 2) pixel from a local fit: (Q,) float64, NaN where
        fewer than 12 points lie within ``radius_px``.

        Inverse depth is fitted as a linear function of the pixel (a plane's inverse depth is linear in the
        normalised image coordinates, so locally in raw pixels) over up to ``k`` points within ``radius_px``
        (least squares), and evaluated at the pixel. A single stereo point carries its disparity's sub-pixel
        quantisation (1/16 px: 11 mm of depth at 2 m for a 4 cm baseline), which terraces the ground into
        fronto-parallel steps a few rows long, and its matching noise; the fit over several rows has neither.
        """
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        out = np.full(uv.shape[0], np.nan)
        good = np.all(np.isfinite(uv), axis=1)
        if self._tree is None or len(self) < 12 * SURFACE_THIN or not np.any(good):
            return out
        if self._sparse is None:  # every SURFACE_THIN-th point: the wide window holds ~60 points
            self._sparse = (
                cKDTree(self.pixel_px[::SURFACE_THIN]),
                self.pixel_px[::SURFACE_THIN],
                self.points_left_m[::SURFACE_THIN, 2].copy(),
            )
        tree, pix, zs = self._sparse
        n = pix.shape[0]
        rows = np.flatnonzero(good)
        _, idx = tree.query(uv[rows], k=min(int(k), n), distance_upper_bound=float(radius_px))
        idx = idx.reshape(rows.size, -1)
        valid = idx < n
        cnt = valid.sum(axis=1)
        safe = np.where(valid, idx, 0)
        w = valid.astype(np.float64)
        # The normal equations of the fit b = c0 + c1 du + c2 dv from their six distinct sums (zero weight for
        # missing neighbours): the same numbers as A^T A / A^T b over (Q, k, 3), without building A.
        q_uv = uv[rows]
        du = (pix[safe, 0] - q_uv[:, :1]) * w  # (Q, k)
        dv = (pix[safe, 1] - q_uv[:, 1:]) * w
        with np.errstate(divide="ignore", invalid="ignore"):
            b = np.where(valid, 1.0 / zs[safe], 0.0)
        s_u, s_v = du.sum(axis=1), dv.sum(axis=1)
        s_uu, s_uv, s_vv = (du * du).sum(axis=1), (du * dv).sum(axis=1), (dv * dv).sum(axis=1)
        ata = np.stack(
            [np.stack([w.sum(axis=1), s_u, s_v], -1), np.stack([s_u, s_uu, s_uv], -1), np.stack([s_v, s_uv, s_vv], -1)],
            axis=-2,
        ) + 1e-9 * np.eye(3)
        atb = np.stack([b.sum(axis=1), (b * du).sum(axis=1), (b * dv).sum(axis=1)], axis=-1)
        ok = (cnt >= 12) & (np.abs(np.linalg.det(ata)) > 1e-6)
        sol = np.zeros((rows.size, 3))
        if np.any(ok):
            sol[ok] = np.linalg.solve(ata[ok], atb[ok][..., None])[..., 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(ok & (sol[:, 0] > 0), 1.0 / sol[:, 0], np.nan)
        out[rows] = z
        return out

    def query(self, uv_px: npt.ArrayLike, radius_px: float = DEFAULT_RADIUS_PX) -> tuple[FloatArray, BoolArray]:
        """Nearest point within ``radius_px`` of each (Q, 2) pixel: ((Q, 3) points, NaN where none; (Q,) found)."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        out = np.full((uv.shape[0], 3), np.nan)
        found = np.zeros(uv.shape[0], dtype=bool)
        good = np.all(np.isfinite(uv), axis=1)
        if self._tree is None or not np.any(good):
            return out, found
        _, idx = self._tree.query(uv[good], k=1, distance_upper_bound=float(radius_px))
        hit = idx < len(self)
        rows = np.flatnonzero(good)[hit]
        out[rows] = self.points_left_m[idx[hit]]
        found[rows] = True
        return out, found


def _rays(camera: CameraModel, uv_px: FloatArray) -> FloatArray:
    """(P, 3) rays (z = 1) in the optical frame of raw (distorted) pixels (P, 2)."""
    pts = uv_px.reshape(-1, 1, 2).astype(np.float64)
    if camera.model is CameraModelName.PINHOLE_EQUI:
        xy = cv2.fisheye.undistortPoints(pts, camera.K, camera.dist)
    else:
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        xy = cv2.undistortPointsIter(pts, camera.K, camera.dist, np.eye(3), np.eye(3), crit)
    xy = xy.reshape(-1, 2)
    return np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)


def line_points(
    line_px: npt.ArrayLike,
    index: PixelPointIndex,
    left_camera: CameraModel,
    left_at_stereo_from_left_at_line: npt.ArrayLike | None = None,
    *,
    radius_px: float = DEFAULT_RADIUS_PX,
    iterations: int = 2,
    surface_radius_px: float = DEFAULT_SURFACE_RADIUS_PX,
) -> tuple[FloatArray, BoolArray]:
    """The stereo point each scanner pixel sees, for L lines against one stereo frame.

    ``line_px`` (P, 2) raw left pixels of the scan line (``rig.visnir.line_in_left_px()``); ``index`` the
    stereo frame's :class:`PixelPointIndex`; ``left_camera`` the raw left camera (``rig.stereo.left``);
    ``left_at_stereo_from_left_at_line`` (L, 4, 4) or (4, 4), the left camera's motion from each line's stamp
    to the stereo stamp (identity when None). Returns ((L, P, 3) points in the left optical frame *at the
    stereo stamp*, NaN where none; (L, P) found mask). Vectorised over L * P. With ``surface_radius_px`` > 0
    each found point is then moved to where the scanner pixel's ray meets the plane of the stereo points within
    that radius (:meth:`PixelPointIndex.depth_at`), which removes the disparity quantisation of the single
    stereo point (0 keeps the point itself).
    """
    uv_line = check_array(line_px, (None, 2), "line_px")
    if left_at_stereo_from_left_at_line is None:
        T = np.eye(4)[None]
    else:
        T = np.asarray(left_at_stereo_from_left_at_line, dtype=np.float64)
        if T.shape == (4, 4):
            T = T[None]
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise InputError(f"left_at_stereo_from_left_at_line: expected (L, 4, 4) or (4, 4), got {T.shape}")
        for i in range(T.shape[0]):  # L small checks, not per point
            check_transform(T[i], f"left_at_stereo_from_left_at_line[{i}]")
    if iterations < 1 or radius_px <= 0:
        raise InputError(f"line_points: iterations must be >= 1 and radius_px > 0, got {iterations}, {radius_px}")
    n_lines, n_px = T.shape[0], uv_line.shape[0]
    rays = _rays(left_camera, uv_line)  # (P, 3), line frame == left frame at the line stamp
    first, ok0 = index.query(uv_line, radius_px)
    z0 = first[:, 2]
    if not np.any(ok0):
        return np.full((n_lines, n_px, 3), np.nan), np.zeros((n_lines, n_px), dtype=bool)
    # Pixels with no point under them at the stereo stamp start from the line's median depth.
    z = np.broadcast_to(np.where(ok0, z0, np.nanmedian(z0)), (n_lines, n_px)).copy()
    R, t = T[:, :3, :3], T[:, :3, 3]
    R_inv, t_inv = np.swapaxes(R, 1, 2), -np.einsum("lji,lj->li", R, t)
    pts = np.full((n_lines, n_px, 3), np.nan)
    found = np.zeros((n_lines, n_px), dtype=bool)
    for _ in range(int(iterations)):  # a fixed number of vectorised passes
        x_line = rays[None] * z[..., None]  # (L, P, 3)
        x_stereo = np.einsum("lij,lpj->lpi", R, x_line) + t[:, None]
        uv, inside = left_camera.project(x_stereo.reshape(-1, 3))
        uv[~inside] = np.nan
        q, hit = index.query(uv, radius_px)
        q = q.reshape(n_lines, n_px, 3)
        hit = hit.reshape(n_lines, n_px)
        pts = np.where(hit[..., None], q, np.nan)
        found = hit
        z_new = (np.einsum("lij,lpj->lpi", R_inv, q) + t_inv[:, None])[..., 2]
        z = np.where(hit & (z_new > 0), z_new, z)
    # The point found must project back onto the scanner pixel at the line stamp.
    back = np.einsum("lij,lpj->lpi", R_inv, np.nan_to_num(pts)) + t_inv[:, None]
    uv_back, inside_back = left_camera.project(back.reshape(-1, 3))
    err = np.linalg.norm(uv_back.reshape(n_lines, n_px, 2) - uv_line[None], axis=-1)
    with np.errstate(invalid="ignore"):
        found = found & inside_back.reshape(n_lines, n_px) & (err <= 2.0 * radius_px)
    pts[~found] = np.nan
    if surface_radius_px > 0 and np.any(found):
        # Where the scanner pixel's ray meets the locally fitted stereo surface: z_line scaled by the ratio of
        # the surface depth to the ray point's depth at its pixel (once: the found point is already within a
        # pixel or two of the intersection, and the surface changes little over that).
        li, pi = np.nonzero(found)
        d_st = np.einsum("qij,qj->qi", R[li], rays[pi])  # the ray in the stereo frame, per unit z_line
        z_line = back[li, pi, 2]
        x = pts[li, pi]
        for _ in range(1):
            x = d_st * z_line[:, None] + t[li]
            uv_q, _ = left_camera.project(x)
            z_surf = index.depth_at(uv_q, surface_radius_px)
            with np.errstate(invalid="ignore"):
                z_line = np.where(np.isfinite(z_surf) & (x[:, 2] > 0), z_line * z_surf / x[:, 2], np.nan)
        x = d_st * z_line[:, None] + t[li]
        with np.errstate(invalid="ignore"):
            use = np.all(np.isfinite(x), axis=1) & (
                np.linalg.norm(x - pts[li, pi], axis=1) <= SURFACE_MAX_SHIFT_REL * np.linalg.norm(pts[li, pi], axis=1)
            )
        pts[li[use], pi[use]] = x[use]
    return pts, found


@dataclass(frozen=True, eq=False)
class VisNirPoints:
    """A stitched VIS-NIR point set: M points with a spectrum each.

    ``world_m`` (M, 3) float64 world frame; ``spectra`` (M, B) float32 reflectance fraction;
    ``t_ns`` (M,) int64 stamp of the line each point came from; ``line_index`` (M,) int64 index of that line
    in the input; ``pixel_index`` (M,) int64 scanner spatial pixel; ``wavelengths_nm`` (B,) band centres.
    """

    world_m: FloatArray
    spectra: Float32Array
    t_ns: IntArray
    line_index: IntArray
    pixel_index: IntArray
    wavelengths_nm: FloatArray

    def __len__(self) -> int:
        return int(self.world_m.shape[0])

    @classmethod
    def empty(cls, wavelengths_nm: npt.ArrayLike) -> VisNirPoints:
        wl = np.asarray(wavelengths_nm, dtype=np.float64).reshape(-1)
        z = np.zeros(0, dtype=np.int64)
        return cls(np.zeros((0, 3)), np.zeros((0, wl.size), np.float32), z, z.copy(), z.copy(), wl)

    @classmethod
    def concatenate(cls, parts: Sequence[VisNirPoints]) -> VisNirPoints:
        """Stitch per-frame point sets (same bands) into one, in the given order."""
        if not parts:
            raise InputError("VisNirPoints.concatenate: no parts given (use VisNirPoints.empty)")
        wl = parts[0].wavelengths_nm
        for p in parts[1:]:
            if p.wavelengths_nm.shape != wl.shape or not np.allclose(p.wavelengths_nm, wl):
                raise InputError("VisNirPoints.concatenate: parts have different bands")
        return cls(
            np.concatenate([p.world_m for p in parts]),
            np.concatenate([p.spectra for p in parts]),
            np.concatenate([p.t_ns for p in parts]),
            np.concatenate([p.line_index for p in parts]),
            np.concatenate([p.pixel_index for p in parts]),
            wl,
        )


def project_lines(
    line_t_ns: npt.ArrayLike,
    reflectance: npt.ArrayLike,
    stereo_t_ns: int,
    pixel_left_raw_px: npt.ArrayLike | PixelPointIndex,
    points_left_m: npt.ArrayLike | None,
    scanner: VisNirScanner,
    left_camera: CameraModel,
    trajectory: Trajectory,
    vehicle_from_left: npt.ArrayLike,
    *,
    radius_px: float = DEFAULT_RADIUS_PX,
    iterations: int = 2,
    line_index: npt.ArrayLike | None = None,
    surface_radius_px: float = DEFAULT_SURFACE_RADIUS_PX,
) -> VisNirPoints:
    """World points and spectra for the L lines associated with one stereo frame.

    ``line_t_ns`` (L,) int64 line stamps; ``reflectance`` (L, P, B) float reflectance with P =
    ``scanner.n_pixels`` and B = ``len(scanner.wavelengths_nm)``; ``stereo_t_ns`` the stereo frame's stamp;
    the frame's points as ``pixel_left_raw_px`` (N, 2) + ``points_left_m`` (N, 3) (raw left pixels and the
    left optical frame at the stereo stamp), or a prebuilt :class:`PixelPointIndex` with ``points_left_m``
    None. ``trajectory`` holds ``world_from_vehicle`` (stamps outside it hold the end pose);
    ``vehicle_from_left`` (4, 4) the rig mount. ``line_index`` (L,) labels the lines in the output (default
    0..L-1); ``surface_radius_px`` as in :func:`line_points`. Returns a :class:`VisNirPoints` (only scanner
    pixels that found a point).
    """
    t_lines = np.atleast_1d(np.asarray(line_t_ns))
    if t_lines.ndim != 1 or not np.issubdtype(t_lines.dtype, np.integer):
        raise InputError(f"line_t_ns: expected (L,) integer ns stamps, got {t_lines.dtype} {t_lines.shape}")
    refl = np.asarray(reflectance, dtype=np.float32)
    if refl.ndim == 2:
        refl = refl[None]
    n_bands = scanner.wavelengths_nm.size
    if refl.shape != (t_lines.size, scanner.n_pixels, n_bands):
        raise InputError(
            f"reflectance: expected (L, P, B) = ({t_lines.size}, {scanner.n_pixels}, {n_bands}) from "
            f"the line stamps and rig.visnir, got {refl.shape}"
        )
    labels = (
        np.arange(t_lines.size, dtype=np.int64)
        if line_index is None
        else np.asarray(line_index, dtype=np.int64).reshape(-1)
    )
    if labels.size != t_lines.size:
        raise InputError(f"line_index: expected {t_lines.size} labels, got {labels.size}")
    if isinstance(pixel_left_raw_px, PixelPointIndex):
        index = pixel_left_raw_px
    else:
        if points_left_m is None:
            raise InputError("project_lines: points_left_m is required with pixel_left_raw_px")
        index = PixelPointIndex(pixel_left_raw_px, points_left_m)
    vfl = check_transform(vehicle_from_left, "vehicle_from_left")
    motion = left_motion_between(trajectory, vfl, t_lines.astype(np.int64), int(stereo_t_ns))
    pts, found = line_points(
        scanner.line_in_left_px(),
        index,
        left_camera,
        motion,
        radius_px=radius_px,
        iterations=iterations,
        surface_radius_px=surface_radius_px,
    )
    world_from_left = trajectory.interpolate(np.asarray([stereo_t_ns], dtype=np.int64), OutOfRange.CLAMP)[0] @ vfl
    li, pi = np.nonzero(found)
    p = pts[li, pi]
    world = p @ world_from_left[:3, :3].T + world_from_left[:3, 3]
    return VisNirPoints(
        world,
        refl[li, pi],
        t_lines.astype(np.int64)[li],
        labels[li],
        pi.astype(np.int64),
        scanner.wavelengths_nm.copy(),
    )
