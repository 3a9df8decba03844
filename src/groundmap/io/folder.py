"""The recording folder (ASL/EuRoC layout): reader and writer for every stream.

Layout (docs/recording-format.md)::

    REC/                      (or REC/mav0/, as EuRoC ships it)
      rig.yaml                optional; without it the rig comes from cam0/cam1/imu0 sensor.yaml when they carry
                              EuRoC calibration (groundmap.io.euroc), else only stamp-level tools work
      cam0/ data.csv data/*.png sensor.yaml      left colour (or gray) images
      cam1/ ...                                  right images, same stamps as cam0 (within a tolerance)
      thermal0/ data.csv data/*.png              16-bit PNG radiometric counts
      visnir0/ data.csv cube.hdr cube.bil        ENVI BIL cube, one line per row of data.csv
      imu0/ data.csv                             gyro, accel (incl. gravity) [, quaternion wxyz]
      odom0/ data.csv                            external odometry: position + quaternion wxyz
      gnss0/ data.csv                            GNSS fixes: WGS84 lat/lon, altitude, ENU covariance, fix type
      truth/                                     simulated runs only

Stamps in the files are each sensor's own clock; messages carry ``t_ns`` on the common clock
(sensor stamp + ``rig.clock_offsets_ns[sensor]``).
"""

from __future__ import annotations

import dataclasses
import functools
import heapq
import logging
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt
import yaml
from spectral.io import envi

from groundmap.atomic import RECORDING_MARKERS, StagedOutput, atomic_write_text
from groundmap.errors import GroundmapError, RecordingError, StampError
from groundmap.geometry import Trajectory, pose_from_transform
from groundmap.io.base import (
    DEFAULT_STEREO_TOLERANCE_NS,
    VISNIR_REFLECTANCE_SCALE,
    ImuLimits,
    StampIssue,
    StampIssueKind,
    StreamSummary,
    VisNirCube,
    imu_plausibility,
    odometry_trajectory,
    pair_stereo,
    pose_messages,
    rate_issues,
    stamp_issues,
)
from groundmap.io.euroc import rig_from_sensor_yamls
from groundmap.io.gnss import FIX_NAMES, FIX_TYPES, GnssTrack
from groundmap.io.images import read_image, write_image
from groundmap.rig import Rig
from groundmap.types import (
    FixType,
    FloatArray,
    GnssFix,
    ImageRef,
    ImuSeries,
    Message,
    Sensor,
    StereoPair,
    ThermalFrame,
    VisNirLine,
)
from groundmap.yamlio import load_yaml

# spectral logs a header field it cannot parse ('spectral:WARNING: Unable to parse "wavelength" field') straight
# onto the terminal; groundmap checks those fields itself and says what is wrong in one line.
logging.getLogger("spectral").setLevel(logging.ERROR)

STREAM_FOLDERS: dict[str, str] = {
    "left": "cam0",
    "right": "cam1",
    "thermal": "thermal0",
    "visnir": "visnir0",
    "imu": "imu0",
    "odometry": "odom0",
    "gnss": "gnss0",
}
IMAGE_HEADER = "#timestamp [ns],filename"
VISNIR_HEADER = "#timestamp [ns],line"
IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)
IMU_QUAT_HEADER = ",q_ES_w [],q_ES_x [],q_ES_y [],q_ES_z []"
ODOM_HEADER = "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"
#: gnss0/data.csv (docs/recording-format.md): columns found by these names; the three off-diagonal covariance
#: columns are optional (all or none), a diagonal covariance without them.
GNSS_COLUMNS = ("t_ns", "latitude_deg", "longitude_deg", "altitude_m", "cov_ee_m2", "cov_nn_m2", "cov_uu_m2", "fix")
GNSS_FULL_COLUMNS = ("cov_en_m2", "cov_eu_m2", "cov_nu_m2")
GNSS_HEADER = "#" + ",".join(GNSS_COLUMNS)
GNSS_FULL_HEADER = "#" + ",".join((*GNSS_COLUMNS[:7], *GNSS_FULL_COLUMNS, GNSS_COLUMNS[7]))


@dataclass(frozen=True)
class StreamIndex:
    """What a stream's data.csv lists: sensor stamps and, for images, the file of each row."""

    name: str
    folder: Path
    t_ns: npt.NDArray[np.int64]
    files: tuple[Path, ...] = ()
    #: The 1-based line of data.csv each row came from (what an editor shows; messages name lines).
    lines: npt.NDArray[np.int64] = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def csv(self) -> Path:
        return self.folder / "data.csv"

    def line(self, row: int) -> int:
        """The file line of 1-based data row ``row`` (0 stays 0: the whole stream)."""
        return int(self.lines[row - 1]) if 1 <= row <= self.lines.size else row


def _data_csv_lines(path: Path) -> list[str]:
    """A stream's data.csv as text lines; a missing or unreadable file is one RecordingError naming it."""
    if not path.is_file():
        raise RecordingError("data.csv is missing", path)
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise RecordingError(f"cannot read ({err})", path) from err


