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
        "--min-speed 0.05 --drift 1 --threshold 10\n\n"
        "  # watch log(RMS 1-5 Hz / RMS above 20 Hz x speed^0.70) on 2-frame patches (learnt on BorealTC "
        "training runs, docs/estimation.md):\n\n"
        "  groundmap vibration runs/asphalt_sand --out out/asphalt_sand --footprint-length 0.99 "
        "--footprint-width 0.67 --frames-per-patch 2 --band-low 1 --band-high 5 --ratio-low 20 --log "
        "--speed-exponent -0.70 --min-sigma 0.60 --drift 1 --threshold 5 --reference 20 --adapt"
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
    threshold: float = typer.Option(5.0, help="CUSUM threshold h, in reference sigmas (the pipeline's default is "
                                    "8 with a 6-patch reference: docs/estimation.md says why they differ)."),
    reference: int = typer.Option(10, help="Patches in the CUSUM reference window (after each restart)."),
    adapt: bool = typer.Option(False, help="Keep updating the CUSUM mean/sigma after the reference window."),
    clip: float = typer.Option(float("inf"), help="Clip the standardised errors to +-CLIP (inf: off, the paper)."),
    band_low_hz: float = typer.Option(0.0, "--band-low", help="Take the RMS of the vertical acceleration above "
                                      "this frequency only (causal Butterworth high-pass), Hz; 0: off (the "
                                      "paper)."),
    band_high_hz: float = typer.Option(0.0, "--band-high", help="... and below this frequency only (low-pass), "
                                       "Hz; 0: off (the paper)."),
    log: bool = typer.Option(False, "--log/--no-log", help="The CUSUM watches log(RMS) instead of the RMS."),
    speed_exponent: float = typer.Option(0.0, "--speed-exponent", help="With --log: watch log(RMS) - B log(speed), "
                                         "i.e. RMS / speed^B with the patch speed from the odometry; 0: off."),
    ratio_low_hz: float = typer.Option(0.0, "--ratio-low", help="Watch the band RMS divided by the RMS above this "
                                       "frequency (the spectral shape), Hz; 0: off."),
    forward_only: bool = typer.Option(False, "--forward-only", help="Leave out of the watched RMS the samples "
                                      "taken while reversing (odometry forward speed below --min-speed)."),
    max_accel_mps2: float = typer.Option(float("inf"), "--max-accel", help="Leave out of the watched RMS the "
                                         "samples within --settle s of a speed change faster than this, m/s^2 "
                                         "(starts, stops); inf: off."),
    settle_s: float = typer.Option(0.5, "--settle", help="Half-width of the window --max-accel leaves out, s."),
    min_sigma: float = typer.Option(0.0, "--min-sigma", help="Floor on the CUSUM reference sigma, in the watched "
                                    "value's units (log units with --log); 0: off."),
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
        VibrationDetection,
        vibration_table,
    )
    from groundmap.eval.changes import score_changes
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
    watch = VibrationDetection(low_hz=band_low_hz or None, high_hz=band_high_hz or None, log=log,
                               speed_exponent=speed_exponent, min_sigma=min_sigma, ratio_low_hz=ratio_low_hz,
                               forward_only=forward_only, max_accel_mps2=max_accel_mps2, settle_s=settle_s)
    cusum = CusumConfig(drift=drift, threshold=threshold, reference=reference, adapt=adapt, clip=clip)
    table = vibration_table(imu.t_ns, az, odo, spacing_m=spacing_m, config=pcfg, detection=watch,
                            detector=DetectorConfig(feature=cusum, combined=cusum), speed_tolerance=speed_tolerance)
    changes = table.changes("vibration")
    meta: dict[str, object] = {
        "recording": str(recording), "detector": "vibration",
        "attitude": "imu quaternion" if imu.quat_wxyz is not None else "imufusion AHRS",
        "patch_config": {**pcfg.__dict__, "emit": rule.value}, "frame_spacing_m": spacing_m,
        "cusum": {**cusum.__dict__, "clip": None if clip == float("inf") else clip},
        "speed_tolerance": speed_tolerance or None,
        "vibration_watched": {**watch.__dict__, "paper_feature": watch.is_paper},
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
