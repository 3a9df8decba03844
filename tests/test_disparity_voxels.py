"""The voxel grid straight from the disparity image (issue 15, item 2) and the lazily computed per-pixel arrays:
the same bits as the per-pixel path (pixel_points then voxel_grid) for any thread count, with and without a depth
limit, colour and gray; the VIS-NIR band of raw rows equals the selection from the full arrays."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import small_rig
from groundmap import native
from groundmap.errors import InputError
from groundmap.stereo.points import PixelArrays, disparity_voxel_grid, pixel_points, voxel_grid
from groundmap.stereo.rectify import StereoRectification

pytestmark = pytest.mark.skipif(not native.available(), reason="compiled core not built")

VEHICLE_FROM_LEFT = np.array(
    [[0.0, 0.0, 1.0, 0.3], [-1.0, 0.0, 0.0, 0.05], [0.0, -1.0, 0.0, 0.9], [0.0, 0.0, 0.0, 1.0]]
)


def _ground_disparity(rect: StereoRectification, rng: np.random.Generator) -> np.ndarray:
    """A tilted plane's disparity (many pixels a voxel, as on the ground) with noise, NaN holes and values at the
    depth limit's disparity, float32."""
    w, h = rect.size_px
    v = np.arange(h, dtype=np.float64)[:, None]
    d = (4.0 + 40.0 * v / h + rng.normal(0.0, 0.3, (h, w))).astype(np.float32)
    d[rng.random((h, w)) < 0.1] = np.nan
    d_lim = np.float32(rect.focal_px * rect.baseline_m / 4.0 - rect.doffs_px)
    edge = rng.random((h, w)) < 0.05
    around = np.array([np.nextafter(d_lim, -np.inf), d_lim, np.nextafter(d_lim, np.inf)], np.float32)
    d[edge] = rng.choice(around, int(edge.sum()))
    return d


def _per_pixel_path(
    rect: StereoRectification, d: np.ndarray, img: np.ndarray, max_depth_m: float | None, voxel_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    pts = pixel_points(rect, d, img, max_depth_m, VEHICLE_FROM_LEFT, method="native")
    xyz, rgb, count = voxel_grid(pts.points_vehicle_m, pts.rgb, voxel_m, method="native")
    return xyz, rgb, count, int(pts.pixel_index.size)


@pytest.mark.parametrize("max_depth_m", [4.0, None])
@pytest.mark.parametrize("gray", [False, True])
def test_disparity_voxel_grid_gives_the_bits_of_the_per_pixel_path(max_depth_m: float | None, gray: bool) -> None:
    rng = np.random.default_rng(5)
    rect = StereoRectification.identity((211, 157), 300.0, 0.1, 101.0, 80.0, 2.5)
    d = _ground_disparity(rect, rng)
    img = rng.integers(0, 256, (157, 211) if gray else (157, 211, 3), dtype=np.uint8)
    ref = _per_pixel_path(rect, d, img, max_depth_m, 0.02)
    got = disparity_voxel_grid(rect, d, img, max_depth_m, VEHICLE_FROM_LEFT, 0.02, workers=2)
    assert got[3] == ref[3] > 0
    assert ref[0].shape[0] < ref[3] // 2  # voxels of several points: the sums' order matters
    for a, b in zip(ref[:3], got[:3], strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)


@pytest.mark.parametrize("max_depth_m", [4.0, None])
def test_disparity_voxel_grid_over_several_blocks_does_not_depend_on_the_thread_count(
    max_depth_m: float | None,
) -> None:
    rng = np.random.default_rng(6)
    rect = StereoRectification.identity((1400, 800), 700.0, 0.12)  # > 2^19 points: two blocks
    d = _ground_disparity(rect, rng)
    img = rng.integers(0, 256, (800, 1400, 3), dtype=np.uint8)
    ref = _per_pixel_path(rect, d, img, max_depth_m, 0.01)
    assert ref[3] > 1 << 19
    for workers in (1, 3):
        got = disparity_voxel_grid(rect, d, img, max_depth_m, VEHICLE_FROM_LEFT, 0.01, workers=workers)
        assert got[3] == ref[3]
        assert all(np.array_equal(a, b) for a, b in zip(ref[:3], got[:3], strict=True)), workers


def test_disparity_voxel_grid_rejects_bad_input() -> None:
    rect = StereoRectification.identity((40, 30), 100.0, 0.1)
    d = np.full((30, 40), 5.0, np.float32)
    img = np.zeros((30, 40, 3), np.uint8)
    with pytest.raises(InputError, match="float32"):
        disparity_voxel_grid(rect, d.astype(np.float64), img, None, VEHICLE_FROM_LEFT, 0.02)
    with pytest.raises(InputError, match="voxel_m must be > 0"):
        disparity_voxel_grid(rect, d, img, None, VEHICLE_FROM_LEFT, 0.0)
    with pytest.raises(InputError, match="shape"):
        disparity_voxel_grid(rect, d[:-1], img, None, VEHICLE_FROM_LEFT, 0.02)
    xyz, rgb, count, n = disparity_voxel_grid(rect, np.full_like(d, np.nan), img, None, VEHICLE_FROM_LEFT, 0.02)
    assert n == 0 and xyz.shape == (0, 3) and rgb.shape == (0, 3) and count.shape == (0,)


@pytest.mark.parametrize("method", ["native", "numpy"])
def test_pixel_arrays_computed_on_use_equal_pixel_points_and_the_band_equals_the_selection(method: str) -> None:
    rig = small_rig()  # distorted: the raw maps are not the identity
    assert rig.stereo is not None
    rect = StereoRectification.from_rig(rig.stereo)
    rng = np.random.default_rng(7)
    d = _ground_disparity(rect, rng)
    w, h = rect.size_px
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    ref = pixel_points(rect, d, img, 4.0, rig.vehicle_from_left, method="native")
    lazy = PixelArrays(rect, d, img, 4.0, rig.vehicle_from_left, method=method)  # type: ignore[arg-type]
    assert lazy.native == (method == "native")
    band = (0.3 * h, 0.45 * h)
    raw_b, pts_b = lazy.in_raw_rows(*band)  # before the full arrays exist
    assert ("points_left_m" in vars(lazy)) == (method == "numpy")  # numpy: computed whole
    assert lazy.n_points == ref.pixel_index.size
    for name in ("points_left_m", "points_vehicle_m", "rgb", "pixel_left_raw_px", "pixel_index"):
        a, b = getattr(ref, name), getattr(lazy, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        if method == "native":
            assert np.array_equal(a, b), name
        else:  # numpy's transform may sum the 3x3 products in another order
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13, err_msg=name)
    sel = (ref.pixel_left_raw_px[:, 1] >= band[0]) & (ref.pixel_left_raw_px[:, 1] <= band[1])
    assert 0 < sel.sum() < sel.size
    np.testing.assert_array_equal(raw_b, ref.pixel_left_raw_px[sel])
    np.testing.assert_allclose(pts_b, ref.points_left_m[sel], rtol=1e-13, atol=1e-13)
    raw_again, pts_again = lazy.in_raw_rows(*band)  # from the full arrays now
    assert np.array_equal(raw_again, raw_b) and np.allclose(pts_again, pts_b, rtol=1e-13, atol=1e-13)
