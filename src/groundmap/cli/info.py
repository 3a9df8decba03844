"""``groundmap info RECORDING``: streams, counts, rates, durations, gaps and stamp problems."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command(
        "info",
        help=(
            "Describe a recording: streams, message counts, measured and nominal rates, durations, gaps and stamp "
            "problems.\n\nExamples:\n\n  groundmap info runs/field1\n\n  groundmap info runs/field1 --json > info.json"
            "\n\nExit code 1 when stamps are out of order or duplicated (the pipeline would refuse the recording)."
        ),
    )(info)


def info(
    recording: Path = typer.Argument(
        ..., help="Recording folder (groundmap or EuRoC layout) or a ROS 1 / ROS 2 / MCAP bag."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON instead of a table."),
) -> None:
    from rich.console import Console
    from rich.table import Table

    from groundmap.io import open_recording

    rec = open_recording(recording, strict=False)
    summary = rec.summary()
    errors = [i for i in rec.issues if i.is_error]
    if as_json:
        doc = {
            "recording": str(recording),
            "rig": rec.rig is not None,
            "sensors": sorted(s.value for s in rec.sensors),
            "streams": [
                {
                    "name": s.name,
                    "folder": s.sensor,
                    "count": s.count,
                    "start_ns": s.start_ns,
                    "end_ns": s.end_ns,
                    "duration_s": s.duration_s,
                    "rate_hz": s.rate_hz,
                    "nominal_rate_hz": s.nominal_rate_hz,
                    "issues": [
                        {"kind": i.kind.value, "row": i.index, "detail": i.detail, "error": i.is_error}
                        for i in s.issues
                    ],
                }
                for s in summary
            ],
            "stereo_pairs": rec.n_stereo_pairs,
            "ok": not errors,
        }
        typer.echo(json.dumps(doc, indent=2))
    else:
        con = Console()
        table = Table(title=f"{recording}" + ("" if rec.rig is not None else "  (no rig.yaml)"))
        for col in ("stream", "folder", "messages", "duration [s]", "rate [Hz]", "nominal [Hz]", "problems"):
            table.add_column(col, justify="right" if col not in ("stream", "folder", "problems") else "left")
        for s in summary:
            kinds: dict[str, int] = {}
            for i in s.issues:
                kinds[i.kind.value] = kinds.get(i.kind.value, 0) + 1
            probs = ", ".join(f"{n} {k}" for k, n in kinds.items()) or "-"
            style = "red" if any(i.is_error for i in s.issues) else ("yellow" if s.issues else "")
            table.add_row(
                s.name,
                s.sensor,
                str(s.count),
                f"{s.duration_s:.2f}",
                f"{s.rate_hz:.3f}" if s.rate_hz else "-",
                f"{s.nominal_rate_hz:g}" if s.nominal_rate_hz else "-",
                probs,
                style=style,
            )
        con.print(table)
        if rec.n_stereo_pairs:
            con.print(f"stereo pairs: {rec.n_stereo_pairs}")
        for i in rec.issues[:30]:
            con.print(f"[{'red' if i.is_error else 'yellow'}]{i}[/]")
    if errors:
        raise typer.Exit(1)
