"""What every recording source shares: the :class:`Recording` protocol, stamp issues, stream summaries, the
stereo pairing and the constants the sources agree on.

Time base: every ``t_ns`` a source hands out is int64 nanoseconds on the common clock (the sensor's own stamp
plus ``rig.clock_offsets_ns[sensor]``); the files and bags themselves hold each sensor's own clock
(:func:`sensor_clock_ns` goes back).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from groundmap.errors import ConfigError, RecordingError
from groundmap.geometry import Trajectory, transform_from_pose
from groundmap.io.gnss import GnssTrack
from groundmap.rig import Rig
from groundmap.sync import nearest
from groundmap.types import (
    FloatArray,
    ImageRef,
    ImuSeries,
    IntArray,
    Message,
    PoseSample,
    Sensor,
    StereoPair,
    ThermalFrame,
    VisNirLine,
)

DEFAULT_STEREO_TOLERANCE_NS = 5_000_000  # left and right images within 5 ms of each other form a pair
VISNIR_REFLECTANCE_SCALE = 10000.0  # integer VIS-NIR values (folder cube, bag mono16 lines) = reflectance x this


class StampIssueKind(StrEnum):
    NON_MONOTONIC = "non-monotonic"  # a stamp earlier than the one before it: an error
    DUPLICATE = "duplicate"  # the same stamp twice: an error
    GAP = "gap"  # a step much longer than the stream's period: a warning (dropped data)
    UNPAIRED = "unpaired"  # a stereo image without its partner: a warning
    SKIPPED = "skipped"  # a message the source cannot use (bag: unknown encoding, bad size): a warning
    OUTLIER = "outlier"  # a sample beyond the sensor's physical range, rejected: a warning
    UNLISTED = "unlisted"  # files in a stream folder that its data.csv does not list (never read): a warning
    RATE = "rate"  # the measured rate is far from the nominal one: a warning


@dataclass(frozen=True)
class StampIssue:
    """One problem of a stream, at ``index``: 1-based, counted in ``unit`` -- ``row`` (the stream's N-th stamp,
    as computed), ``line`` (the line of data.csv, as an editor numbers it: the folder reader converts rows to
    lines) or ``message`` (the topic's N-th message in a bag); 0 when the issue is about the whole stream.
    ``count`` is how many rows the issue stands for (one issue for all the unpaired images of a stream)."""

    stream: str
    kind: StampIssueKind
    index: int
    detail: str
    count: int = 1
    unit: str = "row"

    @property
    def is_error(self) -> bool:
        return self.kind in (StampIssueKind.NON_MONOTONIC, StampIssueKind.DUPLICATE)

    def __str__(self) -> str:
        where = f" at {self.unit} {self.index}" if self.index > 0 else ""
        return f"{self.stream}: {self.kind.value}{where}: {self.detail}"


def stamp_issues(stream: str, t_ns: npt.NDArray[np.int64], gap_factor: float = 2.5) -> list[StampIssue]:
    """Non-monotonic and duplicated stamps (errors) and gaps longer than ``gap_factor`` periods (warnings), at the
    1-based row of the stamp at fault (the later of the two)."""
    issues: list[StampIssue] = []
    if t_ns.size < 2:
        return issues
    dt = np.diff(t_ns)
    for i in np.flatnonzero(dt < 0)[:20]:
        issues.append(
            StampIssue(stream, StampIssueKind.NON_MONOTONIC, int(i + 2), f"{t_ns[i + 1]} ns comes after {t_ns[i]} ns")
        )
    for i in np.flatnonzero(dt == 0)[:20]:
        issues.append(StampIssue(stream, StampIssueKind.DUPLICATE, int(i + 2), f"stamp {t_ns[i]} ns repeated"))
    pos = dt[dt > 0]
    if pos.size:
        period = float(np.median(pos))
        for i in np.flatnonzero(dt > gap_factor * period)[:20]:
            issues.append(
                StampIssue(
                    stream,
                    StampIssueKind.GAP,
                    int(i + 2),
                    f"{dt[i] * 1e-9:.3f} s step ({dt[i] / period:.1f} periods) after {t_ns[i]} ns",
                )
            )
    return issues


def pair_stereo(
    t_left_ns: IntArray, t_right_ns: IntArray, tolerance_ns: int
) -> tuple[list[tuple[int, int]], list[StampIssue]]:
    """(left row, right row) pairs: each left image with the nearest right image within ``tolerance_ns``
    (:func:`groundmap.sync.nearest`), and the pairing coverage: one ``unpaired`` warning, with the count, for the
    left images without a right image and one for the right images no left image took (lost data otherwise)."""
    if t_left_ns.size == 0 or t_right_ns.size == 0:
        best, ok = np.zeros(t_left_ns.size, np.int64), np.zeros(t_left_ns.size, bool)
    else:
        best, ok = nearest(t_left_ns, t_right_ns, tolerance_ns)
    tol_ms = f"{tolerance_ns * 1e-6:.1f} ms"
    used = np.zeros(t_right_ns.size, bool)
    used[best[ok]] = True
    issues = []
    for side, other, t_side, t_other, lonely in (
        ("left", "right", t_left_ns, t_right_ns, np.flatnonzero(~ok)),
        ("right", "left", t_right_ns, t_left_ns, np.flatnonzero(~used)),
    ):
        if lonely.size and t_other.size:
            i = int(lonely[0])
            issues.append(
                StampIssue(
                    side,
                    StampIssueKind.UNPAIRED,
                    i + 1,
                    f"{lonely.size} of {t_side.size} {side} images have no {other} image within {tol_ms} and are "
                    f"not used (first: {t_side[i]} ns)",
                    int(lonely.size),
                )
            )
    return [(int(i), int(best[i])) for i in np.flatnonzero(ok)], issues


def rate_issues(stream: str, t_ns: IntArray, nominal_rate_hz: float | None, tolerance: float = 0.2) -> list[StampIssue]:
    """A ``rate`` warning when the measured rate (intervals / span) is more than ``tolerance`` off the nominal one:
    dropped frames, a wrong clock unit, or a sensor.yaml that describes another setup."""
    if not nominal_rate_hz or t_ns.size < 3 or t_ns[-1] <= t_ns[0]:
        return []
    rate = (t_ns.size - 1) / ((t_ns[-1] - t_ns[0]) * 1e-9)
    if abs(rate / nominal_rate_hz - 1.0) <= tolerance:
        return []
    return [
        StampIssue(
            stream,
            StampIssueKind.RATE,
            0,
            f"measured rate {rate:.3g} Hz is {rate / nominal_rate_hz:.2f}x the nominal {nominal_rate_hz:g} Hz",
        )
    ]


# ---------------------------------------------------------------------- IMU plausibility
#: The median specific force of a ground vehicle's IMU is gravity's 9.81 m/s^2 give or take its vibration; far
#: outside this range the accelerometer is in g (1.0), in another unit, or its columns are not the accelerometer.
GRAVITY_RANGE_MPS2 = (5.0, 20.0)
STANDARD_GRAVITY_MPS2 = 9.80665
#: Above this share of samples beyond the sensor range, the samples are not outliers: the unit is wrong.
MAX_OUTLIER_FRACTION = 0.1


@dataclass(frozen=True)
class ImuLimits:
    """The IMU's measurement range, per axis: a sample beyond it cannot have been measured (a spike, a corrupt
    row, a 1e30 placeholder) and is rejected as an outlier. Defaults: a common MEMS IMU's widest range, 16 g and
    2000 deg/s; set them to the datasheet's when the IMU is configured narrower."""

    accel_mps2: float = 16.0 * STANDARD_GRAVITY_MPS2
    gyro_radps: float = math.radians(2000.0)

    def __post_init__(self) -> None:
        if not (self.accel_mps2 > GRAVITY_RANGE_MPS2[1] and self.gyro_radps > 0):
            raise ConfigError(
                f"IMU range must exceed gravity and be positive: accel {self.accel_mps2} m/s^2, gyro "
                f"{self.gyro_radps} rad/s"
            )


