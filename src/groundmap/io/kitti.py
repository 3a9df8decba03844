"""KITTI sources: raw drives as distributed and the odometry benchmark's sequences (docs/recording-format.md).

Raw drive (the devkit's ``readme.txt`` of the raw data; ``loadCalibrationCamToCam``, ``loadOxtsliteData``,
``convertOxtsToPose``)::

    <date>/calib_cam_to_cam.txt     S_0X K_0X D_0X R_0X T_0X S_rect_0X R_rect_0X P_rect_0X (X = 0..3)
    <date>/calib_imu_to_velo.txt    R T: IMU -> Velodyne
    <date>/calib_velo_to_cam.txt    R T: Velodyne -> unrectified camera 0
    <date>/<date>_drive_NNNN_sync/  (or _extract)
      image_00..03/data/NNNNNNNNNN.png + timestamps.txt     text datetimes, one a frame
      oxts/data/NNNNNNNNNN.txt + timestamps.txt              30 values a frame (:data:`OXTS_FIELDS`)

Odometry sequence (the odometry devkit's ``readme.txt``)::

    sequences/NN/image_0/NNNNNN.png, image_1/ (grey), image_2/, image_3/ (colour)
    sequences/NN/calib.txt          P0..P3 (rectified projections), Tr (Velodyne -> rectified camera 0)
    sequences/NN/times.txt          seconds from the sequence start, one a frame
    poses/NN.txt                    optional: rectified camera 0 at frame k in camera 0 at frame 0, 3x4 a line

Frames. Both sources hand out *rectified* image pairs, so their rig is the rectified pinhole pair: zero
distortion, intrinsics from ``P_rect`` (``P0``/``P1``), ``right_from_left`` a pure x translation from the
projections' ``Tx`` (as pykitti computes it), the left camera's orientation that of rectified camera 0. The
``_sync`` and odometry images are rectified already; ``_extract`` images are raw and are rectified here with
``K_0X``, ``D_0X``, ``R_rect_0X`` and ``P_rect_0X`` to ``S_rect_0X``. The vehicle frame is REP-103 (x forward,
y left, z up) with its origin on the road:

- raw: the OXTS (IMU) unit's axes (KITTI's GPS/IMU frame is x forward, y left, z up), the origin moved down onto
  the road, which lies ``velo_height_m`` (:data:`KITTI_VELO_HEIGHT_M`, the published 1.73 m) below the Velodyne;
- odometry (no IMU): the Velodyne's axes (x forward, y left, z up), the origin the same height below it.

OXTS: the IMU stream (``wx wy wz``, ``ax ay az`` in the IMU frame, gravity included, and the orientation
``Rz(yaw) Ry(pitch) Rx(roll)`` = ENU earth from IMU, yaw 0 = east), the GNSS fixes (:meth:`KittiRawRecording.gnss`)
and the ground truth (:meth:`ground_truth`: the devkit's Mercator poses, world = the vehicle at the first fix).

GNSS from OXTS (the devkit's dataformat.txt names the fields; the values are OxTS NCOM's). ``lat lon alt`` are
"of the oxts-unit", the RT3003's blended INS solution at the IMU: the rig's antenna mount is the IMU's
(``vehicle_from_gnss = vehicle_from_imu``). The fix type (:data:`OXTS_POSMODE_FIX`) is the primary receiver's
``posmode`` (NCOM position mode: 3 SPS single, 4 differential / 7 WAAS / 8 OmniSTAR dgps, 5 RTK float, 6 RTK
integer, their post-processed 13-16 alike, 9 OmniSTAR HP / 17 XP rtk-float, everything else none) when ``navstat``
is 4 (NCOM "locked": the navigation output is valid) and ``none`` otherwise. The covariance is diagonal from
``pos_accuracy`` (dataformat.txt: "accuracy (north/east in m)", the 1-sigma horizontal error): east and north
``pos_accuracy^2``, up ``(2 pos_accuracy)^2`` (GNSS vertical error is about twice the horizontal); a row whose
``pos_accuracy`` is not positive takes the fix type's default (:data:`groundmap.io.gnss.DEFAULT_SIGMA_M`). Stamps
are OXTS's, plus the rig's ``clock_offsets_ns.gnss``.
"""

from __future__ import annotations

import dataclasses
import functools
import heapq
import os
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from groundmap.atomic import atomic_write_text
from groundmap.errors import RecordingError, StampError
from groundmap.geometry import OutOfRange, Trajectory, invert
from groundmap.io.base import (
    ImuLimits,
    StampIssue,
    StampIssueKind,
    StreamSummary,
    VisNirCube,
    imu_plausibility,
    stamp_issues,
)
from groundmap.io.folder import FolderRecording
from groundmap.io.gnss import GnssTrack, default_covariance_enu_m2
from groundmap.io.images import read_image, write_image
from groundmap.rig import CameraModel, GnssMount, ImuMount, Rig, StereoRig
from groundmap.types import (
    FixType,
    FloatArray,
    ImageRef,
    ImuSeries,
    IntArray,
    Message,
    Sensor,
    StereoPair,
    ThermalFrame,
    VisNirLine,
)

__all__ = [
    "EARTH_RADIUS_M",
    "KITTI_VELO_HEIGHT_M",
    "OXTS_FIELDS",
    "OXTS_POSMODE_FIX",
    "GnssFixes",
    "KittiOdometryRecording",
    "KittiRawRecording",
    "is_kitti_odometry",
    "is_kitti_raw",
    "read_calib_file",
    "write_kitti_odometry",
    "write_kitti_raw",
]

#: The Velodyne's height above the road in KITTI's setup (Geiger et al. 2013, Fig. 3): where the vehicle frame's
#: origin goes (the calibration files say where the sensors are relative to each other, not to the road).
KITTI_VELO_HEIGHT_M = 1.73
#: The devkit's ``convertOxtsToPose`` earth radius (m).
EARTH_RADIUS_M = 6378137.0
#: The 30 values of an OXTS line, in order (devkit ``dataformat.txt``).
OXTS_FIELDS: tuple[str, ...] = (
    *("lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu"),
    *("ax", "ay", "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu"),
    *("pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode"),
)
_F = {name: k for k, name in enumerate(OXTS_FIELDS)}
#: OxTS NCOM position mode (OXTS ``posmode``) -> fix type; codes not listed are ``none`` (0 none, 1 search, 2
#: Doppler, 10 no data, 11 blanked, ...).
OXTS_POSMODE_FIX: dict[int, FixType] = {
    3: FixType.SINGLE,  # SPS
    13: FixType.SINGLE,  # SPS, post-processed
    4: FixType.DGPS,  # differential
    7: FixType.DGPS,  # WAAS
    8: FixType.DGPS,  # OmniSTAR VBS
    14: FixType.DGPS,  # differential, post-processed
    18: FixType.DGPS,  # CDGPS
    5: FixType.RTK_FLOAT,
    15: FixType.RTK_FLOAT,  # post-processed
    9: FixType.RTK_FLOAT,  # OmniSTAR HP (decimetre)
    17: FixType.RTK_FLOAT,  # OmniSTAR XP (decimetre)
    6: FixType.RTK_FIXED,  # RTK integer
    16: FixType.RTK_FIXED,  # RTK integer, post-processed
}
#: NCOM navigation status "locked": the unit's position output is valid.
OXTS_NAVSTAT_LOCKED = 4
CAMERA_PAIRS = {"gray": (0, 1), "color": (2, 3)}
_DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_(sync|extract)$")
_RAW_IMAGE_DIGITS = 10
_ODOMETRY_IMAGE_DIGITS = 6


