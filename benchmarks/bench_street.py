"""Today's odometry on a simulated street drive (docs/simulator.md "The street"): the baseline of issue 18.

    .venv/bin/groundmap simulate runs/street --profile car --scenario street --duration-s 32 --seed 7
    .venv/bin/python benchmarks/bench_street.py runs/street

Runs :class:`~groundmap.odometry.StereoOdometry` (default config) on every stereo pair and prints the KITTI-style
relative errors over groundmap eval's lengths for a car drive (100 and 200 m: ``groundmap.eval.score_run``) and over
2-10 m, the ATE-free end-point drift, the health counts, the fallbacks by reason and the CPU time per frame.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from groundmap.eval.trajectory import relative_errors
from groundmap.odometry import OdometryConfig, StereoOdometry

sys.path.insert(0, str(Path(__file__).parent))
from bench_odometry import load_recording


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", type=Path)
    args = ap.parse_args(argv)
    rect, vehicle_from_left, pairs, truth = load_recording(args.recording, None)
    if truth is None:
        raise SystemExit(f"{args.recording}: no truth/poses.tum")
    vo = StereoOdometry(rect, vehicle_from_left, OdometryConfig())
    cpu = 0.0
    for t_ns, left, right in pairs:
        c = time.process_time()
        vo.update(t_ns, left, right)
        cpu += time.process_time() - c
    est = vo.result()
    p = est.world_from_body[:, :3, 3]
    path_m = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    print(f"odometry on {args.recording}: {len(pairs)} frames, {path_m:.1f} m (estimate)")
    for lengths in ((100.0, 200.0), (2.0, 4.0, 6.0, 8.0, 10.0)):
        use = tuple(L for L in lengths if path_m > L)
        err = relative_errors(truth, est, lengths_m=use)
        print(
            f"  KITTI-style over {use} m: translation {err.translation_pct:.3f} %, rotation "
            f"{err.rotation_deg_per_m:.5f} deg/m ({err.n_pairs} pairs)"
        )
    reasons = collections.Counter(s.reason for s in vo.steps if s.reason)
    print(f"  health {vo.health()}; fallbacks by reason {dict(reasons)}")
    print(f"  CPU {1e3 * cpu / max(len(pairs), 1):.1f} ms per frame (all threads)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
