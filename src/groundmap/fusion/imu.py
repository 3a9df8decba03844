"""IMU gravity compensation: specific force in the IMU frame -> dynamic acceleration in the Earth frame.

The paper (Milella, Reina & Nielsen 2019, Eqs 1-2) rotates each accelerometer reading into the Earth frame
with the IMU's orientation quaternion, ``a_E = q (0, a) q^-1``, and removes gravity, ``a_E^d = a_E - g``.

Sign convention implemented here
--------------------------------
An accelerometer measures *specific force*, ``f = a - g_vec``, where ``a`` is the kinematic acceleration and
``g_vec = [0, 0, -9.81] m/s^2`` the gravitational acceleration (Earth frame z up). A level IMU at rest therefore
reads ``f = [0, 0, +9.81]`` (the ROS ``sensor_msgs/Imu`` convention, and what the x-IMU and the BorealTC Husky
IMU report). The dynamic acceleration is ``a = f + g_vec = R f - [0, 0, 9.81]``: zero at rest.

Read literally with ``g = [0, 0, -9.81]``, Eq 2 would give ``a_E - g = R f + [0, 0, 9.81]``, i.e. +19.62 m/s^2
at rest, which is not a dynamic acceleration. Eq 2 is consistent only if ``g`` there denotes the reading of the
sensor at rest (``+9.81`` up), which is what we subtract. So this module implements
``a_E^d = R(earth_from_imu) f - [0, 0, +gravity_mps2]``.

When the IMU gives no orientation, the attitude is estimated with x-io's Fusion AHRS (``imufusion``, the same
algorithm family as the x-IMU's on-board filter) from gyroscope and accelerometer; the yaw it drifts in does
not affect the vertical component.

Everything here is a pure function over arrays; no I/O.
"""

from __future__ import annotations

from typing import Any

import imufusion
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from groundmap.errors import InputError
from groundmap.geometry import check_array, rotation_from_quat_wxyz
from groundmap.types import FloatArray

GRAVITY_MPS2 = 9.81
DEG_PER_RAD = 180.0 / np.pi

__all__ = [
    "GRAVITY_MPS2",
    "AttitudeFilter",
    "dynamic_acceleration_earth",
    "estimate_attitude_wxyz",
    "vertical_dynamic_acceleration",
]


