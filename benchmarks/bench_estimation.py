"""Speed of ground estimation: patch building per stereo frame, features per patch, CUSUM per patch, AHRS.

A synthetic drive at the paper's rates (0.8 m/s, stereo at 7.5 Hz with ``--points`` ground points per frame
seen 1-6 m ahead, each with RGB, temperature and NDVI; IMU at 128 Hz) is fed to a :class:`PatchBuilder` the way
the pipeline feeds it; every emitted patch then goes through the 21-feature :class:`ChangeDetector`.

    .venv/bin/python benchmarks/bench_estimation.py                 # 50k points per frame, 20 s of driving
    .venv/bin/python benchmarks/bench_estimation.py --points 200000
    .venv/bin/python benchmarks/bench_estimation.py --quick         # tiny input (the smoke test runs this)

Prints seconds per frame (mean and 95th percentile of ``add_frame``, emission included), per patch (CUSUM),
per IMU sample (the imufusion AHRS attitude), and the real-time factor of the frame loop.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence

import numpy as np

from groundmap.estimation import ChangeDetector, PatchBuilder
from groundmap.fusion.imu import vertical_dynamic_acceleration
from groundmap.geometry import make_transform

SPEED_MPS = 0.8
STEREO_HZ = 7.5
IMU_HZ = 128.0


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=50_000, help="ground points per stereo frame")
    ap.add_argument("--duration-s", type=float, default=20.0)
    ap.add_argument("--quick", action="store_true", help="tiny input: 2000 points, 4 s")
    args = ap.parse_args(argv)
    n_pts, dur = (2000, 4.0) if args.quick else (args.points, args.duration_s)
    rng = np.random.default_rng(0)
    n_frames = int(dur * STEREO_HZ)
    dt_imu = int(1e9 / IMU_HZ)
    builder, detector = PatchBuilder(), ChangeDetector()
    frame_s, patch_s, patches = [], [], 0
    t_imu = 0
    for k in range(n_frames):
        t = int(k * 1e9 / STEREO_HZ)
        x = SPEED_MPS * t * 1e-9
        ts = np.arange(t_imu, t, dt_imu, dtype=np.int64)
        t_imu = int(ts[-1]) + dt_imu if ts.size else t_imu
        pts = np.stack(
            [rng.uniform(x + 1.0, x + 6.0, n_pts), rng.uniform(-2.0, 2.0, n_pts), rng.normal(0.0, 0.01, n_pts)], axis=1
        )
        rgb = rng.integers(0, 256, (n_pts, 3), dtype=np.uint8)
        temp, ndvi = rng.normal(25.0, 2.0, n_pts), rng.uniform(-0.2, 0.9, n_pts)
        t0 = time.perf_counter()
        builder.add_imu(ts, rng.normal(0.0, 0.05, ts.size))
        out = builder.add_frame(t, make_transform(t=[x, 0.0, 0.0]), pts, rgb=rgb, temperature_degc=temp, ndvi=ndvi)
        frame_s.append(time.perf_counter() - t0)
        for p in out:
            t1 = time.perf_counter()
            detector.update(p.features.values)
            patch_s.append(time.perf_counter() - t1)
            patches += 1
    n_imu = int(dur * IMU_HZ)
    tq = np.arange(n_imu, dtype=np.int64) * dt_imu
    acc = np.tile([0.0, 0.0, 9.81], (n_imu, 1)) + rng.normal(0, 0.1, (n_imu, 3))
    t2 = time.perf_counter()
    vertical_dynamic_acceleration(tq, acc, gyro_radps=rng.normal(0, 0.01, (n_imu, 3)))
    ahrs_s = (time.perf_counter() - t2) / n_imu
    fs = np.asarray(frame_s)
    res = {
        "frame_mean_s": float(fs.mean()),
        "frame_p95_s": float(np.percentile(fs, 95)),
        "cusum_per_patch_s": float(np.mean(patch_s)) if patch_s else float("nan"),
        "ahrs_per_sample_s": ahrs_s,
        "realtime_factor": float((1.0 / STEREO_HZ) / fs.mean()),
        "patches": float(patches),
        "points_per_frame": float(n_pts),
    }
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
