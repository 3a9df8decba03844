"""VIS-NIR line projection on a synthetic scene with known answers: a camera 1 m above flat ground, a horizontal
scan line in the distorted left image, ground spectra that depend on the world position, a moving vehicle."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundmap.errors import InputError
from groundmap.fusion.config import FusionConfig
from groundmap.fusion.spectral import ndvi
from groundmap.fusion.stages import VisNirStage
from groundmap.fusion.visnir import PixelPointIndex, VisNirPoints, line_points, project_lines
from groundmap.geometry import Trajectory, make_transform
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.layers import CellSpectra
from groundmap.rig import CameraModel, Rig, StereoRig, VisNirScanner
from groundmap.stage import RunWarning
from groundmap.types import VisNirLine

W, H = 320, 240
SPEED_MPS = 1.0
WL_NM = np.linspace(400.0, 1000.0, 61)


def _left() -> CameraModel:
    K = np.array([[300.0, 0.0, 161.0], [0.0, 300.0, 119.0], [0.0, 0.0, 1.0]])
    return CameraModel(W, H, K, np.array([-0.2, 0.04, 0.0005, -0.0005]), name="left")


def _vehicle_from_left() -> np.ndarray:
    vehicle_from_optical = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pitch_down = Rotation.from_euler("y", 30.0, degrees=True).as_matrix()
    return make_transform(pitch_down @ vehicle_from_optical, [0.2, 0.0, 1.0])


def _trajectory() -> Trajectory:
    t = np.array([0, 2_000_000_000], dtype=np.int64)
    return Trajectory(t, np.stack([make_transform(t=[0.0, 0.0, 0.0]), make_transform(t=[2.0 * SPEED_MPS, 0, 0])]))


def _ground_hits(cam: CameraModel, uv: np.ndarray, world_from_left: np.ndarray) -> np.ndarray:
    """World points z = 0 seen at raw pixels (Q, 2) by the left camera at ``world_from_left``."""
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), cam.K, cam.dist).reshape(-1, 2)
    d = np.concatenate([xy, np.ones((xy.shape[0], 1))], 1) @ world_from_left[:3, :3].T
    o = world_from_left[:3, 3]
    s = -o[2] / d[:, 2]
    return o + s[:, None] * d


def _stereo_frame(t_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Every raw left pixel of the lower image half with its ground point in the left frame at t_ns."""
    cam = _left()
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H // 2, H, dtype=np.float64))
    uv = np.column_stack([u.ravel(), v.ravel()])
    wfl = _trajectory().interpolate([t_ns])[0] @ _vehicle_from_left()
    world = _ground_hits(cam, uv, wfl)
    left = (world - wfl[:3, 3]) @ wfl[:3, :3]  # left_from_world applied to row vectors
    return uv, left


def _scanner(n_pixels: int = 120) -> VisNirScanner:
    # A slightly tilted horizontal line across the lower image, 160 px below the top.
    return VisNirScanner(
        n_pixels, WL_NM, np.array([20.0, 280.0 / (n_pixels - 1)]), np.array([170.0, 10.0 / (n_pixels - 1)])
    )


def _spectrum_at(world: np.ndarray) -> np.ndarray:
    """Grass (red edge) for y > 0, bare soil for y <= 0; brightness varies with x."""
    grass = np.where(WL_NM < 700, 0.05, 0.5)
    soil = 0.1 + 0.0002 * (WL_NM - 400)
    pick = (world[:, 1] > 0)[:, None]
    return np.where(pick, grass, soil) * (1.0 + 0.1 * np.sin(world[:, :1]))


