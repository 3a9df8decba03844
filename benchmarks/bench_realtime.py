"""Real-time factor of `groundmap run` at the paper's rates, with its accuracy in the same run (issue 15).

    .venv/bin/python benchmarks/bench_realtime.py                    # paper profile, 14 s grass-to-paved, seed 7
    .venv/bin/python benchmarks/bench_realtime.py --profile demo --duration-s 14
    .venv/bin/python benchmarks/bench_realtime.py --quick            # 2 s demo profile (the CI smoke test)
    .venv/bin/python benchmarks/bench_realtime.py --json out.json    # also write every figure as JSON
    .venv/bin/python benchmarks/bench_realtime.py --compare-sequential  # also run.concurrent=false: RSS ratio
    .venv/bin/python benchmarks/bench_realtime.py --recording REC --match-scale 1 --match-scale 0.5 --rounds 2

``--against KEY=VALUE ...`` runs the recording with the defaults and with these ``--set`` assignments, in turn
(``--rounds N`` pairs: default, against, default, ...), and prints each run's figures, the CPU ratio of each pair
and whether the two runs wrote byte-identical outputs: a change's cost and effect measured against the code without
it on the same machine state (e.g. ``--against odometry.native=false odometry.native_klt=false``: the odometry's
compiled kernels against the numpy / OpenCV code they replace).

``--match-scale S`` (repeatable) runs the recording with ``stereo.match_scale: S`` for each S, back to back in
the same session, ``--rounds N`` times in turn (1, 0.5, 1, 0.5, ...), and prints each run's figures and, per
scale, the median CPU seconds per recorded second over its rounds: matching at half resolution against full
resolution on the same machine state. ``--recording DIR`` takes that recording (read only) instead of simulating
one (e.g. a cached recording whose simulator source has changed since).

With ``--compare-sequential`` the same recording is also run one stage at a time (``run.concurrent: false``):
its real-time factor, peak RSS (the concurrent run's ratio to it) and per-stage CPU with the process clock, and
whether both runs wrote byte-identical trajectory, cloud and patch table. In the concurrent run a stage's CPU is
its own thread's (run.json ``cpu_clock: thread``), so the stereo stage's row leaves out the threads OpenCV and the
compiled core start for it; the sequential run's rows count every thread.

The recording is simulated once and cached (``$XDG_CACHE_HOME/groundmap/bench_realtime``, keyed by profile,
duration, seed and a hash of the simulator's source), so a second run measures the pipeline alone. The pipeline
runs as `groundmap run` in a child process, so its CPU seconds and peak RSS are its own, not the simulator's.
Reported: real-time factor (recorded seconds per wall second), CPU seconds per recorded second, per-stage CPU and
wall ms per input from run.json, peak RSS, and `groundmap eval`'s scores. Wall time depends on what else runs on
the machine: the load average before and after is printed, and CPU time is the steadier figure.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import groundmap
from groundmap.eval.score_run import evaluate_run
from groundmap.sim import simulate, source_hash

BUDGET_CORES = 2  # the machine: real time means both cores together keep up


def _recording(profile: str, duration_s: float, seed: int, cache: Path | None, tmp: Path) -> Path:
    """The simulated recording, from the cache when it holds the same one."""
    name = f"grass-to-paved_{profile}_{duration_s:g}s_seed{seed}_{source_hash()}"
    target = (cache / name) if cache is not None else (tmp / name)
    if (target / "rig.yaml").is_file():
        print(f"recording: cached {target}")
        return target
    t0 = time.perf_counter()
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    simulate(partial, scenario="grass-to-paved", duration_s=duration_s, profile=profile, seed=seed, overwrite=True)
    partial.rename(target)  # a half-written recording is never taken for a cached one
    print(f"recording: simulated {target} in {time.perf_counter() - t0:.0f} s")
    return target


def _run_child(rec: Path, out: Path, settings: list[str]) -> tuple[float, float, float]:
    """`groundmap run` in a child process: (wall s, CPU s, peak RSS MiB) of that process alone."""
    cmd = [sys.executable, "-m", "groundmap.cli.main", "run", str(rec), "--out", str(out), "-q"]
    for assignment in settings:
        cmd += ["--set", assignment]
    t0 = time.perf_counter()
    # os.wait4 gives this child's own rusage (RUSAGE_CHILDREN's maxrss is the largest of all children so far)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"bench_realtime: groundmap run failed ({proc.returncode}): {err.strip()[-2000:]}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0  # Linux: KiB


def _stage_rows(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {
        s["name"]: {
            "count": s["count"],
            "cpu_ms_per_input": 1e3 * s.get("cpu_s", 0.0) / s["count"] if s["count"] else None,
            "wall_ms_per_input": 1e3 * s["time_s"] / s["count"] if s["count"] else None,
            "cpu_s": s.get("cpu_s"),
            "cpu_clock": s.get("cpu_clock", "process"),
        }
        for s in doc["stages"]
        if s["used"]
    }


def _print_stages(stages: dict[str, dict[str, Any]]) -> None:
    print(f"{'stage':12s} {'inputs':>7s} {'CPU ms/input':>13s} {'wall ms/input':>14s}  clock")
    for name, st in stages.items():
        cpu_ms = "-" if st["cpu_ms_per_input"] is None else f"{st['cpu_ms_per_input']:.2f}"
        wall_ms = "-" if st["wall_ms_per_input"] is None else f"{st['wall_ms_per_input']:.2f}"
        print(f"{name:12s} {st['count']:7d} {cpu_ms:>13s} {wall_ms:>14s}  {st['cpu_clock']}")


def _same_files(a: Path, b: Path) -> dict[str, bool]:
    """Which of the run's data files are byte-identical between two output folders."""
    names = ("trajectory.tum", "cloud.ply", "patches.csv", *(f"layers/{p.name}" for p in sorted(a.glob("layers/*"))))
    return {n: (a / n).is_file() and (b / n).is_file() and (a / n).read_bytes() == (b / n).read_bytes() for n in names}


