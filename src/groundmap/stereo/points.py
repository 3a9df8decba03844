"""Disparity -> 3-D points, and the two point filters: voxel-grid averaging and statistical outlier removal.

Run the voxel grid first: it is O(N) and shrinks a 0.3-2 M point stereo cloud tenfold or more, after which the
k-nearest-neighbour statistical filter takes milliseconds instead of seconds. The per-frame steps run in the
compiled core when it is built (one pass from disparity to every per-point array, an open-addressing voxel hash,
an exact grid k-NN); the numpy / pykdtree paths give the same results and stay as the reference and fallback.
"""

from __future__ import annotations

from enum import StrEnum
from functools import cached_property
from typing import Literal, NamedTuple

import cv2
import numpy as np
import numpy.typing as npt
from pykdtree.kdtree import KDTree
from scipy.spatial import cKDTree

from groundmap import native
from groundmap.errors import InputError
from groundmap.geometry import FloatArray, check_array, invert
from groundmap.native import DEFAULT_THREADS
from groundmap.stereo.rectify import StereoRectification

VoxelMethod = Literal["auto", "native", "numpy"]


class KnnMethod(StrEnum):
    """k-NN implementation of :func:`statistical_outlier_filter` (same result, different speed)."""

    NATIVE = "native"  # the compiled core's exact grid search, ``workers`` threads (pykdtree when not built)
    PYKDTREE = "pykdtree"  # OpenMP threads per OMP_NUM_THREADS
    SCIPY = "scipy"  # cKDTree, ``workers`` threads


class PixelPoints(NamedTuple):
    """Every per-point array of the valid pixels of one disparity image, in row-major pixel order (N points).

    points_left_m (N, 3) float64 raw left optical frame; points_vehicle_m (N, 3) float64 vehicle frame;
    rgb (N, 3) uint8 colour of the rectified left pixel (gray repeated); pixel_left_raw_px (N, 2) float64 (u, v)
    in the raw left image (the rectification maps); pixel_index (N,) int64 flat rectified index ``v * W + u``.
    """

    points_left_m: FloatArray
    points_vehicle_m: FloatArray
    rgb: npt.NDArray[np.uint8]
    pixel_left_raw_px: FloatArray
    pixel_index: npt.NDArray[np.int64]


def _threads(workers: int) -> int:
    return DEFAULT_THREADS if workers < 1 else workers


def pixel_points(
    rect: StereoRectification,
    disparity_px: npt.ArrayLike,
    left_rect: npt.NDArray[np.uint8],
    max_depth_m: float | None,
    vehicle_from_left: FloatArray,
    method: VoxelMethod = "auto",
    workers: int = -1,
) -> PixelPoints:
    """Disparity -> :class:`PixelPoints`: the valid pixels (:func:`pixels_with_depth`'s rule) as points in the
    raw left and vehicle frames, their colour in ``left_rect`` ((H, W, 3) or (H, W) uint8), raw left pixel and
    rectified pixel index.

    ``method``: "native" (one multi-threaded pass over rows in the compiled core, ``workers`` threads, -1 = all
    cores; float32 disparity), "numpy" (the reference) or "auto" (native when built and the disparity is float32).
    Both give the same arrays (positions to float64 rounding: the 3x3 products may be summed in another order).
    """
    d, img = _check_pixel_inputs(rect, disparity_px, left_rect, "pixel_points")
    T = check_array(vehicle_from_left, (4, 4), "pixel_points: vehicle_from_left")
    L = left_from_pixel(rect)
    V = np.hstack([T[:3, :3] @ L, T[:3, 3:]])
    if method == "auto":
        method = "native" if native.available() and d.dtype == np.float32 else "numpy"
    if method == "numpy":
        uvz, idx = pixels_with_depth(rect, d, max_depth_m)
        colour = img.reshape(-1, 1 if img.ndim == 2 else 3)[idx]
        rgb = np.repeat(colour, 3, axis=1) if colour.shape[1] == 1 else colour
        mx, my = rect.maps_left
        raw = np.empty((idx.size, 2))
        raw[:, 0] = mx.reshape(-1)[idx]
        raw[:, 1] = my.reshape(-1)[idx]
        return PixelPoints(apply_transform(L, uvz), apply_transform(V, uvz), np.ascontiguousarray(rgb), raw, idx)
    if method != "native":
        raise InputError(f"pixel_points: method must be 'auto', 'native' or 'numpy', got {method!r}")
    if d.dtype != np.float32:
        raise InputError(f"pixel_points: the native pass takes a float32 disparity, got {d.dtype}")
    mx, my = rect.maps_left
    out = native.core().pixel_points(
        d, *_native_rule(rect, d, max_depth_m), L, V, np.ascontiguousarray(img), mx, my, _threads(workers)
    )
    return PixelPoints(*out)