def imu_plausibility(
    gyro_radps: FloatArray,
    accel_mps2: FloatArray,
    where: str | Path,
    *,
    stream: str = "imu",
    limits: ImuLimits | None = None,
    numbers: IntArray | None = None,
    unit: str = "row",
    prefix: str = "",
) -> tuple[npt.NDArray[np.bool_], list[StampIssue]]:
    """Which IMU samples are plausible, and the issue counting the rest; every IMU reader calls this.

    - a sample with any axis beyond ``limits`` is rejected as an outlier (one ``outlier`` warning with the count);
      when more than :data:`MAX_OUTLIER_FRACTION` of them are, the unit is wrong: :class:`RecordingError`;
    - the median magnitude of the kept accelerations must be gravity's, within :data:`GRAVITY_RANGE_MPS2`
      (accelerations in g, or gyro and accel columns swapped): :class:`RecordingError`.

    ``where`` (and ``prefix``, e.g. the topic) name the source in errors. Samples are named by ``numbers[k]``
    counted in ``unit`` (a folder: data.csv lines; a bag: message numbers), else by their 1-based row."""
    lim = limits or ImuLimits()
    g, a = np.asarray(gyro_radps, np.float64), np.asarray(accel_mps2, np.float64)
    n = a.shape[0]
    with np.errstate(invalid="ignore"):
        bad = (np.abs(a) > lim.accel_mps2).any(axis=1) | (np.abs(g) > lim.gyro_radps).any(axis=1)
    named = np.arange(1, n + 1) if numbers is None else np.asarray(numbers)
    issues: list[StampIssue] = []
    n_bad = int(bad.sum())
    limit_text = (
        f"beyond the sensor range (|accel| > {lim.accel_mps2:.4g} m/s^2 or |gyro| > {lim.gyro_radps:.4g} rad/s "
        "on an axis)"
    )
    if n_bad:
        k = int(np.flatnonzero(bad)[0])
        if n_bad > MAX_OUTLIER_FRACTION * n:
            raise RecordingError(
                f"{prefix}{n_bad} of {n} IMU samples are {limit_text}, first at {unit} {int(named[k])}: too many "
                "for outliers; check the units (gyro rad/s, accel m/s^2) and the column order",
                where,
            )
        issues.append(
            StampIssue(
                stream,
                StampIssueKind.OUTLIER,
                int(named[k]),
                f"{prefix}{n_bad} of {n} IMU sample(s) {limit_text} rejected as outliers",
                n_bad,
                unit,
            )
        )
    keep: npt.NDArray[np.bool_] = np.logical_not(bad)
    if keep.any():
        med = float(np.median(np.linalg.norm(a[keep], axis=1)))
        lo, hi = GRAVITY_RANGE_MPS2
        if not lo <= med <= hi:
            hint = " (the accelerometer looks like it is in g: groundmap needs m/s^2)" if 0.5 <= med <= 2.0 else ""
            raise RecordingError(
                f"{prefix}IMU accelerations have a median magnitude of {med:.3g} m/s^2 over {int(keep.sum())} samples, "
                f"where gravity alone gives 9.81{hint}; check the unit and the column order (t_ns, gyro xyz, "
                "accel xyz)",
                where,
            )
    return keep, issues


