"""A compact snapshot of a ``groundmap run`` output folder, and the comparison the refactor bar asks for.

Issue 14 ("one run, one scheduler") must not change what a run produces. The snapshot keeps every number a user
gets: each GeoTIFF layer's values, the trajectory, the patch table and the detected changes. Layers are stored
as float32 arrays (their file type), so the comparison can allow the bar's 1e-6 where finite with the same NaN
mask; a hash set could only say "identical".

Make one (from the run folder of the code that is the reference) with::

    python tests/regression_snapshot.py RUN_DIR tests/data/regression/NAME.npz
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pyarrow.parquet as pq
import rasterio

LAYER_TOL = 1e-6  # max |diff| where finite (issue 14)
TRAJECTORY_TOL_M = 1e-9


def snapshot(run_dir: Path) -> dict[str, npt.NDArray[np.generic]]:
    """Every number of a run folder as named arrays (layers, trajectory, patch columns, changes as JSON)."""
    out: dict[str, npt.NDArray[np.generic]] = {}
    for tif in sorted((run_dir / "layers").glob("*.tif")):
        with rasterio.open(tif) as ds:
            out[f"layer/{tif.stem}"] = ds.read()
            out[f"transform/{tif.stem}"] = np.asarray(tuple(ds.transform)[:6], dtype=np.float64)
    tum = run_dir / "trajectory.tum"
    if tum.is_file():
        out["trajectory"] = np.loadtxt(tum, comments="#", ndmin=2)
    pq_file = run_dir / "patches.parquet"
    if pq_file.is_file():
        table = pq.read_table(pq_file)
        for name in table.column_names:
            col = table.column(name).to_numpy(zero_copy_only=False)
            out[f"patch/{name}"] = col.astype(str) if col.dtype == object else col
    changes = run_dir / "changes.json"
    if changes.is_file():
        doc = json.loads(changes.read_text(encoding="utf-8"))
        out["changes"] = np.asarray(json.dumps(doc["changes"], sort_keys=True))
    return out


def differences(reference: dict[str, npt.NDArray[np.generic]], run: dict[str, npt.NDArray[np.generic]]) -> list[str]:
    """What differs between two snapshots beyond the bar's tolerances (empty: the bar holds)."""
    problems: list[str] = []
    missing, extra = sorted(set(reference) - set(run)), sorted(set(run) - set(reference))
    if missing or extra:
        problems.append(f"outputs differ: missing {missing}, extra {extra}")
    for key in sorted(set(reference) & set(run)):
        a, b = np.asarray(reference[key]), np.asarray(run[key])
        if a.shape != b.shape:
            problems.append(f"{key}: shape {a.shape} -> {b.shape}")
            continue
        if key == "changes":
            if not _same_json(json.loads(str(a)), json.loads(str(b))):
                problems.append(f"changes.json changes differ:\n  was {a}\n  now {b}")
            continue
        if a.dtype.kind in "USO" or b.dtype.kind in "USO":
            if not np.array_equal(a.astype(str), b.astype(str)):
                problems.append(f"{key}: text values differ")
            continue
        a64, b64 = a.astype(np.float64), b.astype(np.float64)
        if not np.array_equal(np.isnan(a64), np.isnan(b64)):
            problems.append(f"{key}: NaN mask differs in {int(np.sum(np.isnan(a64) != np.isnan(b64)))} values")
            continue
        finite = np.isfinite(a64)
        if not np.array_equal(a64[~finite], b64[~finite], equal_nan=True):
            problems.append(f"{key}: infinite values differ")
        diff = float(np.max(np.abs(a64[finite] - b64[finite]))) if finite.any() else 0.0
        tol = TRAJECTORY_TOL_M if key == "trajectory" else LAYER_TOL
        if key.startswith("patch/") and a.dtype.kind in "iub":
            tol = 0.0
        if diff > tol:
            problems.append(f"{key}: max |diff| {diff:.3g} > {tol:g}")
    return problems


def _same_json(a: object, b: object) -> bool:
    """Equal JSON values, floats (a change's position, m) within TRAJECTORY_TOL_M: the same alarms at the same
    patches and stamps, with positions that may move by rounding (a compiled kernel summing in another order)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_json(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_json(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, int | float) and isinstance(b, int | float) and abs(a - b) <= TRAJECTORY_TOL_M
    return a == b


def save(snap: dict[str, npt.NDArray[np.generic]], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **snap)


def load(path: Path) -> dict[str, npt.NDArray[np.generic]]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


if __name__ == "__main__":
    save(snapshot(Path(sys.argv[1])), Path(sys.argv[2]))
    print(f"{sys.argv[2]}: {Path(sys.argv[2]).stat().st_size / 1e6:.2f} MB")