def _native_rule(
    rect: StereoRectification, d: npt.NDArray[np.floating], max_depth_m: float | None
) -> tuple[float, float, float, float, bool, bool]:
    """The compiled core's arguments for :func:`pixels_with_depth`'s rule: fb, doffs, d_min, max depth, whether
    there is one, and whether numpy compares in float32."""
    fb = rect.focal_px * rect.baseline_m
    d_min = fb / max_depth_m - rect.doffs_px if max_depth_m is not None else -rect.doffs_px
    # numpy compares a float32 image with a Python float in float32, with a numpy float64 in float64: the same here
    f32 = bool(np.result_type(d.dtype, d_min) == np.float32)
    depth = float(max_depth_m) if max_depth_m is not None else 0.0
    return float(fb), float(rect.doffs_px), float(d_min), depth, max_depth_m is not None, f32


def _check_pixel_inputs(
    rect: StereoRectification, disparity_px: npt.ArrayLike, left_rect: npt.NDArray[np.uint8], name: str
) -> tuple[npt.NDArray[np.floating], npt.NDArray[np.uint8]]:
    w, h = rect.size_px
    d = np.asarray(disparity_px)
    if d.shape != (h, w):
        raise InputError(f"disparity image has shape {d.shape}, the rectification expects ({h}, {w})")
    img = np.asarray(left_rect)
    if img.dtype != np.uint8 or img.shape[:2] != (h, w) or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise InputError(f"{name}: left_rect must be ({h}, {w}[, 3]) uint8, got {img.shape} {img.dtype}")
    return d, np.ascontiguousarray(img)


def disparity_voxel_grid(
    rect: StereoRectification,
    disparity_px: npt.NDArray[np.float32],
    left_rect: npt.NDArray[np.uint8],
    max_depth_m: float | None,
    vehicle_from_left: FloatArray,
    voxel_m: float,
    workers: int = -1,
) -> tuple[FloatArray, npt.NDArray[np.float32], npt.NDArray[np.int64], int]:
    """:func:`voxel_grid` of :func:`pixel_points`' vehicle-frame points and colours, straight from the disparity
    image in one compiled pass (``workers`` threads, -1 = all cores) that never writes a point per pixel.

    The same points, sums and voxel order as ``voxel_grid(pixel_points(...).points_vehicle_m, .rgb, voxel_m)``
    with the native kernels, so the same bits. Needs the compiled core and a float32 disparity.
    Returns (M, 3) float64 mean positions (vehicle frame), (M, 3) float32 mean RGB, (M,) int64 points per voxel
    and the number of valid pixels.
    """
    d, img = _check_pixel_inputs(rect, disparity_px, left_rect, "disparity_voxel_grid")
    if d.dtype != np.float32:
        raise InputError(f"disparity_voxel_grid: takes a float32 disparity, got {d.dtype}")
    if not (np.isfinite(voxel_m) and voxel_m > 0):
        raise InputError(f"disparity_voxel_grid: voxel_m must be > 0, got {voxel_m}")
    T = check_array(vehicle_from_left, (4, 4), "disparity_voxel_grid: vehicle_from_left")
    L = left_from_pixel(rect)
    V = np.ascontiguousarray(np.hstack([T[:3, :3] @ L, T[:3, 3:]]))
    xyz, rgb, count, n = native.core().disparity_voxel_grid(
        d, *_native_rule(rect, d, max_depth_m), V, img, float(voxel_m), _threads(workers)
    )
    return xyz, rgb, count, int(n)


