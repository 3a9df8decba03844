"""``groundmap calibrate stereo|thermal|thermal-stereo|visnir-line|mount``: the paper's calibration steps.

Each command reads calibration views (glob patterns, folders of images, or a recording folder), runs one step
of :mod:`groundmap.calib`, prints its report, optionally writes it as JSON (``--report``), and writes or updates
the rig YAML: an existing ``--rig`` file is loaded and only the calibrated part is replaced (``Rig.save`` is
atomic). The file written is the rig ``groundmap run`` reads (``Rig.load``).
"""

from __future__ import annotations

import glob
import json
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:
    import numpy.typing as npt

    from groundmap.calib import Board, CalibrationReport
    from groundmap.io import Recording
    from groundmap.rig import Rig

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")

calibrate_app = typer.Typer(
    name="calibrate",
    help=(
        "Calibrate the rig from checkerboard views and a lamp sweep, step by step as in the paper: stereo, "
        "thermal, thermal-stereo, visnir-line, mount. Each step updates only its part of --rig.\n\n"
        "Examples:\n\n"
        "  groundmap calibrate stereo --left 'calib/left*.jpg' --right 'calib/right*.jpg' --board 9x6 "
        "--square-m 0.025 --rig rig.yaml\n\n"
        "  groundmap calibrate thermal --images calib/thermal --board 9x6 --square-m 0.025 --rig rig.yaml\n\n"
        "  groundmap calibrate thermal-stereo --left 'both/left*.png' --thermal 'both/thermal*.png' "
        "--board 9x6 --square-m 0.025 --rig rig.yaml\n\n"
        "  groundmap calibrate visnir-line runs/lamp_sweep --rig rig.yaml\n\n"
        "  groundmap calibrate mount --left mount/left.png --board-pose mount/board_pose.yaml --board 9x6 "
        "--square-m 0.025 --rig rig.yaml\n\n"
        "See docs/calibration.md."
    ),
    no_args_is_help=True,
)

BOARD_HELP = "Checkerboard INNER corners as COLSxROWS (a board of 10x7 squares is 9x6)."
SQUARE_HELP = "Side of one checkerboard square in metres."
RIG_HELP = "Rig YAML to update: loaded when it exists (only this step's part is replaced) and written back."
OUT_HELP = "Write the updated rig here instead of back to --rig."
K3_HELP = "Also estimate the radial k3 term (off by default, as in Bouguet's toolbox; needs full image coverage)."
REPORT_HELP = "Also write the report (RMS, per-view errors, rejected views, coverage, advice) as JSON here."


def register(app: typer.Typer) -> None:
    app.add_typer(calibrate_app, name="calibrate")


# ---------------------------------------------------------------------------------------------------- inputs
def _natural_key(path: Path) -> list[Any]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", str(path))]