def _accuracy(metrics: dict[str, Any]) -> dict[str, Any]:
    """The figures issue 15 must keep while getting to real time."""
    tr = metrics.get("trajectory", {})
    layers = metrics.get("layers", {})
    out: dict[str, Any] = {
        "vo_translation_pct": tr.get("translation_error_pct"),
        "vo_rotation_deg_per_m": tr.get("rotation_error_deg_per_m"),
    }
    for name in ("elevation", "thermal", "ndvi"):
        out[f"{name}_median_abs_error"] = layers.get(name, {}).get("median_abs_error")
    for material, pm in (layers.get("vibration_rms", {}).get("per_material") or {}).items():
        out[f"vibration_rms_{material}_mps2"] = pm.get("rms_mps2")
        out[f"vibration_rms_{material}_truth_mps2"] = pm.get("truth_mps2")
    for det, sc in (metrics.get("changes", {}).get("detectors") or {}).items():
        out[f"change_delay_s_{det}"] = sc["delays_s"][0] if sc["delays_s"] else None
        out[f"false_alarms_{det}"] = sc["false_alarms"]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", choices=("paper", "demo"), default="paper")
    ap.add_argument(
        "--duration-s",
        type=float,
        default=14.0,
        help="14 s: the road starts at 10 s, so the change delays are measured too",
    )
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="2 s at the demo profile, not cached (CI smoke test)")
    ap.add_argument("--no-cache", action="store_true", help="simulate into a temporary folder")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    ap.add_argument(
        "--compare-sequential", action="store_true", help="also run with run.concurrent=false (RSS, same outputs)"
    )
    ap.add_argument("--recording", type=Path, help="run this recording (read only) instead of simulating one")
    ap.add_argument(
        "--match-scale", type=float, action="append", help="stereo.match_scale of a run (repeatable: one run each)"
    )
    ap.add_argument("--rounds", type=int, default=1, help="with --match-scale / --against: runs of each, in turn")
    ap.add_argument(
        "--against", nargs="+", metavar="KEY=VALUE", help="also run with these --set assignments, in turn (ratio)"
    )
    args = ap.parse_args(argv)
    if args.match_scale:
        return _compare_scales(args)
    if args.against:
        return _compare_against(args)
    profile, duration = ("demo", 2.0) if args.quick else (args.profile, args.duration_s)
    cache_root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "groundmap" / "bench_realtime"
    cache = None if (args.quick or args.no_cache) else cache_root
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_realtime_"))
    try:
        rec = _recording(profile, duration, args.seed, cache, tmp)
        load_before = os.getloadavg()[0]
        wall, cpu, rss_mib = _run_child(rec, tmp / "run", [])
        load_after = os.getloadavg()[0]
        doc = json.loads((tmp / "run" / "run.json").read_text(encoding="utf-8"))
        metrics = evaluate_run(tmp / "run", rec, write=False)
        sequential: dict[str, Any] | None = None
        if args.compare_sequential:
            s_wall, s_cpu, s_rss = _run_child(rec, tmp / "seq", ["run.concurrent=false"])
            s_doc = json.loads((tmp / "seq" / "run.json").read_text(encoding="utf-8"))
            sequential = {
                "wall_s": s_wall,
                "cpu_s": s_cpu,
                "real_time_factor": float(s_doc["recording_duration_s"]) / s_wall,
                "peak_rss_mib": s_rss,
                "concurrent_rss_ratio": rss_mib / s_rss,
                "identical_files": _same_files(tmp / "run", tmp / "seq"),
                "stages": _stage_rows(s_doc),
            }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    recorded = float(doc["recording_duration_s"])
    result: dict[str, Any] = {
        "profile": profile,
        "recorded_s": recorded,
        "seed": args.seed,
        "groundmap": groundmap.__version__,
        "load_average": [load_before, load_after],
        "wall_s": wall,
        "cpu_s": cpu,
        "real_time_factor": recorded / wall,
        "cpu_s_per_recorded_s": cpu / recorded,
        "cpu_real_time_factor_on_budget": BUDGET_CORES * recorded / cpu,
        "peak_rss_mib": rss_mib,
        "stages": _stage_rows(doc),
        "accuracy": _accuracy(metrics),
        "sequential": sequential,
    }
    print(f"profile {profile}, {recorded:.1f} s recorded, load average {load_before:.2f} -> {load_after:.2f}")
    print(
        f"real-time factor {result['real_time_factor']:.3f} (wall {wall:.1f} s); CPU {cpu:.1f} s = "
        f"{result['cpu_s_per_recorded_s']:.2f} CPU-s per recorded s (real time on {BUDGET_CORES} cores needs "
        f"<= {BUDGET_CORES}); peak RSS {rss_mib:.0f} MiB"
    )
    _print_stages(result["stages"])
    print("accuracy (groundmap eval, same run):")
    for k, v in result["accuracy"].items():
        print(f"  {k:40s} {v if not isinstance(v, float) else f'{v:.4g}'}")
    if sequential is not None:
        same = sequential["identical_files"]
        print(
            f"sequential run: real-time factor {sequential['real_time_factor']:.3f} (wall {sequential['wall_s']:.1f} s,"
            f" CPU {sequential['cpu_s']:.1f} s), peak RSS {sequential['peak_rss_mib']:.0f} MiB: the concurrent run "
            f"uses {sequential['concurrent_rss_ratio']:.2f}x; byte-identical files: {sum(same.values())}/{len(same)}"
            + ("" if all(same.values()) else f" (differ: {[n for n, ok in same.items() if not ok]})")
        )
        _print_stages(sequential["stages"])
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return 0


