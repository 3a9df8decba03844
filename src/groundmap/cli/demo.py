"""``groundmap demo``: simulate the paper's grass-to-paved run, process it, score it, say where the report is."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command(
        "demo",
        help=(
            "Simulate the paper's grass-to-paved run (about 10 s on grass, then stone-paved road, at 0.8 m/s), run the "
            "whole pipeline on it, score it against the simulator's truth and print where the report is.\n\n"
            "Example:\n\n  groundmap demo --out demo-out && xdg-open demo-out/run/report.html"
        ),
    )(demo)


def demo(
    out: Path = typer.Option(Path("demo-out"), "--out", "-o", help="Folder for the recording and the results."),
    duration_s: float = typer.Option(
        14.0, "--duration-s", help="Simulated seconds (the change to paved road comes at 10 s)."
    ),
    seed: int = typer.Option(7, "--seed", help="Simulator seed."),
    scenario: str = typer.Option("grass-to-paved", "--scenario", help="Simulator scenario."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    import shutil
    import time

    from rich.console import Console

    from groundmap.cli.run import print_summary, write_report
    from groundmap.eval.score_run import evaluate_run
    from groundmap.runner import run_recording
    from groundmap.sim import simulate

    con = Console()
    rec = out / "recording"
    res = out / "run"
    if rec.exists():
        shutil.rmtree(rec)
    t0 = time.perf_counter()
    con.print(f"[bold]1/3 simulating[/] {scenario}, {duration_s:g} s, demo profile -> {rec}")
    from groundmap.cli.simulate import stage_progress

    with stage_progress(con, quiet) as report:
        # The demo scores layers, trajectory and changes, not the matcher: truth disparity for every 10th frame.
        simulate(
            rec,
            scenario=scenario,
            duration_s=duration_s,
            profile="demo",
            seed=seed,
            overwrite=True,
            progress=report,
            disparity_every=10,
        )
    t_sim = time.perf_counter() - t0
    con.print(f"[bold]2/3 running the pipeline[/] -> {res}")
    doc = run_recording(
        rec,
        res,
        progress=not quiet,
        log=None if quiet else (lambda s: con.print(f"[yellow]{s}[/]", highlight=False)),
        report=write_report,
        overwrite=True,  # the demo's own folder: each demo replaces the last one
    )
    print_summary(doc, con)
    con.print("[bold]3/3 scoring against the simulator's truth[/]")
    metrics = evaluate_run(res, rec)
    from groundmap.eval.score_run import print_metrics

    print_metrics(metrics, con)
    con.print(
        f"demo done in {time.perf_counter() - t0:.0f} s (simulation {t_sim:.0f} s). "
        f"Open the report: [bold]{res / 'report.html'}[/]"
    )
