"""The package's exceptions: one root, specific subclasses that also inherit the matching builtin.

Library code raises these; only the CLI turns them into a one-line message and an exit code.
Messages name the file or value at fault and, where possible, say what to do next.
"""

from __future__ import annotations

from pathlib import Path


class GroundmapError(Exception):
    """Root of every error groundmap raises on purpose."""


class InputError(GroundmapError, ValueError):
    """An argument or array does not have the expected shape, dtype or value."""


class ImageSizeError(InputError):
    """An image is not the size the rig's calibration is for."""


class ConfigError(GroundmapError, ValueError):
    """A configuration file or section is invalid."""


class RigError(GroundmapError, ValueError):
    """A rig calibration is missing, malformed or physically invalid."""


class RecordingError(GroundmapError, OSError):
    """A recording (folder or bag) is missing, unreadable or malformed."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = Path(path) if path is not None else None
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)

    def __str__(self) -> str:
        return str(self.args[0])


class StampError(RecordingError):
    """Time stamps are out of order, duplicated or otherwise unusable."""


class CalibrationError(GroundmapError, RuntimeError):
    """A calibration step could not produce a result (board not found, too few views...)."""


class NativeUnavailableError(GroundmapError, ImportError):
    """The compiled core is not built or does not match this Python package."""


class OutputError(GroundmapError, OSError):
    """An output cannot be written where it was asked for (a file in the way, no permission, no space, an earlier
    output without ``--overwrite``, the input itself). The message names the output path."""
