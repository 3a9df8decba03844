"""Vehicle motion: a skid-steer rover driving the scenario path at constant speed, its attitude following the
terrain under its four wheels, and heave/pitch/roll suspension dynamics excited by the terrain; the IMU it carries.

Model (docs/simulator.md): each wheel's input is the terrain height averaged over a 5 x 3 cm contact patch, split
into a slow part (zero-phase 0.25 Hz low-pass) and the micro-relief; the micro-relief is scaled by a per-material
transmissibility gain (calibrated so the RMS vertical acceleration matches the paper's measurements). The body's
heave, pitch and roll follow the wheel plane through a second-order suspension (4.5 Hz, damping 0.35).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import signal
from scipy.spatial.transform import Rotation

from groundmap.geometry import Trajectory, make_transform
from groundmap.sim.scenario import GROUND_MATERIALS, TARGET_RMS_VERTICAL_ACCEL_MPS2, Material
from groundmap.sim.terrain import Terrain
from groundmap.types import FloatArray

GRAVITY_MPS2 = 9.81
FINE_RATE_HZ = 1024.0
WHEELBASE_M = 0.40
TRACK_M = 0.60
WHEELS_IN_VEHICLE_M = np.array([[0.2, 0.3], [0.2, -0.3], [-0.2, 0.3], [-0.2, -0.3]])  # FL FR RL RR
SUSPENSION_HZ = 4.5
SUSPENSION_DAMPING = 0.35
IMU_LOWPASS_HZ = 30.0
SLOW_HZ = 0.25  # below this the body follows the terrain shape unscaled (wavelengths > 3 m at 0.8 m/s)


@dataclass(frozen=True, eq=False)
class Motion:
    """The vehicle's true motion on the fine grid (``FINE_RATE_HZ``), t relative to the run start.

    t_s (N,), world_from_vehicle (N, 4, 4), imu_accel_world_mps2 (N, 3) acceleration of the IMU point (IMU
    bandwidth: IMU_LOWPASS_HZ), imu_gyro_radps (N, 3) angular rate of the IMU frame in the IMU frame,
    world_from_imu (N, 4, 4),
    ground (N,) uint8 ground material under all four wheels (0 = mixed), gains per material.
    """

    t_s: FloatArray
    world_from_vehicle: FloatArray
    world_from_imu: FloatArray
    imu_accel_world_mps2: FloatArray
    imu_gyro_radps: FloatArray
    ground: npt.NDArray[np.uint8]
    gains: dict[int, float]

    def trajectory(self, t0_ns: int) -> Trajectory:
        t_ns = t0_ns + np.rint(self.t_s * 1e9).astype(np.int64)
        return Trajectory(t_ns, self.world_from_vehicle)

    def interpolate(self, t_s: npt.ArrayLike) -> FloatArray:
        """(M, 4, 4) world_from_vehicle at times t_s (linear position, slerp rotation)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        traj = Trajectory(np.rint(self.t_s * 1e9).astype(np.int64), self.world_from_vehicle)
        return traj.interpolate(np.rint(t * 1e9).astype(np.int64))

    def vertical_accel_at(self, t_s: npt.ArrayLike) -> FloatArray:
        return np.interp(np.asarray(t_s, dtype=np.float64), self.t_s, self.imu_accel_world_mps2[:, 2])


def _suspension(x: FloatArray, fs: float) -> FloatArray:
    w = 2 * np.pi * SUSPENSION_HZ
    z = SUSPENSION_DAMPING
    b, a = signal.bilinear([2 * z * w, w * w], [1.0, 2 * z * w, w * w], fs=fs)
    zi = signal.lfilter_zi(b, a) * x[0]
    y, _ = signal.lfilter(b, a, x, zi=zi)
    return np.asarray(y)


def _imu_average(x: FloatArray, fs: float) -> FloatArray:
    """The IMU's digital low-pass (4th-order Butterworth at IMU_LOWPASS_HZ, zero phase): the signals sampled at
    128 Hz then carry the RMS of the continuous motion (no aliasing of the paving joints' sharp bumps)."""
    b, a = signal.butter(4, IMU_LOWPASS_HZ, fs=fs)
    return np.asarray(signal.filtfilt(b, a, x, axis=0))