def test_each_scanner_pixel_lands_on_the_ground_point_it_sees_at_the_line_stamp() -> None:
    cam, scanner, traj, vfl = _left(), _scanner(), _trajectory(), _vehicle_from_left()
    t_stereo = 500_000_000
    uv, pts = _stereo_frame(t_stereo)
    t_lines = t_stereo + np.array([-60_000_000, -20_000_000, 0, 30_000_000, 60_000_000], dtype=np.int64)
    truth = np.stack([_ground_hits(cam, scanner.line_in_left_px(), traj.interpolate([t])[0] @ vfl) for t in t_lines])
    refl = np.stack([_spectrum_at(x) for x in truth]).astype(np.float32)
    out = project_lines(t_lines, refl, t_stereo, uv, pts, scanner, cam, traj, vfl)
    assert isinstance(out, VisNirPoints)
    assert len(out) == t_lines.size * scanner.n_pixels  # flat ground: every pixel finds its point
    assert out.world_m.shape == (len(out), 3) and out.spectra.shape == (len(out), WL_NM.size)
    assert out.spectra.dtype == np.float32 and out.t_ns.dtype == np.int64
    err = np.linalg.norm(out.world_m - truth[out.line_index, out.pixel_index], axis=1)
    assert np.max(err) < 0.01  # less than a left pixel's footprint (about 1 cm at 2 m)
    np.testing.assert_array_equal(out.t_ns, t_lines[out.line_index])
    np.testing.assert_array_equal(out.spectra, refl[out.line_index, out.pixel_index])


def test_skipping_motion_compensation_would_misplace_lines_by_the_distance_driven() -> None:
    cam, scanner, vfl = _left(), _scanner(), _vehicle_from_left()
    t_stereo, t_line = 500_000_000, 560_000_000
    uv, pts = _stereo_frame(t_stereo)
    index = PixelPointIndex(uv, pts)
    naive, found = line_points(scanner.line_in_left_px(), index, cam)  # as if the stamps were equal
    wfl_s = _trajectory().interpolate([t_stereo])[0] @ vfl
    world_naive = naive[0] @ wfl_s[:3, :3].T + wfl_s[:3, 3]
    truth = _ground_hits(cam, scanner.line_in_left_px(), _trajectory().interpolate([t_line])[0] @ vfl)
    err = np.linalg.norm(world_naive - truth, axis=1)
    assert found.all()
    assert np.median(err) == pytest.approx(SPEED_MPS * 0.06, abs=0.01)


def test_ndvi_of_the_stitched_points_follows_the_ground_under_them() -> None:
    cam, scanner, traj, vfl = _left(), _scanner(), _trajectory(), _vehicle_from_left()
    parts = []
    for k, t_stereo in enumerate((400_000_000, 533_333_333)):
        uv, pts = _stereo_frame(t_stereo)
        t_lines = t_stereo + np.arange(-3, 4, dtype=np.int64) * 8_000_000
        truth = np.stack(
            [_ground_hits(cam, scanner.line_in_left_px(), traj.interpolate([t])[0] @ vfl) for t in t_lines]
        )
        refl = np.stack([_spectrum_at(x) for x in truth])
        parts.append(
            project_lines(t_lines, refl, t_stereo, uv, pts, scanner, cam, traj, vfl, line_index=np.arange(7) + 7 * k)
        )
    stitched = VisNirPoints.concatenate(parts)
    assert len(stitched) == 14 * scanner.n_pixels
    assert np.unique(stitched.line_index).tolist() == list(range(14))
    v = ndvi(stitched.spectra, stitched.wavelengths_nm)
    grass = stitched.world_m[:, 1] > 0.02
    soil = stitched.world_m[:, 1] < -0.02
    assert np.all(v[grass] > 0.8) and np.all(v[soil] < 0.2)


def test_pixels_with_no_stereo_point_nearby_are_dropped() -> None:
    cam, scanner, traj, vfl = _left(), _scanner(), _trajectory(), _vehicle_from_left()
    uv, pts = _stereo_frame(0)
    keep = uv[:, 0] < 160  # the right half of the image has no disparity
    refl = np.ones((1, scanner.n_pixels, WL_NM.size), np.float32)
    out = project_lines(np.array([0]), refl, 0, uv[keep], pts[keep], scanner, cam, traj, vfl)
    u_line = scanner.line_in_left_px()[:, 0]
    assert 0 < len(out) < scanner.n_pixels
    assert np.all(u_line[out.pixel_index] < 162)


