"""``groundmap vibration RECORDING --out DIR``: the IMU-only path (IMU + external odometry, no stereo)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command("vibration", help=(
        "Vibration patches and CUSUM change detection from an IMU and external odometry (odom0/), without\n"
        "stereo: gravity-compensated vertical acceleration (the IMU quaternion, or an AHRS estimate when it has\n"
        "none), patches cut by distance travelled, RMS vertical acceleration per patch (paper Eq 11), CUSUM.\n"
        "Writes DIR/patches.parquet, DIR/patches.csv and DIR/changes.json; with truth/changes.csv in the\n"
        "recording, changes.json also scores the alarms (detection delay, false alarms).\n\nExamples:\n\n"
        "  groundmap vibration runs/asphalt_sand --out out/asphalt_sand\n\n"
        "  groundmap vibration runs/husky --out out/husky --footprint-length 0.99 --footprint-width 0.67 "
        "--min-speed 0.05 --drift 1 --threshold 10"
    ))(vibration)


def vibration(
    recording: Path = typer.Argument(..., help="Recording folder with imu0/ and odom0/."),
    out: Path = typer.Option(..., "--out", help="Output folder (created)."),
    frames_per_patch: int = typer.Option(4, help="Pose-only frames per patch (the paper stitches 4)."),
    spacing_m: float = typer.Option(0.8 / 7.5, "--spacing", help="Distance between pose-only frames, m "
                                    "(default: the paper's 0.8 m/s at 7.5 Hz)."),
    footprint_length_m: float = typer.Option(0.54, "--footprint-length", help="Vehicle footprint length, m."),
    footprint_width_m: float = typer.Option(0.70, "--footprint-width", help="Vehicle footprint width, m."),
    min_speed_mps: float = typer.Option(0.05, "--min-speed",
                                        help="IMU samples taken slower than this (standing, turning on the spot) "
                                        "are not used, m/s."),
    drift: float = typer.Option(0.5, help="CUSUM drift k, in reference sigmas."),
    threshold: float = typer.Option(5.0, help="CUSUM threshold h, in reference sigmas."),
    reference: int = typer.Option(10, help="Patches in the CUSUM reference window (after each restart)."),
    adapt: bool = typer.Option(False, help="Keep updating the CUSUM mean/sigma after the reference window."),
    clip: float = typer.Option(float("inf"), help="Clip the standardised errors to +-CLIP (inf: off, the paper)."),
    speed_tolerance: float = typer.Option(0.0, "--speed-tolerance",
                                          help="Restart the CUSUM when the patch speed leaves the current speed "
                                          "segment by more than this fraction (0: off)."),
    emit: str = typer.Option("imu-complete", help="When a patch is emitted: imu-complete (its IMU window "
                             "closed) or footprint-left (the vehicle footprint has cleared it)."),
    gravity_mps2: float = typer.Option(9.81, "--gravity", help="Gravity removed from the Earth z axis, m/s^2."),
    max_delay_s: float = typer.Option(5.0, "--max-delay", help="Scoring: an alarm this soon after a true change "
                                      "detects it, s."),
) -> None:
    import numpy as np

    from groundmap.errors import InputError, RecordingError
    from groundmap.estimation import (
        CusumConfig,
        DetectorConfig,
        EmitRule,
        PatchConfig,
        patch_table,
        score_changes,
        speed_restarts,
        vibration_patches,
    )
    from groundmap.fusion.imu import vertical_dynamic_acceleration
    from groundmap.io.estimation import read_truth_changes, write_changes, write_patch_table
    from groundmap.io.folder import FolderRecording

    rec = FolderRecording(recording)
    imu, odo = rec.imu(), rec.odometry()
    if imu is None or len(imu) == 0:
        raise RecordingError("no IMU stream (imu0/data.csv): the vibration path needs one", recording)
    if odo is None:
        raise RecordingError("no external odometry (odom0/data.csv): the IMU-only path needs the vehicle "
                             "trajectory to cut patches by distance", recording)
    az = vertical_dynamic_acceleration(imu.t_ns, imu.accel_mps2, quat_wxyz=imu.quat_wxyz, gyro_radps=imu.gyro_radps,
                                       gravity_mps2=gravity_mps2)
    try:
        rule = EmitRule(emit)
    except ValueError as err:
        raise InputError(f"--emit {emit!r}: choose {' or '.join(r.value for r in EmitRule)}") from err
    pcfg = PatchConfig(frames_per_patch=frames_per_patch, footprint_length_m=footprint_length_m,
                       footprint_width_m=footprint_width_m, min_speed_mps=min_speed_mps, emit=rule)
    patches = vibration_patches(imu.t_ns, az, odo, spacing_m=spacing_m, config=pcfg)
    cusum = CusumConfig(drift=drift, threshold=threshold, reference=reference, adapt=adapt, clip=clip)
    table = patch_table(patches)
    restarts = speed_restarts(table.speed_mps, speed_tolerance) if speed_tolerance > 0 else None  # type: ignore[arg-type]
    table = table.with_detection(DetectorConfig(feature=cusum, combined=cusum), restart_before=restarts)
    changes = table.changes("vibration")
    meta: dict[str, object] = {
        "recording": str(recording), "detector": "vibration",
        "attitude": "imu quaternion" if imu.quat_wxyz is not None else "imufusion AHRS",
        "patch_config": {**pcfg.__dict__, "emit": rule.value}, "frame_spacing_m": spacing_m,
        "cusum": {**cusum.__dict__, "clip": None if clip == float("inf") else clip},
        "speed_tolerance": speed_tolerance or None,
        "n_patches": len(table),
    }
    truth_csv = rec.root / "truth" / "changes.csv"
    score = None
    if truth_csv.is_file():
        truth = read_truth_changes(truth_csv)
        span = float((imu.t_ns[-1] - imu.t_ns[0]) * 1e-9)
        score = score_changes(np.array([c.t_ns for c in changes], dtype=np.int64), truth.t_ns,
                              max_delay_s=max_delay_s, duration_s=span)
        meta["score"] = score.to_dict()
        meta["truth_t_ns"] = [int(t) for t in truth.t_ns]
    out.mkdir(parents=True, exist_ok=True)
    write_patch_table(out, table)
    write_changes(out, changes, meta)
    valid = int(np.count_nonzero(np.isfinite(table.features[:, -1])))
    typer.echo(f"{len(table)} patches ({valid} with a vibration feature), {len(changes)} change(s) -> {out}")
    for c in changes:
        typer.echo(f"  change at {c.t_ns * 1e-9:.2f} s, patch {c.patch_id}, "
                   f"({c.position_m[0]:.1f}, {c.position_m[1]:.1f}) m")
    if score is not None:
        delays = ", ".join("missed" if not np.isfinite(d) else f"{d:.2f} s" for d in score.delays_s)
        typer.echo(f"truth: {score.delays_s.size} change(s); delay {delays}; {score.false_alarms} false alarm(s) "
                   f"({score.false_alarms_per_5min:.2f} per 5 min over {score.duration_s:.0f} s)")
