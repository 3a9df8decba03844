"""Peak memory of `groundmap run` against recorded time and mapped area (issue 16: bounded by the area).

    .venv/bin/python benchmarks/bench_memory.py                         # 1, 5 and 10 minutes of the loop
    .venv/bin/python benchmarks/bench_memory.py --minutes 1 2           # a quicker slope
    .venv/bin/python benchmarks/bench_memory.py --quick                 # 3 s, not cached (the CI smoke test)
    .venv/bin/python benchmarks/bench_memory.py --json mem.json
    .venv/bin/python benchmarks/bench_memory.py --base-recording ~/.cache/groundmap/bench_memory/loop_demo_60s_seed7_X
    .venv/bin/python benchmarks/bench_memory.py --set map.spill_tiles=false     # the map kept whole in RAM
    .venv/bin/python benchmarks/bench_memory.py --recording REC [REC ...]       # other recordings (a straight run)

The ground is the simulator's ``loop`` scenario (laps of a 4 m circle on grass, demo profile): after the first lap
every run maps the same area, so a peak that still grows with the minutes grows with time, not with the map. A
minute (a lap and most of another) is simulated once and cached (``$XDG_CACHE_HOME/groundmap/bench_memory``, keyed
by seed and a hash of the simulator's source); longer recordings repeat its first lap (every stream's rows shifted
by the lap period, images referenced again, the VIS-NIR cube written out in full), which is the same drive as
simulating the laps (the motion, the terrain and so the sensors' views are periodic; only the sensor noise repeats)
at a fraction of the simulation's hour. ``--base-recording DIR`` takes a loop recording already simulated (an
older cache entry: the cache key changes with every edit of the simulator's source, which would cost the hour
again); its lap replays are cached beside it. Each run is `groundmap run` in a child process (its own peak RSS from
``wait4``). Reported per run: peak RSS, MB per recorded minute, the mapped area (cells of the density layer with
points) and MB per mapped square metre; between runs, the slope in MB per added minute and the ratio of the longest
run's peak to the shortest's (the issue's bar: a 10-minute run at most 2 GB and 1.5x a 1-minute run).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import rasterio

from groundmap.sim import simulate, source_hash
from groundmap.sim.calibration import T0_NS
from groundmap.sim.scenario import LOOP_RADIUS_M, SPEED_MPS

LAP_NS = round(2 * math.pi * LOOP_RADIUS_M / SPEED_MPS * 1e9)
START_NS = T0_NS + 500_000_000  # the replayed lap starts half a second in (the simulator's start margin)
BASE_S = 60.0  # one lap (31.4 s) and most of a second simulated
IMAGE_STREAMS = ("cam0", "cam1", "thermal0")


def _base(seed: int, duration_s: float, cache: Path) -> Path:
    """The simulated loop, from the cache when it holds the same one (no truth disparity: nothing scores it)."""
    target = cache / f"loop_demo_{duration_s:g}s_seed{seed}_{source_hash()}"
    if (target / "rig.yaml").is_file():
        return target
    t0 = time.perf_counter()
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    kw = {"profile": "demo", "seed": seed, "overwrite": True, "disparity_every": 10**9}
    simulate(partial, scenario="loop", duration_s=duration_s, **kw)
    partial.rename(target)  # a half-written recording is never taken for a cached one
    print(f"recording: simulated {target} in {time.perf_counter() - t0:.0f} s")
    return target


def _rows(csv: Path) -> tuple[str, list[tuple[int, str]]]:
    lines = csv.read_text(encoding="utf-8").splitlines()
    return lines[0], [(int(s.split(",", 1)[0]), s.split(",", 1)[1]) for s in lines[1:] if s.strip()]


def _lap_rows(rows: list[tuple[int, str]], duration_s: float) -> list[tuple[int, int, str]]:
    """(row index in the base, new stamp, rest of the row) for ``duration_s`` of laps of the base's first lap."""
    lap = [(i, t, rest) for i, (t, rest) in enumerate(rows) if START_NS <= t < START_NS + LAP_NS]
    end = START_NS + round(duration_s * 1e9)
    out: list[tuple[int, int, str]] = []
    for k in range(math.ceil(duration_s * 1e9 / LAP_NS) + 1):
        out += [(i, t + k * LAP_NS, rest) for i, t, rest in lap if t + k * LAP_NS < end]
    return out