# ---------------------------------------------------------------------- calibration files
@dataclass(frozen=True)
class CalibEntry:
    """One ``KEY: values`` line of a calibration file: its 1-based line and the text after the colon."""

    line: int
    text: str


def read_calib_file(path: Path) -> dict[str, CalibEntry]:
    """The ``KEY: values`` lines of a KITTI calibration file (``calib_time: 09-Jan-2012 13:57:47`` included, as
    text). Blank lines are skipped; a line without a colon is an error naming its line."""
    if not path.is_file():
        raise RecordingError("calibration file is missing", path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise RecordingError(f"cannot read ({err})", path) from err
    out: dict[str, CalibEntry] = {}
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise RecordingError(f"line {lineno}: expected 'KEY: values', got {line.strip()[:40]!r}", path)
        out[key.strip()] = CalibEntry(lineno, rest)
    return out


def _values(calib: dict[str, CalibEntry], key: str, sizes: Sequence[int], path: Path) -> FloatArray:
    """The numbers of ``key`` (one of ``sizes`` of them), or an error naming the file and line."""
    entry = calib.get(key)
    if entry is None:
        raise RecordingError(f"no {key} line (expected {' or '.join(map(str, sizes))} numbers)", path)
    cells = entry.text.split()
    try:
        v = np.asarray([float(c) for c in cells], dtype=np.float64)
    except ValueError:
        bad = next(c for c in cells if not _is_number(c))
        raise RecordingError(f"line {entry.line}: {key}: {bad!r} is not a number", path) from None
    if v.size not in sizes:
        raise RecordingError(
            f"line {entry.line}: {key} has {v.size} numbers, expected {' or '.join(map(str, sizes))}", path
        )
    if not np.all(np.isfinite(v)):
        raise RecordingError(f"line {entry.line}: {key}: non-finite value", path)
    return v


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _rotation(v: FloatArray) -> FloatArray:
    """A 3x3 rotation from 9 numbers (or the left 3x3 of 12), projected onto SO(3): the files print 7 significant
    digits, so their rotations are orthonormal to ~1e-7 only (groundmap's rig checks to 1e-6)."""
    R = v.reshape(3, -1)[:, :3]
    U, _, Vt = np.linalg.svd(R)
    out: FloatArray = U @ np.diag([1.0, 1.0, float(np.linalg.det(U @ Vt))]) @ Vt
    return out


def _transform(R: FloatArray, t: FloatArray) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rigid(v: FloatArray) -> FloatArray:
    """A 3x4 (12 numbers) or 4x4 (16) rigid transform, rotation projected onto SO(3)."""
    M = v.reshape(-1, 4)
    return _transform(_rotation(M[:3, :3].ravel()), M[:3, 3])


def _rigid_file(path: Path) -> FloatArray:
    """``R`` (9) and ``T`` (3) of ``calib_imu_to_velo.txt`` / ``calib_velo_to_cam.txt`` as ``to_from_from``."""
    calib = read_calib_file(path)
    return _transform(_rotation(_values(calib, "R", (9,), path)), _values(calib, "T", (3,), path))


def _translation_x(tx_m: float) -> FloatArray:
    T = np.eye(4)
    T[0, 3] = tx_m
    return T


def _lift(height_m: float) -> FloatArray:
    """``vehicle_from_sensor`` of a sensor ``height_m`` above the vehicle origin, axes shared."""
    T = np.eye(4)
    T[2, 3] = height_m
    return T


def _pinhole(P: FloatArray, size_px: tuple[int, int], name: str) -> CameraModel:
    K = np.array(P[:3, :3], dtype=np.float64)
    K[1, 0] = K[2, 0] = K[2, 1] = 0.0
    return CameraModel(size_px[0], size_px[1], K, np.zeros(0), name=name)


def _rect_offset_m(P: FloatArray) -> float:
    """The x offset of a rectified camera from rectified camera 0 in the camera's frame: ``P[0, 3] / fx``."""
    return float(P[0, 3] / P[0, 0])


def _rectified_stereo(P_left: FloatArray, P_right: FloatArray, size_px: tuple[int, int], names: str) -> StereoRig:
    left, right = names.split("/")
    right_from_left = _translation_x(_rect_offset_m(P_right) - _rect_offset_m(P_left))
    return StereoRig(_pinhole(P_left, size_px, left), _pinhole(P_right, size_px, right), right_from_left)


# ---------------------------------------------------------------------- stamps and files
def _read_lines(path: Path, what: str) -> list[str]:
    """The lines of a one-value-a-line file; trailing blank lines dropped, a blank line inside is an error."""
    if not path.is_file():
        raise RecordingError(f"{what} is missing", path)
    try:
        lines = [ln.strip() for ln in path.read_text(encoding="utf-8").splitlines()]
    except (OSError, UnicodeDecodeError) as err:
        raise RecordingError(f"cannot read ({err})", path) from err
    while lines and not lines[-1]:
        lines.pop()
    if "" in lines:
        raise RecordingError(f"line {lines.index('') + 1}: empty line (one stamp a frame)", path)
    return lines


def read_datetimes_ns(path: Path) -> IntArray:
    """A raw drive's ``timestamps.txt`` ("2011-09-26 13:02:25.964389445", one a line) as int64 ns since the Unix
    epoch, the text taken as UTC (KITTI says no zone: only differences matter)."""
    lines = _read_lines(path, "the stream's stamp file (one date and time a frame)")
    try:
        return np.asarray([ln.replace(" ", "T", 1) for ln in lines], dtype="datetime64[ns]").astype(np.int64)
    except ValueError:
        for k, ln in enumerate(lines, start=1):  # only on failure: find the line to name
            try:
                np.datetime64(ln.replace(" ", "T", 1), "ns")
            except ValueError:
                raise RecordingError(
                    f"line {k}: {ln[:40]!r} is not a date and time like '2011-09-26 13:02:25.964389445'", path
                ) from None
        raise


def read_seconds_ns(path: Path) -> IntArray:
    """An odometry sequence's ``times.txt`` (seconds, e.g. ``1.037359e-01``, one a line) as int64 ns."""
    lines = _read_lines(path, "the sequence's stamp file (seconds, one a frame)")
    try:
        s = np.asarray(lines, dtype=np.float64)
    except ValueError:
        k = next(i for i, ln in enumerate(lines) if not _is_number(ln))
        raise RecordingError(f"line {k + 1}: {lines[k][:40]!r} is not a number of seconds", path) from None
    if not np.all(np.isfinite(s)):
        raise RecordingError(f"line {int(np.flatnonzero(~np.isfinite(s))[0]) + 1}: non-finite time", path)
    return np.rint(s * 1e9).astype(np.int64)


@dataclass(frozen=True)
class _Frames:
    """One camera's frames: the stamp of frame k and its file, None where the file is missing."""

    name: str
    folder: Path
    t_ns: IntArray
    files: tuple[Path | None, ...]
    stamps_file: Path

    @property
    def label(self) -> str:
        """The camera's folder as KITTI names it: image_00 (raw: its images are in image_00/data/) or image_0."""
        return self.folder.parent.name if self.folder.name == "data" else self.folder.name

    @property
    def n_missing(self) -> int:
        return sum(f is None for f in self.files)


def _index_images(name: str, data: Path, stamps_file: Path, t_ns: IntArray, digits: int) -> _Frames:
    """Frame k is ``data/<k zero-padded to digits>.png`` (KITTI numbers frames like the lines of its stamp file).
    Images beyond the stamps are an error (the stamps do not describe them); missing ones are counted skips."""
    if not data.is_dir():
        raise RecordingError("image folder is missing", data)
    names = {e.name for e in os.scandir(data) if e.is_file() and e.name.endswith(".png")}
    n = int(t_ns.size)
    expected = [f"{k:0{digits}d}.png" for k in range(n)]
    extra = sorted(names - set(expected))
    if extra:
        raise RecordingError(
            f"{len(names)} images in {data.parent.name}/{data.name}/ but {n} stamps (first image without a stamp: "
            f"{extra[0]})",
            stamps_file,
        )
    files = tuple(data / e if e in names else None for e in expected)
    return _Frames(name, data, t_ns, files, stamps_file)


def _line_issues(stream: str, t_ns: IntArray) -> list[StampIssue]:
    """:func:`stamp_issues` numbered by line: a KITTI stamp file has one stamp a line, no header."""
    return [dataclasses.replace(i, unit="line") for i in stamp_issues(stream, t_ns)]


def _image_ref(path: Path, maps: Any = None) -> ImageRef:
    if maps is None:
        return ImageRef(path, loader=functools.partial(read_image, path))
    return ImageRef(path, loader=functools.partial(_read_rectified, path, maps))


def _read_rectified(path: Path, maps: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]) -> npt.NDArray[Any]:
    out: npt.NDArray[Any] = cv2.remap(read_image(path), maps[0], maps[1], cv2.INTER_LINEAR)
    return out


