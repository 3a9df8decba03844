"""Speed (and, on simulated runs, accuracy) of the stereo visual odometry alone.

Images are loaded and rectified first; only ``StereoOdometry.update`` is timed, frame by frame, so the number is
the VO's own rate (rectification is shared with stereo matching in the pipeline and measured there).

    .venv/bin/python benchmarks/bench_odometry.py runs/tour              # a recording (e.g. groundmap simulate)
    .venv/bin/python benchmarks/bench_odometry.py runs/tour --frames 60  # the first 60 pairs only
    .venv/bin/python benchmarks/bench_odometry.py runs/car --every 3     # every 3rd pair: longer steps
    .venv/bin/python benchmarks/bench_odometry.py                        # synthetic 640x480 sequence
    .venv/bin/python benchmarks/bench_odometry.py --quick                # tiny synthetic run (the smoke test)
    .venv/bin/python benchmarks/bench_odometry.py runs/gp --map          # also the merged point map's bars
    .venv/bin/python benchmarks/bench_odometry.py --paper                # paper profile: 1600x1200, 7.5 Hz
    .venv/bin/python benchmarks/bench_odometry.py --paper --against bucket_px=24 klt_single_level_seed_px=0

``--paper``: a 4 s (``--duration-s``) paper-profile ``grass-to-paved`` recording (1600x1200 stereo at 7.5 Hz, seed
7), simulated once and cached in ``$XDG_CACHE_HOME/groundmap/bench_odometry`` (keyed by the simulator's source).
``--profile demo|paper|car``: the same for a profile's own scenario (:data:`PROFILES`: the demo's 25 s ``tour``, the
paper's 4 s ``grass-to-paved``, the car's 10 s ``road``); ``--all``: every profile in turn, then one table.

Parts: the CPU time of each part of ``update`` (:data:`PARTS`: pyramids, features, stereo matching, temporal
tracking, RANSAC, refinement, the information measure, the windowed adjustment when on, KLT itself (every call,
stereo and temporal), the ground-plane warps, the rest), measured by
wrapping the odometry's functions for the timed configuration only (exclusive: a part's time excludes the parts it
calls), in ms per frame.

Gyro: when the recording has an IMU and ``OdometryConfig().gyro.prior`` (the pipeline's rule), its gyro predicts
the rotation between frames (:class:`~groundmap.odometry.gyro.GyroPrior`); ``--against gyro.prior=false`` runs
the motion model alone beside it. Nested keys are dotted.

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
import dataclasses
import hashlib
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import groundmap
import groundmap.odometry.features as features_mod
import groundmap.odometry.stereo as stereo_mod
from groundmap.calib.board import to_gray_u8
from groundmap.eval.trajectory import DEFAULT_LENGTHS_M, RelativeErrors, relative_errors
from groundmap.geometry import Trajectory
from groundmap.io.tum import read_tum
from groundmap.odometry import OdometryConfig, StereoOdometry, SyntheticSequence
from groundmap.odometry.features import Pyramid
from groundmap.odometry.gyro import GyroPrior
from groundmap.odometry.health import fallback_counts
from groundmap.odometry.window import SlidingWindowBA
from groundmap.rig import Rig
from groundmap.stereo.rectify import StereoRectification
from groundmap.types import ImuSeries

#: Each profile's recording for ``--profile`` / ``--all``: (scenario, duration s).
PROFILES = {"demo": ("tour", 25.0), "paper": ("grass-to-paved", 4.0), "car": ("road", 10.0)}

#: The parts of ``StereoOdometry.update`` timed (exclusive CPU time): (part, owner, attribute). A name the odometry
#: no longer has is reported as missing (the smoke test then fails: the table must follow the code).
PARTS: tuple[tuple[str, object, str], ...] = (
    ("pyramids", Pyramid, "build"),
    ("features", stereo_mod, "detect_scored"),
    ("stereo", StereoOdometry, "_stereo_features"),
    ("temporal", StereoOdometry, "_visual"),
    ("RANSAC", stereo_mod, "ransac_pnp"),
    ("refinement", stereo_mod, "refine_stereo"),
    ("refinement", stereo_mod, "refine_two_view"),
    ("refinement", stereo_mod, "_two_view"),
    ("refinement", stereo_mod, "_refine_stereo"),
    ("information", stereo_mod, "motion_information"),
    ("window", SlidingWindowBA, "optimize"),
    ("KLT", stereo_mod, "klt"),
    ("KLT", features_mod, "klt"),
    ("warps", stereo_mod, "_warped_windows"),
    ("warps", stereo_mod, "_warped"),
)


class PartTimer:
    """Exclusive CPU time (all threads: ``time.process_time``) of the wrapped functions, while ``active``."""

    def __init__(self) -> None:
        self.cpu_s: dict[str, float] = {}
        self.missing: list[str] = []
        self.active = False
        self._stack: list[float] = []
        self._undo: list[tuple[object, str, object]] = []

    def install(self, parts: Sequence[tuple[str, object, str]] = PARTS) -> None:
        for part, owner, name in parts:
            self.cpu_s.setdefault(part, 0.0)
            fn = getattr(owner, name, None)
            if fn is None:
                self.missing.append(f"{part} ({getattr(owner, '__name__', owner)}.{name})")
                continue
            self._undo.append((owner, name, owner.__dict__[name]))
            setattr(owner, name, self._wrap(part, fn))

    def uninstall(self) -> None:
        for owner, name, original in reversed(self._undo):
            setattr(owner, name, original)
        self._undo.clear()

    def _wrap(self, part: str, fn: Any) -> Any:
        timer = self

        def timed(*args: Any, **kwargs: Any) -> Any:
            if not timer.active:
                return fn(*args, **kwargs)
            c0 = time.process_time()
            timer._stack.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                spent = time.process_time() - c0
                inner = timer._stack.pop()
                timer.cpu_s[part] += spent - inner
                if timer._stack:
                    timer._stack[-1] += spent

        # a classmethod comes bound (to its class): stored back as a static method calling the bound one
        return staticmethod(timed) if isinstance(getattr(fn, "__self__", None), type) else timed


def load_recording(
    path: Path, frames: int | None
) -> tuple[
    StereoRectification, np.ndarray, list[tuple[int, np.ndarray, np.ndarray]], Trajectory | None, ImuSeries | None, Rig
]:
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
    return rect, rec.rig.vehicle_from_left, pairs, truth, rec.imu(), rec.rig


def gyro_for(rig: Rig | None, imu: ImuSeries | None, config: OdometryConfig) -> GyroPrior | None:
    """The pipeline's gyro prior for this rig and IMU stream (None without an IMU or with ``gyro.prior`` off)."""
    if rig is None or rig.imu is None or imu is None or not config.gyro.prior:
        return None
    gyro = GyroPrior.for_rig(rig.vehicle_from_left, rig.imu.vehicle_from_imu, config.gyro)
    for t, w in zip(imu.t_ns, imu.gyro_radps, strict=True):
        gyro.add(int(t), w)
    return gyro


