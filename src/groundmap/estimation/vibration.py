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