class PixelArrays:
    """The :class:`PixelPoints` arrays of one disparity image, each computed on first use (and kept).

    The per-pixel arrays cost ~75 bytes a valid pixel (~140 MB at 1600x1200): a consumer asks only for the ones it
    needs (VIS-NIR fusion: ``pixel_left_raw_px`` and ``points_left_m``) and the frame's cloud comes from
    :func:`disparity_voxel_grid` without any of them. With the compiled core and a float32 disparity the valid
    pixels are found once and each array is filled alone (the same values as :func:`pixel_points`); otherwise
    the first use computes all of them with :func:`pixel_points`.
    """

    def __init__(
        self,
        rect: StereoRectification,
        disparity_px: npt.ArrayLike,
        left_rect: npt.NDArray[np.uint8],
        max_depth_m: float | None,
        vehicle_from_left: FloatArray,
        method: VoxelMethod = "auto",
        workers: int = -1,
    ) -> None:
        d, img = _check_pixel_inputs(rect, disparity_px, left_rect, "pixel_points")
        T = check_array(vehicle_from_left, (4, 4), "pixel_points: vehicle_from_left")
        if method == "auto":
            method = "native" if native.available() and d.dtype == np.float32 else "numpy"
        if method not in ("native", "numpy"):
            raise InputError(f"pixel_points: method must be 'auto', 'native' or 'numpy', got {method!r}")
        if method == "native" and d.dtype != np.float32:
            raise InputError(f"pixel_points: the native pass takes a float32 disparity, got {d.dtype}")
        self.native = method == "native"
        self._rect, self._d, self._img, self._T = rect, d, img, T
        self._max_depth_m, self._workers = max_depth_m, workers

    @classmethod
    def empty(cls, rect: StereoRectification, left_rect: npt.NDArray[np.uint8]) -> PixelArrays:
        """No valid pixel (an all-NaN disparity)."""
        w, h = rect.size_px
        return cls(rect, np.full((h, w), np.nan, np.float32), left_rect, None, np.eye(4), "numpy")

    @cached_property
    def _all(self) -> PixelPoints:
        return pixel_points(self._rect, self._d, self._img, self._max_depth_m, self._T, "numpy", self._workers)

    @cached_property
    def _valid(self) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64]]:
        keep, row_start = native.core().pixel_valid(
            self._d, *_native_rule(self._rect, self._d, self._max_depth_m), _threads(self._workers)
        )
        return keep, row_start

    def _fill(self, which: str) -> npt.NDArray[np.generic]:
        keep, row_start = self._valid
        L = left_from_pixel(self._rect)
        V = np.hstack([self._T[:3, :3] @ L, self._T[:3, 3:]])
        mx, my = self._rect.maps_left
        fb, doffs = self._rect.focal_px * self._rect.baseline_m, self._rect.doffs_px
        out: npt.NDArray[np.generic] = native.core().pixel_fill(
            which, self._d, fb, doffs, keep, row_start, L, V, self._img, mx, my, _threads(self._workers)
        )
        return out

    def in_raw_rows(self, v_min_px: float, v_max_px: float) -> tuple[FloatArray, FloatArray]:
        """``pixel_left_raw_px`` and ``points_left_m`` of only the points whose raw left row ``v`` is in
        [v_min_px, v_max_px] (in point order): what :class:`groundmap.fusion.visnir.PixelPointIndex` keeps with
        ``rows_px=(v_min_px, v_max_px)``, without the full per-pixel arrays (a scan line's band is a few % of them).
        """
        if not self.native or "pixel_left_raw_px" in self.__dict__:  # computed already: select from it
            raw, pts = self.pixel_left_raw_px, self.points_left_m
            with np.errstate(invalid="ignore"):
                band = np.flatnonzero((raw[:, 1] >= v_min_px) & (raw[:, 1] <= v_max_px))
            return np.take(raw, band, axis=0), np.take(pts, band, axis=0)
        mx, my = self._rect.maps_left
        fb, doffs = self._rect.focal_px * self._rect.baseline_m, self._rect.doffs_px
        raw, pts = native.core().pixel_band(
            self._d,
            fb,
            doffs,
            self._valid[0],
            left_from_pixel(self._rect),
            mx,
            my,
            float(v_min_px),
            float(v_max_px),
            _threads(self._workers),
        )
        return raw, pts

    @property
    def n_points(self) -> int:
        """Valid pixels (N)."""
        return int(self._valid[1][-1]) if self.native else int(self._all.pixel_index.size)

    @cached_property
    def points_left_m(self) -> FloatArray:
        """(N, 3) float64, raw left optical frame."""
        return self._fill("points_left") if self.native else self._all.points_left_m  # type: ignore[return-value]

    @cached_property
    def points_vehicle_m(self) -> FloatArray:
        """(N, 3) float64, vehicle frame."""
        return self._fill("points_vehicle") if self.native else self._all.points_vehicle_m  # type: ignore[return-value]

    @cached_property
    def rgb(self) -> npt.NDArray[np.uint8]:
        """(N, 3) uint8 colour of each point's rectified left pixel (gray repeated)."""
        return self._fill("rgb") if self.native else self._all.rgb  # type: ignore[return-value]

    @cached_property
    def pixel_left_raw_px(self) -> FloatArray:
        """(N, 2) float64 (u, v) in the raw left image."""
        return self._fill("pixel_raw") if self.native else self._all.pixel_left_raw_px  # type: ignore[return-value]

    @cached_property
    def pixel_index(self) -> npt.NDArray[np.int64]:
        """(N,) int64 flat rectified index ``v * W + u``."""
        return self._fill("pixel_index") if self.native else self._all.pixel_index  # type: ignore[return-value]


