"""The configuration of one run: every stage's section composed, read from YAML, written beside the results.

Each default is written once, in its section's dataclass, owned by the stage's package; this module only
composes the sections, loads a YAML file (unknown keys refused: a typo must not silently fall back to a
default), applies a named preset (:mod:`groundmap.presets`) and writes the effective configuration.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from groundmap.atomic import atomic_write_text
from groundmap.config import read_yaml, section_from_dict, section_to_dict
from groundmap.errors import ConfigError
from groundmap.estimation.config import EstimationConfig
from groundmap.fusion.config import FusionConfig
from groundmap.mapping.config import MapConfig
from groundmap.odometry.gnss import GnssConfig
from groundmap.odometry.stereo import OdometryConfig
from groundmap.stereo.config import AUTO, StereoConfig
from groundmap.yamlio import load_yaml

#: The stereo stage of a run: the native ground-band matcher (docs/stereo.md "Native SGM": 4x less CPU than
#: OpenCV SGBM_3WAY at 1600x1200 with ground and obstacle bad-2 no worse). ``stereo.backend: opencv-sgbm`` with
#: ``stereo.ground_band: false`` selects the previous default.
#: The depth limit and the search follow from the rig (docs/stereo.md "Mount geometry", issue 17), and rows that
#: cannot contribute to the map (above the horizon, beyond the depth limit) are not matched (``ground_roi``): the
#: rover's runs are unchanged (it has no such row; its limit stays 5 m, its search 0..64 px), a car gets 47 m.
PIPELINE_STEREO = StereoConfig(
    backend="native-sgm", ground_band=True, ground_roi=True, max_depth_m=AUTO, max_disparity_px=AUTO
)


@dataclass(frozen=True)
class RunConfig:
    """The loop itself. stereo_every: use every n-th stereo pair (1 = all). max_stereo_frames: stop after that
    many (None = all). figures: write PNG figures and the HTML report. cloud: write cloud.ply. concurrent:
    decode and match the next stereo pairs in a worker thread while the main thread does odometry, fusion and
    mapping (same outputs as false, which runs one stage at a time)."""

    stereo_every: int = 1
    max_stereo_frames: int | None = None
    figures: bool = True
    cloud: bool = True
    concurrent: bool = True

    def __post_init__(self) -> None:
        if self.stereo_every < 1:
            raise ConfigError(f"run.stereo_every must be >= 1, got {self.stereo_every}")


@dataclass(frozen=True)
class PipelineConfig:
    """All sections of a run. ``PipelineConfig.load(path)`` reads YAML; ``save`` writes the effective config."""

    stereo: StereoConfig = field(default_factory=lambda: PIPELINE_STEREO)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    map: MapConfig = field(default_factory=MapConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    run: RunConfig = field(default_factory=RunConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)

    @classmethod
    def from_dict(cls, data: Any, where: str = "config") -> PipelineConfig:
        """Sections and keys of ``data`` over this class's defaults: a section given in part keeps the run's
        defaults for the rest (the stereo section's are :data:`PIPELINE_STEREO`, not ``StereoConfig()``'s)."""
        if isinstance(data, dict):
            data = merge_dicts(cls().to_dict(), data)
        return section_from_dict(cls, data, where)

    def to_dict(self) -> dict[str, Any]:
        return section_to_dict(self)

    def updated(self, changes: dict[str, Any], where: str) -> PipelineConfig:
        """This configuration with the sections / keys of ``changes`` (nested mappings) replaced."""
        try:
            return PipelineConfig.from_dict(merge_dicts(self.to_dict(), changes), where)
        except ConfigError as err:
            moved = [f"{old} is now {new}" for old, new in MOVED_KEYS.items() if _has(changes, old)]
            if moved:
                raise ConfigError(f"{err} ({'; '.join(moved)}: docs/configuration.md)") from err
            raise

    @classmethod
    def load(cls, path: str | Path, base: PipelineConfig | None = None) -> PipelineConfig:
        """A YAML file's sections over ``base`` (default: the defaults)."""
        path = Path(path)
        data = read_yaml(path)
        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of sections, got {type(data).__name__}")
        return (base or cls()).updated(data or {}, str(path))

    def save(self, path: str | Path) -> None:
        atomic_write_text(
            Path(path),
            "# effective groundmap configuration (defaults filled in)\n"
            + yaml.safe_dump(self.to_dict(), sort_keys=False),
        )