def test_an_object_between_camera_and_ground_is_what_the_scanner_sees() -> None:
    cam, scanner = _left(), _scanner()
    uv, pts = _stereo_frame(0)
    near = uv[:, 0] > 200
    pts = pts.copy()
    pts[near] *= 0.5  # a box face at half the ground's distance covers the right of the image
    found_pts, found = line_points(scanner.line_in_left_px(), PixelPointIndex(uv, pts), cam)
    u_line = scanner.line_in_left_px()[:, 0]
    right = u_line > 205
    assert found.all()
    np.testing.assert_allclose(
        np.linalg.norm(found_pts[0, right], axis=1),
        0.5 * np.linalg.norm(_ground_left(cam, scanner)[right], axis=1),
        rtol=0.02,
    )


def _ground_left(cam: CameraModel, scanner: VisNirScanner) -> np.ndarray:
    wfl = _trajectory().interpolate([0])[0] @ _vehicle_from_left()
    world = _ground_hits(cam, scanner.line_in_left_px(), wfl)
    return (world - wfl[:3, 3]) @ wfl[:3, :3]


def test_reflectance_that_does_not_match_the_scanner_is_rejected() -> None:
    cam, scanner, traj, vfl = _left(), _scanner(), _trajectory(), _vehicle_from_left()
    uv, pts = _stereo_frame(0)
    with pytest.raises(InputError, match=r"expected \(L, P, B\) = \(2, 120, 61\)"):
        project_lines(np.array([0, 1]), np.zeros((2, 100, 61)), 0, uv, pts, scanner, cam, traj, vfl)
    with pytest.raises(InputError, match="integer ns"):
        project_lines(np.array([0.5]), np.zeros((1, 120, 61)), 0, uv, pts, scanner, cam, traj, vfl)
    with pytest.raises(InputError, match="points_left_m"):
        PixelPointIndex(uv, pts[:10])
    with pytest.raises(InputError, match=r"\(L, 4, 4\)"):
        line_points(scanner.line_in_left_px(), PixelPointIndex(uv, pts), cam, np.eye(3))


def test_an_empty_stereo_frame_gives_an_empty_point_set() -> None:
    cam, scanner, traj, vfl = _left(), _scanner(), _trajectory(), _vehicle_from_left()
    refl = np.ones((1, scanner.n_pixels, WL_NM.size), np.float32)
    out = project_lines(np.array([0]), refl, 0, np.zeros((0, 2)), np.zeros((0, 3)), scanner, cam, traj, vfl)
    assert len(out) == 0 and out.spectra.shape == (0, WL_NM.size)
    assert len(VisNirPoints.concatenate([out, VisNirPoints.empty(WL_NM)])) == 0


def test_lines_land_on_the_ground_through_terraced_stereo_depth_where_single_points_would_not() -> None:
    # SGM disparities come in 1/16 px steps: with a 4 cm baseline the ground 2 m ahead is a staircase of
    # fronto-parallel terraces a few rows deep. The scanner's ray must meet the ground, not a terrace.
    cam, scanner, traj, vfl = _left(), _scanner(), _trajectory(), _vehicle_from_left()
    t_stereo = 500_000_000
    uv, pts = _stereo_frame(t_stereo)
    fb = 300.0 * 0.04
    d_q = np.round(fb / pts[:, 2] * 16.0) / 16.0
    terraced = pts * ((fb / d_q) / pts[:, 2])[:, None]
    t_lines = t_stereo + np.arange(-60_000_000, 60_000_001, 8_000_000, dtype=np.int64)
    truth = np.stack([_ground_hits(cam, scanner.line_in_left_px(), traj.interpolate([t])[0] @ vfl) for t in t_lines])
    refl = np.ones((t_lines.size, scanner.n_pixels, WL_NM.size), np.float32)
    index = PixelPointIndex(uv, terraced)
    fitted = project_lines(t_lines, refl, t_stereo, index, None, scanner, cam, traj, vfl)
    single = project_lines(t_lines, refl, t_stereo, index, None, scanner, cam, traj, vfl, surface_radius_px=0.0)
    err_fit = np.linalg.norm(fitted.world_m - truth[fitted.line_index, fitted.pixel_index], axis=1)
    err_one = np.linalg.norm(single.world_m - truth[single.line_index, single.pixel_index], axis=1)
    assert len(fitted) == len(single) == t_lines.size * scanner.n_pixels
    assert np.median(err_fit) < 0.004 and np.percentile(err_fit, 99) < 0.01
    assert np.median(err_one) > 2 * np.median(err_fit)


