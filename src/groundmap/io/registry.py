"""The source registry: which source opens a path (what a source offers is :class:`groundmap.io.base.Recording`).

Sources are listed in :data:`SOURCES`, an explicit dict: name -> (does this path look like mine?, opener). To add
a source (e.g. the simulator), add one entry; :func:`open_recording` tries the entries in order.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from groundmap.errors import ConfigError, RecordingError
from groundmap.io.bag import BagRecording, is_bag_path
from groundmap.io.base import Recording
from groundmap.io.folder import FolderRecording
from groundmap.io.kitti import KittiOdometryRecording, KittiRawRecording, is_kitti_odometry, is_kitti_raw
from groundmap.rig import Rig
from groundmap.schema import did_you_mean

Opener = Callable[..., Recording]


@dataclass(frozen=True)
class Source:
    """One entry of the registry: ``matches(path)`` says whether the path is this source's, ``open`` opens it
    as ``open(path, rig, strict=..., **options)``."""

    matches: Callable[[Path], bool]
    open: Opener
    description: str


def source_options(reader: Callable[..., Recording]) -> tuple[str, ...]:
    """The options a reader class takes (its keyword-only parameters but ``strict``), from its signature."""
    return _keyword_options(inspect.signature(reader).parameters.values())


def _keyword_options(params: Iterable[inspect.Parameter]) -> tuple[str, ...]:
    return tuple(p.name for p in params if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name != "strict")


def _construct(
    reader: Callable[..., Recording], what: str, path: Path, rig: Rig | None, strict: bool, options: dict[str, Any]
) -> Recording:
    """``reader(path, rig, strict=strict, **options)``; an option the reader does not take is one clear line
    (a ``--source-option`` typo would otherwise be a TypeError)."""
    params = inspect.signature(reader).parameters
    known = _keyword_options(params.values())
    unknown = sorted(set(options) - set(known))
    if unknown:
        hint = did_you_mean(unknown[0], known) if known else ""
        hint = hint if hint.startswith(" (did you mean") else ""  # the list follows anyway
        raise ConfigError(
            f"{path}: {what} takes no source option {unknown[0]!r}{hint}; it takes: {', '.join(known) or 'none'}"
        )
    typed = {k: _from_text(v, params[k], f"{path}: source option {k}") for k, v in options.items()}
    return reader(path, rig, strict=strict, **typed)


def _from_text(value: Any, param: inspect.Parameter, where: str) -> Any:
    """A source option given as text (``--source-option KEY=VALUE``) as the type of its default (a name where the
    parameter takes a str, e.g. ``vehicle_frame: str | None``); other values (Python callers) as they are."""
    default = param.default
    takes_text = isinstance(default, str) or (default is None and "str" in str(param.annotation).split(" | "))
    if not isinstance(value, str) or takes_text:
        return value
    kind = type(default)
    if kind not in (bool, int, float):
        raise ConfigError(f"{where}: cannot be given as text (it is not a number or a name); use the Python API")
    try:
        if kind is bool:
            if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(value)
            return value.lower() in ("true", "1", "yes")
        return kind(value)
    except ValueError:
        raise ConfigError(f"{where}: expected {kind.__name__}, got {value!r}") from None


def _open_bag(path: Path, rig: Rig | None, *, strict: bool = True, **options: Any) -> Recording:
    return _construct(BagRecording, "a bag", path, rig, strict, options)


def _is_kitti(path: Path) -> bool:
    return is_kitti_raw(path) or is_kitti_odometry(path)


def _open_kitti(path: Path, rig: Rig | None, *, strict: bool = True, **options: Any) -> Recording:
    if is_kitti_raw(path):
        return _construct(KittiRawRecording, "a KITTI raw drive", path, rig, strict, options)
    return _construct(KittiOdometryRecording, "a KITTI odometry sequence", path, rig, strict, options)


def _is_folder(path: Path) -> bool:
    return path.is_dir()


def _open_folder(path: Path, rig: Rig | None, *, strict: bool = True, **options: Any) -> Recording:
    return _construct(FolderRecording, "a recording folder", path, rig, strict, options)


# Order matters: a ROS 2 bag is a folder too (one with metadata.yaml), so bags are tried first; a KITTI drive or
# sequence is a folder too, with its own layout, so it is tried before the groundmap/EuRoC folder.
SOURCES: dict[str, Source] = {
    "bag": Source(is_bag_path, _open_bag, "ROS 1 .bag, ROS 2 bag folder or .db3, MCAP file (docs/bags.md)"),
    "kitti": Source(
        _is_kitti,
        _open_kitti,
        "KITTI raw drive (<date>_drive_NNNN_sync or _extract beside <date>/calib_*.txt) or odometry sequence "
        "(sequences/NN with image_0/, calib.txt, times.txt)",
    ),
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


def open_recording(
    path: str | Path, rig: Rig | None = None, *, strict: bool = True, source: str | None = None, **options: Any
) -> Recording:
    """Open a recording with the source named ``source``, or the one guessed from the path.

    ``options`` go to the source (for bags: ``topics``, ``guess``, ``stamps``, ``stereo_tolerance_ns``).
    """
    name = guess_source(path) if source is None else source
    if name not in SOURCES:
        raise ConfigError(f"unknown source {name!r} (known: {', '.join(SOURCES)})")
    return SOURCES[name].open(Path(path), rig, strict=strict, **options)