# Keys of configurations written before issue 14 (one home per default) and where they live now.
MOVED_KEYS: dict[str, str] = {
    **{f"estimation.{k}": f"estimation.patch.{k}" for k in ("frames_per_patch", "emit", "min_speed_mps")},
    **{
        f"estimation.{k}": f"estimation.detector.feature.{k} and .combined.{k}"
        for k in ("drift", "threshold", "reference", "adapt")
    },
    "estimation.clip": "estimation.detector.feature.clip",
    "estimation.combined_clip": "estimation.detector.combined.clip",
    "fusion.footprint_length_m": "estimation.patch.footprint_length_m",
    "fusion.footprint_width_m": "estimation.patch.footprint_width_m",
    "odometry.keyframe_min_flow_px": "odometry.keyframe_min_flow_frac (a fraction of the image width: px / width)",
}


def _has(data: dict[str, Any], dotted: str) -> bool:
    node: Any = data
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def merge_dicts(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``changes`` applied key by key, recursing into mappings present in both."""
    out = dict(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_dicts(out[key], value)
        else:
            out[key] = value
    return out


def parse_assignment(text: str) -> dict[str, Any]:
    """``"estimation.detector.feature.threshold=10"`` -> nested mapping; the value is read as YAML."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set {text!r}: expected SECTION.KEY=VALUE, e.g. estimation.patch.frames_per_patch=2")
    try:
        parsed = load_yaml(value)
    except yaml.YAMLError as err:
        raise ConfigError(f"--set {text!r}: the value is not valid YAML ({err})") from err
    out: dict[str, Any] = {}
    node = out
    parts = key.strip().split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = parsed
    return out


def configuration_doc() -> str:
    """docs/configuration.md, generated from the section dataclasses (a test keeps the file in sync)."""
    defaults = PipelineConfig()
    d = defaults.to_dict()
    lines = [
        "# Configuration of `groundmap run`",
        "",
        "`groundmap run REC --out OUT --config cfg.yaml` reads a YAML file of sections; every key is optional and",
        "unknown keys are refused (a typo must not silently fall back to a default). `--preset NAME` starts from a",
        "named set of values (`groundmap.presets`), `--set SECTION.KEY=VALUE` changes one key on top. The effective",
        "configuration, with every default filled in, is written to `OUT/config.yaml`: copy it to start your own.",
        "Each default is written once, in its section's dataclass; this page is generated from them",
        "(`groundmap.pipeline_config.configuration_doc()`).",
        "",
        "Example: coarser layers, every second stereo pair, a geo-referenced map:",
        "",
        "```yaml",
        "map:",
        "  cell_m: 0.05",
        "  origin: {crs: 'EPSG:32633', easting_m: 512345.0, northing_m: 4567890.0, heading_deg: 90.0}",
        "run:",
        "  stereo_every: 2",
        "```",
        "",
        "## Sections and their defaults",
        "",
    ]
    for f in dataclasses.fields(PipelineConfig):
        section = getattr(defaults, f.name)
        cls = type(section)
        lines += [
            f"### `{f.name}`",
            "",
            "```",
            (cls.__doc__ or "").strip(),
            "```",
            "",
            "```yaml",
            yaml.safe_dump({f.name: d[f.name]}, sort_keys=False).rstrip(),
            "```",
            "",
        ]
        for sub in dataclasses.fields(cls):
            value = getattr(section, sub.name)
            if dataclasses.is_dataclass(value):
                lines += [f"#### `{f.name}.{sub.name}`", "", "```", (type(value).__doc__ or "").strip(), "```", ""]
    return "\n".join(lines) + "\n"
