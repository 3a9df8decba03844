"""Disparity backends behind one small interface, chosen by name from an explicit registry.

Every backend takes a rectified pair (uint8, (H, W) gray or (H, W, 3) RGB) and a per-row search range
(:class:`~groundmap.stereo.band.DisparitySearch`) and returns the left image's sub-pixel disparity as float32
(H, W) in px, NaN where invalid, such that ``x_right = x_left - d``. OpenCV's StereoSGBM is the reference
backend; a native backend registers itself under its own name with :func:`register_backend`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.errors import ConfigError, InputError
from groundmap.stereo.band import DisparitySearch
from groundmap.stereo.config import SgbmMode, StereoConfig

DisparityImage = npt.NDArray[np.float32]


@runtime_checkable
class DisparityBackend(Protocol):
    """A stereo matcher. A result must not depend on earlier frames (caches of per-search plans and diagnostics
    of the last call are fine)."""

    name: str

    def compute(
        self, left_rect: npt.NDArray[np.uint8], right_rect: npt.NDArray[np.uint8], search: DisparitySearch
    ) -> DisparityImage:
        """Rectified pair -> (H, W) float32 disparity in px (NaN = invalid) of the left image."""
        ...


BackendFactory = Callable[[StereoConfig], DisparityBackend]
BACKENDS: dict[str, BackendFactory] = {}


def register_backend(name: str, factory: BackendFactory) -> None:
    """Make ``factory(config)`` available as ``StereoConfig(backend=name)``."""
    BACKENDS[name] = factory


def make_backend(config: StereoConfig) -> DisparityBackend:
    try:
        factory = BACKENDS[config.backend]
    except KeyError as err:
        raise ConfigError(f"stereo.backend: unknown backend {config.backend!r} (known: {sorted(BACKENDS)})") from err
    return factory(config)


_CV_MODES = {
    SgbmMode.SGBM: cv2.STEREO_SGBM_MODE_SGBM,
    SgbmMode.HH: cv2.STEREO_SGBM_MODE_HH,
    SgbmMode.THREE_WAY: cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    SgbmMode.HH4: cv2.STEREO_SGBM_MODE_HH4,
}


class OpenCvSgbm:
    """OpenCV StereoSGBM (Hirschmuller's SGM with a Birchfield-Tomasi block cost), 1/16 px sub-pixel.

    A per-row band is matched in horizontal strips: consecutive rows share one OpenCV call whose range covers
    their bands, with ``band_overlap_rows`` of context above and below; the strips are chosen to minimise the
    total matching work (:meth:`_plan`). A strip whose winners pile up at the
    edge of its range (an obstacle taller than the band allows) is matched again over the full range.
    """

    name = "opencv-sgbm"

    def __init__(self, config: StereoConfig) -> None:
        self.config = config
        self.strips_rematched = 0  # strips widened to the full range in the last compute()
        self._plan_cache: tuple[tuple[int, bytes, bytes], list[tuple[int, int, int, int]]] | None = None

    def _matcher(self, channels: int, min_disp: int, num_disp: int) -> Any:
        c = self.config
        area = channels * c.block_size_px**2
        return cv2.StereoSGBM.create(
            minDisparity=int(min_disp),
            numDisparities=int(num_disp),
            blockSize=c.block_size_px,
            P1=round(c.p1 * area),
            P2=round(c.p2 * area),
            disp12MaxDiff=c.disp12_max_diff_px,
            preFilterCap=c.prefilter_cap,
            uniquenessRatio=c.uniqueness_ratio_pct,
            speckleWindowSize=c.speckle_window_px,
            speckleRange=c.speckle_range_px,
            mode=_CV_MODES[SgbmMode(c.mode)],
        )

    def _match(
        self, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8], min_disp: int, num_disp: int
    ) -> DisparityImage:
        channels = 1 if left.ndim == 2 else left.shape[2]
        pad = max(0, min_disp + num_disp) if self.config.pad_left else 0
        a: npt.NDArray[Any] = left
        b: npt.NDArray[Any] = right
        if pad:
            a = cv2.copyMakeBorder(a, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
            b = cv2.copyMakeBorder(b, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        raw = np.asarray(self._matcher(channels, min_disp, num_disp).compute(a, b))[:, pad:]
        d: DisparityImage = raw.astype(np.float32) * np.float32(1.0 / 16.0)
        d[raw < min_disp * 16] = np.nan
        if pad:  # a match left of the right image's first column came from the padding
            d[np.arange(d.shape[1], dtype=np.float32)[None, :] - d < 0] = np.nan
        return d

    def _plan(self, search: DisparitySearch, h: int) -> list[tuple[int, int, int, int]]:
        """Split the rows into OpenCV calls ``(row0, row1, min_disp, num_disp)`` of least total work.

        Work of a call = (rows + context rows) * num_disp + a fixed overhead; strip boundaries fall on multiples
        of ``band_strip_rows`` and are chosen by dynamic programming. Cached per search.
        """
        key = (h, search.lo_px.tobytes(), search.hi_px.tobytes())
        if self._plan_cache is not None and self._plan_cache[0] == key:
            return self._plan_cache[1]
        c = self.config
        full_lo, full_n = c.min_disparity_px, c.num_disparities
        q = c.band_strip_rows
        bounds = [*range(0, h, q), h]
        n = len(bounds) - 1
        lo_rows = np.where(search.active_rows, search.lo_px, np.iinfo(np.int32).max)
        hi_rows = np.where(search.active_rows, search.hi_px, np.iinfo(np.int32).min)
        best = [0.0] + [np.inf] * n
        choice: list[tuple[int, int, int]] = [(0, 0, 0)] * (n + 1)  # (previous boundary, lo, num); num 0 = skip
        overhead = 16.0 * 16.0
        for j in range(1, n + 1):
            for i in range(j - 1, -1, -1):
                r0, r1 = bounds[i], bounds[j]
                lo, hi = int(lo_rows[r0:r1].min()), int(hi_rows[r0:r1].max())
                if hi < lo:
                    cost, lo, num = 0.0, 0, 0
                else:
                    num = int(-(-(hi - lo + 1) // 16) * 16)
                    lo = max(full_lo, min(lo, full_lo + full_n - num))
                    ctx = min(r0, c.band_overlap_rows) + min(h - r1, c.band_overlap_rows)
                    cost = (r1 - r0 + ctx) * num + overhead
                if best[i] + cost < best[j]:
                    best[j] = best[i] + cost
                    choice[j] = (i, lo, num)
        calls: list[tuple[int, int, int, int]] = []
        j = n
        while j > 0:
            i, lo, num = choice[j]
            if num:
                calls.append((bounds[i], bounds[j], lo, num))
            j = i
        calls.reverse()
        self._plan_cache = (key, calls)
        return calls

    def compute(
        self, left_rect: npt.NDArray[np.uint8], right_rect: npt.NDArray[np.uint8], search: DisparitySearch
    ) -> DisparityImage:
        c = self.config
        h = left_rect.shape[0]
        if left_rect.shape != right_rect.shape or search.lo_px.shape != (h,) or search.hi_px.shape != (h,):
            raise InputError(
                f"opencv-sgbm: images {left_rect.shape} / {right_rect.shape} and a search for "
                f"{search.lo_px.shape[0]} rows do not match"
            )
        out = np.full(left_rect.shape[:2], np.nan, np.float32)
        self.strips_rematched = 0
        full_lo, full_n = c.min_disparity_px, c.num_disparities
        calls = self._plan(search, h)
        for r0, r1, lo, num in calls:
            a0, a1 = max(0, r0 - c.band_overlap_rows), min(h, r1 + c.band_overlap_rows)
            d = self._match(left_rect[a0:a1], right_rect[a0:a1], lo, num)[r0 - a0 : r1 - a0]
            if (lo, num) != (full_lo, full_n):
                valid = d[np.isfinite(d)]
                limit = c.band_edge_fraction * valid.size
                at_hi = int(np.sum(valid >= lo + num - 1.5)) > limit and lo + num < full_lo + full_n
                at_lo = int(np.sum(valid <= lo + 0.5)) > limit and lo > full_lo
                if valid.size and (at_hi or at_lo):
                    new_lo = full_lo if at_lo else lo
                    new_hi = full_lo + full_n if at_hi else lo + num
                    new_num = int(-(-(new_hi - new_lo) // 16) * 16)
                    new_lo = max(full_lo, min(new_lo, full_lo + full_n - new_num))
                    d = self._match(left_rect[a0:a1], right_rect[a0:a1], new_lo, new_num)[r0 - a0 : r1 - a0]
                    self.strips_rematched += 1
            out[r0:r1] = d
        out[~search.active_rows] = np.nan
        return out


register_backend(OpenCvSgbm.name, OpenCvSgbm)
