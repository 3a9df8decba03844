"""The estimation stage's configuration section: how patches are cut, what the vibration test watches, CUSUM.

Each parameter's default is written once, in the dataclass that uses it (:class:`PatchConfig`,
:class:`VibrationDetection`, :class:`CusumConfig` via :class:`DetectorConfig`); this section only composes them
with the few values that belong to the run of the stage. Named sets of other values (the paper's, BorealTC's)
are in :mod:`groundmap.presets`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from groundmap.errors import ConfigError
from groundmap.estimation.cusum import DetectorConfig
from groundmap.estimation.patches import PatchConfig
from groundmap.estimation.vibration import PAPER_FRAME_SPACING_M, VibrationDetection


@dataclass(frozen=True)
class EstimationConfig:
    """Ground patches and CUSUM change detection (paper: "Multi-modal ground estimation").

    patch: how patches are cut (frames per patch, vehicle footprint, speed floor, when a patch is emitted).
    detector: the per-feature and the combined (group / all) CUSUM tests.
    vibration: what the vibration tests watch (default: the paper's RMS vertical acceleration).
    pose_spacing_m: distance between pose-only frames when there is no stereo (the paper's 0.8 m/s at 7.5 Hz).
    speed_tolerance: > 0 restarts the tests when the patch speed leaves its segment by more than this fraction
      (pose-only runs; 0: off).
    max_delay_s: scoring window (an alarm this soon after a true change detects it).
    min_coverage: a visual feature group enters the detectors on a patch only when at least this fraction of the
      patch region was seen by its sensor (``Patch.coverage``); 0: every patch (the paper's, before issue 20).
    """

    patch: PatchConfig = field(default_factory=PatchConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    vibration: VibrationDetection = field(default_factory=VibrationDetection)
    pose_spacing_m: float = PAPER_FRAME_SPACING_M
    speed_tolerance: float = 0.0
    max_delay_s: float = 5.0
    min_coverage: float = 0.9

    def __post_init__(self) -> None:
        if not self.pose_spacing_m > 0:
            raise ConfigError(f"estimation.pose_spacing_m must be > 0, got {self.pose_spacing_m}")
        if not self.speed_tolerance >= 0:
            raise ConfigError(f"estimation.speed_tolerance must be >= 0, got {self.speed_tolerance}")
        if not 0 <= self.min_coverage <= 1:
            raise ConfigError(f"estimation.min_coverage must be in [0, 1], got {self.min_coverage}")
        if not self.max_delay_s > 0:
            raise ConfigError(f"estimation.max_delay_s must be > 0, got {self.max_delay_s}")
