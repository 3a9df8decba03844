"""Calibrate the simulator's true rig from rendered calibration views and score it against the issue's bars.

The views come from groundmap.calib.synthetic, not from the simulator: this measures the calibration steps on the
simulator's rig geometry (sim.rigs.make_rig). The views are checkerboards for the stereo pair, a heated board seen by
the thermal and left cameras, boards lying on the ground at known places for the mount, and a lamp swept along the
VIS-NIR scan line. The bars are focal lengths and principal points within 0.5 %, rotations within 0.2 deg,
translations within 2 mm, and the scan line within 1 px.

    .venv/bin/python benchmarks/bench_calib.py            # demo profile, full view counts, prints JSON
    .venv/bin/python benchmarks/bench_calib.py --quick    # few views: a smoke run (tests/test_calib_benchmark.py)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from groundmap.calib import (
    Board,
    Polarity,
    calibrate_camera,
    calibrate_mount,
    calibrate_stereo,
    calibrate_thermal_to_left,
    calibrate_visnir_line,
)
from groundmap.calib.synthetic import random_board_poses, render_board_gray, render_board_thermal
from groundmap.eval.calibration import bars_met, compare_rigs
from groundmap.geometry import make_transform, transform_points
from groundmap.rig import Rig, ThermalCamera
from groundmap.sim.calibration import covering_board_views


def _lamp_sweep(truth: Rig, profile: Any, rng: np.random.Generator, n_frames: int) -> tuple[list[Any], Any, Any]:
    """Left frames and scanner lines of a lamp on the ground moved along the scan line (wobbling across it)."""
    from groundmap.sim.rigs import scanner_rays_vehicle

    assert truth.stereo is not None and truth.visnir is not None
    left = truth.stereo.left
    centre, dirs = scanner_rays_vehicle(profile)
    n_px = truth.visnir.n_pixels
    frames, stamps, lines = [], [], []
    yy, xx = np.mgrid[0 : left.height_px, 0 : left.width_px]
    idx = np.arange(n_px)
    for k in range(n_frames):
        p_true = 3.0 + (n_px - 7.0) * k / max(n_frames - 1, 1)
        ray = np.array([np.interp(p_true, idx, dirs[:, i]) for i in range(3)])
        ground = centre + (-centre[2] / ray[2]) * ray
        off_m = 0.004 * np.sin(1.3 * k)  # wobble along the vehicle x, across the scan plane
        lamp_v = ground + np.array([off_m, 0.0, 0.0])
        uv, ok = left.project(transform_points(truth.left_from_vehicle, lamp_v[None]))
        img = 35.0 + rng.normal(0, 2.0, (left.height_px, left.width_px))
        if ok[0]:
            img += 190.0 * np.exp(-((xx - uv[0, 0]) ** 2 + (yy - uv[0, 1]) ** 2) / (2 * 3.0**2))
        frames.append((k * 62_500_000, np.clip(img, 0, 255).astype(np.uint8)))
        profile_line = 0.15 + rng.normal(0, 0.003, n_px)
        profile_line += 0.5 * np.exp(-((idx - p_true) ** 2) / (2 * 2.0**2))
        stamps.append(k * 62_500_000)
        lines.append(profile_line[:, None].repeat(4, axis=1))
    return frames, np.asarray(stamps, np.int64), np.stack(lines)


def run(quick: bool, seed: int = 1) -> dict[str, Any]:
    from groundmap.sim.rigs import get_profile, make_rig

    profile = get_profile("demo")
    truth = make_rig(profile)
    assert truth.stereo is not None and truth.thermal is not None and truth.visnir is not None
    rng = np.random.default_rng(seed)
    n_stereo, n_thermal, n_lamp = (6, 9, 30) if quick else (20, 18, 80)
    timings: dict[str, float] = {}
    left, right = truth.stereo.left, truth.stereo.right

    t0 = time.perf_counter()
    board = Board(9, 6, 0.04)
    poses = random_board_poses(
        [(left, np.eye(4)), (right, truth.stereo.right_from_left)],
        board,
        n_stereo,
        rng,
        distance_m=(0.35, 0.9),
        max_tilt_deg=45,
    )
    pairs = [
        (
            f"s{i}",
            render_board_gray(left, board, T, rng, noise=profile.rgb_noise_dn),
            render_board_gray(right, board, truth.stereo.right_from_left @ T, rng, noise=profile.rgb_noise_dn),
        )
        for i, T in enumerate(poses)
    ]
    stereo, rep_stereo = calibrate_stereo(pairs, board)
    timings["stereo_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    tboard = Board(8, 5, 0.05)
    th = truth.thermal
    # aimed at the thermal image's corners, edges and centre in turn, as the simulator's heated-board set
    poses = covering_board_views(
        n_thermal,
        {"cols": tboard.cols, "rows": tboard.rows, "square_m": tboard.square_m},
        th.camera,
        th.thermal_from_left,
        [(left, np.eye(4))],
        rng,
        (0.75, 1.6),
        45.0,
    )
    views = [
        (
            f"t{i}",
            render_board_gray(left, tboard, T, rng),
            render_board_thermal(th.camera, tboard, th.thermal_from_left @ T, rng, blur_px=0.8),
        )
        for i, T in enumerate(poses)
    ]
    thermal_cam, rep_thermal = calibrate_camera(
        [(n, c) for n, _, c in views], tboard, camera="thermal", polarity=Polarity.THERMAL, step="thermal"
    )
    thermal_from_left, thermal_cam, rep_ts = calibrate_thermal_to_left(views, tboard, stereo.left, thermal_cam)
    timings["thermal_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    mboard = Board(9, 6, 0.08)
    R_board = np.stack([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], axis=1)  # flat, face up
    placements = [make_transform(R_board, [x, y, 0.0]) for x, y in ((1.9, 0.35), (2.4, 0.1), (1.6, 0.0))]
    mviews = [
        (f"m{i}", render_board_gray(left, mboard, truth.left_from_vehicle @ P, rng), P)
        for i, P in enumerate(placements)
    ]
    vehicle_from_left, rep_mount = calibrate_mount(mviews, mboard, stereo.left)
    timings["mount_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    frames, stamps, lines = _lamp_sweep(truth, profile, rng, n_lamp)
    scanner, rep_visnir = calibrate_visnir_line(frames, stamps, lines, truth.visnir.wavelengths_nm, degree=3)
    timings["visnir_s"] = time.perf_counter() - t0

    est = Rig(
        vehicle_from_left=vehicle_from_left,
        stereo=stereo,
        thermal=ThermalCamera(thermal_cam, thermal_from_left),
        visnir=scanner,
    )
    errors = compare_rigs(est, truth)
    verdict = bars_met(errors)
    return {
        "profile": profile.name,
        "quick": quick,
        "views": {
            "stereo": rep_stereo.views_used,
            "thermal": rep_thermal.views_used,
            "thermal_stereo": rep_ts.views_used,
            "mount": rep_mount.views_used,
            "lamp_samples": rep_visnir.views_used,
        },
        "rms_px": {
            "stereo": rep_stereo.rms_px,
            "thermal": rep_thermal.rms_px,
            "thermal_stereo": rep_ts.rms_px,
            "mount": rep_mount.rms_px,
            "visnir_line": rep_visnir.rms_px,
        },
        "errors": errors,
        "bars": verdict,
        "all_bars_met": all(v["met"] for v in verdict.values()),
        "timings_s": timings,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="few views (smoke run)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    doc = run(args.quick, args.seed)
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