def disparity_to_points(
    rect: StereoRectification, disparity_px: npt.ArrayLike, max_depth_m: float | None = None
) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """Triangulate every valid pixel of a rectified-left disparity image.

    disparity_px: (H, W) float, NaN = invalid, ``x_right = x_left - d``. max_depth_m: drop points whose depth
    along the rectified optical axis is larger (None = keep all).
    Returns ``points_left_m`` (N, 3) float64 in the raw left optical frame (x right, y down, z forward) and
    ``pixel_index`` (N,) int64 flat indices ``v * W + u`` of the rectified pixels they come from.
    """
    uvz, idx = pixels_with_depth(rect, disparity_px, max_depth_m)
    return apply_transform(left_from_pixel(rect), uvz), idx


def left_from_pixel(rect: StereoRectification) -> FloatArray:
    """3x3 float64: (u z, v z, z) of a rectified left pixel at depth z -> point in the raw left optical frame."""
    return np.asarray(invert(rect.rect_from_left)[:3, :3] @ np.linalg.inv(rect.K_rect), dtype=np.float64)


def pixels_with_depth(
    rect: StereoRectification, disparity_px: npt.ArrayLike, max_depth_m: float | None
) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """(N, 3) float64 ``(u z, v z, z)`` of the valid pixels and their (N,) int64 flat indices.

    Validity is decided on the disparity itself (``d + doffs`` above the disparity of ``max_depth_m``, or above 0),
    so only the valid pixels are converted to float64.
    """
    w, h = rect.size_px
    d = np.asarray(disparity_px)
    if d.shape != (h, w):
        raise InputError(f"disparity image has shape {d.shape}, the rectification expects ({h}, {w})")
    fb = rect.focal_px * rect.baseline_m
    d_min = fb / max_depth_m - rect.doffs_px if max_depth_m is not None else -rect.doffs_px
    flat = d.reshape(-1)
    with np.errstate(invalid="ignore"):
        ok = (flat >= d_min) if max_depth_m is not None else (flat > d_min)  # NaN compares False
    idx = np.flatnonzero(ok).astype(np.int64)
    z = fb / (flat[idx].astype(np.float64) + rect.doffs_px)
    if max_depth_m is not None:  # float32 rounding at the limit: the depth itself decides
        keep = z <= max_depth_m
        if not keep.all():
            idx, z = idx[keep], z[keep]
    vi, ui = np.divmod(idx, w)
    # a pixel (u, v, 1) scaled by its depth, through K^-1 and into the raw left frame: one 3x3 per point
    uvz = np.empty((idx.size, 3))
    uvz[:, 2] = z
    uvz[:, 0] = ui * z
    uvz[:, 1] = vi * z
    return uvz, idx


def apply_transform(M: FloatArray, points: FloatArray) -> FloatArray:
    """(N, 3) float64 points through a 3x3 matrix, a 3x4 affine map or the top 3x4 of a 4x4 transform.

    cv2.transform (SIMD, threaded): several times faster than ``points @ M.T`` on millions of points.
    """
    A = M[:3, :4] if M.shape in ((4, 4), (3, 4)) else M[:3, :3]
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 1, 3)
    if p.shape[0] == 0:  # cv2.transform returns a 1-element array for no points
        return np.zeros((0, 3))
    return np.asarray(cv2.transform(p, np.ascontiguousarray(A)), dtype=np.float64).reshape(-1, 3)


