"""Typed configuration sections from plain data: unknown keys refused, values checked against the type hints.

Each stage owns its section's dataclass (``StereoConfig`` in ``groundmap.stereo.config``, ``EstimationConfig``
in ``groundmap.estimation.config``...) and writes its defaults there, once; :mod:`groundmap.pipeline_config`
composes them. This module is the generic part every section uses: a mapping (from YAML) becomes the dataclass,
with a typo refused rather than silently falling back to a default, and back.
"""

from __future__ import annotations

import dataclasses
import enum
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from groundmap.errors import ConfigError
from groundmap.yamlio import load_yaml

T = TypeVar("T")


def section_from_dict(cls: type[T], data: Any, where: str, root: str | None = None) -> T:
    """Build the dataclass ``cls`` from a mapping; unknown keys and wrong types are ConfigErrors naming the key.

    ``where`` is the path of this section (``root`` + ``.section...``); ``root`` names the source (a file, a
    ``--set`` assignment) and defaults to ``where``.
    """
    root = where if root is None else root
    if data is None:
        return cls()
    if dataclasses.is_dataclass(data) and isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in data.items():
        # the source and the key path are said apart ("--set x.y=2: x.y"), as a --set value may hold dots
        kwargs[key] = _coerce(value, hints.get(key, Any), f"{root}: {key}" if where == root else f"{where}.{key}", root)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{_without_named_tail(where, root, str(err))}: {err}") from err


def _without_named_tail(where: str, root: str, message: str) -> str:
    """``where`` without the trailing section names that ``message`` already starts with: a section's own check
    says "stereo.match_scale: ...", so "--set stereo.match_scale=2" + ".stereo" is not said twice."""
    tail = where[len(root) + 2 :].split(".") if where.startswith(root + ": ") else []
    for k in range(len(tail), 0, -1):
        named = ".".join(tail[-k:])
        if message.startswith((named + ":", named + ".")):
            return ": ".join([root, ".".join(tail[:-k])]) if k < len(tail) else root
    return where


def _coerce(value: Any, hint: Any, where: str, root: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        last: ConfigError | None = None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where, root)
            except ConfigError as err:
                last = err
        raise last or ConfigError(f"{where}: invalid value {value!r}")
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except ValueError:
            raise ConfigError(f"{where}: {value!r} is not one of {[m.value for m in hint]}") from None
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        return section_from_dict(hint, value, where, root)
    return value


def section_to_dict(section: Any) -> dict[str, Any]:
    """The dataclass ``section`` as plain data (nested sections as mappings, enums as their values)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(section):
        v = getattr(section, f.name)
        if dataclasses.is_dataclass(v):
            v = section_to_dict(v)
        elif isinstance(v, tuple):
            v = list(v)
        elif isinstance(v, enum.Enum):
            v = v.value
        out[f.name] = v
    return out


def read_yaml(path: Path) -> Any:
    """A YAML file's data; a missing or unreadable file is a ConfigError naming it."""
    if not path.is_file():
        raise ConfigError(f"{path}: configuration file does not exist")
    try:
        return load_yaml(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise ConfigError(f"{path}: cannot read configuration ({err})") from err
