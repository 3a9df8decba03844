"""``stereo.match_scale``: the pair matched and triangulated at a fraction of its size, the odometry's full-size
rectified pair unchanged (issue 15, docs/stereo.md "Matching at reduced scale"); the VIS-NIR point index at the
points' spacing and its projection."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rasterio

from conftest import small_rig
from groundmap.errors import ConfigError
from groundmap.eval.score_run import evaluate_run
from groundmap.fusion.visnir import PixelPointIndex, _Projector
from groundmap.pipeline_config import PIPELINE_STEREO, PipelineConfig
from groundmap.rig import CameraModel, CameraModelName
from groundmap.runner import run_recording
from groundmap.stereo import StereoConfig, StereoProcessor
from groundmap.stereo.rectify import StereoRectification
from groundmap.stereo.synthetic import demo_rig, render_pair


def test_a_scaled_rectification_is_the_area_downscaled_grid_with_the_same_depths():
    rig = small_rig()
    assert rig.stereo is not None
    full = StereoRectification.from_rig(rig.stereo)
    half = full.scaled(0.5)
    assert full.scaled(1.0) is full
    assert half.size_px == (160, 120) and half.raw_size_px == (320, 240)
    # pixel centres of cv2.resize INTER_AREA: u' = (u + 0.5) / 2 - 0.5
    np.testing.assert_allclose(half.K_rect[0, 0], full.K_rect[0, 0] / 2)
    np.testing.assert_allclose(half.K_rect[:2, 2], (full.K_rect[:2, 2] + 0.5) / 2 - 0.5)
    # a half pixel's raw position is the mean of its 2x2 block's (the maps are smooth: bilinear is exact to 1e-3)
    for m_full, m_half in zip(full.maps_left, half.maps_left, strict=True):
        block = (m_full[0::2, 0::2] + m_full[1::2, 0::2] + m_full[0::2, 1::2] + m_full[1::2, 1::2]) / 4
        np.testing.assert_allclose(m_half, block, atol=1e-3)
    z = np.array([1.0, 2.5, 4.0])
    np.testing.assert_allclose(half.disparity_from_depth(z), full.disparity_from_depth(z) / 2, rtol=1e-6)
    np.testing.assert_allclose(half.depth_from_disparity(half.disparity_from_depth(z)), z, rtol=1e-6)
    ident = StereoRectification.identity((64, 48), 100.0, 0.1, doffs_px=3.0).scaled(0.5)
    assert ident.doffs_px == 1.5 and not ident.is_identity
    np.testing.assert_allclose(ident.maps_left[0][0, :3], [0.5, 2.5, 4.5])
    np.testing.assert_allclose(ident.maps_right[0][0, :3], [-2.5, -0.5, 1.5])


def test_matching_at_half_scale_keeps_the_full_size_pair_for_the_odometry_and_the_depth():
    rig = demo_rig()
    pair = render_pair(rig, seed=1)
    cfg = PIPELINE_STEREO.replace(native_median_px=5)
    full = StereoProcessor(rig, cfg)
    half = StereoProcessor(rig, cfg.replace(match_scale=0.5))
    assert half.rect is not half.match_rect and half.rect.size_px == full.rect.size_px
    assert half.config.max_depth_m == full.config.max_depth_m  # the same ground is mapped
    a, b = full.process(pair.left, pair.right), half.process(pair.left, pair.right)
    w, h = rig.stereo.left.size_px  # type: ignore[union-attr]
    assert b.left_rect.shape[:2] == a.left_rect.shape[:2] == (h, w)
    np.testing.assert_array_equal(b.left_rect, a.left_rect)  # the odometry's input is unchanged
    assert b.disparity_px.shape == (h // 2, w // 2) and "downscale" in b.cpu_ms
    # points of both: raw left pixels in the full-size raw image, depths agree
    za, zb = np.median(a.points_left_m[:, 2]), np.median(b.points_left_m[:, 2])
    assert abs(zb - za) < 0.01 * za
    assert np.nanmax(b.pixel_left_raw_px[:, 0]) > 0.9 * w
    # the flat ground's height in the voxel cloud (far voxels thin out at half scale, so not their extent)
    assert abs(np.median(b.cloud_vehicle_m[:, 2]) - np.median(a.cloud_vehicle_m[:, 2])) < 0.003


@pytest.mark.parametrize("value", [0, -0.5, 1.5, float("nan"), True])
def test_match_scale_outside_zero_to_one_is_refused(value):
    with pytest.raises(ConfigError, match=r"^stereo\.match_scale: must be a number within \(0, 1\], e\.g\. 0\.5"):
        StereoConfig(match_scale=value)


def test_match_scale_refused_on_the_command_line_with_one_line(sim_recording, tmp_path):
    cmd = [sys.executable, "-m", "groundmap.cli.main", "run", str(sim_recording), "-o", str(tmp_path / "o")]
    res = subprocess.run([*cmd, "--set", "stereo.match_scale=2"], capture_output=True, text=True, check=False)
    assert res.returncode == 1 and res.stdout == ""
    assert res.stderr.strip().splitlines() == [
        "groundmap: error: --set stereo.match_scale=2: stereo.match_scale: must be a number within (0, 1], "
        "e.g. 0.5 (1 = full resolution), got 2.0"
    ]
    assert not (tmp_path / "o").exists()


def test_too_small_a_matched_image_is_a_config_error():
    with pytest.raises(ConfigError, match=r"^stereo\.match_scale: 0\.05 of 320x240 px gives 16x12 px to match"):
        StereoProcessor(small_rig(), PIPELINE_STEREO.replace(match_scale=0.05))


def _elevation_on(grid_of: Path, other: Path) -> tuple[np.ndarray, np.ndarray]:
    """Both runs' elevation layers on the cells they share (the layers' extents follow their points)."""
    with (
        rasterio.open(grid_of / "layers" / "elevation.tif") as fa,
        rasterio.open(other / "layers" / "elevation.tif") as fb,
    ):
        a, b, ta, tb = fa.read(1), fb.read(1), fa.transform, fb.transform
    dc, dr = round((tb.c - ta.c) / ta.a), round((tb.f - ta.f) / ta.e)
    pad = max(abs(dc), abs(dr))
    big = np.full((a.shape[0] + b.shape[0] + 2 * pad, a.shape[1] + b.shape[1] + 2 * pad), np.nan)
    A, B = big.copy(), big.copy()
    A[pad : pad + a.shape[0], pad : pad + a.shape[1]] = a
    B[pad + dr : pad + dr + b.shape[0], pad + dc : pad + dc + b.shape[1]] = b
    both = np.isfinite(A) & np.isfinite(B)
    return A[both], B[both]


def test_half_scale_map_agrees_with_the_full_scale_map(sim_recording, sim_run, tmp_path):
    """The 2 s demo-profile recording (640x480, so 320x240 matched): measured median |difference| 10.4 mm, mean
    +6.7 mm (the ground-lag correction over-corrects at the coarser scale, docs/stereo.md), elevation error
    against truth 6.7 -> 10.0 mm. Tolerances: 15 mm median, 10 mm mean, 1.7x the full-scale error, 80 % of its
    cells; the paper profile (1600x1200 -> 800x600) keeps its error (docs/performance.md)."""
    cfg = PipelineConfig().updated({"stereo": {"match_scale": 0.5}, "run": {"figures": False}}, "test")
    out = tmp_path / "half"
    run_recording(sim_recording, out, config=cfg, progress=False, report=None)
    full_z, half_z = _elevation_on(sim_run, out)
    with rasterio.open(sim_run / "layers" / "elevation.tif") as f:
        n_full = int(np.isfinite(f.read(1)).sum())
    assert full_z.size >= 0.8 * n_full
    diff = half_z - full_z
    assert np.median(np.abs(diff)) < 0.015 and abs(np.mean(diff)) < 0.010
    err_full = evaluate_run(sim_run, sim_recording, write=False)["layers"]["elevation"]["median_abs_error"]
    err_half = evaluate_run(out, sim_recording, write=False)["layers"]["elevation"]["median_abs_error"]
    assert err_half <= 1.7 * err_full


def test_point_index_at_a_two_pixel_spacing_finds_the_point_under_a_pixel():
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.arange(0.5, 200, 2.0), np.arange(0.5, 60, 2.0))  # one point per 2x2 raw px
    px = np.stack([u.ravel(), v.ravel()], axis=1) + rng.uniform(-0.3, 0.3, (u.size, 2))
    pts = np.column_stack([px, np.full(len(px), 2.0)])
    index = PixelPointIndex(px, pts, spacing_px=2.0)
    q = rng.uniform([5, 5], [195, 55], (500, 2))
    found_pts, found = index.query(q, radius_px=2.0)
    assert found.all()
    assert np.max(np.hypot(*(found_pts[:, :2] - q).T)) <= 2.0
    # the nearest point is at most ~1.4 px away; the one returned is within a pixel of it
    nearest = np.min(np.hypot(px[None, :, 0] - q[:, None, 0], px[None, :, 1] - q[:, None, 1]), axis=1)
    assert np.median(np.hypot(*(found_pts[:, :2] - q).T) - nearest) < 0.5
    assert np.isfinite(index.depth_at(q)).mean() > 0.9  # the surface fit has its points at this spacing too
    with pytest.raises(Exception, match="spacing_px must be > 0"):
        PixelPointIndex(px, pts, spacing_px=0.0)


@pytest.mark.parametrize(
    "dist", [[-0.08, 0.03, 0.0002, -0.0001, 0.0], [-0.1, 0.02, 1e-3, -2e-4, 0.01, 0.1, 0.01, 0.002]]
)
def test_the_line_projection_gives_the_camera_models_bits(dist):
    cam = CameraModel(1600, 1200, [[1400.0, 0, 803.25], [0, 1401.1, 597.25], [0, 0, 1]], dist)
    p = np.random.default_rng(1).normal([0, 0, 2], [1.0, 1.0, 1.5], (5000, 3))
    p[:10, 2] = [0.0, -1.0, 1e-7, np.nan, 1.0, 1.0, np.inf, 2.0, 1e-6, 2e-6]
    uv_ref, in_ref = cam.project(p)
    uv, inside = _Projector(cam)(p)
    np.testing.assert_array_equal(uv, uv_ref)
    np.testing.assert_array_equal(inside, in_ref)
    assert _Projector(CameraModel(64, 48, np.eye(3), [0.1, 0, 0, 0], CameraModelName.PINHOLE_EQUI)).radtan is False
