"""CPU cost and accuracy of the windowed stereo bundle adjustment (groundmap.odometry.window) against GTSAM.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_window.py                 # windows, ours and GTSAM
    .venv/bin/python benchmarks/bench_window.py --tracks 300 700 1500 --repeats 3
    .venv/bin/python benchmarks/bench_window.py --sequence 40                          # fixed-lag over a drive

Windows: ``SyntheticWindow`` (KITTI-like: 1242x375, f = 718 px, 0.54 m baseline, 1 m between keyframes), K = 7
keyframes, N tracks per keyframe, 0.3 px noise, 5 % gross outliers (5-40 px) in the moving keyframes. Every
solver starts from the same values (truth perturbed by 0.3 deg and 5 cm per moving keyframe, the points
triangulated as ``SlidingWindowBA`` does) and solves the same cost: reprojection in both images, Huber 1 px on
each observation's whitened norm, the oldest keyframe fixed. GTSAM: ``GenericStereoFactor3D`` with sigmas
(1, 1, 1/sqrt 2) on (u_left, u_right, mean v) and ``NonlinearEqualityPose3`` on the oldest keyframe, optimised by
``LevenbergMarquardtOptimizer`` (its default ordering eliminates the points first, as a Schur complement does).
Graph building (a Python loop over observations: GTSAM's Python API has no batch factor constructor) and
optimising are timed separately. CPU time of this process (``time.process_time``), median of ``--repeats``.

``--sequence N``: N keyframes driven one by one as the front end would: each seeded by the true relative motion
perturbed, ``add_keyframe`` + ``optimize``; the per-keyframe CPU time and the last pose's errors; with GTSAM, its
``BatchFixedLagSmoother`` (lag = K keyframes) over the same observations.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: OpenBLAS's spinning threads cost 100x here

import argparse
import time
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from groundmap.odometry.synthetic_window import SyntheticWindow
from groundmap.odometry.window import SlidingWindowBA, WindowConfig

try:
    import gtsam
except ImportError:  # optional: the comparison is skipped
    gtsam = None


def perturb(T: np.ndarray, rng: np.random.Generator, rot_deg: float = 0.3, trans_m: float = 0.05) -> np.ndarray:
    d = np.eye(4)
    d[:3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(rot_deg) / np.sqrt(3), 3)).as_matrix()
    d[:3, 3] = rng.normal(0, trans_m / np.sqrt(3), 3)
    return d @ T


def pose_errors(est: dict[int, np.ndarray], truth: np.ndarray) -> tuple[float, float]:
    """Max over keyframes of (rotation deg, camera position mm)."""
    rot, pos = 0.0, 0.0
    for k, T in est.items():
        d = T[:3, :3] @ truth[k, :3, :3].T
        rot = max(rot, float(np.degrees(Rotation.from_matrix(d).magnitude())))
        c_e = -T[:3, :3].T @ T[:3, 3]
        c_t = -truth[k, :3, :3].T @ truth[k, :3, 3]
        pos = max(pos, 1e3 * float(np.linalg.norm(c_e - c_t)))
    return rot, pos


def make_ba(sw: SyntheticWindow, guesses: list[np.ndarray], cfg: WindowConfig) -> SlidingWindowBA:
    ba = SlidingWindowBA(sw.fx, sw.fy, sw.cx, sw.cy, sw.baseline_m, cfg)
    for k, kf in enumerate(sw.keyframes):
        ba.add_keyframe(k, guesses[k], kf.track_ids, kf.uv_left, kf.uv_right)
    return ba


def run_ours(sw: SyntheticWindow, guesses: list[np.ndarray], cfg: WindowConfig) -> tuple[float, dict[int, Any], int]:
    ba = make_ba(sw, guesses, cfg)
    t0 = time.process_time()
    out = ba.optimize()
    return time.process_time() - t0, out, ba.stats.iterations


def run_gtsam(
    sw: SyntheticWindow, guesses: list[np.ndarray], huber_px: float, iterations: int
) -> tuple[float, float, dict[int, Any], int]:
    assert gtsam is not None
    init = make_ba(sw, guesses, WindowConfig(iterations=0))
    init.optimize()  # triangulates: the same starting points as ours
    ids, X = init.points()
    t0 = time.process_time()
    X_ = gtsam.symbol_shorthand.X
    L_ = gtsam.symbol_shorthand.L
    K = gtsam.Cal3_S2Stereo(sw.fx, sw.fy, 0.0, sw.cx, sw.cy, sw.baseline_m)
    model = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(huber_px),
        gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0, 1.0, 1.0 / np.sqrt(2.0)])),
    )
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, kf in enumerate(sw.keyframes):
        values.insert(X_(k), gtsam.Pose3(np.linalg.inv(guesses[k])))
        sel = np.isin(kf.track_ids, ids)
        vm = 0.5 * (kf.uv_left[sel, 1] + kf.uv_right[sel, 1])
        for j, ul, ur, v in zip(kf.track_ids[sel], kf.uv_left[sel, 0], kf.uv_right[sel, 0], vm, strict=True):
            graph.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(ul, ur, v), model, X_(k), L_(int(j)), K))
    for j, p in zip(ids, X, strict=True):
        values.insert(L_(int(j)), gtsam.Point3(p))
    graph.add(gtsam.NonlinearEqualityPose3(X_(0), gtsam.Pose3(np.linalg.inv(guesses[0]))))
    t1 = time.process_time()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(0.0)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    t2 = time.process_time()
    out = {k: np.linalg.inv(result.atPose3(X_(k)).matrix()) for k in range(len(sw.keyframes))}
    return t1 - t0, t2 - t1, out, int(opt.iterations())


def windows(args: argparse.Namespace) -> None:
    print(
        f"K = {args.keyframes} keyframes, noise {args.noise_px} px, outliers {100 * args.outliers:.0f} %, "
        f"up to {args.iterations} iterations, median of {args.repeats}; CPU ms; errors: max over keyframes"
    )
    print(
        f"{'tracks/kf':>9} {'obs':>6} {'solver':<30} {'build ms':>8} {'solve ms':>8} {'iters':>5} "
        f"{'rot mdeg':>8} {'pos mm':>7}"
    )
    for n in args.tracks:
        rows: dict[str, list[tuple[float, float, int, float, float]]] = {}
        n_obs = 0
        for rep in range(args.repeats):
            sw = SyntheticWindow.make(args.keyframes, n, args.noise_px, args.outliers, seed=100 + rep)
            n_obs = sum(kf.track_ids.size for kf in sw.keyframes)
            rng = np.random.default_rng(rep)
            guesses = [sw.camera_from_world[0]] + [perturb(T, rng) for T in sw.camera_from_world[1:]]
            for name, cfg in (
                ("ours native, Huber (= GTSAM)", WindowConfig(iterations=args.iterations, outlier_px=1e9)),
                (
                    "ours numpy, Huber (= GTSAM)",
                    WindowConfig(iterations=args.iterations, outlier_px=1e9, backend="numpy"),
                ),
                ("ours native, Huber + 5 px gate", WindowConfig(iterations=args.iterations)),
            ):
                dt, out, it = run_ours(sw, guesses, cfg)
                rows.setdefault(name, []).append((0.0, dt, it, *pose_errors(out, sw.camera_from_world)))
            if gtsam is not None and not args.no_gtsam:
                tb, ts, out, it = run_gtsam(sw, guesses, 1.0, args.iterations)
                rows.setdefault("GTSAM 4.3 LM, Huber", []).append((tb, ts, it, *pose_errors(out, sw.camera_from_world)))
        for name, vals in rows.items():
            a = np.median(np.array(vals), axis=0)
            print(
                f"{n:>9} {n_obs:>6} {name:<30} {1e3 * a[0]:>8.1f} {1e3 * a[1]:>8.1f} {a[2]:>5.0f} "
                f"{1e3 * a[3]:>8.2f} {a[4]:>7.2f}"
            )


def sequence(args: argparse.Namespace) -> None:
    n_kf = args.sequence
    sw = SyntheticWindow.make(n_kf, args.tracks[0], args.noise_px, args.outliers, seed=7, mean_life=args.mean_life)
    rng = np.random.default_rng(0)
    truth = sw.camera_from_world
    # front-end motions: the true relative motion perturbed (0.05 deg, 1 cm), composed onto the last estimate
    rel = [truth[k] @ np.linalg.inv(truth[k - 1]) for k in range(1, n_kf)]
    rel_meas = [perturb(r, rng, 0.05, 0.01) for r in rel]
    cfg = WindowConfig(
        keyframes=args.keyframes, iterations=args.iterations, fixed_observers=args.fixed_observers, backend=args.backend
    )
    ba = SlidingWindowBA(sw.fx, sw.fy, sw.cx, sw.cy, sw.baseline_m, cfg)
    est = {0: truth[0]}
    cpu = []
    n_obs = []
    iters = []
    for k, kf in enumerate(sw.keyframes):
        guess = truth[0] if k == 0 else rel_meas[k - 1] @ est[k - 1]
        t0 = time.process_time()
        ba.add_keyframe(k, guess, kf.track_ids, kf.uv_left, kf.uv_right)
        out = ba.optimize()
        cpu.append(time.process_time() - t0)
        n_obs.append(ba.stats.observations)
        iters.append(ba.stats.iterations)
        est.update(out)
    c = np.array(cpu[args.keyframes :]) * 1e3
    rot, pos = pose_errors({n_kf - 1: est[n_kf - 1]}, truth)
    print(
        f"sequence: {n_kf} keyframes, {args.tracks[0]} tracks/kf, K = {args.keyframes}: ours {np.median(c):.1f} ms "
        f"median per keyframe (max {c.max():.1f}), {int(np.median(n_obs))} observations, "
        f"{np.median(iters):.0f} iterations; fixed observers {args.fixed_observers}, {args.backend}; last pose "
        f"{1e3 * rot:.2f} mdeg, {pos:.1f} mm"
    )
    chained = truth[0]
    for r in rel_meas:
        chained = r @ chained
    rot, pos = pose_errors({n_kf - 1: chained}, truth)
    print(f"  the front-end motions chained: last pose {1e3 * rot:.2f} mdeg, {pos:.1f} mm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tracks", type=int, nargs="+", default=[300, 700, 1500])
    ap.add_argument("--keyframes", type=int, default=7)
    ap.add_argument("--noise-px", type=float, default=0.3)
    ap.add_argument("--outliers", type=float, default=0.05)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mean-life", type=float, default=5.0)
    ap.add_argument("--sequence", type=int, default=0, help="drive this many keyframes through the fixed lag")
    ap.add_argument("--fixed-observers", type=int, default=WindowConfig.fixed_observers)
    ap.add_argument("--backend", default="auto", choices=["auto", "native", "numpy"])
    ap.add_argument("--no-gtsam", action="store_true")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f}; GTSAM {'not installed' if gtsam is None else 'installed'}")
    if args.sequence:
        sequence(args)
    else:
        windows(args)


if __name__ == "__main__":
    main()
