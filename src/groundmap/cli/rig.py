"""``groundmap rig show RECORDING|RIG`` and ``groundmap rig export RECORDING -o rig.yaml``: the rig a run would use.

``show`` prints the stereo pair's baseline and fields of view, where the left camera sits over the ground plane
(height, pitch, roll), the ground the image sees, the depths at which a 0.1 px disparity error gives 1, 2 and
5 cm of height error, and what ``stereo.max_depth_m: auto`` / ``max_disparity_px: auto`` resolve to
(docs/stereo.md "Mount geometry"). ``export`` writes the recording's rig (its ``rig.yaml``, or the calibration
groundmap reads from the data itself) or a Kalibr / OpenCV calibration file as a groundmap ``rig.yaml``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from groundmap.cli.run import SOURCE_OPTION_HELP, parse_source_options

if TYPE_CHECKING:
    from groundmap.pipeline_config import PipelineConfig
    from groundmap.rig import Rig

#: Suffixes of a calibration file (``Rig.load``: groundmap rig.yaml, Kalibr camchain, OpenCV FileStorage); any
#: other path is opened as a recording.
RIG_SUFFIXES = (".yaml", ".yml", ".xml")
#: Height errors ``rig show`` gives the depth for (m).
HEIGHT_ERRORS_M = (0.01, 0.02, 0.05)

rig_app = typer.Typer(
    name="rig",
    help="Show or export the rig (calibration and mounting) a recording carries or a calibration file holds.",
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def register(app: typer.Typer) -> None:
    app.add_typer(rig_app, name="rig")


def load_rig(source: Path, source_options: dict[str, Any] | None = None) -> Rig:
    """The rig of a calibration file (by its suffix) or of a recording (read with ``source_options``);
    InputError when a recording has none."""
    from groundmap.errors import InputError
    from groundmap.io import open_recording
    from groundmap.rig import Rig

    if source.is_file() and source.suffix.lower() in RIG_SUFFIXES:
        return Rig.load(source)
    if not source.exists():
        raise InputError(f"{source}: no such recording or rig file")
    rig = open_recording(source, strict=False, **(source_options or {})).rig
    if rig is None:
        raise InputError(
            f"{source}: the recording has no rig (no rig.yaml and no calibration groundmap reads from it); "
            "write one (docs/rig.md) or import a Kalibr / OpenCV file with `groundmap rig export CALIB -o rig.yaml`"
        )
    return rig


def rig_summary(rig: Rig, config: PipelineConfig) -> dict[str, Any]:
    """Everything ``rig show`` prints, as plain data (the ``--json`` document)."""
    import numpy as np

    from groundmap.errors import GroundmapError
    from groundmap.stereo.mount import DISPARITY_ERROR_PX, MountGeometry, resolve_stereo_config
    from groundmap.stereo.rectify import StereoRectification

    doc: dict[str, Any] = {
        "name": rig.name,
        "sensors": {
            "stereo": rig.stereo is not None,
            "thermal": rig.thermal is not None,
            "visnir": rig.visnir is not None,
            "imu": rig.imu is not None,
            "gnss": rig.gnss is not None,
        },
        # The antenna's lever arm (its phase centre in the vehicle frame), with GNSS.
        "gnss": None if rig.gnss is None else {"lever_arm_vehicle_m": rig.gnss.lever_arm_vehicle_m.tolist()},
    }
    if rig.stereo is None:
        doc["stereo"] = None
        return doc
    left = rig.stereo.left
    rect = StereoRectification.from_rig(rig.stereo)
    # The mount as built (raw left camera) and as matched (rectified left camera: horizon, footprint, depths).
    physical = MountGeometry(left.K, left.size_px, rig.vehicle_from_left, rect.focal_px, rect.baseline_m)
    matched = MountGeometry.from_rectification(rect, rig.vehicle_from_left, config.stereo.ground_height_m)
    hfov, vfov = matched.fov_deg
    stereo: dict[str, Any] = {
        "size_px": list(left.size_px),
        "baseline_m": rig.stereo.baseline_m,
        "focal_px": rect.focal_px,
        "fov_deg": {"horizontal": hfov, "vertical": vfov},
        "mount": {
            "height_m": physical.camera_height_m,
            "pitch_down_deg": physical.pitch_down_deg,
            "roll_deg": physical.roll_deg,
            "horizon_row_px": matched.horizon_row_px(),
        },
    }
    if matched.is_above_ground:
        stereo["depth_for_height_error_m"] = {
            f"{e * 100:g} cm": matched.depth_for_height_error(e, DISPARITY_ERROR_PX) for e in HEIGHT_ERRORS_M
        }
        stereo["disparity_error_px"] = DISPARITY_ERROR_PX
    try:
        resolved = resolve_stereo_config(config.stereo, rect, rig.vehicle_from_left)
        limit = resolved.depth_limit_m
        stereo["resolved"] = {
            "max_depth_m": limit,
            "max_depth_m_setting": config.stereo.max_depth_m,
            "target_height_error_m": config.stereo.target_height_error_m,
            "min_disparity_px": resolved.min_disparity_px,
            "max_disparity_px": resolved.max_disparity_px,
            "first_matched_row": (
                matched.row_within_depth(limit, resolved.band_obstacle_height_m)
                if limit is not None and matched.is_above_ground
                else 0
            ),
        }
        if matched.is_above_ground:
            fp = matched.ground_footprint(limit)
            fp["corners_vehicle_m"] = np.round(np.asarray(fp["corners_vehicle_m"]), 4).tolist()
            stereo["ground_footprint"] = fp
    except GroundmapError as err:
        stereo["resolved"] = {"error": str(err)}
    doc["stereo"] = stereo
    return doc


def _fmt(value: Any, unit: str = "", digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}{unit}"
    return f"{value}{unit}"


@rig_app.command(
    "show",
    help=(
        "Print a rig: baseline, fields of view, the left camera's height and pitch above the ground plane, the "
        "ground the image sees, the depth at which a 0.1 px disparity error gives 1, 2 and 5 cm of height error, "
        "and what stereo.max_depth_m / max_disparity_px: auto resolve to.\n\nExamples:\n\n"
        "  groundmap rig show runs/field1\n\n  groundmap rig show calib/rig.yaml --json\n\n"
        "  groundmap rig show runs/car --set stereo.target_height_error_m=0.05"
    ),
)
def show(
    source: Path = typer.Argument(..., help="Recording (folder or bag) or rig file (rig.yaml, Kalibr, OpenCV)."),
    as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON instead of a table."),
    config: Path | None = typer.Option(None, "--config", help="Run configuration whose stereo section to resolve."),
    sets: list[str] = typer.Option([], "--set", help="SECTION.KEY=VALUE over the configuration (repeatable)."),
    source_option: list[str] = typer.Option([], "--source-option", help=SOURCE_OPTION_HELP),
) -> None:
    from rich.console import Console
    from rich.table import Table

    from groundmap.pipeline_config import PipelineConfig, merge_dicts, parse_assignment

    cfg = PipelineConfig.load(config) if config is not None else PipelineConfig()
    changes: dict[str, Any] = {}
    for text in sets:
        changes = merge_dicts(changes, parse_assignment(text))
    if changes:
        cfg = cfg.updated(changes, "--set")
    doc = {"source": str(source), **rig_summary(load_rig(source, parse_source_options(source_option)), cfg)}
    if as_json:
        typer.echo(json.dumps(doc, indent=2))
        return
    t = Table(title=f"rig {doc['name'] or '(unnamed)'}: {source}")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    present = [k for k, v in doc["sensors"].items() if v]
    t.add_row("sensors", ", ".join(present) or "none")
    if doc["gnss"] is not None:
        x, y, z = doc["gnss"]["lever_arm_vehicle_m"]
        t.add_row("gnss antenna (x fwd, y left, z up)", f"{x:.3f}, {y:.3f}, {z:.3f} m")
    st = doc["stereo"]
    if st is None:
        t.add_row("stereo", "none: no stereo map")
        Console().print(t)
        return
    m = st["mount"]
    t.add_row("image", f"{st['size_px'][0]} x {st['size_px'][1]} px, f {st['focal_px']:.1f} px (rectified)")
    t.add_row("baseline", _fmt(st["baseline_m"], " m", 4))
    t.add_row("field of view (h x v)", f"{st['fov_deg']['horizontal']:.1f} x {st['fov_deg']['vertical']:.1f} deg")
    t.add_row("left camera height above ground", _fmt(m["height_m"], " m"))
    t.add_row("pitch below the ground plane", _fmt(m["pitch_down_deg"], " deg", 2))
    t.add_row("roll", _fmt(m["roll_deg"], " deg", 2))
    horizon = m["horizon_row_px"]
    t.add_row("horizon row (rectified)", "-" if horizon is None else f"{horizon:.1f} px")
    for key, depth in st.get("depth_for_height_error_m", {}).items():
        t.add_row(f"depth for {key} height error (0.1 px)", _fmt(depth, " m", 2))
    r = st["resolved"]
    if "error" in r:
        t.add_row("stereo.max_depth_m", f"cannot resolve: {r['error']}")
    else:
        setting = r["max_depth_m_setting"]
        t.add_row(f"stereo.max_depth_m ({setting})", _fmt(r["max_depth_m"], " m", 2))
        t.add_row("disparity search", f"{r['min_disparity_px']} .. {r['max_disparity_px']} px")
        t.add_row("rows matched", f"{r['first_matched_row']} .. {st['size_px'][1] - 1}")
    fp = st.get("ground_footprint")
    if fp is not None:
        t.add_row("ground seen ahead (x, vehicle frame)", f"{fp['near_x_m']:.2f} .. {_fmt(fp['far_x_m'], ' m', 2)}")
        t.add_row("ground width near / far", f"{fp['near_width_m']:.2f} / {_fmt(fp['far_width_m'], ' m', 2)}")
    Console().print(t)


@rig_app.command(
    "export",
    help=(
        "Write the rig of a recording (its rig.yaml or the calibration it carries) or of a Kalibr / OpenCV "
        "calibration file as a groundmap rig.yaml (docs/rig.md).\n\nExamples:\n\n"
        "  groundmap rig export runs/euroc_mh01 -o rig.yaml\n\n  groundmap rig export camchain.yaml -o rig.yaml"
    ),
)
def export(
    source: Path = typer.Argument(..., help="Recording (folder or bag) or calibration file."),
    out: Path = typer.Option(..., "--out", "-o", help="rig.yaml to write."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT if it exists."),
    source_option: list[str] = typer.Option([], "--source-option", help=SOURCE_OPTION_HELP),
) -> None:
    from groundmap.errors import InputError

    if out.exists() and not overwrite:
        raise InputError(f"{out}: exists (pass --overwrite to replace it)")
    rig = load_rig(source, parse_source_options(source_option))
    rig.save(out)  # atomic: a temporary file, then a rename (groundmap.atomic)
    typer.echo(f"wrote {out}")
