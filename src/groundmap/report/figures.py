"""Figures of a run as PNG: layer top views side by side (the paper's Figs 11-14), the trajectory, and plots
that later stages add. Matplotlib with the Agg backend only (headless, no display needed)."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import matplotlib
import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, MaxNLocator

from groundmap.atomic import atomic_write_bytes
from groundmap.mapping.grid import MapGeometry


@dataclass(frozen=True)
class LayerView:
    """How to show one layer: its data (H, W) float or (H, W, 3) uint8, title, unit, colour map, value range."""

    name: str
    data: npt.NDArray[Any]
    unit: str = ""
    cmap: str = "viridis"
    vmin: float | None = None
    vmax: float | None = None


# Colour maps chosen per kind of quantity (perceptually uniform; diverging for NDVI around 0).
DEFAULT_CMAPS = {
    "elevation": "terrain",
    "density": "magma",
    "thermal": "inferno",
    "ndvi": "RdYlGn",
    "vibration_rms": "plasma",
}


def figure_png(fig: Figure, dpi: int = 110) -> bytes:
    """A matplotlib figure as PNG bytes (a plain ``Figure``, drawn by Agg: no pyplot state, no display).

    The figures are laid out before (tight_layout or fixed margins): ``bbox_inches="tight"`` would draw the
    whole figure once more only to trim a few pixels of border."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def save_png(data: bytes, path: Path) -> None:
    atomic_write_bytes(Path(path), data)


def _robust_range(a: npt.NDArray[Any]) -> tuple[float, float]:
    v = a[np.isfinite(a)]
    if v.size == 0:
        return (0.0, 1.0)
    lo, hi = np.percentile(v, [2, 98])
    return (float(lo), float(hi if hi > lo else lo + 1e-6))


def scale_bar_length_m(extent_m: float) -> float:
    """A round scale bar length (1, 2 or 5 x 10^k m) of at most about a fifth of the extent."""
    target = max(extent_m / 5.0, 1e-3)
    k = 10.0 ** np.floor(np.log10(target))
    return float(max(m * k for m in (1.0, 2.0, 5.0) if m * k <= target * 1.0000001))


def _length_label(m: float) -> str:
    return f"{m * 100:g} cm" if m < 1 else (f"{m / 1000:g} km" if m >= 1000 else f"{m:g} m")


