"""The native semi-global matcher (backend ``native-sgm``): against OpenCV SGBM on the synthetic ground scene, a
brute-force reference on a tiny pair, the left-right check, band widening over obstacles, thread independence,
Middlebury, and input errors."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pytest

from groundmap import native
from groundmap.errors import ConfigError, InputError
from groundmap.eval.disparity import disparity_errors
from groundmap.stereo import DisparitySearch, NativeSgm, StereoConfig, StereoProcessor
from groundmap.stereo.synthetic import Box, SyntheticPair, demo_rig, render_pair

pytestmark = pytest.mark.skipif(not native.available(), reason="compiled core not built")

OBSTACLES = (Box(2.6, 2.8, -0.45, -0.25, 1.4), Box(2.2, 2.3, 0.35, 0.45, 0.7), Box(5.0, 5.3, -3.0, 3.0, 2.0))
MB = Path(__file__).parent / "data" / "middlebury_motorcycle"
PARAMS = {"p1": 12, "p2": 128, "p2_edge": 0, "uniqueness_pct": 0, "lr_max_diff_px": -1}


@cache
def scene() -> tuple[SyntheticPair, np.ndarray, np.ndarray]:
    rig = demo_rig(640, 480)
    pair = render_pair(rig, OBSTACLES, seed=7)
    proc = StereoProcessor(rig, StereoConfig(max_disparity_px=64))
    left, right = proc.rect.rectify(pair.left, pair.right)
    return pair, left, right


def match(cfg: StereoConfig) -> tuple[np.ndarray, StereoProcessor]:
    _, left, right = scene()
    proc = StereoProcessor(demo_rig(640, 480), cfg)
    return proc.disparity(left, right), proc


def test_native_is_no_worse_than_opencv_sgbm_on_ground_and_obstacles() -> None:
    pair = scene()[0]
    base = StereoConfig(max_disparity_px=64)
    ref, _ = match(base)
    for cfg in (base.replace(backend="native-sgm"), base.replace(backend="native-sgm", ground_band=True)):
        d, _ = match(cfg)
        for mask in (pair.ground_mask, pair.obstacle_mask):
            e, r = (
                disparity_errors(d, pair.disparity_px, mask=mask),
                disparity_errors(ref, pair.disparity_px, mask=mask),
            )
            # margins: 1 point of bad-2, 2 points of density (SGBM's are ~0.5 % and ~95 % here)
            assert e.bad_px_fraction <= r.bad_px_fraction + 0.01, (cfg.ground_band, e, r)
            assert e.density >= r.density - 0.03, (cfg.ground_band, e, r)


def _pixel_scatter_px(e: np.ndarray) -> float:
    """Robust spread of an error image about its 3x3 mean (NaN = no estimate): the pixel-to-pixel noise."""
    x, w = np.nan_to_num(e).astype(np.float32), np.isfinite(e).astype(np.float32)
    r = (e - cv2.blur(x, (3, 3)) / np.maximum(cv2.blur(w, (3, 3)), 1e-6))[np.isfinite(e)]
    return float(1.4826 * np.median(np.abs(r - np.median(r))))


def test_band_ground_disparity_is_unbiased_and_smooth() -> None:
    # The downward path lags on the ground (-0.14 px here uncorrected, depth 1 % long) and one pixel's census
    # costs scatter its sub-pixel position (0.10 px pixel to pixel); the thermal and VIS-NIR samples follow both.
    pair = scene()[0]
    cfg = StereoConfig(max_disparity_px=64, backend="native-sgm", ground_band=True)
    d, _ = match(cfg)
    e = np.where(pair.ground_mask, d - pair.disparity_px, np.nan)
    assert abs(float(np.nanmean(e))) <= 0.03
    assert _pixel_scatter_px(e) <= 0.05
    raw, _ = match(cfg.replace(native_median_px=0))
    assert _pixel_scatter_px(np.where(pair.ground_mask, raw - pair.disparity_px, np.nan)) > 0.07


def test_lag_out_is_nan_where_the_disparity_is() -> None:
    _, left, right = scene()
    lg, rg = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    z = np.zeros(lg.shape, np.int16)
    lag = np.full(lg.shape, 7.0, np.float32)
    kw = {**PARAMS, "uniqueness_pct": 10, "lr_max_diff_px": 1, "min_disparity_px": 0, "max_disparity_px": 63}
    d = native.sgm_disparity(lg, rg, z, z + 63, lag_out=lag, **kw)
    assert np.array_equal(np.isnan(lag), np.isnan(d))
    assert np.all(np.abs(lag[np.isfinite(lag)]) <= 1.5)
    assert np.array_equal(d, native.sgm_disparity(lg, rg, z, z + 63, **kw), equal_nan=True)
    with pytest.raises(InputError, match="lag_out"):
        native.sgm_disparity(lg, rg, z, z + 63, lag_out=np.zeros(lg.shape, np.float64), **kw)  # type: ignore[arg-type]


def test_invalid_stays_nan_and_skipped_rows_are_nan() -> None:
    _, left, right = scene()
    cfg = StereoConfig(max_disparity_px=64, backend="native-sgm")
    lo = np.zeros(480, np.int32)
    hi = np.full(480, 63, np.int32)
    hi[:50] = -1  # skipped rows
    d = NativeSgm(cfg).compute(left, right, DisparitySearch(lo, hi))
    assert d.dtype == np.float32
    assert np.all(np.isnan(d[:50]))
    valid = d[np.isfinite(d)]
    assert valid.size > 0.8 * d[50:].size
    assert valid.min() >= 0 and valid.max() <= 63  # never outside the searched range
    # a textureless pair has no unique match anywhere: all NaN, nothing filled in
    flat = np.full((40, 64), 128, np.uint8)
    z = np.zeros((40, 64), np.int16)
    out = native.sgm_disparity(
        flat, flat, z, z + 15, min_disparity_px=0, max_disparity_px=15, **{**PARAMS, "uniqueness_pct": 10}
    )
    assert np.all(np.isnan(out))


def census_cs97(img: np.ndarray) -> np.ndarray:
    h, w = img.shape
    p = np.pad(img.astype(np.int32), ((3, 3), (4, 4)), mode="edge")
    bits = np.zeros((h, w), np.int64)
    k = 0
    for dy in range(-3, 1):
        for dx in range(-4, 5):
            if dy < 0 or dx < 0:
                a = p[3 + dy : 3 + dy + h, 4 + dx : 4 + dx + w]
                b = p[3 - dy : 3 - dy + h, 4 - dx : 4 - dx + w]
                bits |= (a > b).astype(np.int64) << k
                k += 1
    return bits


def brute_sgm(left: np.ndarray, right: np.ndarray, n_disp: int, p1: int, p2: int) -> np.ndarray:
    """Plain SGM in numpy over the same cost and 5 paths (down, down-right, down-left, left-right, right-left);
    integer winner, no checks."""
    h, w = left.shape
    cl, cr = census_cs97(left), census_cs97(right)
    cost = np.zeros((h, w, n_disp), np.int64)
    for d in range(n_disp):
        xr = np.clip(np.arange(w) - d, 0, w - 1)
        x = cl ^ cr[:, xr]
        cost[:, :, d] = np.array([bin(int(v)).count("1") for v in x.ravel()]).reshape(h, w)
    total = np.zeros_like(cost)

    def step(prev: np.ndarray, c: np.ndarray) -> np.ndarray:
        m = prev.min()
        up = np.r_[np.inf, prev[:-1]] + p1
        dn = np.r_[prev[1:], np.inf] + p1
        return c + np.minimum.reduce([prev, up, dn, np.full(n_disp, m + p2)]) - m

    for dy, dx in ((1, 0), (1, 1), (1, -1), (0, 1), (0, -1)):
        L = np.zeros_like(cost)
        ys = range(h)
        xs = range(w) if dx >= 0 else range(w - 1, -1, -1)
        for y in ys:
            for x in xs:
                qy, qx = y - dy, x - dx
                if 0 <= qy < h and 0 <= qx < w:
                    L[y, x] = step(L[qy, qx], cost[y, x])
                else:
                    L[y, x] = cost[y, x]
        total += L
    return np.argmin(total, axis=2).astype(np.float64)


def test_full_range_equals_a_brute_force_sgm_on_a_tiny_pair() -> None:
    rng = np.random.default_rng(3)
    right = rng.integers(0, 256, (12, 40), dtype=np.uint8)
    right = cv2.GaussianBlur(right, (3, 3), 0)
    left = np.roll(right, 5, axis=1)  # disparity 5 everywhere (left columns see the wrapped border)
    left[3:8, 20:30] = np.roll(right, 9, axis=1)[3:8, 20:30]  # a closer patch
    n = 16
    ref = brute_sgm(left, right, n, 12, 128)
    z = np.zeros(left.shape, np.int16)
    params = {**PARAMS}
    d = native.sgm_disparity(left, right, z, z + n - 1, min_disparity_px=0, max_disparity_px=n - 1, **params)
    # sub-pixel moves a winner by at most 0.5 px; winners at the range edge are invalid by design
    inner = (ref > 0) & (ref < n - 1)
    assert np.all(np.isfinite(d[inner]))
    assert np.all(np.abs(d[inner] - ref[inner]) <= 0.5)
    assert inner.mean() > 0.9


def test_left_right_check_removes_occluded_pixels() -> None:
    pair, left, right = scene()
    g = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    z = np.zeros(g.shape, np.int16)
    kw = {**PARAMS, "min_disparity_px": 0, "max_disparity_px": 63}
    without = native.sgm_disparity(g, gr, z, z + 63, **kw)
    with_lr = native.sgm_disparity(g, gr, z, z + 63, **{**kw, "lr_max_diff_px": 1})
    # occluded = truth pixels whose right-image position is covered by something closer
    gt = pair.disparity_px
    h, w = gt.shape
    occluded = np.zeros_like(pair.ground_mask)
    for y in range(h):  # a z-buffer per row: the largest disparity landing on each right column
        ok = np.isfinite(gt[y]) & (np.arange(w) - np.nan_to_num(gt[y]) >= 0)
        xr = np.round(np.arange(w) - np.nan_to_num(gt[y])).astype(np.int64)
        zbuf = np.full(w, -np.inf)
        np.maximum.at(zbuf, xr[ok], gt[y][ok])
        occluded[y, ok] = gt[y][ok] < zbuf[xr[ok]] - 1.5
    assert occluded.sum() > 100
    kept_without = np.isfinite(without[occluded]).mean()
    kept_with = np.isfinite(with_lr[occluded]).mean()
    assert kept_with < 0.5 * kept_without
    assert np.isfinite(with_lr[~occluded & np.isfinite(gt)]).mean() > 0.85


def test_band_widening_keeps_an_obstacle_that_a_plain_ground_band_loses() -> None:
    pair = scene()[0]
    base = StereoConfig(max_disparity_px=64, backend="native-sgm", ground_band=True)
    widened, proc = match(base)
    assert 0 < proc.backend.widened_fraction < 0.6  # type: ignore[attr-defined]
    # the plain band: the same per-pixel ground band, no coarse widening
    search = proc.search
    backend = NativeSgm(base)
    g = search.ground_disparity_px
    assert g is not None
    has = np.isfinite(g)
    lo = np.where(has, np.floor(np.nan_to_num(g) - base.band_below_px), 0).astype(np.int16)
    hi = np.where(has, np.ceil(np.nan_to_num(g) + base.band_above_px), -1).astype(np.int16)
    _, left, right = scene()
    plain = backend._match(
        cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY), lo, hi, 0, 63
    )
    tall = pair.obstacle_mask & (pair.disparity_px > np.nan_to_num(g, nan=-1e9) + base.band_above_px + 10)
    assert tall.sum() > 200
    e_wide = disparity_errors(widened, pair.disparity_px, mask=tall)
    e_plain = disparity_errors(plain, pair.disparity_px, mask=tall)
    assert e_wide.density > 0.9 and e_wide.bad_px_fraction < 0.03
    assert e_plain.density * (1 - e_plain.bad_px_fraction) < 0.25  # lost: invalid or wrong


def test_thread_count_does_not_change_the_result() -> None:
    _, left, right = scene()
    g = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    z = np.zeros(g.shape, np.int16)
    kw = {"p1": 12, "p2": 128, "p2_edge": 8, "uniqueness_pct": 3, "lr_max_diff_px": 2}
    outs = [
        native.sgm_disparity(g, gr, z, z + 63, min_disparity_px=0, max_disparity_px=63, band_rows=32, n_threads=t, **kw)
        for t in (1, 2, 3, 8)
    ]
    for o in outs[1:]:
        assert np.array_equal(o, outs[0], equal_nan=True)


def test_middlebury_full_search_meets_the_bar() -> None:
    left = cv2.cvtColor(cv2.imread(str(MB / "motorcycle_left.png")), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(str(MB / "motorcycle_right.png")), cv2.COLOR_BGR2RGB)
    gt = np.load(MB / "motorcycle_disp.npz")["arr_0"]
    cfg = StereoConfig(backend="native-sgm")
    d = NativeSgm(cfg).compute(left, right, DisparitySearch.full(left.shape[0], cfg))
    e = disparity_errors(d, gt)
    assert e.bad_px_fraction <= 0.0565
    assert e.density >= 0.90


def test_bad_inputs_raise_input_error() -> None:
    _, left, right = scene()
    cfg = StereoConfig(max_disparity_px=64, backend="native-sgm")
    b = NativeSgm(cfg)
    full = DisparitySearch.full(480, cfg)
    with pytest.raises(InputError, match="do not match"):
        b.compute(left, right[:, :-1], full)
    with pytest.raises(InputError, match="do not match"):
        b.compute(left, right, DisparitySearch.full(100, cfg))
    with pytest.raises(InputError, match="uint8"):
        b.compute(left.astype(np.float32), right.astype(np.float32), full)  # type: ignore[arg-type]
    z = np.zeros((10, 20), np.int16)
    g = np.zeros((10, 20), np.uint8)
    with pytest.raises(InputError, match="p1 < p2"):
        native.sgm_disparity(g, g, z, z, **{**PARAMS, "p1": 10, "p2": 5}, min_disparity_px=0, max_disparity_px=15)
    with pytest.raises(InputError, match="shape"):
        native.sgm_disparity(g, g, z[:5], z, **PARAMS, min_disparity_px=0, max_disparity_px=15)
    with pytest.raises(InputError, match="n_threads"):
        native.sgm_disparity(g, g, z, z, **PARAMS, min_disparity_px=0, max_disparity_px=15, n_threads=0)
    with pytest.raises(ConfigError, match="native_p2"):
        StereoConfig(native_p1=50, native_p2=40)


def _opencv_speckle(d: np.ndarray, glo: int, window: int, range_px: int) -> np.ndarray:
    """The speckle step as it ran before the compiled one: numpy fixed point, cv2.filterSpeckles, NaN."""
    d = d.copy()
    invalid = (glo - 1) * 16
    fixed_f = np.rint(np.multiply(d, np.float32(16.0)))
    fixed = np.nan_to_num(fixed_f, nan=invalid).astype(np.int16)
    cv2.filterSpeckles(fixed, invalid, window, 16 * range_px)
    d[fixed == invalid] = np.nan
    return d


def test_native_speckle_filter_removes_exactly_the_pixels_opencv_removes() -> None:
    rng = np.random.default_rng(3)
    removed = 0
    for _ in range(150):
        h, w = int(rng.integers(1, 50)), int(rng.integers(1, 70))
        glo = int(rng.integers(-3, 5))
        blocks = rng.integers(glo, glo + 12, size=(h // 4 + 1, w // 4 + 1)).astype(np.float32)
        noise = rng.normal(0, rng.choice([0.1, 0.8, 2.0]), (h, w)).astype(np.float32)
        d = np.maximum(np.kron(blocks, np.ones((4, 4), np.float32))[:h, :w] + noise, glo).astype(np.float32)
        d[rng.random((h, w)) < rng.choice([0.0, 0.1, 0.4])] = np.nan
        d[rng.random((h, w)) < 0.02] = glo - 1  # exactly OpenCV's invalid value: invalid too
        d[rng.random((h, w)) < 0.02] = glo + 0.53125  # exact halves of 1/16 px: numpy rounds them to even
        window, range_px = int(rng.integers(0, 40)), int(rng.integers(0, 3))
        ref = _opencv_speckle(d, glo, window, range_px)
        removed += int(np.isnan(ref).sum() - np.isnan(d).sum())
        for threads in (1, 3):
            out = d.copy()
            native.core().sgm_speckle(out, (glo - 1) * 16, window, 16 * range_px, -1, 0.0, threads)
            assert np.array_equal(out, ref, equal_nan=True)
    assert removed > 1000  # the cases did remove regions


def test_native_speckle_fill_and_left_check() -> None:
    d = np.full((4, 6), 3.0, np.float32)
    d[0, 0] = np.nan
    d[2, 1] = 2.5  # x - d < 0
    d[3, 5] = 9.0  # a one-pixel region
    native.core().sgm_speckle(d, -16, 1, 32, 8, 1e4, 1)
    invalid = np.zeros(d.shape, bool)
    invalid[0, 0] = invalid[2, 1] = invalid[3, 5] = True
    invalid[:, :3] |= np.arange(3)[None, :] - 3.0 < 0  # every column left of d = 3
    checker = np.where((np.arange(4)[:, None] + np.arange(6)[None, :]) % 2 == 0, -1e4, 1e4)
    assert np.array_equal(d[invalid], checker[invalid].astype(np.float32))
    assert np.all(d[~invalid] == 3.0)


def test_native_post_processing_equals_the_numpy_opencv_chain() -> None:
    """compute() (compiled speckle step, fill, median restore) gives the previous numpy + OpenCV chain's
    disparity bit for bit: kernel, speckle, matches left of the image dropped (band), ground lag, median."""
    for banded in (False, True):
        cfg = StereoConfig(max_disparity_px=64, backend="native-sgm", ground_band=banded)
        got, proc = match(cfg)
        backend = proc.backend
        assert isinstance(backend, NativeSgm)
        _, left, right = scene()
        lg, rg = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
        glo, ghi = backend.global_range
        search = proc.search
        h, w = lg.shape
        if banded:
            assert search.ground_disparity_px is not None
            lo, hi = backend._band(lg, rg, search.ground_disparity_px)
        else:
            lo = np.broadcast_to(search.lo_px.astype(np.int16)[:, None], (h, w))
            hi = np.broadcast_to(search.hi_px.astype(np.int16)[:, None], (h, w))
        lag = np.empty((h, w), np.float32)
        c = cfg
        d = native.sgm_disparity(
            lg, rg, np.ascontiguousarray(lo), np.ascontiguousarray(hi), p1=c.native_p1, p2=c.native_p2,
            p2_edge=c.native_p2_edge,
            uniqueness_pct=c.native_band_uniqueness_pct if banded else c.native_uniqueness_pct,
            lr_max_diff_px=c.native_band_lr_max_diff_px if banded else c.native_lr_max_diff_px,
            min_disparity_px=glo, max_disparity_px=ghi, n_threads=backend.n_threads, n_paths=c.native_paths,
            band_rows=max(16, -(-h // 8)), warmup_rows=16, lag_out=lag if banded else None,
        )  # fmt: skip
        d = _opencv_speckle(d, glo, c.speckle_window_px, c.speckle_range_px)
        if banded:
            d[np.arange(w, dtype=np.float32)[None, :] - d < 0] = np.nan
            assert search.ground_disparity_px is not None
            backend._remove_ground_lag(d, lag, search.ground_disparity_px)
        fill = np.where((np.arange(h)[:, None] + np.arange(w)[None, :]) % 2 == 0, -1e4, 1e4).astype(np.float32)
        invalid = np.isnan(d)
        np.copyto(d, fill, where=invalid)
        ref = cv2.medianBlur(d, c.native_median_px)
        ref[invalid] = np.nan
        ref[np.abs(ref) > 5e3] = np.nan
        assert np.isfinite(ref).mean() > 0.8
        assert np.array_equal(got, ref, equal_nan=True), banded