def step(vo: StereoOdometry, gyro: GyroPrior | None, t_ns: int, left: np.ndarray, right: np.ndarray) -> None:
    """One update, seeded by the gyro when there is one (as the pipeline does: refused priors are counted)."""
    prior = gyro.rotation(vo.steps[-1].t_ns, t_ns)[0] if gyro is not None and vo.steps else None
    s = vo.update(t_ns, left, right, rotation_prior_left=prior)
    if gyro is not None and prior is not None:
        gyro.check(s.prior_error_deg)


def paper_recording(duration_s: float, seed: int = 7) -> Path:
    """A paper-profile grass-to-paved recording, simulated once and cached (keyed by the simulator's source)."""
    return profile_recording("paper", "grass-to-paved", duration_s, seed)


def profile_recording(profile: str, scenario: str, duration_s: float, seed: int = 7) -> Path:
    """A profile's recording, simulated once and cached (keyed by the simulator's source)."""
    from groundmap.sim import simulate

    h = hashlib.sha256(groundmap.__version__.encode())
    for f in sorted((Path(groundmap.__file__).parent / "sim").rglob("*.py")):
        h.update(f.read_bytes())
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "groundmap" / "bench_odometry"
    target = cache / f"{scenario}_{profile}_{duration_s:g}s_seed{seed}_{h.hexdigest()[:12]}"
    if (target / "rig.yaml").is_file():
        return target
    cache.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    simulate(partial, scenario=scenario, duration_s=duration_s, profile=profile, seed=seed, overwrite=True)
    partial.rename(target)  # a half-written recording is never taken for a cached one
    return target