def simulate_motion(
    terrain: Terrain,
    duration_s: float,
    vehicle_from_imu: FloatArray,
    calibrate_iterations: int = 4,
    wheelbase_m: float = WHEELBASE_M,
    track_m: float = TRACK_M,
) -> Motion:
    """Drive the scenario path at its speed for ``duration_s`` (plus 0.5 s margins) and compute poses and IMU
    kinematics; the four wheels sit ``wheelbase_m`` x ``track_m`` apart (default: the rover's)."""
    fs = FINE_RATE_HZ
    t = np.arange(-0.5, duration_s + 0.5 + 0.5 / fs, 1.0 / fs)
    x, y, yaw = terrain.scenario.path(terrain.scenario.speed_mps * t, duration_s + 0.5)
    wheels = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * np.array([wheelbase_m / 2, track_m / 2])
    c, s = np.cos(yaw), np.sin(yaw)
    # Contact patches: 5 x 3 points over 5 cm x 3 cm around each wheel.
    px, py = np.meshgrid(np.linspace(-0.025, 0.025, 5), np.linspace(-0.015, 0.015, 3))
    patch = np.stack([px.ravel(), py.ravel()], axis=1)
    n, nw, npch = t.size, wheels.shape[0], patch.shape[0]
    local = (wheels[:, None, :] + patch[None]).reshape(-1, 2)  # (nw*npch, 2)
    wx = x[:, None] + c[:, None] * local[None, :, 0] - s[:, None] * local[None, :, 1]
    wy = y[:, None] + s[:, None] * local[None, :, 0] + c[:, None] * local[None, :, 1]
    xy = np.stack([wx.ravel(), wy.ravel()], axis=1)
    h = terrain.sample(xy)[:, 0].astype(np.float64).reshape(n, nw, npch).mean(axis=2)  # (n, 4)
    h = np.nan_to_num(h)
    centres = np.stack(
        [
            x[:, None] + c[:, None] * wheels[None, :, 0] - s[:, None] * wheels[None, :, 1],
            y[:, None] + s[:, None] * wheels[None, :, 0] + c[:, None] * wheels[None, :, 1],
        ],
        axis=-1,
    )
    wheel_mat = terrain.scenario.ground_material(centres[..., 0], centres[..., 1])  # (n, 4)
    ground = np.where(np.all(wheel_mat == wheel_mat[:, :1], axis=1), wheel_mat[:, 0], 0).astype(np.uint8)
    bl, al = signal.butter(2, SLOW_HZ, fs=fs)
    slow = signal.filtfilt(bl, al, h, axis=0)
    micro = h - slow
    gains = {int(m): 1.0 for m in GROUND_MATERIALS}
    v_from_imu = np.asarray(vehicle_from_imu, dtype=np.float64)
    sample = (t >= 0.0) & (t <= duration_s)
    for it in range(calibrate_iterations + 1):
        lut = np.ones(256)
        for m, gain in gains.items():
            lut[m] = gain
        g = lut[wheel_mat]
        w = slow + g * micro
        zc = _suspension(w.mean(axis=1), fs)
        pitch = _suspension(-np.arctan(((w[:, 0] + w[:, 1]) - (w[:, 2] + w[:, 3])) / 2 / wheelbase_m), fs)
        roll = _suspension(np.arctan(((w[:, 0] + w[:, 2]) - (w[:, 1] + w[:, 3])) / 2 / track_m), fs)
        R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
        T = np.zeros((n, 4, 4))
        T[:, :3, :3] = R
        T[:, :3, 3] = np.stack([x, y, zc], axis=1)
        T[:, 3, 3] = 1.0
        Ti = T @ v_from_imu
        p_imu = Ti[:, :3, 3]
        acc = np.gradient(np.gradient(p_imu, 1.0 / fs, axis=0), 1.0 / fs, axis=0)
        acc = _imu_average(acc, fs)
        if it == calibrate_iterations:
            break
        for m in GROUND_MATERIALS:
            sel = sample & (ground == m)
            if np.count_nonzero(sel) < fs:  # less than a second on this material
                continue
            rms = float(np.sqrt(np.mean(acc[sel, 2] ** 2)))
            if rms > 0:
                gains[int(m)] *= TARGET_RMS_VERTICAL_ACCEL_MPS2[Material(m)] / rms
    Ri = Rotation.from_matrix(Ti[:, :3, :3])
    rel = Ri[:-1].inv() * Ri[1:]
    w_mid = rel.as_rotvec() * fs  # body rates at the midpoints
    gyro = np.empty((n, 3))
    gyro[1:-1] = 0.5 * (w_mid[1:] + w_mid[:-1])
    gyro[0], gyro[-1] = w_mid[0], w_mid[-1]
    gyro = _imu_average(gyro, fs)
    return Motion(t, T, Ti, acc, gyro, ground, gains)


def imu_measurements(
    motion: Motion, t_s: FloatArray, rng: np.random.Generator, accel_noise_mps2: float, gyro_noise_radps: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Gyro (N, 3) rad/s, specific force incl. gravity (N, 3) m/s^2 in the IMU frame and orientation
    earth_from_imu (N, 4) wxyz (earth = the terrain frame, z up) at times t_s, with noise and small biases."""
    ti = np.asarray(t_s, dtype=np.float64)
    acc_w = np.stack([np.interp(ti, motion.t_s, motion.imu_accel_world_mps2[:, k]) for k in range(3)], axis=1)
    gyro = np.stack([np.interp(ti, motion.t_s, motion.imu_gyro_radps[:, k]) for k in range(3)], axis=1)
    traj = Trajectory(np.rint(motion.t_s * 1e9).astype(np.int64), motion.world_from_imu)
    Ti = traj.interpolate(np.rint(ti * 1e9).astype(np.int64))
    R = Ti[:, :3, :3]
    f_w = acc_w + np.array([0.0, 0.0, GRAVITY_MPS2])
    f_imu = np.einsum("nji,nj->ni", R, f_w)
    accel_bias = rng.normal(0.0, 0.002, 3)
    gyro_bias = rng.normal(0.0, 0.0005, 3)
    f_imu += accel_bias + rng.normal(0.0, accel_noise_mps2, f_imu.shape)
    gyro = gyro + gyro_bias + rng.normal(0.0, gyro_noise_radps, gyro.shape)
    # AHRS orientation error: a slow wander of ~0.05 deg
    err = np.cumsum(rng.normal(0.0, 2e-5, (ti.size, 3)), axis=0)
    err = np.clip(err, -1e-3, 1e-3)
    Rq = Rotation.from_rotvec(err) * Rotation.from_matrix(R)
    q_xyzw = Rq.as_quat()
    q_wxyz = np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], axis=1)
    q_wxyz = np.where(q_wxyz[:, :1] < 0, -q_wxyz, q_wxyz)
    return gyro, f_imu, q_wxyz


__all__ = ["GRAVITY_MPS2", "Motion", "imu_measurements", "make_transform", "simulate_motion"]
