"""Stereo stage benchmark: ms per frame of each step, Mpix*disparities/s, SGBM modes and the ground band.

Input is the seeded synthetic ground scene of ``groundmap.stereo.synthetic`` (textured ground, a pole, a post
and a wall; exact truth), at demo (640x480) and paper (1600x1200) resolution. For each matcher variant it
prints the matching time, throughput, and bad-2 / density on ground and obstacle pixels separately, so the
banded search is measured against the full search on the same frames. "searched" is the share of (pixel,
disparity) candidates the search asks for relative to the full range; Mpix*disp/s divides those candidates by the
wall time; "cpu ms" is the process CPU time of all threads (the work done, steadier than wall time when the
machine is shared); "widened" counts strips re-matched with a wider range (winners at the band edge).
The point steps (disparity -> points, voxel grid, statistical filter, point-map merge) are timed on the
full-search frame as CPU ms, the compiled core's kernels against the numpy / pykdtree paths in the same run, and
the voxel grid straight from the disparity (what process() runs) against the per-pixel path it replaced (native
pixel_points then voxel_grid) in fresh memory, as in a run (the last results kept alive), bit for bit equal.

    .venv/bin/python benchmarks/bench_stereo.py            # demo + paper resolution
    .venv/bin/python benchmarks/bench_stereo.py --quick    # tiny input, for the smoke test

With ``--recording DIR`` it measures instead ``StereoProcessor.process`` as the pipeline calls it, on the stereo
frames of a recording (``groundmap simulate``): CPU and wall ms per step and per frame, the fresh-memory point
steps above on the recording's disparities, the default configuration
next to the previous one (k = 16 cKDTree outlier filter, no depth limit), and, when DIR/truth exists, the ground
height error at 1.75-2.25 m from the camera in the vehicle frame against the truth elevation, on the raw points
and on the voxelised cloud (``cloud_vehicle_m``, what the map is built from):

    .venv/bin/groundmap simulate /tmp/st2/gp4 --scenario grass-to-paved --duration-s 4
    .venv/bin/python benchmarks/bench_stereo.py --recording /tmp/st2/gp4 --frames 8
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from groundmap import native
from groundmap.eval.disparity import disparity_errors
from groundmap.mapping.pointmap import PointMap
from groundmap.native import voxel_average as native_voxel_average
from groundmap.stereo import (
    DisparitySearch,
    NativeSgm,
    StereoConfig,
    StereoProcessor,
    StereoResult,
    disparity_to_points,
    statistical_outlier_filter,
    voxel_grid,
)
from groundmap.stereo.points import PixelArrays, disparity_voxel_grid, pixel_points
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
        "3WAY band +-12 sym.": base.replace(
            ground_band=True, band_obstacle_height_m=0.0, band_above_px=12.0, band_below_px=12.0, band_edge_fraction=1.0
        ),
        "SGBM band": base.replace(mode="sgbm", ground_band=True),
        "native full": base.replace(backend="native-sgm"),
        "native band": base.replace(backend="native-sgm", ground_band=True),
    }


def run(width: int, height: int, repeat: int, modes: list[str] | None, max_disp: int) -> list[dict[str, Any]]:
    rig = demo_rig(width, height)
    t0 = time.perf_counter()
    pair = render_pair(rig, OBSTACLES, seed=7, supersample=2 if width <= 800 else 1)
    print(
        f"\n== {width}x{height}, max disparity {max_disp} px, scene rendered in "
        f"{time.perf_counter() - t0:.1f} s (ground {pair.ground_mask.mean():.0%}, "
        f"obstacles {pair.obstacle_mask.mean():.0%} of pixels)"
    )
    rows: list[dict[str, Any]] = []
    print(
        f"{'matcher':26s} {'ms':>8s} {'cpu ms':>8s} {'Mpix*disp/s':>12s} {'searched':>9s} {'gnd bad2':>9s} "
        f"{'gnd dens':>9s} {'obs bad2':>9s} {'obs dens':>9s} {'widened':>8s}"
    )
    ref_full = None
    for name, cfg in variants(max_disp).items():
        if modes is not None and name not in modes:
            continue
        proc = StereoProcessor(rig, cfg)
        left_r, right_r = proc.rect.rectify(pair.left, pair.right)
        ms, cpu_ms, disp = _best_ms_cpu(partial(proc.disparity, left_r, right_r), repeat)
        searched = proc.search.candidates() * width
        if isinstance(proc.backend, NativeSgm):  # per-pixel ranges (coarse pass included)
            searched = proc.backend.candidates
        if ref_full is None:
            ref_full = float(height * cfg.num_disparities * width)
        g = disparity_errors(disp, pair.disparity_px, mask=pair.ground_mask)
        o = disparity_errors(disp, pair.disparity_px, mask=pair.obstacle_mask)
        rate = searched / 1e6 / (ms / 1e3)
        widened = getattr(proc.backend, "strips_rematched", 0)
        rows.append(
            {
                "matcher": name,
                "ms": ms,
                "cpu_ms": cpu_ms,
                "mpix_disp_per_s": rate,
                "searched": searched / ref_full,
                "ground_bad2": g.bad_px_fraction,
                "ground_density": g.density,
                "obstacle_bad2": o.bad_px_fraction,
                "obstacle_density": o.density,
                "widened": widened,
            }
        )
        print(
            f"{name:26s} {ms:8.1f} {cpu_ms:8.1f} {rate:12.0f} {searched / ref_full:9.0%} {g.bad_px_fraction:9.2%} "
            f"{g.density:9.1%} {o.bad_px_fraction:9.2%} {o.density:9.1%} {widened:8d}"
        )

    by_name = {r["matcher"]: r for r in rows}
    ref = by_name.get("3WAY (default)")
    for name in ("native full", "native band"):
        if ref is not None and name in by_name:
            r = by_name[name]
            print(
                f"{name} vs 3WAY (default), same frame, {native.DEFAULT_THREADS} threads each: CPU ms "
                f"{r['cpu_ms']:.0f} vs {ref['cpu_ms']:.0f} (3WAY / native = {ref['cpu_ms'] / r['cpu_ms']:.2f}); "
                f"ground bad-2 {r['ground_bad2']:.2%} vs "
                f"{ref['ground_bad2']:.2%}, obstacle bad-2 {r['obstacle_bad2']:.2%} vs {ref['obstacle_bad2']:.2%}, "
                f"obstacle density {r['obstacle_density']:.1%} vs {ref['obstacle_density']:.1%}"
            )

    # per-step timings of the whole processor (default config) and the filter order
    proc = StereoProcessor(rig, StereoConfig(max_disparity_px=max_disp))
    ms_total, result = _best_ms(lambda: proc.process(pair.left, pair.right), repeat)
    steps = ", ".join(f"{k} {v:.1f}" for k, v in result.timings_ms.items())
    print(f"process() total {ms_total:.1f} ms per frame: {steps} (ms)")
    point_steps(proc, result, repeat)
    fresh_point_steps(proc, [result], rounds=max(3, repeat))
    for row in rows:
        row.update({"width": width, "height": height})
    return rows


def point_steps(proc: StereoProcessor, result: StereoResult, repeat: int) -> dict[str, float]:
    """CPU ms of each point step, the compiled core's kernel against the numpy / pykdtree path in the same run.

    pixels: disparity -> points (left and vehicle frame), colour, raw pixel, index (one threaded native pass vs
    pixels_with_depth + cv2.transform + numpy gathers); voxel: the open-addressing hash (uint8 colours read as
    they are) vs numpy's sort and the previous std::unordered_map kernel; filter: the exact grid k-NN vs pykdtree
    (same mask); merge: PointMap.add of the voxel cloud shifted 4 cm a frame over 8 frames (native tiles vs numpy).
    """
    cfg = proc.config
    cpu: dict[str, float] = {}

    def best(name: str, fn: Callable[[], Any]) -> Any:
        _, cpu[name], out = _best_ms_cpu(fn, repeat)
        return out

    d, img = result.disparity_px, result.left_rect
    pts = best("pixels native", lambda: pixel_points(proc.rect, d, img, cfg.max_depth_m, proc.vehicle_from_left))
    best("pixels numpy", partial(pixel_points, proc.rect, d, img, cfg.max_depth_m, proc.vehicle_from_left, "numpy"))
    p, rgb = pts.points_vehicle_m, pts.rgb
    vox, vox_rgb, count = best("voxel native", partial(voxel_grid, p, rgb, cfg.voxel_m, method="native"))
    best("voxel numpy", partial(voxel_grid, p, rgb, cfg.voxel_m, method="numpy"))
    best("voxel unordered_map", partial(native_voxel_average, p, rgb.astype(np.float32), cfg.voxel_m))
    k, r = cfg.outlier_k, cfg.outlier_std_ratio
    keep = best("filter native", partial(statistical_outlier_filter, vox, k, r, knn="native", workers=-1))
    keep_ref = best("filter pykdtree", partial(statistical_outlier_filter, vox, k, r, knn="pykdtree"))
    assert np.array_equal(keep, keep_ref), "native and pykdtree filters disagree"
    cloud, attrs = vox[keep], {"rgb": vox_rgb[keep], "count": count[keep]}
    for method in ("native", "numpy"):
        pm = PointMap(0.02, method=method)  # type: ignore[arg-type]
        pm.add(cloud, attrs)
        c0 = time.process_time()
        for i in range(1, 9):
            pm.add(cloud + np.array([0.04 * i, 0.0, 0.0]), attrs)
        cpu[f"merge {method}"] = (time.process_time() - c0) * 1e3 / 8
    print(f"point steps (CPU ms a frame, best of {repeat}): {p.shape[0]} points -> {vox.shape[0]} voxels")
    for step, old in (
        ("pixels", "numpy"),
        ("voxel", "numpy"),
        ("voxel", "unordered_map"),
        ("filter", "pykdtree"),
        ("merge", "numpy"),
    ):
        new_ms, old_ms = cpu[f"{step} native"], cpu[f"{step} {old}"]
        print(f"  {step:7s} native {new_ms:7.1f}  {old:14s} {old_ms:7.1f}  ratio {old_ms / max(new_ms, 1e-3):5.1f}x")
    total_new = sum(cpu[f"{s} native"] for s in ("pixels", "voxel", "filter", "merge"))
    total_old = cpu["pixels numpy"] + cpu["voxel unordered_map"] + cpu["filter pykdtree"] + cpu["merge numpy"]
    print(
        f"  all four native {total_new:.1f}, before (numpy pixels, unordered_map voxel, pykdtree, numpy merge) "
        f"{total_old:.1f}: ratio {total_old / max(total_new, 1e-3):.1f}x"
    )
    return cpu


def _per_pixel_path(proc: StereoProcessor, d: np.ndarray, img: np.ndarray) -> tuple[Any, ...]:
    pts = pixel_points(proc.rect, d, img, proc.config.max_depth_m, proc.vehicle_from_left)
    return pts, voxel_grid(pts.points_vehicle_m, pts.rgb, proc.config.voxel_m)


def _visnir_full(proc: StereoProcessor, d: np.ndarray, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = PixelArrays(proc.rect, d, img, proc.config.max_depth_m, proc.vehicle_from_left)
    return p.pixel_left_raw_px, p.points_left_m


def _visnir_band(proc: StereoProcessor, d: np.ndarray, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = PixelArrays(proc.rect, d, img, proc.config.max_depth_m, proc.vehicle_from_left)
    h = d.shape[0]
    return p.in_raw_rows(0.45 * h, 0.55 * h)


def fresh_point_steps(proc: StereoProcessor, frames: list[StereoResult], rounds: int = 3) -> dict[str, float]:
    """Median CPU ms a frame of the point steps in fresh memory, each output kept alive for a few more frames (a
    run holds results in its queues, so each frame's arrays are new pages, not malloc's recycled ones):

    per-pixel: native pixel_points (all five per-pixel arrays) then voxel_grid, what process() ran before;
    from disparity: disparity_voxel_grid, what it runs now (the same bits, asserted);
    VIS-NIR full / band: the two per-pixel arrays VIS-NIR fusion reads, computed on use (``PixelArrays``) for all
    valid pixels or only for the raw rows of a 10 % band (``PixelArrays.in_raw_rows``).
    """
    cfg = proc.config
    held: list[Any] = []
    cpu: dict[str, list[float]] = {"per-pixel": [], "from disparity": [], "VIS-NIR full": [], "VIS-NIR band": []}

    def timed(name: str, fn: Callable[[], Any]) -> Any:
        c0 = time.process_time()
        out = fn()
        cpu[name].append((time.process_time() - c0) * 1e3)
        held.append(out)
        del held[:-12]
        return out

    for _ in range(rounds):
        for res in frames:
            d, img = res.disparity_px, res.left_rect
            old = timed("per-pixel", partial(_per_pixel_path, proc, d, img))[1]
            new = timed(
                "from disparity",
                partial(disparity_voxel_grid, proc.rect, d, img, cfg.max_depth_m, proc.vehicle_from_left, cfg.voxel_m),
            )
            assert all(np.array_equal(a, b) for a, b in zip(old, new[:3], strict=True)), "fused grid differs"
            timed("VIS-NIR full", partial(_visnir_full, proc, d, img))
            timed("VIS-NIR band", partial(_visnir_band, proc, d, img))
    med = {k: float(np.median(v)) for k, v in cpu.items()}
    print(
        f"point steps in fresh memory (CPU ms a frame, median of {rounds} x {len(frames)}): per-pixel path "
        f"{med['per-pixel']:.1f}, voxel grid from the disparity {med['from disparity']:.1f} (same bits; ratio "
        f"{med['per-pixel'] / max(med['from disparity'], 1e-3):.1f}x); VIS-NIR's two per-pixel arrays on use: all "
        f"pixels {med['VIS-NIR full']:.1f}, a 10 % band of raw rows {med['VIS-NIR band']:.1f}"
    )
    return med


class _Truth:
    """A recording's truth (``groundmap.sim``): rig, elevation raster, poses and per-frame truth disparities."""

    def __init__(self, rec: Path) -> None:
        import yaml
        from scipy.ndimage import map_coordinates

        from groundmap.geometry import Trajectory
        from groundmap.mapping.grid import MapGeometry

        t = rec / "truth"
        self.geometry = MapGeometry.from_dict(yaml.safe_load((t / "map.yaml").read_text())["geometry"])
        self.elevation_m = np.load(t / "elevation_m.npy")
        rows = np.loadtxt(t / "poses.csv", delimiter=",", skiprows=1)
        t_ns = np.loadtxt(t / "poses.csv", delimiter=",", skiprows=1, usecols=0, dtype=np.int64)
        self.traj = Trajectory.from_positions_quats(t_ns, rows[:, 1:4], np.c_[rows[:, 7], rows[:, 4:7]])
        index = np.loadtxt(t / "disparity" / "index.csv", delimiter=",", skiprows=1, dtype=np.int64).reshape(-1, 2)
        self.t_ns = {int(a): int(b) for a, b in index}
        self.rec = rec
        self._interp = map_coordinates

    def elevation_at(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        g = self.geometry
        col = (x_m - g.x_min_m) / g.cell_m - 0.5
        row = (g.y_max_m - y_m) / g.cell_m - 0.5
        return np.asarray(self._interp(self.elevation_m, [row, col], order=1, mode="nearest"))

    def height_errors(self, stamp: int, proc: StereoProcessor, res: StereoResult) -> tuple[np.ndarray, np.ndarray]:
        """Height minus truth elevation (m) of ground points 1.75-2.25 m (horizontal) from the left camera:
        raw points, and voxels of the cloud made only of ground pixels (truth point within 3 cm of the terrain)."""
        from groundmap.geometry import transform_points

        world_from_vehicle = self.traj.interpolate([self.t_ns[stamp]])[0]
        truth_d = np.load(self.rec / "truth" / "disparity" / f"{stamp}.npy")
        p_left, idx = disparity_to_points(proc.rect, truth_d)
        pw = transform_points(world_from_vehicle @ proc.vehicle_from_left, p_left)
        ground = np.zeros(truth_d.size, bool)
        ground[idx[np.abs(pw[:, 2] - self.elevation_at(pw[:, 0], pw[:, 1])) < 0.03]] = True
        cam = proc.vehicle_from_left[:3, 3]
        cfg = proc.config

        def dz_at_2m(p: np.ndarray, sel: np.ndarray) -> np.ndarray:
            rng = np.hypot(p[:, 0] - cam[0], p[:, 1] - cam[1])
            q = transform_points(world_from_vehicle, p[sel & (rng > 1.75) & (rng < 2.25)])
            return np.asarray(q[:, 2] - self.elevation_at(q[:, 0], q[:, 1]))

        g = ground[res.pixel_index]
        raw = dz_at_2m(res.points_vehicle_m, g)
        # the processor's cloud again, carrying each voxel's ground fraction: same voxels, same filter
        vox, frac, _ = voxel_grid(res.points_vehicle_m, g.astype(np.float32), cfg.voxel_m)
        if cfg.outlier_k:
            keep = statistical_outlier_filter(vox, cfg.outlier_k, cfg.outlier_std_ratio, knn=cfg.outlier_knn)
            vox, frac = vox[keep], frac[keep]
        return raw, dz_at_2m(vox, frac[:, 0] == 1.0)


def run_recording(rec: Path, n_frames: int, repeat: int, block_size_px: int | None) -> dict[str, Any]:
    """process() per frame on a recording's stereo pairs; height error at 2 m when it has truth."""
    from groundmap.io.images import read_image
    from groundmap.rig import Rig

    has_truth = (rec / "truth" / "disparity" / "index.csv").is_file()
    truth = _Truth(rec) if has_truth else None
    rig = Rig.load(rec / "truth" / "rig.yaml" if has_truth else rec / "rig.yaml")
    if truth is not None:
        stamps = sorted(truth.t_ns)[:n_frames]
    else:
        stamps = sorted(int(p.stem) for p in (rec / "cam0" / "data").glob("*.png"))[:n_frames]
    pairs = [
        (st, read_image(rec / "cam0" / "data" / f"{st}.png"), read_image(rec / "cam1" / "data" / f"{st}.png"))
        for st in stamps
    ]
    base = StereoConfig() if block_size_px is None else StereoConfig(block_size_px=block_size_px)
    configs = {
        "default": base,
        "previous (k 16 cKDTree, no depth limit)": base.replace(outlier_k=16, max_depth_m=None, outlier_knn="scipy"),
    }
    w, h = rig.stereo.left.size_px if rig.stereo is not None else (0, 0)
    print(f"\n== {rec} ({w}x{h}), {len(pairs)} frames, best of {repeat} per frame")
    out: dict[str, Any] = {}
    for name, cfg in configs.items():
        proc = StereoProcessor(rig, cfg)
        cpu, wall, steps, raw, cloud, n_pts, n_cloud, results = [], [], [], [], [], [], [], []
        for st, left, right in pairs:
            best: tuple[float, float, StereoResult] | None = None
            for _ in range(repeat):
                c0, t0 = time.process_time(), time.perf_counter()
                res = proc.process(left, right)
                c, t = (time.process_time() - c0) * 1e3, (time.perf_counter() - t0) * 1e3
                if best is None or c < best[0]:
                    best = (c, t, res)
            assert best is not None
            cpu.append(best[0])
            wall.append(best[1])
            results.append(best[2])
            steps.append(best[2].cpu_ms)
            n_pts.append(best[2].n_points)
            n_cloud.append(best[2].cloud_vehicle_m.shape[0])
            if truth is not None:
                a, b = truth.height_errors(st, proc, best[2])
                raw.append(a)
                cloud.append(b)
        step_cpu = {k: float(np.median([s.get(k, np.nan) for s in steps])) for k in steps[0]}
        print(
            f"{name}: process() CPU ms per frame median {np.median(cpu):.0f} (min {min(cpu):.0f}, "
            f"max {max(cpu):.0f}), wall median {np.median(wall):.0f}; {np.median(n_pts):.0f} points -> "
            f"{np.median(n_cloud):.0f} in the cloud; step CPU ms (median): "
            + ", ".join(f"{k} {v:.1f}" for k, v in step_cpu.items())
        )
        row: dict[str, Any] = {"cpu_ms": float(np.median(cpu)), "wall_ms": float(np.median(wall)), "steps": step_cpu}
        if name == "default":
            row["fresh_point_steps"] = fresh_point_steps(proc, results, rounds=max(1, repeat))
        if truth is not None:
            for label, errs in (("raw points", raw), ("voxel cloud", cloud)):
                per = [float(np.sqrt(np.mean(e**2))) * 100 for e in errs if e.size]
                allz = np.concatenate(errs)
                rms = float(np.sqrt(np.mean(allz**2))) * 100
                print(
                    f"  height error at 1.75-2.25 m, {label}: RMS {rms:.2f} cm (per frame {min(per):.2f}-"
                    f"{max(per):.2f}), median {np.median(allz) * 1e3:+.1f} mm, median |dz| "
                    f"{np.median(np.abs(allz)) * 100:.2f} cm, n = {allz.size} -> "
                    f"{'meets' if rms <= 1.0 else 'misses'} the 1 cm bar"
                )
                row[label] = rms
        out[name] = row
    return out


def run_middlebury(repeat: int) -> None:
    """The vendored Middlebury Motorcycle pair, full search: OpenCV default vs native-sgm (bad-2, density, CPU)."""
    from groundmap.stereo.backends import OpenCvSgbm

    mb = Path(__file__).resolve().parents[1] / "tests" / "data" / "middlebury_motorcycle"
    left = cv2.cvtColor(cv2.imread(str(mb / "motorcycle_left.png")), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(str(mb / "motorcycle_right.png")), cv2.COLOR_BGR2RGB)
    gt = np.load(mb / "motorcycle_disp.npz")["arr_0"]
    cfg = StereoConfig()
    search = DisparitySearch.full(left.shape[0], cfg)
    print(f"\n== Middlebury Motorcycle {left.shape[1]}x{left.shape[0]}, full search {cfg.num_disparities} px")
    for name, backend in (
        ("3WAY (default)", OpenCvSgbm(cfg)),
        ("native full", NativeSgm(cfg.replace(backend="native-sgm"))),
    ):
        _, cpu_ms, d = _best_ms_cpu(partial(backend.compute, left, right, search), repeat)
        e = disparity_errors(d, gt)
        print(
            f"{name:16s} cpu ms {cpu_ms:7.1f}  bad-2 {e.bad_px_fraction:.2%}  density {e.density:.1%}  "
            f"EPE {e.epe_px:.3f}"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny 160x120 input, one repetition (smoke test)")
    ap.add_argument("--repeat", type=int, default=3, help="repetitions per measurement (the best is kept)")
    ap.add_argument("--mode", action="append", help="only this matcher variant (repeatable)")
    ap.add_argument("--recording", type=Path, help="measure process() on this recording's stereo frames instead")
    ap.add_argument("--frames", type=int, default=8, help="with --recording: first N frames (with truth if any)")
    ap.add_argument("--block-size-px", type=int, help="with --recording: matcher block size override")
    args = ap.parse_args(argv)
    cv2.setNumThreads(native.DEFAULT_THREADS)  # OpenCV and the native matcher on the same thread count
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"load average {load:.1f} on {os.cpu_count()} cores (timings scale with it; numbers are best of "
        f"{1 if args.quick else args.repeat})"
    )
    if args.recording is not None:
        run_recording(args.recording, args.frames, 1 if args.quick else args.repeat, args.block_size_px)
        return 0
    if args.quick:
        run(160, 120, 1, args.mode, 32)
        run_middlebury(1)
        return 0
    run_middlebury(args.repeat)
    run(640, 480, args.repeat, args.mode, 64)
    run(1600, 1200, max(1, args.repeat - 1), args.mode, 160)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
