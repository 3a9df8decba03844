"""``groundmap simulate OUT``: a simulated field run (stereo, thermal, VIS-NIR, IMU) with its ground truth."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import typer

from groundmap.cli.convert import OutputFormat, format_option


@contextlib.contextmanager
def stage_progress(console: Any, quiet: bool) -> Iterator[Callable[[str, int, int], None]]:
    """A rich progress display with one bar per stage, as the simulator reports them ``(stage, i, n)``."""
    from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=quiet,
    ) as bar:
        tasks: dict[str, TaskID] = {}

        def report(stage: str, i: int, n: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=n)
            bar.update(tasks[stage], completed=i, total=n)

        yield report


# What a simulated recording takes on disk per simulated second (measured: demo 25 MB/s with truth disparity for
# every frame, paper 210 MB/s), with margin; for the free-space pre-flight (docs/reliability.md). Calibration:
# the demo set measured 245 MB; the paper one is scaled by its pixel count.
SIM_BYTES_PER_S = {"demo": 35_000_000, "paper": 280_000_000, "car": 45_000_000}  # car measured: 30 MB/s (5 s road)
SIM_CALIBRATION_BYTES = {"demo": 300_000_000, "paper": 2_000_000_000}  # demo measured: 245 MB


def estimated_simulation_bytes(scenario: str, profile: str, duration_s: float | None) -> int:
    """The free-space pre-flight's estimate of ``groundmap simulate``'s output (0 for an unknown scenario or
    profile: the simulator names it)."""
    import math

    from groundmap.sim.scenario import SCENARIOS

    if scenario == "calibration":
        return SIM_CALIBRATION_BYTES.get(profile, 0)
    scen = SCENARIOS.get(scenario)
    if scen is None or profile not in SIM_BYTES_PER_S:
        return 0
    dur = scen.default_duration_s if duration_s is None else duration_s
    dur = float(dur)
    return int(SIM_BYTES_PER_S[profile] * dur) if math.isfinite(dur) and dur > 0 else 0


def register(app: typer.Typer) -> None:
    app.command(
        "simulate",
        help=(
            "Simulate a field run of the sensor box and write it as a recording folder with ground truth in "
            "OUT/truth/ (docs/simulator.md).\n\nScenarios: grass-to-paved (10 s grass, then paved road), grass, paved, "
            "ploughed, tour (all three, obstacles, a curve), road (a car's paved street, 8 m/s; --profile car), "
            "street (a car through a 267 m town street with four 90 deg turns, buildings, parked cars and camera "
            "effects; --profile car), "
            "loop (laps of a 4 m circle on grass), calibration "
            "(checkerboard, heated board and lamp-sweep "
            "sequences).\n\nExamples:\n\n  groundmap simulate runs/sim1 --scenario grass-to-paved --profile demo\n\n"
            "  groundmap simulate runs/tour --scenario tour --duration-s 40 --seed 3\n\n"
            "  groundmap simulate runs/paper --scenario grass --profile paper --duration-s 5\n\n"
            "  groundmap simulate runs/car --scenario road --profile car --duration-s 5\n\n"
            "  groundmap simulate runs/calib --scenario calibration\n\n"
            "  groundmap simulate runs/sim.bag --format rosbag1   (also rosbag2, mcap: the recording as a bag)"
        ),
    )(simulate)


def simulate(
    out: Path = typer.Argument(..., help="Output recording folder (must not exist unless --overwrite)."),
    scenario: str = typer.Option("grass-to-paved", "--scenario", "-s", help="Scenario name (see above)."),
    duration_s: float | None = typer.Option(
        None, "--duration-s", "-d", help="Simulated seconds (default: the scenario's own duration)."
    ),
    profile: str = typer.Option(
        "demo",
        "--profile",
        "-p",
        help="demo (640x480, 320 px x 41 bands), paper (1600x1200, 1920 px x 301 bands) or car "
        "(forward stereo 1242x375 at 1.65 m, 10 Hz, IMU; no thermal / VIS-NIR: use --scenario road).",
    ),
    seed: int = typer.Option(0, "--seed", help="Random seed: the same seed gives the same recording."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT if it exists."),
    threads: int | None = typer.Option(
        None,
        "--threads",
        help="Threads for ray casting (default: the cores this "
        "process may use; the recording is the same for any count).",
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    fmt: OutputFormat = format_option(),
    disparity_every: int | None = typer.Option(
        None,
        "--disparity-every",
        help="Write truth disparity for every n-th stereo frame only (default: the profile's, 1 for demo).",
    ),
    camera_effects: bool | None = typer.Option(
        None,
        "--camera-effects/--no-camera-effects",
        help="Real-camera effects (auto-exposure, a shadowed stretch, motion blur, vignetting, read + shot noise; "
        "docs/simulator.md). Default: the scenario's (on for street, off for the rover scenarios).",
    ),
) -> None:
    import shutil

    from rich.console import Console

    from groundmap import native
    from groundmap.atomic import staging_path
    from groundmap.io.convert import preflight_output
    from groundmap.sim import simulate as run

    # The output location and free space are checked before the world is built (seconds to minutes of work).
    preflight_output(
        out, fmt.value, overwrite=overwrite, need_bytes=estimated_simulation_bytes(scenario, profile, duration_s)
    )
    con = Console(stderr=True)
    # Bags are written from a recording folder: simulate into a hidden scratch folder beside OUT (removed after,
    # or by the next start if this process is killed), then convert.
    folder = out if fmt is OutputFormat.FOLDER else staging_path(out, "sim")
    try:
        with stage_progress(con, quiet) as report:
            if scenario == "calibration":
                if fmt is not OutputFormat.FOLDER:
                    from groundmap.errors import InputError

                    raise InputError("--scenario calibration writes folders of calibration views: use --format folder")
                from groundmap.sim.calibration import simulate_calibration

                path = simulate_calibration(out, profile=profile, seed=seed, overwrite=overwrite, progress=report)
            else:
                path = run(
                    folder,
                    scenario=scenario,
                    duration_s=duration_s,
                    profile=profile,
                    seed=seed,
                    overwrite=overwrite or folder != out,
                    n_threads=threads or native.DEFAULT_THREADS,
                    progress=report,
                    disparity_every=disparity_every,
                    camera_effects=camera_effects,
                )
        if fmt is not OutputFormat.FOLDER:
            from groundmap.io import open_recording
            from groundmap.io.convert import write_recording

            path = write_recording(open_recording(folder), out, fmt.value, overwrite=overwrite)
    finally:
        if folder != out:
            shutil.rmtree(folder, ignore_errors=True)
    con.print(f"wrote {path}")