def resolve_images(spec: str, what: str) -> list[Path]:
    """A folder (its images), a glob pattern or one file -> image paths in natural order; InputError when empty."""
    from groundmap.errors import InputError

    p = Path(spec).expanduser()
    if p.is_dir():
        files = [f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES]
        if not files:
            raise InputError(f"{what}: folder {spec!r} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    else:
        # Path.glob takes relative patterns only; users give absolute ones too.
        files = [Path(f) for f in glob.glob(str(p)) if Path(f).is_file()]  # noqa: PTH207
        if not files:
            raise InputError(f"{what}: no images match {spec!r} (quote glob patterns so the shell keeps them)")
    return sorted(files, key=_natural_key)


def _load(path: Path) -> npt.NDArray[Any]:
    from groundmap.io.images import read_image

    return read_image(path)


def _board(board: str, square_m: float) -> Board:
    from groundmap.calib import Board

    return Board.parse(board, square_m)


def _load_rig(rig_path: Path | None) -> Rig:
    from groundmap.rig import Rig

    if rig_path is not None and rig_path.exists():
        return Rig.load(rig_path)
    return Rig()


def _open(recording: Path, rig: Rig | None) -> Recording:
    """Open a calibration recording. Stamps go on the common clock with the clock offsets of ``rig`` when it
    has any, else with those of the recording's own rig.yaml (if any)."""
    from groundmap.io import open_recording

    if rig is not None and rig.clock_offsets_ns and rig.stereo is not None:
        return open_recording(recording, rig)
    return open_recording(recording)


def _left_refs(rec: Recording) -> list[tuple[int, Callable[[], npt.NDArray[Any]]]]:
    """(t_ns, loader) of a recording's left images: the stereo pairs' left images, or the left stream alone."""
    pairs = list(rec.stereo_pairs())
    if pairs:
        return [(p.t_ns, p.left.load) for p in pairs]
    return [(t, ref.load) for t, ref in rec.left_images()]


def _left_frames(rec: Recording) -> Iterator[tuple[int, npt.NDArray[Any]]]:
    """(t_ns, left image), loaded one at a time."""
    for t, load in _left_refs(rec):
        yield t, load()


def _write_rig(rig: Rig, rig_path: Path | None, out: Path | None) -> Path:
    from groundmap.errors import InputError

    target = out if out is not None else rig_path
    if target is None:
        raise InputError("give --rig (updated in place) or --out for the calibrated rig")
    rig.save(target)
    return target


def _finish(report: CalibrationReport, report_path: Path | None) -> None:
    _print_report(report)
    if report_path is not None:
        from groundmap.atomic import atomic_write_text

        atomic_write_text(report_path, json.dumps(report.to_dict(), indent=2) + "\n")


def _run(step: Any, report_path: Path | None) -> Any:
    """Run a step; on failure still print and write what the report found, then let the one-line error out."""
    from groundmap.calib import CalibrationFailedError

    try:
        return step()
    except CalibrationFailedError as err:
        if report_path is not None:
            from groundmap.atomic import atomic_write_text

            atomic_write_text(report_path, json.dumps(err.report.to_dict(), indent=2) + "\n")
        if err.report.rejected:
            _print_report(err.report, summary=False)
        raise


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list) and v and isinstance(v[0], list):
        return "[" + ", ".join("[" + ", ".join(f"{x:.6g}" for x in row) + "]" for row in v) + "]"
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.6g}" if isinstance(x, float) else str(x) for x in v) + "]"
    return str(v)


def _print_report(report: CalibrationReport, summary: bool = True) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    if summary:
        t = Table(title=f"calibrate {report.step}", show_header=False)
        t.add_column("figure", style="bold")
        t.add_column("value")
        rms = "-" if report.rms_px is None else f"{report.rms_px:.3f} px"
        t.add_row("RMS error", rms)
        t.add_row("views used / given", f"{report.views_used} / {report.views_total}")
        for cam, frac in report.coverage.items():
            t.add_row(f"coverage {cam}", f"{100 * frac:.0f} %")
        for k, v in report.figures.items():
            if k in ("thermal_from_left", "vehicle_from_left"):
                continue
            t.add_row(k, _fmt(v))
        con.print(t)
        if report.views:
            pv = Table(title="per-view error")
            pv.add_column("view")
            pv.add_column("RMS [px]", justify="right")
            pv.add_column("found by")
            for v in report.views:
                style = "yellow" if v.rms_px > 1.0 else ""
                pv.add_row(v.name, f"{v.rms_px:.3f}", v.method, style=style)
            con.print(pv)
    if report.rejected:
        rj = Table(title="rejected views")
        rj.add_column("view")
        rj.add_column("why")
        for r in report.rejected:
            rj.add_row(r.name, r.reason, style="yellow")
        con.print(rj)
    for a in report.advice:
        con.print(f"[yellow]advice:[/] {a}")