class _KittiBase:
    """What both KITTI layouts share: a stereo pair by frame index, the rig, an optional IMU and ground truth."""

    path: Path
    rig: Rig | None
    rig_source: str
    issues: list[StampIssue]
    _left: _Frames
    _right: _Frames
    _pairs: list[int]
    _maps: tuple[Any, Any] = (None, None)
    _truth: Trajectory | None = None
    _digits = _RAW_IMAGE_DIGITS  # of the image file names
    truth_source: str = ""

    def _pair_frames(self) -> list[StampIssue]:
        """Frames with both images are pairs (stamp of the left image); the rest are counted skips."""
        n = min(self._left.t_ns.size, self._right.t_ns.size)
        ok = [k for k in range(n) if self._left.files[k] is not None and self._right.files[k] is not None]
        self._pairs = ok
        issues = []
        for side in (self._left, self._right):
            if side.n_missing:
                k = next(i for i, f in enumerate(side.files) if f is None)
                issues.append(
                    StampIssue(
                        side.name,
                        StampIssueKind.SKIPPED,
                        k + 1,
                        f"{side.n_missing} of {side.t_ns.size} images of {side.label}/ are missing, "
                        f"their frames are skipped (first: {side.folder / f'{k:0{self._digits}d}.png'})",
                        side.n_missing,
                        "line",
                    )
                )
        longer = self._left if self._left.t_ns.size > n else self._right
        if longer.t_ns.size > n:
            issues.append(
                StampIssue(
                    longer.name,
                    StampIssueKind.UNPAIRED,
                    n + 1,
                    f"{longer.t_ns.size - n} of {longer.t_ns.size} {longer.name} frames have no partner and are "
                    "not used",
                    longer.t_ns.size - n,
                    "line",
                )
            )
        return issues

    def _strict(self, strict: bool, files: dict[str, Path]) -> None:
        if not strict:
            return
        errors = [i for i in self.issues if i.is_error]
        if errors:
            e = errors[0]
            more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
            raise StampError(f"{e.kind.value} stamp at line {e.index}: {e.detail}{more}", files[e.stream])

    # ------------------------------------------------------------------ Recording protocol
    @property
    def sensors(self) -> set[Sensor]:
        out = {Sensor.STEREO} if self._pairs else set()
        if self.imu() is not None:
            out.add(Sensor.IMU)
        if self.gnss() is not None:
            out.add(Sensor.GNSS)
        return out

    @property
    def n_stereo_pairs(self) -> int:
        return len(self._pairs)

    def stereo_pairs(self) -> Iterator[StereoPair]:
        off = self.rig.clock_offset_ns(Sensor.STEREO) if self.rig is not None else 0
        for i, k in enumerate(self._pairs):
            lf, rf = self._left.files[k], self._right.files[k]
            assert lf is not None and rf is not None
            yield StereoPair(
                int(self._left.t_ns[k]) + off, _image_ref(lf, self._maps[0]), _image_ref(rf, self._maps[1]), i
            )

    def left_images(self) -> Iterator[tuple[int, ImageRef]]:
        off = self.rig.clock_offset_ns(Sensor.STEREO) if self.rig is not None else 0
        for t, f in zip(self._left.t_ns, self._left.files, strict=True):
            if f is not None:
                yield int(t) + off, _image_ref(f, self._maps[0])

    def thermal_frames(self) -> Iterator[ThermalFrame]:
        return iter(())

    def visnir_lines(self) -> Iterator[VisNirLine]:
        return iter(())

    def visnir_raw(self) -> VisNirCube | None:
        return None

    def visnir_wavelengths_nm(self) -> FloatArray | None:
        return None

    def imu(self) -> ImuSeries | None:
        return None

    def odometry(self) -> Trajectory | None:
        return None

    def gnss(self) -> GnssTrack | None:
        return None

    def ground_truth(self) -> Trajectory | None:
        """``world_from_vehicle`` as the recording's ground truth has it (world: the vehicle at its first pose),
        on the common clock; None without ground truth."""
        return self._truth

    def messages(self, sensors: Iterable[Sensor] | None = None) -> Iterator[Message]:
        want = set(Sensor) if sensors is None else {Sensor(s) for s in sensors}
        its: list[Iterator[Message]] = []
        if Sensor.STEREO in want:
            its.append(self.stereo_pairs())
        if Sensor.IMU in want and (imu := self.imu()) is not None:
            its.append(iter(imu.samples()))
        if Sensor.GNSS in want and (gnss := self.gnss()) is not None:
            its.append(gnss.messages())
        return heapq.merge(*its, key=lambda m: m.t_ns)

    def _summaries(self) -> list[StreamSummary]:
        return [
            StreamSummary.of(s.name, s.label, s.t_ns, None, [i for i in self.issues if i.stream == s.name])
            for s in (self._left, self._right)
        ]

    def summary(self) -> list[StreamSummary]:
        return self._summaries()


# ---------------------------------------------------------------------- raw drives
def _drive_folder(path: Path) -> Path | None:
    """The drive folder of ``path``: itself when it looks like one (name or image_0X/data), the one drive of a
    date folder (``calib_cam_to_cam.txt`` beside one ``<date>_drive_NNNN_*``), else None."""
    if not path.is_dir():
        return None
    if _DRIVE_RE.match(path.name):
        return path
    if any((path / f"image_0{k}" / "data").is_dir() for k in range(4)) and (path / "oxts").is_dir():
        return path
    drives = _drives_of_date(path)
    return drives[0] if len(drives) == 1 else None


def _drives_of_date(path: Path) -> list[Path]:
    if not (path / "calib_cam_to_cam.txt").is_file():
        return []
    return sorted(p for p in path.iterdir() if p.is_dir() and _DRIVE_RE.match(p.name))


