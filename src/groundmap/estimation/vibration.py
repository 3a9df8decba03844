"""The IMU-only path: vibration patches from an IMU and external odometry (no stereo).

Pose-only frames are cut from the odometry by distance travelled (:func:`frames_from_trajectory`), so patches
have the same ground length as the stereo pipeline's (``frames_per_patch`` x ``spacing_m`` + the footprint),
and are fed to the same :class:`PatchBuilder` as the pipeline's stereo frames, in stamp order.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.estimation.patches import Patch, PatchBuilder, PatchConfig, frames_from_trajectory
from groundmap.geometry import Trajectory

#: The paper's frame spacing: 0.8 m/s at 7.5 Hz.
PAPER_FRAME_SPACING_M = 0.8 / 7.5


def vibration_patches(imu_t_ns: npt.ArrayLike, accel_z_mps2: npt.ArrayLike, trajectory: Trajectory, *,
                      spacing_m: float = PAPER_FRAME_SPACING_M, config: PatchConfig | None = None) -> list[Patch]:
    """Patches (with only the vibration feature) from an IMU stream located on an external trajectory.

    Args:
        imu_t_ns: (M,) int64 IMU stamps, increasing, on the trajectory's clock.
        accel_z_mps2: (M,) vertical dynamic acceleration, m/s^2 (``groundmap.fusion.imu``).
        trajectory: ``world_from_vehicle`` from external odometry (wheel odometry, GNSS/INS).
        spacing_m: distance travelled between two pose-only frames.
        config: patch geometry; ``min_speed_mps`` drops IMU samples taken while (nearly) standing still.

    Returns:
        The emitted patches in order, the completed ones still waiting at the end included.
    """
    t = np.asarray(imu_t_ns)
    a = np.asarray(accel_z_mps2, dtype=np.float64)
    if t.ndim != 1 or a.shape != t.shape or not np.issubdtype(t.dtype, np.integer):
        raise InputError(f"vibration_patches: expected (M,) int ns stamps and (M,) accelerations, got "
                         f"{t.shape} {t.dtype} and {a.shape}")
    frame_t, frame_T = frames_from_trajectory(trajectory, spacing_m)
    builder = PatchBuilder(config)
    out: list[Patch] = []
    cut = np.searchsorted(t, frame_t, side="left")
    prev = 0
    for k in range(frame_t.size):
        builder.add_imu(t[prev:cut[k]], a[prev:cut[k]])
        prev = int(cut[k])
        out += builder.add_frame(int(frame_t[k]), frame_T[k])
    builder.add_imu(t[prev:], a[prev:])
    out += builder.finish()
    return out


class SpeedGate:
    """Tells the change detector when the vehicle speed has changed enough to restart it.

    The vibration a ground excites grows with speed (on BorealTC asphalt the RMS vertical acceleration is
    about 0.34 m/s^2 at 0.23 m/s and 1.0 m/s^2 at 0.79 m/s), so a CUSUM that learnt its reference at one speed
    alarms on a change of speed as if the ground had changed. ``update(speed_mps)`` returns True when the
    patch speed differs from the mean speed of the patches since the last restart by more than
    ``tolerance`` (relative); that patch then opens a new speed segment. NaN speeds are ignored.
    """

    def __init__(self, tolerance: float = 0.25) -> None:
        if not tolerance > 0:
            raise InputError(f"speed tolerance must be > 0, got {tolerance}")
        self.tolerance = float(tolerance)
        self._sum = 0.0
        self._n = 0

    def update(self, speed_mps: float) -> bool:
        v = float(speed_mps)
        if not np.isfinite(v):
            return False
        if self._n and abs(v - self._sum / self._n) > self.tolerance * max(self._sum / self._n, 1e-6):
            self._sum, self._n = v, 1
            return True
        self._sum += v
        self._n += 1
        return False


def speed_restarts(speed_mps: npt.ArrayLike, tolerance: float = 0.25) -> npt.NDArray[np.bool_]:
    """(P,) bool: the patches before which a :class:`SpeedGate` restarts the detector (offline helper)."""
    gate = SpeedGate(tolerance)
    return np.array([gate.update(v) for v in np.asarray(speed_mps, dtype=np.float64).ravel()], dtype=bool)
