"""Gravity compensation: IMU quaternion path and AHRS (imufusion) path."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundmap.errors import InputError
from groundmap.fusion.imu import (
    GRAVITY_MPS2,
    dynamic_acceleration_earth,
    estimate_attitude_wxyz,
    vertical_dynamic_acceleration,
)
from groundmap.geometry import quat_xyzw_to_wxyz


def _specific_force(earth_from_imu: Rotation, accel_earth: np.ndarray) -> np.ndarray:
    """What an accelerometer reads: R^T (a - g_vec), g_vec = [0, 0, -9.81]."""
    return earth_from_imu.inv().apply(accel_earth + np.array([0.0, 0.0, GRAVITY_MPS2]))


def test_a_level_imu_at_rest_has_zero_dynamic_acceleration() -> None:
    f = np.tile([0.0, 0.0, GRAVITY_MPS2], (5, 1))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (5, 1))
    np.testing.assert_allclose(dynamic_acceleration_earth(f, q), 0.0, atol=1e-12)


def test_a_tilted_imu_recovers_the_true_earth_frame_acceleration_from_its_quaternion() -> None:
    rng = np.random.default_rng(1)
    rot = Rotation.random(50, random_state=2)
    a_true = rng.normal(0.0, 0.5, (50, 3))
    f = _specific_force(rot, a_true)
    q = quat_xyzw_to_wxyz(rot.as_quat())
    np.testing.assert_allclose(dynamic_acceleration_earth(f, q), a_true, atol=1e-9)
    t = np.arange(50, dtype=np.int64) * 10_000_000
    np.testing.assert_allclose(vertical_dynamic_acceleration(t, f, quat_wxyz=q), a_true[:, 2], atol=1e-9)


def test_the_paper_sign_read_literally_would_double_gravity_and_is_not_what_we_do() -> None:
    f = np.array([[0.0, 0.0, GRAVITY_MPS2]])
    out = dynamic_acceleration_earth(f, [[1.0, 0.0, 0.0, 0.0]])
    assert out[0, 2] == pytest.approx(0.0)
    assert out[0, 2] != pytest.approx(f[0, 2] + GRAVITY_MPS2)


def test_the_ahrs_estimates_a_constant_tilt_and_removes_gravity_without_a_quaternion() -> None:
    rng = np.random.default_rng(3)
    n = 1500
    t = np.arange(n, dtype=np.int64) * 10_000_000
    rot = Rotation.from_euler("xy", [12.0, -7.0], degrees=True)
    bumps = np.zeros((n, 3))
    bumps[:, 2] = 0.3 * np.sin(2 * np.pi * 3.0 * t * 1e-9) + rng.normal(0, 0.05, n)
    f = _specific_force(rot, bumps)
    q = estimate_attitude_wxyz(t, np.zeros((n, 3)), f)
    tilt_err = Rotation.from_quat(q[-1, [1, 2, 3, 0]]).apply([0, 0, 1]) - rot.apply([0, 0, 1])
    assert np.linalg.norm(tilt_err) < np.radians(1.0)
    az = vertical_dynamic_acceleration(t, f, gyro_radps=np.zeros((n, 3)))
    assert np.sqrt(np.mean((az[200:] - bumps[200:, 2]) ** 2)) < 0.03


def test_the_ahrs_follows_a_rotation_measured_by_the_gyroscope() -> None:
    n = 400
    t = np.arange(n, dtype=np.int64) * 10_000_000
    rate = np.radians(20.0)  # rad/s about x for 4 s
    angle = rate * t * 1e-9
    rot = Rotation.from_rotvec(np.stack([angle, 0 * angle, 0 * angle], axis=1))
    f = _specific_force(rot, np.zeros((n, 3)))
    gyro = np.tile([rate, 0.0, 0.0], (n, 1))
    q = estimate_attitude_wxyz(t, gyro, f, init_window_s=0.01)
    err = (Rotation.from_quat(q[:, [1, 2, 3, 0]]).inv() * rot).magnitude()
    assert np.degrees(err.max()) < 1.0
    assert q.shape == (n, 4) and q.dtype == np.float64


def test_without_quaternion_or_gyroscope_the_error_says_what_is_needed() -> None:
    with pytest.raises(InputError, match="gyro_radps"):
        vertical_dynamic_acceleration(np.array([0, 1], dtype=np.int64), np.zeros((2, 3)))


def test_bad_shapes_and_stamps_are_rejected() -> None:
    with pytest.raises(InputError, match="accel_mps2"):
        dynamic_acceleration_earth(np.zeros((3, 2)), np.zeros((3, 4)))
    with pytest.raises(InputError, match="quaternion"):
        dynamic_acceleration_earth(np.zeros((3, 3)), np.zeros((3, 4)))
    with pytest.raises(InputError, match="increasing"):
        estimate_attitude_wxyz(np.array([0, 0], dtype=np.int64), np.zeros((2, 3)), np.ones((2, 3)))
    with pytest.raises(InputError, match="integer"):
        vertical_dynamic_acceleration(np.array([0.0, 1.0]), np.ones((2, 3)), gyro_radps=np.zeros((2, 3)))


def test_attitude_filter_fed_in_chunks_matches_the_batch_estimate():
    from groundmap.fusion.imu import AttitudeFilter, estimate_attitude_wxyz

    rng = np.random.default_rng(5)
    n = 900
    t = np.arange(n, dtype=np.int64) * 7_812_500
    gyro = rng.normal(size=(n, 3)) * 0.05
    acc = rng.normal(size=(n, 3)) * 0.3 + np.array([0.5, 0.2, 9.7])
    batch = estimate_attitude_wxyz(t, gyro, acc)
    f = AttitudeFilter(rate_hz=128.0)
    # The first chunk covers the 1 s initialisation window, so the start is the same as the batch's.
    cuts = [0, 200, 217, 400, 401, 650, n]
    chunked = np.concatenate([f.update(t[a:b], gyro[a:b], acc[a:b]) for a, b in itertools.pairwise(cuts)])
    assert np.allclose(chunked, batch, atol=1e-6)
    with pytest.raises(InputError, match="continue after"):
        f.update(t[:5], gyro[:5], acc[:5])