def test_the_surface_fit_is_exact_on_a_plane_and_blind_where_the_window_is_empty() -> None:
    cam = _left()
    uv, pts = _stereo_frame(500_000_000)  # flat ground: inverse depth is linear in the normalised image coords
    index = PixelPointIndex(uv, pts)
    rng = np.random.default_rng(4)
    q = np.column_stack([rng.uniform(20, 300, 500), rng.uniform(135, 225, 500)])
    truth = _ground_hits(cam, q, _trajectory().interpolate([500_000_000])[0] @ _vehicle_from_left())
    wfl = _trajectory().interpolate([500_000_000])[0] @ _vehicle_from_left()
    z_true = ((truth - wfl[:3, 3]) @ wfl[:3, :3])[:, 2]
    z = index.depth_at(q)
    np.testing.assert_allclose(z, z_true, rtol=2e-3)  # locally linear in raw pixels: mild distortion only
    assert np.all(np.isnan(index.depth_at(np.array([[150.0, 40.0], [np.nan, 150.0]]))))  # above the points


def test_the_index_keeps_the_row_band_it_is_given_and_finds_only_points_within_the_radius() -> None:
    uv, pts = _stereo_frame(0)
    pts = pts.copy()
    pts[10] = np.nan  # a point without a position is left out
    band = PixelPointIndex(uv, pts, rows_px=(160.0, 180.0))
    near = (uv[:, 1] >= 160) & (uv[:, 1] <= 180) & np.isfinite(pts).all(axis=1)
    assert len(band) == np.count_nonzero(near)
    q = np.array([[100.2, 170.3], [100.2, 190.0], [100.2, 181.6], [100.2, 182.4]])
    got, found = band.query(q, radius_px=2.0)
    assert found.tolist() == [True, False, True, False]  # 2 px beyond the band's last row (180) is the limit
    np.testing.assert_allclose(got[0], pts[np.flatnonzero((uv[:, 0] == 100) & (uv[:, 1] == 170))[0]])
    with pytest.raises(InputError, match="spread over"):
        PixelPointIndex(np.array([[0.0, 0.0], [1e5, 1e5]]), np.ones((2, 3)))