def _one_run(rec: Path, out: Path, settings: list[str]) -> dict[str, Any]:
    """One `groundmap run` + `groundmap eval`: the figures of :func:`main` for it."""
    load_before = os.getloadavg()[0]
    wall, cpu, rss_mib = _run_child(rec, out, settings)
    load_after = os.getloadavg()[0]
    doc = json.loads((out / "run.json").read_text(encoding="utf-8"))
    metrics = evaluate_run(out, rec, write=False)
    recorded = float(doc["recording_duration_s"])
    return {
        "settings": settings,
        "recorded_s": recorded,
        "load_average": [load_before, load_after],
        "wall_s": wall,
        "cpu_s": cpu,
        "real_time_factor": recorded / wall,
        "pipeline_real_time_factor": doc.get("real_time_factor"),
        "cpu_s_per_recorded_s": cpu / recorded,
        "peak_rss_mib": rss_mib,
        "stages": _stage_rows(doc),
        "accuracy": _accuracy(metrics),
    }


def _bench_recording(args: argparse.Namespace, tmp: Path) -> Path:
    """``--recording``, or the simulated one of ``--profile/--duration-s/--seed`` (cached)."""
    if args.recording is not None:
        return Path(args.recording)
    cache_root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "groundmap" / "bench_realtime"
    cache_root.mkdir(parents=True, exist_ok=True)
    return _recording(args.profile, args.duration_s, args.seed, cache_root, tmp)


