"""A small declarative checker for the mappings calibration files are made of (rig.yaml, Kalibr, OpenCV).

A schema is a dict ``key -> Field``; :func:`check_mapping` refuses a non-mapping, any key the schema does not
name (with the nearest known key as a did-you-mean), a missing required key, and runs each field's check, which
validates type, shape and range and returns the parsed value. Every failure is one :class:`FieldError` naming the
field by its path from the file's root (``stereo.left.dist``), so the caller only prefixes the file:
``rig.yaml: stereo.left.distortion: unknown key (did you mean 'dist'?)``.

Why not pydantic or jsonschema: neither is a dependency, and the checks here are a few dozen lines; the
messages, which are the point, would need as much code on top of either.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from groundmap.errors import InputError

__all__ = [
    "Check",
    "Field",
    "FieldError",
    "any_value",
    "check_mapping",
    "choice",
    "did_you_mean",
    "integer",
    "join",
    "mapping",
    "matrix",
    "number",
    "numbers",
    "string",
]

#: A field check: (value, field path) -> parsed value; raises :class:`FieldError`.
Check = Callable[[Any, str], Any]


class FieldError(InputError):
    """A field of a structured file is unknown, missing, or of the wrong type, shape or range."""

    def __init__(self, where: str, problem: str) -> None:
        self.where, self.problem = where, problem
        super().__init__(f"{where}: {problem}" if where else problem)


@dataclass(frozen=True)
class Field:
    """One key of a mapping: its check, whether it must be present, and the value used when it is absent."""

    check: Check
    required: bool = False
    default: Any = None


def join(where: str, key: object) -> str:
    """The path of ``key`` inside the mapping at ``where`` (the root is ``""``)."""
    return f"{where}.{key}" if where else str(key)


def did_you_mean(name: str, known: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest known name, or the list of known names when none is close."""
    known = sorted(known)
    close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    if not close:  # a different case or a prefix ('T_cam_imu_') is a typo too, even when difflib's ratio is low
        close = [k for k in known if k.lower() == name.lower() or name.startswith(k) or k.startswith(name)][:1]
    return f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(known)})"


def _type_name(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def check_mapping(value: Any, where: str, schema: Mapping[str, Field]) -> dict[str, Any]:
    """``value`` checked against ``schema``: every key known, every required one present, each value parsed.

    Returns key -> parsed value for every schema key (absent optional keys: their default, unchecked). A key
    whose value is null counts as absent (YAML's ``key:`` with nothing after it)."""
    if not isinstance(value, Mapping):
        raise FieldError(where, f"expected a mapping, got {_type_name(value)} {_shown(value)}")
    for key in value:
        if not isinstance(key, str) or key not in schema:
            raise FieldError(join(where, key), "unknown key" + did_you_mean(str(key), schema))
    missing = [k for k, f in schema.items() if f.required and value.get(k) is None]
    if missing:
        raise FieldError(where or "(top level)", f"missing required field(s) {missing}")
    return {
        k: (f.check(value[k], join(where, k)) if value.get(k) is not None else f.default) for k, f in schema.items()
    }


def mapping(schema: Mapping[str, Field]) -> Check:
    return lambda value, where: check_mapping(value, where, schema)


def any_value(value: Any, where: str) -> Any:
    """No check: free text and comments."""
    return value


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool | np.bool_)


def number(*, lo: float | None = None, hi: float | None = None, positive: bool = False, nonzero: bool = False) -> Check:
    """A finite real number (not a string, not a boolean) within [lo, hi]; ``positive``: > 0."""

    def check(value: Any, where: str) -> float:
        if not _is_number(value):
            raise FieldError(where, f"expected a number, got {_type_name(value)} {_shown(value)}")
        x = float(value)
        if not math.isfinite(x):
            raise FieldError(where, f"must be finite, got {x}")
        if positive and x <= 0:
            raise FieldError(where, f"must be > 0, got {x:g}")
        if nonzero and x == 0:
            raise FieldError(where, "must be non-zero")
        if lo is not None and x < lo:
            raise FieldError(where, f"must be >= {lo:g}, got {x:g}")
        if hi is not None and x > hi:
            raise FieldError(where, f"must be <= {hi:g}, got {x:g}")
        return x

    return check


