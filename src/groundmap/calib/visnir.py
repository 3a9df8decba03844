"""The VIS-NIR scan line in the left image from a lamp sweep (the paper's fluorescent-lamp calibration).

A lamp is moved across the floor through the scanner's field of view while the left camera and the scanner
record. At the instants when the scanner sees the lamp (a bright peak along its line) the lamp also lies on the
scan line in the left image: each simultaneous (scanner line, left frame) pair gives one sample
``(p, u, v)`` -- the lamp's sub-pixel position ``p`` along the scanner's spatial pixels and its raw (distorted)
left-image position ``(u, v)`` in px. Robust polynomial fits ``u(p)``, ``v(p)`` are the rig's scan-line model
(:class:`groundmap.rig.VisNirScanner`).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from numpy.polynomial import Polynomial
from scipy.optimize import least_squares

from groundmap.calib.report import CalibrationReport, ViewError, fail
from groundmap.errors import InputError
from groundmap.rig import VisNirScanner
from groundmap.sync import nearest
from groundmap.types import FloatArray

MIN_SAMPLES = 6
PEAK_SNR = 8.0  # a lamp peak must stand this many noise sigmas (1.4826 MAD) above the line's median
MIN_PEAK_CONTRAST = 0.05  # ... and this much above it, as a fraction of the line's maximum
MIN_LINE_COVERAGE = 0.6
ON_LINE_FRACTION = 0.6  # a sample counts when its scanner peak is at least this fraction of the strongest peaks


def _mad_sigma(x: FloatArray, axis: int = -1) -> FloatArray:
    med = np.median(x, axis=axis, keepdims=True)
    out: FloatArray = 1.4826 * np.median(np.abs(x - med), axis=axis)
    return out


def lamp_peaks_px(lines: npt.ArrayLike, half_window_px: int = 6) -> FloatArray:
    """Sub-pixel lamp position along each scanner line, NaN where no lamp peak stands out.

    ``lines``: (L, P, B) reflectance/radiance (any units) or (L, P) intensity. Returns (L,) float64 pixel index
    (0 .. P-1). The peak is the centroid of the signal above the line's median over a window of
    +-``half_window_px``, re-centred on the centroid.
    """
    a = np.asarray(lines, dtype=np.float64)
    if a.ndim == 3:
        a = a.mean(axis=2)
    if a.ndim != 2 or a.shape[1] < 3:
        raise InputError(f"lamp_peaks_px: expected (lines, pixels[, bands]) with >= 3 pixels, got {a.shape}")
    n_lines, n_px = a.shape
    bg = np.median(a, axis=1)
    sigma = _mad_sigma(a, axis=1)
    i_max = np.argmax(a, axis=1)
    peak = a[np.arange(n_lines), i_max]
    height = peak - bg
    scale = np.maximum(np.abs(a).max(axis=1), 1e-12)
    ok = (height > PEAK_SNR * np.maximum(sigma, 1e-12)) & (height > MIN_PEAK_CONTRAST * scale)
    # Centroid of the background-subtracted signal in a window, re-centred on the centroid twice: no threshold,
    # so no bias from where the pixel grid cuts the peak.
    offs = np.arange(-half_window_px, half_window_px + 1)
    rows = np.arange(n_lines)[:, None]
    pos = i_max.astype(np.float64)
    for _ in range(3):
        idx = np.rint(pos).astype(np.int64)[:, None] + offs[None, :]
        inside = (idx >= 0) & (idx < n_px)
        vals = a[rows, np.clip(idx, 0, n_px - 1)]
        w = np.where(inside, np.maximum(vals - bg[:, None], 0.0), 0.0)
        wsum = w.sum(axis=1)
        pos = np.where(wsum > 0, (w * idx).sum(axis=1) / np.maximum(wsum, 1e-300), pos)
    return np.where(ok, pos, np.nan)


def lamp_in_image_px(image: npt.NDArray[Any], min_area_px: int = 2) -> tuple[float, float] | None:
    """Raw (u, v) px of the lamp -- the brightest blob -- in one image, or None when nothing stands out.

    ``image``: RGB uint8 (H, W, 3), gray (H, W) any dtype. The blob is the connected region around the maximum
    above half the peak height over the median background; its position is the weighted centroid.
    """
    img = np.asarray(image)
    g = img.astype(np.float32).mean(axis=2) if img.ndim == 3 else img.astype(np.float32)
    if g.ndim != 2:
        raise InputError(f"lamp_in_image_px: expected (H, W) or (H, W, 3), got {img.shape}")
    g = cv2.GaussianBlur(g, (0, 0), 1.0)
    bg = float(np.median(g))
    sigma = float(_mad_sigma(g.reshape(-1).astype(np.float64)))
    y0, x0 = np.unravel_index(int(np.argmax(g)), g.shape)
    height = float(g[y0, x0]) - bg
    min_height = 10.0 if img.dtype == np.uint8 else MIN_PEAK_CONTRAST * max(float(np.abs(g).max()), 1e-12)
    if height <= PEAK_SNR * max(sigma, 1e-6) or height < min_height:
        return None
    thr = bg + 0.5 * height
    mask = (g > thr).astype(np.uint8)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    lab = labels[y0, x0]
    if lab == 0 or stats[lab, cv2.CC_STAT_AREA] < min_area_px:
        return None
    # A lamp is compact: reject a "blob" that is a large part of the image (a lit floor, a window).
    if stats[lab, cv2.CC_STAT_AREA] > 0.02 * g.size:
        return None
    ys, xs = np.nonzero(labels == lab)
    w = g[ys, xs] - thr
    return float((w * xs).sum() / w.sum()), float((w * ys).sum() / w.sum())


@dataclass(frozen=True, eq=False)
class ScanLineFit:
    """The fitted scan line: polynomial coefficients (low order first, raw pixel index) and the samples."""

    u_coeffs: FloatArray
    v_coeffs: FloatArray
    p_px: FloatArray  # (N,) scanner pixel of each sample
    uv_px: FloatArray  # (N, 2) left-image position of each sample
    inliers: npt.NDArray[np.bool_]  # (N,)
    residual_px: FloatArray  # (N,) image distance between sample and fit


def _robust_poly(p: FloatArray, y: FloatArray, degree: int, domain: tuple[float, float]) -> FloatArray:
    """Huber-loss polynomial fit (scipy least_squares) on a [-1, 1]-scaled variable; raw-variable coefficients."""
    c, s = 0.5 * (domain[0] + domain[1]), max(0.5 * (domain[1] - domain[0]), 1e-9)
    x = (p - c) / s
    V = np.vander(x, degree + 1, increasing=True)
    x0 = np.linalg.lstsq(V, y, rcond=None)[0]
    res = least_squares(lambda q: V @ q - y, x0, loss="huber", f_scale=1.0)
    poly = Polynomial(res.x, domain=[c - s, c + s], window=[-1.0, 1.0]).convert()
    coef = np.zeros(degree + 1)
    coef[: poly.coef.size] = poly.coef
    return coef


def fit_scan_line(
    p_px: npt.ArrayLike, uv_px: npt.ArrayLike, n_pixels: int, degree: int = 2, outlier_px: float = 3.0
) -> ScanLineFit:
    """Fit ``u(p)``, ``v(p)`` robustly: Huber fit, drop samples farther than ``max(outlier_px, 3 sigma)``, refit."""
    p = np.asarray(p_px, dtype=np.float64).reshape(-1)
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    if p.size != uv.shape[0]:
        raise InputError(f"fit_scan_line: {p.size} scanner positions but {uv.shape[0]} image positions")
    if p.size < degree + 2:
        raise InputError(f"fit_scan_line: {p.size} samples cannot fit a degree-{degree} polynomial robustly")
    domain = (0.0, float(max(n_pixels - 1, 1)))
    inl = np.ones(p.size, dtype=bool)
    for _ in range(2):
        cu = _robust_poly(p[inl], uv[inl, 0], degree, domain)
        cv = _robust_poly(p[inl], uv[inl, 1], degree, domain)
        pred = np.stack([np.polynomial.polynomial.polyval(p, cu), np.polynomial.polynomial.polyval(p, cv)], -1)
        r = np.linalg.norm(pred - uv, axis=1)
        limit = max(outlier_px, 3.0 * float(_mad_sigma(r[inl])))
        new = r <= limit
        if np.array_equal(new, inl) or new.sum() < degree + 2:
            break
        inl = new
    return ScanLineFit(cu, cv, p, uv, inl, r)


def calibrate_visnir_line(
    left_frames: Iterable[tuple[int, npt.NDArray[Any]]],
    line_t_ns: npt.ArrayLike,
    lines: npt.ArrayLike,
    wavelengths_nm: npt.ArrayLike,
    *,
    degree: int = 3,
    tolerance_ns: int | None = None,
) -> tuple[VisNirScanner, CalibrationReport]:
    """The scan-line model from a lamp sweep.

    ``left_frames``: ``(t_ns, image)`` of the left camera (common clock); ``line_t_ns`` (L,) int64 stamps of the
    scanner lines (common clock); ``lines`` (L, P, B) scanner data (a memory map is fine: only the lines
    matched to a frame are read). Each frame is paired with the nearest line within ``tolerance_ns``
    (default: half the scanner's line period). Returns the scanner model (n_pixels = P) and the report, whose
    ``rms_px`` is the RMS image distance of the inlier samples to the fitted line.
    """
    report = CalibrationReport("visnir-line")
    t_lines = np.asarray(line_t_ns, dtype=np.int64).reshape(-1)
    cube: Any = lines
    shape = np.shape(cube)
    if len(shape) not in (2, 3) or shape[0] != t_lines.size:
        raise InputError(f"visnir-line: {t_lines.size} line stamps but scanner data of shape {shape}")
    if t_lines.size == 0:
        raise fail(report, "the recording has no VIS-NIR lines", "record the lamp sweep with the scanner running")
    n_pixels = int(shape[1])
    if tolerance_ns is None:
        period = float(np.median(np.diff(t_lines))) if t_lines.size > 1 else 1e7
        tolerance_ns = max(int(0.5 * period), 1)
    samples_p: list[float] = []
    samples_uv: list[tuple[float, float]] = []
    samples_h: list[float] = []
    names: list[str] = []
    seen_by_scanner = 0
    for t_ns, image in left_frames:
        report.views_total += 1
        name = f"t={int(t_ns)}"
        index, within = nearest(np.asarray([t_ns], np.int64), t_lines, tolerance_ns)
        if not within[0]:
            report.reject(name, f"no VIS-NIR line within {tolerance_ns * 1e-6:.2f} ms")
            continue
        row = int(index[0])
        line = np.asarray(cube[row], dtype=np.float64)
        p = float(lamp_peaks_px(line[None])[0])
        if not np.isfinite(p):
            report.reject(name, "lamp not seen by the scanner (no peak along the line)")
            continue
        seen_by_scanner += 1
        uv = lamp_in_image_px(image)
        if uv is None:
            report.reject(name, "lamp not found in the left image")
            continue
        prof = line.mean(axis=1) if line.ndim == 2 else line
        samples_h.append(float(prof.max() - np.median(prof)))
        samples_p.append(p)
        samples_uv.append(uv)
        names.append(name)
    report.figures["frames_with_lamp_on_scan_line"] = seen_by_scanner
    if report.views_total == 0:
        raise fail(report, "the recording has no left-camera frames", "record the sweep with the left camera")
    if len(samples_p) < MIN_SAMPLES:
        raise fail(
            report,
            f"only {len(samples_p)} frames show the lamp in both the scanner line and the left "
            f"image (need at least {MIN_SAMPLES}; {seen_by_scanner} had it in the scanner line)",
            "sweep a bright lamp slowly along the whole scan line, in the left camera's view, with both "
            "sensors recording",
        )
    # The scanner still sees a lamp a little off its plane, more weakly: in the image that lamp is off the line.
    # Keep the samples whose peak is close to the strongest ones (the lamp on the plane).
    heights = np.asarray(samples_h)
    strong = heights >= ON_LINE_FRACTION * float(np.percentile(heights, 90))
    if int(strong.sum()) >= MIN_SAMPLES:
        for nm, h, ok in zip(names, heights, strong, strict=True):
            if not ok:
                report.reject(
                    nm,
                    f"lamp only grazes the scan line (scanner peak {h:.3g}, below "
                    f"{ON_LINE_FRACTION:.0%} of the strongest)",
                )
        keep = np.flatnonzero(strong)
        samples_p = [samples_p[i] for i in keep]
        samples_uv = [samples_uv[i] for i in keep]
        names = [names[i] for i in keep]
    degree = int(min(degree, len(samples_p) - 2))
    fit = fit_scan_line(samples_p, samples_uv, n_pixels, degree)
    for nm, ok, r in zip(names, fit.inliers, fit.residual_px, strict=True):
        if not ok:
            report.reject(nm, f"lamp sample {r:.1f} px off the fitted line (outlier)")
    report.views = [
        ViewError(nm, float(r), f"p={p:.2f} px")
        for nm, ok, r, p in zip(names, fit.inliers, fit.residual_px, fit.p_px, strict=True)
        if ok
    ]
    report.rms_px = float(np.sqrt(np.mean(fit.residual_px[fit.inliers] ** 2)))
    pin = fit.p_px[fit.inliers]
    span = float((pin.max() - pin.min()) / max(n_pixels - 1, 1))
    report.coverage["scan_line"] = span
    report.figures.update(
        {
            "n_pixels": n_pixels,
            "degree": degree,
            "u_coeffs": fit.u_coeffs.tolist(),
            "v_coeffs": fit.v_coeffs.tolist(),
            "samples": int(fit.inliers.sum()),
            "p_range_px": [float(pin.min()), float(pin.max())],
        }
    )
    if span < MIN_LINE_COVERAGE:
        report.advise(
            f"the lamp covered scanner pixels {pin.min():.0f}..{pin.max():.0f} of 0..{n_pixels - 1}: "
            "sweep it along the whole scan line, the fit is extrapolated elsewhere"
        )
    if report.rms_px > 2.0:
        report.advise(
            f"fit RMS {report.rms_px:.1f} px is high: check the clocks (scanner vs camera offset) and "
            "sweep the lamp more slowly"
        )
    report.ok = True
    scanner = VisNirScanner(n_pixels, np.asarray(wavelengths_nm, dtype=np.float64), fit.u_coeffs, fit.v_coeffs)
    return scanner, report
