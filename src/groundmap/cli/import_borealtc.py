"""``groundmap import-borealtc``: BorealTC runs joined end to end -> an IMU + external-odometry recording."""

from __future__ import annotations

import itertools
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command(
        "import-borealtc",
        help=(
            "Join BorealTC runs (Husky UGV: IMU at 100 Hz, wheel speeds) end to end into a recording folder with\n"
            "imu0/ (no quaternion), wheels0/ (wheel speeds, motor currents), odom0/ (wheel odometry),\n"
            "truth/segments.csv (each run's class and span: `groundmap terrain train --labels truth`) and\n"
            "truth/changes.csv (each join where the terrain class changes), ready for `groundmap vibration`.\n"
            "MIXED/0 (wheel data only, a label per row) is imported alone: its labelled stretches become the\n"
            "segments.\n\nExamples:\n\n"
            "  groundmap import-borealtc tests/data/borealtc --run ASPHALT/3 --run SANDY_LOAM/8 --out runs/ab\n\n"
            "  groundmap import-borealtc ../shared/data/imu_terrain/borealtc --run ASPHALT/1 --run ASPHALT/3 "
            "--run SANDY_LOAM/6 --run SANDY_LOAM/8 --out runs/asphalt_sand\n\n"
            "  groundmap vibration runs/asphalt_sand --out out/asphalt_sand\n\n"
            "  groundmap import-borealtc ../shared/data/imu_terrain/borealtc --run MIXED/0 --out runs/mixed"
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
    from groundmap.io.folder import FolderWriter, add_wheels
    from groundmap.odometry.wheel import wheel_odometry

    specs = []
    for spec in run:
        terrain, _, idx = spec.partition("/")
        if not terrain or not idx.isdigit():
            raise InputError(f"--run {spec!r}: expected TERRAIN/INDEX, e.g. ASPHALT/3")
        specs.append((terrain, int(idx)))
    if any(t == "MIXED" for t, _ in specs):
        if len(specs) != 1:
            raise InputError("--run MIXED/N: the MIXED run has no IMU file and is imported alone")
        _import_mixed(source, specs[0][1], out, track_m, overwrite)
        return
    runs = [read_borealtc_run(source, t, i, warn=lambda w: typer.secho(f"warning: {w}", err=True)) for t, i in specs]
    joined = join_runs(runs)
    traj = wheel_odometry(joined.wheel_t_ns, joined.speed_left_mps, joined.speed_right_mps, track_m=track_m)
    with FolderWriter(out, overwrite=overwrite, nominal_rates_hz={"imu": 100.0, "odometry": 6.5}, inputs=[source]) as w:
        w.add_imu_series(joined.imu)
        add_wheels(w, joined.wheels, rate_hz=6.5)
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


def _import_mixed(source: Path, index: int, out: Path, track_m: float, overwrite: bool) -> None:
    """MIXED/N: wheels0/ + odom0/ from the wheel data; truth/segments.csv from the per-row labels."""
    import numpy as np

    from groundmap.atomic import atomic_write_text
    from groundmap.estimation.patches import vehicle_positions
    from groundmap.io.borealtc import read_borealtc_mixed
    from groundmap.io.folder import FolderWriter, add_wheels
    from groundmap.odometry.wheel import wheel_odometry

    mixed = read_borealtc_mixed(source, index)
    wh = mixed.wheels
    traj = wheel_odometry(wh.t_ns, wh.left_speed_mps, wh.right_speed_mps, track_m=track_m)
    segments = mixed.segments()
    changes = [(b[1], a[0], b[0]) for a, b in itertools.pairwise(segments) if a[0] != b[0]]
    with FolderWriter(out, overwrite=overwrite, nominal_rates_hz={"odometry": 6.5}, inputs=[source]) as w:
        add_wheels(w, wh, rate_hz=6.5)
        for t, T in zip(traj.t_ns, traj.world_from_body, strict=True):
            w.add_odometry(int(t), T)
        rows = ["t_ns,x_m,y_m,from_material,to_material"]
        if changes:
            xy = vehicle_positions(traj, np.array([c[0] for c in changes], dtype=np.int64))
            rows += [f"{t},{p[0]:.4f},{p[1]:.4f},{a},{b}" for (t, a, b), p in zip(changes, xy, strict=True)]
        atomic_write_text(w.truth_dir / "changes.csv", "\n".join(rows) + "\n")
        seg = ["terrain,run,start_ns,end_ns", *[f"{lab},{index},{s},{e}" for lab, s, e in segments]]
        atomic_write_text(w.truth_dir / "segments.csv", "\n".join(seg) + "\n")
    typer.echo(
        f"wrote {out}: MIXED/{index}, {len(wh)} wheel samples, {(wh.t_ns[-1] - wh.t_ns[0]) * 1e-9:.1f} s, "
        f"{len(segments)} labelled stretch(es), {len(changes)} terrain change(s)"
    )
