"""``groundmap info --check``: open every image and header of a recording and say what ``run`` would stop on or
skip, before an hour of processing finds it.

The checks are those the run's stages make, on the same decoded arrays: a stereo image must be 8-bit gray or RGB
and of the rig's stereo size (a size mismatch before any good pair stops the run: it is the rig's, not a
frame's); a thermal image one-channel 16-bit counts of the thermal camera's size (else the frame is skipped); the
VIS-NIR cube must open (ENVI header, data size, wavelengths, scale: the run stops otherwise) and its lines have
the rig's pixels and bands (else they are skipped). Findings of one kind are counted, not repeated.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
import numpy.typing as npt

from groundmap.errors import GroundmapError
from groundmap.io.base import Recording
from groundmap.rig import Rig
from groundmap.types import ImageRef


class Severity(StrEnum):
    STOP = "stop"  # run would stop with this error
    SKIP = "skip"  # run would skip this frame (line, image) with a warning


@dataclass(frozen=True)
class Finding:
    """One kind of problem ``run`` would meet: the first occurrence's message (naming the file) and the count."""

    severity: Severity
    stream: str
    kind: str
    message: str
    count: int = 1

    def __str__(self) -> str:
        what = "run would stop" if self.severity is Severity.STOP else "run would skip"
        more = f" ({self.count} in all)" if self.count > 1 else ""
        return f"{what}: {self.stream}: {self.message}{more}"


class _Findings:
    def __init__(self) -> None:
        self.first: dict[tuple[Severity, str, str], str] = {}
        self.counts: dict[tuple[Severity, str, str], int] = {}

    def add(self, severity: Severity, stream: str, kind: str, message: str) -> None:
        key = (severity, stream, kind)
        self.first.setdefault(key, message)
        self.counts[key] = self.counts.get(key, 0) + 1

    def result(self) -> list[Finding]:
        return [Finding(s, st, k, self.first[(s, st, k)], self.counts[(s, st, k)]) for (s, st, k) in self.first]


def _load(ref: ImageRef, found: _Findings, stream: str) -> npt.NDArray[Any] | None:
    try:
        return ref.load()
    except GroundmapError as err:
        found.add(Severity.SKIP, stream, "unreadable", str(err))
        return None


def _named(ref: ImageRef, t_ns: int) -> str:
    return str(ref.path) if ref.path is not None else f"image at {t_ns} ns"


def _stereo_problem(img: npt.NDArray[Any]) -> str | None:
    if img.dtype != np.uint8:
        return f"is {img.dtype}; stereo images must be 8-bit gray or RGB (uint8)"
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        return f"has shape {img.shape}; stereo images must be gray (H, W) or RGB (H, W, 3)"
    return None


def _check_stereo(rec: Recording, rig: Rig | None, found: _Findings) -> None:
    size = rig.stereo.left.size_px if rig is not None and rig.stereo is not None else None
    good_pair = False
    for pair in rec.stereo_pairs():
        images = [(_load(pair.left, found, "stereo"), pair.left), (_load(pair.right, found, "stereo"), pair.right)]
        ok = True
        for img, ref in images:
            if img is None:
                ok = False
                continue
            problem = _stereo_problem(img)
            if problem is not None:
                found.add(Severity.SKIP, "stereo", "format", f"{_named(ref, pair.t_ns)}: {problem}")
                ok = False
            elif size is not None and (img.shape[1], img.shape[0]) != size:
                got = f"{img.shape[1]}x{img.shape[0]}"
                message = f"{_named(ref, pair.t_ns)}: image is {got} px, the rig's stereo cameras {size[0]}x{size[1]}"
                if good_pair:
                    found.add(Severity.SKIP, "stereo", "size", message)
                else:  # before any good pair the run stops: the rig is not this recording's
                    found.add(Severity.STOP, "stereo", "size", message + "; is this the recording's rig?")
                ok = False
        good_pair = good_pair or ok


def _check_thermal(rec: Recording, rig: Rig | None, found: _Findings) -> None:
    size = rig.thermal.camera.size_px if rig is not None and rig.thermal is not None else None
    for frame in rec.thermal_frames():
        img = _load(frame.counts, found, "thermal")
        if img is None:
            continue
        name = _named(frame.counts, frame.t_ns)
        if img.dtype != np.uint16 or img.ndim != 2:
            found.add(
                Severity.SKIP,
                "thermal",
                "format",
                f"{name}: thermal image is {img.dtype} with shape {img.shape}; the rig's radiometric model needs "
                "one-channel 16-bit counts (uint16)",
            )
        elif size is not None and (img.shape[1], img.shape[0]) != size:
            found.add(
                Severity.SKIP,
                "thermal",
                "size",
                f"{name}: image is {img.shape[1]}x{img.shape[0]} px, the rig's thermal camera {size[0]}x{size[1]}",
            )


def _check_visnir(rec: Recording, rig: Rig | None, found: _Findings) -> None:
    try:
        cube = rec.visnir_raw()
    except GroundmapError as err:
        found.add(Severity.STOP, "visnir", "header", str(err))
        return
    if cube is None or rig is None or rig.visnir is None:
        return
    want = (rig.visnir.n_pixels, rig.visnir.wavelengths_nm.size)
    got = tuple(int(n) for n in cube.values.shape[1:3])
    if got != want:
        found.add(
            Severity.SKIP,
            "visnir",
            "shape",
            f"{rec.path}: VIS-NIR lines are (pixels, bands) = {got}, the rig's visnir section {want}: every line "
            "would be skipped",
        )
    if cube.wavelengths_nm is not None and cube.wavelengths_nm.size != cube.values.shape[2]:
        found.add(
            Severity.STOP,
            "visnir",
            "wavelengths",
            f"{rec.path}: {cube.wavelengths_nm.size} wavelengths for {cube.values.shape[2]} bands",
        )


def check_recording(rec: Recording) -> list[Finding]:
    """Open every image and the VIS-NIR header of ``rec``; what ``run`` would stop on (first) or skip."""
    found = _Findings()
    rig = rec.rig
    _check_stereo(rec, rig, found)
    _check_thermal(rec, rig, found)
    _check_visnir(rec, rig, found)
    out = found.result()
    return sorted(out, key=lambda f: f.severity is not Severity.STOP)