def test_the_stage_reads_only_the_layer_bands_of_uint16_lines_and_gives_the_ndvi_of_the_full_conversion() -> None:
    cam, scanner, traj, vfl = _left(), _scanner(), _trajectory(), _vehicle_from_left()
    right = CameraModel(W, H, cam.K, cam.dist, name="right")
    rig = Rig(vehicle_from_left=vfl, stereo=StereoRig(cam, right, make_transform(t=[-0.04, 0, 0])), visnir=scanner)
    cfg = FusionConfig(visnir_band_px=40.0)
    stage = VisNirStage(rig, cfg, WL_NM, 0.02, lambda msg: None)
    t_stereo = 500_000_000
    uv, pts = _stereo_frame(t_stereo)
    t_lines = t_stereo + np.arange(-5, 6, dtype=np.int64) * 7_812_500
    truth = np.stack([_ground_hits(cam, scanner.line_in_left_px(), traj.interpolate([t])[0] @ vfl) for t in t_lines])
    dn = np.stack([np.rint(_spectrum_at(x) * 10000.0) for x in truth]).astype(np.uint16)  # (L, P, B)
    bil = np.ascontiguousarray(np.swapaxes(dn, 1, 2))  # as an ENVI BIL cube stores them: (L, B, P)
    for i, t in enumerate(t_lines):
        stage.update(VisNirLine(int(t), bil[i].T, i, scale=10000.0))
    world, point_ndvi, n = stage.place(t_stereo, None, lambda lo, hi: (uv, pts), traj)
    full = project_lines(
        t_lines, dn.astype(np.float32) / np.float32(10000.0), t_stereo, uv, pts, scanner, cam, traj, vfl
    )
    assert n == t_lines.size and world.shape == full.world_m.shape
    # The stage fits the surface over its row band only (another grid origin): the points agree to 0.1 mm.
    np.testing.assert_allclose(world, full.world_m, atol=1e-4)
    np.testing.assert_allclose(point_ndvi, ndvi(full.spectra, WL_NM, cfg.ndvi_width_nm), atol=2e-7)
    cells, placed, _ = stage.result()
    assert cells is not None and placed.shape == world.shape
    reference = CellSpectra.from_points(stage.geometry, full.world_m, full.spectra, WL_NM)
    np.testing.assert_array_equal(cells.cell_index, reference.cell_index)
    g = MapGeometry.covering(1.0, -1.5, 3.0, 1.5, 0.02)  # the accumulation grid is 10 km wide: look at the patch
    layer = cells.regrid(g).ndvi(cfg.ndvi_width_nm)
    assert np.count_nonzero(np.isfinite(layer)) == len(cells) > 100
    np.testing.assert_allclose(layer, reference.regrid(g).ndvi(cfg.ndvi_width_nm), atol=1e-6)
    bad = VisNirStage(rig, cfg, WL_NM, 0.02, lambda msg: None)
    bad.update(VisNirLine(int(t_stereo), np.zeros((scanner.n_pixels, 3), np.uint16), 0, scale=10000.0))
    assert bad.place(t_stereo, None, lambda lo, hi: (uv, pts), traj)[2] == 1 and bad.result()[0] is None


def test_lines_no_stereo_frame_places_are_said_once_with_their_count() -> None:
    """A stereo stream that ends early (cam0/data.csv cut) leaves the later lines off the map: said, not lost."""
    cam, scanner, traj, vfl = _left(), _scanner(), _trajectory(), _vehicle_from_left()
    right = CameraModel(W, H, cam.K, cam.dist, name="right")
    rig = Rig(vehicle_from_left=vfl, stereo=StereoRig(cam, right, make_transform(t=[-0.04, 0, 0])), visnir=scanner)
    said: list[str | RunWarning] = []
    stage = VisNirStage(rig, FusionConfig(visnir_band_px=40.0), WL_NM, 0.02, said.append)
    t_stereo = 500_000_000
    uv, pts = _stereo_frame(t_stereo)
    zeros = np.zeros((scanner.n_pixels, WL_NM.size), np.uint16)
    t_lines = t_stereo + np.arange(-20, 40, dtype=np.int64) * 7_812_500  # 156 ms before to 305 ms after
    for i, t in enumerate(t_lines):
        stage.update(VisNirLine(int(t), zeros, i, scale=10000.0))
    n = stage.place(t_stereo, None, lambda lo, hi: (uv, pts), traj)[2]
    assert said == []
    stage.result()
    unmatched = int(np.count_nonzero(np.abs(t_lines - t_stereo) > 100_000_000))
    assert n + unmatched == t_lines.size and unmatched > 20
    assert [w.message if isinstance(w, RunWarning) else w for w in said] == [
        f"VIS-NIR: {unmatched} of {t_lines.size} lines are farther than 100 ms from any stereo pair (before the "
        "first, after the last or in a gap of the stereo stream) and are not on the map"
    ]
