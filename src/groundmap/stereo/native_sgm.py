"""The native semi-global matcher as a disparity backend (``StereoConfig(backend="native-sgm")``).

Census 9x7 cost, 5 aggregation paths, uniqueness, sub-pixel and left-right check run in the compiled core
(:func:`groundmap.native.sgm_disparity`); this module chooses each pixel's disparity range and runs the speckle
filter. Without the ground band every pixel searches its row's range (the full range: ordinary SGM). With it
(``search.ground_disparity_px`` set), each pixel searches the band around its own ground disparity, widened
upward where a quarter-resolution full-range pass sees something closer than the ground nearby (posts, walls,
people, crops), so obstacles are matched at full resolution without searching the full range everywhere.
Pixels without ground (above the horizon) search what the coarse pass found around them, or are skipped (NaN)
when it found nothing there. See docs/stereo.md "Native SGM".
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from groundmap import native
from groundmap.errors import InputError
from groundmap.stereo.backends import DisparityImage, register_backend
from groundmap.stereo.band import DisparitySearch
from groundmap.stereo.config import StereoConfig

#: Downscale factor of the coarse pass that decides where the ground band is widened.
COARSE_FACTOR = 4
#: Coarse pixels of dilation around a coarse pixel above the ground band (each side).
COARSE_DILATE = 2


def _grey(img: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    if img.ndim == 2:
        return np.ascontiguousarray(img)
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), dtype=np.uint8)


class NativeSgm:
    """groundmap's own SGM (``native/src/sgm.cpp``), with per-pixel ground bands widened over obstacles."""

    name = "native-sgm"

    def __init__(self, config: StereoConfig, n_threads: int | None = None) -> None:
        self.config = config
        self.n_threads = native.DEFAULT_THREADS if n_threads is None else int(n_threads)
        self.candidates = 0  # (pixel, disparity) pairs the last compute() searched, coarse pass included
        self.widened_fraction = 0.0  # share of pixels whose band the coarse pass widened in the last compute()

    @property
    def global_range(self) -> tuple[int, int]:
        c = self.config
        return c.min_disparity_px, c.min_disparity_px + c.num_disparities - 1

    def _match(
        self,
        left: npt.NDArray[np.uint8],
        right: npt.NDArray[np.uint8],
        lo: npt.NDArray[np.int16],
        hi: npt.NDArray[np.int16],
        glo: int,
        ghi: int,
    ) -> DisparityImage:
        c = self.config
        d = native.sgm_disparity(
            left,
            right,
            lo,
            hi,
            p1=c.native_p1,
            p2=c.native_p2,
            p2_edge=c.native_p2_edge,
            uniqueness_pct=c.native_uniqueness_pct,
            lr_max_diff_px=c.native_lr_max_diff_px,
            min_disparity_px=glo,
            max_disparity_px=ghi,
            n_threads=self.n_threads,
        )
        blocks_lo = np.floor_divide(np.maximum(lo, glo), 8)
        blocks_hi = np.floor_divide(np.minimum(hi, ghi), 8)
        self.candidates += int(np.sum(np.where(hi >= lo, (blocks_hi - blocks_lo + 1) * 8, 0)))
        if c.speckle_window_px > 0:
            # OpenCV's own speckle filter on 1/16 px fixed point, as StereoSGBM runs it
            valid = np.isfinite(d)
            fixed = np.where(valid, np.rint(d * 16.0), (glo - 1) * 16).astype(np.int16)
            cv2.filterSpeckles(fixed, (glo - 1) * 16, c.speckle_window_px, 16 * c.speckle_range_px)
            d[fixed == (glo - 1) * 16] = np.nan
        return d

    def _band(
        self, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8], ground: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.int16], npt.NDArray[np.int16]]:
        """Per-pixel [lo, hi]: the ground band, widened upward where the coarse pass sees something closer."""
        c = self.config
        glo, ghi = self.global_range
        h, w = left.shape
        f = COARSE_FACTOR
        wc, hc = max(1, w // f), max(1, h // f)
        left_c = np.asarray(cv2.resize(left, (wc, hc), interpolation=cv2.INTER_AREA), dtype=np.uint8)
        right_c = np.asarray(cv2.resize(right, (wc, hc), interpolation=cv2.INTER_AREA), dtype=np.uint8)
        clo, chi = glo // f, -(-ghi // f)
        d_c = self._match(
            left_c, right_c, np.full((hc, wc), clo, np.int16), np.full((hc, wc), chi, np.int16), clo, chi
        ) * np.float32(f)
        ground_c = cv2.resize(ground, (wc, hc), interpolation=cv2.INTER_AREA)
        with np.errstate(invalid="ignore"):
            # closer than the ground band (or no ground there): the full-resolution range must reach it
            above = np.isfinite(d_c) & ~(d_c <= ground_c + c.band_above_px)
        k = np.ones((2 * COARSE_DILATE + 1, 2 * COARSE_DILATE + 1), np.uint8)
        top_c = cv2.dilate(np.where(above, d_c + c.native_widen_margin_px + f, -1e4).astype(np.float32), k)
        bottom_c = cv2.erode(np.where(above, d_c - c.native_widen_margin_px - f, 1e4).astype(np.float32), k)
        top = cv2.resize(top_c, (w, h), interpolation=cv2.INTER_NEAREST)
        bottom = cv2.resize(bottom_c, (w, h), interpolation=cv2.INTER_NEAREST)
        has_ground = np.isfinite(ground)
        g = np.where(has_ground, ground, 0.0)
        lo = np.where(has_ground, np.floor(g - c.band_below_px), np.ceil(bottom))
        hi_ground = np.where(has_ground, np.ceil(g + c.band_above_px), -1e4)
        hi = np.maximum(hi_ground, np.floor(top))
        self.widened_fraction = float(np.mean(hi > hi_ground))
        lo = np.clip(lo, glo, ghi + 1)
        hi = np.clip(hi, glo - 1, ghi)
        return lo.astype(np.int16), hi.astype(np.int16)

    def compute(
        self, left_rect: npt.NDArray[np.uint8], right_rect: npt.NDArray[np.uint8], search: DisparitySearch
    ) -> DisparityImage:
        h, w = left_rect.shape[:2]
        if left_rect.shape != right_rect.shape or search.lo_px.shape != (h,) or search.hi_px.shape != (h,):
            raise InputError(
                f"native-sgm: images {left_rect.shape} / {right_rect.shape} and a search for "
                f"{search.lo_px.shape[0]} rows do not match"
            )
        if search.ground_disparity_px is not None and search.ground_disparity_px.shape != (h, w):
            raise InputError(
                f"native-sgm: ground disparity {search.ground_disparity_px.shape} does not match images {(h, w)}"
            )
        if left_rect.dtype != np.uint8 or right_rect.dtype != np.uint8:
            raise InputError(f"native-sgm: images must be uint8, got {left_rect.dtype} / {right_rect.dtype}")
        left, right = _grey(left_rect), _grey(right_rect)
        glo, ghi = self.global_range
        self.candidates = 0
        if search.ground_disparity_px is None:
            lo = np.broadcast_to(search.lo_px.astype(np.int16)[:, None], (h, w))
            hi = np.broadcast_to(search.hi_px.astype(np.int16)[:, None], (h, w))
            self.widened_fraction = 0.0
        else:
            lo, hi = self._band(left, right, search.ground_disparity_px)
        inactive = ~search.active_rows
        if np.any(inactive):
            hi = hi.copy()
            hi[inactive] = lo[inactive] - 1
        d = self._match(left, right, np.ascontiguousarray(lo), np.ascontiguousarray(hi), glo, ghi)
        d[inactive] = np.nan
        if search.ground_disparity_px is not None:
            # A match left of the right image's first column has no right pixel: over the full range the
            # left-right check mostly rejects such winners (many left pixels compete for the same clamped
            # border), within a narrow band it cannot, so they are invalid here.
            d[np.arange(w, dtype=np.float32)[None, :] - d < 0] = np.nan
        return d


register_backend(NativeSgm.name, NativeSgm)
