"""YAML as the project reads it: PyYAML's safe loader with YAML 1.2's numbers.

PyYAML follows YAML 1.1, where a float needs a dot and a signed exponent: ``1e9``, ``2e-4`` or ``-8e-2`` are
strings there, and a configuration key or a rig's distortion coefficient then fails as "a string". numpy's
``repr`` writes ``2e-05``, and so do calibration tools, so every groundmap file (configurations, rigs, recording
metadata) is read with this loader. Everything else is the safe loader's (no arbitrary objects).
"""

from __future__ import annotations

import re
from typing import Any

import yaml


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's float syntax added."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def load_yaml(text: str) -> Any:
    """YAML text as data, with YAML 1.2 numbers (``1e9`` is a float); raises yaml.YAMLError."""
    return yaml.load(text, Loader=_Loader)