# -------------------------------------------------------------------------------------------------- commands
@calibrate_app.command(
    "stereo",
    help=(
        "Both cameras' intrinsics and right_from_left from checkerboard views of the stereo pair; replaces the "
        "stereo section of the rig. Left and right views pair up in sorted (natural) order.\n\nExamples:\n\n"
        "  groundmap calibrate stereo --left 'calib/left*.jpg' --right 'calib/right*.jpg' --board 9x6 "
        "--square-m 0.025 --rig rig.yaml --report stereo.json\n\n"
        "  groundmap calibrate stereo --recording runs/calib_stereo --board 9x6 --square-m 0.025 --rig rig.yaml"
    ),
)
def stereo(
    left: str | None = typer.Option(None, "--left", help="Left images: glob pattern or folder."),
    right: str | None = typer.Option(None, "--right", help="Right images: glob pattern or folder."),
    recording: Path | None = typer.Option(None, "--recording", help="Or a recording folder with cam0/cam1."),
    board: str = typer.Option(..., "--board", help=BOARD_HELP),
    square_m: float = typer.Option(..., "--square-m", help=SQUARE_HELP),
    rig_path: Path | None = typer.Option(None, "--rig", help=RIG_HELP),
    k3: bool = typer.Option(False, "--k3", help=K3_HELP),
    out: Path | None = typer.Option(None, "--out", help=OUT_HELP),
    report_path: Path | None = typer.Option(None, "--report", help=REPORT_HELP),
) -> None:
    from groundmap.calib import calibrate_stereo
    from groundmap.errors import InputError

    b = _board(board, square_m)
    rig = _load_rig(rig_path)
    pairs: Iterator[tuple[str, Any, Any]]
    if recording is not None:
        rec = _open(recording, None)
        pairs = ((f"t={p.t_ns}", p.left.load(), p.right.load()) for p in rec.stereo_pairs())
    else:
        if left is None or right is None:
            raise InputError("stereo: give --left and --right image sets (or --recording)")
        lf, rf = resolve_images(left, "--left"), resolve_images(right, "--right")
        if len(lf) != len(rf):
            raise InputError(
                f"stereo: {len(lf)} left images ({left!r}) but {len(rf)} right images ({right!r}); "
                "give one right image per left image"
            )
        pairs = ((f"{a.name}|{c.name}", _load(a), _load(c)) for a, c in zip(lf, rf, strict=True))
    result, report = _run(lambda: calibrate_stereo(pairs, b, k3=k3), report_path)
    target = _write_rig(rig.replace(stereo=result), rig_path, out)
    report.figures["rig"] = str(target)
    _finish(report, report_path)


@calibrate_app.command(
    "thermal",
    help=(
        "Thermal camera intrinsics from views of a heated checkerboard (16-bit counts or 8-bit images; contrast is "
        "normalised and both polarities tried). Replaces thermal.camera; keeps thermal_from_left and the "
        "radiometric model.\n\nExamples:\n\n"
        "  groundmap calibrate thermal --images 'calib/thermal*.png' --board 9x6 --square-m 0.025 --rig rig.yaml\n\n"
        "  groundmap calibrate thermal --recording runs/calib_thermal --board 9x6 --square-m 0.025 --rig rig.yaml"
    ),
)
def thermal(
    images: str | None = typer.Option(None, "--images", help="Thermal images: glob pattern or folder."),
    recording: Path | None = typer.Option(None, "--recording", help="Or a recording folder with thermal0/."),
    board: str = typer.Option(..., "--board", help=BOARD_HELP),
    square_m: float = typer.Option(..., "--square-m", help=SQUARE_HELP),
    rig_path: Path | None = typer.Option(None, "--rig", help=RIG_HELP),
    k3: bool = typer.Option(False, "--k3", help=K3_HELP),
    tangential: bool = typer.Option(
        True,
        "--tangential/--no-tangential",
        help="Estimate tangential distortion "
        "p1 p2 (default). --no-tangential holds them at 0: only for few or poor views, "
        "where they trade off against the principal point of a 160x120 sensor.",
    ),
    out: Path | None = typer.Option(None, "--out", help=OUT_HELP),
    report_path: Path | None = typer.Option(None, "--report", help=REPORT_HELP),
) -> None:
    import numpy as np

    from groundmap.calib import Polarity, calibrate_camera
    from groundmap.errors import InputError
    from groundmap.rig import ThermalCamera

    b = _board(board, square_m)
    rig = _load_rig(rig_path)
    views: Iterator[tuple[str, Any]]
    if recording is not None:
        rec = _open(recording, None)
        views = ((f"t={f.t_ns}", f.counts.load()) for f in rec.thermal_frames())
    else:
        if images is None:
            raise InputError("thermal: give --images (or --recording)")
        views = ((f.name, _load(f)) for f in resolve_images(images, "--images"))
    model, report = _run(
        lambda: calibrate_camera(
            views, b, camera="thermal", polarity=Polarity.THERMAL, k3=k3, tangential=tangential, step="thermal"
        ),
        report_path,
    )
    if rig.thermal is not None:
        new = ThermalCamera(model, rig.thermal.thermal_from_left, rig.thermal.radiometric)
    else:
        new = ThermalCamera(model, np.eye(4))
        report.advise("thermal_from_left set to identity for now: run `groundmap calibrate thermal-stereo`")
    target = _write_rig(rig.replace(thermal=new), rig_path, out)
    report.figures["rig"] = str(target)
    _finish(report, report_path)


