"""The native semi-global matcher as a disparity backend (``StereoConfig(backend="native-sgm")``).

Census 9x7 cost, 3 (or 5) aggregation paths, uniqueness, sub-pixel and left-right check run in the compiled core
(:func:`groundmap.native.sgm_disparity`); this module chooses each pixel's disparity range and runs the speckle
filter. Without the ground band every pixel searches its row's range (the full range: ordinary SGM). With it
(``search.ground_disparity_px`` set) the search is coarse to fine: a quarter-resolution full-range pass, then
each pixel searches the span of the coarse disparities around it (x 4, plus ``native_widen_margin_px``): a narrow
range on the ground and on each obstacle, a wide one only across depth edges. Pixels with no coarse disparity
nearby search the ground band; above the horizon they are skipped (NaN). See docs/stereo.md "Native SGM".
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import numpy.typing as npt

from groundmap import native
from groundmap.errors import InputError
from groundmap.stereo.backends import DisparityImage, register_backend
from groundmap.stereo.band import DisparitySearch
from groundmap.stereo.config import StereoConfig

#: The image is matched in this many fixed bands of rows (shared among the threads; not by thread count, so
#: that results do not depend on it), each with WARMUP_ROWS rows of context above for the downward paths.
BANDS = 8
WARMUP_ROWS = 16
#: Downscale factor of the coarse pass that decides where the ground band is widened.
COARSE_FACTOR = 4
#: Coarse pixels (each side) whose disparities a fine pixel's range must span.
COARSE_DILATE = 2
#: The ground lag (see NativeSgm._remove_ground_lag) is estimated only from at least this many (subsampled) ground
#: pixels, and clamped to [0, LAG_MAX_ROWS] rows.
LAG_MIN_PIXELS = 500
LAG_MAX_ROWS = 8.0
#: Fill value of invalid pixels in the median filter (far outside any disparity).
BIG = np.float32(1e4)


def _candidates(lo: npt.NDArray[np.int16], hi: npt.NDArray[np.int16], glo: int, ghi: int) -> int:
    """(pixel, disparity) pairs the kernel searches: each range clipped to [glo, ghi] and rounded up to blocks of 8."""
    n = np.minimum(hi, ghi).astype(np.int32) - np.maximum(lo, glo) + 1
    return int(np.sum((np.maximum(n, 0) + 7) // 8)) * 8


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
        self._fine_candidates = 0
        self._ground_cache: tuple[object, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._ground_model_cache: (
            tuple[np.ndarray, npt.NDArray[np.float32], np.float32, npt.NDArray[np.float32]] | None
        ) = None
        self._crop_cache: tuple[tuple[int, int, int, int], DisparitySearch, DisparitySearch] | None = None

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
        fine_band: bool = False,
        candidates: int | None = None,
        lag_out: npt.NDArray[np.float32] | None = None,
        fill: bool = False,
    ) -> DisparityImage:
        """fine_band: the fine pass of the ground band (its own uniqueness and left-right tolerance; a match left
        of the right image's first column is invalid); candidates: the (pixel, disparity) pairs searched when the
        caller knows them (else counted here); lag_out: filled by the kernel
        (:func:`groundmap.native.sgm_disparity`); fill: invalid pixels are -BIG / +BIG on alternate pixels (the
        median's input, see _median) instead of NaN."""
        c = self.config
        d = native.sgm_disparity(
            left,
            right,
            lo,
            hi,
            p1=c.native_p1,
            p2=c.native_p2,
            p2_edge=c.native_p2_edge,
            uniqueness_pct=c.native_band_uniqueness_pct if fine_band else c.native_uniqueness_pct,
            lr_max_diff_px=c.native_band_lr_max_diff_px if fine_band else c.native_lr_max_diff_px,
            min_disparity_px=glo,
            max_disparity_px=ghi,
            n_threads=self.n_threads,
            n_paths=c.native_paths,
            band_rows=max(16, -(-left.shape[0] // BANDS)),
            warmup_rows=WARMUP_ROWS,
            lag_out=lag_out,
        )
        self.candidates += _candidates(lo, hi, glo, ghi) if candidates is None else candidates
        # OpenCV's filterSpeckles on 1/16 px fixed point as StereoSGBM runs it, in the compiled core: the same
        # pixels removed (tested against cv2.filterSpeckles), without numpy's fixed-point copies; window 0 removes
        # nothing. It also drops (fine band pass) matches left of the right image and writes the median's fill.
        native.core().sgm_speckle(
            d,
            invalid_fixed=(glo - 1) * 16,
            max_size=max(0, c.speckle_window_px),
            max_diff=16 * c.speckle_range_px,
            left_check_max_d=ghi if fine_band else -1,
            fill_big=float(BIG) if fill else 0.0,
            n_threads=self.n_threads,
        )
        return d

    def _coarse_ground(self, ground: npt.NDArray[np.float32], hc: int, wc: int) -> tuple[np.ndarray, np.ndarray]:
        """Least and largest ground disparity of each coarse cell (NaN: no ground), cached per search."""
        key = (id(ground), hc, wc)
        if self._ground_cache is None or self._ground_cache[0] != key:
            h, w = ground.shape
            f = COARSE_FACTOR
            g = np.full((hc * f, wc * f), np.nan, np.float32)
            g[: min(h, hc * f), : min(w, wc * f)] = ground[: hc * f, : wc * f]
            cells = g.reshape(hc, f, wc, f)
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN cells stay NaN
                g_min = np.nanmin(cells, axis=(1, 3))
                g_max = np.nanmax(cells, axis=(1, 3))
            self._ground_cache = (key, g_min, g_max, ground)
        return self._ground_cache[1], self._ground_cache[2]

    def _band(
        self, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8], ground: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.int16], npt.NDArray[np.int16]]:
        """Per-pixel [lo, hi] from a quarter-resolution full-range pass (coarse to fine).

        Where the coarse pass has a disparity within COARSE_DILATE cells, the pixel searches the span of those
        coarse disparities (x 4) plus ``native_widen_margin_px`` each side: narrow on the ground and on an obstacle,
        wide only across a depth edge. Elsewhere it searches the ground band; above the horizon it is skipped.
        """
        c = self.config
        glo, ghi = self.global_range
        h, w = left.shape
        f = COARSE_FACTOR
        wc, hc = max(1, w // f), max(1, h // f)
        left_c = np.asarray(cv2.resize(left, (wc, hc), interpolation=cv2.INTER_AREA), dtype=np.uint8)
        right_c = np.asarray(cv2.resize(right, (wc, hc), interpolation=cv2.INTER_AREA), dtype=np.uint8)
        clo = glo // f
        n_c = -(-ghi // f) - clo + 1
        chi = clo + (n_c // 8 * 8 if n_c >= 8 else n_c) - 1  # whole blocks of 8: the last partial one costs a block
        d_c = self._match(
            left_c, right_c, np.full((hc, wc), clo, np.int16), np.full((hc, wc), chi, np.int16), clo, chi
        ) * np.float32(f)
        valid = np.isfinite(d_c)
        k = np.ones((2 * COARSE_DILATE + 1, 2 * COARSE_DILATE + 1), np.uint8)
        top_c = cv2.dilate(np.where(valid, d_c, -1e4).astype(np.float32), k)
        bot_c = cv2.erode(np.where(valid, d_c, 1e4).astype(np.float32), k)
        near = top_c > -1e3  # some coarse disparity within the window
        g_min, g_max = self._coarse_ground(ground, hc, wc)
        has_g = np.isfinite(g_min)
        m = c.native_widen_margin_px
        lo_c = np.where(near, np.floor(bot_c - m), np.where(has_g, np.floor(np.nan_to_num(g_min) - c.band_below_px), 1))
        hi_c = np.where(near, np.ceil(top_c + m), np.where(has_g, np.ceil(np.nan_to_num(g_max) + c.band_above_px), 0))
        skip = ~near & ~has_g
        lo_c = np.clip(lo_c, glo, ghi + 1)
        hi_c = np.clip(hi_c, glo - 1, ghi)
        lo_c[skip], hi_c[skip] = glo, glo - 1
        with np.errstate(invalid="ignore"):
            # ranges reaching well above the ground band (obstacles, no ground): more than a coarse step over it
            over = hi_c > np.nan_to_num(g_max, nan=-1e4) + c.band_above_px + m + f
            self.widened_fraction = float(np.mean(over & (hi_c >= lo_c)))
        lo_c, hi_c = lo_c.astype(np.int16), hi_c.astype(np.int16)
        lo = np.asarray(cv2.resize(lo_c, (w, h), interpolation=cv2.INTER_NEAREST), dtype=np.int16)
        hi = np.asarray(cv2.resize(hi_c, (w, h), interpolation=cv2.INTER_NEAREST), dtype=np.int16)
        # each coarse cell's range repeats over (about) f x f pixels: count there, not at full resolution
        self._fine_candidates = _candidates(lo_c, hi_c, glo, ghi) * (h * w) // (hc * wc)
        return lo, hi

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
        active = search.active_rows
        if np.all(active):
            return self._compute_rows(left, right, search)
        out = np.full((h, w), np.nan, np.float32)
        if not np.any(active):
            self.candidates, self.widened_fraction = 0, 0.0
            return out
        # Rows that cannot contribute (above the horizon, beyond the depth limit) are not matched at all: the
        # image is cut to the rows from the first to the last active one, with WARMUP_ROWS rows of context above
        # (matched, then dropped) so the downward paths start warm, as they do in the kernel's own bands.
        r0 = int(np.argmax(active))
        r1 = h - int(np.argmax(active[::-1]))
        a0 = max(0, r0 - WARMUP_ROWS)
        sub = self._cropped_search(search, a0, r0, r1)
        out[a0:r1] = self._compute_rows(left[a0:r1], right[a0:r1], sub)
        out[~active] = np.nan
        return out

    def _cropped_search(self, search: DisparitySearch, a0: int, r0: int, r1: int) -> DisparitySearch:
        """``search`` over rows [a0, r1), the context rows [a0, r0) searching row r0's range; cached per search
        (the same object every frame, so the ground caches keyed on it hold)."""
        key = (id(search), a0, r0, r1)
        if self._crop_cache is not None and self._crop_cache[0] == key:
            return self._crop_cache[1]
        lo, hi = search.lo_px[a0:r1].copy(), search.hi_px[a0:r1].copy()
        lo[: r0 - a0], hi[: r0 - a0] = search.lo_px[r0], search.hi_px[r0]
        ground = search.ground_disparity_px
        sub = DisparitySearch(lo, hi, None if ground is None else np.ascontiguousarray(ground[a0:r1]))
        self._crop_cache = (key, sub, search)
        return sub

    def _compute_rows(
        self, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8], search: DisparitySearch
    ) -> DisparityImage:
        """:meth:`compute` on grey images whose rows the search covers."""
        h, w = left.shape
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
        banded = search.ground_disparity_px is not None
        lag = np.empty((h, w), np.float32) if banded else None
        median = self.config.native_median_px > 0
        # Rows without a range (hi < lo: inactive) come back invalid from the kernel. In the band's fine pass a
        # match left of the right image's first column has no right pixel: over the full range the left-right
        # check mostly rejects such winners (many left pixels compete for the same clamped border), within a
        # narrow band it cannot, so the speckle step makes them invalid.
        d = self._match(
            left,
            right,
            np.ascontiguousarray(lo),
            np.ascontiguousarray(hi),
            glo,
            ghi,
            fine_band=banded,
            candidates=self._fine_candidates if banded and not np.any(inactive) else None,
            lag_out=lag,
            fill=median,
        )
        if search.ground_disparity_px is not None:
            assert lag is not None
            # the fill (+-BIG) is never within the ground band, so it is left alone like NaN
            self._remove_ground_lag(d, lag, search.ground_disparity_px)
        if median:
            d = self._median(d, self.config.native_median_px)
        return d

    def _median(self, filled: npt.NDArray[np.float32], k: int) -> npt.NDArray[np.float32]:
        """k x k median of the valid disparities (see StereoConfig.native_median_px); invalid pixels stay invalid.

        ``filled`` has its invalid pixels at -BIG and +BIG on alternate pixels (written by the speckle step), so a
        few of them in a window do not push the median either way, and a window mostly invalid gives +-BIG:
        invalid. One native pass then makes NaN of both.
        """
        m = np.asarray(cv2.medianBlur(filled, k), dtype=np.float32)
        native.core().sgm_median_restore(m, filled, float(BIG))
        return m

    def _remove_ground_lag(
        self, d: npt.NDArray[np.float32], lag: npt.NDArray[np.float32], ground: npt.NDArray[np.float32]
    ) -> None:
        """Remove the downward paths' lag from the ground pixels of ``d`` (in place).

        The downward path carries the rows above, whose disparity on the ground is smaller (by the ground's
        vertical disparity gradient g, ~0.025 px a row here), so the total's minimum sits a few rows' worth low:
        -0.06 px on the demo recording, -0.09 px on the paper one, i.e. depth ~0.5 % long, which moves every
        thermal and VIS-NIR sample (projected from a camera beside the left one) off its cell. The row paths alone
        are unbiased but noisier; ``lag`` is their fit minus the total's per pixel. Its mean is regressed on g
        over the ground pixels of the frame (the lag in rows, k: it depends on texture and resolution, 2.5 rows
        on the demo, 4 on the paper profile) and k g is added back to the ground pixels: the bias goes, the
        total's lower noise stays. Obstacles (disparity constant down a face) are left alone.
        """
        mid, half, g_v = self._ground_model(ground)
        # on the ground: within the ground band (NaN disparities compare False; lag is NaN exactly there)
        diff = np.subtract(d, mid)
        np.abs(diff, out=diff)
        with np.errstate(invalid="ignore"):
            on_ground = diff <= half
        s = (slice(None, None, 2), slice(None, None, 2))  # every 4th pixel is plenty for one number a frame
        sel = on_ground[s]
        gs = g_v[s][sel]
        den = float(np.dot(gs, gs))
        if gs.size < LAG_MIN_PIXELS or den <= 0:
            return
        k = float(np.dot(lag[s][sel], gs)) / den
        k = min(max(k, 0.0), LAG_MAX_ROWS)
        np.multiply(g_v, np.float32(k), out=diff)
        np.add(d, diff, out=d, where=on_ground)

    def _ground_model(
        self, ground: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.float32], np.float32, npt.NDArray[np.float32]]:
        """The ground band's middle and half width, and the ground disparity's change per row down the image (0
        where unknown), cached per search."""
        if self._ground_model_cache is None or self._ground_model_cache[0] is not ground:
            c = self.config
            g = np.nan_to_num(np.gradient(ground, axis=0).astype(np.float32), nan=0.0)
            mid = (ground + np.float32((c.band_above_px - c.band_below_px) / 2)).astype(np.float32)
            half = np.float32((c.band_above_px + c.band_below_px) / 2)
            self._ground_model_cache = (ground, mid, half, g)
        return self._ground_model_cache[1], self._ground_model_cache[2], self._ground_model_cache[3]


register_backend(NativeSgm.name, NativeSgm)
