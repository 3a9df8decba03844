"""``groundmap import-borealtc``: BorealTC runs joined end to end -> an IMU + external-odometry recording."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command(
        "import-borealtc",
        help=(
            "Join BorealTC runs (Husky UGV: IMU at 100 Hz, wheel speeds) end to end into a recording folder with\n"
            "imu0/ (no quaternion), odom0/ (wheel odometry) and truth/changes.csv (each join where the terrain\n"
            "class changes), ready for `groundmap vibration`.\n\nExamples:\n\n"
            "  groundmap import-borealtc tests/data/borealtc --run ASPHALT/3 --run SANDY_LOAM/8 --out runs/ab\n\n"
            "  groundmap import-borealtc ../shared/data/imu_terrain/borealtc --run ASPHALT/1 --run ASPHALT/3 "
            "--run SANDY_LOAM/6 --run SANDY_LOAM/8 --out runs/asphalt_sand\n\n"
            "  groundmap vibration runs/asphalt_sand --out out/asphalt_sand"
        ),
    )(import_borealtc)


def import_borealtc(
    source: Path = typer.Argument(..., help="BorealTC data folder holding ASPHALT/, SANDY_LOAM/, ..."),
    run: list[str] = typer.Option(..., "--run", help="TERRAIN/INDEX of a run, in order (repeat the option)."),
    out: Path = typer.Option(..., "--out", help="Recording folder to create."),
    track_m: float = typer.Option(0.555, "--track", help="Effective track width for the odometry yaw, m."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT if it exists."),
) -> None:
    import numpy as np

    from groundmap.atomic import atomic_write_text
    from groundmap.errors import InputError
    from groundmap.estimation.patches import vehicle_positions
    from groundmap.io.borealtc import join_runs, read_borealtc_run
    from groundmap.io.folder import FolderWriter
    from groundmap.odometry.wheel import wheel_odometry

    runs = []
    for spec in run:
        terrain, _, idx = spec.partition("/")
        if not terrain or not idx.isdigit():
            raise InputError(f"--run {spec!r}: expected TERRAIN/INDEX, e.g. ASPHALT/3")
        runs.append(read_borealtc_run(source, terrain, int(idx), warn=lambda w: typer.secho(f"warning: {w}", err=True)))
    joined = join_runs(runs)
    traj = wheel_odometry(joined.wheel_t_ns, joined.speed_left_mps, joined.speed_right_mps, track_m=track_m)
    with FolderWriter(out, overwrite=overwrite, nominal_rates_hz={"imu": 100.0, "odometry": 6.5}, inputs=[source]) as w:
        w.add_imu_series(joined.imu)
        for t, T in zip(traj.t_ns, traj.world_from_body, strict=True):
            w.add_odometry(int(t), T)
        changes = joined.terrain_changes_ns()
        rows = ["t_ns,x_m,y_m,from_material,to_material"]
        if changes:
            xy = vehicle_positions(traj, np.array([c[0] for c in changes], dtype=np.int64))
            rows += [f"{t},{p[0]:.4f},{p[1]:.4f},{a},{b}" for (t, a, b), p in zip(changes, xy, strict=True)]
        atomic_write_text(w.truth_dir / "changes.csv", "\n".join(rows) + "\n")
        seg = ["terrain,run,start_ns,end_ns", *[f"{a},{i},{s},{e}" for a, i, s, e in joined.segments]]
        atomic_write_text(w.truth_dir / "segments.csv", "\n".join(seg) + "\n")
    typer.echo(
        f"wrote {out}: {len(runs)} runs, {len(joined.imu)} IMU samples, "
        f"{(joined.segments[-1][3] - joined.segments[0][2]) * 1e-9:.1f} s, {len(changes)} terrain change(s)"
    )