@calibrate_app.command(
    "thermal-stereo",
    help=(
        "thermal_from_left from simultaneous views of a heated checkerboard by the left and the thermal camera "
        "(both intrinsics from --rig: run `stereo` and `thermal` first). The thermal intrinsics are refined "
        "jointly (least squares with each board pose pinned by the left view) unless --fixed-intrinsics. "
        "Views pair up in sorted order, or by "
        "nearest stamp in a recording.\n\nExamples:\n\n"
        "  groundmap calibrate thermal-stereo --left 'both/left*.png' --thermal 'both/thermal*.png' --board 9x6 "
        "--square-m 0.025 --rig rig.yaml\n\n"
        "  groundmap calibrate thermal-stereo --recording runs/calib_thermal --board 9x6 --square-m 0.025 "
        "--rig rig.yaml"
    ),
)
def thermal_stereo(
    left: str | None = typer.Option(None, "--left", help="Left images: glob pattern or folder."),
    thermal_images: str | None = typer.Option(None, "--thermal", help="Thermal images: glob pattern or folder."),
    recording: Path | None = typer.Option(None, "--recording", help="Or a recording with cam0/ and thermal0/."),
    tolerance_ms: float = typer.Option(20.0, "--tolerance-ms", help="Recording: max left-thermal stamp gap."),
    fixed_intrinsics: bool = typer.Option(
        False,
        "--fixed-intrinsics",
        help="Keep the thermal intrinsics of "
        "--rig as they are (default: refine them jointly with the extrinsics, "
        "each board pose pinned by the left view).",
    ),
    board: str = typer.Option(..., "--board", help=BOARD_HELP),
    square_m: float = typer.Option(..., "--square-m", help=SQUARE_HELP),
    rig_path: Path = typer.Option(..., "--rig", help=RIG_HELP),
    out: Path | None = typer.Option(None, "--out", help=OUT_HELP),
    report_path: Path | None = typer.Option(None, "--report", help=REPORT_HELP),
) -> None:
    import numpy as np

    from groundmap import sync
    from groundmap.calib import calibrate_thermal_to_left
    from groundmap.errors import InputError, RigError
    from groundmap.rig import ThermalCamera

    b = _board(board, square_m)
    rig = _load_rig(rig_path)
    if rig.stereo is None or rig.thermal is None:
        missing = " and ".join(s for s, v in (("stereo", rig.stereo), ("thermal", rig.thermal)) if v is None)
        raise RigError(
            f"{rig_path}: has no {missing} calibration; run `groundmap calibrate "
            f"{'stereo' if rig.stereo is None else 'thermal'}` first"
        )
    views: Iterator[tuple[str, Any, Any]]
    unmatched: list[str] = []
    if recording is not None:
        rec = _open(recording, rig)
        th = list(rec.thermal_frames())
        lefts = _left_refs(rec)
        if not th or not lefts:
            raise InputError(
                f"{recording}: recording needs left (cam0/) and thermal (thermal0/) frames; it has "
                f"{len(lefts)} left and {len(th)} thermal"
            )
        t_th = np.asarray([f.t_ns for f in th], dtype=np.int64)
        t_left = np.asarray([t for t, _ in lefts], dtype=np.int64)
        tol = int(tolerance_ms * 1e6)
        nearest, within = sync.nearest(t_left, t_th, tol)
        gap_ns = np.abs(t_th[nearest] - t_left)
        unmatched = [f"t={t}" for t, ok in zip(t_left, within, strict=True) if not ok]
        if len(unmatched) == len(lefts):
            raise InputError(
                f"{recording}: no left frame has a thermal frame within {tolerance_ms:g} ms (closest: "
                f"{gap_ns.min() * 1e-6:.1f} ms); check the clock offsets in the rig or raise "
                "--tolerance-ms"
            )

        def gen() -> Iterator[tuple[str, Any, Any]]:
            for (t, load), k, ok in zip(lefts, nearest, within, strict=True):
                if ok:
                    yield f"t={t}", load(), th[int(k)].counts.load()

        views = gen()
    else:
        if left is None or thermal_images is None:
            raise InputError("thermal-stereo: give --left and --thermal image sets (or --recording)")
        lf, tf = resolve_images(left, "--left"), resolve_images(thermal_images, "--thermal")
        if len(lf) != len(tf):
            raise InputError(
                f"thermal-stereo: {len(lf)} left images ({left!r}) but {len(tf)} thermal images "
                f"({thermal_images!r}); give one thermal image per left image"
            )
        views = ((f"{a.name}|{c.name}", _load(a), _load(c)) for a, c in zip(lf, tf, strict=True))
    stereo_rig, thermal_cam = rig.stereo, rig.thermal
    T, refined, report = _run(
        lambda: calibrate_thermal_to_left(
            views, b, stereo_rig.left, thermal_cam.camera, refine_thermal_intrinsics=not fixed_intrinsics
        ),
        report_path,
    )
    for name in unmatched:
        report.reject(name, f"no thermal frame within {tolerance_ms:g} ms")
    new = ThermalCamera(refined, T, thermal_cam.radiometric)
    target = _write_rig(rig.replace(thermal=new), rig_path, out)
    report.figures["rig"] = str(target)
    _finish(report, report_path)


