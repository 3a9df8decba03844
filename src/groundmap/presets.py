"""Named sets of configuration values, for ``groundmap run --preset NAME`` (and ``vibration``).

The defaults are written once, in each section's dataclass; a preset names a documented set of other values
(where they were measured) as a partial configuration, applied over the defaults and under ``--config`` and
``--set``. ``groundmap run --preset NAME`` writes the effective result to ``OUT/config.yaml``.
"""

from __future__ import annotations

from typing import Any

from groundmap.errors import ConfigError
from groundmap.io.borealtc import HUSKY_LENGTH_M, HUSKY_WIDTH_M
from groundmap.pipeline_config import PipelineConfig

_TEXTBOOK_CUSUM: dict[str, Any] = {
    "detector": {"feature": {"threshold": 5.0, "reference": 10}, "combined": {"threshold": 5.0, "reference": 10}}
}

#: name -> (what it is and where its values come from, the partial configuration)
PRESETS: dict[str, tuple[str, dict[str, Any]]] = {
    "default": (
        "the defaults of every section (h 8 / reference 6 CUSUM, measured on simulated grass-to-paved "
        "runs: docs/estimation.md)",
        {},
    ),
    "field-laptop": (
        "a 2-core laptop in the field, 2.3x less CPU than the defaults at the paper profile: every second stereo "
        "pair (3.75 Hz at the paper's 7.5), matched "
        "at half resolution, 2-frame patches (the same 0.53 s of driving as 4 frames at 7.5 Hz), VIS-NIR lines "
        "placed with a frame up to 140 ms away (so every line still is); accuracy within 8 % of the defaults, "
        'change delays within 2 s (docs/performance.md "The field-laptop preset")',
        {
            "run": {"stereo_every": 2},
            "stereo": {"match_scale": 0.5},
            "estimation": {"patch": {"frames_per_patch": 2}},
            "fusion": {"visnir_tolerance_ms": 140.0},
        },
    ),
    "textbook-cusum": (
        "CUSUM k 0.5, h 5, reference 10 (the textbook values; on IMU + odometry runs 6 reference "
        "patches of correlated noise give too small a sigma: docs/estimation.md)",
        {"estimation": _TEXTBOOK_CUSUM},
    ),
    "borealtc-husky": (
        "the Husky UGV of BorealTC: 0.99 m x 0.67 m footprint, samples under 0.05 m/s left out, "
        "textbook CUSUM (docs/estimation.md)",
        {
            "estimation": {
                "patch": {
                    "footprint_length_m": HUSKY_LENGTH_M,
                    "footprint_width_m": HUSKY_WIDTH_M,
                    "min_speed_mps": 0.05,
                },
                **_TEXTBOOK_CUSUM,
            }
        },
    ),
    "borealtc-husky-ratio": (
        "the Husky with the speed-normalised spectral-ratio vibration test learnt on "
        "BorealTC training runs (fold A, docs/estimation.md)",
        {
            "estimation": {
                "patch": {
                    "footprint_length_m": HUSKY_LENGTH_M,
                    "footprint_width_m": HUSKY_WIDTH_M,
                    "min_speed_mps": 0.05,
                    "frames_per_patch": 2,
                },
                "vibration": {
                    "low_hz": 1.0,
                    "high_hz": 5.0,
                    "ratio_low_hz": 20.0,
                    "log": True,
                    "speed_exponent": -0.70,
                    "min_sigma": 0.60,
                },
                "detector": {
                    "feature": {"drift": 1.0, "threshold": 5.0, "reference": 20, "adapt": True},
                    "combined": {"drift": 1.0, "threshold": 5.0, "reference": 20, "adapt": True},
                },
            }
        },
    ),
}


def preset(name: str) -> PipelineConfig:
    """The configuration of preset ``name``; an unknown name is a ConfigError listing the known ones."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return PipelineConfig().updated(PRESETS[name][1], f"preset {name}")
