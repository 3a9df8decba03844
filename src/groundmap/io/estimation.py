"""Writers and readers of the ground-estimation outputs (the I/O edge of :mod:`groundmap.estimation`).

- ``DIR/patches.parquet`` and ``DIR/patches.csv``: one row per patch, columns ``id, start_ns, end_ns,
  emitted_ns, x_m, y_m, z_m, n_points, n_imu``, the 21 features (``FEATURE_NAMES``), the alarms
  (``alarm_all``, ``alarm_<group>``, ``alarm_<feature>``) when detection ran, and ``nan_reasons``;
- ``DIR/changes.json``: ``{"changes": [{"t_ns", "patch_id", "position_m", "detectors"}], ...metadata}``;
- ``truth/changes.csv`` (simulated runs): ``t_ns,x_m,y_m,from_material,to_material``.

Every file is written atomically (:mod:`groundmap.atomic`).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import pyarrow as pa  # type: ignore[import-untyped]
import pyarrow.parquet as pq  # type: ignore[import-untyped]

from groundmap.atomic import atomic_path, atomic_write_text
from groundmap.errors import RecordingError
from groundmap.io.writers import write_json


# io sits below the estimation stage, so the records it writes (groundmap.estimation.table.PatchTable and
# Change) are named by what the writers use of them.
class PatchTable(Protocol):
    """A table of patches: its length and its flat named columns, in order (``PatchTable.columns()``)."""

    def __len__(self) -> int: ...

    def columns(self) -> dict[str, npt.NDArray[np.generic] | list[str]]: ...


class Change(Protocol):
    """A detected change, as the dict ``changes.json`` lists."""

    def to_dict(self) -> dict[str, object]: ...


PATCHES_PARQUET = "patches.parquet"
PATCHES_CSV = "patches.csv"
CHANGES_JSON = "changes.json"
TRUTH_CHANGES_HEADER = ("t_ns", "x_m", "y_m", "from_material", "to_material")


def write_patch_table(out_dir: str | Path, table: PatchTable) -> tuple[Path, Path]:
    """Write ``patches.parquet`` and ``patches.csv`` into ``out_dir``; returns both paths."""
    out = Path(out_dir)
    cols = table.columns()
    # A missing value (a feature of a patch without thermal, a class without a model...) is written as null, not
    # NaN: SQL engines reading the table (DuckDB, the season table) then skip it in avg() as they should;
    # read back as numpy it is NaN again (read_patch_table, pyarrow's to_numpy).
    arrow = pa.table({k: pa.array(v, from_pandas=True) for k, v in cols.items()})
    pq_path, csv_path = out / PATCHES_PARQUET, out / PATCHES_CSV
    with atomic_path(pq_path) as tmp:
        pq.write_table(arrow, tmp)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols.keys())
    series = list(cols.values())
    for i in range(len(table)):
        w.writerow([_cell(s[i]) for s in series])
    atomic_write_text(csv_path, buf.getvalue())
    return pq_path, csv_path


def _cell(v: Any) -> str:
    if isinstance(v, bool | np.bool_):
        return "1" if v else "0"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return "" if not math.isfinite(float(v)) else repr(float(v))
    return str(v)


def write_changes(out_dir: str | Path, changes: Sequence[Change], meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``changes.json`` (the detected changes and optional metadata, e.g. the detector config)."""
    path = Path(out_dir) / CHANGES_JSON
    doc: dict[str, Any] = dict(meta or {})
    doc["changes"] = [c.to_dict() for c in changes]
    write_json(path, doc)  # NaN/inf (e.g. an unclipped CUSUM) become null: strict JSON readers accept it
    return path


def read_patch_table(path: str | Path) -> dict[str, npt.NDArray[Any]]:
    """Read ``patches.parquet`` back as named numpy columns."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError("patch table does not exist", p)
    try:
        t = pq.read_table(p)
    except Exception as err:
        raise RecordingError(f"not a readable parquet file ({err})", p) from err
    return {name: t.column(name).to_numpy(zero_copy_only=False) for name in t.column_names}


@dataclass(frozen=True)
class TruthChanges:
    """True change points of a simulated run: (T,) stamps and positions and the materials either side."""

    t_ns: npt.NDArray[np.int64]
    xy_m: npt.NDArray[np.float64]  # (T, 2)
    from_material: tuple[str, ...]
    to_material: tuple[str, ...]


def read_truth_changes(path: str | Path) -> TruthChanges:
    """Read ``truth/changes.csv`` (header ``t_ns,x_m,y_m,from_material,to_material``)."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError("truth change file does not exist (only simulated runs have truth/)", p)
    rows = list(csv.reader(p.read_text(encoding="utf-8").splitlines()))
    if not rows or tuple(c.strip().lstrip("#") for c in rows[0]) != TRUTH_CHANGES_HEADER:
        raise RecordingError(f"expected the header {','.join(TRUTH_CHANGES_HEADER)}", p)
    t, xy, fm, tm = [], [], [], []
    for lineno, r in enumerate(rows[1:], start=2):
        if not r or not "".join(r).strip():
            continue
        if len(r) != 5:
            raise RecordingError(f"line {lineno}: expected 5 values, got {len(r)}", p)
        try:
            t.append(int(r[0]))
            xy.append((float(r[1]), float(r[2])))
        except ValueError as err:
            raise RecordingError(f"line {lineno}: {err}", p) from err
        fm.append(r[3].strip())
        tm.append(r[4].strip())
    return TruthChanges(
        np.asarray(t, dtype=np.int64), np.asarray(xy, dtype=np.float64).reshape(-1, 2), tuple(fm), tuple(tm)
    )
