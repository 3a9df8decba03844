"""Reader for BorealTC runs (LaRocque et al. 2024; Husky A200 UGV, IMU at 100 Hz, wheel data at ~6.5 Hz).

A BorealTC data folder holds one sub-folder per terrain class, each with ``imu_NN.csv`` (header
``time,wx,wy,wz,ax,ay,az``: time in s from the run start, gyro rad/s, accelerometer m/s^2 including gravity,
no orientation quaternion) and ``pro_NN.csv`` (``time,curL,curR,velL,velR``: motor currents A, wheel ground
speeds m/s). :func:`join_runs` lays runs end to end on one clock, the way a change-detection test needs them.
``MIXED/pro_00.csv`` has no IMU file and one more column, ``terrain`` (the class of each row, empty where
unlabelled): :func:`read_borealtc_mixed`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from groundmap.errors import RecordingError
from groundmap.io.base import ImuLimits, imu_plausibility
from groundmap.io.folder import WheelSeries
from groundmap.types import ImuSeries

IMU_COLUMNS = ("time", "wx", "wy", "wz", "ax", "ay", "az")
PRO_COLUMNS = ("time", "curL", "curR", "velL", "velR")
MIXED_COLUMNS = (*PRO_COLUMNS, "terrain")
#: The five classes, as the data folder names them (one sub-folder each).
BOREALTC_CLASSES = ("ASPHALT", "FLOORING", "ICE", "SANDY_LOAM", "SNOW")
#: Husky A200 track width (wheel centre to wheel centre), m.
HUSKY_TRACK_M = 0.555
#: Husky A200 outer length and width, m (the footprint its vibration patches use).
HUSKY_LENGTH_M = 0.990
HUSKY_WIDTH_M = 0.670


@dataclass(frozen=True, eq=False)
class BorealRun:
    """One run: its IMU (stamps from 0 at the run start), wheel stamps and left / right wheel speeds (m/s)."""

    terrain: str
    index: int
    imu: ImuSeries
    wheel_t_ns: npt.NDArray[np.int64]
    speed_left_mps: npt.NDArray[np.float64]
    speed_right_mps: npt.NDArray[np.float64]
    current_left_a: npt.NDArray[np.float64] | None = None
    current_right_a: npt.NDArray[np.float64] | None = None

    @property
    def duration_ns(self) -> int:
        return int(max(self.imu.t_ns[-1], self.wheel_t_ns[-1]))

    @property
    def wheels(self) -> WheelSeries:
        """The wheel stream (speeds and motor currents), the ``wheels0/`` record."""
        nan = np.full(self.wheel_t_ns.size, np.nan)
        cl = nan if self.current_left_a is None else self.current_left_a
        cr = nan if self.current_right_a is None else self.current_right_a
        return WheelSeries(self.wheel_t_ns, self.speed_left_mps, self.speed_right_mps, cl, cr)


def list_runs(root: str | Path, terrain: str) -> list[int]:
    """The run indices of ``root/<terrain>/`` that have both an IMU and a wheel file, in order."""
    folder = Path(root) / terrain
    if not folder.is_dir():
        raise RecordingError("BorealTC class folder is missing", folder)
    out = []
    for f in sorted(folder.glob("imu_*.csv")):
        idx = f.stem[4:]
        if idx.isdigit() and (folder / f"pro_{idx}.csv").is_file():
            out.append(int(idx))
    return out


def _read(path: Path, columns: tuple[str, ...], labels: list[str] | None = None) -> npt.NDArray[np.float64]:
    """The numeric columns; with ``labels``, the last column (text) is appended to it, one string per row."""
    if not path.is_file():
        raise RecordingError("BorealTC file is missing", path)
    try:
        with path.open(encoding="utf-8") as fh:
            header = tuple(c.strip() for c in fh.readline().split(","))
            if header != columns:
                raise RecordingError(f"expected the header {','.join(columns)}, got {','.join(header)}", path)
            if labels is None:
                data = np.loadtxt(fh, delimiter=",", dtype=np.float64, ndmin=2)
            else:
                rows = [line.rstrip("\n").split(",") for line in fh if line.strip()]
                for k, r in enumerate(rows):
                    if len(r) != len(columns):
                        raise RecordingError(f"line {k + 2}: expected {len(columns)} values, got {len(r)}", path)
                labels += [r[-1].strip() for r in rows]
                data = np.asarray([r[:-1] for r in rows], dtype=np.float64).reshape(len(rows), len(columns) - 1)
                columns = columns[:-1]
    except ValueError as err:
        raise RecordingError(f"malformed numbers ({err})", path) from err
    if data.shape[0] < 2 or data.shape[1] != len(columns):
        raise RecordingError(f"expected at least 2 rows of {len(columns)} values, got shape {data.shape}", path)
    # Line numbers as an editor shows them: the header is line 1, data row k (0-based) is line k + 2.
    if not np.all(np.isfinite(data)):
        raise RecordingError(
            f"line {int(np.flatnonzero(~np.isfinite(data).all(axis=1))[0]) + 2}: non-finite value", path
        )
    if np.any(np.diff(data[:, 0]) <= 0):
        k = int(np.flatnonzero(np.diff(data[:, 0]) <= 0)[0]) + 1
        raise RecordingError(f"line {k + 2}: time column is not strictly increasing", path)
    return data


def read_borealtc_run(
    root: str | Path,
    terrain: str,
    index: int,
    *,
    limits: ImuLimits | None = None,
    warn: Callable[[str], None] | None = None,
) -> BorealRun:
    """Read ``root/<terrain>/imu_<index>.csv`` and ``pro_<index>.csv`` (index zero-padded to 2 digits).

    IMU samples beyond ``limits`` are dropped, ``warn`` hears how many; accelerations whose median is not
    gravity's raise :class:`RecordingError` (:func:`groundmap.io.base.imu_plausibility`)."""
    folder = Path(root) / terrain
    imu_csv = folder / f"imu_{index:02d}.csv"
    imu = _read(imu_csv, IMU_COLUMNS)
    pro = _read(folder / f"pro_{index:02d}.csv", PRO_COLUMNS)
    # The checks every IMU reader makes: gravity's magnitude, samples beyond the sensor range dropped and counted.
    keep, issues = imu_plausibility(
        imu[:, 1:4], imu[:, 4:7], imu_csv, limits=limits, numbers=np.arange(2, imu.shape[0] + 2), unit="line"
    )
    if issues and warn is not None:
        for issue in issues:
            warn(f"{imu_csv}: {issue.detail} (first at line {issue.index})")
    imu = imu[keep]
    t = np.rint(imu[:, 0] * 1e9).astype(np.int64)
    tw = np.rint(pro[:, 0] * 1e9).astype(np.int64)
    return BorealRun(
        terrain,
        int(index),
        ImuSeries(t, imu[:, 1:4].copy(), imu[:, 4:7].copy(), None),
        tw,
        pro[:, 3].copy(),
        pro[:, 4].copy(),
        pro[:, 1].copy(),
        pro[:, 2].copy(),
    )


