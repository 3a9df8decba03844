"""``groundmap terrain train|eval``: a terrain classifier from labelled recordings (docs/estimation.md).

Labels (``--labels``): ``truth`` reads each recording's ``truth/segments.csv`` (``terrain,run,start_ns,end_ns``,
what ``groundmap import-borealtc`` writes: one row per run, or per labelled stretch of the MIXED run); or a CSV
file with the header ``recording,class`` (the whole recording is that class) and optionally ``start_ns,end_ns``
(that span only, stamps on the recording's common clock) and ``run`` (the group cross-validation keeps together;
default: the recording). ``recording`` is the path as given on the command line or the folder's name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

terrain_app = typer.Typer(
    help="Terrain classification from proprioception (IMU band powers, wheel slip, motor currents).",
    no_args_is_help=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(terrain_app, name="terrain")


# (class, group, start_ns, end_ns) per labelled stretch of one recording
Stretch = tuple[str, str, int, int]


def read_labels(spec: str, recordings: list[Path]) -> dict[Path, list[Stretch]]:
    """Each recording's labelled stretches from ``--labels`` (see the module doc)."""
    import csv

    from groundmap.errors import InputError

    out: dict[Path, list[Stretch]] = {r: [] for r in recordings}
    if spec == "truth":
        for rec in recordings:
            path = rec / "truth" / "segments.csv"
            if not path.is_file():
                raise InputError(f"{path}: --labels truth needs truth/segments.csv (groundmap import-borealtc)")
            with path.open(encoding="utf-8") as fh:
                rows = list(csv.reader(fh))
            if not rows or [c.strip() for c in rows[0]] != ["terrain", "run", "start_ns", "end_ns"]:
                raise InputError(f"{path}: line 1: expected the header terrain,run,start_ns,end_ns")
            for k, r in enumerate(rows[1:], start=2):
                if len(r) != 4:
                    raise InputError(f"{path}: line {k}: expected 4 values, got {len(r)}")
                try:
                    s, e = int(r[2]), int(r[3])
                except ValueError:
                    raise InputError(f"{path}: line {k}: start_ns/end_ns are not integers") from None
                out[rec].append((r[0].strip(), f"{rec.name}:{r[0].strip()}/{r[1].strip()}", s, e))
        return out
    path = Path(spec)
    if not path.is_file():
        raise InputError(f"{path}: labels file not found (give a CSV file or 'truth')")
    with path.open(encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    header = [c.strip() for c in rows[0]] if rows else []
    if "recording" not in header or "class" not in header:
        raise InputError(f"{path}: line 1: expected a header with recording,class[,start_ns,end_ns][,run]")
    col = {n: header.index(n) for n in header}
    by_name = {**{str(r): r for r in recordings}, **{r.name: r for r in recordings}}
    for k, r in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in r):
            continue
        if len(r) != len(header):
            raise InputError(f"{path}: line {k}: expected {len(header)} values, got {len(r)}")
        found = by_name.get(r[col["recording"]].strip())
        if found is None:
            raise InputError(f"{path}: line {k}: recording {r[col['recording']].strip()!r} is not on the command line")
        rec = found
        cls = r[col["class"]].strip()
        if not cls:
            raise InputError(f"{path}: line {k}: empty class")
        try:
            s = int(r[col["start_ns"]]) if "start_ns" in col else -(2**62)
            e = int(r[col["end_ns"]]) if "end_ns" in col else 2**62
        except ValueError:
            raise InputError(f"{path}: line {k}: start_ns/end_ns are not integers") from None
        group = r[col["run"]].strip() if "run" in col else ""
        out[rec].append((cls, f"{rec.name}:{group}" if group else str(rec), s, e))
    return out