def replay(base: Path, out: Path, duration_s: float) -> Path:
    """A recording of ``duration_s`` seconds: the base's first lap again and again (see the module docstring)."""
    if (out / "rig.yaml").is_file():
        return out
    partial = out.with_name(out.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    shutil.copy2(base / "rig.yaml", partial / "rig.yaml")
    for stream in (*IMAGE_STREAMS, "imu0", "visnir0"):
        (partial / stream).mkdir()
        shutil.copy2(base / stream / "sensor.yaml", partial / stream / "sensor.yaml")
        header, rows = _rows(base / stream / "data.csv")
        laps = _lap_rows(rows, duration_s)
        if stream in IMAGE_STREAMS:
            (partial / stream / "data").symlink_to((base / stream / "data").resolve(), target_is_directory=True)
            body = [f"{t},{rest}" for _, t, rest in laps]
        elif stream == "imu0":
            body = [f"{t},{rest}" for _, t, rest in laps]
        else:  # the cube's lines in the new order: one line of `line_bytes` per row (BIL: bands x samples)
            hdr = (base / stream / "cube.hdr").read_text(encoding="utf-8")
            meta = {k.strip(): v.strip() for k, v in (ln.split("=", 1) for ln in hdr.splitlines() if "=" in ln)}
            if meta.get("data type") != "12" or meta.get("interleave") != "bil":
                raise SystemExit(f"bench_memory: {base / stream / 'cube.hdr'}: expected a uint16 BIL cube")
            line_bytes = int(meta["samples"]) * int(meta["bands"]) * 2
            cube = np.memmap(base / stream / "cube.bil", np.uint8, "r").reshape(-1, line_bytes)
            with (partial / stream / "cube.bil").open("wb") as f:
                index = np.asarray([i for i, _, _ in laps], dtype=np.int64)
                for s in range(0, index.size, 4096):
                    f.write(cube[index[s : s + 4096]].tobytes())
            (partial / stream / "cube.hdr").write_text(
                hdr.replace(f"lines = {len(rows)}", f"lines = {len(laps)}"), encoding="utf-8"
            )
            body = [f"{t},{k}" for k, (_, t, _) in enumerate(laps)]
        (partial / stream / "data.csv").write_text("\n".join([header, *body]) + "\n", encoding="utf-8")
    partial.rename(out)
    return out


def _run_child(rec: Path, out: Path, settings: list[str]) -> tuple[float, float, float]:
    """`groundmap run` in a child process: (wall s, CPU s, peak RSS MiB) of that process alone."""
    cmd = [sys.executable, "-m", "groundmap.cli.main", "run", str(rec), "--out", str(out), "-q"]
    cmd += [arg for s in settings for arg in ("--set", s)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)  # this child's own rusage
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"bench_memory: groundmap run failed: {err.strip()[-2000:]}")
    return time.perf_counter() - t0, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0  # Linux: KiB


def mapped_area_m2(out: Path) -> float:
    """Square metres of the density layer's cells that hold map points."""
    with rasterio.open(out / "layers" / "density.tif") as src:
        cell_m2 = abs(src.transform.a * src.transform.e)
        return float(np.count_nonzero(np.isfinite(src.read(1)))) * cell_m2


