"""Simulator cost: seconds of wall (and CPU) time per simulated second, per profile.

    .venv/bin/python benchmarks/bench_sim.py              # demo 30 s grass-to-paved + paper 2 s
    .venv/bin/python benchmarks/bench_sim.py --quick      # tiny run (used by the smoke test)

The issue's bar: a 30 s demo run in <= 60 s on the 2-core machine. Wall time depends on what else runs on the
machine, so the CPU time (all threads) and the load average are printed too. Measured (docs/simulator.md, Cost):

    --profiles demo --demo-s 30    wall 37.8 s, CPU 69.3 s, load average 0.5 before / 1.9 after (67.7 s wall
                                   at load 3.1 / 4.9 a few commits earlier, with another job holding 1.2 cores)
    --profiles paper --paper-s 2   wall 17.2 s, CPU 30.6 s (15.3 CPU-s per simulated s), load 1.9 / 2.4
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

from groundmap.native import DEFAULT_THREADS
from groundmap.sim import simulate


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return float(r.ru_utime + r.ru_stime)


def run(
    profile: str,
    scenario: str,
    duration_s: float,
    threads: int | None,
    keep: Path | None,
    disparity_every: int | None = None,
) -> dict[str, float]:
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    out = (keep or tmp) / f"{scenario}-{profile}-{duration_s:g}s"
    try:
        t0, c0 = time.perf_counter(), _cpu_s()
        simulate(
            out,
            scenario=scenario,
            duration_s=duration_s,
            profile=profile,
            seed=0,
            overwrite=True,
            n_threads=DEFAULT_THREADS if threads is None else threads,
            disparity_every=disparity_every,
        )
        wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    finally:
        if keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return {
        "wall_s": wall,
        "cpu_s": cpu,
        "wall_per_sim_s": wall / duration_s,
        "cpu_per_sim_s": cpu / duration_s,
        "size_mb": size / 1e6,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a 0.5 s demo run only")
    ap.add_argument("--profiles", default="demo,paper")
    ap.add_argument("--demo-s", type=float, default=30.0)
    ap.add_argument("--paper-s", type=float, default=2.0)
    ap.add_argument("--scenario", default="grass-to-paved")
    ap.add_argument("--threads", type=int, default=None, help="threads for ray casting (default: all cores)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the recordings under this folder")
    ap.add_argument(
        "--disparity-every",
        type=int,
        default=None,
        help="truth disparity for every n-th stereo frame only (default: the profile's)",
    )
    args = ap.parse_args(argv)
    plan = (
        [("demo", 0.5)]
        if args.quick
        else [(p, args.demo_s if p == "demo" else args.paper_s) for p in args.profiles.split(",")]
    )
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    for profile, dur in plan:
        r = run(profile, args.scenario, dur, args.threads, args.keep, args.disparity_every)
        sub = f" disparity every {args.disparity_every}" if args.disparity_every else ""
        print(
            f"{profile:6s}{sub} {args.scenario} {dur:5.1f} s simulated: wall {r['wall_s']:7.1f} s "
            f"({r['wall_per_sim_s']:.2f} s per simulated s), CPU {r['cpu_s']:7.1f} s "
            f"({r['cpu_per_sim_s']:.2f} s/s), output {r['size_mb']:.0f} MB",
            flush=True,
        )
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
