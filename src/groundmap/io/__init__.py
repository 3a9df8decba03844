"""Sources (recording folder, bags, simulator) and writers, at the edges of the library."""

from __future__ import annotations

from pathlib import Path

from groundmap.io.folder import FolderRecording, FolderWriter
from groundmap.rig import Rig

__all__ = ["FolderRecording", "FolderWriter", "open_recording"]


def open_recording(path: str | Path, rig: Rig | None = None, *, strict: bool = True) -> FolderRecording:
    """Open a recording, guessing the source from the path (folder now; bags plug in here)."""
    return FolderRecording(path, rig, strict=strict)
