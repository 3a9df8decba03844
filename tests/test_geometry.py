from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from groundmap.errors import InputError
from groundmap.geometry import (
    OutOfRange,
    Trajectory,
    check_transform,
    invert,
    make_transform,
    pose_from_transform,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    rotation_angle_deg,
    transform_from_pose,
    transform_points,
)

quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)
vecs = st.lists(st.floats(-100, 100, allow_nan=False), min_size=3, max_size=3)


@settings(max_examples=50, deadline=None)
@given(quats, vecs)
def test_invert_composes_to_identity(q, t):
    T = transform_from_pose(t, q)
    assert np.allclose(T @ invert(T), np.eye(4), atol=1e-9)
    assert np.allclose(invert(T) @ T, np.eye(4), atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(quats, vecs)
def test_pose_round_trip_keeps_rotation_and_translation(q, t):
    T = transform_from_pose(t, q)
    p, q2 = pose_from_transform(T)
    assert q2[0] >= 0
    assert np.allclose(transform_from_pose(p, q2), T, atol=1e-9)


def test_quaternion_order_conversions_are_inverse():
    q_wxyz = np.array([0.9, 0.1, -0.3, 0.2])
    assert np.allclose(quat_xyzw_to_wxyz(quat_wxyz_to_xyzw(q_wxyz)), q_wxyz)
    assert np.allclose(quat_wxyz_to_xyzw(q_wxyz), [0.1, -0.3, 0.2, 0.9])


def test_transform_points_matches_homogeneous_product():
    T = make_transform(Rotation.from_euler("zyx", [30, 10, -5], degrees=True).as_matrix(), [1.0, 2.0, 3.0])
    p = np.random.default_rng(0).normal(size=(50, 3))
    ph = np.hstack([p, np.ones((50, 1))])
    assert np.allclose(transform_points(T, p), (T @ ph.T).T[:, :3])


def test_a_from_b_chain_composes_left_to_right():
    world_from_vehicle = make_transform(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [10.0, 0, 0])
    vehicle_from_cam = make_transform(None, [1.0, 0, 0])
    p_cam = np.array([[0.0, 0.0, 0.0]])
    p_world = transform_points(world_from_vehicle @ vehicle_from_cam, p_cam)
    # 1 m forward in the vehicle, which faces +y in the world.
    assert np.allclose(p_world, [[10.0, 1.0, 0.0]])


def test_check_transform_rejects_non_orthonormal_rotation():
    T = np.eye(4)
    T[0, 0] = 1.01
    with pytest.raises(InputError, match="not orthonormal"):
        check_transform(T)


def test_check_transform_rejects_reflection_and_bad_shape():
    T = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(InputError, match="determinant"):
        check_transform(T)
    with pytest.raises(InputError, match=r"expected shape \(4, 4\)"):
        check_transform(np.eye(3))


def _traj():
    t = np.array([0, 1_000_000_000, 2_000_000_000], dtype=np.int64)
    T = np.stack(
        [
            make_transform(Rotation.from_euler("z", a, degrees=True).as_matrix(), [a / 10, 0, 0])
            for a in (0.0, 90.0, 180.0)
        ]
    )
    return Trajectory(t, T)


def test_interpolation_is_slerp_for_rotation_and_linear_for_translation():
    tr = _traj()
    T = tr.interpolate(np.array([500_000_000, 1_250_000_000]))
    assert rotation_angle_deg(T[0, :3, :3]) == pytest.approx(45.0, abs=1e-9)
    assert T[0, 0, 3] == pytest.approx(4.5)
    assert rotation_angle_deg(T[1, :3, :3]) == pytest.approx(112.5, abs=1e-9)
    assert T[1, 0, 3] == pytest.approx(11.25)


def test_interpolation_hits_the_samples_exactly():
    tr = _traj()
    assert np.allclose(tr.interpolate(tr.t_ns), tr.world_from_body, atol=1e-12)


def test_interpolation_out_of_range_raises_clamps_or_gives_nan():
    tr = _traj()
    q = np.array([-1, 3_000_000_000])
    with pytest.raises(InputError, match="outside the trajectory span"):
        tr.interpolate(q)
    clamped = tr.interpolate(q, OutOfRange.CLAMP)
    assert np.allclose(clamped[0], tr.world_from_body[0])
    assert np.allclose(clamped[1], tr.world_from_body[-1])
    nan, inside = tr.interpolate_with_mask(np.array([-1, 10, 3_000_000_000]), OutOfRange.NAN)
    assert inside.tolist() == [False, True, False]
    assert np.isnan(nan[0]).all() and np.isfinite(nan[1]).all()


def test_interpolation_keeps_nanosecond_precision_at_epoch_scale():
    t0 = 1_700_000_000_000_000_000
    tr = Trajectory(
        np.array([t0, t0 + 10], dtype=np.int64),
        np.stack([make_transform(None, [0, 0, 0]), make_transform(None, [10.0, 0, 0])]),
    )
    assert tr.interpolate(np.array([t0 + 3]))[0, 0, 3] == pytest.approx(3.0, abs=1e-6)


def test_trajectory_rejects_float_or_unordered_stamps():
    T = np.stack([np.eye(4)] * 2)
    with pytest.raises(InputError, match="integer nanoseconds"):
        Trajectory(np.array([0.0, 1.0]), T)
    with pytest.raises(InputError, match="strictly increasing"):
        Trajectory(np.array([5, 5]), T)
