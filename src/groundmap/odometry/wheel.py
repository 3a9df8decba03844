"""Wheel odometry: the planar trajectory a differential / skid-steer vehicle's wheel speeds dead-reckon."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.geometry import Trajectory, check_array, check_transform


def wheel_odometry(
    t_ns: npt.ArrayLike,
    speed_left_mps: npt.ArrayLike,
    speed_right_mps: npt.ArrayLike,
    *,
    track_m: float,
    start: npt.ArrayLike | None = None,
) -> Trajectory:
    """Dead-reckoned planar trajectory of a differential / skid-steer vehicle from its wheel speeds.

    Forward speed ``(vl + vr) / 2``, yaw rate ``(vr - vl) / track_m`` (both held over each interval, Euler
    integration). Args: (K,) int64 stamps, (K,) left / right wheel ground speeds in m/s, the effective track
    width in m, and an optional (4, 4) start pose. Returns the ``world_from_vehicle`` trajectory (z = 0 plane).
    """
    t = np.asarray(t_ns)
    if t.ndim != 1 or t.size < 2 or not np.issubdtype(t.dtype, np.integer):
        raise InputError(f"wheel_odometry: t_ns must be (K >= 2,) integer ns, got shape {t.shape} dtype {t.dtype}")
    vl = check_array(speed_left_mps, (t.size,), "speed_left_mps")
    vr = check_array(speed_right_mps, (t.size,), "speed_right_mps")
    if not track_m > 0:
        raise InputError(f"wheel_odometry: track_m must be > 0, got {track_m}")
    dt = np.diff(t.astype(np.int64)).astype(np.float64) * 1e-9
    v = 0.5 * (vl + vr)[:-1]
    w = ((vr - vl) / track_m)[:-1]
    yaw = np.concatenate([[0.0], np.cumsum(w * dt)])
    x = np.concatenate([[0.0], np.cumsum(v * np.cos(yaw[:-1]) * dt)])
    y = np.concatenate([[0.0], np.cumsum(v * np.sin(yaw[:-1]) * dt)])
    T = np.zeros((t.size, 4, 4))
    c, s = np.cos(yaw), np.sin(yaw)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 2, 2] = T[:, 3, 3] = 1.0
    T[:, 0, 3], T[:, 1, 3] = x, y
    if start is not None:
        T = check_transform(start, "start") @ T
    return Trajectory(t.astype(np.int64), T)