def config_with(pairs: Sequence[str]) -> OdometryConfig:
    """The default config with ``KEY=VALUE`` fields changed (values parsed as the field's type; nested sections
    dotted: ``gyro.prior=false``)."""
    config = OdometryConfig()
    for item in pairs:
        key, _, value = item.partition("=")
        path = key.split(".")
        owners: list[Any] = [config]
        for name in path:
            if not dataclasses.is_dataclass(owners[-1]) or not hasattr(owners[-1], name):
                raise SystemExit(f"--against: OdometryConfig has no field {key!r}")
            owners.append(getattr(owners[-1], name))
        old = owners.pop()
        new: Any = value.lower() in ("1", "true", "yes") if isinstance(old, bool) else type(old)(value)
        for name, owner in zip(reversed(path), reversed(owners), strict=True):
            new = dataclasses.replace(owner, **{name: new})
        config = new
    return config


def kitti_errors(truth: Trajectory, est: Trajectory) -> tuple[tuple[float, ...], RelativeErrors]:
    path_m = float(np.sum(np.linalg.norm(np.diff(est.world_from_body[:, :3, 3], axis=0), axis=1)))
    lengths = tuple(L for L in DEFAULT_LENGTHS_M if path_m > L) or (max(path_m / 2, 1e-3),)
    return lengths, relative_errors(truth, est, lengths_m=lengths)


def kitti(truth: Trajectory, est: Trajectory) -> str:
    lengths, err = kitti_errors(truth, est)
    return (
        f"KITTI-style over {lengths} m: translation {err.translation_pct:.4f} %, rotation "
        f"{err.rotation_deg_per_m:.5f} deg/m ({err.n_pairs} pairs)"
    )


@dataclass
class Outcome:
    """One configuration's figures on one recording (a row of ``--all``'s table)."""

    what: str
    frames: int
    cpu_ms: float
    parts_ms: dict[str, float]
    fallbacks: dict[str, int]
    translation_pct: float = float("nan")
    rotation_deg_per_m: float = float("nan")
    gyro: str = ""


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", nargs="?", type=Path, help="recording folder (default: a synthetic sequence)")
    ap.add_argument("--frames", type=int, default=None, help="use only the first N stereo pairs")
    ap.add_argument("--every", type=int, default=1, help="use every N-th pair (a lower frame rate: longer steps)")
    ap.add_argument("--quick", action="store_true", help="tiny synthetic run for the smoke test")
    ap.add_argument("--map", action="store_true", help="merge truth-disparity clouds with the VO poses (sim runs)")
    ap.add_argument("--paper", action="store_true", help="a cached paper-profile recording (1600x1200, 7.5 Hz)")
    ap.add_argument("--profile", choices=sorted(PROFILES), help="a cached recording of this profile's scenario")
    ap.add_argument("--all", action="store_true", help="every profile in turn (demo, paper, car), then one table")
    ap.add_argument("--duration-s", type=float, default=None, help="--paper / --profile: recording length")
    ap.add_argument("--against", nargs="+", metavar="KEY=VALUE", help="also run this config, interleaved, as a ratio")
    args = ap.parse_args(argv)
    if args.paper:
        args.profile = args.profile or "paper"
    if args.all:
        rows: list[Outcome] = []
        for profile, (scenario, duration_s) in PROFILES.items():
            rec = profile_recording(profile, scenario, args.duration_s or duration_s)
            rows += run_one(rec, args.frames, args.against, False, f"{profile} {scenario}", every=args.every)
        print_table(rows)
        return 0
    if args.profile and args.recording is None:
        scenario, duration_s = PROFILES[args.profile]
        args.recording = profile_recording(args.profile, scenario, args.duration_s or duration_s)
    run_one(args.recording, args.frames, args.against, args.map, None, quick=args.quick, every=args.every)
    return 0


