"""Typed configuration of a run: one frozen section per stage, optional YAML, defaults written once.

Each stage owns its section's dataclass (``StereoConfig`` in ``groundmap.stereo.config``, ``OdometryConfig`` in
``groundmap.odometry``...); this module composes them into :class:`PipelineConfig`, loads a YAML file with
unknown keys refused (a typo must not silently fall back to a default), and writes the effective configuration
next to every result.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

from groundmap.errors import ConfigError

T = TypeVar("T")


def section_from_dict(cls: type[T], data: Any, where: str) -> T:
    """Build the dataclass ``cls`` from a mapping; unknown keys and wrong types are ConfigErrors naming the key."""
    if data is None:
        return cls()
    if dataclasses.is_dataclass(data) and isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    if hasattr(cls, "from_dict") and cls.__dict__.get("from_dict") is not None:
        try:
            return cls.from_dict(data, where)  # type: ignore[attr-defined, no-any-return]
        except TypeError:
            return cls.from_dict(data)  # type: ignore[attr-defined, no-any-return]
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in data.items():
        kwargs[key] = _coerce(value, hints.get(key, Any), f"{where}.{key}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {err}") from err


def _coerce(value: Any, hint: Any, where: str) -> Any:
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
                return _coerce(value, a, where)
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
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        return section_from_dict(hint, value, where)
    return value


def section_to_dict(section: Any) -> dict[str, Any]:
    if hasattr(section, "to_dict"):
        return dict(section.to_dict())
    out: dict[str, Any] = {}
    for f in dataclasses.fields(section):
        v = getattr(section, f.name)
        if dataclasses.is_dataclass(v):
            v = section_to_dict(v)
        elif isinstance(v, tuple):
            v = list(v)
        elif hasattr(v, "value") and not isinstance(v, int | float | str):
            v = v.value
        out[f.name] = v
    return out


@dataclass(frozen=True)
class OriginConfig:
    """Geo-reference of the map: a projected CRS and where the world origin is on it (None = local frame)."""

    crs: str = ""
    easting_m: float = 0.0
    northing_m: float = 0.0
    heading_deg: float = 90.0  # compass heading of the world x axis (the vehicle's initial forward direction)


@dataclass(frozen=True)
class MapConfig:
    """Point map and top-view layers.

    cell_m: layer cell edge (m). merge_cell_m: box-grid merge cell (pcmerge gridStep, m). margin_m: border
    around the mapped area. corridor_half_width_m: half width of the driven corridor used for coverage figures.
    elevation_statistic: mean | max | min per cell.
    """

    cell_m: float = 0.02
    merge_cell_m: float = 0.02
    margin_m: float = 0.2
    elevation_statistic: str = "mean"
    corridor_half_width_m: float = 0.35
    origin: OriginConfig | None = None

    def __post_init__(self) -> None:
        if not self.cell_m > 0 or not self.merge_cell_m > 0:
            raise ConfigError(f"map: cell_m and merge_cell_m must be > 0, got {self.cell_m}, {self.merge_cell_m}")
        if self.elevation_statistic not in ("mean", "max", "min"):
            raise ConfigError(f"map.elevation_statistic: mean, max or min, got {self.elevation_statistic!r}")


@dataclass(frozen=True)
class FusionConfig:
    """Thermal, VIS-NIR and vibration association.

    thermal_tolerance_ms: a thermal frame is used for a stereo frame within this time (nearest wins).
    thermal_max_depth_m: stereo points farther than this from the thermal camera (along its axis) get no
      temperature from that frame: a thermal pixel covers more ground far away, and the same ground is seen
      again, sharper, from nearer a few frames later (null = no limit).
    visnir_tolerance_ms: a VIS-NIR line is placed with the nearest stereo frame within this time.
    visnir_band_px: only stereo points within this many rows of the scan line's image are searched for the
      line's points (the motion between a line and its frame moves the line by far less at rover speeds).
    ndvi_red_nm / ndvi_nir_nm / ndvi_width_nm: NDVI centre bands and averaging window (0 = nearest band).
    footprint_length_m / footprint_width_m: the chassis footprint under which IMU samples are placed.
    """

    thermal_tolerance_ms: float = 40.0
    thermal_max_depth_m: float | None = 2.0
    visnir_tolerance_ms: float = 100.0
    visnir_band_px: float = 60.0
    ndvi_red_nm: float = 670.0
    ndvi_nir_nm: float = 800.0
    ndvi_width_nm: float = 10.0
    footprint_length_m: float = 0.54
    footprint_width_m: float = 0.70


@dataclass(frozen=True)
class RunConfig:
    """The loop itself. stereo_every: use every n-th stereo pair (1 = all). max_stereo_frames: stop after that
    many (None = all). figures: write PNG figures and the HTML report. cloud: write cloud.ply."""

    stereo_every: int = 1
    max_stereo_frames: int | None = None
    figures: bool = True
    cloud: bool = True

    def __post_init__(self) -> None:
        if self.stereo_every < 1:
            raise ConfigError(f"run.stereo_every must be >= 1, got {self.stereo_every}")


@dataclass(frozen=True)
class EstimationConfig:
    """Ground patches and CUSUM change detection (paper: "Multi-modal ground estimation").

    frames_per_patch: stereo frames stitched into one patch (paper: 4). emit: footprint-left (the vehicle has
    left the patch; the issue's rule) or imu-complete (its IMU window closed). min_speed_mps: IMU samples taken
    slower than this are not used. pose_spacing_m: distance between pose-only frames when there is no stereo.
    drift / threshold / reference / adapt / clip: per-feature CUSUM (units of the reference sigma);
    combined_clip: clip of the standardised errors in the group and all-feature tests.
    max_delay_s: scoring window (an alarm this soon after a true change detects it).

    Threshold 8 with a 6-patch reference (not the textbook 5 / 10): on simulated 14 s grass-to-paved runs (seeds 0,
    11, 23) grass alone varies enough (dry tufts, soil, slow temperature drift) that h = 5 raised an alarm before
    the change on 2 of 3 runs; h = 8 raised none, at the cost of the vibration group flagging 2.4 s after the
    change on seed 23. On the demo's seed 7 every group flags 0.8-1.4 s after the change (docs/estimation.md).
    """

    frames_per_patch: int = 4
    emit: str = "footprint-left"
    min_speed_mps: float = 0.0
    pose_spacing_m: float = 0.8 / 7.5
    drift: float = 0.5
    threshold: float = 8.0
    reference: int = 6
    adapt: bool = False
    clip: float = float("inf")
    combined_clip: float = 5.0
    max_delay_s: float = 5.0

    def __post_init__(self) -> None:
        if self.emit not in ("footprint-left", "imu-complete"):
            raise ConfigError(f"estimation.emit: footprint-left or imu-complete, got {self.emit!r}")
        if self.frames_per_patch < 1:
            raise ConfigError(f"estimation.frames_per_patch must be >= 1, got {self.frames_per_patch}")

    def patch_config(self, footprint_length_m: float, footprint_width_m: float) -> Any:
        from groundmap.estimation import EmitRule, PatchConfig

        return PatchConfig(frames_per_patch=self.frames_per_patch, footprint_length_m=footprint_length_m,
                           footprint_width_m=footprint_width_m, min_speed_mps=self.min_speed_mps,
                           emit=EmitRule(self.emit))

    def detector_config(self) -> Any:
        from groundmap.estimation import CusumConfig, DetectorConfig

        f = CusumConfig(drift=self.drift, threshold=self.threshold, reference=self.reference, adapt=self.adapt,
                        clip=self.clip)
        c = CusumConfig(drift=self.drift, threshold=self.threshold, reference=self.reference, adapt=self.adapt,
                        clip=self.combined_clip)
        return DetectorConfig(feature=f, combined=c)


def _stereo_default() -> Any:
    from groundmap.stereo.config import StereoConfig

    return StereoConfig()


def _odometry_default() -> Any:
    from groundmap.odometry.stereo import OdometryConfig

    return OdometryConfig()


@dataclass(frozen=True)
class PipelineConfig:
    """All sections of a run. ``PipelineConfig.load(path)`` reads YAML; ``save`` writes the effective config."""

    stereo: Any = field(default_factory=_stereo_default)
    odometry: Any = field(default_factory=_odometry_default)
    map: MapConfig = field(default_factory=MapConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    run: RunConfig = field(default_factory=RunConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)

    @classmethod
    def from_dict(cls, data: Any, where: str = "config") -> PipelineConfig:
        from groundmap.odometry.stereo import OdometryConfig
        from groundmap.stereo.config import StereoConfig

        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected a mapping of sections, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{where}: unknown section(s) {unknown}; known: {sorted(known)}")
        return cls(
            stereo=section_from_dict(StereoConfig, data.get("stereo"), f"{where}.stereo"),
            odometry=section_from_dict(OdometryConfig, data.get("odometry"), f"{where}.odometry"),
            map=section_from_dict(MapConfig, data.get("map"), f"{where}.map"),
            fusion=section_from_dict(FusionConfig, data.get("fusion"), f"{where}.fusion"),
            run=section_from_dict(RunConfig, data.get("run"), f"{where}.run"),
            estimation=section_from_dict(EstimationConfig, data.get("estimation"), f"{where}.estimation"),
        )

    def to_dict(self) -> dict[str, Any]:
        return {"stereo": section_to_dict(self.stereo), "odometry": section_to_dict(self.odometry),
                "map": section_to_dict(self.map), "fusion": section_to_dict(self.fusion),
                "run": section_to_dict(self.run), "estimation": section_to_dict(self.estimation)}

    @classmethod
    def load(cls, path: str | Path) -> PipelineConfig:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: configuration file does not exist")
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError) as err:
            raise ConfigError(f"{path}: cannot read configuration ({err})") from err
        try:
            return cls.from_dict(data, where=str(path))
        except ConfigError:
            raise
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{path}: {err}") from err

    def save(self, path: str | Path) -> None:
        from groundmap.io.atomic import atomic_write_text

        atomic_write_text(Path(path), "# effective groundmap configuration (defaults filled in)\n"
                          + yaml.safe_dump(self.to_dict(), sort_keys=False))


def configuration_doc() -> str:
    """docs/configuration.md, generated from the section dataclasses (a test keeps the file in sync)."""
    from groundmap.odometry.stereo import OdometryConfig
    from groundmap.stereo.config import StereoConfig

    d = PipelineConfig().to_dict()
    lines = [
        "# Configuration of `groundmap run`", "",
        "`groundmap run REC --out OUT --config cfg.yaml` reads a YAML file of sections; every key is optional and",
        "unknown keys are refused (a typo must not silently fall back to a default). The effective configuration,",
        "with every default filled in, is written to `OUT/config.yaml`: copy it to start your own. Each default is",
        "written once, in its section's dataclass; this page is generated from them",
        "(`groundmap.config.configuration_doc()`).", "",
        "Example: coarser layers, every second stereo pair, a geo-referenced map:", "", "```yaml",
        "map:", "  cell_m: 0.05",
        "  origin: {crs: 'EPSG:32633', easting_m: 512345.0, northing_m: 4567890.0, heading_deg: 90.0}",
        "run:", "  stereo_every: 2", "```", "", "## Sections and their defaults", ""]
    sections = (("stereo", StereoConfig), ("odometry", OdometryConfig), ("map", MapConfig), ("fusion", FusionConfig),
                ("run", RunConfig), ("estimation", EstimationConfig))
    for name, cls in sections:
        lines += [f"### `{name}`", "", "```", (cls.__doc__ or "").strip(), "```", "", "```yaml",
                  yaml.safe_dump({name: d[name]}, sort_keys=False).rstrip(), "```", ""]
    return "\n".join(lines) + "\n"
