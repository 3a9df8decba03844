"""Speed (and, on simulated runs, accuracy) of the stereo visual odometry alone.

Images are loaded and rectified first; only ``StereoOdometry.update`` is timed, frame by frame, so the number is
the VO's own rate (rectification is shared with stereo matching in the pipeline and measured there).

    .venv/bin/python benchmarks/bench_odometry.py runs/tour              # a recording (e.g. groundmap simulate)
    .venv/bin/python benchmarks/bench_odometry.py runs/tour --frames 60  # the first 60 pairs only
    .venv/bin/python benchmarks/bench_odometry.py                        # synthetic 640x480 sequence
    .venv/bin/python benchmarks/bench_odometry.py --quick                # tiny synthetic run (the smoke test)
    .venv/bin/python benchmarks/bench_odometry.py runs/gp --map          # also the merged point map's bars
    .venv/bin/python benchmarks/bench_odometry.py --paper                # paper profile: 1600x1200, 7.5 Hz
    .venv/bin/python benchmarks/bench_odometry.py --paper --against bucket_px=24 klt_single_level_seed_px=0

``--paper``: a 4 s (``--duration-s``) paper-profile ``grass-to-paved`` recording (1600x1200 stereo at 7.5 Hz, seed
7), simulated once and cached in ``$XDG_CACHE_HOME/groundmap/bench_odometry`` (keyed by the simulator's source).

``--against KEY=VALUE ...``: a second :class:`~groundmap.odometry.OdometryConfig` (the defaults with these fields
changed) runs on the same frames in the same process, interleaved frame by frame with the default one so both see
the same machine load; prints both CPU times per frame, their ratio and both accuracies.

``--map`` (simulated runs): every frame's truth disparity (every 2nd pixel), placed with the VO poses, merged
into a :class:`~groundmap.mapping.pointmap.PointMap` (1 cm cells); prints the map size against the distance
driven, the merge time, and the height spread of the map points within 2 cm cells on paved ground
(``truth/material.npy``).

Prints frames/s (median and mean per-frame time), the machine's load average (the machine is shared: a high
load slows everything), the CPU time per frame (all threads; what the VO costs whatever the load), the health
counts, and when the recording has ``truth/poses.tum`` the KITTI-style
relative errors over 2, 4, 6, 8, 10 m (shorter lengths for short runs).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

import groundmap
from groundmap.calib.board import to_gray_u8
from groundmap.eval.trajectory import DEFAULT_LENGTHS_M, relative_errors
from groundmap.geometry import Trajectory
from groundmap.io.tum import read_tum
from groundmap.odometry import OdometryConfig, StereoOdometry, SyntheticSequence
from groundmap.stereo.rectify import StereoRectification


def load_recording(
    path: Path, frames: int | None
) -> tuple[StereoRectification, np.ndarray, list[tuple[int, np.ndarray, np.ndarray]], Trajectory | None]:
    from groundmap.errors import RigError
    from groundmap.io.folder import FolderRecording

    rec = FolderRecording(path)
    if rec.rig is None or rec.rig.stereo is None:
        raise RigError(f"{path}: no rig with a stereo section")
    rect = StereoRectification.from_rig(rec.rig.stereo)
    pairs = []
    for k, pair in enumerate(rec.stereo_pairs()):
        if frames is not None and k >= frames:
            break
        left, right = rect.rectify(to_gray_u8(pair.left.load()), to_gray_u8(pair.right.load()))
        pairs.append((pair.t_ns, left, right))
    truth_file = rec.root / "truth" / "poses.tum"
    truth = read_tum(truth_file) if truth_file.is_file() else None
    return rect, rec.rig.vehicle_from_left, pairs, truth


def paper_recording(duration_s: float, seed: int = 7) -> Path:
    """A paper-profile grass-to-paved recording, simulated once and cached (keyed by the simulator's source)."""
    from groundmap.sim import simulate

    h = hashlib.sha256(groundmap.__version__.encode())
    for f in sorted((Path(groundmap.__file__).parent / "sim").rglob("*.py")):
        h.update(f.read_bytes())
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "groundmap" / "bench_odometry"
    target = cache / f"grass-to-paved_paper_{duration_s:g}s_seed{seed}_{h.hexdigest()[:12]}"
    if (target / "rig.yaml").is_file():
        return target
    cache.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    simulate(partial, scenario="grass-to-paved", duration_s=duration_s, profile="paper", seed=seed, overwrite=True)
    partial.rename(target)  # a half-written recording is never taken for a cached one
    return target


def config_with(pairs: Sequence[str]) -> OdometryConfig:
    """The default config with ``KEY=VALUE`` fields changed (values parsed as the field's type)."""
    default = OdometryConfig()
    changes: dict[str, object] = {}
    for item in pairs:
        key, _, value = item.partition("=")
        if not hasattr(default, key):
            raise SystemExit(f"--against: OdometryConfig has no field {key!r}")
        old = getattr(default, key)
        changes[key] = value.lower() in ("1", "true", "yes") if isinstance(old, bool) else type(old)(value)
    return OdometryConfig(**changes)


def kitti(truth: Trajectory, est: Trajectory) -> str:
    path_m = float(np.sum(np.linalg.norm(np.diff(est.world_from_body[:, :3, 3], axis=0), axis=1)))
    lengths = tuple(L for L in DEFAULT_LENGTHS_M if path_m > L) or (max(path_m / 2, 1e-3),)
    err = relative_errors(truth, est, lengths_m=lengths)
    return (
        f"KITTI-style over {lengths} m: translation {err.translation_pct:.4f} %, rotation "
        f"{err.rotation_deg_per_m:.5f} deg/m ({err.n_pairs} pairs)"
    )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", nargs="?", type=Path, help="recording folder (default: a synthetic sequence)")
    ap.add_argument("--frames", type=int, default=None, help="use only the first N stereo pairs")
    ap.add_argument("--quick", action="store_true", help="tiny synthetic run for the smoke test")
    ap.add_argument("--map", action="store_true", help="merge truth-disparity clouds with the VO poses (sim runs)")
    ap.add_argument("--paper", action="store_true", help="a cached paper-profile recording (1600x1200, 7.5 Hz)")
    ap.add_argument("--duration-s", type=float, default=4.0, help="--paper: recording length (default 4 s)")
    ap.add_argument("--against", nargs="+", metavar="KEY=VALUE", help="also run this config, interleaved, as a ratio")
    args = ap.parse_args(argv)

    truth: Trajectory | None
    if args.paper and args.recording is None:
        args.recording = paper_recording(args.duration_s)
    if args.recording is not None:
        rect, vehicle_from_left, pairs, truth = load_recording(args.recording, args.frames)
        what = str(args.recording)
    else:
        if args.quick:
            seq = SyntheticSequence.make(
                duration_s=4 / 7.5,
                rate_hz=7.5,
                width_px=160,
                height_px=120,
                focal_px=140.0,
                baseline_m=0.08,
                speed_mps=0.8,
            )
        else:
            seq = SyntheticSequence.make(
                duration_s=(args.frames or 30) / 7.5,
                rate_hz=7.5,
                width_px=640,
                height_px=480,
                focal_px=560.0,
                baseline_m=0.04,
                speed_mps=0.8,
            )
        rect, vehicle_from_left, truth = seq.rectification, seq.vehicle_from_left, seq.truth
        pairs = list(seq.pairs())
        what = f"synthetic {rect.size_px[0]}x{rect.size_px[1]}"
    vo = StereoOdometry(rect, vehicle_from_left, OdometryConfig())
    other = StereoOdometry(rect, vehicle_from_left, config_with(args.against)) if args.against else None
    dt_s = []
    cpu_s, other_cpu_s = 0.0, 0.0
    for t_ns, left, right in pairs:
        t0, c0 = time.perf_counter(), time.process_time()
        vo.update(t_ns, left, right)
        dt_s.append(time.perf_counter() - t0)
        cpu_s += time.process_time() - c0
        if other is not None:  # interleaved: both configurations see the same load on this shared machine
            c0 = time.process_time()
            other.update(t_ns, left, right)
            other_cpu_s += time.process_time() - c0
    cpu_per_frame_s = cpu_s / max(len(pairs), 1)
    d = np.asarray(dt_s[1:] or dt_s)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"odometry on {what}: {len(pairs)} frames, {rect.size_px[0]}x{rect.size_px[1]}")
    print(
        f"  {1.0 / np.median(d):.1f} frames/s (median {1e3 * np.median(d):.1f} ms, mean {1e3 * d.mean():.1f} ms "
        f"per frame); load average {load:.2f} on {os.cpu_count()} cores"
    )
    print(
        f"  CPU time {1e3 * cpu_per_frame_s:.1f} ms per frame, all threads together "
        f"({1.0 / max(cpu_per_frame_s, 1e-9):.1f} frames per CPU-second)"
    )
    print(
        f"  health: {vo.health()}; mean inliers "
        f"{np.mean([s.n_inliers for s in vo.steps[1:]] or [0]):.0f}, mean RMS "
        f"{np.nanmean([s.rms_px for s in vo.steps[1:]] or [np.nan]):.3f} px"
    )
    if truth is not None and len(pairs) > 2:
        print(f"  {kitti(truth, vo.result())}")
    if other is not None:
        other_per_frame_s = other_cpu_s / max(len(pairs), 1)
        print(
            f"  against {' '.join(args.against)}: CPU time {1e3 * other_per_frame_s:.1f} ms per frame "
            f"({other_per_frame_s / max(cpu_per_frame_s, 1e-12):.2f} x the default's, same frames, interleaved); "
            f"health {other.health()}"
        )
        if truth is not None and len(pairs) > 2:
            print(f"  against: {kitti(truth, other.result())}")
    if args.map and args.recording is not None:
        map_bars(args.recording, rect, vehicle_from_left, pairs, vo.result(), truth)
    return 0


