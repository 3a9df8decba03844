"""Feature detection with bucketing and pyramidal KLT matching, on rectified gray images.

Everything here is vectorised over features: a detector that keeps the strongest Shi-Tomasi corner of every
image bucket (so the whole image contributes, not only the most textured patch of ground) against thresholds
relative to the image and to each region (so dark frames still give features), optionally only in buckets not
already held by a carried track, and thin wrappers
over ``cv2.calcOpticalFlowPyrLK`` that take and return (N, 2) float32 pixel arrays plus a validity mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from groundmap import native

Float32Array = npt.NDArray[np.float32]
BoolArray = npt.NDArray[np.bool_]
GrayImage = npt.NDArray[np.uint8]


@dataclass(frozen=True, eq=False)
class Pyramid:
    """An image with the KLT window and pyramid depth used on it.

    (OpenCV's Python binding does not take prebuilt pyramids in ``calcOpticalFlowPyrLK``, so the pyramid
    itself is rebuilt inside each call; it costs far less than the tracking.)
    """

    image: GrayImage
    window_px: int
    max_level: int

    @classmethod
    def build(cls, gray: GrayImage, window_px: int, max_level: int) -> Pyramid:
        return cls(gray, window_px, max_level)


def detect_scored(
    gray: GrayImage,
    bucket_px: int,
    border_px: int,
    min_eigen: float,
    quality: float,
    level: int = 0,
    *,
    local_quality: float = 0.0,
    region_buckets: int = 8,
    occupied: BoolArray | None = None,
) -> tuple[Float32Array, Float32Array]:
    """The strongest Shi-Tomasi corner of every ``bucket_px`` square bucket, and its strength.

    A bucket's corner is kept when its minimum eigenvalue exceeds ``min_eigen`` (an absolute floor: rejects blank
    and uniform images, whose score is 0), ``quality`` times the image's strongest corner, and ``local_quality``
    times the strongest corner within ``region_buckets`` buckets of it (a max filter over the bucket grid). The
    two relative tests scale with exposure and contrast, so a dark or low-contrast frame (score ~ contrast^2: at
    10 % exposure the scores are 100x lower) still gives features, and a dark region beside a bright one (a shadow
    under a car, a facade against the sky) is judged against its own neighbourhood, not the image's brightest
    corner. ``occupied`` (bucket rows, bucket columns) bool: buckets that already hold a feature (carried tracks)
    get none. Returns (N, 2) float32 (u, v) pixels (integer positions, refined by KLT later), at most one per
    bucket, ``border_px`` away from the edges, and (N,) float32 strengths: the score over the median of the kept
    buckets' scores (contrast-normalised, comparable between frames).

    ``level`` > 0: the score is computed on that level of the image's Gaussian pyramid (``cv2.pyrDown``, whose
    pixel ``j`` is centred on full-resolution pixel ``2 j``) with buckets and border ``2**level`` times smaller, and
    the corners are returned in full-resolution pixels (multiples of ``2**level``). The same number of features,
    spread the same way, for a quarter of the cost per level; KLT then works on the full-resolution images.
    """
    if level > 0:
        small = gray
        for _ in range(level):
            small = np.asarray(cv2.pyrDown(small), dtype=np.uint8)
        s = 1 << level
        pts, strength = detect_scored(
            small,
            max(bucket_px // s, 1),
            max(border_px // s, 1),
            min_eigen,
            quality,
            local_quality=local_quality,
            region_buckets=region_buckets,
            occupied=occupied,
        )
        return pts * np.float32(s), strength
    h, w = gray.shape
    score = cv2.cornerMinEigenVal(gray, blockSize=5, ksize=3)
    if border_px > 0:
        score[:border_px] = 0.0
        score[-border_px:] = 0.0
        score[:, :border_px] = 0.0
        score[:, -border_px:] = 0.0
    nb_r, nb_c = h // bucket_px, w // bucket_px
    if nb_r == 0 or nb_c == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    tiles = score[: nb_r * bucket_px, : nb_c * bucket_px].reshape(nb_r, bucket_px, nb_c, bucket_px)
    blocks = tiles.transpose(0, 2, 1, 3).reshape(nb_r, nb_c, bucket_px * bucket_px)
    arg = np.argmax(blocks, axis=2)
    best = np.take_along_axis(blocks, arg[..., None], axis=2)[..., 0]
    peak = float(score.max())
    keep = (best > min_eigen) & (best > quality * peak)
    if local_quality > 0:
        k = 2 * max(region_buckets, 1) + 1
        local_peak = cv2.dilate(np.ascontiguousarray(best, dtype=np.float32), np.ones((k, k), np.uint8))
        keep &= best > local_quality * local_peak
    if occupied is not None:
        # the caller's grid is the full-resolution one; a pyramid level's may have one more row / column
        r, c = min(nb_r, occupied.shape[0]), min(nb_c, occupied.shape[1])
        keep[:r, :c] &= ~occupied[:r, :c]
    rows, cols = np.nonzero(keep)
    a = arg[rows, cols]
    v = rows * bucket_px + a // bucket_px
    u = cols * bucket_px + a % bucket_px
    b = best[rows, cols]
    strength = (b / max(float(np.median(b)), 1e-30)).astype(np.float32) if b.size else np.zeros(0, np.float32)
    return np.stack([u, v], axis=1).astype(np.float32), strength


_KLT_ITERATIONS = 20
_KLT_EPS_PX = 0.005
_KLT_MIN_EIG = 1e-4  # OpenCV's default minEigThreshold


def _klt_opencv(
    src: Pyramid, dst: Pyramid, pts: Float32Array, guess: Float32Array | None, level: int
) -> tuple[Float32Array, npt.NDArray[np.uint8]] | None:
    p0 = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 1, 2)
    flags = 0
    p1: Float32Array = p0.copy()
    if guess is not None:
        p1 = np.ascontiguousarray(guess, dtype=np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, _KLT_ITERATIONS, _KLT_EPS_PX)
    out, status, _ = cv2.calcOpticalFlowPyrLK(
        src.image,
        dst.image,
        p0,
        p1,
        winSize=(src.window_px, src.window_px),
        maxLevel=level,
        criteria=criteria,
        flags=flags,
    )
    if out is None:
        return None
    return out.reshape(-1, 2).astype(np.float32), status.reshape(-1).astype(np.uint8)


def _klt_native(
    src: Pyramid, dst: Pyramid, pts: Float32Array, guess: Float32Array
) -> tuple[Float32Array, npt.NDArray[np.uint8]] | None:
    """One-level KLT in the compiled core (OpenCV's algorithm without its whole-image work per call); the points
    whose source window reaches the image border (status 2) are tracked by OpenCV, as before."""
    p0 = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 2)
    p1 = np.ascontiguousarray(guess, dtype=np.float32).reshape(-1, 2)
    q, status = native.core().klt_level0(
        np.ascontiguousarray(src.image),
        np.ascontiguousarray(dst.image),
        p0,
        p1,
        src.window_px,
        _KLT_ITERATIONS,
        _KLT_EPS_PX,
        _KLT_MIN_EIG,
        native.DEFAULT_THREADS,
    )
    edge = np.flatnonzero(status == 2)
    if edge.size:
        rest = _klt_opencv(src, dst, p0[edge], p1[edge], 0)
        if rest is None:
            status[edge] = 0
        else:
            q[edge], status[edge] = rest
    return np.asarray(q, dtype=np.float32), np.asarray(status, dtype=np.uint8)


def klt(
    src: Pyramid,
    dst: Pyramid,
    pts: Float32Array,
    guess: Float32Array | None = None,
    max_level: int | None = None,
    use_native: bool = False,
) -> tuple[Float32Array, BoolArray]:
    """Track (N, 2) float32 pixels from ``src`` to ``dst``; ``guess`` (N, 2) seeds the search.

    Returns the tracked (N, 2) float32 pixels and a mask of points KLT converged on, whose whole window lies
    inside ``dst``. ``use_native``: one-level tracking (``max_level`` 0, with a guess) in the compiled core
    (native/src/odometry_kernels.cpp) when it is built.
    """
    n = pts.shape[0]
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    level = src.max_level if max_level is None else min(max_level, src.max_level, dst.max_level)
    if use_native and level == 0 and guess is not None and native.available() and src.image.shape == dst.image.shape:
        res = _klt_native(src, dst, pts, guess)
    else:
        res = _klt_opencv(src, dst, pts, guess, level)
    if res is None:
        return np.zeros((n, 2), np.float32), np.zeros(n, bool)
    q, status = res
    h, w = dst.image.shape[:2]
    ok = (status == 1) & np.all(np.isfinite(q), axis=1)
    # a window hanging over the image edge biases KLT towards the edge: keep whole windows only
    m = src.window_px // 2 + 1
    ok &= (q[:, 0] >= m) & (q[:, 0] <= w - 1 - m) & (q[:, 1] >= m) & (q[:, 1] <= h - 1 - m)
    return q, ok


def klt_where(
    src: Pyramid,
    dst: Pyramid,
    pts: Float32Array,
    guess: Float32Array,
    max_level: int | None,
    where: BoolArray,
    use_native: bool = False,
) -> tuple[Float32Array, BoolArray]:
    """:func:`klt` of the points where ``where`` holds only; the others come back as their ``guess`` and not ok.

    Exact: OpenCV tracks every point on its own (its pyramids and derivatives do not depend on the points), so a
    point's result is the same tracked alone or among others. Used where a point already failed another test
    (the other image's track, the same-row test) and tracking it could not make it pass (issue 18: at 1600x1200
    13-25 % of the temporal tracks fail the left track, and the back checks ran on every point).
    """
    q = np.array(guess, dtype=np.float32, copy=True).reshape(-1, 2)
    ok = np.zeros(q.shape[0], bool)
    idx = np.flatnonzero(where)
    if idx.size:
        q[idx], ok[idx] = klt(src, dst, pts[idx], guess[idx], max_level, use_native)
    return q, ok
