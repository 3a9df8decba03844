"""Core records and the messages a source yields (frozen dataclasses; bulk data stays numpy).

Every message carries ``t_ns``: int64 nanoseconds on the common clock (sensor stamp + the rig's clock offset
for that sensor). Images load lazily: a message read from disk holds an :class:`ImageRef` whose ``loader`` (given
by the source) decodes the file only when asked.

This module is the bottom of the package: it imports nothing from groundmap but :mod:`groundmap.errors`. The
array type aliases used across the package are defined here, once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from groundmap.errors import RecordingError

FloatArray = npt.NDArray[np.float64]
Float32Array = npt.NDArray[np.float32]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
UInt8Image = npt.NDArray[np.uint8]


class Sensor(StrEnum):
    """The streams a recording can hold; also the keys of ``Rig.clock_offsets_ns``."""

    STEREO = "stereo"
    THERMAL = "thermal"
    VISNIR = "visnir"
    IMU = "imu"
    ODOMETRY = "odometry"
    GNSS = "gnss"
    WHEELS = "wheels"


@dataclass(frozen=True, eq=False)
class ImageRef:
    """An image in memory or on disk. ``load()`` returns RGB uint8 (H, W, 3), gray uint8 (H, W) or uint16 (H, W).

    ``path`` names the file an image comes from (for messages); the source that made the reference gives the
    ``loader`` that decodes it (e.g. ``functools.partial(groundmap.io.images.read_image, path)``).
    """

    path: Path | None = None
    array: npt.NDArray[Any] | None = None
    loader: Callable[[], npt.NDArray[Any]] | None = field(default=None, repr=False)

    def load(self) -> npt.NDArray[Any]:
        if self.array is not None:
            return self.array
        if self.loader is not None:
            return self.loader()
        raise RecordingError("image reference has neither data nor a loader", self.path)

    @classmethod
    def of(cls, array: npt.NDArray[Any]) -> ImageRef:
        return cls(array=array)


@dataclass(frozen=True, eq=False)
class StereoPair:
    """Left and right images taken together (stamp of the left image). Images are raw, not rectified."""

    t_ns: int
    left: ImageRef
    right: ImageRef
    index: int = -1
    sensor: Sensor = Sensor.STEREO


@dataclass(frozen=True, eq=False)
class ThermalFrame:
    """A thermal image of 16-bit radiometric counts (convert with ``rig.thermal.radiometric``)."""

    t_ns: int
    counts: ImageRef
    index: int = -1
    sensor: Sensor = Sensor.THERMAL


@dataclass(frozen=True, eq=False)
class VisNirLine:
    """One line of the VIS-NIR scanner as its source holds it: ``values`` (n_pixels, n_bands), with reflectance
    (fraction 0..1) = ``values / scale``.

    A folder recording gives a memory-mapped view of the ENVI cube's uint16 row (nothing is read or converted
    until used); a bag or an in-memory source float32 fractions with ``scale`` 1. :attr:`reflectance` converts the
    whole line to float32; the fusion stage reads only the band groups its layers use
    (``groundmap.fusion.spectral.LayerBands``), summed in integers, so 301-band lines at 128 Hz are never
    converted to float.
    """

    t_ns: int
    values: npt.NDArray[Any]
    index: int = -1
    sensor: Sensor = Sensor.VISNIR
    scale: float = 1.0

    @property
    def reflectance(self) -> Float32Array:
        """(n_pixels, n_bands) float32 reflectance fraction (``values / scale`` in float32; no copy when the values
        already are float32 fractions)."""
        if self.values.dtype == np.float32 and self.scale == 1.0:
            return self.values
        return np.asarray(self.values, dtype=np.float32) / np.float32(self.scale)


@dataclass(frozen=True, eq=False)
class ImuSample:
    """One IMU reading in the IMU frame: angular rate (rad/s), specific force incl. gravity (m/s^2),
    and the orientation ``earth_from_imu`` as a wxyz quaternion when the IMU provides one."""

    t_ns: int
    gyro_radps: FloatArray
    accel_mps2: FloatArray
    quat_wxyz: FloatArray | None = None
    index: int = -1
    sensor: Sensor = Sensor.IMU


@dataclass(frozen=True, eq=False)
class PoseSample:
    """External odometry: ``world_from_vehicle`` at ``t_ns`` (e.g. wheel odometry, GNSS/INS)."""

    t_ns: int
    world_from_vehicle: FloatArray
    index: int = -1
    sensor: Sensor = Sensor.ODOMETRY


class FixType(StrEnum):
    """Quality of a GNSS fix, worst to best (NMEA GGA quality / ROS NavSatStatus, folded to five)."""

    NONE = "none"  # no position: the fix is kept in the stream for gap reports, never used
    SINGLE = "single"  # stand-alone code solution, ~2 m
    DGPS = "dgps"  # differential / SBAS, ~0.5 m
    RTK_FLOAT = "rtk-float"  # carrier phase, ambiguities unresolved, ~0.2 m
    RTK_FIXED = "rtk-fixed"  # carrier phase, ambiguities fixed, ~2 cm

    @property
    def rank(self) -> int:
        return list(FixType).index(self)


@dataclass(frozen=True, eq=False)
class GnssFix:
    """One GNSS position of the antenna's phase centre: WGS84 latitude/longitude (deg), ellipsoidal altitude (m),
    ``covariance_enu_m2`` the 3x3 position covariance in the local east-north-up frame (m^2; a diagonal one is
    given as a diagonal matrix), and the receiver's fix type."""

    t_ns: int
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    covariance_enu_m2: FloatArray
    fix: FixType = FixType.SINGLE
    index: int = -1
    sensor: Sensor = Sensor.GNSS


@dataclass(frozen=True, eq=False)
class WheelSample:
    """Wheel speeds (m/s, forward positive) and motor currents (A) of a skid-steer or differential drive; a value
    the platform does not report is NaN."""

    t_ns: int
    left_speed_mps: float
    right_speed_mps: float
    left_current_a: float = float("nan")
    right_current_a: float = float("nan")
    index: int = -1
    sensor: Sensor = Sensor.WHEELS


Message = StereoPair | ThermalFrame | VisNirLine | ImuSample | PoseSample | GnssFix | WheelSample


@dataclass(frozen=True, eq=False)
class ImuSeries:
    """A whole IMU stream as arrays: t_ns (N,), gyro_radps (N, 3), accel_mps2 (N, 3), quat_wxyz (N, 4) or None."""

    t_ns: IntArray
    gyro_radps: FloatArray
    accel_mps2: FloatArray
    quat_wxyz: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.t_ns.size)

    def samples(self) -> list[ImuSample]:
        q = self.quat_wxyz
        return [
            ImuSample(int(self.t_ns[i]), self.gyro_radps[i], self.accel_mps2[i], None if q is None else q[i], i)
            for i in range(len(self))
        ]