def is_kitti_raw(path: Path) -> bool:
    """A KITTI raw drive folder (``<date>_drive_NNNN_sync`` / ``_extract``, or a folder with ``image_0X/data/``
    and ``oxts/``), or a date folder (``calib_cam_to_cam.txt``): with one drive it opens that drive, with more
    the error lists them."""
    p = Path(path)
    return _drive_folder(p) is not None or (p / "calib_cam_to_cam.txt").is_file()


@dataclass(frozen=True, eq=False)
class GnssFixes:
    """The OXTS GNSS fixes of a raw drive: stamps (common clock), WGS84 latitude / longitude (deg), altitude (m),
    the position accuracy (m, north/east), and the receiver's ``posmode`` / ``navstat`` / ``numsats`` as the
    devkit defines them (posmode: 0 none, 1 GPS, 2 DGPS, 3 RTK float, 4 RTK integer ...)."""

    t_ns: IntArray
    lat_deg: FloatArray
    lon_deg: FloatArray
    alt_m: FloatArray
    pos_accuracy_m: FloatArray
    posmode: IntArray
    navstat: IntArray
    numsats: IntArray

    def __len__(self) -> int:
        return int(self.t_ns.size)


def oxts_gnss_track(t_ns: IntArray, values: FloatArray) -> GnssTrack:
    """(N, 30) OXTS values at ``t_ns`` -> GNSS fixes (module docstring: fix type from posmode and navstat, the
    covariance from pos_accuracy), vectorised."""
    posmode = np.rint(values[:, _F["posmode"]]).astype(np.int64)
    navstat = np.rint(values[:, _F["navstat"]]).astype(np.int64)
    fix = np.full(posmode.size, FixType.NONE.rank, np.int8)
    for code, fx in OXTS_POSMODE_FIX.items():
        fix[posmode == code] = fx.rank
    fix[navstat != OXTS_NAVSTAT_LOCKED] = FixType.NONE.rank
    acc = values[:, _F["pos_accuracy"]]
    cov = np.zeros((posmode.size, 3, 3))
    ok = np.isfinite(acc) & (acc > 0)
    cov[:, 0, 0] = cov[:, 1, 1] = acc**2
    cov[:, 2, 2] = (2.0 * acc) ** 2
    for fx in FixType:
        sel = ~ok & (fix == fx.rank)
        cov[sel] = default_covariance_enu_m2(fx)
    return GnssTrack(
        np.asarray(t_ns, np.int64),
        values[:, _F["lat"]].copy(),
        values[:, _F["lon"]].copy(),
        values[:, _F["alt"]].copy(),
        cov,
        fix,
    )


def oxts_poses(values: FloatArray) -> FloatArray:
    """The devkit's ``convertOxtsToPose``: (N, 30) OXTS values -> (N, 4, 4) ``world_from_imu``, translation the
    Mercator projection at the first fix's latitude (x east, y north, z altitude), rotation
    ``Rz(yaw) Ry(pitch) Rx(roll)``, every pose relative to the first (world = the IMU at the first fix)."""
    lat, lon, alt = values[:, _F["lat"]], values[:, _F["lon"]], values[:, _F["alt"]]
    scale = np.cos(np.radians(lat[0]))
    T = np.zeros((values.shape[0], 4, 4))
    T[:, 0, 3] = scale * np.radians(lon) * EARTH_RADIUS_M
    T[:, 1, 3] = scale * EARTH_RADIUS_M * np.log(np.tan(np.radians(90.0 + lat) / 2.0))
    T[:, 2, 3] = alt
    T[:, :3, :3] = oxts_rotations(values)
    T[:, 3, 3] = 1.0
    out: FloatArray = invert(T[0]) @ T
    return out


def oxts_rotations(values: FloatArray) -> FloatArray:
    """``earth_from_imu`` = Rz(yaw) Ry(pitch) Rx(roll) (KITTI: roll positive = left side up, pitch positive = front
    down, yaw 0 = east, counter-clockwise), (N, 3, 3)."""
    rpy = values[:, [_F["yaw"], _F["pitch"], _F["roll"]]]
    out: FloatArray = Rotation.from_euler("ZYX", rpy).as_matrix()
    return out


def _read_oxts(data: Path, n: int, stamps_file: Path) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """The (n, 30) OXTS values of frames 0..n-1 and which frames have their file (missing files: counted skips)."""
    if not data.is_dir():
        raise RecordingError("OXTS folder is missing", data)
    names = {e.name for e in os.scandir(data) if e.is_file() and e.name.endswith(".txt")}
    expected = [f"{k:0{_RAW_IMAGE_DIGITS}d}.txt" for k in range(n)]
    extra = sorted(names - set(expected))
    if extra:
        raise RecordingError(
            f"{len(names)} OXTS files in oxts/data/ but {n} stamps (first file without a stamp: {extra[0]})",
            stamps_file,
        )
    vals = np.full((n, len(OXTS_FIELDS)), np.nan)
    have = np.zeros(n, bool)
    for k, name in enumerate(expected):
        if name not in names:
            continue
        f = data / name
        try:
            lines = [ln for ln in f.read_text(encoding="utf-8").splitlines() if ln.strip()]
        except (OSError, UnicodeDecodeError) as err:
            raise RecordingError(f"cannot read ({err})", f) from err
        if len(lines) != 1:
            raise RecordingError(f"expected one line of {len(OXTS_FIELDS)} values, got {len(lines)} lines", f)
        cells = lines[0].split()
        if len(cells) != len(OXTS_FIELDS):
            raise RecordingError(
                f"line 1: expected {len(OXTS_FIELDS)} values (lat lon alt roll pitch yaw ... orimode), "
                f"got {len(cells)}",
                f,
            )
        try:
            vals[k] = [float(c) for c in cells]
        except ValueError:
            j = next(i for i, c in enumerate(cells) if not _is_number(c))
            raise RecordingError(f"line 1: value {j + 1} ({OXTS_FIELDS[j]}) {cells[j]!r} is not a number", f) from None
        if not np.all(np.isfinite(vals[k])):
            j = int(np.flatnonzero(~np.isfinite(vals[k]))[0])
            raise RecordingError(f"line 1: value {j + 1} ({OXTS_FIELDS[j]}) is not finite", f)
        have[k] = True
    return vals, have


