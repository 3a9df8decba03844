"""``groundmap run RECORDING --out DIR``: the whole pipeline on a recording."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:
    from groundmap.pipeline_config import PipelineConfig
    from groundmap.result import PipelineResult


SOURCE_OPTION_HELP = (
    "KEY=VALUE for the recording's reader (repeatable), e.g. cameras=color (a KITTI drive's colour pair), "
    "velo_height_m=1.73 (KITTI), vehicle_frame=base_footprint (a bag's tf), stereo_tolerance_ns=5000000; "
    "docs/your-data.md."
)


def parse_source_options(texts: list[str]) -> dict[str, Any]:
    """``--source-option KEY=VALUE`` texts as a dict; the reader types and checks each value (io.registry)."""
    from groundmap.errors import ConfigError

    options: dict[str, Any] = {}
    for text in texts:
        key, sep, value = text.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--source-option {text!r}: expected KEY=VALUE, e.g. cameras=color")
        options[key.strip()] = value.strip()
    return options


def register(app: typer.Typer) -> None:
    app.command(
        "run",
        help=(
            "Turn a recording into map layers (GeoTIFF), a point cloud (PLY), the trajectory (TUM), patch features "
            "and change points, and an HTML report.\n\n"
            "Examples:\n\n  groundmap run runs/field1 --out out/field1\n\n"
            "  groundmap run runs/field1 --out out/field1 --rig calib/rig.yaml --config my.yaml\n\n"
            "Sensors missing from the recording (or the rig) are skipped and reported; see OUT/run.json. OUT appears "
            "only when the run is complete; an interrupted or failed run leaves it as it was (docs/reliability.md)."
        ),
    )(run)


def run(
    recording: Path = typer.Argument(..., help="Recording folder (groundmap/EuRoC layout) or bag."),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Output folder (created when the run is complete; see --overwrite)."
    ),
    rig: Path | None = typer.Option(None, "--rig", help="Rig file; default: RECORDING/rig.yaml."),
    config: Path | None = typer.Option(None, "--config", help="YAML configuration (docs/configuration.md)."),
    preset: str = typer.Option(
        "default",
        "--preset",
        help="Named set of values under --config "
        "(groundmap.presets: default, textbook-cusum, borealtc-husky, borealtc-husky-ratio).",
    ),
    assign: list[str] = typer.Option(
        [],
        "--set",
        help="SECTION.KEY=VALUE over --config, e.g. --set estimation.patch.frames_per_patch=2 (repeatable).",
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace an earlier run in OUT (whole: no file of it is kept)."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    source_option: list[str] = typer.Option([], "--source-option", help=SOURCE_OPTION_HELP),
    terrain_model: Path | None = typer.Option(
        None,
        "--terrain-model",
        help="Classify each patch with this model (`groundmap terrain train`): terrain_class, terrain_prob and "
        "terrain_p_<CLASS> columns in patches.parquet/csv.",
    ),
) -> None:
    from rich.console import Console

    from groundmap.runner import run_recording

    con = Console(stderr=True)
    classifier = None
    if terrain_model is not None:
        # Loaded before the run, so a bad model file stops it at once; scikit-learn loads only with this option.
        from groundmap.estimation.terrain import classify_recording_patches, load_model

        model = load_model(terrain_model)

        def classifier(table, rec):  # type: ignore[no-untyped-def]
            return classify_recording_patches(table, model, rec)

    doc = run_recording(
        recording,
        out,
        rig_path=rig,
        config=effective_config(preset, config, assign),
        progress=not quiet,
        log=None if quiet else (lambda s: con.print(f"[yellow]{s}[/]", highlight=False, soft_wrap=True)),
        report=write_report,
        overwrite=overwrite,
        source_options=parse_source_options(source_option),
        patch_classifier=classifier,
    )
    # The first of each kind was said as it came (not with --quiet); here each kind once, with its count, stamps
    # and what to do, so a repeated warning is read once, at the end, whatever scrolled by.
    if doc["warnings"]:
        if not quiet:
            con.print(f"[yellow]{len(doc['warnings'])} kind(s) of warning in this run:[/]", highlight=False)
        for w in doc["warnings"]:
            con.print(f"[yellow]warning: {w}[/]", highlight=False, soft_wrap=True)
    print_summary(doc, Console())


def write_report(out: Path, result: PipelineResult, doc: dict[str, Any], *, truth_change_ns: list[int]) -> None:
    """The run's figures and report.html, importing the report (matplotlib, ~1.5 CPU-s) only now: the run
    itself never plots, and a run with ``run.figures: false`` never pays for it."""
    from groundmap.report.build import write_run_report

    write_run_report(out, result, doc, truth_change_ns=truth_change_ns)


def effective_config(preset: str, config: Path | None, assign: list[str]) -> PipelineConfig:
    """The preset, then the YAML file over it, then each ``--set`` over that."""
    from groundmap.pipeline_config import PipelineConfig, parse_assignment
    from groundmap.presets import preset as named

    cfg = named(preset)
    if config is not None:
        cfg = PipelineConfig.load(config, base=cfg)
    for text in assign:
        cfg = cfg.updated(parse_assignment(text), f"--set {text}")
    return cfg


def print_summary(doc: dict[str, Any], con: object) -> None:
    from rich.console import Console
    from rich.table import Table

    assert isinstance(con, Console)
    t = Table(title=f"groundmap run: {doc['input']}", show_header=True)
    t.add_column("stage")
    t.add_column("used")
    t.add_column("inputs", justify="right")
    t.add_column("time [s]", justify="right")
    t.add_column("note")
    for s in doc["stages"]:
        t.add_row(
            s["name"], "yes" if s["used"] else "[yellow]skipped[/]", str(s["count"]), f"{s['time_s']:.2f}", s["reason"]
        )
    con.print(t)
    rtf = doc.get("real_time_factor") or 0.0
    con.print(
        f"recording {doc['recording_duration_s']:.1f} s processed in {doc['wall_time_s']:.1f} s "
        f"(real-time factor {rtf:.2f}); {doc['map_points']} map points; "
        f"{len(doc['warnings'])} kind(s) of warning"
    )
    con.print(
        f"outputs in {doc['output']}: " + ", ".join(doc["outputs"][:12]) + (" ..." if len(doc["outputs"]) > 12 else "")
    )
    con.print(f"report: {Path(doc['output']) / 'report.html'}")