def _read_csv(path: Path, min_cols: int) -> tuple[npt.NDArray[np.int64], list[list[str]], npt.NDArray[np.int64]]:
    """Read a EuRoC-style CSV: '#' header, comma separated, first column int64 ns. Returns stamps, the other
    cells and each row's 1-based line number in the file."""
    lines = _data_csv_lines(path)
    stamps: list[int] = []
    rows: list[list[str]] = []
    linenos: list[int] = []
    for lineno, line in enumerate(lines, start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cells = [c.strip() for c in s.split(",")]
        if len(cells) < min_cols:
            raise RecordingError(
                f"line {lineno}: expected at least {min_cols} comma-separated values, got {len(cells)}", path
            )
        try:
            stamp = int(cells[0])
        except ValueError as err:
            raise RecordingError(f"line {lineno}: timestamp {cells[0]!r} is not an integer number of ns", path) from err
        if not -(2**63) <= stamp < 2**63:
            raise RecordingError(f"line {lineno}: timestamp {cells[0]!r} ns is beyond int64 (year 2262)", path)
        stamps.append(stamp)
        rows.append(cells[1:])
        linenos.append(lineno)
    return np.asarray(stamps, dtype=np.int64), rows, np.asarray(linenos, dtype=np.int64)


def _floats(rows: list[list[str]], ncols: int, path: Path, lines: npt.NDArray[np.int64]) -> FloatArray:
    try:
        arr = np.asarray([r[:ncols] for r in rows], dtype=np.float64).reshape(len(rows), ncols)
    except ValueError as err:
        for k, r in enumerate(rows):  # only on failure: find the line to name
            for cell in r[:ncols]:
                try:
                    float(cell)
                except ValueError:
                    raise RecordingError(
                        f"line {lines[k]}: malformed numeric values ({cell!r} is not a number)", path
                    ) from err
        raise RecordingError(f"malformed numeric values ({err})", path) from err
    if not np.all(np.isfinite(arr)):
        row = int(np.flatnonzero(~np.all(np.isfinite(arr), axis=1))[0])
        raise RecordingError(f"line {lines[row]}: non-finite value", path)
    return arr


def _imu_width(rows: list[list[str]], path: Path) -> int:
    """6 (gyro, accel) or 10 (and the quaternion wxyz) values after the stamp, the same on every row: a column
    missing or a quaternion on some rows only would shift or drop values without a word."""
    widths = sorted({len(r) - (1 if r and r[-1] == "" else 0) for r in rows})  # a trailing comma is no column
    if widths and (len(widths) > 1 or widths[0] not in (6, 10)):
        counts = ", ".join(str(w + 1) for w in widths)
        raise RecordingError(
            f"IMU rows have {counts} columns; every row must have 7 (t_ns, gyro xyz rad/s, accel xyz m/s^2) "
            "or 11 (and the orientation quaternion w, x, y, z)",
            path,
        )
    return widths[0] if widths else 6


# ---------------------------------------------------------------------- GNSS stream (gnss0/)
#: Why a GNSS row is skipped: the issue's words, in the order the issues are listed.
_GNSS_SKIP_REASONS = {
    "malformed": "malformed",
    "fix": "unknown fix type",
    "position": "no valid position",
    "covariance": "covariance not finite or not positive semi-definite",
}


def _gnss_header(lines: list[str], path: Path) -> tuple[dict[str, int], int]:
    """The column of each name in gnss0/data.csv's header line and the header's 1-based line: columns are found
    by name, so a writer may order them as it likes or add its own."""
    for lineno, line in enumerate(lines, start=1):
        s = line.strip()
        if not s:
            continue
        if not s.startswith("#"):
            break
        names = [c.strip() for c in s[1:].split(",")]
        cols = {n: k for k, n in enumerate(names) if n}
        missing = [c for c in GNSS_COLUMNS if c not in cols]
        if missing:
            raise RecordingError(
                f"line {lineno}: the header names no column {', '.join(missing)} (expected {GNSS_HEADER}, "
                f"optionally with {','.join(GNSS_FULL_COLUMNS)} after cov_uu_m2)",
                path,
            )
        off = [c for c in GNSS_FULL_COLUMNS if c in cols]
        if off and len(off) < len(GNSS_FULL_COLUMNS):
            raise RecordingError(
                f"line {lineno}: the header names {', '.join(off)} but not all of {', '.join(GNSS_FULL_COLUMNS)}: a "
                "full covariance needs its three off-diagonal terms, a diagonal one none",
                path,
            )
        return cols, lineno
    raise RecordingError(f"no header line (the first line must be {GNSS_HEADER})", path)


def read_gnss_csv(path: Path) -> tuple[GnssTrack, npt.NDArray[np.int64], list[StampIssue]]:
    """gnss0/data.csv as a track in file order (stamps on the GNSS clock), each kept row's 1-based file line, and
    the rows it skips (malformed, unknown fix type, no valid position on a fix that has one, a covariance that is
    no covariance): one counted ``skipped`` issue per reason, naming the first row's line. A fix of type ``none``
    may leave its position and covariance empty or NaN. Every row unusable: :class:`RecordingError` (the file is
    not in this format)."""
    lines = _data_csv_lines(path)
    cols, header_line = _gnss_header(lines, path)
    full = GNSS_FULL_COLUMNS[0] in cols
    value_cols = [*GNSS_COLUMNS[1:7], *(GNSS_FULL_COLUMNS if full else ())]
    idx_t, idx_fix = cols["t_ns"], cols["fix"]
    idx_vals = [cols[c] for c in value_cols]
    width = max(cols.values()) + 1
    stamps: list[int] = []
    values: list[list[float]] = []
    fixes: list[int] = []
    linenos: list[int] = []
    first: dict[str, tuple[int, str]] = {}  # reason -> (line, what) of its first row
    counts: dict[str, int] = {}

    def skip(reason: str, lineno: int, what: str) -> None:
        first.setdefault(reason, (lineno, what))
        counts[reason] = counts.get(reason, 0) + 1

    n_rows = 0
    for lineno, line in enumerate(lines[header_line:], start=header_line + 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        n_rows += 1
        cells = [c.strip() for c in s.split(",")]
        if len(cells) < width:
            skip("malformed", lineno, f"{len(cells)} values where the header names {width} columns")
            continue
        try:
            stamp = int(cells[idx_t])
        except ValueError:
            skip("malformed", lineno, f"t_ns {cells[idx_t]!r} is not an integer number of ns")
            continue
        if not -(2**63) <= stamp < 2**63:
            skip("malformed", lineno, f"t_ns {cells[idx_t]!r} is beyond int64 (year 2262)")
            continue
        row: list[float] = []
        for name, k in zip(value_cols, idx_vals, strict=True):
            try:
                row.append(float(cells[k]) if cells[k] else float("nan"))
            except ValueError:
                skip("malformed", lineno, f"{name} {cells[k]!r} is not a number")
                break
        if len(row) < len(value_cols):
            continue
        try:
            fix = FixType(cells[idx_fix])
        except ValueError:
            skip("fix", lineno, f"fix {cells[idx_fix]!r} is not one of {FIX_NAMES}")
            continue
        stamps.append(stamp)
        values.append(row)
        fixes.append(fix.rank)
        linenos.append(lineno)
    v = np.asarray(values, np.float64).reshape(len(values), len(value_cols))
    fix_rank = np.asarray(fixes, np.int8)
    cov = np.zeros((v.shape[0], 3, 3))
    cov[:, [0, 1, 2], [0, 1, 2]] = v[:, 3:6]
    if full:
        for (i, j), k in (((0, 1), 6), ((0, 2), 7), ((1, 2), 8)):
            cov[:, i, j] = cov[:, j, i] = v[:, k]
    # Vectorised checks of the parsed rows (a fix of type none needs neither position nor covariance).
    has_pos = fix_rank != FixType.NONE.rank
    lat, lon, alt = v[:, 0], v[:, 1], v[:, 2]
    with np.errstate(invalid="ignore"):
        pos_ok = np.isfinite(v[:, :3]).all(axis=1) & (np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0)
        cov_finite = np.isfinite(cov).all(axis=(1, 2))
        eig_min = np.full(v.shape[0], -1.0)
        if cov_finite.any():
            eig_min[cov_finite] = np.linalg.eigvalsh(cov[cov_finite])[:, 0]
        scale = np.maximum(np.abs(cov).max(axis=(1, 2), initial=0.0), 1e-300)
        cov_ok = cov_finite & (eig_min >= -1e-9 * scale)
    bad_pos = has_pos & ~pos_ok
    bad_cov = has_pos & pos_ok & ~cov_ok
    line_arr = np.asarray(linenos, np.int64)
    for b in np.flatnonzero(bad_pos | bad_cov):  # only the bad rows, in file order
        where = int(line_arr[b])
        if bad_pos[b]:
            got = f"latitude_deg {float(lat[b])}, longitude_deg {float(lon[b])}, altitude_m {float(alt[b])}"
            skip("position", where, f"{got} for a {FIX_TYPES[int(fix_rank[b])].value} fix")
        else:
            skip("covariance", where, "cov_ee/nn/uu_m2 " + ", ".join(str(float(x)) for x in np.diag(cov[b])))
    keep = ~(bad_pos | bad_cov)
    n_kept = int(keep.sum())
    issues = [
        StampIssue(
            "gnss",
            StampIssueKind.SKIPPED,
            first[r][0],
            f"{counts[r]} of {n_rows} rows of {path.parent.name}/{path.name} skipped ({words}); first: {first[r][1]}",
            counts[r],
            "line",
        )
        for r, words in _GNSS_SKIP_REASONS.items()
        if r in counts
    ]
    if n_rows and not n_kept:
        r = min(first, key=lambda r: first[r][0])
        raise RecordingError(
            f"none of the {n_rows} GNSS rows is usable, first at line {first[r][0]}: {first[r][1]} (the format: "
            "docs/recording-format.md, gnss0)",
            path,
        )
    track = GnssTrack(
        np.asarray(stamps, np.int64)[keep],
        lat[keep].copy(),
        lon[keep].copy(),
        alt[keep].copy(),
        cov[keep],
        fix_rank[keep],
    )
    return track, line_arr[keep], issues


def _gnss_cell(x: float, decimals: int) -> str:
    """A GNSS value with at least ``decimals`` decimals that reads back to the same float64 (lat/lon: >= 9
    decimals, ~0.1 mm, the format's promise), "nan" for a missing one."""
    if not np.isfinite(x):
        return "nan"
    return np.format_float_positional(float(x), unique=True, min_digits=decimals, trim="k")


def find_root(path: Path) -> Path:
    """The folder holding the stream folders: ``path`` itself or its ``mav0`` (EuRoC)."""
    path = Path(path)
    if not path.exists():
        raise RecordingError("recording does not exist", path)
    if not path.is_dir():
        raise RecordingError("is not a recording folder (bags are read by the bag source)", path)
    if (path / "mav0").is_dir() and not (path / "cam0").is_dir():
        return path / "mav0"
    return path


class FolderRecording:
    """A recording folder opened for reading. Index files are read at open; images load lazily."""

    def __init__(
        self,
        path: str | Path,
        rig: Rig | None = None,
        *,
        strict: bool = True,
        stereo_tolerance_ns: int = DEFAULT_STEREO_TOLERANCE_NS,
        imu_limits: ImuLimits | None = None,
    ) -> None:
        self.path = Path(path)
        self.root = find_root(self.path)
        self.imu_limits = imu_limits or ImuLimits()
        self._read_issues: list[StampIssue] = []  # found while indexing (already numbered by line)
        self.rig: Rig | None
        #: Where :attr:`rig` came from, in words for the user (``groundmap info``, run.json): "given by the caller",
        #: the rig.yaml path, the EuRoC sensor.yaml files, or "none".
        self.rig_source: str
        self.rig, self.rig_source = self._resolve_rig(rig)
        self.stereo_tolerance_ns = int(stereo_tolerance_ns)
        self.streams: dict[str, StreamIndex] = {}
        self._imu_rows: tuple[npt.NDArray[np.int64], FloatArray, bool, npt.NDArray[np.bool_]] | None = None
        self._gnss_track: GnssTrack | None = None  # gnss0/, stamps on the GNSS clock, file order
        for name, folder in STREAM_FOLDERS.items():
            if (self.root / folder / "data.csv").is_file():
                self.streams[name] = self._index(name, self.root / folder)
            elif (self.root / folder).is_dir() and name != "right":
                raise RecordingError("stream folder has no data.csv", self.root / folder)
        if "right" in STREAM_FOLDERS and (self.root / "cam1").is_dir() and "right" not in self.streams:
            raise RecordingError("stream folder has no data.csv", self.root / "cam1")
        if not self.streams:
            raise RecordingError(
                "no sensor streams found (expected folders like cam0/, cam1/, imu0/ with a "
                "data.csv; see docs/recording-format.md)",
                self.path,
            )
        if "right" in self.streams and "left" not in self.streams:
            raise RecordingError("cam1 (right) without cam0 (left)", self.root)
        left, right = self.streams.get("left"), self.streams.get("right")
        if left is not None and right is not None and left.t_ns.size == 0 and right.t_ns.size > 0:
            raise RecordingError(
                f"lists no images while cam1/data.csv lists {right.t_ns.size}: without left images there is no "
                "stereo (restore cam0/data.csv: one 't_ns,filename' row per image in cam0/data/)",
                left.csv,
            )
        issues: list[StampIssue] = []
        for s in self.streams.values():
            issues += stamp_issues(s.name, s.t_ns)
            issues += rate_issues(s.name, s.t_ns, _nominal_rate(s.folder))
            issues += _unlisted_files(s)
        self._pairs, unpaired = self._pair_stereo()
        # Rows become file lines, the numbering every folder message uses.
        self.issues: list[StampIssue] = self._read_issues + [
            dataclasses.replace(i, index=self.streams[i.stream].line(i.index), unit="line") for i in issues + unpaired
        ]
        if strict:
            errors = [i for i in self.issues if i.is_error]
            if errors:
                e = errors[0]
                more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
                raise StampError(
                    f"{e.kind.value} stamp at line {e.index}: {e.detail}{more}", self.streams[e.stream].csv
                )

    def _resolve_rig(self, rig: Rig | None) -> tuple[Rig | None, str]:
        """The rig given, else rig.yaml (beside mav0/ or in it), else the one cam0/cam1/imu0 sensor.yaml describe
        (EuRoC: groundmap.io.euroc), else None."""
        if rig is not None:
            return rig, "given by the caller (--rig)"
        rig_file = next((p for p in (self.path / "rig.yaml", self.root / "rig.yaml") if p.is_file()), None)
        if rig_file is not None:
            return Rig.load(rig_file), str(rig_file)
        found = rig_from_sensor_yamls(self.root, name=f"{self.path.name} (EuRoC sensor.yaml)")
        if found is not None:
            return found.rig, found.source
        return None, "none"

    # ------------------------------------------------------------------ indexing
    def _index(self, name: str, folder: Path) -> StreamIndex:
        csv = folder / "data.csv"
        if name in ("left", "right", "thermal"):
            t, rows, lines = _read_csv(csv, 2)
            files = tuple(folder / "data" / r[0] for r in rows)
            return StreamIndex(name, folder, t, files, lines)
        if name == "gnss":
            return self._index_gnss(folder)
        if name == "visnir":
            t, _, lines = _read_csv(csv, 1)
            return StreamIndex(name, folder, t, lines=lines)
        if name == "imu":
            t, rows, lines = _read_csv(csv, 7)
            has_q = _imu_width(rows, csv) == 10
            vals = _floats(rows, 10 if has_q else 6, csv, lines)
            keep, issues = imu_plausibility(
                vals[:, 0:3], vals[:, 3:6], csv, limits=self.imu_limits, numbers=lines, unit="line"
            )
            self._read_issues += issues
            self._imu_rows = (t, vals, has_q, keep)
            return StreamIndex(name, folder, t, lines=lines)
        t, rows, lines = _read_csv(csv, 8)
        self._odom_rows = _floats(rows, 7, csv, lines)
        return StreamIndex(name, folder, t, lines=lines)

    def _index_gnss(self, folder: Path) -> StreamIndex:
        """gnss0/data.csv: the rows kept (skipped ones are counted issues); the stamp checks every stream gets
        then run on the kept rows, numbered by their file lines."""
        track, lines, issues = read_gnss_csv(folder / "data.csv")
        self._read_issues += issues
        self._gnss_track = track
        return StreamIndex("gnss", folder, track.t_ns, lines=lines)

    def _offset(self, sensor: Sensor) -> int:
        return self.rig.clock_offset_ns(sensor) if self.rig is not None else 0

    def _pair_stereo(self) -> tuple[list[tuple[int, int]], list[StampIssue]]:
        """(left row, right row) pairs: nearest right stamp within the tolerance; the rest are reported."""
        if "left" not in self.streams or "right" not in self.streams:
            return [], []
        return pair_stereo(self.streams["left"].t_ns, self.streams["right"].t_ns, self.stereo_tolerance_ns)

    # ------------------------------------------------------------------ streams
    @property
    def sensors(self) -> set[Sensor]:
        out = set()
        if self._pairs:
            out.add(Sensor.STEREO)
        for name, sensor in (
            ("thermal", Sensor.THERMAL),
            ("visnir", Sensor.VISNIR),
            ("imu", Sensor.IMU),
            ("odometry", Sensor.ODOMETRY),
            ("gnss", Sensor.GNSS),
        ):
            if name in self.streams and self.streams[name].t_ns.size:
                out.add(sensor)
        return out

    @property
    def n_stereo_pairs(self) -> int:
        return len(self._pairs)

    def stereo_pairs(self) -> Iterator[StereoPair]:
        left, right = self.streams.get("left"), self.streams.get("right")
        if left is None or right is None:
            return
        off = self._offset(Sensor.STEREO)
        for k, (i, j) in enumerate(self._pairs):
            yield StereoPair(int(left.t_ns[i]) + off, _file_ref(left.files[i]), _file_ref(right.files[j]), k)

    def left_images(self) -> Iterator[tuple[int, ImageRef]]:
        """Every row of cam0/, paired with a right image or not: (t_ns on the common clock, image)."""
        s = self.streams.get("left")
        if s is None:
            return
        off = self._offset(Sensor.STEREO)
        for t, f in zip(s.t_ns, s.files, strict=True):
            yield int(t) + off, _file_ref(f)

    def thermal_frames(self) -> Iterator[ThermalFrame]:
        s = self.streams.get("thermal")
        if s is None:
            return
        off = self._offset(Sensor.THERMAL)
        for i, (t, f) in enumerate(zip(s.t_ns, s.files, strict=True)):
            yield ThermalFrame(int(t) + off, _file_ref(f), i)

    def visnir_cube(self) -> tuple[npt.NDArray[Any], float, FloatArray]:
        """The VIS-NIR cube as a (lines, pixels, bands) memory map, its reflectance scale and wavelengths (nm)."""
        s = self.streams["visnir"]
        return read_visnir_cube(s.folder, expected_lines=int(s.t_ns.size))

    def visnir_raw(self) -> VisNirCube | None:
        """The ENVI cube memory-mapped, its stored values unscaled, with the stamps of data.csv."""
        s = self.streams.get("visnir")
        if s is None:
            return None
        cube, scale, wl = self.visnir_cube()
        return VisNirCube(s.t_ns + self._offset(Sensor.VISNIR), cube, scale, wl)

    def visnir_lines(self) -> Iterator[VisNirLine]:
        s = self.streams.get("visnir")
        if s is None:
            return
        cube, scale, _ = self.visnir_cube()
        off = self._offset(Sensor.VISNIR)
        for i, t in enumerate(s.t_ns):
            yield VisNirLine(int(t) + off, cube[i], i, scale=scale)  # a view of the memory map: read when used

    def visnir_wavelengths_nm(self) -> FloatArray | None:
        if "visnir" not in self.streams:
            return None
        return self.visnir_cube()[2]

    def imu(self) -> ImuSeries | None:
        if self._imu_rows is None:
            return None
        t, vals, has_q, keep = self._imu_rows
        if not keep.all():  # outliers beyond the sensor range (counted in self.issues)
            t, vals = t[keep], vals[keep]
        q = vals[:, 6:10] if has_q else None
        return ImuSeries(t + self._offset(Sensor.IMU), vals[:, 0:3], vals[:, 3:6], q)

    def odometry(self) -> Trajectory | None:
        s = self.streams.get("odometry")
        if s is None or s.t_ns.size == 0:
            return None
        return odometry_trajectory(s.t_ns + self._offset(Sensor.ODOMETRY), self._odom_rows, "external odometry", s.csv)

    def gnss(self) -> GnssTrack | None:
        """The GNSS fixes of gnss0/ in stamp order, on the common clock (the rig's ``clock_offsets_ns.gnss``
        added); None without a GNSS stream."""
        if self._gnss_track is None or len(self._gnss_track) == 0:
            return None
        return self._gnss_track.sorted().shifted(self._offset(Sensor.GNSS))

    def messages(self, sensors: Iterable[Sensor] | None = None) -> Iterator[Message]:
        """All messages of the chosen sensors, merged in common-clock order (stable on equal stamps)."""
        want = set(Sensor) if sensors is None else {Sensor(s) for s in sensors}
        its: list[Iterator[Message]] = []
        if Sensor.STEREO in want:
            its.append(self.stereo_pairs())
        if Sensor.THERMAL in want:
            its.append(self.thermal_frames())
        if Sensor.VISNIR in want:
            its.append(self.visnir_lines())
        if Sensor.IMU in want and (imu := self.imu()) is not None:
            its.append(iter(imu.samples()))
        if Sensor.ODOMETRY in want and (odo := self.odometry()) is not None:
            its.append(pose_messages(odo))
        if Sensor.GNSS in want and (gnss := self.gnss()) is not None:
            its.append(gnss.messages())
        return heapq.merge(*its, key=lambda m: m.t_ns)

    def summary(self) -> list[StreamSummary]:
        return [
            StreamSummary.of(
                name, s.folder.name, s.t_ns, _nominal_rate(s.folder), [i for i in self.issues if i.stream == name]
            )
            for name, s in self.streams.items()
        ]


def _file_ref(path: Path) -> ImageRef:
    """A lazy reference to an image file: decoded by :func:`read_image` when loaded."""
    return ImageRef(path, loader=functools.partial(read_image, path))


def _unlisted_files(s: StreamIndex) -> list[StampIssue]:
    """Images in ``FOLDER/data/`` that data.csv does not list: never read, so say so (a data.csv cut short, or
    written before the recording ended, loses them otherwise without a word)."""
    if s.name not in ("left", "right", "thermal"):
        return []
    data = s.folder / "data"
    try:
        on_disk = {e.name for e in os.scandir(data) if e.is_file() and not e.name.startswith(".")}
    except OSError:
        return []
    unlisted = sorted(on_disk - {f.name for f in s.files})
    if not unlisted:
        return []
    return [
        StampIssue(
            s.name,
            StampIssueKind.UNLISTED,
            0,
            f"{s.folder.name}/data/ holds {len(unlisted)} file(s) that {s.folder.name}/data.csv does not list; they "
            f"are not read (first: {unlisted[0]})",
            len(unlisted),
        )
    ]


def _nominal_rate(folder: Path) -> float | None:
    """``rate_hz`` of the stream's sensor.yaml: informative only (info's nominal column, the rate check), so an
    unreadable file or a rate that is no positive finite number gives None, not an error."""
    f = folder / "sensor.yaml"
    if not f.is_file():
        return None
    try:
        d = load_yaml(f.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None
    rate = d.get("rate_hz") if isinstance(d, dict) else None
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0 < float(rate) < float("inf"):
        return None
    return float(rate)


def read_visnir_cube(folder: Path, expected_lines: int | None = None) -> tuple[npt.NDArray[Any], float, FloatArray]:
    """Open ``folder/cube.hdr`` (ENVI, BIL) as a (lines, pixels, bands) memmap; returns it, scale, wavelengths_nm."""
    hdr = folder / "cube.hdr"
    if not hdr.is_file():
        raise RecordingError("ENVI header cube.hdr is missing", folder)
    try:
        img = envi.open(str(hdr))
        meta = img.metadata
        expected = int(meta["lines"]) * int(meta["samples"]) * int(meta["bands"]) * np.dtype(img.dtype).itemsize
        data_file = Path(img.filename)
        size = data_file.stat().st_size - int(meta.get("header offset", 0))
        if size < expected:
            raise RecordingError(f"ENVI data is truncated: {size} bytes, header promises {expected}", data_file)
        cube = img.open_memmap(interleave="bip")
    except RecordingError:
        raise
    except Exception as err:  # spectral raises its own exception types and plain ones
        raise RecordingError(f"cannot open ENVI cube ({type(err).__name__}: {err})", hdr) from err
    if "wavelength" not in meta:
        raise RecordingError("ENVI header has no 'wavelength' list; VIS-NIR bands need wavelengths in nm", hdr)
    try:
        wl = np.asarray([float(w) for w in meta["wavelength"]], dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise RecordingError(f"ENVI header's 'wavelength' list is not numbers ({err})", hdr) from err
    if not np.all(np.isfinite(wl)) or wl.size != int(meta["bands"]):
        raise RecordingError(
            f"ENVI header's 'wavelength' list needs {meta['bands']} finite band centres, got {wl.size}: "
            f"{np.array2string(wl[:4], separator=', ')}...",
            hdr,
        )
    units = str(meta.get("wavelength units", "nm")).lower()
    if units.startswith(("micro", "um", "µm")):
        wl = wl * 1000.0
    if "reflectance scale factor" in meta:
        try:
            scale = float(meta["reflectance scale factor"])
        except (TypeError, ValueError) as err:
            raise RecordingError(f"ENVI header's 'reflectance scale factor' is not a number ({err})", hdr) from err
    elif np.issubdtype(cube.dtype, np.floating):
        scale = 1.0
    else:
        raise RecordingError(
            "integer VIS-NIR cube without 'reflectance scale factor': convert raw counts to "
            "reflectance (white/dark reference) or add the scale factor to the header",
            hdr,
        )
    if expected_lines is not None and cube.shape[0] != expected_lines:
        raise RecordingError(f"ENVI cube has {cube.shape[0]} lines but data.csv lists {expected_lines}", hdr)
    return cube, scale, wl


# ---------------------------------------------------------------------- writer
class FolderWriter:
    """Write a recording folder as a staged output (groundmap.atomic.StagedOutput): data goes to a hidden staging
    folder beside ``OUT`` and is renamed to ``OUT`` on :meth:`close` (an earlier recording there replaced whole
    with ``overwrite``), so an interrupted write never leaves a folder that looks complete. ``inputs``: what the
    recording is made from (the output may not be inside it); ``need_bytes``: its estimated size, checked against
    the free space. Stamps given are each sensor's own clock."""

    def __init__(
        self,
        path: str | Path,
        rig: Rig | None = None,
        *,
        overwrite: bool = False,
        nominal_rates_hz: dict[str, float] | None = None,
        png_params: tuple[int, ...] = (),
        inputs: Iterable[str | Path] = (),
        need_bytes: int = 0,
    ) -> None:
        self.path = Path(path)
        self.png_params = tuple(png_params)  # extra PNG encoder flags, see groundmap.io.images.write_image
        self._stage = StagedOutput(
            self.path,
            overwrite=overwrite,
            inputs=inputs,
            markers=RECORDING_MARKERS,
            need_bytes=need_bytes,
            what="recording",
        )
        self.tmp = self._stage.begin()
        self.rig = rig
        self.rates = dict(nominal_rates_hz or {})
        self._rows: dict[str, list[str]] = {k: [] for k in STREAM_FOLDERS}
        self._visnir_fh: BinaryIO | None = None
        self._visnir_shape: tuple[int, int] | None = None
        self._visnir_wl: FloatArray | None = None
        self._imu_has_q: bool | None = None
        self._gnss_rows: list[tuple[int, list[float], FixType]] = []  # (t_ns, 9 values, fix) until close
        self._closed = False

    @property
    def truth_dir(self) -> Path:
        d = self.tmp / "truth"
        d.mkdir(exist_ok=True)
        return d

    def _image(self, stream: str, t_ns: int, image: npt.NDArray[Any]) -> None:
        folder = self.tmp / STREAM_FOLDERS[stream] / "data"
        folder.mkdir(parents=True, exist_ok=True)
        name = f"{int(t_ns)}.png"
        write_image(folder / name, image, png_params=self.png_params)
        self._rows[stream].append(f"{int(t_ns)},{name}")

    def add_stereo(
        self, t_ns: int, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8], t_right_ns: int | None = None
    ) -> None:
        self._image("left", t_ns, left)
        self._image("right", t_ns if t_right_ns is None else t_right_ns, right)

    def add_thermal(self, t_ns: int, counts: npt.NDArray[np.uint16]) -> None:
        if counts.dtype != np.uint16:
            raise RecordingError(f"thermal frames are uint16 counts, got {counts.dtype}", self.path)
        self._image("thermal", t_ns, counts)

    def add_visnir(self, t_ns: int, reflectance: npt.ArrayLike, wavelengths_nm: npt.ArrayLike) -> None:
        """One scan line: (n_pixels, n_bands) reflectance fraction; stored as uint16 x 10000 (ENVI BIL)."""
        r = np.asarray(reflectance, dtype=np.float64)
        if self._visnir_fh is None:
            folder = self.tmp / STREAM_FOLDERS["visnir"]
            folder.mkdir(parents=True, exist_ok=True)
            self._visnir_fh = (folder / "cube.bil").open("wb")
            self._visnir_shape = (r.shape[0], r.shape[1])
            self._visnir_wl = np.asarray(wavelengths_nm, dtype=np.float64)
        if r.shape != self._visnir_shape:
            raise RecordingError(
                f"VIS-NIR line shape {r.shape} differs from the first line's {self._visnir_shape}", self.path
            )
        dn = np.clip(np.rint(r * VISNIR_REFLECTANCE_SCALE), 0, 65535).astype("<u2")
        # BIL: for each line, band after band, each band a row of samples.
        self._visnir_fh.write(np.ascontiguousarray(dn.T).tobytes())
        self._rows["visnir"].append(f"{int(t_ns)},{len(self._rows['visnir'])}")

    def add_imu(
        self, t_ns: int, gyro_radps: npt.ArrayLike, accel_mps2: npt.ArrayLike, quat_wxyz: npt.ArrayLike | None = None
    ) -> None:
        has_q = quat_wxyz is not None
        if self._imu_has_q is None:
            self._imu_has_q = has_q
        elif self._imu_has_q != has_q:
            raise RecordingError("IMU samples must all have a quaternion or none", self.path)
        vals = [*np.asarray(gyro_radps, float).reshape(3), *np.asarray(accel_mps2, float).reshape(3)]
        if has_q:
            vals += list(np.asarray(quat_wxyz, float).reshape(4))
        self._rows["imu"].append(f"{int(t_ns)}," + ",".join(f"{v:.9g}" for v in vals))

    def add_imu_series(self, imu: ImuSeries) -> None:
        for s in imu.samples():
            self.add_imu(s.t_ns, s.gyro_radps, s.accel_mps2, s.quat_wxyz)

    def add_gnss(
        self,
        t_ns: int,
        latitude_deg: float,
        longitude_deg: float,
        altitude_m: float,
        covariance_enu_m2: npt.ArrayLike,
        fix: FixType | str,
    ) -> None:
        """One GNSS fix (gnss0/, stamp on the GNSS clock): WGS84 degrees, ellipsoidal metres, the ENU position
        covariance in m^2 as a 3x3 matrix or its diagonal (3,), and the fix type. The file gets the off-diagonal
        columns only when some fix has off-diagonal terms."""
        try:
            fx = FixType(fix)
        except ValueError as err:
            raise RecordingError(f"GNSS fix type {fix!r} is not one of {FIX_NAMES}", self.path) from err
        c = np.asarray(covariance_enu_m2, dtype=np.float64)
        if c.shape == (3,):
            c = np.diag(c)
        if c.shape != (3, 3):
            raise RecordingError(f"GNSS covariance must be 3x3 or its diagonal (3,), got shape {c.shape}", self.path)
        terms = (c[0, 0], c[1, 1], c[2, 2], c[0, 1], c[0, 2], c[1, 2])
        vals = [float(latitude_deg), float(longitude_deg), float(altitude_m), *(float(x) for x in terms)]
        self._gnss_rows.append((int(t_ns), vals, fx))

    def add_gnss_series(self, track: GnssTrack | Iterable[GnssFix]) -> None:
        """Every fix of a track (or of GnssFix messages), stamps as given (the GNSS clock)."""
        t = track if isinstance(track, GnssTrack) else GnssTrack.from_fixes(track)
        for k in range(len(t)):
            self.add_gnss(
                int(t.t_ns[k]),
                float(t.latitude_deg[k]),
                float(t.longitude_deg[k]),
                float(t.altitude_m[k]),
                t.covariance_enu_m2[k],
                FIX_TYPES[int(t.fix[k])],
            )

    def _write_gnss_index(self) -> None:
        """gnss0/data.csv and its sensor.yaml: lat/lon with >= 9 decimals (exact float64 round trip), the diagonal
        header unless some fix has off-diagonal covariance terms."""
        if not self._gnss_rows:
            return
        full = any(any(v != 0.0 for v in vals[6:9]) for _, vals, _ in self._gnss_rows)
        rows = []
        for t, vals, fx in self._gnss_rows:
            cells = [_gnss_cell(vals[0], 9), _gnss_cell(vals[1], 9), _gnss_cell(vals[2], 3)]
            cells += [repr(v) for v in vals[3 : 9 if full else 6]]  # shortest text that reads back exactly
            rows.append(f"{t}," + ",".join(cells) + f",{fx.value}")
        folder = self.tmp / STREAM_FOLDERS["gnss"]
        folder.mkdir(parents=True, exist_ok=True)
        header = GNSS_FULL_HEADER if full else GNSS_HEADER
        atomic_write_text(folder / "data.csv", header + "\n" + "\n".join(rows) + "\n")
        meta: dict[str, Any] = {"sensor_type": "gnss", "comment": "groundmap gnss stream (docs/recording-format.md)"}
        if "gnss" in self.rates:
            meta["rate_hz"] = float(self.rates["gnss"])
        atomic_write_text(folder / "sensor.yaml", yaml.safe_dump(meta, sort_keys=False))

    def add_odometry(self, t_ns: int, world_from_vehicle: FloatArray) -> None:
        p, q = pose_from_transform(np.asarray(world_from_vehicle, dtype=np.float64))
        vals = [*p, *q]
        self._rows["odometry"].append(f"{int(t_ns)}," + ",".join(f"{v:.9g}" for v in vals))

    def close(self) -> Path:
        """Write the indexes, rig and headers, then move the folder into place. Returns the final path."""
        if self._closed:
            return self.path
        try:
            self._write_indexes()
        except BaseException as exc:
            self.abort()
            if isinstance(exc, OSError) and not isinstance(exc, GroundmapError):
                raise self._stage.error_for(exc) from exc
            raise
        self._stage.commit()
        self._closed = True
        return self.path

    def _write_indexes(self) -> None:
        headers = {
            "left": IMAGE_HEADER,
            "right": IMAGE_HEADER,
            "thermal": IMAGE_HEADER,
            "visnir": VISNIR_HEADER,
            "imu": IMU_HEADER + (IMU_QUAT_HEADER if self._imu_has_q else ""),
            "odometry": ODOM_HEADER,
        }
        kinds = {
            "left": "camera",
            "right": "camera",
            "thermal": "thermal",
            "visnir": "visnir",
            "imu": "imu",
            "odometry": "odometry",
        }
        self._write_gnss_index()
        for stream, rows in self._rows.items():
            if not rows:
                continue
            folder = self.tmp / STREAM_FOLDERS[stream]
            folder.mkdir(parents=True, exist_ok=True)
            atomic_write_text(folder / "data.csv", headers[stream] + "\n" + "\n".join(rows) + "\n")
            meta: dict[str, Any] = {"sensor_type": kinds[stream], "comment": f"groundmap {stream} stream"}
            if stream in self.rates:
                meta["rate_hz"] = float(self.rates[stream])
            atomic_write_text(folder / "sensor.yaml", yaml.safe_dump(meta, sort_keys=False))
        if self._visnir_fh is not None:
            self._visnir_fh.close()
            assert self._visnir_shape is not None and self._visnir_wl is not None
            envi.write_envi_header(
                str(self.tmp / "visnir0" / "cube.hdr"),
                {
                    "description": "groundmap VIS-NIR line-scan cube, one line per row of data.csv",
                    "samples": self._visnir_shape[0],
                    "lines": len(self._rows["visnir"]),
                    "bands": self._visnir_shape[1],
                    "header offset": 0,
                    "file type": "ENVI Standard",
                    "data type": 12,
                    "interleave": "bil",
                    "byte order": 0,
                    "wavelength units": "nm",
                    "wavelength": [f"{w:.3f}" for w in self._visnir_wl],
                    "reflectance scale factor": VISNIR_REFLECTANCE_SCALE,
                },
            )
        if self.rig is not None:
            self.rig.save(self.tmp / "rig.yaml")

    def abort(self) -> None:
        if self._visnir_fh is not None:
            self._visnir_fh.close()
        self._stage.abort()
        self._closed = True

    def __enter__(self) -> FolderWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
            if isinstance(exc, OSError) and not isinstance(exc, GroundmapError):
                raise self._stage.error_for(exc) from exc


# ---------------------------------------------------------------------- wheels0 (wheel speeds, motor currents)
WHEELS_FOLDER = "wheels0"
WHEELS_COLUMNS = ("t_ns", "left_speed_mps", "right_speed_mps", "left_current_a", "right_current_a")
WHEELS_HEADER = "#" + ",".join(WHEELS_COLUMNS)


@dataclass(frozen=True, eq=False)
class WheelSeries:
    """A whole wheel stream as arrays (the :class:`groundmap.types.WheelSample` fields): t_ns (N,), wheel ground
    speeds m/s (forward positive), motor currents A; NaN where the platform does not report a value."""

    t_ns: npt.NDArray[np.int64]
    left_speed_mps: FloatArray
    right_speed_mps: FloatArray
    left_current_a: FloatArray
    right_current_a: FloatArray

    def __len__(self) -> int:
        return int(self.t_ns.size)


def read_wheels(root: str | Path, offset_ns: int = 0) -> WheelSeries | None:
    """``root/wheels0/data.csv`` (docs/recording-format.md), stamps + ``offset_ns``; None when there is no stream.

    Columns are found by header name (``#t_ns,left_speed_mps,right_speed_mps,left_current_a,right_current_a``);
    the two speeds are required, a current column may be absent or a cell empty (NaN: not reported)."""
    path = Path(root) / WHEELS_FOLDER / "data.csv"
    if not path.is_file():
        if (Path(root) / WHEELS_FOLDER).is_dir():
            raise RecordingError("stream folder has no data.csv", Path(root) / WHEELS_FOLDER)
        return None
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise RecordingError(f"cannot read ({err})", path) from err
    if not lines or not lines[0].startswith("#"):
        raise RecordingError(f"line 1: expected the header {WHEELS_HEADER}", path)
    names = [c.strip() for c in lines[0][1:].split(",")]
    for need in WHEELS_COLUMNS[:3]:
        if need not in names:
            raise RecordingError(f"line 1: header has no column {need!r} (expected {WHEELS_HEADER})", path)
    col = {n: names.index(n) for n in WHEELS_COLUMNS if n in names}
    t: list[int] = []
    vals: list[list[float]] = []
    for lineno, line in enumerate(lines[1:], start=2):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cells = [c.strip() for c in s.split(",")]
        if len(cells) != len(names):
            raise RecordingError(f"line {lineno}: expected {len(names)} values, got {len(cells)}", path)
        try:
            t.append(int(cells[col["t_ns"]]))
        except ValueError as err:
            raise RecordingError(f"line {lineno}: t_ns {cells[col['t_ns']]!r} is not an integer", path) from err
        row = []
        for n in WHEELS_COLUMNS[1:]:
            cell = cells[col[n]] if n in col else ""
            if cell == "" and n.endswith("_a"):
                row.append(float("nan"))
                continue
            try:
                v = float(cell)
            except ValueError as err:
                raise RecordingError(f"line {lineno}: {n} {cell!r} is not a number", path) from err
            if not np.isfinite(v):
                raise RecordingError(f"line {lineno}: {n} is not finite", path)
            row.append(v)
        vals.append(row)
    tt = np.asarray(t, dtype=np.int64)
    if tt.size and np.any(np.diff(tt) <= 0):
        k = int(np.flatnonzero(np.diff(tt) <= 0)[0])
        raise RecordingError(f"line {k + 3}: t_ns is not strictly increasing", path)
    a = np.asarray(vals, dtype=np.float64).reshape(-1, 4)
    return WheelSeries(tt + int(offset_ns), a[:, 0].copy(), a[:, 1].copy(), a[:, 2].copy(), a[:, 3].copy())


def write_wheels(root: str | Path, wheels: WheelSeries, rate_hz: float | None = None) -> Path:
    """Write ``root/wheels0/data.csv`` (and its sensor.yaml); NaN currents as empty cells. Returns the csv path."""
    folder = Path(root) / WHEELS_FOLDER
    folder.mkdir(parents=True, exist_ok=True)

    def cell(v: float) -> str:
        return "" if not np.isfinite(v) else f"{v:.9g}"

    rows = [
        f"{int(t)},{cell(a)},{cell(b)},{cell(c)},{cell(d)}"
        for t, a, b, c, d in zip(
            wheels.t_ns,
            wheels.left_speed_mps,
            wheels.right_speed_mps,
            wheels.left_current_a,
            wheels.right_current_a,
            strict=True,
        )
    ]
    atomic_write_text(folder / "data.csv", WHEELS_HEADER + "\n" + "".join(r + "\n" for r in rows))
    meta: dict[str, Any] = {"sensor_type": "wheels", "comment": "groundmap wheels stream"}
    if rate_hz is not None:
        meta["rate_hz"] = float(rate_hz)
    atomic_write_text(folder / "sensor.yaml", yaml.safe_dump(meta, sort_keys=False))
    return folder / "data.csv"


def folder_wheels(recording: FolderRecording) -> WheelSeries | None:
    """A folder recording's wheel stream on the common clock (the rig's ``clock_offsets_ns.wheels``)."""
    offset = recording.rig.clock_offset_ns(Sensor.WHEELS) if recording.rig is not None else 0
    return read_wheels(recording.root, offset)


def add_wheels(writer: FolderWriter, wheels: WheelSeries, rate_hz: float | None = None) -> Path:
    """Write a wheel stream into a :class:`FolderWriter`'s staged recording (moved into place on close)."""
    return write_wheels(writer.tmp, wheels, rate_hz)