class KittiRawRecording(_KittiBase):
    """A KITTI raw drive opened for reading (module docstring). ``cameras``: ``"gray"`` (image_00/01, default)
    or ``"color"`` (image_02/03). ``velo_height_m``: the Velodyne's height above the road, which places the
    vehicle origin. A given ``rig`` replaces the one built from the calibration files (it must describe the
    rectified pair this source hands out)."""

    def __init__(
        self,
        path: str | Path,
        rig: Rig | None = None,
        *,
        strict: bool = True,
        cameras: str = "gray",
        velo_height_m: float = KITTI_VELO_HEIGHT_M,
        imu_limits: ImuLimits | None = None,
    ) -> None:
        self.path = Path(path)
        drive = _drive_folder(self.path)
        if drive is None:
            drives = _drives_of_date(self.path)
            if drives:
                names = ", ".join(d.name for d in drives[:5]) + (", ..." if len(drives) > 5 else "")
                raise RecordingError(f"holds {len(drives)} KITTI drives ({names}): open one of them", self.path)
            raise RecordingError("is not a KITTI raw drive folder (<date>_drive_NNNN_sync or _extract)", self.path)
        if cameras not in CAMERA_PAIRS:
            raise RecordingError(f"cameras must be one of {', '.join(CAMERA_PAIRS)}, got {cameras!r}", self.path)
        self.drive = drive
        self.calib_dir = drive.parent
        m = _DRIVE_RE.match(drive.name)
        self.rectified = not (m is not None and m.group(3) == "extract")
        self.cameras = cameras
        cl, cr = CAMERA_PAIRS[cameras]
        self.calibration = self._read_calibration(cl, cr, velo_height_m)
        self.rig = rig if rig is not None else self.calibration
        # What `groundmap info` and run.json say the rig came from (as the folder and bag sources do).
        self.rig_source = (
            "given by the caller (--rig)"
            if rig is not None
            else f"KITTI calibration: {self.calib_dir / 'calib_cam_to_cam.txt'}, calib_imu_to_velo.txt, "
            f"calib_velo_to_cam.txt (image_0{cl}/image_0{cr})"
        )
        stamps: dict[str, Path] = {}
        frames = []
        for side, cam in (("left", cl), ("right", cr)):
            folder = drive / f"image_0{cam}"
            stamps[side] = folder / "timestamps.txt"
            frames.append(
                _index_images(side, folder / "data", stamps[side], read_datetimes_ns(stamps[side]), _RAW_IMAGE_DIGITS)
            )
        self._left, self._right = frames
        if not self.rectified:
            self._maps = (self._rect_maps(cl), self._rect_maps(cr))
        issues = self._pair_frames()
        for s in (self._left, self._right):
            issues += _line_issues(s.name, s.t_ns)
        # OXTS: the IMU stream, the GNSS fixes and the ground truth.
        self._imu: ImuSeries | None = None
        self._gnss: GnssFixes | None = None
        self._gnss_track: GnssTrack | None = None
        self._oxts_t_ns = np.zeros(0, np.int64)
        oxts = drive / "oxts"
        if oxts.is_dir():
            stamps["imu"] = oxts / "timestamps.txt"
            t = read_datetimes_ns(stamps["imu"])
            vals, have = _read_oxts(oxts / "data", int(t.size), stamps["imu"])
            if not have.all():
                k = int(np.flatnonzero(~have)[0])
                issues.append(
                    StampIssue(
                        "imu",
                        StampIssueKind.SKIPPED,
                        k + 1,
                        f"{int((~have).sum())} of {t.size} OXTS files are missing, their fixes are skipped (first: "
                        f"{oxts / 'data' / f'{k:0{_RAW_IMAGE_DIGITS}d}.txt'})",
                        int((~have).sum()),
                        "line",
                    )
                )
            issues += _line_issues("imu", t)
            self._oxts_t_ns = t
            t, vals = t[have], vals[have]
            if t.size:
                self._set_oxts(t, vals, stamps["imu"], imu_limits, issues)
        self.issues = issues
        self._strict(strict, stamps)

    # ------------------------------------------------------------------ calibration
    def _read_calibration(self, cl: int, cr: int, velo_height_m: float) -> Rig:
        c2c_file = self.calib_dir / "calib_cam_to_cam.txt"
        for f in (c2c_file, self.calib_dir / "calib_imu_to_velo.txt", self.calib_dir / "calib_velo_to_cam.txt"):
            if not f.is_file():
                raise RecordingError(
                    f"calibration file is missing (a KITTI raw drive keeps calib_cam_to_cam.txt, "
                    f"calib_imu_to_velo.txt and calib_velo_to_cam.txt in the date folder beside {self.drive.name})",
                    f,
                )
        c2c = read_calib_file(c2c_file)
        self._c2c, self._c2c_file = c2c, c2c_file
        velo_from_imu = _rigid_file(self.calib_dir / "calib_imu_to_velo.txt")
        cam0_from_velo = _rigid_file(self.calib_dir / "calib_velo_to_cam.txt")
        rect0_from_cam0 = _transform(_rotation(_values(c2c, "R_rect_00", (9,), c2c_file)), np.zeros(3))
        P_l = _values(c2c, f"P_rect_0{cl}", (12,), c2c_file).reshape(3, 4)
        P_r = _values(c2c, f"P_rect_0{cr}", (12,), c2c_file).reshape(3, 4)
        size = _values(c2c, f"S_rect_0{cl}", (2,), c2c_file)
        size_px = (round(size[0]), round(size[1]))
        # The vehicle: the IMU's axes, origin on the road below it (the road velo_height_m below the Velodyne).
        imu_height_m = velo_height_m + float(velo_from_imu[2, 3])
        vehicle_from_imu = _lift(imu_height_m)
        self.cam0_from_vehicle = rect0_from_cam0 @ cam0_from_velo @ velo_from_imu @ invert(vehicle_from_imu)
        left_from_rect0 = _translation_x(_rect_offset_m(P_l))
        vehicle_from_left = invert(left_from_rect0 @ self.cam0_from_vehicle)
        return Rig(
            vehicle_from_left=vehicle_from_left,
            stereo=_rectified_stereo(P_l, P_r, size_px, f"image_0{cl}/image_0{cr}"),
            imu=ImuMount(vehicle_from_imu),
            name=f"kitti-raw {self.drive.name} image_0{cl}/image_0{cr}",
            gnss=GnssMount(vehicle_from_imu),  # OXTS gives the unit's (the IMU's) position (module docstring)
        )

    def _rect_maps(self, cam: int) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """The raw -> rectified remap of camera ``cam`` (``_extract`` images): K, D, R_rect, P_rect, S_rect."""
        c2c, f = self._c2c, self._c2c_file
        K = _values(c2c, f"K_0{cam}", (9,), f).reshape(3, 3)
        D = _values(c2c, f"D_0{cam}", (4, 5, 8), f)
        R = _rotation(_values(c2c, f"R_rect_0{cam}", (9,), f))
        P = _values(c2c, f"P_rect_0{cam}", (12,), f).reshape(3, 4)
        s = _values(c2c, f"S_rect_0{cam}", (2,), f)
        m1, m2 = cv2.initUndistortRectifyMap(K, D, R, P[:3, :3], (round(s[0]), round(s[1])), cv2.CV_32FC1)
        return np.asarray(m1, np.float32), np.asarray(m2, np.float32)

    # ------------------------------------------------------------------ OXTS
    def _set_oxts(
        self, t: IntArray, vals: FloatArray, stamps_file: Path, limits: ImuLimits | None, issues: list[StampIssue]
    ) -> None:
        off = self.rig.clock_offset_ns(Sensor.IMU) if self.rig is not None else 0
        gyro = vals[:, [_F["wx"], _F["wy"], _F["wz"]]]
        accel = vals[:, [_F["ax"], _F["ay"], _F["az"]]]
        q_xyzw = Rotation.from_matrix(oxts_rotations(vals)).as_quat()
        keep, found = imu_plausibility(gyro, accel, stamps_file.parent / "data", limits=limits, unit="line")
        issues += found
        self._imu = ImuSeries(t[keep] + off, gyro[keep], accel[keep], q_xyzw[keep][:, [3, 0, 1, 2]])
        self._gnss_track = oxts_gnss_track(t, vals).shifted(
            self.rig.clock_offset_ns(Sensor.GNSS) if self.rig is not None else 0
        )
        self._gnss = GnssFixes(
            t + off,
            vals[:, _F["lat"]].copy(),
            vals[:, _F["lon"]].copy(),
            vals[:, _F["alt"]].copy(),
            vals[:, _F["pos_accuracy"]].copy(),
            *(np.rint(vals[:, _F[k]]).astype(np.int64) for k in ("posmode", "navstat", "numsats")),
        )
        order_ok = t.size < 2 or bool(np.all(np.diff(t) > 0))
        if order_ok:
            # The vehicle frame of the rig in use (a given rig's IMU mount, else the calibration files').
            mount = self.rig.imu if self.rig is not None and self.rig.imu is not None else self.calibration.imu
            imu_from_vehicle = invert(mount.vehicle_from_imu) if mount is not None else np.eye(4)
            world_from_vehicle = oxts_poses(vals) @ imu_from_vehicle
            self._truth = Trajectory(t + off, invert(world_from_vehicle[0]) @ world_from_vehicle)
            self.truth_source = "KITTI OXTS poses (devkit convertOxtsToPose)"

    def imu(self) -> ImuSeries | None:
        return self._imu

    def oxts_fixes(self) -> GnssFixes | None:
        """The OXTS GNSS fields as the files hold them (None without oxts/)."""
        return self._gnss

    def gnss(self) -> GnssTrack | None:
        """The OXTS fixes as GNSS fixes in stamp order (module docstring: fix types, covariance); None without
        oxts/."""
        t = self._gnss_track
        return t.sorted() if t is not None and len(t) else None

    def summary(self) -> list[StreamSummary]:
        out = self._summaries()
        if self._oxts_t_ns.size:
            out.append(
                StreamSummary.of("imu", "oxts", self._oxts_t_ns, None, [i for i in self.issues if i.stream == "imu"])
            )
        if (g := self.gnss()) is not None:  # the same OXTS rows: their stamp problems are said under imu
            out.append(StreamSummary.of("gnss", "oxts", g.t_ns, None, []))
        return out


