"""Disparity -> 3-D points, and the two point filters: voxel-grid averaging and statistical outlier removal.

Run the voxel grid first: it is O(N) and shrinks a 0.3-2 M point stereo cloud tenfold or more, after which the
k-nearest-neighbour statistical filter (O(N log N) with a large constant) takes tens of milliseconds instead
of seconds. The k-NN query is pykdtree's (same distances as scipy's cKDTree, about 1.4x less CPU here).
"""

from __future__ import annotations

from enum import StrEnum
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt
from pykdtree.kdtree import KDTree
from scipy.spatial import cKDTree

from groundmap import native
from groundmap.errors import InputError
from groundmap.geometry import FloatArray, check_array, invert
from groundmap.stereo.rectify import StereoRectification

VoxelMethod = Literal["auto", "native", "numpy"]


class KnnMethod(StrEnum):
    """k-NN implementation of :func:`statistical_outlier_filter` (same result, different speed)."""

    PYKDTREE = "pykdtree"  # OpenMP threads per OMP_NUM_THREADS
    SCIPY = "scipy"  # cKDTree, ``workers`` threads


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
    return np.asarray(cv2.transform(p, np.ascontiguousarray(A)), dtype=np.float64).reshape(-1, 3)


def statistical_outlier_filter(
    points: npt.ArrayLike,
    k: int = 8,
    std_ratio: float = 2.0,
    knn: KnnMethod | str = KnnMethod.PYKDTREE,
    workers: int = 1,
) -> npt.NDArray[np.bool_]:
    """Keep mask (N,) bool of the points whose mean distance to their ``k`` nearest neighbours is at most
    ``mean + std_ratio * std`` of that distance over the cloud (PCL's StatisticalOutlierRemoval).

    points: (N, 3) float, any frame and unit. Clouds of at most ``k`` points are kept whole.
    ``knn``: "pykdtree" (default; OpenMP threads per OMP_NUM_THREADS) or "scipy" (cKDTree, ``workers``
    threads, -1 = all cores): both exact, the same distances; pykdtree takes about 0.7x the CPU time.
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
    if knn == "pykdtree":
        dist, _ = KDTree(p).query(p, k=k + 1)
    elif knn == "scipy":
        dist, _ = cKDTree(p, balanced_tree=False, compact_nodes=False).query(p, k=k + 1, workers=workers)
    else:
        raise InputError(f"statistical_outlier_filter: knn must be 'pykdtree' or 'scipy', got {knn!r}")
    mean_d = dist[:, 1:].mean(axis=1)  # column 0 is the point itself
    return np.asarray(mean_d <= mean_d.mean() + std_ratio * mean_d.std(), dtype=bool)


def voxel_grid(
    points: npt.ArrayLike, attrs: npt.ArrayLike | None, voxel_m: float, method: VoxelMethod = "auto"
) -> tuple[FloatArray, npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """Average positions and every attribute over the points of each cubic voxel of edge ``voxel_m``.

    points: (N, 3) positions in m (any frame; the grid is aligned to its axes, voxel edges at multiples of
    ``voxel_m``); attrs: (N, K) or (N,) per-point values (e.g. RGB), NaN = missing, left out of that mean.
    Returns (M, 3) float64 mean positions, (M, K) float32 mean attributes and (M,) int64 point counts.
    ``method``: "native" (the C++ O(N) hash kernel; voxels in order of first point), "numpy" (sort based;
    voxels in key order) or "auto" (native when built).
    """
    p = check_array(points, (None, 3), "voxel_grid: points")
    a = np.zeros((p.shape[0], 0), np.float32) if attrs is None else np.asarray(attrs, dtype=np.float32)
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
        return native.voxel_average(p, a, voxel_m)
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
