"""Sources (recording folder, bags, simulator) and writers, at the edges of the library."""

from __future__ import annotations

from groundmap.io.base import Recording
from groundmap.io.folder import FolderRecording, FolderWriter
from groundmap.io.registry import SOURCES, guess_source, open_recording

__all__ = ["SOURCES", "FolderRecording", "FolderWriter", "Recording", "guess_source", "open_recording"]