# ---------------------------------------------------------------------- odometry sequences
def is_kitti_odometry(path: Path) -> bool:
    """A KITTI odometry sequence folder (``image_0/`` or ``image_2/`` beside ``times.txt`` or ``calib.txt``)."""
    p = Path(path)
    return (
        p.is_dir()
        and ((p / "image_0").is_dir() or (p / "image_2").is_dir())
        and ((p / "times.txt").is_file() or (p / "calib.txt").is_file())
    )


class KittiOdometryRecording(_KittiBase):
    """A KITTI odometry sequence (``sequences/NN``) opened for reading; ``poses/NN.txt`` two levels up, when
    present, is its ground truth. ``cameras``: ``"gray"`` (image_0/1) or ``"color"`` (image_2/3)."""

    _digits = _ODOMETRY_IMAGE_DIGITS

    def __init__(
        self,
        path: str | Path,
        rig: Rig | None = None,
        *,
        strict: bool = True,
        cameras: str = "gray",
        velo_height_m: float = KITTI_VELO_HEIGHT_M,
    ) -> None:
        self.path = Path(path)
        if not is_kitti_odometry(self.path):
            raise RecordingError("is not a KITTI odometry sequence folder (image_0/, times.txt, calib.txt)", self.path)
        if cameras not in CAMERA_PAIRS:
            raise RecordingError(f"cameras must be one of {', '.join(CAMERA_PAIRS)}, got {cameras!r}", self.path)
        self.cameras = cameras
        cl, cr = CAMERA_PAIRS[cameras]
        times = self.path / "times.txt"
        t = read_seconds_ns(times)
        frames = [
            _index_images(side, self.path / f"image_{cam}", times, t, _ODOMETRY_IMAGE_DIGITS)
            for side, cam in (("left", cl), ("right", cr))
        ]
        self._left, self._right = frames
        self.calibration = self._read_calibration(cl, cr, velo_height_m)
        self.rig = rig if rig is not None else self.calibration
        self.rig_source = (
            "given by the caller (--rig)"
            if rig is not None
            else f"KITTI calibration: {self.path / 'calib.txt'} (P{cl}, P{cr}, Tr)"
        )
        issues = self._pair_frames()
        issues += _line_issues("left", t)
        self.issues = issues
        self._strict(strict, {"left": times, "right": times})
        self.poses_file = self.path.parent.parent / "poses" / f"{self.path.name}.txt"
        if self.poses_file.is_file():
            self._truth = self._read_poses(t)
            self.truth_source = f"KITTI odometry poses ({self.poses_file.name})"

    def _read_calibration(self, cl: int, cr: int, velo_height_m: float) -> Rig:
        f = self.path / "calib.txt"
        if not f.is_file():
            raise RecordingError("calibration file is missing (a KITTI odometry sequence keeps P0..P3 and Tr here)", f)
        calib = read_calib_file(f)
        P_l = _values(calib, f"P{cl}", (12,), f).reshape(3, 4)
        P_r = _values(calib, f"P{cr}", (12,), f).reshape(3, 4)
        tr_key = "Tr" if "Tr" in calib or "Tr_velo_to_cam" not in calib else "Tr_velo_to_cam"
        rect0_from_velo = _rigid(_values(calib, tr_key, (12, 16), f))
        size_px = self._image_size()
        vehicle_from_velo = _lift(velo_height_m)
        self.cam0_from_vehicle = rect0_from_velo @ invert(vehicle_from_velo)
        vehicle_from_left = invert(_translation_x(_rect_offset_m(P_l)) @ self.cam0_from_vehicle)
        return Rig(
            vehicle_from_left=vehicle_from_left,
            stereo=_rectified_stereo(P_l, P_r, size_px, f"image_{cl}/image_{cr}"),
            name=f"kitti-odometry {self.path.name} image_{cl}/image_{cr}",
        )

    def _image_size(self) -> tuple[int, int]:
        """(width, height) of the first left image (calib.txt does not say it)."""
        first = next((p for p in self._left.files if p is not None), None)
        if first is None:
            raise RecordingError("no images (frame k is NNNNNN.png, one a line of times.txt)", self._left.folder)
        img = read_image(first)
        return int(img.shape[1]), int(img.shape[0])

    def _read_poses(self, t: IntArray) -> Trajectory:
        """poses/NN.txt: rectified camera 0 at frame k in camera 0 at frame 0 (3x4 row-major a line) ->
        ``world_from_vehicle`` (world: the vehicle at frame 0)."""
        f = self.poses_file
        lines = _read_lines(f, "the ground truth file")
        if len(lines) != t.size:
            raise RecordingError(f"{len(lines)} poses but {t.size} lines in times.txt", f)
        P = np.zeros((len(lines), 4, 4))
        for k, ln in enumerate(lines):
            cells = ln.split()
            if len(cells) != 12:
                raise RecordingError(f"line {k + 1}: expected 12 numbers (3x4 pose), got {len(cells)}", f)
            try:
                P[k, :3] = np.asarray([float(c) for c in cells]).reshape(3, 4)
            except ValueError:
                bad = next(c for c in cells if not _is_number(c))
                raise RecordingError(f"line {k + 1}: {bad!r} is not a number", f) from None
        if not np.all(np.isfinite(P)):
            raise RecordingError(f"line {int(np.flatnonzero(~np.isfinite(P).all(axis=(1, 2)))[0]) + 1}: non-finite", f)
        U, _, Vt = np.linalg.svd(P[:, :3, :3])
        P[:, :3, :3] = U @ Vt  # 7 significant digits in the file: back onto SO(3)
        P[:, 3, 3] = 1.0
        world_from_vehicle = P @ self.cam0_from_vehicle
        off = self.rig.clock_offset_ns(Sensor.STEREO) if self.rig is not None else 0
        return Trajectory(t + off, invert(world_from_vehicle[0]) @ world_from_vehicle)


