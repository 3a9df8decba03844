"""What `groundmap demo` costs, step by step: simulate, run, score (wall and CPU seconds).

    .venv/bin/python benchmarks/bench_demo.py            # the demo itself: 14 s grass-to-paved, seed 7
    .venv/bin/python benchmarks/bench_demo.py --quick    # 1 s (used by the smoke test)

Issue 6's bar is the README's demo command from a fresh clone in <= 3 minutes on the 2-core machine; that adds
the set-up time (about 25 s with uv) to what this prints. Wall time depends on what else runs on the machine, so
CPU time and the load average are printed too.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return float(r.ru_utime + r.ru_stime)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="1 s of simulation only")
    ap.add_argument("--duration-s", type=float, default=14.0)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args(argv)
    from groundmap.eval.score_run import evaluate_run
    from groundmap.report.build import write_run_report
    from groundmap.runner import run_recording
    from groundmap.sim import simulate

    dur = 1.0 if args.quick else args.duration_s
    tmp = Path(tempfile.mkdtemp(prefix="bench_demo_"))
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    try:
        steps: list[tuple[str, float, float]] = []
        t0, c0 = time.perf_counter(), _cpu_s()
        rec = simulate(
            tmp / "rec", scenario="grass-to-paved", duration_s=dur, profile="demo", seed=args.seed, disparity_every=10
        )
        steps.append(("simulate", time.perf_counter() - t0, _cpu_s() - c0))
        t0, c0 = time.perf_counter(), _cpu_s()
        doc = run_recording(rec, tmp / "run", progress=False, report=write_run_report)
        steps.append(("run", time.perf_counter() - t0, _cpu_s() - c0))
        t0, c0 = time.perf_counter(), _cpu_s()
        evaluate_run(tmp / "run", rec)
        steps.append(("eval", time.perf_counter() - t0, _cpu_s() - c0))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for name, wall, cpu in steps:
        print(f"{name:9s} wall {wall:7.1f} s   CPU {cpu:7.1f} s")
    print(
        f"{'total':9s} wall {sum(s[1] for s in steps):7.1f} s   CPU {sum(s[2] for s in steps):7.1f} s   "
        f"({dur:g} s simulated; pipeline real-time factor {doc['real_time_factor']:.2f})"
    )
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