@dataclass
class StreamSummary:
    name: str
    sensor: str
    count: int
    start_ns: int | None
    end_ns: int | None
    rate_hz: float | None
    nominal_rate_hz: float | None
    issues: list[StampIssue] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) * 1e-9

    @classmethod
    def of(
        cls, name: str, sensor: str, t_ns: IntArray, nominal_rate_hz: float | None, issues: list[StampIssue]
    ) -> StreamSummary:
        """The summary of one stream from its stamps (rate = intervals / span)."""
        t = t_ns
        rate = (t.size - 1) / ((t[-1] - t[0]) * 1e-9) if t.size > 1 and t[-1] > t[0] else None
        return cls(
            name,
            sensor,
            int(t.size),
            int(t[0]) if t.size else None,
            int(t[-1]) if t.size else None,
            rate,
            nominal_rate_hz,
            issues,
        )


@dataclass(frozen=True, eq=False)
class VisNirCube:
    """A whole VIS-NIR stream as stored: ``t_ns`` (L,) on the common clock, ``values`` (L, pixels, bands) as the
    source holds them (a folder: the ENVI cube's integers, memory-mapped; a bag: float32 fractions), with
    reflectance = ``values / scale``, and the band centres (nm) when the source knows them."""

    t_ns: IntArray
    values: npt.NDArray[Any]
    scale: float
    wavelengths_nm: FloatArray | None