# ---------------------------------------------------------------------- writers (tests, conversions)
def _datetime_text(t_ns: int) -> str:
    s, frac = divmod(int(t_ns), 1_000_000_000)
    return f"{datetime.fromtimestamp(s, UTC):%Y-%m-%d %H:%M:%S}.{frac:09d}"


def _calib_text(entries: dict[str, Any], calib_time: str = "09-Jan-2012 13:57:47", digits: int = 12) -> str:
    """``KEY: values`` lines as the devkit prints them (``%e``; ``digits`` after the point, KITTI's own files 6),
    ``calib_time`` first and, like the distributed files, a trailing space after the numbers."""
    rows = [f"calib_time: {calib_time}"]
    for key, value in entries.items():
        v = np.asarray(value, dtype=np.float64).ravel()
        rows.append(f"{key}: " + " ".join(f"{x:.{digits}e}" for x in v) + " ")
    return "\n".join(rows) + "\n"


@dataclass(frozen=True)
class _Source:
    """What the writers take from a simulated (or any folder) recording: pairs, IMU and truth on one clock."""

    rig: Rig
    pairs: list[StereoPair]
    imu: ImuSeries
    truth: Trajectory


def _source(recording: Path) -> _Source:
    rec = FolderRecording(recording)
    if rec.rig is None or rec.rig.stereo is None or rec.rig.imu is None:
        raise RecordingError("the KITTI writers need a rig.yaml with stereo and imu", recording)
    imu = rec.imu()
    if imu is None:
        raise RecordingError("the KITTI writers need an IMU stream (imu0/)", recording)
    poses = recording / "truth" / "poses.csv"
    if not poses.is_file():
        raise RecordingError("the KITTI writers need the simulator's truth/poses.csv", recording)
    rows = np.loadtxt(poses, delimiter=",", skiprows=1, dtype=str, ndmin=2)
    v = rows[:, 1:].astype(np.float64)
    q_wxyz = np.concatenate([v[:, 6:7], v[:, 3:6]], axis=1)
    T = np.tile(np.eye(4), (v.shape[0], 1, 1))
    T[:, :3, :3] = Rotation.from_quat(q_wxyz[:, [1, 2, 3, 0]]).as_matrix()
    T[:, :3, 3] = v[:, 0:3]
    return _Source(rec.rig, list(rec.stereo_pairs()), imu, Trajectory(rows[:, 0].astype(np.int64), T))


def _rectification(stereo: StereoRig) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, Any, Any]:
    """R1, R2, P1, P2 and the remaps of cv2.stereoRectify as groundmap's stereo stage computes them
    (``StereoRectification.from_rig``: CALIB_ZERO_DISPARITY, alpha 0)."""
    L, R = stereo.left, stereo.right
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        L.K, L.dist, R.K, R.dist, L.size_px, stereo.right_from_left[:3, :3], stereo.right_from_left[:3, 3],
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0,
    )  # fmt: skip
    m1 = cv2.initUndistortRectifyMap(L.K, L.dist, R1, P1, L.size_px, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(R.K, R.dist, R2, P2, R.size_px, cv2.CV_32FC1)
    f64 = np.float64
    return np.asarray(R1, f64), np.asarray(R2, f64), np.asarray(P1, f64), np.asarray(P2, f64), m1, m2


def _grey(img: npt.NDArray[Any]) -> npt.NDArray[Any]:
    return img if img.ndim == 2 else np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))


def _dist5(d: FloatArray) -> FloatArray:
    out = np.zeros(5)
    out[: min(5, d.size)] = d[:5]
    return out


def write_kitti_raw(
    recording: str | Path,
    out_root: str | Path,
    *,
    date: str = "2011_09_26",
    drive: int = 1,
    kind: str = "sync",
    lat0_deg: float = 49.011,
    lon0_deg: float = 8.4228,
    alt0_m: float = 112.0,
    digits: int = 12,
) -> Path:
    """Write a folder recording with truth (``groundmap simulate``) as a KITTI raw drive
    ``out_root/<date>/<date>_drive_<drive>_<kind>``: its three calibration files, image_00..03 (grey 00/01 and
    colour 02/03 both from the recording's stereo pair) and oxts/. ``kind`` "sync": images rectified as
    groundmap's stereo stage would, OXTS at the IMU sample nearest each image; "extract": raw images, OXTS at
    every IMU sample. The OXTS unit is the recording's IMU; its fixes and angles are the truth's (the IMU frame
    put into ENU with the terrain's x east), its rates and accelerations the recording's IMU samples. The
    Velodyne sits :data:`KITTI_VELO_HEIGHT_M` above the vehicle origin, axes the vehicle's. Stamps are the
    recording's common clock. Returns the drive folder."""
    if kind not in ("sync", "extract"):
        raise RecordingError(f"kind must be sync or extract, got {kind!r}")
    src = _source(Path(recording))
    stereo, imu_mount = src.rig.stereo, src.rig.imu
    assert stereo is not None and imu_mount is not None
    root = Path(out_root) / date
    drive_dir = root / f"{date}_drive_{drive:04d}_{kind}"
    drive_dir.mkdir(parents=True, exist_ok=False)
    R1, R2, P1, P2, m1, m2 = _rectification(stereo)
    vehicle_from_velo = _lift(KITTI_VELO_HEIGHT_M)
    cam0_from_velo = src.rig.left_from_vehicle @ vehicle_from_velo
    velo_from_imu = invert(vehicle_from_velo) @ imu_mount.vehicle_from_imu
    size = stereo.left.size_px
    cams: dict[str, Any] = {"corner_dist": [9.95e-2]}
    for k in range(4):
        cam = stereo.left if k % 2 == 0 else stereo.right
        T_k = np.eye(4) if k % 2 == 0 else stereo.right_from_left
        cams.update(
            {
                f"S_0{k}": size,
                f"K_0{k}": cam.K,
                f"D_0{k}": _dist5(cam.dist),
                f"R_0{k}": T_k[:3, :3],
                f"T_0{k}": T_k[:3, 3],
                f"S_rect_0{k}": size,
                f"R_rect_0{k}": R1 if k % 2 == 0 else R2,
                f"P_rect_0{k}": P1 if k % 2 == 0 else P2,
            }
        )
    atomic_write_text(root / "calib_cam_to_cam.txt", _calib_text(cams, digits=digits))
    atomic_write_text(
        root / "calib_imu_to_velo.txt",
        _calib_text({"R": velo_from_imu[:3, :3], "T": velo_from_imu[:3, 3]}, "25-May-2012 16:47:16", digits),
    )
    atomic_write_text(
        root / "calib_velo_to_cam.txt",
        _calib_text(
            {"R": cam0_from_velo[:3, :3], "T": cam0_from_velo[:3, 3], "delta_f": [0, 0], "delta_c": [0, 0]},
            "15-Mar-2012 11:37:16",
            digits,
        ),
    )
    stamps = [_datetime_text(p.t_ns) for p in src.pairs]
    for k in range(4):
        folder = drive_dir / f"image_0{k}"
        (folder / "data").mkdir(parents=True)
        atomic_write_text(folder / "timestamps.txt", "\n".join(stamps) + "\n")
    for i, p in enumerate(src.pairs):
        left, right = p.left.load(), p.right.load()
        if kind == "sync":
            left = cv2.remap(left, m1[0], m1[1], cv2.INTER_LINEAR)
            right = cv2.remap(right, m2[0], m2[1], cv2.INTER_LINEAR)
        name = f"{i:0{_RAW_IMAGE_DIGITS}d}.png"
        for k, img in enumerate((_grey(left), _grey(right), left, right)):
            write_image(drive_dir / f"image_0{k}" / "data" / name, img)
    # OXTS: IMU samples (nearest each image for sync), fixes and angles from the truth at their stamps.
    t_imu = src.imu.t_ns
    if kind == "sync":
        t_img = np.asarray([p.t_ns for p in src.pairs], np.int64)
        j = np.clip(np.searchsorted(t_imu, t_img), 1, t_imu.size - 1)
        sel = np.where(np.abs(t_imu[j - 1] - t_img) <= np.abs(t_imu[j] - t_img), j - 1, j)
    else:
        sel = np.arange(t_imu.size)
    t = t_imu[sel]
    inside = (t >= src.truth.t_ns[0]) & (t <= src.truth.t_ns[-1])
    sel, t = sel[inside], t[inside]
    world_from_imu = src.truth.interpolate(t) @ imu_mount.vehicle_from_imu
    write_oxts(
        drive_dir / "oxts",
        t,
        world_from_imu,
        src.imu.gyro_radps[sel],
        src.imu.accel_mps2[sel],
        lat0_deg=lat0_deg,
        lon0_deg=lon0_deg,
        alt0_m=alt0_m,
    )
    return drive_dir