def statistical_outlier_filter(
    points: npt.ArrayLike,
    k: int = 8,
    std_ratio: float = 2.0,
    knn: KnnMethod | str = KnnMethod.NATIVE,
    workers: int = 1,
) -> npt.NDArray[np.bool_]:
    """Keep mask (N,) bool of the points whose mean distance to their ``k`` nearest neighbours is at most
    ``mean + std_ratio * std`` of that distance over the cloud (PCL's StatisticalOutlierRemoval).

    points: (N, 3) float, any frame and unit. Clouds of at most ``k`` points are kept whole.
    ``knn``: "native" (default: the compiled core's exact grid search, ``workers`` threads, -1 = all cores;
    pykdtree when the core is not built), "pykdtree" (OpenMP threads per OMP_NUM_THREADS) or "scipy" (cKDTree,
    ``workers`` threads): all exact, the same distances and so the same mask.
    """
    p = check_array(points, (None, 3), "statistical_outlier_filter: points")
    n = p.shape[0]
    if k < 1:
        raise InputError(f"statistical_outlier_filter: k must be >= 1, got {k}")
    if not std_ratio > 0:
        raise InputError(f"statistical_outlier_filter: std_ratio must be > 0, got {std_ratio}")
    if not np.all(np.isfinite(p)):
        raise InputError("statistical_outlier_filter: points contain NaN or inf; drop them first")
    if n <= k:
        return np.ones(n, dtype=bool)
    p = np.ascontiguousarray(p, dtype=np.float64)
    if knn == "native" and not native.available():
        knn = KnnMethod.PYKDTREE
    if knn == "native":
        mean_d = native.core().knn_distances(p, k, _threads(workers)).mean(axis=1)
        return np.asarray(mean_d <= mean_d.mean() + std_ratio * mean_d.std(), dtype=bool)
    if knn == "pykdtree":
        dist, _ = KDTree(p).query(p, k=k + 1)
    elif knn == "scipy":
        dist, _ = cKDTree(p, balanced_tree=False, compact_nodes=False).query(p, k=k + 1, workers=workers)
    else:
        raise InputError(f"statistical_outlier_filter: knn must be 'native', 'pykdtree' or 'scipy', got {knn!r}")
    mean_d = dist[:, 1:].mean(axis=1)  # column 0 is the point itself
    return np.asarray(mean_d <= mean_d.mean() + std_ratio * mean_d.std(), dtype=bool)


def voxel_grid(
    points: npt.ArrayLike,
    attrs: npt.ArrayLike | None,
    voxel_m: float,
    method: VoxelMethod = "auto",
    workers: int = -1,
) -> tuple[FloatArray, npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """Average positions and every attribute over the points of each cubic voxel of edge ``voxel_m``.

    points: (N, 3) positions in m (any frame; the grid is aligned to its axes, voxel edges at multiples of
    ``voxel_m``); attrs: (N, K) or (N,) per-point values (e.g. RGB), NaN = missing, left out of that mean.
    Returns (M, 3) float64 mean positions, (M, K) float32 mean attributes and (M,) int64 point counts.
    ``method``: "native" (the compiled core's O(N) open-addressing hash, ``workers`` threads, -1 = all cores, over
    fixed blocks of points so the thread count never changes a bit; voxels in order of first point; uint8
    attributes are read as they are), "numpy" (sort based; voxels in key order) or "auto" (native when built).
    """
    p = check_array(points, (None, 3), "voxel_grid: points")
    u8 = attrs is not None and np.asarray(attrs).dtype == np.uint8
    a = (
        np.zeros((p.shape[0], 0), np.float32)
        if attrs is None
        else np.asarray(attrs, dtype=np.uint8 if u8 else np.float32)
    )
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] != p.shape[0]:
        raise InputError(f"voxel_grid: attrs must have shape (N, K) with N = {p.shape[0]}, got {a.shape}")
    if not (np.isfinite(voxel_m) and voxel_m > 0):
        raise InputError(f"voxel_grid: voxel_m must be > 0, got {voxel_m}")
    if not np.all(np.isfinite(p)):
        raise InputError("voxel_grid: points contain NaN or inf; drop them first")
    if method == "auto":
        method = "native" if native.available() else "numpy"
    if method == "native":
        kernel = native.core().voxel_grid_u8 if u8 else native.core().voxel_grid_f32
        xyz, mean_a, count = kernel(np.ascontiguousarray(p, dtype=np.float64), a, float(voxel_m), _threads(workers))
        return xyz, mean_a, count
    if method != "numpy":
        raise InputError(f"voxel_grid: method must be 'auto', 'native' or 'numpy', got {method!r}")
    if p.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, a.shape[1]), np.float32), np.zeros(0, np.int64)
    ijk = np.floor(p / voxel_m).astype(np.int64)
    ijk -= ijk.min(axis=0)
    span = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]
    _, inverse, count = np.unique(key, return_inverse=True, return_counts=True)
    m = count.size
    xyz = np.stack([np.bincount(inverse, weights=p[:, j], minlength=m) for j in range(3)], axis=1) / count[:, None]
    out = np.empty((m, a.shape[1]), np.float32)
    for j in range(a.shape[1]):
        col = a[:, j].astype(np.float64)
        finite = np.isfinite(col)
        s = np.bincount(inverse, weights=np.where(finite, col, 0.0), minlength=m)
        n = np.bincount(inverse, weights=finite.astype(np.float64), minlength=m)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[:, j] = np.where(n > 0, s / n, np.nan)
    return xyz, out, count.astype(np.int64)