@dataclass(frozen=True, eq=False)
class MixedRun:
    """BorealTC's MIXED run: wheel data only (no IMU file), each row's terrain label ('' = unlabelled)."""

    wheels: WheelSeries
    labels: tuple[str, ...]

    def segments(self) -> list[tuple[str, int, int]]:
        """(label, start_ns, end_ns) of each stretch of equal non-empty labels; a row covers up to the next row."""
        t = self.wheels.t_ns
        ends = np.append(t[1:], t[-1] + (t[-1] - t[-2] if t.size > 1 else 0))
        out: list[tuple[str, int, int]] = []
        for k, lab in enumerate(self.labels):
            if not lab:
                continue
            if out and out[-1][0] == lab and out[-1][2] == int(t[k]):
                out[-1] = (lab, out[-1][1], int(ends[k]))
            else:
                out.append((lab, int(t[k]), int(ends[k])))
        return out


def read_borealtc_mixed(root: str | Path, index: int = 0) -> MixedRun:
    """``root/MIXED/pro_<index>.csv``: motor currents, wheel speeds and a terrain label per row."""
    labels: list[str] = []
    path = Path(root) / "MIXED" / f"pro_{index:02d}.csv"
    pro = _read(path, MIXED_COLUMNS, labels)
    unknown = sorted({lab for lab in labels if lab and lab not in BOREALTC_CLASSES})
    if unknown:
        raise RecordingError(f"unknown terrain label(s) {', '.join(unknown)}", path)
    t = np.rint(pro[:, 0] * 1e9).astype(np.int64)
    return MixedRun(
        WheelSeries(t, pro[:, 3].copy(), pro[:, 4].copy(), pro[:, 1].copy(), pro[:, 2].copy()), tuple(labels)
    )


@dataclass(frozen=True, eq=False)
class JoinedRuns:
    """Runs laid end to end: one IMU series, one wheel series, and each run's [start, end] stamps."""

    imu: ImuSeries
    wheel_t_ns: npt.NDArray[np.int64]
    speed_left_mps: npt.NDArray[np.float64]
    speed_right_mps: npt.NDArray[np.float64]
    segments: tuple[tuple[str, int, int, int], ...]  # (terrain, run index, start_ns, end_ns)
    current_left_a: npt.NDArray[np.float64] | None = None
    current_right_a: npt.NDArray[np.float64] | None = None

    @property
    def wheels(self) -> WheelSeries:
        nan = np.full(self.wheel_t_ns.size, np.nan)
        cl = nan if self.current_left_a is None else self.current_left_a
        cr = nan if self.current_right_a is None else self.current_right_a
        return WheelSeries(self.wheel_t_ns, self.speed_left_mps, self.speed_right_mps, cl, cr)

    def terrain_changes_ns(self) -> list[tuple[int, str, str]]:
        """(stamp, from, to) at each join where the terrain class changes."""
        return [(b[2], a[0], b[0]) for a, b in zip(self.segments, self.segments[1:], strict=False) if a[0] != b[0]]


def join_runs(runs: Sequence[BorealRun], gap_ns: int = 10_000_000, start_ns: int = 0) -> JoinedRuns:
    """Lay ``runs`` end to end: each run starts ``gap_ns`` after the end of the one before."""
    if not runs:
        raise RecordingError("no BorealTC runs to join")
    off = int(start_ns)
    t, g, a, tw, vl, vr, cl, cr, seg = [], [], [], [], [], [], [], [], []
    for r in runs:
        t.append(r.imu.t_ns + off)
        g.append(r.imu.gyro_radps)
        a.append(r.imu.accel_mps2)
        tw.append(r.wheel_t_ns + off)
        vl.append(r.speed_left_mps)
        vr.append(r.speed_right_mps)
        nan = np.full(r.wheel_t_ns.size, np.nan)
        cl.append(nan if r.current_left_a is None else r.current_left_a)
        cr.append(nan if r.current_right_a is None else r.current_right_a)
        seg.append((r.terrain, r.index, off, off + r.duration_ns))
        off += r.duration_ns + int(gap_ns)
    return JoinedRuns(
        ImuSeries(np.concatenate(t), np.concatenate(g), np.concatenate(a), None),
        np.concatenate(tw),
        np.concatenate(vl),
        np.concatenate(vr),
        tuple(seg),
        np.concatenate(cl),
        np.concatenate(cr),
    )
