"""TUM-format trajectory files (``t_s x y z qx qy qz qw`` per line, which ``evo`` and the TUM tools read).

Stamps are written with all nine decimals so nanoseconds survive a round trip; :func:`parse_tum` reads them back
exactly (``#`` comments, whitespace or comma separated).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from groundmap.atomic import atomic_write_text
from groundmap.errors import InputError, RecordingError
from groundmap.geometry import (
    Trajectory,
    pose_from_transform,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    transform_from_pose,
)


def format_tum(trajectory: Trajectory) -> str:
    """TUM text: one ``t_s x y z qx qy qz qw`` line per pose (stamps exact to the ns)."""
    p, q_wxyz = pose_from_transform(trajectory.world_from_body)
    q = quat_wxyz_to_xyzw(q_wxyz)
    t = trajectory.t_ns
    sign = np.where(t < 0, "-", "")
    a = np.abs(t)
    lines = [
        f"{sg}{s}.{ns:09d} {x:.9f} {y:.9f} {z:.9f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}"
        for sg, s, ns, (x, y, z), (qx, qy, qz, qw) in zip(
            sign, a // 1_000_000_000, a % 1_000_000_000, p, q, strict=True
        )
    ]
    return "# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n"


def parse_tum(text: str, source: str = "TUM text") -> Trajectory:
    """Parse TUM text (``#`` comments, whitespace or comma separated) into a Trajectory (int64 ns stamps)."""
    stamps: list[int] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cells = s.replace(",", " ").split()
        if len(cells) != 8:
            raise RecordingError(f"line {lineno}: expected 8 values 't_s x y z qx qy qz qw', got {len(cells)}", source)
        try:
            stamps.append(_seconds_to_ns(cells[0]))
            rows.append([float(c) for c in cells[1:]])
        except ValueError as err:
            raise RecordingError(f"line {lineno}: not a number ({err})", source) from err
    if not rows:
        raise RecordingError("no poses in the file", source)
    arr = np.asarray(rows, dtype=np.float64)
    try:
        return Trajectory(np.asarray(stamps, np.int64), transform_from_pose(arr[:, :3], quat_xyzw_to_wxyz(arr[:, 3:])))
    except InputError as err:
        raise RecordingError(str(err), source) from err


def _seconds_to_ns(text: str) -> int:
    """'1403636579.763555583' -> 1403636579763555583 exactly (also accepts exponents, via float)."""
    t = text.strip()
    if "e" in t.lower():
        return round(float(t) * 1e9)
    neg = t.startswith("-")
    whole, _, frac = t.lstrip("+-").partition(".")
    if not (whole or frac) or not (whole or "0").isdigit() or (frac and not frac.isdigit()):
        raise ValueError(f"bad time stamp {text!r}")
    ns = int(whole or "0") * 1_000_000_000 + int((frac + "000000000")[:9])
    if len(frac) > 9 and int(frac[9]) >= 5:
        ns += 1
    return -ns if neg else ns


def write_tum(path: str | Path, trajectory: Trajectory) -> Path:
    """Write ``trajectory`` as a TUM file atomically (a temporary file renamed into place). Returns the path."""
    p = Path(path)
    atomic_write_text(p, format_tum(trajectory))
    return p


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory file (as written by :func:`write_tum`, evo or the TUM tools)."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError("TUM trajectory file does not exist", p)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise RecordingError(f"cannot read ({err})", p) from err
    return parse_tum(text, str(p))