@calibrate_app.command(
    "visnir-line",
    help=(
        "The VIS-NIR scan line in the left image from a lamp sweep: a recording (left camera cam0/ and scanner "
        "visnir0/) of a bright lamp moved across the floor along the scan line. Frames where the lamp peaks in the "
        "scanner line give (scanner pixel, left-image u, v) samples; u(p) and v(p) polynomials are fitted robustly. "
        "Replaces the visnir section (n_pixels, wavelengths and scan line).\n\nExamples:\n\n"
        "  groundmap calibrate visnir-line runs/lamp_sweep --rig rig.yaml\n\n"
        "  groundmap calibrate visnir-line runs/lamp_sweep --degree 2 --rig rig.yaml --report visnir.json"
    ),
)
def visnir_line(
    recording: Path = typer.Argument(..., help="Recording folder with cam0/ (left) and visnir0/."),
    degree: int = typer.Option(
        3, "--degree", help="Polynomial degree of u(p) and v(p) (cubic follows the lens distortion along the line)."
    ),
    tolerance_ms: float | None = typer.Option(
        None, "--tolerance-ms", help="Max frame-to-line stamp gap (default: half the scanner's line period)."
    ),
    rig_path: Path | None = typer.Option(None, "--rig", help=RIG_HELP),
    out: Path | None = typer.Option(None, "--out", help=OUT_HELP),
    report_path: Path | None = typer.Option(None, "--report", help=REPORT_HELP),
) -> None:

    from groundmap.calib import calibrate_visnir_line
    from groundmap.errors import InputError
    from groundmap.types import Sensor

    rig = _load_rig(rig_path)
    rec = _open(recording, rig if rig_path is not None and rig_path.exists() else None)
    raw = rec.visnir_raw() if Sensor.VISNIR in rec.sensors else None
    if raw is None:
        raise InputError(f"{recording}: recording has no VIS-NIR stream (visnir0/)")
    if raw.wavelengths_nm is None:
        raise InputError(f"{recording}: the VIS-NIR stream has no wavelengths")
    # Peaks are scale-free: the values as stored do.
    t_lines, lines, wl = raw.t_ns, raw.values, raw.wavelengths_nm
    tol = None if tolerance_ms is None else int(tolerance_ms * 1e6)
    scanner, report = _run(
        lambda: calibrate_visnir_line(_left_frames(rec), t_lines, lines, wl, degree=degree, tolerance_ns=tol),
        report_path,
    )
    target = _write_rig(rig.replace(visnir=scanner), rig_path, out)
    report.figures["rig"] = str(target)
    _finish(report, report_path)