class Recording(Protocol):
    """The reader interface every source implements (``FolderRecording``, ``BagRecording``, ...).

    Every message carries ``t_ns`` on the common clock (sensor stamp + the rig's clock offset).
    """

    path: Path
    rig: Rig | None
    issues: list[StampIssue]

    @property
    def sensors(self) -> set[Sensor]: ...

    @property
    def n_stereo_pairs(self) -> int:
        """How many stereo pairs ``stereo_pairs()`` will yield (left and right matched by stamp)."""
        ...

    def stereo_pairs(self) -> Iterator[StereoPair]: ...

    def left_images(self) -> Iterator[tuple[int, ImageRef]]:
        """Every left image, paired or not, as (t_ns, image) in stream order (calibration views)."""
        ...

    def thermal_frames(self) -> Iterator[ThermalFrame]: ...

    def visnir_lines(self) -> Iterator[VisNirLine]: ...

    def visnir_raw(self) -> VisNirCube | None:
        """The VIS-NIR stream in one piece, values as stored (None without a VIS-NIR stream)."""
        ...

    def visnir_wavelengths_nm(self) -> FloatArray | None: ...

    def imu(self) -> ImuSeries | None: ...

    def odometry(self) -> Trajectory | None: ...

    def gnss(self) -> GnssTrack | None:
        """The GNSS fixes in stamp order on the common clock (None without a GNSS stream); ``messages()`` gives
        the same fixes as :class:`groundmap.types.GnssFix`."""
        ...

    def messages(self, sensors: Iterable[Sensor] | None = None) -> Iterator[Message]: ...

    def summary(self) -> list[StreamSummary]: ...


def sensor_clock_ns(recording: Recording, sensor: Sensor, t_ns: int) -> int:
    """A common-clock stamp of ``recording`` back on the sensor's own clock (what files and bags store)."""
    rig = recording.rig
    return int(t_ns) - (rig.clock_offset_ns(sensor) if rig is not None else 0)


def nominal_rates(recording: Recording) -> dict[str, float]:
    """Stream name -> nominal rate (Hz) as the source states it (folder: sensor.yaml; bag: /groundmap/meta)."""
    return {s.name: float(s.nominal_rate_hz) for s in recording.summary() if s.nominal_rate_hz}


def odometry_trajectory(t_ns: IntArray, rows: FloatArray, what: str, path: Path) -> Trajectory:
    """External odometry rows (N, 7: position, quaternion wxyz) at ``t_ns`` (common clock) as a trajectory
    sorted by stamp (stable); :class:`RecordingError` naming ``what`` and ``path`` when the poses are unusable."""
    order = np.argsort(t_ns, kind="stable")
    try:
        return Trajectory(t_ns[order], transform_from_pose(rows[order, 0:3], rows[order, 3:7]))
    except Exception as err:
        raise RecordingError(f"{what} is unusable ({err})", path) from err


def pose_messages(odometry: Trajectory) -> Iterator[PoseSample]:
    """An odometry trajectory as :class:`PoseSample` messages, in order."""
    return (
        PoseSample(int(t), T, i) for i, (t, T) in enumerate(zip(odometry.t_ns, odometry.world_from_body, strict=True))
    )