def _check_stamps(t_ns: Any, n: int, name: str = "t_ns") -> npt.NDArray[np.int64]:
    t = np.asarray(t_ns)
    if t.ndim != 1 or t.size != n:
        raise InputError(f"{name}: expected shape ({n},), got {t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        raise InputError(f"{name}: must be integer nanoseconds, got dtype {t.dtype}")
    t = t.astype(np.int64)
    if n > 1 and np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise InputError(f"{name}: stamps not strictly increasing at index {i + 1} ({t[i]} -> {t[i + 1]})")
    return t


def dynamic_acceleration_earth(
    accel_mps2: npt.ArrayLike, quat_wxyz: npt.ArrayLike, gravity_mps2: float = GRAVITY_MPS2
) -> FloatArray:
    """Dynamic acceleration in the Earth frame (paper Eqs 1-2, sign convention in the module docstring).

    Args:
        accel_mps2: (N, 3) float64 specific force in the IMU frame, m/s^2, including gravity (+9.81 up at rest).
        quat_wxyz: (N, 4) orientation ``earth_from_imu`` as w, x, y, z quaternions (normalised here).
        gravity_mps2: magnitude of gravity removed from the Earth-frame z axis.

    Returns:
        (N, 3) float64 dynamic acceleration in the Earth frame (z up), m/s^2; zero for an IMU at rest.
    """
    f = check_array(accel_mps2, (None, 3), "accel_mps2")
    q = check_array(quat_wxyz, (f.shape[0], 4), "quat_wxyz")
    if not np.all(np.isfinite(f)):
        raise InputError("accel_mps2: contains non-finite values")
    if f.shape[0] == 0:
        return np.zeros((0, 3))
    a_earth = rotation_from_quat_wxyz(q).apply(f)
    a_earth[:, 2] -= float(gravity_mps2)
    return np.asarray(a_earth, dtype=np.float64)


class AttitudeFilter:
    """Streaming attitude ``earth_from_imu`` with x-io's Fusion AHRS (``imufusion``): feed chunks in stamp order.

    The filter starts from the mean accelerometer reading over the first ``init_window_s`` of the first chunk
    (initial tilt from gravity, heading 0; one reading alone is too noisy on a vibrating vehicle), then runs with
    the per-sample period taken from the stamps, in the NWU convention (z up), without magnetometer. Fed the whole
    stream in one chunk it is :func:`estimate_attitude_wxyz`.

    Args:
        gain: Fusion AHRS gain (weight of the accelerometer correction; x-io's default is 0.5).
        acceleration_rejection_deg: accelerometer readings further than this from gravity are ignored. The
            default (90) disables rejection: on a vibrating ground vehicle the readings are routinely 10-20 deg
            off gravity, and rejecting them leaves the filter on the gyroscope alone.
        rejection_timeout_s: after this long of ignored readings the filter recovers on the accelerometer.
        rate_hz: nominal sample rate for the filter's settings (None: from the first chunk's stamps).
    """

    def __init__(
        self,
        *,
        gain: float = 0.5,
        acceleration_rejection_deg: float = 90.0,
        rejection_timeout_s: float = 5.0,
        init_window_s: float = 1.0,
        gravity_mps2: float = GRAVITY_MPS2,
        rate_hz: float | None = None,
    ) -> None:
        self.gain = float(gain)
        self.acceleration_rejection_deg = float(acceleration_rejection_deg)
        self.rejection_timeout_s = float(rejection_timeout_s)
        self.init_window_s = float(init_window_s)
        self.gravity_mps2 = float(gravity_mps2)
        self.rate_hz = rate_hz
        self._ahrs: Any = None
        self._last_t: int | None = None

    def _start(self, t: npt.NDArray[np.int64], f: FloatArray) -> None:
        rate_hz = self.rate_hz
        if rate_hz is None:
            rate_hz = 1.0 / (float(np.median(np.diff(t))) * 1e-9) if t.size > 1 else 100.0
        ahrs = imufusion.Ahrs()
        ahrs.set_settings(
            imufusion.AhrsSettings(
                sample_rate=rate_hz,
                convention=imufusion.CONVENTION_NWU,
                gain=self.gain,
                gyroscope_range=2000.0,
                acceleration_rejection=self.acceleration_rejection_deg,
                magnetic_rejection=0.0,
                rejection_timeout=max(1.0, self.rejection_timeout_s * rate_hz),
            )
        )
        n_init = max(1, int(np.searchsorted(t, t[0] + int(self.init_window_s * 1e9))))
        ahrs.set_quaternion(_tilt_quat_wxyz(f[:n_init].mean(axis=0)).astype(np.float32))
        ahrs.skip_startup()
        self._ahrs = ahrs

    def update(self, t_ns: npt.ArrayLike, gyro_radps: npt.ArrayLike, accel_mps2: npt.ArrayLike) -> FloatArray:
        """(N,) int64 stamps, (N, 3) rad/s, (N, 3) m/s^2 specific force -> (N, 4) wxyz quaternions (w >= 0)."""
        f = check_array(accel_mps2, (None, 3), "accel_mps2")
        n = f.shape[0]
        w = check_array(gyro_radps, (n, 3), "gyro_radps")
        t = _check_stamps(t_ns, n)
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(w))):
            raise InputError("gyro_radps / accel_mps2: contain non-finite values")
        out = np.zeros((n, 4))
        if n == 0:
            return out
        if self._last_t is not None and int(t[0]) <= self._last_t:
            raise InputError(f"AttitudeFilter.update: stamps must continue after {self._last_t} ns, got {t[0]}")
        gyro_dps = w * DEG_PER_RAD
        accel_g = f / self.gravity_mps2
        start = 0
        if self._ahrs is None:
            self._start(t, f)
            start = 1
        ahrs = self._ahrs
        if start:
            out[0] = ahrs.get_quaternion()
        prev = self._last_t if self._last_t is not None else int(t[0])
        for i in range(start, n):
            ahrs.set_sample_period(float(int(t[i]) - (prev if i == 0 else int(t[i - 1]))) * 1e-9)
            ahrs.update_no_magnetometer(gyro_dps[i], accel_g[i])
            out[i] = ahrs.get_quaternion()
        self._last_t = int(t[-1])
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        out[out[:, 0] < 0] *= -1.0
        return out