def _board_poses(path: Path, names: list[str]) -> list[Any]:
    """vehicle_from_board per view from YAML: one ``vehicle_from_board`` 4x4 for all views, or ``views:`` mapping
    file names to 4x4s; a pose may also be ``{translation_m: [x, y, z], rpy_deg: [roll, pitch, yaw]}``."""
    import numpy as np
    import yaml
    from scipy.spatial.transform import Rotation

    from groundmap.errors import InputError
    from groundmap.yamlio import load_yaml

    try:
        d = load_yaml(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as err:
        raise InputError(f"{path}: cannot read the board poses ({err})") from err

    def pose(v: Any, where: str) -> Any:
        if isinstance(v, dict):
            if "translation_m" not in v or "rpy_deg" not in v:
                raise InputError(f"{path}: {where}: expected a 4x4 list or {{translation_m, rpy_deg}}")
            T = np.eye(4)
            T[:3, :3] = Rotation.from_euler("xyz", np.asarray(v["rpy_deg"], float), degrees=True).as_matrix()
            T[:3, 3] = np.asarray(v["translation_m"], float)
            return T
        return np.asarray(v, dtype=np.float64)

    if isinstance(d, dict) and "vehicle_from_board" in d:
        T = pose(d["vehicle_from_board"], "vehicle_from_board")
        return [T] * len(names)
    if isinstance(d, dict) and isinstance(d.get("views"), dict):
        views = d["views"]
        missing = [n for n in names if n not in views]
        if missing:
            raise InputError(f"{path}: no board pose for {missing[:5]} (views: lists {sorted(views)[:5]}...)")
        return [pose(views[n], f"views.{n}") for n in names]
    raise InputError(f"{path}: expected 'vehicle_from_board: <4x4>' or 'views: {{file: <4x4>}}'")


@calibrate_app.command(
    "mount",
    help=(
        "vehicle_from_left from left images of the checkerboard placed at a known pose in the vehicle frame "
        "(x forward, y left, z up). --board-pose is YAML: 'vehicle_from_board: <4x4 or {translation_m, rpy_deg}>' "
        "for all images, or 'views: {left01.png: <pose>, ...}'. The board frame has its origin at the first inner "
        "corner, x along a row of corners, y along a column, z into the board (docs/calibration.md). Needs the "
        "stereo calibration in --rig.\n\nExamples:\n\n"
        "  groundmap calibrate mount --left mount/left.png --board-pose mount/pose.yaml --board 9x6 --square-m 0.025 "
        "--rig rig.yaml"
    ),
)
def mount(
    left: str = typer.Option(..., "--left", help="Left images of the board: glob pattern, folder or file."),
    board_pose: Path = typer.Option(..., "--board-pose", help="YAML with vehicle_from_board (see above)."),
    board: str = typer.Option(..., "--board", help=BOARD_HELP),
    square_m: float = typer.Option(..., "--square-m", help=SQUARE_HELP),
    rig_path: Path = typer.Option(..., "--rig", help=RIG_HELP),
    out: Path | None = typer.Option(None, "--out", help=OUT_HELP),
    report_path: Path | None = typer.Option(None, "--report", help=REPORT_HELP),
) -> None:
    from groundmap.calib import calibrate_mount
    from groundmap.errors import RigError

    b = _board(board, square_m)
    rig = _load_rig(rig_path)
    if rig.stereo is None:
        raise RigError(f"{rig_path}: has no stereo calibration; run `groundmap calibrate stereo` first")
    files = resolve_images(left, "--left")
    poses = _board_poses(board_pose, [f.name for f in files])
    views = ((f.name, _load(f), T) for f, T in zip(files, poses, strict=True))
    left_cam = rig.stereo.left
    T, report = _run(lambda: calibrate_mount(views, b, left_cam), report_path)
    target = _write_rig(rig.replace(vehicle_from_left=T), rig_path, out)
    report.figures["rig"] = str(target)
    _finish(report, report_path)