def integer(*, lo: int | None = None, hi: int | None = None) -> Check:
    """An integer (a float with no fraction is refused too: 640.5 px or 1e3 ns are typos or unit slips)."""

    def check(value: Any, where: str) -> int:
        if not isinstance(value, int | np.integer) or isinstance(value, bool | np.bool_):
            raise FieldError(where, f"expected an integer, got {_type_name(value)} {_shown(value)}")
        n = int(value)
        if lo is not None and n < lo:
            raise FieldError(where, f"must be >= {lo}, got {n}")
        if hi is not None and n > hi:
            raise FieldError(where, f"must be <= {hi}, got {n}")
        return n

    return check


def string(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise FieldError(where, f"expected text, got {_type_name(value)} {_shown(value)}")
    return value


def choice(options: Iterable[str], what: str = "value") -> Check:
    """One of ``options`` (text), with a did-you-mean; ``what`` names the kind of value in the message."""
    names = tuple(options)

    def check(value: Any, where: str) -> str:
        text = string(value, where)
        if text not in names:
            raise FieldError(where, f"unknown {what} {text!r}" + did_you_mean(text, names))
        return text

    return check


def numbers(*, sizes: Iterable[int] | None = None, min_size: int = 0, hint: str = "", ints: bool = False) -> Check:
    """A flat list of finite numbers; its length one of ``sizes`` (when given) and at least ``min_size``.
    ``hint`` (e.g. ``[width, height]``) follows the expected form in messages; ``ints``: integers only."""
    allowed = None if sizes is None else tuple(sizes)
    what = "integers" if ints else "numbers"
    form = f" {hint}" if hint else ""

    def check(value: Any, where: str) -> np.ndarray[Any, np.dtype[np.float64]]:
        if isinstance(value, np.ndarray):
            value = value.reshape(-1).tolist()
        if not isinstance(value, list | tuple):
            raise FieldError(where, f"expected a list of {what}{form}, got {_type_name(value)} {_shown(value)}")
        for i, v in enumerate(value):
            if not _is_number(v) or (ints and not isinstance(v, int | np.integer)):
                raise FieldError(
                    f"{where}[{i}]", f"expected {'an integer' if ints else 'a number'}, got {_type_name(v)} {_shown(v)}"
                )
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(arr)):
            raise FieldError(f"{where}[{int(np.flatnonzero(~np.isfinite(arr))[0])}]", "must be finite")
        if allowed is not None and arr.size not in allowed:
            want = " or ".join(str(n) for n in allowed)
            raise FieldError(where, f"expected {want} {what}{form}, got {arr.size}")
        if arr.size < min_size:
            raise FieldError(where, f"expected at least {min_size} {what}{form}, got {arr.size}")
        return arr

    return check


def matrix(rows: int, cols: int) -> Check:
    """A rows x cols matrix of finite numbers, written as a list of rows (or an array from OpenCV)."""

    def check(value: Any, where: str) -> np.ndarray[Any, np.dtype[np.float64]]:
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, list | tuple) or not all(isinstance(r, list | tuple) for r in value):
            raise FieldError(
                where,
                f"expected a {rows}x{cols} matrix (a list of {rows} rows), got {_type_name(value)} {_shown(value)}",
            )
        shape = (len(value), *sorted({len(r) for r in value}))
        if shape != (rows, cols):
            got = f"{len(value)} rows of {'/'.join(str(n) for n in shape[1:]) or 0}"
            raise FieldError(where, f"expected shape ({rows}, {cols}), got {got} values")
        for i, r in enumerate(value):
            for j, v in enumerate(r):
                if not _is_number(v):
                    raise FieldError(f"{where}[{i}][{j}]", f"expected a number, got {_type_name(v)} {_shown(v)}")
                if not math.isfinite(float(v)):
                    raise FieldError(f"{where}[{i}][{j}]", "must be finite")
        return np.asarray(value, dtype=np.float64)

    return check