def labelled_windows(
    recordings: list[Path], labels: str
) -> tuple[Any, list[str], list[str], tuple[str, ...], float, Any]:
    """Feature rows of every fixed window inside a labelled stretch: (X, classes, groups, names, imu rate, cfg)."""
    import numpy as np

    from groundmap.errors import InputError
    from groundmap.estimation.terrain import (
        TerrainFeatureConfig,
        fixed_windows,
        imu_rate_hz,
        recording_signals,
        window_features,
    )
    from groundmap.io.folder import FolderRecording

    cfg = TerrainFeatureConfig()
    stretches = read_labels(labels, recordings)
    xs, ys, gs = [], [], []
    names: tuple[str, ...] = ()
    rate = 0.0
    for rec in recordings:
        fr = FolderRecording(rec, strict=False)
        signals = recording_signals(fr)
        imu, wheels = fr.imu(), signals["wheels"]
        if imu is None and wheels is None:
            raise InputError(f"{rec}: has neither imu0/ nor wheels0/: nothing to classify")
        t_all = [a.t_ns for a in (imu, wheels) if a is not None]
        t0 = max(int(t[0]) for t in t_all)
        t1 = min(int(t[-1]) for t in t_all)
        s_list, e_list = [], []
        for cls, group, s, e in stretches[rec]:
            ws, we = fixed_windows(max(s, t0), min(e, t1), cfg)
            s_list.append(ws)
            e_list.append(we)
            ys += [cls] * ws.size
            gs += [group] * ws.size
        if not s_list:
            continue
        starts, ends = np.concatenate(s_list), np.concatenate(e_list)
        x, nm = window_features(starts, ends, **signals, config=cfg)
        r = imu_rate_hz(imu.t_ns) if imu is not None else 100.0
        if names and (nm != names):
            raise InputError(f"{rec}: IMU rate {r:.1f} Hz gives other bands than the first recording's {rate:.1f} Hz")
        names, rate = nm, r
        xs.append(x)
    if not ys:
        raise InputError("no labelled window of 1.7 s in the recordings given (check --labels)")
    return np.concatenate(xs), ys, gs, names, rate, cfg


@terrain_app.command(
    "train",
    help=(
        "Train the terrain classifier on labelled recordings (imu0/ and/or wheels0/) and save it with skops.\n\n"
        "Examples:\n\n"
        "  groundmap import-borealtc ../shared/data/imu_terrain/borealtc --run ASPHALT/3 --run SNOW/2 --out runs/as\n\n"
        "  groundmap terrain train runs/as --labels truth -o model.skops\n\n"
        "  groundmap terrain train runs/r1 runs/r2 --labels labels.csv -o model.skops"
    ),
)
def train_cmd(
    recordings: list[Path] = typer.Argument(..., help="Recording folders."),
    labels: str = typer.Option(..., "--labels", help="'truth' (truth/segments.csv) or a CSV file (see docs)."),
    output: Path = typer.Option(..., "-o", "--output", help="Model file to write (.skops)."),
) -> None:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from groundmap.estimation.terrain import train

    x, ys, _, names, rate, cfg = labelled_windows(recordings, labels)
    model = train(x, ys, names, config=cfg, imu_rate_hz=rate)
    model.save(output)
    counts = {c: ys.count(c) for c in model.classes}
    typer.echo(
        f"wrote {output}: {len(ys)} windows of {cfg.window_s:g} s, classes "
        + ", ".join(f"{c} {n}" for c, n in counts.items())
        + f"; trained in {model.train_seconds:.1f} CPU-s"
    )


@terrain_app.command(
    "eval",
    help=(
        "Leave-runs-out cross-validation (StratifiedGroupKFold by run: every run tested once by a model that never\n"
        "saw it): accuracy, macro F1, per-class precision/recall, confusion matrix, permutation importance.\n\n"
        "Example:\n\n  groundmap terrain eval runs/a runs/b runs/c --labels truth --folds 5"
    ),
)
def eval_cmd(
    recordings: list[Path] = typer.Argument(..., help="Recording folders."),
    labels: str = typer.Option(..., "--labels", help="'truth' (truth/segments.csv) or a CSV file (see docs)."),
    folds: int = typer.Option(5, "--folds", min=2, help="Number of folds (at most the number of runs)."),
    top: int = typer.Option(15, "--top", min=0, help="Features listed by importance."),
    json_out: Path | None = typer.Option(None, "--json", help="Also write the figures as JSON."),
) -> None:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from groundmap.estimation.terrain import cross_validate_by_run, report_lines
    from groundmap.io.writers import write_json

    x, ys, gs, names, _, _ = labelled_windows(recordings, labels)
    cv = cross_validate_by_run(x, ys, gs, n_splits=folds)
    for line in report_lines(cv, names, top=top):
        typer.echo(line)
    if json_out is not None:
        write_json(json_out, cv.to_dict(names))
