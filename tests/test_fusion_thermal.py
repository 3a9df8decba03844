"""Thermal projection on synthetic scenes with known answers: a plane with a known temperature pattern seen by a
distorted thermal camera, an occluding box, motion between the stereo and thermal stamps."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundmap.errors import InputError
from groundmap.fusion.thermal import (
    left_motion_between,
    sample_thermal,
    sample_thermal_from_trajectory,
    zbuffer_visible,
)
from groundmap.geometry import Trajectory, invert, make_transform, transform_points
from groundmap.rig import CameraModel, RadiometricModel, ThermalCamera

W, H = 160, 120
PLANE_Z_M = 3.0  # a fronto-parallel wall / ground 3 m ahead of the left camera


def _thermal_camera(k1: float = -0.25) -> ThermalCamera:
    K = np.array([[150.0, 0.0, 81.0], [0.0, 150.0, 59.0], [0.0, 0.0, 1.0]])
    cam = CameraModel(W, H, K, np.array([k1, 0.05, 0.001, -0.001]), name="thermal")
    R = Rotation.from_euler("xyz", [1.0, -2.0, 0.5], degrees=True).as_matrix()
    return ThermalCamera(cam, make_transform(R, [-0.06, 0.02, 0.01]), RadiometricModel(0.01, -100.0))


def _temperature_degc(p_left: np.ndarray) -> np.ndarray:
    """Known pattern on the plane: a gradient plus a warm disc (a 'manhole') of radius 0.3 m at (0.4, 0.2)."""
    x, y = p_left[:, 0], p_left[:, 1]
    t = 20.0 + 2.0 * x - 1.5 * y
    return t + 8.0 * ((x - 0.4) ** 2 + (y - 0.2) ** 2 < 0.3**2)


def _render_counts(
    thermal: ThermalCamera, left_from_left_at_thermal: np.ndarray, pattern=_temperature_degc
) -> np.ndarray:
    """Counts image of the plane z = PLANE_Z_M (left frame at the stereo stamp) seen by the thermal camera at the
    thermal stamp; ``left_from_left_at_thermal`` maps the thermal-stamp left frame to the stereo-stamp one."""
    cam = thermal.camera
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    xy = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), cam.K, cam.dist).reshape(-1, 2)
    rays_th = np.concatenate([xy, np.ones((xy.shape[0], 1))], 1)
    left_from_thermal = left_from_left_at_thermal @ invert(thermal.thermal_from_left)
    o = left_from_thermal[:3, 3]
    d = rays_th @ left_from_thermal[:3, :3].T
    s = (PLANE_Z_M - o[2]) / d[:, 2]
    p = o + s[:, None] * d
    return thermal.radiometric.degc_to_counts(pattern(p)).reshape(H, W)


def _plane_points(n: int, seed: int = 0, half_m: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-half_m, half_m, (n, 2))
    return np.column_stack([xy, np.full(n, PLANE_Z_M)])


def _away_from_disc_edge(p: np.ndarray, margin_m: float = 0.04) -> np.ndarray:
    r = np.hypot(p[:, 0] - 0.4, p[:, 1] - 0.2)
    return np.abs(r - 0.3) > margin_m


def test_plane_points_get_the_known_temperature_through_a_distorted_thermal_camera() -> None:
    thermal = _thermal_camera()
    counts = _render_counts(thermal, np.eye(4))
    p = _plane_points(4000)
    out = sample_thermal(p, counts, thermal)
    assert out.temperature_degc.shape == (4000,) and out.temperature_degc.dtype == np.float32
    assert out.coverage > 0.7  # the thermal view covers most of the 2 x 2 m square
    ok = out.visible & _away_from_disc_edge(p)
    err = np.abs(out.temperature_degc[ok] - _temperature_degc(p[ok]))
    assert np.max(err) < 0.05  # bilinear on a 0.01 degC/count image of a linear field
    assert np.all(np.isnan(out.temperature_degc[~out.visible]))


def test_ignoring_the_distortion_would_put_the_warm_disc_in_the_wrong_place() -> None:
    thermal = _thermal_camera(k1=-0.25)
    counts = _render_counts(thermal, np.eye(4))
    no_dist = ThermalCamera(
        CameraModel(W, H, thermal.camera.K, np.zeros(4)), thermal.thermal_from_left, thermal.radiometric
    )
    p = _plane_points(4000, seed=1)
    good = sample_thermal(p, counts, thermal)
    bad = sample_thermal(p, counts, no_dist)
    both = good.visible & bad.visible & _away_from_disc_edge(p)
    err_good = np.abs(good.temperature_degc[both] - _temperature_degc(p[both]))
    err_bad = np.abs(bad.temperature_degc[both] - _temperature_degc(p[both]))
    assert np.max(err_good) < 0.05
    # Near the image border the radial distortion moves a pixel by several cm on the plane.
    periphery = np.hypot(p[both, 0], p[both, 1]) > 1.2
    assert np.median(err_bad[periphery]) > 10 * np.median(err_good[periphery])


def test_an_occluding_box_hides_the_plane_behind_it_but_not_its_own_points() -> None:
    thermal = _thermal_camera(k1=0.0)
    plane = _plane_points(20000, seed=2)
    g = np.linspace(-0.3, 0.3, 61)
    bx, by = np.meshgrid(g, g)
    box = np.column_stack([bx.ravel(), by.ravel(), np.full(bx.size, 2.0)])  # front face of a box 1 m closer
    counts = _render_counts(thermal, np.eye(4))
    out = sample_thermal(np.vstack([plane, box]), counts, thermal)
    vis_plane, vis_box = out.visible[: len(plane)], out.visible[len(plane) :]
    assert np.all(vis_box[out.in_image[len(plane) :]])
    # Plane points whose line of sight to the thermal centre crosses the box face, with a margin of 2 px.
    c = invert(thermal.thermal_from_left)[:3, 3]
    s = (2.0 - c[2]) / (plane[:, 2] - c[2])
    hit = c + s[:, None] * (plane - c)
    margin = 2.0 * 2.0 / 150.0  # 2 thermal pixels at 2 m
    inside = np.all(np.abs(hit[:, :2]) < 0.3 - margin, axis=1)
    outside = np.any(np.abs(hit[:, :2]) > 0.3 + margin, axis=1)
    in_img = out.in_image[: len(plane)]
    assert np.count_nonzero(inside & in_img) > 500
    assert not np.any(vis_plane[inside & in_img])
    assert np.all(vis_plane[outside & in_img])


def test_a_slanted_ground_plane_does_not_hide_its_own_points() -> None:
    thermal = _thermal_camera(k1=0.0)
    rng = np.random.default_rng(3)
    # Ground 1.2 m below the camera seen at 2..6 m: a grazing view where depth changes fast across a pixel.
    z = rng.uniform(2.0, 6.0, 30000)
    x = rng.uniform(-1.0, 1.0, z.size) * z / 3.0
    p = np.column_stack([x, np.full(z.size, 1.2), z])
    counts = np.full((H, W), 12000, dtype=np.uint16)
    out = sample_thermal(p, counts, thermal)
    assert np.count_nonzero(out.in_image) > 10000
    assert np.mean(out.visible[out.in_image]) > 0.995
    np.testing.assert_allclose(out.temperature_degc[out.visible], 20.0, atol=1e-4)


def test_motion_between_the_stereo_and_thermal_stamps_is_compensated() -> None:
    thermal = _thermal_camera()
    # The left camera moved 8 cm right and 5 cm forward between the stereo stamp and the thermal stamp.
    left_from_left_at_thermal = make_transform(
        Rotation.from_euler("y", 1.5, degrees=True).as_matrix(), [0.08, 0.0, 0.05]
    )
    counts = _render_counts(thermal, left_from_left_at_thermal)
    p = _plane_points(4000, seed=4)
    ok_mask = _away_from_disc_edge(p, 0.1)
    moved = sample_thermal(p, counts, thermal, invert(left_from_left_at_thermal))
    still = sample_thermal(p, counts, thermal)
    ok = moved.visible & still.visible & ok_mask
    err_moved = np.abs(moved.temperature_degc[ok] - _temperature_degc(p[ok]))
    err_still = np.abs(still.temperature_degc[ok] - _temperature_degc(p[ok]))
    assert np.max(err_moved) < 0.05
    assert np.median(err_still) > 0.1


def test_motion_from_a_trajectory_matches_the_vehicle_displacement() -> None:
    vehicle_from_left = make_transform(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.3, 0.0, 1.0])
    t = np.array([0, 1_000_000_000], dtype=np.int64)
    traj = Trajectory(t, np.stack([make_transform(t=[0.0, 0.0, 0.0]), make_transform(t=[1.0, 0.0, 0.0])]))
    T = left_motion_between(traj, vehicle_from_left, 100_000_000, 300_000_000)
    assert T.shape == (1, 4, 4)
    # The vehicle moved 0.2 m forward (vehicle x = optical z): a static point comes 0.2 m closer.
    np.testing.assert_allclose(transform_points(T[0], [[0.0, 0.0, 5.0]]), [[0.0, 0.0, 4.8]], atol=1e-9)
    thermal = _thermal_camera()
    counts = _render_counts(thermal, invert(T[0]))
    p = _plane_points(2000, seed=5)
    out = sample_thermal_from_trajectory(p, 100_000_000, counts, 300_000_000, thermal, traj, vehicle_from_left)
    ok = out.visible & _away_from_disc_edge(p)
    assert np.max(np.abs(out.temperature_degc[ok] - _temperature_degc(p[ok]))) < 0.05


def test_points_behind_the_camera_or_outside_the_image_get_nan() -> None:
    thermal = _thermal_camera()
    counts = np.full((H, W), 12000, dtype=np.uint16)
    p = np.array([[0.0, 0.0, -3.0], [50.0, 0.0, 3.0], [np.nan, 0.0, 3.0], [0.0, 0.0, 3.0]])
    out = sample_thermal(p, counts, thermal)
    assert np.isnan(out.temperature_degc[:3]).all()
    assert out.temperature_degc[3] == pytest.approx(20.0)
    assert out.visible.tolist() == [False, False, False, True]


def test_a_counts_image_of_the_wrong_size_is_rejected_naming_both_sizes() -> None:
    thermal = _thermal_camera()
    with pytest.raises(InputError, match=r"160x120"):
        sample_thermal(_plane_points(10), np.zeros((100, 100), np.uint16), thermal)
    with pytest.raises(InputError, match=r"points_left_m: expected shape \(N, 3\)"):
        sample_thermal(np.zeros((4, 2)), np.zeros((H, W), np.uint16), thermal)


def test_zbuffer_keeps_the_nearest_point_per_pixel_within_the_tolerance() -> None:
    uv = np.array([[5.0, 5.0], [5.2, 4.9], [5.0, 5.0], [9.0, 9.0], [np.nan, 1.0]])
    z = np.array([2.0, 2.05, 3.0, 4.0, 1.0])
    vis = zbuffer_visible(uv, z, (20, 20), depth_tolerance_m=0.05, depth_tolerance_rel=0.02, splat_radius_px=0)
    assert vis.tolist() == [True, True, False, True, False]


def test_an_equidistant_thermal_camera_is_projected_with_its_own_model() -> None:
    K = np.array([[120.0, 0.0, 80.0], [0.0, 120.0, 60.0], [0.0, 0.0, 1.0]])
    cam = CameraModel(W, H, K, np.array([0.05, -0.01, 0.0, 0.0]), model="pinhole-equi")
    thermal = ThermalCamera(cam, np.eye(4), RadiometricModel(0.01, -100.0))
    counts = np.tile(np.arange(W, dtype=np.uint16) * 10 + 10000, (H, 1))  # 0.1 degC per column
    p = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 2.0]])
    out = sample_thermal(p, counts, thermal)
    uv, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, cam.dist)
    np.testing.assert_allclose(out.temperature_degc, 0.1 * uv.reshape(-1, 2)[:, 0], atol=1e-3)
    assert out.visible.all()


def test_motion_between_many_stamp_pairs_is_vectorised() -> None:
    t = np.array([0, 1_000_000_000], dtype=np.int64)
    traj = Trajectory(t, np.stack([make_transform(), make_transform(t=[2.0, 0.0, 0.0])]))
    T = left_motion_between(traj, np.eye(4), np.array([0, 0, 500_000_000]), 500_000_000)
    assert T.shape == (3, 4, 4)
    np.testing.assert_allclose(T[:, 0, 3], [-1.0, -1.0, 0.0])


def test_points_beyond_the_maximum_depth_get_no_temperature_and_nearer_ones_are_unchanged() -> None:
    thermal = _thermal_camera(k1=0.0)
    counts = np.full((H, W), 12000, dtype=np.uint16)
    g = np.linspace(-0.3, 0.3, 31)
    bx, by = np.meshgrid(g, g)
    box = np.column_stack([bx.ravel(), by.ravel(), np.full(bx.size, 2.0)])  # 2 m away, in front of the plane
    plane = _plane_points(20000, seed=5)
    pts = np.vstack([box, plane])
    full = sample_thermal(pts, counts, thermal)
    near = sample_thermal(pts, counts, thermal, max_depth_m=2.5)
    depth = near.depth_thermal_m
    assert np.count_nonzero(full.visible & (depth > 2.5)) > 1000
    assert not np.any(near.visible & (depth > 2.5))  # the plane (3 m) gets no temperature...
    np.testing.assert_array_equal(near.visible[depth <= 2.5], full.visible[depth <= 2.5])  # ...the box is as without
    assert np.all(np.isnan(near.temperature_degc[depth > 2.5]))
    with pytest.raises(InputError, match="max_depth_m"):
        sample_thermal(pts, counts, thermal, max_depth_m=0.0)


def test_skipping_the_points_beyond_the_maximum_depth_gives_the_same_temperatures() -> None:
    thermal = _thermal_camera()
    counts = np.random.default_rng(8).integers(11000, 13000, (H, W), dtype=np.uint16)
    g = np.linspace(-0.3, 0.3, 31)
    bx, by = np.meshgrid(g, g)
    box = np.column_stack([bx.ravel(), by.ravel(), np.full(bx.size, 2.0)])
    pts = np.vstack([box, _plane_points(20000, seed=6)])
    for limit in (2.2, 2.5, 3.5):
        full = sample_thermal(pts, counts, thermal, max_depth_m=limit, splat_radius_px=1)
        fast = sample_thermal(pts, counts, thermal, max_depth_m=limit, splat_radius_px=1, skip_beyond_max_depth=True)
        np.testing.assert_array_equal(fast.temperature_degc, full.temperature_degc)
        np.testing.assert_array_equal(fast.visible, full.visible)
        assert np.count_nonzero(full.visible) > 500
        assert not np.any(fast.in_image[full.depth_thermal_m > limit])  # never projected
