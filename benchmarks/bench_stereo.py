"""Stereo stage benchmark: ms per frame of each step, Mpix*disparities/s, SGBM modes and the ground band.

Input is the seeded synthetic ground scene of ``groundmap.stereo.synthetic`` (textured ground, a pole, a post
and a wall; exact truth), at demo (640x480) and paper (1600x1200) resolution. For each matcher variant it
prints the matching time, throughput, and bad-2 / density on ground and obstacle pixels separately, so the
banded search is measured against the full search on the same frames. "searched" is the share of (pixel,
disparity) candidates the search asks for relative to the full range; Mpix*disp/s divides those candidates by the
wall time; "cpu ms" is the process CPU time of all threads (the work done, steadier than wall time when the
machine is shared); "widened" counts strips re-matched with a wider range (winners at the band edge).
The point steps (triangulation, voxel grid native vs numpy, statistical filter after vs without the voxel
grid) are timed on the full-search cloud.

    .venv/bin/python benchmarks/bench_stereo.py            # demo + paper resolution
    .venv/bin/python benchmarks/bench_stereo.py --quick    # tiny input, for the smoke test
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from groundmap.stereo import (
    StereoConfig,
    StereoProcessor,
    disparity_errors,
    disparity_to_points,
    statistical_outlier_filter,
    voxel_grid,
)
from groundmap.stereo.synthetic import Box, demo_rig, render_pair

OBSTACLES = (Box(2.6, 2.8, -0.45, -0.25, 1.4), Box(2.2, 2.3, 0.35, 0.45, 0.7), Box(5.0, 5.3, -3.0, 3.0, 2.0))


def _best_ms(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    ms, _, out = _best_ms_cpu(fn, repeat)
    return ms, out


def _best_ms_cpu(fn: Callable[[], Any], repeat: int) -> tuple[float, float, Any]:
    """Best wall-clock ms, best process CPU ms (all threads: the work, less sensitive to a loaded machine)."""
    best, best_cpu, out = np.inf, np.inf, None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, (time.perf_counter() - t0) * 1e3)
        best_cpu = min(best_cpu, (time.process_time() - c0) * 1e3)
    return best, best_cpu, out


def variants(max_disp: int) -> dict[str, StereoConfig]:
    base = StereoConfig(max_disparity_px=max_disp)
    return {
        "SGBM": base.replace(mode="sgbm"),
        "HH": base.replace(mode="hh"),
        "3WAY (default)": base,
        "3WAY band": base.replace(ground_band=True),
        "3WAY band, no widening": base.replace(ground_band=True, band_edge_fraction=1.0),
        "3WAY band+roi": base.replace(ground_band=True, ground_roi=True),
        "3WAY band +-12 sym.": base.replace(ground_band=True, band_obstacle_height_m=0.0, band_above_px=12.0,
                                            band_below_px=12.0, band_edge_fraction=1.0),
        "SGBM band": base.replace(mode="sgbm", ground_band=True),
    }


def run(width: int, height: int, repeat: int, modes: list[str] | None, max_disp: int) -> list[dict[str, Any]]:
    rig = demo_rig(width, height)
    t0 = time.perf_counter()
    pair = render_pair(rig, OBSTACLES, seed=7, supersample=2 if width <= 800 else 1)
    print(f"\n== {width}x{height}, max disparity {max_disp} px, scene rendered in "
          f"{time.perf_counter() - t0:.1f} s (ground {pair.ground_mask.mean():.0%}, "
          f"obstacles {pair.obstacle_mask.mean():.0%} of pixels)")
    rows: list[dict[str, Any]] = []
    print(f"{'matcher':26s} {'ms':>8s} {'cpu ms':>8s} {'Mpix*disp/s':>12s} {'searched':>9s} {'gnd bad2':>9s} "
          f"{'gnd dens':>9s} {'obs bad2':>9s} {'obs dens':>9s} {'widened':>8s}")
    ref_full = None
    for name, cfg in variants(max_disp).items():
        if modes is not None and name not in modes:
            continue
        proc = StereoProcessor(rig, cfg)
        left_r, right_r = proc.rect.rectify(pair.left, pair.right)
        ms, cpu_ms, disp = _best_ms_cpu(lambda proc=proc, a=left_r, b=right_r: proc.disparity(a, b), repeat)
        searched = proc.search.candidates() * width
        if ref_full is None:
            ref_full = float(height * cfg.num_disparities * width)
        g = disparity_errors(disp, pair.disparity_px, mask=pair.ground_mask)
        o = disparity_errors(disp, pair.disparity_px, mask=pair.obstacle_mask)
        rate = searched / 1e6 / (ms / 1e3)
        widened = getattr(proc.backend, "strips_rematched", 0)
        rows.append({"matcher": name, "ms": ms, "cpu_ms": cpu_ms, "mpix_disp_per_s": rate,
                     "searched": searched / ref_full,
                     "ground_bad2": g.bad_px_fraction, "ground_density": g.density,
                     "obstacle_bad2": o.bad_px_fraction, "obstacle_density": o.density, "widened": widened})
        print(f"{name:26s} {ms:8.1f} {cpu_ms:8.1f} {rate:12.0f} {searched / ref_full:9.0%} {g.bad_px_fraction:9.2%} "
              f"{g.density:9.1%} {o.bad_px_fraction:9.2%} {o.density:9.1%} {widened:8d}")

    # per-step timings of the whole processor (default config) and the filter order
    proc = StereoProcessor(rig, StereoConfig(max_disparity_px=max_disp))
    ms_total, result = _best_ms(lambda: proc.process(pair.left, pair.right), repeat)
    steps = ", ".join(f"{k} {v:.1f}" for k, v in result.timings_ms.items())
    print(f"process() total {ms_total:.1f} ms per frame: {steps} (ms)")
    ms_pts, _ = _best_ms(lambda: disparity_to_points(proc.rect, result.disparity_px), repeat)
    p = result.points_vehicle_m
    rgb = result.rgb
    cfg = proc.config
    line = [f"points: {p.shape[0]} raw -> {result.cloud_vehicle_m.shape[0]} filtered; triangulate {ms_pts:.1f} ms"]
    for method in ("native", "numpy"):
        try:
            ms_v, (vox, _, _) = _best_ms(lambda m=method: voxel_grid(p, rgb, cfg.voxel_m, method=m), repeat)
            line.append(f"voxel {method} {ms_v:.1f} ms ({vox.shape[0]} voxels)")
        except Exception as err:  # native core not built
            line.append(f"voxel {method} unavailable ({type(err).__name__})")
    vox = voxel_grid(p, rgb, cfg.voxel_m)[0]
    ms_sv, _ = _best_ms(lambda: statistical_outlier_filter(vox, cfg.outlier_k, cfg.outlier_std_ratio), repeat)
    line.append(f"statistical filter after voxel {ms_sv:.1f} ms")
    raw_sub = p if p.shape[0] <= 400_000 else p[:: max(1, p.shape[0] // 400_000)]
    ms_sr, _ = _best_ms(lambda: statistical_outlier_filter(raw_sub, cfg.outlier_k, cfg.outlier_std_ratio), 1)
    line.append(f"on {raw_sub.shape[0]} raw points {ms_sr:.0f} ms")
    print("; ".join(line))
    for row in rows:
        row.update({"width": width, "height": height})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny 160x120 input, one repetition (smoke test)")
    ap.add_argument("--repeat", type=int, default=3, help="repetitions per measurement (the best is kept)")
    ap.add_argument("--mode", action="append", help="only this matcher variant (repeatable)")
    args = ap.parse_args(argv)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average {load:.1f} on {os.cpu_count()} cores (timings scale with it; numbers are best of "
          f"{1 if args.quick else args.repeat})")
    if args.quick:
        run(160, 120, 1, args.mode, 32)
        return 0
    run(640, 480, args.repeat, args.mode, 64)
    run(1600, 1200, max(1, args.repeat - 1), args.mode, 160)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
