"""``groundmap vibration RECORDING --out DIR``: ``groundmap run`` on the IMU and external odometry alone.

A thin alias: the same pipeline, configuration and outputs as ``run`` with the stage plan restricted to the IMU
and the external odometry (no stereo), so both give the same change points on the same input. Its options are
shorthands for configuration keys (``--set``), kept for the documented BorealTC commands.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

# option -> the configuration keys it sets (dotted paths; several when one option sets both CUSUM tests)
_KEYS: dict[str, tuple[str, ...]] = {
    "frames_per_patch": ("estimation.patch.frames_per_patch",),
    "spacing_m": ("estimation.pose_spacing_m",),
    "footprint_length_m": ("estimation.patch.footprint_length_m",),
    "footprint_width_m": ("estimation.patch.footprint_width_m",),
    "min_speed_mps": ("estimation.patch.min_speed_mps",),
    "emit": ("estimation.patch.emit",),
    "drift": ("estimation.detector.feature.drift", "estimation.detector.combined.drift"),
    "threshold": ("estimation.detector.feature.threshold", "estimation.detector.combined.threshold"),
    "reference": ("estimation.detector.feature.reference", "estimation.detector.combined.reference"),
    "adapt": ("estimation.detector.feature.adapt", "estimation.detector.combined.adapt"),
    "band_low_hz": ("estimation.vibration.low_hz",),
    "band_high_hz": ("estimation.vibration.high_hz",),
    "log": ("estimation.vibration.log",),
    "speed_exponent": ("estimation.vibration.speed_exponent",),
    "ratio_low_hz": ("estimation.vibration.ratio_low_hz",),
    "forward_only": ("estimation.vibration.forward_only",),
    "max_accel_mps2": ("estimation.vibration.max_accel_mps2",),
    "settle_s": ("estimation.vibration.settle_s",),
    "min_sigma": ("estimation.vibration.min_sigma",),
    "speed_tolerance": ("estimation.speed_tolerance",),
    "max_delay_s": ("estimation.max_delay_s",),
}


def register(app: typer.Typer) -> None:
    app.command(
        "vibration",
        help=(
            "`groundmap run` with the IMU and external odometry (odom0/) alone: gravity-compensated vertical\n"
            "acceleration (the IMU quaternion, or an AHRS estimate when it has none), patches cut by distance\n"
            "travelled, RMS vertical acceleration per patch (paper Eq 11), CUSUM. Same outputs and configuration as\n"
            "`run` (patches.parquet and .csv, changes.json scored against truth/changes.csv when the recording has\n"
            "one, the vibration layer, run.json); each option below is a shorthand for a configuration key.\n\n"
            "Examples:\n\n"
            "  groundmap vibration runs/asphalt_sand --out out/asphalt_sand --preset borealtc-husky\n\n"
            "  # watch log(RMS 1-5 Hz / RMS above 20 Hz x speed^0.70) on 2-frame patches (learnt on BorealTC "
            "training runs, docs/estimation.md):\n\n"
            "  groundmap vibration runs/asphalt_sand --out out/asphalt_sand --preset borealtc-husky-ratio"
        ),
    )(vibration)


def vibration(
    recording: Path = typer.Argument(..., help="Recording folder with imu0/ and odom0/."),
    out: Path = typer.Option(..., "--out", help="Output folder (created when the run is complete)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier run in OUT (whole)."),
    config: Path | None = typer.Option(None, "--config", help="YAML configuration (docs/configuration.md)."),
    preset: str = typer.Option("default", "--preset", help="Named set of values under --config (groundmap.presets)."),
    assign: list[str] = typer.Option([], "--set", help="SECTION.KEY=VALUE over --config (repeatable)."),
    frames_per_patch: int | None = typer.Option(None, help="estimation.patch.frames_per_patch"),
    spacing_m: float | None = typer.Option(None, "--spacing", help="estimation.pose_spacing_m (m)"),
    footprint_length_m: float | None = typer.Option(
        None, "--footprint-length", help="estimation.patch.footprint_length_m (m)"
    ),
    footprint_width_m: float | None = typer.Option(
        None, "--footprint-width", help="estimation.patch.footprint_width_m (m)"
    ),
    min_speed_mps: float | None = typer.Option(None, "--min-speed", help="estimation.patch.min_speed_mps (m/s)"),
    emit: str | None = typer.Option(None, help="estimation.patch.emit: auto, imu-complete or footprint-left"),
    drift: float | None = typer.Option(None, help="estimation.detector.{feature,combined}.drift"),
    threshold: float | None = typer.Option(None, help="estimation.detector.{feature,combined}.threshold"),
    reference: int | None = typer.Option(None, help="estimation.detector.{feature,combined}.reference"),
    adapt: bool | None = typer.Option(None, "--adapt/--no-adapt", help="estimation.detector.{feature,combined}.adapt"),
    band_low_hz: float | None = typer.Option(None, "--band-low", help="estimation.vibration.low_hz (Hz)"),
    band_high_hz: float | None = typer.Option(None, "--band-high", help="estimation.vibration.high_hz (Hz)"),
    log: bool | None = typer.Option(None, "--log/--no-log", help="estimation.vibration.log"),
    speed_exponent: float | None = typer.Option(None, "--speed-exponent", help="estimation.vibration.speed_exponent"),
    ratio_low_hz: float | None = typer.Option(None, "--ratio-low", help="estimation.vibration.ratio_low_hz (Hz)"),
    forward_only: bool | None = typer.Option(
        None, "--forward-only/--any-direction", help="estimation.vibration.forward_only"
    ),
    max_accel_mps2: float | None = typer.Option(
        None, "--max-accel", help="estimation.vibration.max_accel_mps2 (m/s^2)"
    ),
    settle_s: float | None = typer.Option(None, "--settle", help="estimation.vibration.settle_s (s)"),
    min_sigma: float | None = typer.Option(None, "--min-sigma", help="estimation.vibration.min_sigma"),
    speed_tolerance: float | None = typer.Option(None, "--speed-tolerance", help="estimation.speed_tolerance"),
    max_delay_s: float | None = typer.Option(None, "--max-delay", help="estimation.max_delay_s (s)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    from rich.console import Console

    from groundmap.cli.run import effective_config, print_summary, write_report
    from groundmap.runner import run_recording
    from groundmap.types import Sensor

    given: dict[str, Any] = {k: v for k, v in locals().items() if k in _KEYS and v is not None}
    for k in ("band_low_hz", "band_high_hz"):  # 0 meant "off" for these options
        if given.get(k) == 0:
            given[k] = None
    sets = [f"{key}={_yaml(value)}" for name, value in given.items() for key in _KEYS[name]]
    cfg = effective_config(preset, config, [*assign, *sets])
    con = Console(stderr=True)
    doc = run_recording(
        recording,
        out,
        config=cfg,
        progress=not quiet,
        sensors={Sensor.IMU, Sensor.ODOMETRY},
        log=None if quiet else (lambda s: con.print(f"[yellow]{s}[/]", highlight=False)),
        report=write_report,
        overwrite=overwrite,
    )
    print_summary(doc, Console())


def _yaml(value: object) -> str:
    """A typed option value as the YAML ``--set`` reads back to the same value."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float) and value in (float("inf"), float("-inf")):
        return ".inf" if value > 0 else "-.inf"
    return str(value)
