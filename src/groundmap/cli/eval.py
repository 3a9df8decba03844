"""``groundmap eval DIR --truth RECORDING``: score a run against a simulated recording's truth, or its trajectory
against the ground truth a KITTI recording carries."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command(
        "eval",
        help=(
            "Score a run's outputs against the truth of the simulated recording it came from and write "
            "DIR/metrics.json: trajectory (KITTI-style relative errors, ATE), every layer (error, per material, "
            "corridor coverage), vibration per material, change detection delay and false alarms. Against a "
            "KITTI raw drive (OXTS poses) or odometry sequence (poses/NN.txt): the trajectory only.\n\n"
            "Example:\n\n  groundmap simulate rec --scenario tour && groundmap run rec --out out && "
            "groundmap eval out --truth rec"
        ),
    )(eval_command)


def eval_command(
    run_dir: Path = typer.Argument(..., help="Output folder of `groundmap run`."),
    truth: Path = typer.Option(
        ...,
        "--truth",
        help="The recording the run came from: simulated (with truth/), a KITTI raw drive with oxts/ or a KITTI "
        "odometry sequence with poses/NN.txt.",
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the metrics as JSON."),
) -> None:
    import json

    from rich.console import Console

    from groundmap.errors import RecordingError
    from groundmap.eval.score_run import evaluate_run, print_metrics

    if not run_dir.is_dir():
        raise RecordingError("run folder does not exist", run_dir)
    metrics = evaluate_run(run_dir, truth)
    if as_json:
        typer.echo(json.dumps(metrics, indent=2, default=str))
    else:
        print_metrics(metrics, Console())
        typer.echo(f"metrics written to {run_dir / 'metrics.json'}")