def layer_image_png(
    view: LayerView,
    min_width_px: int = 640,
    *,
    cell_m: float | None = None,
    north_up: bool = False,
    swatches: Sequence[tuple[str, tuple[int, int, int]]] = (),
) -> bytes:
    """One layer as a colour-mapped raster PNG, one block per cell (row 0 at the top), with a legend strip.

    ``cell_m``: the cell size, to draw a scale bar at the strip's right end; ``north_up``: the grid is north up
    (a georeferenced run), so an "N" arrow is drawn there too. ``swatches``: (label, RGB) of each category of a
    categorical layer, drawn as coloured squares with their labels below the strip (wrapped to the width).
    Drawn with numpy + OpenCV, not matplotlib: a report has one per layer, and this costs milliseconds.
    NaN cells are light grey.
    """
    data = view.data
    if data.ndim == 3:
        rgb = np.asarray(data, dtype=np.uint8).copy()
        empty = ~np.any(rgb > 0, axis=-1)
        legend = view.name
    else:
        lo, hi = _robust_range(data)
        lo = view.vmin if view.vmin is not None else lo
        hi = view.vmax if view.vmax is not None else hi
        lut = (matplotlib.colormaps[view.cmap](np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)
        finite = np.isfinite(data)
        idx = np.clip((np.nan_to_num(data, nan=lo) - lo) / max(hi - lo, 1e-12) * 255, 0, 255).astype(np.uint8)
        rgb = lut[idx]
        empty = ~finite
        legend = f"{view.name}: {lo:.4g} .. {hi:.4g} {view.unit}".strip()
    rgb[empty] = 225
    scale = max(1, int(np.ceil(min_width_px / max(rgb.shape[1], 1))))
    if scale > 1:
        rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
    bar = np.full((28, rgb.shape[1], 3), 255, np.uint8)
    if data.ndim == 2:
        ramp = lut[np.linspace(0, 255, max(rgb.shape[1] // 3, 2)).astype(int)]
        bar[4:24, : ramp.shape[0]] = ramp[None]
        x_text = ramp.shape[0] + 8
    else:
        x_text = 4
    img = np.concatenate([rgb, bar], axis=0)
    bgr = np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2BGR), dtype=np.uint8)
    cv2.putText(bgr, legend, (x_text, img.shape[0] - 9), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    if cell_m is not None:
        _draw_scale(bgr, cell_m / scale, north_up)
    if swatches:
        bgr = np.concatenate([bgr, _swatch_rows(bgr.shape[1], swatches)], axis=0)
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:  # pragma: no cover - OpenCV always encodes a uint8 image
        raise RuntimeError("PNG encoding failed")
    return bytes(buf.tobytes())


def _swatch_rows(width_px: int, swatches: Sequence[tuple[str, tuple[int, int, int]]]) -> npt.NDArray[np.uint8]:
    """White rows of 22 px holding a 14 px square in each swatch's colour and its label, left to right, wrapped."""
    font, size = cv2.FONT_HERSHEY_SIMPLEX, 0.45
    placed: list[tuple[int, int, str, tuple[int, int, int]]] = []  # row, x, label, colour
    row, x = 0, 4
    for label, rgb in swatches:
        (tw, _), _ = cv2.getTextSize(label, font, size, 1)
        need = 14 + 4 + tw + 14
        if x > 4 and x + need > width_px:
            row, x = row + 1, 4
        placed.append((row, x, label, rgb))
        x += need
    out = np.full((22 * (row + 1), width_px, 3), 255, np.uint8)
    for r, x0, label, (red, green, blue) in placed:
        y0 = 22 * r + 4
        out[y0 : y0 + 14, x0 : x0 + 14] = (blue, green, red)
        cv2.putText(out, label, (x0 + 18, y0 + 12), font, size, (20, 20, 20), 1, cv2.LINE_AA)
    return out


def _draw_scale(bgr: npt.NDArray[np.uint8], m_per_px: float, north_up: bool) -> None:
    """A scale bar (and an "N" arrow when north is up) at the right end of an image's legend strip (its last
    28 rows), drawn in place."""
    h, w = bgr.shape[:2]
    length_m = scale_bar_length_m(w * m_per_px)
    n_px = max(round(length_m / m_per_px), 1)
    x1 = w - (34 if north_up else 8)
    x0, y = max(x1 - n_px, 0), h - 8
    ink = (20, 20, 20)
    cv2.rectangle(bgr, (x0, y - 4), (x1, y), ink, -1)
    label = _length_label(length_m)
    (tw, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
    cv2.putText(bgr, label, (max(x0 + (n_px - tw) // 2, 0), y - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, ink, 1, cv2.LINE_AA)
    if north_up:
        cv2.arrowedLine(bgr, (w - 14, h - 4), (w - 14, h - 24), ink, 2, cv2.LINE_AA, tipLength=0.35)
        cv2.putText(bgr, "N", (w - 32, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, ink, 1, cv2.LINE_AA)


def _scale_and_north(ax: Axes, extent: tuple[float, float, float, float], north_up: bool) -> None:
    """A scale bar in the lower left of a map panel and, when the grid is north up, a north arrow in its upper
    right (grid north: straight up)."""
    x0, x1, y0, y1 = extent
    length = scale_bar_length_m(x1 - x0)
    bx, by = x0 + 0.04 * (x1 - x0), y0 + 0.06 * (y1 - y0)
    ax.plot([bx, bx + length], [by, by], color="black", lw=3, solid_capstyle="butt", zorder=5)
    ax.annotate(
        _length_label(length),
        (bx + length / 2, by),
        xytext=(0, 3),
        textcoords="offset points",
        ha="center",
        va="bottom",
        fontsize=7,
        zorder=5,
    )
    if north_up:
        ax.annotate(
            "N",
            xy=(0.95, 0.95),
            xytext=(0.95, 0.78),
            xycoords="axes fraction",
            ha="center",
            va="top",
            fontsize=8,
            fontweight="bold",
            arrowprops={"arrowstyle": "-|>", "color": "black", "lw": 1.2},
            zorder=5,
        )


def layers_figure(
    views: Sequence[LayerView],
    geometry: MapGeometry,
    path_xy_m: npt.NDArray[np.float64] | None = None,
    title: str = "",
    *,
    crs: str | None = None,
) -> bytes:
    """Top views of the layers side by side on the same extent (x right, y up), with the driven path, a scale
    bar in each panel and, with ``crs`` (the geometry is gridded on that CRS: north up), easting/northing axes
    and a north arrow."""
    n = max(len(views), 1)
    extent = (geometry.x_min_m, geometry.x_max_m, geometry.y_min_m, geometry.y_max_m)
    aspect = (geometry.y_max_m - geometry.y_min_m) / max(geometry.x_max_m - geometry.x_min_m, 1e-9)
    # Long corridors read best stacked one per row; compact areas in a grid of up to 4 columns.
    cols = 1 if aspect < 0.35 else min(n, 2 if aspect < 0.8 else 4)
    rows = int(np.ceil(n / cols))
    panel_w = 12.0 / cols
    panel_h = panel_w * aspect + 0.9
    height_in = min(max(rows * panel_h, 2.5), 60)
    fig = Figure(figsize=(12.0, height_in))
    axes = fig.subplots(rows, cols, squeeze=False)
    # Fixed margins in inches (tick labels, axis labels, titles, each colour bar's labels before the next
    # column) instead of tight_layout, which measures every text by drawing the figure once more.
    top_in = 0.35 + (0.35 if title else 0.0)
    # a georeferenced panel's northing ticks have seven digits: more room on the left of each panel
    left_in, gap_in = (0.95, 1.6) if crs is not None else (0.65, 1.3)
    cell_w = (12.0 - left_in - 0.8 - (cols - 1) * gap_in) / cols
    cell_h = (height_in - 0.5 - top_in - (rows - 1) * 0.8) / rows
    fig.subplots_adjust(
        left=left_in / 12.0,
        right=1.0 - 0.8 / 12.0,
        bottom=0.5 / height_in,
        top=1.0 - top_in / height_in,
        wspace=gap_in / max(cell_w, 1e-3),
        hspace=0.8 / max(cell_h, 1e-3),
    )
    for ax, view in zip(axes.ravel(), views, strict=False):
        data = view.data
        if data.ndim == 3:
            alpha = np.all(data > 0, axis=-1) | np.any(data > 0, axis=-1)
            rgba = np.concatenate([data, (alpha * 255).astype(np.uint8)[..., None]], axis=-1)
            ax.imshow(rgba, extent=extent, origin="upper", interpolation="nearest")
        else:
            lo, hi = _robust_range(data)
            im = ax.imshow(
                np.ma.masked_invalid(data),
                extent=extent,
                origin="upper",
                interpolation="nearest",
                cmap=view.cmap,
                vmin=view.vmin if view.vmin is not None else lo,
                vmax=view.vmax if view.vmax is not None else hi,
            )
            fig.colorbar(im, ax=ax, shrink=0.8, label=view.unit, pad=0.01)
        if path_xy_m is not None and len(path_xy_m):
            ax.plot(path_xy_m[:, 0], path_xy_m[:, 1], color="white", lw=0.8, alpha=0.8)
            ax.plot(path_xy_m[:, 0], path_xy_m[:, 1], color="black", lw=0.4, ls="--", alpha=0.8)
        ax.set_title(view.name + (f" [{view.unit}]" if view.unit and data.ndim == 2 else ""), fontsize=10, y=1.0)
        if crs is None:
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
        else:
            # whole metres, few ticks: a UTM northing has seven digits
            ax.set_xlabel(f"easting [m] ({crs})")
            ax.set_ylabel("northing [m]")
            for axis in (ax.xaxis, ax.yaxis):
                axis.set_major_locator(MaxNLocator(4))
                axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:.0f}"))
            ax.tick_params(labelsize=7)
            ax.tick_params(axis="x", labelrotation=30)  # six-digit eastings side by side overlap in a narrow panel
        _scale_and_north(ax, extent, crs is not None)
        ax.set_facecolor("#dddddd")
        ax.set_aspect("equal")
    for ax in axes.ravel()[len(views) :]:
        ax.axis("off")
    if title:
        fig.suptitle(title, y=1.0 - 0.08 / height_in, va="top")
    return figure_png(fig)


def trajectory_figure(
    estimated_xy_m: npt.NDArray[np.float64],
    truth_xy_m: npt.NDArray[np.float64] | None = None,
    labels: tuple[str, str] = ("estimated", "truth"),
) -> bytes:
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    if truth_xy_m is not None and len(truth_xy_m):
        ax.plot(truth_xy_m[:, 0], truth_xy_m[:, 1], "k--", lw=1.2, label=labels[1])
    if len(estimated_xy_m):
        ax.plot(estimated_xy_m[:, 0], estimated_xy_m[:, 1], "-", color="tab:blue", lw=1.5, label=labels[0])
        ax.plot(*estimated_xy_m[0], "o", color="tab:green", label="start")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("vehicle trajectory (world = first vehicle pose)")
    fig.tight_layout()
    return figure_png(fig)


def decimate_min_max(
    t_s: npt.NDArray[np.float64], y: npt.NDArray[np.float64], n_bins: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """A long series cut to its envelope at ``n_bins`` columns: in each column the minimum and the maximum, in
    time order (what a line plot of every sample shows at that width). Short series (at most ``2 n_bins``
    samples) and series with NaN are returned as they are."""
    n = t_s.size
    if n <= 2 * n_bins or n_bins < 1 or not np.all(np.isfinite(y)):
        return t_s, y
    edges = np.linspace(0, n, n_bins + 1).astype(np.int64)
    starts = edges[:-1][np.diff(edges) > 0]
    ends = np.append(starts[1:], n)
    seg = np.repeat(np.arange(starts.size), ends - starts)
    # position of each column's min and max: first index per column of a lexicographic (column, value) order
    order_lo = np.lexsort((y, seg))
    order_hi = np.lexsort((-y, seg))
    i_lo, i_hi = order_lo[starts], order_hi[starts]
    idx = np.sort(np.stack([i_lo, i_hi], axis=1), axis=1).ravel()
    return t_s[idx], y[idx]


# Figure layout in inches, fixed instead of measured: tight_layout and bbox_inches="tight" each draw the whole
# figure once more to measure its text (three draws of 21 panels for the features figure, ~70 % of its time).
_PANEL_W_IN, _PANEL_H_IN = 4.0, 2.2
_LEFT_IN, _RIGHT_IN, _BOTTOM_IN, _TOP_IN, _TITLE_IN = 0.5, 0.12, 0.42, 0.25, 0.35
_WSPACE_IN, _HSPACE_IN = 0.45, 0.42
_FIGURE_DPI = 110


def time_series_figure(
    t_s: npt.NDArray[np.float64],
    series: Mapping[str, npt.NDArray[np.float64]],
    flags_s: Mapping[str, Sequence[float]] | None = None,
    truth_s: Sequence[float] = (),
    title: str = "",
    ncols: int = 3,
) -> bytes:
    """One small panel per series over time; vertical red lines at alarms, dashed black at true changes.

    A series longer than twice its panel's width in pixels is drawn as its per-pixel min/max envelope (the same
    picture as every sample; markers only where samples are sparse enough to be seen one by one)."""
    names = list(series)
    n = max(len(names), 1)
    rows = int(np.ceil(n / ncols))
    top_in = _TOP_IN + (_TITLE_IN if title else 0.0)
    width_in = _PANEL_W_IN * ncols
    height_in = _PANEL_H_IN * rows
    fig = Figure(figsize=(width_in, height_in), dpi=_FIGURE_DPI)
    axes = fig.subplots(rows, ncols, squeeze=False, sharex=True)
    panel_w_in = (width_in - _LEFT_IN - _RIGHT_IN - (ncols - 1) * _WSPACE_IN) / ncols
    panel_h_in = (height_in - _BOTTOM_IN - top_in - (rows - 1) * _HSPACE_IN) / rows
    fig.subplots_adjust(
        left=_LEFT_IN / width_in,
        right=1.0 - _RIGHT_IN / width_in,
        bottom=_BOTTOM_IN / height_in,
        top=1.0 - top_in / height_in,
        wspace=_WSPACE_IN / panel_w_in,
        hspace=_HSPACE_IN / panel_h_in,
    )
    t = np.asarray(t_s, dtype=np.float64)
    n_px = max(int(panel_w_in * _FIGURE_DPI), 1)
    for ax, name in zip(axes.ravel(), names, strict=False):
        tt, yy = decimate_min_max(t, np.asarray(series[name], dtype=np.float64), n_px)
        ax.plot(tt, yy, ".-" if tt.size == t.size else "-", ms=3, lw=0.8)
        for ts in truth_s:
            ax.axvline(ts, color="k", ls="--", lw=1)
        for ts in (flags_s or {}).get(name, []):
            ax.axvline(ts, color="tab:red", lw=1.2)
        # y given: the title stays at its default place without matplotlib measuring every tick label to see
        # whether it must move up (there are none on top here), a third of the figure's drawing time
        ax.set_title(name, fontsize=9, y=1.0)
        ax.tick_params(labelsize=7)
        ax.grid(True, alpha=0.3)
    for ax in axes.ravel()[len(names) :]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]", fontsize=8)
    if title:
        fig.suptitle(title, y=1.0 - 0.08 / height_in, va="top")
    return figure_png(fig, _FIGURE_DPI)


#: How each fix outcome is drawn in the GNSS figure (colour, marker, label).
_FIX_STYLE = {
    "used": ("tab:green", ".", "used"),
    "downweighted": ("tab:orange", "o", "down-weighted (Huber)"),
    "rejected": ("tab:red", "x", "rejected (gate)"),
    "reset": ("tab:purple", "D", "filter reset at it"),
    "alignment": ("tab:blue", ".", "alignment fit"),
    "georeference": ("tab:cyan", ".", "rigid georeference only"),
}


def gnss_figure(
    t_s: npt.NDArray[np.float64],
    fix_rank: npt.NDArray[np.int64],
    fix_names: Sequence[str],
    status: Sequence[str],
    residual_h_m: npt.NDArray[np.float64],
    sigma_h_m: npt.NDArray[np.float64],
    outages_s: Sequence[tuple[float, float]],
    align_s: float | None = None,
) -> bytes:
    """Two panels over time: each fix's type, and its horizontal residual against the fused trajectory with its
    claimed 1/2/3-sigma bands (sigma = the fix's horizontal DRMS); colour and marker say what the fusion did with
    it, grey spans are the outages (bridged by the odometry), a dotted line the alignment."""
    fig = Figure(figsize=(10.0, 5.2), dpi=_FIGURE_DPI)
    ax_type, ax_res = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [1, 2]})
    t = np.asarray(t_s, np.float64)
    st = np.asarray(status, dtype=object)
    order = np.argsort(t, kind="stable")
    for ax in (ax_type, ax_res):
        for a, b in outages_s:
            ax.axvspan(a, b, color="0.6", alpha=0.3, lw=0)
        if align_s is not None:
            ax.axvline(align_s, color="k", ls=":", lw=1)
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=7)
    others = ~np.isin(st, list(_FIX_STYLE))
    if others.any():
        ax_type.plot(t[others], fix_rank[others], "|", color="0.5", ms=6, label="not used (below min_fix, bad, ...)")
    for name, (colour, marker, label) in _FIX_STYLE.items():
        sel = st == name
        if sel.any():
            ax_type.plot(t[sel], fix_rank[sel], marker, color=colour, ms=3, ls="none", label=label)
            ax_res.plot(t[sel], residual_h_m[sel], marker, color=colour, ms=3, ls="none", label=label)
    ax_type.set_yticks(range(len(fix_names)), list(fix_names))
    ax_type.set_ylim(-0.5, len(fix_names) - 0.5)
    ax_type.set_title("fix type (colour: what the fusion did with it; grey: outages)", fontsize=9, y=1.0)
    ts, sig = t[order], np.asarray(sigma_h_m, np.float64)[order]
    for k, alpha in ((3, 0.08), (2, 0.12), (1, 0.18)):
        ax_res.fill_between(ts, 0.0, k * sig, color="tab:green", alpha=alpha, lw=0, step="mid")
    ax_res.plot([], [], "s", color="tab:green", alpha=0.3, label="1/2/3 sigma (claimed DRMS)")
    finite = residual_h_m[np.isfinite(residual_h_m)]
    if finite.size:
        top = max(float(np.percentile(finite, 99.5)), 3.0 * float(np.nanmedian(sigma_h_m)))
        ax_res.set_ylim(0.0, top * 1.1)
    ax_res.set_ylabel("horizontal residual [m]", fontsize=8)
    ax_res.set_xlabel("time [s]", fontsize=8)
    ax_res.legend(loc="upper right", fontsize=7, ncols=3)
    fig.tight_layout()
    return figure_png(fig, _FIGURE_DPI)
