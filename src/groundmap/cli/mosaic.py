"""``groundmap mosaic RUN_DIR... --out FIELD_DIR``: several runs of one field on one grid in one CRS."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command(
        "mosaic",
        help=(
            "Mosaic the layers of several runs of the same field (folders written by `groundmap run`, "
            "georeferenced: GNSS or map.origin) onto one north-up grid in one CRS, cell by cell weighted by the "
            "runs' observations (elevation also by its spread), with the runs seen in each cell, a per-run offset "
            "report (offsets.csv) and FIELD_DIR/report.html (docs/mosaic.md).\n\n"
            "Example:\n\n  groundmap mosaic runs/monday runs/friday --out fields/north"
        ),
    )(mosaic_command)


def mosaic_command(
    run_dirs: list[Path] = typer.Argument(..., help="Output folders of `groundmap run` (two or more of one field)."),
    out: Path = typer.Option(..., "--out", "-o", help="The mosaic's folder (FIELD_DIR)."),
    crs: str | None = typer.Option(
        None, "--crs", help="Projected CRS of the mosaic, e.g. EPSG:32633 (default: the first run's)."
    ),
    cell_m: float | None = typer.Option(
        None, "--cell-m", help="Cell size in metres (default: the finest cell of the inputs)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier mosaic at FIELD_DIR."),
    report: bool = typer.Option(True, "--report/--no-report", help="Write figures/ and report.html."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress lines."),
) -> None:
    from groundmap.mosaic import mosaic_runs

    say = (lambda s: None) if quiet else (lambda s: typer.echo(s, err=True))
    doc = mosaic_runs(run_dirs, out, crs=crs, cell_m=cell_m, overwrite=overwrite, report=report, log=say)
    grid = doc["grid"]
    typer.echo(
        f"wrote {out}: {len(doc['runs'])} runs, {grid['cols']} x {grid['rows']} cells of {grid['cell_m']:g} m "
        f"in {grid['crs']}"
    )
    for o in doc["offsets"]:
        if o["against"] == "others" and o["layer"] == "elevation" and o["median"] is not None:
            typer.echo(
                f"  run {o['run']}: elevation offset to the others {o['median'] * 100:+.2f} cm median, "
                f"MAD {o['mad'] * 100:.2f} cm over {o['overlap_m2']:.2f} m^2"
            )
