"""groundmap.odometry: stereo visual odometry (StereoScan-style, own implementation) and its synthetic test bed."""

from groundmap.odometry.stereo import (
    MotionSource,
    OdometryConfig,
    OdometryStatus,
    OdometryStep,
    StereoOdometry,
)
from groundmap.odometry.synthetic import SyntheticScene, SyntheticSequence

__all__ = [
    "MotionSource",
    "OdometryConfig",
    "OdometryStatus",
    "OdometryStep",
    "StereoOdometry",
    "SyntheticScene",
    "SyntheticSequence",
]
