"""Ground estimation on a simulated recording, with truth geometry in place of stereo: the detection bar.

The pipeline's stereo points are replaced by ideal ones: a 2 cm grid 0.5-6 m ahead of the vehicle (truth pose),
on the truth elevation, coloured from the rendered left image (projection through the rig), with the truth
temperature and NDVI rasters (ideal thermal and VIS-NIR fusion, NDVI on every point); the IMU is the
recording's ``imu0`` stream (its quaternions). Patches, the 21 features and the CUSUM run as in the pipeline,
and every detector (all features, each group) is scored against ``truth/changes.csv``.

    groundmap simulate runs/g2p --scenario grass-to-paved --profile demo
    .venv/bin/python benchmarks/bench_estimation_sim.py runs/g2p                 # footprint-left emission
    .venv/bin/python benchmarks/bench_estimation_sim.py runs/g2p --emit imu-complete

Prints, per detector, its alarm stamps (s from the first pose), the delay after each true change, false and
early alarms (``--max-delay-s``, default the issue's 2.0 s), and the wall time.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml

from groundmap.estimation import EmitRule, PatchBuilder, PatchConfig, patch_table
from groundmap.eval.changes import score_changes
from groundmap.fusion.imu import vertical_dynamic_acceleration
from groundmap.geometry import OutOfRange, Trajectory, invert, transform_from_pose
from groundmap.io.estimation import read_truth_changes
from groundmap.io.folder import FolderRecording
from groundmap.mapping.grid import MapGeometry

DETECTORS = ("all", "colour", "thermal", "ndvi", "vibration")


def main(argv: Sequence[str] | None = None) -> dict[str, dict[str, object]]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", type=Path, help="a simulated recording (with truth/)")
    ap.add_argument("--emit", default=EmitRule.FOOTPRINT_LEFT.value, choices=[r.value for r in EmitRule])
    ap.add_argument("--max-delay-s", type=float, default=2.0)
    ap.add_argument("--spacing-m", type=float, default=0.02, help="ideal point grid spacing")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    rec = FolderRecording(args.recording)
    rig = rec.rig
    imu = rec.imu()
    if rig is None or rig.stereo is None or imu is None:
        raise SystemExit(f"{args.recording}: needs rig.yaml with a stereo camera and an imu0 stream")
    truth_dir = rec.root / "truth"
    geo = MapGeometry.from_dict(yaml.safe_load((truth_dir / "map.yaml").read_text())["geometry"])
    rasters = {k: np.load(truth_dir / f"{k}.npy") for k in ("elevation_m", "temperature_degc", "ndvi")}
    poses = np.loadtxt(truth_dir / "poses.csv", delimiter=",", skiprows=1, ndmin=2)
    traj = Trajectory(poses[:, 0].astype(np.int64), transform_from_pose(poses[:, 1:4], poses[:, [7, 4, 5, 6]]))
    az = vertical_dynamic_acceleration(imu.t_ns, imu.accel_mps2, quat_wxyz=imu.quat_wxyz, gyro_radps=imu.gyro_radps)
    s = args.spacing_m
    gx, gy = np.meshgrid(np.arange(0.5, 6.0, s), np.arange(-1.0, 1.0, s))
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    builder = PatchBuilder(PatchConfig(emit=EmitRule(args.emit)))
    patches, k = [], 0
    for pair in rec.stereo_pairs():
        j = int(np.searchsorted(imu.t_ns, pair.t_ns))
        builder.add_imu(imu.t_ns[k:j], az[k:j])
        k = j
        T = traj.interpolate([pair.t_ns], OutOfRange.CLAMP)[0]
        xy = grid @ T[:2, :2].T + T[:2, 3]
        r, c, ok = geo.cell_of(xy[:, 0], xy[:, 1])
        z = rasters["elevation_m"][r, c].astype(np.float64)
        ok &= np.isfinite(z)
        pts, r, c = np.column_stack([xy, z])[ok], r[ok], c[ok]
        cam_from_world = invert(T @ rig.vehicle_from_left)
        uv, vis = rig.stereo.left.project(pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3])
        img = pair.left.load()
        ui = np.clip(np.rint(uv[vis]).astype(np.int64), 0, [img.shape[1] - 1, img.shape[0] - 1])
        pts, r, c = pts[vis], r[vis], c[vis]
        patches += builder.add_frame(
            pair.t_ns,
            T,
            pts,
            rgb=img[ui[:, 1], ui[:, 0]],
            temperature_degc=rasters["temperature_degc"][r, c],
            ndvi=rasters["ndvi"][r, c],
        )
    builder.add_imu(imu.t_ns[k:], az[k:])
    patches += builder.finish()
    table = patch_table(patches).with_detection()
    truth = read_truth_changes(truth_dir / "changes.csv")
    t0 = int(traj.t_ns[0])
    span_s = float((traj.t_ns[-1] - t0) * 1e-9)
    out: dict[str, dict[str, object]] = {}
    assert table.alarms is not None
    for det in DETECTORS:
        alarm_ns = table.emitted_ns[table.alarms.detector_alarms(det)]
        score = score_changes(alarm_ns, truth.t_ns, max_delay_s=args.max_delay_s, duration_s=span_s)
        out[det] = {"alarms_s": [round((int(t) - t0) * 1e-9, 3) for t in alarm_ns], **score.to_dict()}
    out["run"] = {
        "recording": str(args.recording),
        "emit": args.emit,
        "patches": len(table),
        "truth_s": [round((int(t) - t0) * 1e-9, 3) for t in truth.t_ns],
        "wall_s": round(time.perf_counter() - t_start, 2),
    }
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
