"""The source registry: what a recording source offers (:class:`Recording`), and which source opens a path.

Sources are listed in :data:`SOURCES`, an explicit dict: name -> (does this path look like mine?, opener).
Each opener imports its heavy dependencies itself, so opening a folder never imports ``rosbags``. To add a
source (e.g. the simulator), add one entry; :func:`open_recording` tries the entries in order.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from groundmap.errors import ConfigError, RecordingError
from groundmap.geometry import FloatArray, Trajectory
from groundmap.io.folder import StampIssue, StreamSummary
from groundmap.rig import Rig, Sensor
from groundmap.types import ImuSeries, Message, StereoPair, ThermalFrame, VisNirLine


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

    def thermal_frames(self) -> Iterator[ThermalFrame]: ...

    def visnir_lines(self) -> Iterator[VisNirLine]: ...

    def visnir_wavelengths_nm(self) -> FloatArray | None: ...

    def imu(self) -> ImuSeries | None: ...

    def odometry(self) -> Trajectory | None: ...

    def messages(self, sensors: Iterable[Sensor] | None = None) -> Iterator[Message]: ...

    def summary(self) -> list[StreamSummary]: ...


Opener = Callable[..., Recording]


@dataclass(frozen=True)
class Source:
    """One entry of the registry: ``matches(path)`` says whether the path is this source's, ``open`` opens it
    as ``open(path, rig, strict=..., **options)``."""

    matches: Callable[[Path], bool]
    open: Opener
    description: str


def _is_bag(path: Path) -> bool:
    from groundmap.io.bag import is_bag_path

    return is_bag_path(path)


def _open_bag(path: Path, rig: Rig | None, *, strict: bool = True, **options: Any) -> Recording:
    from groundmap.io.bag import BagRecording

    return BagRecording(path, rig, strict=strict, **options)


def _is_folder(path: Path) -> bool:
    return path.is_dir()


def _open_folder(path: Path, rig: Rig | None, *, strict: bool = True, **options: Any) -> Recording:
    from groundmap.io.folder import FolderRecording

    return FolderRecording(path, rig, strict=strict, **options)


# Order matters: a ROS 2 bag is a folder too (one with metadata.yaml), so bags are tried first.
SOURCES: dict[str, Source] = {
    "bag": Source(_is_bag, _open_bag, "ROS 1 .bag, ROS 2 bag folder or .db3, MCAP file (docs/bags.md)"),
    "folder": Source(_is_folder, _open_folder, "recording folder, groundmap or EuRoC layout"),
}


def guess_source(path: str | Path) -> str:
    """The name of the first source in :data:`SOURCES` that recognises ``path``."""
    p = Path(path)
    if not p.exists():
        raise RecordingError("recording does not exist", p)
    for name, src in SOURCES.items():
        if src.matches(p):
            return name
    kinds = "; ".join(f"{n}: {s.description}" for n, s in SOURCES.items())
    raise RecordingError(f"not a recording groundmap can read ({kinds})", p)


def open_recording(path: str | Path, rig: Rig | None = None, *, strict: bool = True, source: str | None = None,
                   **options: Any) -> Recording:
    """Open a recording with the source named ``source``, or the one guessed from the path.

    ``options`` go to the source (for bags: ``topics``, ``guess``, ``stamps``, ``stereo_tolerance_ns``).
    """
    name = guess_source(path) if source is None else source
    if name not in SOURCES:
        raise ConfigError(f"unknown source {name!r} (known: {', '.join(SOURCES)})")
    return SOURCES[name].open(Path(path), rig, strict=strict, **options)