def run_one(
    recording: Path | None,
    frames: int | None,
    against: Sequence[str] | None,
    with_map: bool,
    label: str | None,
    *,
    quick: bool = False,
    every: int = 1,
) -> list[Outcome]:
    """Benchmark the default configuration (and ``against``) on one recording (None: a synthetic sequence)."""
    truth: Trajectory | None
    imu: ImuSeries | None = None
    rig: Rig | None = None
    if recording is not None:
        rect, vehicle_from_left, pairs, truth, imu, rig = load_recording(recording, frames)
        what = str(recording)
    else:
        if quick:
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
                duration_s=(frames or 30) / 7.5,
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
    pairs = pairs[:: max(every, 1)]
    config = OdometryConfig()
    vo = StereoOdometry(rect, vehicle_from_left, config)
    gyro = gyro_for(rig, imu, config)
    other_config = config_with(against) if against else None
    other = StereoOdometry(rect, vehicle_from_left, other_config) if other_config is not None else None
    other_gyro = gyro_for(rig, imu, other_config) if other_config is not None else None
    timer = PartTimer()
    timer.install()
    dt_s = []
    cpu_s, other_cpu_s = 0.0, 0.0
    try:
        for t_ns, left, right in pairs:
            t0, c0 = time.perf_counter(), time.process_time()
            timer.active = True
            step(vo, gyro, t_ns, left, right)
            timer.active = False
            dt_s.append(time.perf_counter() - t0)
            cpu_s += time.process_time() - c0
            if other is not None:  # interleaved: both configurations see the same load on this shared machine
                c0 = time.process_time()
                step(other, other_gyro, t_ns, left, right)
                other_cpu_s += time.process_time() - c0
    finally:
        timer.uninstall()
    n = max(len(pairs), 1)
    cpu_per_frame_s = cpu_s / n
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
    parts_ms = {k: 1e3 * v / n for k, v in timer.cpu_s.items()}
    parts_ms["other"] = 1e3 * cpu_per_frame_s - sum(parts_ms.values())
    print("  CPU ms per frame by part: " + ", ".join(f"{k} {v:.2f}" for k, v in parts_ms.items()))
    if timer.missing:
        print(f"  parts not found in the odometry: {', '.join(timer.missing)}")
    outcomes = [_outcome(label or what, vo, gyro, truth, len(pairs), 1e3 * cpu_per_frame_s, parts_ms)]
    print(
        f"  health: {vo.health()}; fallbacks {outcomes[0].fallbacks or 'none'}; mean inliers "
        f"{np.mean([s.n_inliers for s in vo.steps[1:]] or [0]):.0f}, mean RMS "
        f"{np.nanmean([s.rms_px for s in vo.steps[1:]] or [np.nan]):.3f} px"
    )
    if gyro is not None:
        print(f"  gyro prior: {outcomes[0].gyro}")
    if truth is not None and len(pairs) > 2:
        print(f"  {kitti(truth, vo.result())}")
    if other is not None and against is not None:
        other_per_frame_s = other_cpu_s / n
        outcomes.append(
            _outcome(
                f"{label or what} [{' '.join(against)}]",
                other,
                other_gyro,
                truth,
                len(pairs),
                1e3 * other_per_frame_s,
                {},
            )
        )
        print(
            f"  against {' '.join(against)}: CPU time {1e3 * other_per_frame_s:.1f} ms per frame "
            f"({other_per_frame_s / max(cpu_per_frame_s, 1e-12):.2f} x the default's, same frames, interleaved); "
            f"health {other.health()}; fallbacks {outcomes[1].fallbacks or 'none'}"
        )
        if truth is not None and len(pairs) > 2:
            print(f"  against: {kitti(truth, other.result())}")
    if with_map and recording is not None and every == 1:  # the truth disparities are one per pair
        map_bars(recording, rect, vehicle_from_left, pairs, vo.result(), truth)
    return outcomes


def _outcome(
    what: str,
    vo: StereoOdometry,
    gyro: GyroPrior | None,
    truth: Trajectory | None,
    frames: int,
    cpu_ms: float,
    parts_ms: dict[str, float],
) -> Outcome:
    out = Outcome(what, frames, cpu_ms, parts_ms, fallback_counts(vo.steps))
    if gyro is not None:
        issues = {k.value: v for k, v in gyro.counts.items() if v}
        err = np.asarray([s.prior_error_deg for s in vo.steps], float)
        err = err[np.isfinite(err)]
        med = f"{np.median(err):.3f}" if err.size else "-"
        out.gyro = f"{gyro.n_used} steps seeded, median error {med} deg; refused / misleading: {issues or 'none'}"
    if truth is not None and frames > 2:
        _, err_k = kitti_errors(truth, vo.result())
        out.translation_pct, out.rotation_deg_per_m = err_k.translation_pct, err_k.rotation_deg_per_m
    return out


def print_table(rows: Sequence[Outcome]) -> None:
    """``--all``: one line per profile (and configuration)."""
    print()
    print("| recording | frames | translation % | rotation deg/m | fallbacks | CPU ms/frame | parts ms/frame |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        parts = ", ".join(f"{k} {v:.1f}" for k, v in r.parts_ms.items())
        fb = sum(r.fallbacks.values())
        print(
            f"| {r.what} | {r.frames} | {r.translation_pct:.4f} | {r.rotation_deg_per_m:.5f} | {fb} "
            f"{r.fallbacks or ''} | {r.cpu_ms:.1f} | {parts} |"
        )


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
