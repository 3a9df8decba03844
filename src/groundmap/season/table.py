"""The season table: every patch of every run as one hive-partitioned Parquet dataset (docs/season.md "The season
table").

    SEASON_DIR/patches/field=<field>/date=<YYYY-MM-DD>/part-0.parquet
    SEASON_DIR/patches/_season_table.json      the partitions, their rows and the columns (ignored by readers:
                                               pyarrow.dataset skips names starting with "_", DuckDB's glob
                                               reads *.parquet)

One row per patch: the columns of the run's ``patches.parquet`` (every file of the dataset has the same columns:
the union over the season, a column a run lacks is null), then ``run`` (the run's folder name), ``recording`` (the
recording it was run on), ``t_utc`` (the patch's middle, timestamp[ns, UTC]; the recording's clock, UNIX time for
recordings with GNSS or a clock on UTC), ``easting_m``/``northing_m``/``height_m`` (the patch centre in the field's
CRS, ``height_m`` ellipsoidal, null for a run placed by ``map.origin``), ``latitude_deg``/``longitude_deg``
(WGS84) and ``crs`` (the field's CRS). ``field`` and ``date`` are the partition keys (in the folder names, not in
the files, as hive partitioning has it).

The table is written whole as one transaction (groundmap.atomic.StagedOutput): a reader sees the old table or the
new one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa  # type: ignore[import-untyped]
import pyarrow.parquet as pq  # type: ignore[import-untyped]
import yaml
from pyproj import CRS as PROJ_CRS
from pyproj import Transformer

from groundmap.atomic import StagedOutput, atomic_path
from groundmap.errors import InputError
from groundmap.geo import GeodeticPoint, Georeference
from groundmap.io.writers import write_json
from groundmap.mapping.projection import MapProjection
from groundmap.season.fields import SeasonRun
from groundmap.yamlio import load_yaml

FloatArray = npt.NDArray[np.float64]

#: The marker of a season table folder (what ``overwrite`` may replace).
TABLE_MARKER = "_season_table.json"
#: The columns the season adds to each run's patches.parquet (name -> description), in this order.
ADDED_COLUMNS = {
    "run": "the run's folder name under SEASON_DIR/runs",
    "recording": "the recording the run was made from (run.json input)",
    "t_utc": "middle of the patch (start_ns..end_ns), timestamp[ns, UTC]",
    "easting_m": "patch centre easting in the field's CRS, m",
    "northing_m": "patch centre northing in the field's CRS, m",
    "height_m": "patch centre ellipsoidal height (WGS84), m; null without a GNSS georeference",
    "latitude_deg": "patch centre latitude, WGS84, deg",
    "longitude_deg": "patch centre longitude, WGS84, deg",
    "crs": "the field's CRS (easting_m / northing_m)",
}
PARTITION_KEYS = ("field", "date")


def patch_centres(run: SeasonRun, xyz_world_m: FloatArray) -> tuple[FloatArray, str]:
    """(N, 3) world-frame patch centres -> (N, 3) easting, northing, height in the run's CRS, and that CRS. With
    a GNSS georeference (run.json) exact (MapProjection); with ``map.origin`` (the run's config.yaml) its origin
    and heading, the height NaN (no vertical datum)."""
    geo = run.doc.get("georeference")
    if isinstance(geo, dict):
        try:
            o = geo["enu_origin"]
            g = Georeference(
                GeodeticPoint(float(o["latitude_deg"]), float(o["longitude_deg"]), float(o["altitude_m"])),
                str(geo["crs"]),
                np.asarray(geo["enu_from_world"], dtype=np.float64),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"{run.path / 'run.json'}: georeference is not readable ({err})") from err
        return MapProjection(g).points(xyz_world_m), g.crs
    cfg_path = run.path / "config.yaml"
    try:
        cfg = load_yaml(cfg_path.read_text(encoding="utf-8")) or {}
        origin = cfg["map"]["origin"]
        e0, n0, h = float(origin["easting_m"]), float(origin["northing_m"]), np.radians(float(origin["heading_deg"]))
        crs = str(origin["crs"])
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as err:
        raise InputError(f"{cfg_path}: the run has a CRS but no readable map.origin ({err})") from err
    # world x at compass heading h, world y 90 deg to its left (groundmap.io.writers.GeoOrigin)
    x, y = xyz_world_m[:, 0], xyz_world_m[:, 1]
    out = np.column_stack(
        [e0 + np.sin(h) * x - np.cos(h) * y, n0 + np.cos(h) * x + np.sin(h) * y, np.full(len(x), np.nan)]
    )
    return out, crs


def run_patch_table(run: SeasonRun, field_crs: str) -> pa.Table | None:
    """The run's patches.parquet with the season's columns; None for a run without patches.parquet."""
    path = run.path / "patches.parquet"
    if not path.is_file():
        return None
    try:
        t = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as err:
        raise InputError(f"{path}: not a readable Parquet file ({str(err).splitlines()[0]})") from err
    for key in PARTITION_KEYS:
        if key in t.column_names:  # the partition key is the folder's: a file column of that name would clash
            t = t.rename_columns([f"run_{c}" if c == key else c for c in t.column_names])
    n = t.num_rows
    cols = {c: t.column(c).to_numpy(zero_copy_only=False) for c in ("x_m", "y_m", "z_m") if c in t.column_names}
    if len(cols) == 3 and n:
        xyz = np.column_stack([np.asarray(cols[c], dtype=np.float64) for c in ("x_m", "y_m", "z_m")])
        enh, crs = patch_centres(run, xyz)
        src = PROJ_CRS.from_user_input(crs)
        to_ll = Transformer.from_crs(src, PROJ_CRS.from_epsg(4326), always_xy=True)
        lon, lat = (np.asarray(v, dtype=np.float64) for v in to_ll.transform(enh[:, 0], enh[:, 1]))
        dst = PROJ_CRS.from_user_input(field_crs)
        if dst != src:
            to_field = Transformer.from_crs(src, dst, always_xy=True)
            e, nn = (np.asarray(v, dtype=np.float64) for v in to_field.transform(enh[:, 0], enh[:, 1]))
            enh = np.column_stack([e, nn, enh[:, 2]])
    else:
        enh = np.full((n, 3), np.nan)
        lat = lon = np.full(n, np.nan)
    if "start_ns" in t.column_names and "end_ns" in t.column_names:
        s = np.asarray(t.column("start_ns").to_numpy(zero_copy_only=False), dtype=np.int64)
        e_ns = np.asarray(t.column("end_ns").to_numpy(zero_copy_only=False), dtype=np.int64)
        mid = s + (e_ns - s) // 2
        t_utc = pa.array(mid, type=pa.int64()).cast(pa.timestamp("ns", tz="UTC"))
    else:
        t_utc = pa.nulls(n, type=pa.timestamp("ns", tz="UTC"))
    added: dict[str, Any] = {
        "run": pa.array([run.name] * n, type=pa.string()),
        "recording": pa.array([str(run.doc.get("input", ""))] * n, type=pa.string()),
        "t_utc": t_utc,
        "easting_m": pa.array(enh[:, 0], type=pa.float64(), from_pandas=True),
        "northing_m": pa.array(enh[:, 1], type=pa.float64(), from_pandas=True),
        "height_m": pa.array(enh[:, 2], type=pa.float64(), from_pandas=True),
        "latitude_deg": pa.array(lat, type=pa.float64(), from_pandas=True),
        "longitude_deg": pa.array(lon, type=pa.float64(), from_pandas=True),
        "crs": pa.array([field_crs] * n, type=pa.string()),
    }
    for name, arr in added.items():
        if name in t.column_names:
            t = t.drop_columns([name])
        t = t.append_column(name, arr)
    return t


def write_season_table(
    out: Path,
    groups: Mapping[tuple[str, str], Sequence[SeasonRun]],
    field_crs: Mapping[str, str],
) -> dict[str, Any]:
    """Write SEASON_DIR/patches (``out``) whole, one partition per (field, date) group. Returns the marker
    document (partitions with their rows and runs, the columns)."""
    tables: dict[tuple[str, str], pa.Table] = {}
    runs_of: dict[tuple[str, str], list[str]] = {}
    for key in sorted(groups):
        parts = [t for r in groups[key] if (t := run_patch_table(r, field_crs[key[0]])) is not None]
        runs_of[key] = [r.name for r in groups[key]]
        if parts:
            tables[key] = pa.concat_tables(parts, promote_options="permissive")
    schema = pa.unify_schemas([t.schema for t in tables.values()], promote_options="permissive") if tables else None
    doc: dict[str, Any] = {
        "format": "hive-partitioned Parquet: patches/field=<field>/date=<YYYY-MM-DD>/part-0.parquet",
        "partition_keys": list(PARTITION_KEYS),
        "partitions": [],
        "columns": [] if schema is None else [{"name": f.name, "type": str(f.type)} for f in schema],
        "added_columns": ADDED_COLUMNS,
    }
    stage = StagedOutput(out, overwrite=True, markers=(TABLE_MARKER,), what="season table")
    with stage:
        for (fld, date), part in tables.items():
            assert schema is not None
            t = _conform(part, schema)
            p = stage.path / f"field={fld}" / f"date={date}" / "part-0.parquet"
            with atomic_path(p) as tmp:
                pq.write_table(t, tmp, compression="zstd")
            doc["partitions"].append(
                {
                    "field": fld,
                    "date": date,
                    "rows": t.num_rows,
                    "runs": runs_of[(fld, date)],
                    "path": str(p.relative_to(stage.path)),
                }
            )
        write_json(stage.path / TABLE_MARKER, doc)
    return doc


def _conform(t: pa.Table, schema: pa.Schema) -> pa.Table:
    """The table with exactly ``schema``'s columns in its order (missing ones null, types promoted)."""
    cols = []
    for f in schema:
        if f.name in t.column_names:
            cols.append(t.column(f.name).cast(f.type))
        else:
            cols.append(pa.nulls(t.num_rows, type=f.type))
    return pa.Table.from_arrays(cols, schema=schema)
