"""Stereo depth (issue 4): real Middlebury pair, synthetic ground with exact truth, filters, config, bad input."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pytest

from groundmap import native
from groundmap.errors import ConfigError, InputError
from groundmap.eval.disparity import disparity_errors
from groundmap.stereo import (
    BACKENDS,
    DisparitySearch,
    GroundPlane,
    StereoConfig,
    StereoProcessor,
    StereoRectification,
    disparity_to_points,
    ground_band_search,
    register_backend,
    statistical_outlier_filter,
    voxel_grid,
)
from groundmap.stereo.mount import MountGeometry
from groundmap.stereo.synthetic import Box, SyntheticPair, demo_rig, render_pair

MB = Path(__file__).parent / "data" / "middlebury_motorcycle"
MB_CALIB = {"focal_px": 994.978, "baseline_m": 0.193001, "cx_px": 311.193, "cy_px": 254.877, "doffs_px": 31.086}


@cache
def middlebury() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    left = cv2.cvtColor(cv2.imread(str(MB / "motorcycle_left.png")), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(str(MB / "motorcycle_right.png")), cv2.COLOR_BGR2RGB)
    gt = np.load(MB / "motorcycle_disp.npz")["arr_0"]
    return left, right, gt


def middlebury_processor(config: StereoConfig | None = None) -> StereoProcessor:
    left, _, _ = middlebury()
    return StereoProcessor.for_rectified((left.shape[1], left.shape[0]), config=config, **MB_CALIB)


OBSTACLES = (Box(2.6, 2.8, -0.45, -0.25, 1.4), Box(2.2, 2.3, 0.35, 0.45, 0.7), Box(5.0, 5.3, -3.0, 3.0, 2.0))


@cache
def ground_scene(obstacles: bool = False) -> tuple[SyntheticPair, object]:
    rig = demo_rig(320, 240)
    return render_pair(rig, OBSTACLES if obstacles else (), seed=3), rig


# ----------------------------------------------------------------------------------- real data: Middlebury


def test_default_config_meets_the_middlebury_bar_bad2_at_most_6pct_with_density_at_least_85pct() -> None:
    left, right, gt = middlebury()
    result = middlebury_processor().process(left, right)
    err = disparity_errors(result.disparity_px, gt, threshold_px=2.0)
    assert err.n_scored == int(np.isfinite(gt).sum())
    assert err.density >= 0.85
    assert err.bad_px_fraction <= 0.060
    assert err.epe_px < 1.0


def test_point_cloud_depth_agrees_with_middlebury_ground_truth_depth() -> None:
    left, right, gt = middlebury()
    result = middlebury_processor().process(left, right)
    u = result.pixel_rect_px[:, 0].astype(int)
    v = result.pixel_rect_px[:, 1].astype(int)
    g = gt[v, u]
    ok = np.isfinite(g)
    z_truth = MB_CALIB["focal_px"] * MB_CALIB["baseline_m"] / (g[ok] + MB_CALIB["doffs_px"])
    rel = np.abs(result.points_left_m[ok, 2] - z_truth) / z_truth
    assert np.median(rel) < 0.005
    assert np.quantile(rel, 0.9) < 0.02
    # x and y follow the pinhole model with the README's principal point
    p = result.points_left_m[ok]
    u_back = p[:, 0] / p[:, 2] * MB_CALIB["focal_px"] + MB_CALIB["cx_px"]
    np.testing.assert_allclose(u_back, u[ok], atol=1e-6)


def test_hh_and_sgbm_modes_stay_near_the_reference_on_middlebury() -> None:
    left, right, gt = middlebury()
    for mode in ("hh", "sgbm"):
        err = disparity_errors(middlebury_processor(StereoConfig(mode=mode)).process(left, right).disparity_px, gt)
        assert err.density >= 0.85
        assert err.bad_px_fraction <= 0.075, mode


# ----------------------------------------------------------------------------------- synthetic ground


def test_ground_plane_disparity_matches_the_ray_cast_truth_on_flat_ground() -> None:
    pair, rig = ground_scene()
    rect = StereoRectification.from_rig(rig.stereo)
    d = GroundPlane.from_rig(rect, rig.vehicle_from_left).disparity_px(rect)
    both = pair.ground_mask & np.isfinite(d)
    assert both.mean() > 0.8
    np.testing.assert_allclose(d[both], pair.disparity_px[both], atol=2e-3)


def test_synthetic_ground_bad2_at_most_2pct_and_height_rms_at_most_1cm_at_2m() -> None:
    pair, rig = ground_scene()
    result = StereoProcessor(rig).process(pair.left, pair.right)
    err = disparity_errors(result.disparity_px, pair.disparity_px, mask=pair.ground_mask)
    assert err.density > 0.9
    assert err.bad_px_fraction <= 0.02
    p = result.points_vehicle_m
    rng = np.hypot(p[:, 0], p[:, 1])
    near_2m = (rng > 1.8) & (rng < 2.2)
    assert near_2m.sum() > 1000
    rms = float(np.sqrt(np.mean(p[near_2m, 2] ** 2)))
    assert rms <= 0.01
    # the filtered cloud is the same ground, thinned
    assert 0 < result.cloud_vehicle_m.shape[0] < p.shape[0]
    assert np.abs(np.median(result.cloud_vehicle_m[:, 2])) < 0.005


def test_distorted_rig_points_fall_back_on_their_raw_left_pixels() -> None:
    from tests.conftest import small_rig

    rig = small_rig()
    pair = render_pair(rig, (), seed=5)
    result = StereoProcessor(rig).process(pair.left, pair.right)
    err = disparity_errors(result.disparity_px, pair.disparity_px, mask=pair.ground_mask)
    assert err.bad_px_fraction <= 0.02
    uv, inside = rig.stereo.left.project(result.points_left_m)
    assert inside.mean() > 0.99
    np.testing.assert_allclose(uv[inside], result.pixel_left_raw_px[inside], atol=1e-3)
    # vehicle points are the left points moved by the rig's mounting
    p_h = np.c_[result.points_left_m, np.ones(len(result.points_left_m))]
    np.testing.assert_allclose((p_h @ rig.vehicle_from_left.T)[:, :3], result.points_vehicle_m, atol=1e-9)
    assert result.rgb.dtype == np.uint8 and result.rgb.shape == (len(result.points_left_m), 3)


def test_ground_band_searches_fewer_disparities_and_keeps_ground_and_obstacles_accurate() -> None:
    pair, rig = ground_scene(obstacles=True)
    full = StereoProcessor(rig)
    banded = StereoProcessor(rig, StereoConfig(ground_band=True))
    assert banded.search.candidates() < 0.7 * full.search.candidates()
    d_full = full.process(pair.left, pair.right).disparity_px
    d_band = banded.process(pair.left, pair.right).disparity_px
    for mask in (pair.ground_mask, pair.obstacle_mask):
        e_full = disparity_errors(d_full, pair.disparity_px, mask=mask)
        e_band = disparity_errors(d_band, pair.disparity_px, mask=mask)
        assert e_band.bad_px_fraction <= e_full.bad_px_fraction + 0.01
        assert e_band.density >= e_full.density - 0.02


def test_ground_band_is_asymmetric_leaving_room_above_the_ground_for_obstacles() -> None:
    _, rig = ground_scene()
    rect = StereoRectification.from_rig(rig.stereo)
    cfg = StereoConfig(ground_band=True)
    search = ground_band_search(rect, rig.vehicle_from_left, cfg)
    d = GroundPlane.from_rig(rect, rig.vehicle_from_left).disparity_px(rect)
    rows = np.all(np.isfinite(d), axis=1) & (search.hi_px < cfg.max_disparity_px - 1)
    assert rows.sum() > 20
    room_below = np.nanmin(d[rows], axis=1) - search.lo_px[rows]
    room_above = search.hi_px[rows] - np.nanmax(d[rows], axis=1)
    assert np.all(room_below <= cfg.band_below_px + 1)
    assert np.all(room_above >= cfg.band_above_px - 1)
    # far enough from the horizon, a 0.5 m obstacle under a 1 m camera doubles the ground disparity
    near = np.nanmin(d[rows], axis=1) > 10
    assert near.sum() > 10
    assert np.all(room_above[near] > 2 * room_below[near])
    assert np.all(room_above[near] >= np.nanmax(d[rows], axis=1)[near] * 0.95)


def test_ground_roi_skips_rows_above_the_horizon() -> None:
    rig = demo_rig(320, 240, pitch_down_deg=10.0)
    rect = StereoRectification.from_rig(rig.stereo)
    search = ground_band_search(rect, rig.vehicle_from_left, StereoConfig(ground_roi=True, max_depth_m=None))
    horizon_row = rect.K_rect[1, 2] - rect.focal_px * np.tan(np.radians(10.0))
    skipped = ~search.active_rows
    assert skipped[: int(horizon_row) - 2].all()
    assert not skipped[int(horizon_row) + 2 :].any()
    # with a depth limit (5 m) also the rows where nothing up to 0.5 m above the ground is within it
    limited = ground_band_search(rect, rig.vehicle_from_left, StereoConfig(ground_roi=True))
    first = MountGeometry.from_rectification(rect, rig.vehicle_from_left).row_within_depth(5.0, 0.5)
    assert first > horizon_row + 2
    assert np.array_equal(limited.active_rows, np.arange(rect.size_px[1]) >= first)
    pair = render_pair(rig, (), seed=1, supersample=1)
    d = StereoProcessor(rig, StereoConfig(ground_roi=True)).process(pair.left, pair.right).disparity_px
    assert np.isnan(d[~limited.active_rows]).all()


def test_camera_below_the_ground_plane_gives_a_clear_error_for_the_band() -> None:
    rig = demo_rig(160, 120)
    with pytest.raises(InputError, match="not above the ground"):
        StereoProcessor(rig, StereoConfig(ground_band=True, ground_height_m=2.0))


# ----------------------------------------------------------------------------------- filters


def test_voxel_grid_averages_positions_and_every_attribute_per_voxel() -> None:
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.02, 0.04], [0.12, 0.0, 0.0], [0.13, 0.01, 0.02]])
    attrs = np.array([[10.0, 1.0], [20.0, np.nan], [30.0, 3.0], [50.0, 5.0]])
    for method in ("numpy", "native") if native.available() else ("numpy",):
        xyz, a, n = voxel_grid(pts, attrs, 0.1, method=method)
        order = np.argsort(xyz[:, 0])
        np.testing.assert_allclose(xyz[order], [[0.02, 0.015, 0.025], [0.125, 0.005, 0.01]])
        np.testing.assert_allclose(a[order], [[15.0, 1.0], [40.0, 4.0]])
        np.testing.assert_array_equal(n[order], [2, 2])
        assert xyz.dtype == np.float64 and a.dtype == np.float32 and n.dtype == np.int64


def test_voxel_grid_numpy_and_native_agree_on_a_random_cloud() -> None:
    if not native.available():
        pytest.skip("native core not built")
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (20000, 3))
    attrs = rng.uniform(0, 255, (20000, 3))
    a = voxel_grid(pts, attrs, 0.05, method="numpy")
    b = voxel_grid(pts, attrs, 0.05, method="native")
    ka = np.lexsort(a[0].T)
    kb = np.lexsort(b[0].T)
    np.testing.assert_allclose(a[0][ka], b[0][kb], atol=1e-9)
    np.testing.assert_allclose(a[1][ka], b[1][kb], rtol=1e-5)
    np.testing.assert_array_equal(a[2][ka], b[2][kb])


def test_voxel_grid_rejects_bad_input() -> None:
    with pytest.raises(InputError, match="voxel_m"):
        voxel_grid(np.zeros((3, 3)), None, 0.0)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        voxel_grid(np.zeros((3, 2)), None, 0.1)
    with pytest.raises(InputError, match="attrs"):
        voxel_grid(np.zeros((3, 3)), np.zeros((2, 1)), 0.1)
    with pytest.raises(InputError, match="NaN"):
        voxel_grid(np.full((3, 3), np.nan), None, 0.1)
    xyz, a, n = voxel_grid(np.zeros((0, 3)), np.zeros((0, 2)), 0.1, method="numpy")
    assert xyz.shape == (0, 3) and a.shape == (0, 2) and n.shape == (0,)


def test_statistical_filter_removes_isolated_points_and_keeps_the_surface() -> None:
    rng = np.random.default_rng(1)
    surface = np.c_[rng.uniform(0, 1, (5000, 2)), rng.normal(0, 0.002, 5000)]
    outliers = rng.uniform(-1, 2, (50, 3)) + np.array([0, 0, 0.5])
    keep = statistical_outlier_filter(np.r_[surface, outliers], k=16, std_ratio=2.0)
    assert keep.dtype == np.bool_ and keep.shape == (5050,)
    assert keep[:5000].mean() > 0.98
    assert keep[5000:].mean() < 0.1


def test_statistical_filter_keeps_tiny_clouds_and_rejects_bad_input() -> None:
    assert statistical_outlier_filter(np.zeros((3, 3)), k=8).all()
    with pytest.raises(InputError):
        statistical_outlier_filter(np.zeros((10, 2)), k=3)
    with pytest.raises(InputError, match="k must be"):
        statistical_outlier_filter(np.zeros((10, 3)), k=0)
    with pytest.raises(InputError, match="NaN"):
        statistical_outlier_filter(np.full((10, 3), np.nan), k=3)


def test_pykdtree_and_scipy_outlier_filters_keep_exactly_the_same_points() -> None:
    rng = np.random.default_rng(2)
    cloud = np.r_[np.c_[rng.uniform(0, 2, (8000, 2)), rng.normal(0, 0.005, 8000)], rng.uniform(-1, 3, (80, 3))]
    for k in (8, 16):
        a = statistical_outlier_filter(cloud, k=k, knn="pykdtree")
        b = statistical_outlier_filter(cloud, k=k, knn="scipy", workers=-1)
        assert np.array_equal(a, b)
        assert 0 < (~a).sum() < 200
    with pytest.raises(InputError, match="knn"):
        statistical_outlier_filter(cloud, k=8, knn="open3d")  # type: ignore[arg-type]


def test_max_depth_drops_exactly_the_points_beyond_it_and_says_so_when_none_is_left() -> None:
    pair, rig = ground_scene()
    proc = StereoProcessor(rig, StereoConfig(max_depth_m=None))
    res_all = proc.process(pair.left, pair.right)
    p_all, idx_all = disparity_to_points(proc.rect, res_all.disparity_px)
    near = StereoProcessor(rig, StereoConfig(max_depth_m=2.5)).process(pair.left, pair.right)
    z = p_all @ proc.rect.rect_from_left[:3, :3].T + proc.rect.rect_from_left[:3, 3]  # depth along the rect. axis
    assert np.array_equal(near.pixel_index, idx_all[z[:, 2] <= 2.5])
    assert 0 < near.pixel_index.size < idx_all.size
    none_left = StereoProcessor(rig, StereoConfig(max_depth_m=0.1)).process(pair.left, pair.right)
    assert none_left.is_empty and "max_depth_m" in none_left.reason


def test_vehicle_points_rgb_and_pixels_agree_with_the_left_points_and_the_rectified_image() -> None:
    pair, rig = ground_scene()
    proc = StereoProcessor(rig)
    res = proc.process(pair.left, pair.right)
    p = res.points_left_m
    expect = p @ proc.vehicle_from_left[:3, :3].T + proc.vehicle_from_left[:3, 3]
    np.testing.assert_allclose(res.points_vehicle_m, expect, atol=1e-9)
    u, v = res.pixel_rect_px[:, 0].astype(int), res.pixel_rect_px[:, 1].astype(int)
    assert np.array_equal(v * 320 + u, res.pixel_index)
    assert np.array_equal(res.rgb, res.left_rect[v, u])
    assert set(res.cpu_ms) == set(res.timings_ms) == {"rectify", "disparity", "points", "voxel", "outliers"}
    assert res.points_left_m.dtype == res.cloud_vehicle_m.dtype == np.float64


# ----------------------------------------------------------------------------------- config and backends


def test_config_round_trips_through_a_dict_and_rejects_unknown_or_bad_values() -> None:
    cfg = StereoConfig(block_size_px=7, ground_band=True, max_depth_m=8.0)
    assert StereoConfig.from_dict(cfg.to_dict()) == cfg
    assert StereoConfig.from_dict({}) == StereoConfig()
    assert StereoConfig.from_dict({"max_depth_m": None}).max_depth_m is None
    with pytest.raises(ConfigError, match=r"stereo: unknown key\(s\) \[.blocksize.\]"):
        StereoConfig.from_dict({"blocksize": 5})
    with pytest.raises(ConfigError, match="block_size_px"):
        StereoConfig.from_dict({"block_size_px": 4})
    with pytest.raises(ConfigError, match="mode"):
        StereoConfig(mode="fast")
    with pytest.raises(ConfigError, match="p2"):
        StereoConfig(p1=20, p2=10)
    with pytest.raises(ConfigError, match="ground_band"):
        StereoConfig.from_dict({"ground_band": "yes"})
    with pytest.raises(ConfigError, match="max_disparity_px"):
        StereoConfig(min_disparity_px=10, max_disparity_px=10)
    assert StereoConfig(min_disparity_px=0, max_disparity_px=70).num_disparities == 80


def test_unknown_backend_is_a_config_error_and_registered_backends_are_used() -> None:
    with pytest.raises(ConfigError, match="opencv-sgbm"):
        middlebury_processor(StereoConfig(backend="nope"))

    class Constant:
        name = "constant"

        def __init__(self, config: StereoConfig) -> None:
            self.config = config

        def compute(self, left_rect: np.ndarray, right_rect: np.ndarray, search: DisparitySearch) -> np.ndarray:
            return np.full(left_rect.shape[:2], 5.0, np.float32)

    register_backend("constant", Constant)
    try:
        left, right, _ = middlebury()
        res = middlebury_processor(StereoConfig(backend="constant")).process(left, right)
        z = MB_CALIB["focal_px"] * MB_CALIB["baseline_m"] / (5.0 + MB_CALIB["doffs_px"])
        np.testing.assert_allclose(res.points_left_m[:, 2], z)
    finally:
        BACKENDS.pop("constant")


def test_identity_rectification_converts_depth_and_disparity_with_doffs() -> None:
    rect = StereoRectification.identity((100, 50), 500.0, 0.2, doffs_px=10.0)
    d = rect.disparity_from_depth([5.0, 2.0])
    np.testing.assert_allclose(d, [10.0, 40.0])
    np.testing.assert_allclose(rect.depth_from_disparity(d), [5.0, 2.0])
    assert np.isnan(rect.depth_from_disparity([-10.0]))[0]
    with pytest.raises(InputError, match="baseline"):
        StereoRectification.identity((100, 50), 500.0, -0.2)


# ----------------------------------------------------------------------------------- bad input


def test_images_of_the_wrong_size_raise_a_clear_input_error() -> None:
    _, rig = ground_scene()
    proc = StereoProcessor(rig)
    img = np.zeros((100, 100, 3), np.uint8)
    with pytest.raises(InputError, match="100x100, the rig says 320x240"):
        proc.process(img, img)


def test_constant_and_empty_images_give_an_empty_result_or_an_error_never_a_crash() -> None:
    _, rig = ground_scene()
    proc = StereoProcessor(rig)
    flat = np.full((240, 320, 3), 128, np.uint8)
    res = proc.process(flat, flat)
    assert res.is_empty and "constant" in res.reason
    assert res.points_vehicle_m.shape == (0, 3) and res.cloud_rgb.shape == (0, 3)
    assert np.isnan(res.disparity_px).all()
    noise = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    res = proc.process(noise, np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8))
    assert res.reason == "" or "valid disparity" in res.reason  # unrelated images: few or no matches
    with pytest.raises(InputError, match="empty"):
        proc.process(np.zeros((0, 0, 3), np.uint8), flat)
    with pytest.raises(InputError, match="uint8"):
        proc.process(flat.astype(np.float32), flat)
    with pytest.raises(InputError, match="both colour or both gray"):
        proc.process(flat[..., 0], flat)


def test_gray_pairs_work_and_give_gray_colours() -> None:
    pair, rig = ground_scene()
    gl = cv2.cvtColor(pair.left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(pair.right, cv2.COLOR_RGB2GRAY)
    res = StereoProcessor(rig).process(gl, gr)
    assert res.density > 0.8
    assert np.all(res.rgb[:, 0] == res.rgb[:, 2])


def test_backend_and_triangulation_reject_mismatched_sizes() -> None:
    from groundmap.stereo import OpenCvSgbm, disparity_to_points

    img = np.zeros((20, 40), np.uint8)
    with pytest.raises(InputError, match="do not match"):
        OpenCvSgbm(StereoConfig()).compute(img, img, DisparitySearch.full(10, StereoConfig()))
    rect = StereoRectification.identity((40, 20), 100.0, 0.1)
    with pytest.raises(InputError, match=r"expects \(20, 40\)"):
        disparity_to_points(rect, np.zeros((10, 10), np.float32))


def test_a_band_just_short_of_the_true_disparity_is_widened_where_winners_pile_up_at_its_edge() -> None:
    from groundmap.stereo import OpenCvSgbm

    rng = np.random.default_rng(4)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (64, 260)).astype(np.float32), (0, 0), 1.0)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    left, right = texture[:, 20:220], texture[:, 60:260]  # right(x) = left(x + 40): d = 40 everywhere
    cfg = StereoConfig(max_disparity_px=64)
    # a band just short of the truth (OpenCV range 24..39): the matcher's winners sit at its upper edge
    too_low = DisparitySearch(np.full(64, 24, np.int32), np.full(64, 38, np.int32))
    widened = OpenCvSgbm(cfg)
    d = widened.compute(left, right, too_low)
    assert widened.strips_rematched > 0
    assert np.nanmedian(np.abs(d[:, 60:] - 40.0)) < 0.25
    d_cut = OpenCvSgbm(cfg.replace(band_edge_fraction=1.0)).compute(left, right, too_low)
    err_cut = np.abs(d_cut[np.isfinite(d_cut)] - 40.0)
    assert np.median(err_cut) >= 0.9 and np.mean(err_cut < 0.5) < 0.01  # stuck at the edge (39) or worse
    d_full = OpenCvSgbm(cfg).compute(left, right, DisparitySearch.full(64, cfg))
    assert np.nanmedian(np.abs(d_full[:, 60:] - 40.0)) < 0.25