def write_oxts(
    folder: Path,
    t_ns: IntArray,
    world_from_imu: FloatArray,
    gyro_radps: FloatArray,
    accel_mps2: FloatArray,
    *,
    lat0_deg: float,
    lon0_deg: float,
    alt0_m: float,
) -> None:
    """OXTS files of poses ``world_from_imu`` (world x east, y north, z up) whose first fix is at
    (lat0, lon0, alt0): the inverse of the devkit's Mercator projection at lat0."""
    scale = np.cos(np.radians(lat0_deg))
    er = EARTH_RADIUS_M
    p = world_from_imu[:, :3, 3]
    mx = scale * np.radians(lon0_deg) * er + (p[:, 0] - p[0, 0])
    my = scale * er * np.log(np.tan(np.radians(90.0 + lat0_deg) / 2.0)) + (p[:, 1] - p[0, 1])
    lon = np.degrees(mx / (scale * er))
    lat = np.degrees(2.0 * np.arctan(np.exp(my / (scale * er)))) - 90.0
    alt = alt0_m + (p[:, 2] - p[0, 2])
    ypr = Rotation.from_matrix(world_from_imu[:, :3, :3]).as_euler("ZYX")
    dt = np.gradient(t_ns.astype(np.float64) * 1e-9) if t_ns.size > 1 else np.ones(1)
    v_world = np.gradient(p, axis=0) / dt[:, None] if t_ns.size > 1 else np.zeros((1, 3))
    # The devkit's f/l/u axes: the IMU's heading, levelled (parallel and perpendicular to the earth surface).
    level_from_world = Rotation.from_euler("Z", -ypr[:, 0:1]).as_matrix()
    level_from_imu = level_from_world @ world_from_imu[:, :3, :3]
    v_level = np.einsum("nij,nj->ni", level_from_world, v_world)
    a_level = np.einsum("nij,nj->ni", level_from_imu, accel_mps2)
    w_level = np.einsum("nij,nj->ni", level_from_imu, gyro_radps)
    n = t_ns.size
    cols = np.column_stack(
        [lat, lon, alt, ypr[:, 2], ypr[:, 1], ypr[:, 0], v_world[:, 1], v_world[:, 0], v_level, accel_mps2, a_level,
         gyro_radps, w_level, np.full(n, 0.02), np.full(n, 0.01)]
    )  # fmt: skip
    (folder / "data").mkdir(parents=True)
    for k in range(n):
        # KITTI prints most values with 14 significant digits, the flags as integers.
        text = " ".join(f"{x:.15g}" for x in cols[k]) + " 4 10 4 4 4\n"
        atomic_write_text(folder / "data" / f"{k:0{_RAW_IMAGE_DIGITS}d}.txt", text)
    atomic_write_text(folder / "timestamps.txt", "\n".join(_datetime_text(int(t)) for t in t_ns) + "\n")


def write_kitti_odometry(recording: str | Path, out_root: str | Path, *, sequence: int = 0, digits: int = 12) -> Path:
    """Write a folder recording with truth as a KITTI odometry sequence ``out_root/sequences/NN`` (rectified
    image_0..3, calib.txt, times.txt from the first pair) and its ground truth ``out_root/poses/NN.txt``
    (rectified camera 0 in camera 0 at frame 0). The Velodyne sits :data:`KITTI_VELO_HEIGHT_M` above the
    vehicle origin. Returns the sequence folder."""
    src = _source(Path(recording))
    stereo = src.rig.stereo
    assert stereo is not None
    seq = Path(out_root) / "sequences" / f"{sequence:02d}"
    seq.mkdir(parents=True, exist_ok=False)
    R1, _, P1, P2, m1, m2 = _rectification(stereo)
    rect0_from_vehicle = _transform(R1, np.zeros(3)) @ src.rig.left_from_vehicle
    rect0_from_velo = rect0_from_vehicle @ _lift(KITTI_VELO_HEIGHT_M)
    lines = [f"P{k}: " + " ".join(f"{x:.{digits}e}" for x in (P1 if k % 2 == 0 else P2).ravel()) for k in range(4)]
    lines.append("Tr: " + " ".join(f"{x:.{digits}e}" for x in rect0_from_velo[:3].ravel()))
    atomic_write_text(seq / "calib.txt", "\n".join(lines) + "\n")
    t = np.asarray([p.t_ns for p in src.pairs], np.int64)
    atomic_write_text(seq / "times.txt", "\n".join(f"{(x - t[0]) * 1e-9:e}" for x in t) + "\n")
    for k in range(4):
        (seq / f"image_{k}").mkdir()
    for i, p in enumerate(src.pairs):
        left = cv2.remap(p.left.load(), m1[0], m1[1], cv2.INTER_LINEAR)
        right = cv2.remap(p.right.load(), m2[0], m2[1], cv2.INTER_LINEAR)
        name = f"{i:0{_ODOMETRY_IMAGE_DIGITS}d}.png"
        for k, img in enumerate((_grey(left), _grey(right), left, right)):
            write_image(seq / f"image_{k}" / name, img)
    world_from_cam = src.truth.interpolate(t, OutOfRange.CLAMP) @ invert(rect0_from_vehicle)
    poses = invert(world_from_cam[0]) @ world_from_cam
    (Path(out_root) / "poses").mkdir(exist_ok=True)
    atomic_write_text(
        Path(out_root) / "poses" / f"{sequence:02d}.txt",
        "\n".join(" ".join(f"{x:e}" for x in P[:3].ravel()) for P in poses) + "\n",
    )
    return seq