def map_bars(
    root: Path,
    rect: StereoRectification,
    vehicle_from_left: np.ndarray,
    pairs: list[tuple[int, np.ndarray, np.ndarray]],
    est: Trajectory,
    truth: Trajectory | None,
) -> None:
    import yaml

    from groundmap.geometry import transform_points
    from groundmap.mapping.grid import MapGeometry
    from groundmap.mapping.pointmap import PointMap
    from groundmap.stereo.points import disparity_to_points

    files = sorted((root / "truth" / "disparity").glob("*.npy"))
    if truth is None or len(files) < len(pairs):
        print("  map: needs truth/poses.tum and one truth/disparity/*.npy per stereo pair")
        return
    terrain_from_world = truth.interpolate(est.t_ns[:1])[0]  # VO world (first vehicle pose) -> truth world
    pm = PointMap(0.01)
    every = np.zeros(pairs[0][1].shape, bool)
    every[::2, ::2] = True
    merge_s, merge_cpu_s, sizes, dist = 0.0, 0.0, [], []
    for k, (_, left, _) in enumerate(pairs):
        disp = np.where(every, np.load(files[k]), np.nan)
        p_left, idx = disparity_to_points(rect, disp, 6.0)
        world_from_left = terrain_from_world @ est.world_from_body[k] @ vehicle_from_left
        p_world = transform_points(world_from_left, p_left)
        t0, c0 = time.perf_counter(), time.process_time()
        pm.add(p_world, {"gray": left.reshape(-1)[idx].astype(np.float32)})
        merge_s += time.perf_counter() - t0
        merge_cpu_s += time.process_time() - c0
        sizes.append(len(pm))
        dist.append(float(np.linalg.norm(est.world_from_body[k][:3, 3])))
    res = pm.result()
    print(
        f"  map: {len(pm)} points after {len(pairs)} clouds of ~{p_left.shape[0]} points; merge {merge_s:.1f} s "
        f"wall ({1e3 * merge_s / len(pairs):.0f} ms per cloud), {merge_cpu_s:.1f} s CPU "
        f"({1e3 * merge_cpu_s / len(pairs):.0f} ms per cloud)"
    )
    step = max(1, len(pairs) // 6)
    print(
        "  map size against distance from the start: "
        + ", ".join(f"{dist[i]:.1f} m: {sizes[i]}" for i in range(0, len(pairs), step))
    )
    meta = yaml.safe_load((root / "truth" / "map.yaml").read_text(encoding="utf-8"))
    geo_truth = MapGeometry.from_dict(meta["geometry"])
    material = np.load(root / "truth" / "material.npy")
    P = res.points_world
    r, c, inside = geo_truth.cell_of(P[:, 0], P[:, 1])
    paved = inside & (material[r, c] == 2)  # Material.PAVED
    if not np.any(paved):
        print("  map: no paved ground in this run")
        return
    geo = MapGeometry.covering(P[:, 0].min(), P[:, 1].min(), P[:, 0].max(), P[:, 1].max(), 0.02)
    rr, cc, ins = geo.cell_of(P[:, 0], P[:, 1])
    m = ins & paved
    flat = (rr * geo.cols + cc)[m]
    z = P[m, 2]
    n = np.bincount(flat, minlength=geo.rows * geo.cols)
    mean = np.bincount(flat, weights=z, minlength=n.size) / np.maximum(n, 1)
    sd = np.sqrt(np.maximum(np.bincount(flat, weights=z * z, minlength=n.size) / np.maximum(n, 1) - mean**2, 0))
    zmax = np.full(n.size, -np.inf)
    zmin = np.full(n.size, np.inf)
    np.maximum.at(zmax, flat, z)
    np.minimum.at(zmin, flat, z)
    has = n >= 3
    spread = (zmax - zmin)[has]
    print(
        f"  paved ground, 2 cm cells with >= 3 points: {int(has.sum())}; height std median "
        f"{1e3 * np.median(sd[has]):.2f} mm, p95 {1e3 * np.percentile(sd[has], 95):.2f} mm; max - min median "
        f"{1e3 * np.median(spread):.2f} mm, p95 {1e3 * np.percentile(spread, 95):.2f} mm"
    )


if __name__ == "__main__":
    raise SystemExit(main())