def measure(rec: Path, tmp: Path, *, keep: Path | None = None, settings: list[str] | None = None) -> dict[str, Any]:
    out = (keep if keep is not None else tmp) / f"run_{rec.name}"
    if keep is not None:
        shutil.rmtree(out, ignore_errors=True)  # a kept run of an earlier call: `groundmap run` refuses to mix
    wall, cpu, rss = _run_child(rec, out, settings or [])
    doc = json.loads((out / "run.json").read_text(encoding="utf-8"))
    minutes = float(doc["recording_duration_s"]) / 60.0
    area = mapped_area_m2(out)
    if keep is None:
        shutil.rmtree(out, ignore_errors=True)
    mb = rss * 2**20 / 1e6
    return {
        "recorded_min": minutes,
        "wall_s": wall,
        "cpu_s": cpu,
        "peak_rss_mib": rss,
        "mb_per_recorded_min": mb / minutes,
        "mapped_area_m2": area,
        "mb_per_mapped_m2": mb / area if area > 0 else None,
        "map_points": int(doc["map_points"]),
        "time_s": doc["time_s"],
        "settings": settings or [],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, nargs="+", default=[1.0, 5.0, 10.0], help="recorded minutes per run")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="3 s of the loop, simulated into a temporary folder (CI)")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    ap.add_argument(
        "--base-recording",
        type=Path,
        help="a simulated loop recording (demo profile, >= one lap) to replay instead of the cached or simulated one",
    )
    ap.add_argument("--keep", type=Path, help="keep each run's outputs in this folder (run_NAME), for analysis")
    ap.add_argument(
        "--set",
        dest="settings",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="passed to each `groundmap run` (repeatable): e.g. map.spill_tiles=false for the map kept in RAM",
    )
    ap.add_argument(
        "--recording",
        type=Path,
        nargs="+",
        help="measure these recordings instead of the loop's laps (e.g. a straight run: area in proportion to time)",
    )
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_memory_"))
    runs: list[dict[str, Any]] = []
    try:
        if args.quick:
            recs = [_base(args.seed, 3.0, tmp)]
        elif args.recording:
            recs = [r.expanduser().resolve() for r in args.recording]
        else:
            cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "groundmap" / "bench_memory"
            cache.mkdir(parents=True, exist_ok=True)
            if args.base_recording is not None:
                base = args.base_recording.expanduser().resolve()
                if not (base / "rig.yaml").is_file():
                    raise SystemExit(f"bench_memory: {base}: no rig.yaml (not a recording)")
                laps_dir = base.parent
            else:
                base = _base(args.seed, BASE_S, cache)
                laps_dir = cache
            recs = [replay(base, laps_dir / f"{base.name}_laps_{m:g}min", m * 60.0) for m in sorted(args.minutes)]
        for rec in recs:
            load = os.getloadavg()[0]
            row = measure(rec, tmp, keep=args.keep, settings=args.settings)
            row["load_average_before"] = load
            runs.append(row)
            area = row["mapped_area_m2"]
            print(
                f"{row['recorded_min']:6.2f} min: peak RSS {row['peak_rss_mib']:7.0f} MiB, "
                f"{row['mb_per_recorded_min']:7.1f} MB per recorded min, mapped {area:6.1f} m^2, "
                f"{row['mb_per_mapped_m2'] or float('nan'):6.2f} MB per m^2 (wall {row['wall_s']:.0f} s, "
                f"CPU {row['cpu_s']:.0f} s, load {load:.1f})"
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    scenario = "recordings" if args.recording else "loop"
    result: dict[str, Any] = {"scenario": scenario, "profile": "demo", "seed": args.seed, "runs": runs}
    if len(runs) > 1:
        a, b = runs[0], runs[-1]
        d_min = b["recorded_min"] - a["recorded_min"]
        d_mb = (b["peak_rss_mib"] - a["peak_rss_mib"]) * 2**20 / 1e6
        d_area = b["mapped_area_m2"] - a["mapped_area_m2"]
        result["slope_mb_per_added_min"] = d_mb / d_min
        result["added_area_m2"] = d_area
        result["peak_ratio_longest_to_shortest"] = b["peak_rss_mib"] / a["peak_rss_mib"]
        result["mb_per_added_m2"] = d_mb / d_area if d_area > 0 else None
        print(
            f"{a['recorded_min']:g} -> {b['recorded_min']:g} min: peak x{result['peak_ratio_longest_to_shortest']:.2f}"
            f", {result['slope_mb_per_added_min']:+.1f} MB per added minute, mapped area {d_area:+.1f} m^2"
            + (f" ({result['mb_per_added_m2']:+.2f} MB per added m^2)" if d_area > 0 else "")
        )
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
