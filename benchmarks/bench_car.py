"""The stereo stage on the simulated car (issue 17): CPU ms a frame before and after "maps for any mount".

A forward-looking car rig (``groundmap simulate --profile car --scenario road``: 1242x375, 1.65 m up, 5 deg down,
0.54 m baseline) is matched with ``StereoProcessor.process`` as the pipeline calls it, three ways, on the same
frames:

- ``rover settings`` (before): the fixed rover values the run used before (max_depth_m 5.0, 0..64 px, every row
  matched): the ground is nearer than 5 m only on the image's last rows, so a frame gives next to no point
  after the whole image was matched;
- ``auto, every row``: ``max_depth_m`` / ``max_disparity_px: auto`` resolved from the rig (47 m, 0..96 px), all
  rows matched;
- ``auto`` (after, the run's default): the same, rows where nothing within the depth limit can appear (above the
  horizon or beyond the limit) not matched.

It prints process-CPU ms a frame (all threads: the work done, steadier than wall time on a shared machine) for
the disparity step and the whole frame, wall ms, the points kept, and the ratios against the first two.

    .venv/bin/groundmap simulate /tmp/car5 --scenario road --profile car --duration-s 5 --seed 1
    .venv/bin/python benchmarks/bench_car.py --recording /tmp/car5 --frames 10
    .venv/bin/python benchmarks/bench_car.py --quick      # simulates a 0.3 s run into a temporary folder
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from groundmap import native
from groundmap.io.images import read_image
from groundmap.pipeline_config import PIPELINE_STEREO
from groundmap.rig import Rig
from groundmap.sim import simulate
from groundmap.stereo import StereoProcessor
from groundmap.stereo.band import ground_band_search


def _pairs(rec: Path, n_frames: int) -> list[tuple[Any, Any]]:
    stamps = sorted(int(p.stem) for p in (rec / "cam0" / "data").glob("*.png"))[:n_frames]
    return [
        (read_image(rec / "cam0" / "data" / f"{st}.png"), read_image(rec / "cam1" / "data" / f"{st}.png"))
        for st in stamps
    ]


def measure(rec: Path, n_frames: int, repeat: int) -> dict[str, dict[str, float]]:
    rig = Rig.load(rec / "rig.yaml")
    pairs = _pairs(rec, n_frames)
    rover = StereoProcessor(rig, PIPELINE_STEREO.replace(max_depth_m=5.0, max_disparity_px=64))
    auto = StereoProcessor(rig, PIPELINE_STEREO)
    every_row = StereoProcessor(rig, PIPELINE_STEREO)
    # before this work no row was skipped for the depth limit: both searched without it
    for proc in (rover, every_row):
        proc.search = ground_band_search(
            proc.rect, proc.vehicle_from_left, proc.config.replace(max_depth_m=None, ground_roi=False)
        )
    procs = {"rover settings (before)": rover, "auto, every row": every_row, "auto (after)": auto}
    w, h = rig.stereo.left.size_px if rig.stereo is not None else (0, 0)
    c = auto.config
    skipped = int(np.count_nonzero(~auto.search.active_rows))
    print(
        f"\n== {rec} ({w}x{h}), {len(pairs)} frames, best of {repeat} a frame; auto: max_depth_m "
        f"{c.max_depth_m:.2f} m, disparities {c.min_disparity_px}..{c.max_disparity_px} px, {skipped} of {h} rows "
        "not matched"
    )
    print(f"{'configuration':26s} {'disp cpu ms':>12s} {'frame cpu ms':>13s} {'frame wall ms':>14s} {'points':>9s}")
    out: dict[str, dict[str, float]] = {}
    for name, proc in procs.items():
        disp_cpu, cpu, wall, pts = [], [], [], []
        for left, right in pairs:
            best: tuple[float, float, float, int] | None = None
            for _ in range(repeat):
                c0, t0 = time.process_time(), time.perf_counter()
                res = proc.process(left, right)
                frame = ((time.process_time() - c0) * 1e3, (time.perf_counter() - t0) * 1e3)
                d = res.cpu_ms.get("disparity", 0.0)
                if best is None or frame[0] < best[1]:
                    best = (d, frame[0], frame[1], res.n_points)
            assert best is not None
            disp_cpu.append(best[0])
            cpu.append(best[1])
            wall.append(best[2])
            pts.append(best[3])
        out[name] = {
            "disparity_cpu_ms": float(np.median(disp_cpu)),
            "frame_cpu_ms": float(np.median(cpu)),
            "frame_wall_ms": float(np.median(wall)),
            "points": float(np.median(pts)),
        }
        m = out[name]
        print(
            f"{name:26s} {m['disparity_cpu_ms']:12.1f} {m['frame_cpu_ms']:13.1f} {m['frame_wall_ms']:14.1f} "
            f"{m['points']:9.0f}"
        )
    a, e = out["auto (after)"], out["auto, every row"]
    print(
        f"row skip: disparity CPU x{a['disparity_cpu_ms'] / e['disparity_cpu_ms']:.2f}, frame CPU "
        f"x{a['frame_cpu_ms'] / e['frame_cpu_ms']:.2f} of matching every row (medians over frames)"
    )
    return out


def quick() -> dict[str, dict[str, float]]:
    """A 0.3 s car run simulated into a temporary folder, 2 frames measured once (the smoke test's)."""
    with tempfile.TemporaryDirectory() as tmp:
        rec = simulate(Path(tmp) / "car", scenario="road", duration_s=0.3, profile="car", seed=1)
        return measure(rec, 2, 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", type=Path, help="a car recording (groundmap simulate --profile car)")
    ap.add_argument("--frames", type=int, default=10, help="first N stereo frames")
    ap.add_argument("--repeat", type=int, default=2, help="repetitions a frame (the least CPU is kept)")
    ap.add_argument("--quick", action="store_true", help="simulate a 0.3 s car run, 2 frames, one repetition")
    args = ap.parse_args(argv)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average {load:.1f} on {os.cpu_count()} cores, {native.DEFAULT_THREADS} matcher threads")
    if args.quick or args.recording is None:
        quick()
        return 0
    measure(args.recording, args.frames, args.repeat)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
