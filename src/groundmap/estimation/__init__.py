"""groundmap.estimation: ground patches, the paper's 21 features, CUSUM change detection, scoring.

Pure algorithms over arrays (no I/O); the writers are in :mod:`groundmap.io.estimation`. See docs/estimation.md.
"""

from groundmap.estimation.cusum import (
    ChangeDetector,
    CombinedCusum,
    Cusum,
    CusumConfig,
    DetectionStep,
    DetectionTable,
    DetectorConfig,
    detect_changes,
)
from groundmap.estimation.features import (
    FEATURE_GROUPS,
    FEATURE_NAMES,
    N_FEATURES,
    FeatureVector,
    c1c2c3,
    moments,
    patch_features,
    rms,
)
from groundmap.estimation.patches import (
    EmitRule,
    Patch,
    PatchBuilder,
    PatchConfig,
    frames_from_trajectory,
    in_footprint,
)
from groundmap.estimation.table import Change, PatchTable, patch_table
from groundmap.estimation.vibration import (
    PAPER_FRAME_SPACING_M,
    SpeedGate,
    VibrationDetection,
    band_limited_acceleration,
    speed_restarts,
    vibration_patches,
    vibration_table,
)

__all__ = [
    "FEATURE_GROUPS",
    "FEATURE_NAMES",
    "N_FEATURES",
    "PAPER_FRAME_SPACING_M",
    "Change",
    "ChangeDetector",
    "CombinedCusum",
    "Cusum",
    "CusumConfig",
    "DetectionStep",
    "DetectionTable",
    "DetectorConfig",
    "EmitRule",
    "FeatureVector",
    "Patch",
    "PatchBuilder",
    "PatchConfig",
    "PatchTable",
    "SpeedGate",
    "VibrationDetection",
    "band_limited_acceleration",
    "c1c2c3",
    "detect_changes",
    "frames_from_trajectory",
    "in_footprint",
    "moments",
    "patch_features",
    "patch_table",
    "rms",
    "speed_restarts",
    "vibration_patches",
    "vibration_table",
]
