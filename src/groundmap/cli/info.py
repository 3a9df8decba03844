"""``groundmap info RECORDING``: streams, counts, rates, durations, gaps and stamp problems."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from groundmap.cli.run import SOURCE_OPTION_HELP, parse_source_options

if TYPE_CHECKING:
    from groundmap.io.base import Recording
    from groundmap.io.check import Finding
    from groundmap.io.gnss import GnssStats


def register(app: typer.Typer) -> None:
    app.command(
        "info",
        help=(
            "Describe a recording: streams, message counts, measured and nominal rates, durations, gaps and stamp "
            "problems.\n\nExamples:\n\n  groundmap info runs/field1\n\n  groundmap info runs/field1 --json > info.json"
            "\n\n  groundmap info runs/field1 --check"
            "\n\nExit code 1 when stamps are out of order or duplicated (the pipeline would refuse the recording), "
            "and with --check when `run` would stop (every image and header is opened: undecodable images, wrong "
            "bit depth or size for the sensor, VIS-NIR header problems, stages the rig cannot run)."
        ),
    )(info)


def info(
    recording: Path = typer.Argument(
        ..., help="Recording folder (groundmap or EuRoC layout) or a ROS 1 / ROS 2 / MCAP bag."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON instead of a table."),
    check: bool = typer.Option(
        False, "--check", help="Open every image and header and report what `run` would stop on or skip."
    ),
    source_option: list[str] = typer.Option([], "--source-option", help=SOURCE_OPTION_HELP),
) -> None:
    from rich.console import Console
    from rich.table import Table

    from groundmap.io import open_recording

    rec = open_recording(recording, strict=False, **parse_source_options(source_option))
    summary = rec.summary()
    gnss = gnss_summary(rec)
    errors = [i for i in rec.issues if i.is_error]
    findings = run_findings(rec) if check else []
    stops = [f for f in findings if f.severity.value == "stop"]
    if as_json:
        doc = {
            "recording": str(recording),
            "rig": rec.rig is not None,
            "rig_source": getattr(rec, "rig_source", None),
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
                        {
                            "kind": i.kind.value,
                            "row": i.index,
                            "unit": i.unit,
                            "count": i.count,
                            "detail": i.detail,
                            "error": i.is_error,
                        }
                        for i in s.issues
                    ],
                }
                for s in summary
            ],
            "stereo_pairs": rec.n_stereo_pairs,
            "gnss": None if gnss is None else dataclasses.asdict(gnss),
            "ok": not errors and not stops,
        }
        if check:
            doc["check"] = [
                {
                    "severity": f.severity.value,
                    "stream": f.stream,
                    "kind": f.kind,
                    "message": f.message,
                    "count": f.count,
                }
                for f in findings
            ]
        typer.echo(json.dumps(doc, indent=2))
    else:
        con = Console()
        table = Table(title=f"{recording}" + ("" if rec.rig is not None else "  (no rig.yaml)"))
        for col in ("stream", "folder", "messages", "duration [s]", "rate [Hz]", "nominal [Hz]", "problems"):
            table.add_column(col, justify="right" if col not in ("stream", "folder", "problems") else "left")
        for s in summary:
            kinds: dict[str, int] = {}
            for i in s.issues:
                kinds[i.kind.value] = kinds.get(i.kind.value, 0) + i.count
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
        if (source := getattr(rec, "rig_source", None)) is not None:
            con.print(f"rig: {source}", highlight=False, soft_wrap=True)
        if rec.n_stereo_pairs:
            con.print(f"stereo pairs: {rec.n_stereo_pairs}")
        if gnss is not None:
            con.print(f"gnss: {gnss.line()}", highlight=False, soft_wrap=True)
        for i in rec.issues[:30]:
            con.print(f"[{'red' if i.is_error else 'yellow'}]{i}[/]", highlight=False, soft_wrap=True)
        for f in findings:
            con.print(f"[{'red' if f in stops else 'yellow'}]{f}[/]", highlight=False, soft_wrap=True)
        if check and not findings:
            con.print("check: every image and header opened; nothing run would stop on or skip")
    if errors or stops:
        raise typer.Exit(1)


def gnss_summary(rec: Recording) -> GnssStats | None:
    """Fixes per fix type, rate and gaps of the recording's GNSS stream (None without one)."""
    from groundmap.io.gnss import gnss_stats

    track = rec.gnss()
    return None if track is None else gnss_stats(track.t_ns, track.fix)


def run_findings(rec: Recording) -> list[Finding]:
    """What ``run`` would stop on or skip: every image and header opened (:func:`groundmap.io.check`), and the
    stages planned and built as ``run`` builds them with the default configuration (a rig section the sensors'
    data do not fit, VIS-NIR bands that do not cover NDVI's)."""
    from groundmap.errors import GroundmapError
    from groundmap.io.check import Finding, Severity, check_recording
    from groundmap.pipeline import Pipeline
    from groundmap.types import Sensor

    findings = check_recording(rec)
    if any(f.severity is Severity.STOP for f in findings):
        return findings
    cameras = rec.sensors & {Sensor.STEREO, Sensor.THERMAL, Sensor.VISNIR}
    if rec.rig is None:
        if cameras:
            findings.append(
                Finding(
                    Severity.STOP,
                    "rig",
                    "missing",
                    f"{rec.path}: no rig.yaml in the recording (run needs --rig RIG.yaml)",
                )
            )
        return findings
    said: list[str] = []
    try:
        Pipeline(
            rec.rig, sensors=rec.sensors, visnir_wavelengths_nm=rec.visnir_wavelengths_nm(), on_warning=said.append
        ).close()
    except GroundmapError as err:
        findings.append(Finding(Severity.STOP, "pipeline", "setup", str(err)))
    findings += [Finding(Severity.SKIP, "pipeline", "stage", w) for w in said]
    return findings
