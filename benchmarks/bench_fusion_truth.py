"""Accuracy of the thermal and VIS-NIR fusion on a simulated run, independent of stereo and odometry quality.

Uses the recording's thermal frames and VIS-NIR lines with the *truth* poses (``truth/poses.csv``) and the
*truth* disparity (``truth/disparity/*.npy``) of each stereo frame, so that only the fusion stages are measured:
frame association, motion compensation, thermal projection / z-buffer / radiometry, scan-line lookup, NDVI and
rasterisation. Layers are built on a ``--cell-m`` grid aligned with the truth grid; truth rasters are
block-averaged to it.

    .venv/bin/python benchmarks/bench_fusion_truth.py REC             # an existing simulated recording
    .venv/bin/python benchmarks/bench_fusion_truth.py --simulate OUT --duration-s 8    # simulate a short tour

Reports (issue 7 bars): thermal median absolute error where covered (<= 0.5 degC), manhole edge error in
cells (<= 1), NDVI mean absolute error (<= 0.05), coverage of the driven corridor (>= 90 %); coverage is given
for the whole corridor and for its part that lies beyond the first scan line (the first ~2.3 m of a run are
under and behind the vehicle when it starts, and no forward-looking sensor can see them).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from groundmap.eval.layers import manhole_edge_error
from groundmap.fusion.config import FusionConfig
from groundmap.fusion.spectral import ndvi
from groundmap.fusion.thermal import (
    left_motion_between,
    sample_thermal,
)
from groundmap.fusion.visnir import PixelPointIndex, VisNirPoints, project_lines
from groundmap.geometry import OutOfRange, Trajectory
from groundmap.io.folder import FolderRecording
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.layers import CellSpectra, rasterize_ndvi, rasterize_thermal
from groundmap.stereo.points import disparity_to_points, voxel_grid
from groundmap.stereo.rectify import StereoRectification
from groundmap.sync import nearest_within
from groundmap.types import Sensor

MANHOLE_LABEL = 4
HALF_WIDTH_M = 0.35  # half the chassis width (0.70 m)
HALF_LENGTH_M = 0.27
SCAN_AHEAD_M = 2.0


def read_truth_poses(path: Path) -> Trajectory:
    a = np.loadtxt(path, delimiter=",", skiprows=1)
    t = np.loadtxt(path, delimiter=",", skiprows=1, usecols=0, dtype=np.int64)
    return Trajectory.from_positions_quats(t, a[:, 1:4], a[:, [7, 4, 5, 6]])


def block_mean(a: np.ndarray, k: int, rows: int, cols: int) -> np.ndarray:
    b = a[: rows * k, : cols * k].astype(np.float64).reshape(rows, k, cols, k)
    with np.errstate(invalid="ignore"):
        return np.nanmean(b, axis=(1, 3)) if np.isnan(b).any() else b.mean(axis=(1, 3))


def corridor_mask(geom: MapGeometry, xy_path: np.ndarray, s_min_m: float = 0.0) -> np.ndarray:
    """Cells whose centre is within HALF_WIDTH_M of the path beyond arc length s_min_m (plus the footprint)."""
    from scipy.spatial import cKDTree

    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy_path, axis=0), axis=1))]
    keep = s >= s_min_m
    if not keep.any():
        return np.zeros(geom.shape, dtype=bool)
    dense_s = np.arange(s[keep][0], s[-1] + HALF_LENGTH_M, geom.cell_m / 2)
    # Extend by the front half of the footprint along the final heading.
    x = np.interp(np.minimum(dense_s, s[-1]), s, xy_path[:, 0])
    y = np.interp(np.minimum(dense_s, s[-1]), s, xy_path[:, 1])
    d_end = xy_path[-1] - xy_path[-2] if xy_path.shape[0] > 1 else np.array([1.0, 0.0])
    d_end = d_end / max(np.linalg.norm(d_end), 1e-9)
    over = np.maximum(dense_s - s[-1], 0.0)
    pts = np.column_stack([x + over * d_end[0], y + over * d_end[1]])
    X, Y = geom.centres()
    d, _ = cKDTree(pts).query(np.column_stack([X.ravel(), Y.ravel()]))
    return (d <= HALF_WIDTH_M).reshape(geom.shape)


def evaluate(
    rec_path: Path,
    cell_m: float = 0.05,
    stride: int = 2,
    max_frames: int | None = None,
    compensate_motion: bool = True,
    voxel_m: float = 0.0,
    splat_radius_px: int = 0,
) -> dict[str, Any]:
    t_start = time.perf_counter()
    rec = FolderRecording(rec_path)
    rig = rec.rig
    if rig is None or rig.stereo is None or rig.thermal is None or rig.visnir is None:
        raise SystemExit(f"{rec_path}: needs a rig with stereo, thermal and visnir sections")
    truth = rec.root / "truth"
    meta = yaml.safe_load((truth / "map.yaml").read_text(encoding="utf-8"))
    g_truth = MapGeometry.from_dict(meta["geometry"])
    k = max(1, round(cell_m / g_truth.cell_m))
    geom = MapGeometry(g_truth.x_min_m, g_truth.y_max_m, g_truth.cell_m * k, g_truth.rows // k, g_truth.cols // k)
    traj = read_truth_poses(truth / "poses.csv")
    vfl = rig.vehicle_from_left
    rect = StereoRectification.from_rig(rig.stereo)

    disp_index = np.loadtxt(truth / "disparity" / "index.csv", delimiter=",", skiprows=1, dtype=np.int64, ndmin=2)
    stereo_files = [truth / "disparity" / f"{s}.npy" for s in disp_index[:, 0]]
    stereo_t = disp_index[:, 0] + rig.clock_offset_ns(Sensor.STEREO)
    if max_frames is not None:
        stereo_files, stereo_t = stereo_files[:max_frames], stereo_t[:max_frames]
    thermal = list(rec.thermal_frames())
    thermal_t = np.array([f.t_ns for f in thermal], dtype=np.int64)
    cube, scale, wl = rec.visnir_cube()
    line_t = rec.streams["visnir"].t_ns + rig.clock_offset_ns(Sensor.VISNIR)
    line_to_stereo = nearest_within(line_t, stereo_t, FusionConfig().visnir_tolerance_ns)  # as the pipeline
    stereo_to_thermal = nearest_within(stereo_t, thermal_t, FusionConfig().thermal_tolerance_ns)

    th_world, th_temp, vis_parts = [], [], []
    h, w = rect.size_px[1], rect.size_px[0]
    sub = np.zeros((h, w), dtype=bool)
    sub[::stride, ::stride] = True
    for i, (f, t_st) in enumerate(zip(stereo_files, stereo_t, strict=True)):
        disp = np.load(f)
        disp = np.where(sub, disp, np.nan)
        pts_left, _ = disparity_to_points(rect, disp, max_depth_m=12.0)
        world_from_left = traj.interpolate([t_st], OutOfRange.CLAMP)[0] @ vfl
        j = int(stereo_to_thermal[i])
        if j >= 0:
            t_th = int(thermal_t[j]) if compensate_motion else int(t_st)
            motion = left_motion_between(traj, vfl, int(t_st), t_th)[0]
            pts_th = pts_left
            if voxel_m > 0:  # as the pipeline thins its clouds (in the vehicle frame) before the thermal lookup
                pts_veh, _, _ = voxel_grid(pts_left @ vfl[:3, :3].T + vfl[:3, 3], None, voxel_m)
                pts_th = (pts_veh - vfl[:3, 3]) @ vfl[:3, :3]
            s = sample_thermal(pts_th, thermal[j].counts.load(), rig.thermal, motion, splat_radius_px=splat_radius_px)
            keep = s.visible
            th_world.append(pts_th[keep] @ world_from_left[:3, :3].T + world_from_left[:3, 3])
            th_temp.append(s.temperature_degc[keep])
        lines = np.flatnonzero(line_to_stereo == i)
        if lines.size:
            raw_px, _ = rig.stereo.left.project(pts_left)
            index = PixelPointIndex(raw_px, pts_left)
            refl = np.asarray(cube[lines], dtype=np.float32) / np.float32(scale)
            t_lines = line_t[lines] if compensate_motion else np.full(lines.size, int(t_st), dtype=np.int64)
            vis_parts.append(
                project_lines(
                    t_lines, refl, int(t_st), index, None, rig.visnir, rig.stereo.left, traj, vfl, line_index=lines
                )
            )
    world_th = np.concatenate(th_world)
    temp = np.concatenate(th_temp)
    vis = VisNirPoints.concatenate(vis_parts) if vis_parts else VisNirPoints.empty(wl)
    thermal_layer = rasterize_thermal(geom, world_th, temp)
    ndvi_layer = rasterize_ndvi(geom, vis.world_m, ndvi(vis.spectra, vis.wavelengths_nm))
    cells = CellSpectra.from_points(geom, vis.world_m, vis.spectra, vis.wavelengths_nm)
    ndvi_cells = cells.ndvi()

    t_truth = block_mean(np.load(truth / "temperature_degc.npy"), k, geom.rows, geom.cols)
    n_truth = block_mean(np.load(truth / "ndvi.npy"), k, geom.rows, geom.cols)
    material = np.load(truth / "material.npy")
    manhole_frac = block_mean((material == MANHOLE_LABEL).astype(np.float32), k, geom.rows, geom.cols)

    t0, t1 = int(stereo_t[0]), int(stereo_t[-1])
    sel = (traj.t_ns >= t0) & (traj.t_ns <= t1)
    xy = traj.world_from_body[sel][:, :2, 3]
    corridor = corridor_mask(geom, xy)
    corridor_ahead = corridor_mask(geom, xy, SCAN_AHEAD_M + HALF_LENGTH_M)

    def coverage(layer: np.ndarray, mask: np.ndarray) -> float:
        return float(np.mean(np.isfinite(layer[mask]))) if mask.any() else float("nan")

    def err_stats(layer: np.ndarray, ref: np.ndarray) -> tuple[float, float, int]:
        ok = np.isfinite(layer) & np.isfinite(ref)
        e = np.abs(layer[ok] - ref[ok])
        return float(np.median(e)), float(np.mean(e)), int(ok.sum())

    th_med, th_mae, th_n = err_stats(thermal_layer, t_truth)
    th_med_c, _, _ = err_stats(np.where(corridor, thermal_layer, np.nan), t_truth)
    nd_med, nd_mae, nd_n = err_stats(ndvi_layer, n_truth)
    _, nd_mae_c, _ = err_stats(np.where(corridor, ndvi_layer, np.nan), n_truth)
    _, nd_cells_mae, _ = err_stats(ndvi_cells, n_truth)
    out: dict[str, Any] = {
        "recording": str(rec_path),
        "cell_m": geom.cell_m,
        "stereo_frames": len(stereo_files),
        "thermal_frames_used": int(np.count_nonzero(stereo_to_thermal >= 0)),
        "visnir_lines_used": int(np.count_nonzero(line_to_stereo >= 0)),
        "visnir_lines": int(line_t.size),
        "thermal_points": int(temp.size),
        "visnir_points": len(vis),
        "thermal_median_abs_err_degc": th_med,
        "thermal_mean_abs_err_degc": th_mae,
        "thermal_cells": th_n,
        "thermal_median_abs_err_corridor_degc": th_med_c,
        "ndvi_mean_abs_err": nd_mae,
        "ndvi_median_abs_err": nd_med,
        "ndvi_cells": nd_n,
        "ndvi_mean_abs_err_corridor": nd_mae_c,
        "ndvi_of_mean_spectrum_mean_abs_err": nd_cells_mae,
        "thermal_corridor_coverage": coverage(thermal_layer, corridor),
        "ndvi_corridor_coverage": coverage(ndvi_layer, corridor),
        "thermal_corridor_ahead_coverage": coverage(thermal_layer, corridor_ahead),
        "ndvi_corridor_ahead_coverage": coverage(ndvi_layer, corridor_ahead),
        **manhole_edge_error(thermal_layer, manhole_frac),
        "elapsed_s": time.perf_counter() - t_start,
    }
    return out


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", nargs="?", type=Path, help="a simulated recording folder (with truth/)")
    ap.add_argument("--simulate", type=Path, metavar="OUT", help="simulate a tour run into OUT first")
    ap.add_argument("--scenario", default="tour")
    ap.add_argument("--profile", default="demo")
    ap.add_argument("--duration-s", type=float, default=8.0)
    ap.add_argument("--cell-m", type=float, default=0.05)
    ap.add_argument("--stride", type=int, default=2, help="use every n-th truth-disparity pixel per axis")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument(
        "--no-motion",
        action="store_true",
        help="ablation: treat thermal frames and VIS-NIR lines as taken at the stereo stamp",
    )
    ap.add_argument(
        "--voxel-m",
        type=float,
        default=0.0,
        help="thin each cloud with a voxel grid before the thermal lookup, as the pipeline does",
    )
    ap.add_argument("--splat-px", type=int, default=0, help="z-buffer splat radius of the thermal lookup")
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    args = ap.parse_args(argv)
    rec = args.recording
    if args.simulate is not None:
        from groundmap.sim.simulate import simulate

        rec = simulate(
            args.simulate,
            scenario=args.scenario,
            duration_s=args.duration_s,
            profile=args.profile,
            overwrite=True,
            n_threads=1,
        )
    if rec is None:
        ap.error("give a recording or --simulate OUT")
    out = evaluate(
        Path(rec),
        args.cell_m,
        args.stride,
        args.max_frames,
        compensate_motion=not args.no_motion,
        voxel_m=args.voxel_m,
        splat_radius_px=args.splat_px,
    )
    for key, v in out.items():
        print(f"{key:42s} {v:.4f}" if isinstance(v, float) else f"{key:42s} {v}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2), encoding="utf-8")
    return out


if __name__ == "__main__":
    main()