def estimate_attitude_wxyz(
    t_ns: npt.ArrayLike,
    gyro_radps: npt.ArrayLike,
    accel_mps2: npt.ArrayLike,
    *,
    gain: float = 0.5,
    acceleration_rejection_deg: float = 90.0,
    rejection_timeout_s: float = 5.0,
    init_window_s: float = 1.0,
    gravity_mps2: float = GRAVITY_MPS2,
) -> FloatArray:
    """Attitude ``earth_from_imu`` of a whole IMU stream: :class:`AttitudeFilter` fed in one chunk.

    Args:
        t_ns: (N,) int64 strictly increasing stamps, ns.
        gyro_radps: (N, 3) angular rate in the IMU frame, rad/s.
        accel_mps2: (N, 3) specific force in the IMU frame, m/s^2, including gravity.
        gain, acceleration_rejection_deg, rejection_timeout_s, init_window_s: see :class:`AttitudeFilter`.

    Returns:
        (N, 4) float64 quaternions w, x, y, z (``earth_from_imu``, w >= 0).
    """
    return AttitudeFilter(
        gain=gain,
        acceleration_rejection_deg=acceleration_rejection_deg,
        rejection_timeout_s=rejection_timeout_s,
        init_window_s=init_window_s,
        gravity_mps2=gravity_mps2,
    ).update(t_ns, gyro_radps, accel_mps2)


def _tilt_quat_wxyz(f: FloatArray) -> FloatArray:
    """The smallest rotation taking the IMU's measured 'up' (specific force direction) to Earth z."""
    norm = float(np.linalg.norm(f))
    if norm < 1e-6:
        return np.array([1.0, 0.0, 0.0, 0.0])
    rot, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [f / norm])
    x, y, z, w = rot.as_quat()
    return np.array([w, x, y, z])


def vertical_dynamic_acceleration(
    t_ns: npt.ArrayLike,
    accel_mps2: npt.ArrayLike,
    *,
    quat_wxyz: npt.ArrayLike | None = None,
    gyro_radps: npt.ArrayLike | None = None,
    gravity_mps2: float = GRAVITY_MPS2,
    ahrs_gain: float = 0.5,
) -> FloatArray:
    """Vertical (Earth z, up) dynamic acceleration of the IMU, m/s^2, shape (N,) float64.

    Uses the IMU's own quaternion when given (``quat_wxyz``, ``earth_from_imu``, (N, 4)); otherwise estimates
    the attitude from ``gyro_radps`` (N, 3, rad/s) and the accelerometer with :func:`estimate_attitude_wxyz`.
    ``accel_mps2`` is (N, 3) specific force including gravity; ``t_ns`` (N,) int64 strictly increasing.
    """
    f = check_array(accel_mps2, (None, 3), "accel_mps2")
    _check_stamps(t_ns, f.shape[0])
    if quat_wxyz is None:
        if gyro_radps is None:
            raise InputError(
                "vertical_dynamic_acceleration: the IMU gives no quaternion, so gyro_radps is needed "
                "to estimate the attitude (pass quat_wxyz or gyro_radps)"
            )
        quat_wxyz = estimate_attitude_wxyz(t_ns, gyro_radps, f, gain=ahrs_gain, gravity_mps2=gravity_mps2)
    return dynamic_acceleration_earth(f, quat_wxyz, gravity_mps2)[:, 2].copy()