def _compare_scales(args: argparse.Namespace) -> int:
    """Each ``--match-scale`` in turn, ``--rounds`` times, on one recording (see the module docstring)."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_realtime_"))
    runs: list[dict[str, Any]] = []
    try:
        rec = _bench_recording(args, tmp)
        for r in range(max(1, args.rounds)):
            for scale in args.match_scale:
                out = tmp / f"run_{r}_{scale:g}"
                run = _one_run(rec, out, [f"stereo.match_scale={scale}"])
                run["match_scale"], run["round"] = scale, r
                shutil.rmtree(out, ignore_errors=True)
                runs.append(run)
                print(
                    f"match_scale {scale:g} (round {r + 1}): CPU {run['cpu_s']:.1f} s = "
                    f"{run['cpu_s_per_recorded_s']:.2f} CPU-s per recorded s, wall {run['wall_s']:.1f} s (load "
                    f"{run['load_average'][0]:.1f} -> {run['load_average'][1]:.1f}), peak RSS "
                    f"{run['peak_rss_mib']:.0f} MiB",
                    flush=True,
                )
                _print_stages(run["stages"])
                for k, v in run["accuracy"].items():
                    print(f"  {k:40s} {v if not isinstance(v, float) else f'{v:.4g}'}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    summary = {}
    for scale in args.match_scale:
        mine = [r for r in runs if r["match_scale"] == scale]
        cpu = sorted(r["cpu_s_per_recorded_s"] for r in mine)
        summary[f"{scale:g}"] = {
            "cpu_s_per_recorded_s_median": cpu[len(cpu) // 2],
            "cpu_s_per_recorded_s_all": cpu,
            "peak_rss_mib_max": max(r["peak_rss_mib"] for r in mine),
        }
        print(
            f"match_scale {scale:g}: CPU-s per recorded s {', '.join(f'{c:.2f}' for c in cpu)} (median "
            f"{cpu[len(cpu) // 2]:.2f}; budget {BUDGET_CORES})"
        )
    if args.json is not None:
        doc = {"recording": str(rec), "runs": runs, "summary": summary, "groundmap": groundmap.__version__}
        args.json.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return 0


def _compare_against(args: argparse.Namespace) -> int:
    """The defaults and ``--against``'s settings in turn, ``--rounds`` pairs, on one recording (module docstring)."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_realtime_"))
    pairs: list[dict[str, Any]] = []
    try:
        rec = _bench_recording(args, tmp)
        for r in range(max(1, args.rounds)):
            pair: dict[str, Any] = {"round": r}
            for what, settings in (("default", []), ("against", list(args.against))):
                out = tmp / f"run_{r}_{what}"
                run = _one_run(rec, out, settings)
                pair[what] = run
                print(
                    f"{what} {' '.join(settings)} (round {r + 1}): CPU {run['cpu_s']:.1f} s = "
                    f"{run['cpu_s_per_recorded_s']:.2f} CPU-s per recorded s, wall {run['wall_s']:.1f} s (load "
                    f"{run['load_average'][0]:.1f} -> {run['load_average'][1]:.1f}), peak RSS "
                    f"{run['peak_rss_mib']:.0f} MiB",
                    flush=True,
                )
                _print_stages(run["stages"])
                for k, v in run["accuracy"].items():
                    print(f"  {k:40s} {v if not isinstance(v, float) else f'{v:.4g}'}")
            same = _same_files(tmp / f"run_{r}_default", tmp / f"run_{r}_against")
            pair["identical_files"] = same
            pair["cpu_ratio_default_to_against"] = pair["default"]["cpu_s"] / pair["against"]["cpu_s"]
            print(
                f"round {r + 1}: CPU default / against {pair['cpu_ratio_default_to_against']:.3f}; byte-identical "
                f"files {sum(same.values())}/{len(same)}"
                + ("" if all(same.values()) else f" (differ: {[n for n, ok in same.items() if not ok]})"),
                flush=True,
            )
            for what in ("default", "against"):
                shutil.rmtree(tmp / f"run_{r}_{what}", ignore_errors=True)
            pairs.append(pair)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json is not None:
        doc = {"recording": str(rec), "against": args.against, "pairs": pairs, "groundmap": groundmap.__version__}
        args.json.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
