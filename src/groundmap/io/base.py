"""What every recording source shares: the :class:`Recording` protocol, stamp issues, stream summaries, the
stereo pairing and the constants the sources agree on.

Time base: every ``t_ns`` a source hands out is int64 nanoseconds on the common clock (the sensor's own stamp
plus ``rig.clock_offsets_ns[sensor]``); the files and bags themselves hold each sensor's own clock
(:func:`sensor_clock_ns` goes back).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from groundmap.errors import RecordingError
from groundmap.geometry import Trajectory, transform_from_pose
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


@dataclass(frozen=True)
class StampIssue:
    stream: str
    kind: StampIssueKind
    index: int
    detail: str

    @property
    def is_error(self) -> bool:
        return self.kind in (StampIssueKind.NON_MONOTONIC, StampIssueKind.DUPLICATE)

    def __str__(self) -> str:
        return f"{self.stream}: {self.kind.value} at row {self.index}: {self.detail}"


def stamp_issues(stream: str, t_ns: npt.NDArray[np.int64], gap_factor: float = 2.5) -> list[StampIssue]:
    """Non-monotonic and duplicated stamps (errors) and gaps longer than ``gap_factor`` periods (warnings)."""
    issues: list[StampIssue] = []
    if t_ns.size < 2:
        return issues
    dt = np.diff(t_ns)
    for i in np.flatnonzero(dt < 0)[:20]:
        issues.append(
            StampIssue(stream, StampIssueKind.NON_MONOTONIC, int(i + 1), f"{t_ns[i + 1]} ns comes after {t_ns[i]} ns")
        )
    for i in np.flatnonzero(dt == 0)[:20]:
        issues.append(StampIssue(stream, StampIssueKind.DUPLICATE, int(i + 1), f"stamp {t_ns[i]} ns repeated"))
    pos = dt[dt > 0]
    if pos.size:
        period = float(np.median(pos))
        for i in np.flatnonzero(dt > gap_factor * period)[:20]:
            issues.append(
                StampIssue(
                    stream,
                    StampIssueKind.GAP,
                    int(i + 1),
                    f"{dt[i] * 1e-9:.3f} s step ({dt[i] / period:.1f} periods) after {t_ns[i]} ns",
                )
            )
    return issues


def pair_stereo(
    t_left_ns: IntArray, t_right_ns: IntArray, tolerance_ns: int
) -> tuple[list[tuple[int, int]], list[StampIssue]]:
    """(left row, right row) pairs: each left image with the nearest right image within ``tolerance_ns``
    (:func:`groundmap.sync.nearest`), and an ``unpaired`` warning for (up to 20 of) the left images left out."""
    best, ok = nearest(t_left_ns, t_right_ns, tolerance_ns)
    issues = [
        StampIssue(
            "left",
            StampIssueKind.UNPAIRED,
            int(i + 1),
            f"no right image within {tolerance_ns * 1e-6:.1f} ms of {t_left_ns[i]} ns",
        )
        for i in np.flatnonzero(~ok)[:20]
    ]
    return [(int(i), int(best[i])) for i in np.flatnonzero(ok)], issues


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
