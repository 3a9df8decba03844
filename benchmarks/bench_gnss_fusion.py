"""GNSS fusion: our filter (groundmap.odometry.gnss) against GTSAM's incremental fixed-lag smoother, same sequences.

    .venv/bin/python benchmarks/bench_gnss_fusion.py              # both, every case (GTSAM if installed)
    .venv/bin/python benchmarks/bench_gnss_fusion.py --no-gtsam   # ours only
    .venv/bin/python benchmarks/bench_gnss_fusion.py --seeds 5    # more seeds per case

Cases (groundmap.odometry.synthetic_gnss: a 1 m/s lawnmower path of 20 m runs, odometry at 7.5 Hz with 0.5 %
scale error, 0.02 deg/m yaw drift, white noise; fixes at 5 Hz, lever arm (0.2, 0, 0.8) m): rtk-fixed (2 cm),
single (2 m), single with a 30 s outage from 100 s, rtk-fixed with a 5 m jump for 2 s at 60 s. Both estimators
start from the same alignment (ours, frozen when it is good) and see the same odometry steps and fixes; the
output scored is the causal one (each frame's pose when it was given), against the truth in the ENU frame at the
first fix. GTSAM (``pip install gtsam``; not a dependency): Pose3 per frame, BetweenFactorPose3 odometry with the
same noise as ours (translation vo_sigma_frac of the step, yaw vo_yaw_sigma_deg_per_m), GPSFactorArm fixes with
a Huber noise model (k = huber_k), IncrementalFixedLagSmoother (iSAM2) with a ``--lag-s`` window.

Prints per case and estimator: ATE (RMS, m) after the alignment and over the whole run, the largest error, the
largest per-frame correction in the 2 s after an outage's end ("jump"), and the CPU time per frame (ms).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np

from groundmap.geometry import invert
from groundmap.odometry.gnss import EnuFrame, GnssConfig, GnssFusion
from groundmap.odometry.synthetic_gnss import SyntheticGnssRun, field_path, synthetic_run
from groundmap.types import FixType

RATE_HZ = 7.5


@dataclass
class Case:
    name: str
    fix: FixType
    duration_s: float
    outages: list[tuple[float, float]]
    jumps: list[tuple[float, float, float]]


CASES = [
    Case("rtk-fixed", FixType.RTK_FIXED, 120.0, [], []),
    Case("single", FixType.SINGLE, 120.0, [], []),
    Case("single, 30 s outage", FixType.SINGLE, 180.0, [(100.0, 130.0)], []),
    Case("rtk-fixed, 5 m jump 2 s", FixType.RTK_FIXED, 120.0, [], [(60.0, 2.0, 5.0)]),
]


def make_run(case: Case, seed: int) -> SyntheticGnssRun:
    T = field_path(case.duration_s, 1.0, RATE_HZ)
    t = (np.arange(len(T)) * 1e9 / RATE_HZ).astype(np.int64) + 10**12
    return synthetic_run(T, t, fix=case.fix, seed=seed, outages_s=case.outages, jumps=case.jumps)


def run_ours(run: SyntheticGnssRun, config: GnssConfig) -> tuple[np.ndarray, GnssFusion, float]:
    f = GnssFusion(config, vehicle_from_gnss=run.vehicle_from_gnss)
    poses, i, cpu = [], 0, 0.0
    for k, t in enumerate(run.t_ns):
        c0 = time.process_time()
        while i < len(run.fixes) and run.fixes[i].t_ns <= t:
            f.add_fix(run.fixes[i])
            i += 1
        poses.append(f.update(int(t), run.odometry_world_from_vehicle[k]))
        cpu += time.process_time() - c0
    f.finish()
    return np.stack(poses), f, cpu / len(run.t_ns)


def run_gtsam(run: SyntheticGnssRun, config: GnssConfig, ours: GnssFusion, lag_s: float) -> tuple[np.ndarray, float]:
    """GTSAM's iSAM2 fixed-lag smoother from our alignment on; the frames before it keep the odometry's pose."""
    import gtsam

    assert ours.alignment is not None and ours.enu is not None and ours.align_t_ns is not None
    A = ours.alignment.enu_from_world
    A_inv = invert(A)
    enu = ours.enu
    k0 = int(np.searchsorted(run.t_ns, ours.align_t_ns))
    W = run.odometry_world_from_vehicle
    lever = run.vehicle_from_gnss[:3, 3]
    smoother = gtsam.IncrementalFixedLagSmoother(lag_s)
    huber = gtsam.noiseModel.mEstimator.Huber.Create(config.huber_k)
    fixes = [(f, enu.enu(f.latitude_deg, f.longitude_deg, f.altitude_m), f.covariance_enu_m2) for f in run.fixes]
    i = 0
    while i < len(fixes) and fixes[i][0].t_ns <= run.t_ns[k0]:
        i += 1
    poses = [W[k] for k in range(k0)]
    cpu = 0.0
    last = gtsam.Pose3(A @ W[k0])
    for k in range(k0, len(run.t_ns)):
        c0 = time.process_time()
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        key = gtsam.symbol("x", k)
        t_s = (run.t_ns[k] - run.t_ns[0]) * 1e-9
        if k == k0:
            P = ours.alignment.covariance  # (yaw, t): the pose prior's sigmas, rotation (roll, pitch tight, yaw)
            sig = np.array([1e-3, 1e-3, np.sqrt(P[0, 0]), *np.sqrt(np.diag(P)[1:] + 1e-6)])
            graph.add(gtsam.PriorFactorPose3(key, last, gtsam.noiseModel.Diagonal.Sigmas(sig)))
            values.insert(key, last)
        else:
            M = invert(W[k - 1]) @ W[k]
            length = float(np.linalg.norm(M[:3, 3]))
            s_t = max(config.vo_sigma_min_m, config.vo_sigma_frac * length)
            s_yaw = np.hypot(np.radians(config.vo_yaw_sigma_deg_per_m) * length, 1e-4)
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-4, 1e-4, s_yaw, s_t, s_t, s_t]))
            graph.add(gtsam.BetweenFactorPose3(gtsam.symbol("x", k - 1), key, gtsam.Pose3(M), noise))
            last = last.compose(gtsam.Pose3(M))
            values.insert(key, last)
        stamps[key] = t_s
        while i < len(fixes) and fixes[i][0].t_ns <= run.t_ns[k]:
            fix, z, cov = fixes[i]
            i += 1
            span = run.t_ns[k] - run.t_ns[k - 1] if k > 0 else 1
            behind = min(max((run.t_ns[k] - fix.t_ns) / span, 0.0), 1.0)
            R = last.rotation().matrix()
            back = behind * (R @ (invert(W[k]) @ W[k - 1])[:3, 3]) if k > 0 else np.zeros(3)
            # the fix moved forward along the step to the frame's stamp (as ours does)
            model = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Gaussian.Covariance(cov))
            graph.add(gtsam.GPSFactorArm(key, z - back, lever, model))
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for kk, tt in stamps.items():
            ts.insert((kk, tt))
        smoother.update(graph, values, ts)
        est = smoother.calculateEstimate()
        last = est.atPose3(key)
        cpu += time.process_time() - c0
        poses.append(A_inv @ last.matrix())
    return np.stack(poses), cpu / (len(run.t_ns) - k0)


def score(run: SyntheticGnssRun, world_from_vehicle: np.ndarray, f: GnssFusion) -> dict[str, float]:
    assert f.alignment is not None and f.enu is not None
    A = f.alignment.enu_from_world
    est = np.einsum("ij,njk->nik", A, world_from_vehicle)[:, :3, 3]
    geo = EnuFrame(run.origin).geodetic(run.truth_enu_from_vehicle[:, :3, 3])
    truth = f.enu.enu(geo[:, 0], geo[:, 1], geo[:, 2])
    err = np.linalg.norm(est - truth, axis=1)
    k0 = int(np.searchsorted(run.t_ns, f.align_t_ns))
    t_s = (run.t_ns - run.t_ns[0]) * 1e-9
    jump = float("nan")
    for _, end in run.outages_s:
        # the correction each frame got beyond the odometry's own motion, in the 2 s after the outage
        vo = np.einsum("ij,njk->nik", A, run.odometry_world_from_vehicle)[:, :3, 3]
        corr = np.linalg.norm(np.diff(est, axis=0) - np.diff(vo, axis=0), axis=1)
        after = (t_s[1:] >= end) & (t_s[1:] < end + 2.0)
        jump = float(corr[after].max())
    return {
        "ate_m": float(np.sqrt(np.mean(err[k0:] ** 2))),
        "ate_all_m": float(np.sqrt(np.mean(err**2))),
        "max_m": float(err[k0:].max()),
        "jump_m": jump,
        "align_s": float(t_s[k0]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--no-gtsam", action="store_true")
    ap.add_argument("--lag-s", type=float, default=5.0)
    args = ap.parse_args()
    config = GnssConfig()
    try:
        import gtsam  # noqa: F401

        with_gtsam = not args.no_gtsam
    except ImportError:
        with_gtsam = False
    print(
        f"{'case':26s} {'estimator':10s} {'ATE m':>8s} {'ATE all':>8s} {'max m':>7s} {'jump m':>7s} "
        f"{'align s':>7s} {'ms/frame':>8s}"
    )
    for case in CASES:
        rows: dict[str, list[dict[str, float]]] = {"ours": [], "gtsam": []}
        for seed in range(args.seeds):
            run = make_run(case, seed)
            poses, f, cpu = run_ours(run, config)
            rows["ours"].append({**score(run, poses, f), "cpu_ms": cpu * 1e3})
            if with_gtsam:
                gposes, gcpu = run_gtsam(run, config, f, args.lag_s)
                rows["gtsam"].append({**score(run, gposes, f), "cpu_ms": gcpu * 1e3})
        for name, r in rows.items():
            if not r:
                continue
            m = {k: float(np.mean([x[k] for x in r])) for k in r[0]}
            print(
                f"{case.name:26s} {name:10s} {m['ate_m']:8.3f} {m['ate_all_m']:8.3f} {m['max_m']:7.3f} "
                f"{m['jump_m']:7.3f} {m['align_s']:7.1f} {m['cpu_ms']:8.3f}"
            )


if __name__ == "__main__":
    main()
