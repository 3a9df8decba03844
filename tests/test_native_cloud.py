"""The compiled core's per-frame point kernels (issue 15, item 2) against their numpy / pykdtree references:
disparity -> points, the voxel grid, the k-NN of the statistical filter and the point map's box-grid merge.
Every kernel gives the same result for any thread count, and bad input is an InputError."""

from __future__ import annotations

import numpy as np
import pytest
from pykdtree.kdtree import KDTree

from conftest import small_rig
from groundmap import native
from groundmap.errors import InputError
from groundmap.mapping.pointmap import PointMap, PointMapResult
from groundmap.stereo.points import pixel_points, statistical_outlier_filter, voxel_grid
from groundmap.stereo.rectify import StereoRectification

pytestmark = pytest.mark.skipif(not native.available(), reason="compiled core not built")

VEHICLE_FROM_LEFT = np.array(
    [[0.0, 0.0, 1.0, 0.3], [-1.0, 0.0, 0.0, 0.05], [0.0, -1.0, 0.0, 0.9], [0.0, 0.0, 0.0, 1.0]]
)


def _disparity(rect: StereoRectification, rng: np.random.Generator, max_depth_m: float) -> np.ndarray:
    """Random disparities with NaN holes and values at and around the depth limit's disparity, in float32."""
    w, h = rect.size_px
    d = rng.uniform(-2.0, 60.0, (h, w)).astype(np.float32)
    d[rng.random((h, w)) < 0.2] = np.nan
    d_lim = np.float32(rect.focal_px * rect.baseline_m / max_depth_m - rect.doffs_px)
    edge = rng.random((h, w)) < 0.2
    around = np.array([np.nextafter(d_lim, -np.inf), d_lim, np.nextafter(d_lim, np.inf)], np.float32)
    d[edge] = rng.choice(around, int(edge.sum()))
    return d


def _assert_same_points(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> None:
    for name, x, y in zip(("left", "vehicle", "rgb", "raw", "index"), a, b, strict=True):
        assert x.shape == y.shape and x.dtype == y.dtype, name
        if name in ("left", "vehicle"):  # the 3x3 products may be summed in another order
            np.testing.assert_allclose(x, y, rtol=1e-13, atol=1e-13, err_msg=name)
        else:
            assert np.array_equal(x, y), name


@pytest.mark.parametrize("doffs_px", [0.0, 3.5])
@pytest.mark.parametrize("max_depth_m", [4.0, None])
def test_native_pixel_points_equal_the_numpy_reference_at_the_depth_limit_too(
    doffs_px: float, max_depth_m: float | None
) -> None:
    rng = np.random.default_rng(1)
    rect = StereoRectification.identity((97, 61), 410.0, 0.12, 47.3, 29.1, doffs_px)
    d = _disparity(rect, rng, 4.0)
    rgb = rng.integers(0, 256, (61, 97, 3), dtype=np.uint8)
    ref = pixel_points(rect, d, rgb, max_depth_m, VEHICLE_FROM_LEFT, method="numpy")
    got = pixel_points(rect, d, rgb, max_depth_m, VEHICLE_FROM_LEFT, method="native", workers=2)
    _assert_same_points(tuple(ref), tuple(got))
    assert 0 < got.pixel_index.size < d.size
    if max_depth_m is not None:  # the depth itself decides at the limit
        z = rect.focal_px * rect.baseline_m / (d.reshape(-1)[got.pixel_index].astype(np.float64) + doffs_px)
        assert np.all(z <= max_depth_m)


def test_native_pixel_points_use_the_raw_maps_of_a_distorted_rig_and_gray_images() -> None:
    rig = small_rig()
    assert rig.stereo is not None
    rect = StereoRectification.from_rig(rig.stereo)
    rng = np.random.default_rng(2)
    d = _disparity(rect, rng, 3.0)
    w, h = rect.size_px
    gray = rng.integers(0, 256, (h, w), dtype=np.uint8)
    ref = pixel_points(rect, d, gray, 3.0, rig.vehicle_from_left, method="numpy")
    got = pixel_points(rect, d, gray, 3.0, rig.vehicle_from_left, method="native")
    _assert_same_points(tuple(ref), tuple(got))
    assert np.array_equal(got.rgb[:, 0], got.rgb[:, 2])


def test_native_pixel_points_do_not_depend_on_the_thread_count() -> None:
    rng = np.random.default_rng(3)
    rect = StereoRectification.identity((160, 120), 300.0, 0.1)
    d = _disparity(rect, rng, 5.0)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    runs = [pixel_points(rect, d, rgb, 5.0, VEHICLE_FROM_LEFT, method="native", workers=t) for t in (1, 2, 3, 7)]
    for other in runs[1:]:
        assert all(np.array_equal(x, y) for x, y in zip(runs[0], other, strict=True))


def test_pixel_points_reject_bad_input() -> None:
    rect = StereoRectification.identity((20, 10), 100.0, 0.1)
    rgb = np.zeros((10, 20, 3), np.uint8)
    d = np.full((10, 20), 5.0, np.float32)
    with pytest.raises(InputError):
        pixel_points(rect, d[:, :5], rgb, 5.0, VEHICLE_FROM_LEFT)
    with pytest.raises(InputError):
        pixel_points(rect, d, rgb[:5], 5.0, VEHICLE_FROM_LEFT)
    with pytest.raises(InputError):
        pixel_points(rect, d, rgb.astype(np.float32), 5.0, VEHICLE_FROM_LEFT)  # type: ignore[arg-type]
    with pytest.raises(InputError):
        pixel_points(rect, d.astype(np.float64), rgb, 5.0, VEHICLE_FROM_LEFT, method="native")
    with pytest.raises(InputError):
        pixel_points(rect, d, rgb, 5.0, VEHICLE_FROM_LEFT, method="fast")  # type: ignore[arg-type]
    with pytest.raises(InputError):
        pixel_points(rect, d, rgb, 5.0, np.eye(3))
    # float64 disparities take the numpy path under "auto"
    auto = pixel_points(rect, d.astype(np.float64), rgb, 5.0, VEHICLE_FROM_LEFT)
    assert auto.pixel_index.size == d.size


# ---------------------------------------------------------------------------------------------------- voxel grid
def _by_position(xyz: np.ndarray, *rest: np.ndarray) -> list[np.ndarray]:
    order = np.lexsort(np.round(xyz, 9).T)
    return [xyz[order], *(r[order] for r in rest)]


def test_native_voxel_grid_equals_numpy_keeps_first_point_order_and_reads_uint8_as_is() -> None:
    rng = np.random.default_rng(4)
    p = np.cumsum(rng.normal(0, 0.004, (50_000, 3)), axis=0)  # a walk: runs of points share a voxel
    rgb = rng.integers(0, 256, (p.shape[0], 3), dtype=np.uint8)
    attr = rng.normal(0, 1, (p.shape[0], 2)).astype(np.float32)
    attr[rng.random(attr.shape) < 0.3] = np.nan
    for a in (rgb, attr):
        ref = _by_position(*voxel_grid(p, a, 0.02, method="numpy"))
        got = voxel_grid(p, a, 0.02, method="native")
        mine = _by_position(*got)
        assert np.array_equal(ref[2], mine[2])
        np.testing.assert_allclose(mine[0], ref[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(mine[1], ref[1], rtol=1e-6, equal_nan=True)
    # voxels come in the order of their first point
    key = np.floor(p * (1.0 / 0.02)).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    xyz, _, _ = voxel_grid(p, None, 0.02, method="native")
    expect = np.floor(p[np.sort(first)] * 50.0)
    assert np.array_equal(np.floor(xyz * 50.0), expect)
    as_float = voxel_grid(p, rgb.astype(np.float32), 0.02, method="native")
    assert all(np.array_equal(x, y) for x, y in zip(voxel_grid(p, rgb, 0.02, method="native"), as_float, strict=True))


def test_native_voxel_grid_does_not_depend_on_the_thread_count_over_several_blocks() -> None:
    rng = np.random.default_rng(5)
    p = rng.uniform(0, 1.0, (1_200_000, 3))  # more than two of the kernel's fixed blocks of points
    rgb = rng.integers(0, 256, (p.shape[0], 3), dtype=np.uint8)
    runs = [voxel_grid(p, rgb, 0.05, method="native", workers=t) for t in (1, 2, 5)]
    for other in runs[1:]:
        assert all(np.array_equal(x, y) for x, y in zip(runs[0], other, strict=True))
    assert runs[0][2].sum() == p.shape[0]


# ------------------------------------------------------------------------------------------- statistical filter
def _clouds() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(6)
    u, v = np.meshgrid(np.arange(0, 3, 0.02), np.arange(0, 2, 0.02))
    ground = np.stack([u.ravel(), v.ravel(), 0.01 * np.sin(u.ravel() * 3)], 1) + rng.normal(0, 0.004, (u.size, 3))
    speckle = rng.uniform([0, 0, 0.2], [3, 2, 1.5], (300, 3))
    far = np.array([[40.0, 40.0, 40.0], [40.01, 40.0, 40.0], [-30.0, 5.0, 2.0]])
    flat = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)
    return {
        "surface with speckle and far points": np.concatenate([ground, speckle, far]),
        "uniform volume": rng.uniform(-1, 1, (5000, 3)),
        "exactly flat": flat,
        "a line": np.stack([np.linspace(0, 1, 500), np.zeros(500), np.zeros(500)], 1),
        "duplicates": np.repeat(rng.uniform(0, 1, (400, 3)), 3, axis=0),
        "k + 1 points": rng.uniform(0, 1, (9, 3)),
    }


@pytest.mark.parametrize("name", list(_clouds()))
def test_native_knn_filter_keeps_exactly_the_pykdtree_mask_with_the_same_distances(name: str) -> None:
    p = _clouds()[name]
    for k in (1, 8, 16):
        if p.shape[0] <= k:
            continue
        ref = statistical_outlier_filter(p, k, 2.0, knn="pykdtree")
        got = statistical_outlier_filter(p, k, 2.0, knn="native", workers=2)
        assert np.array_equal(ref, got), (name, k)
        dist, _ = KDTree(p).query(p, k=k + 1)
        mine = native.core().knn_distances(np.ascontiguousarray(p), k, 2)
        np.testing.assert_allclose(mine, dist[:, 1:], rtol=1e-14, atol=0)
    if name == "surface with speckle and far points":
        assert not got[-3:].any() and got.mean() > 0.9


def test_native_knn_does_not_depend_on_the_thread_count_and_rejects_bad_input() -> None:
    p = _clouds()["surface with speckle and far points"]
    runs = [native.core().knn_distances(p, 8, t) for t in (1, 2, 4)]
    assert all(np.array_equal(runs[0], r) for r in runs[1:])
    bad = p.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputError):
        statistical_outlier_filter(bad, 8, 2.0, knn="native")
    with pytest.raises(InputError):
        statistical_outlier_filter(p, 0, 2.0, knn="native")
    with pytest.raises(InputError):
        statistical_outlier_filter(p, 8, 2.0, knn="kd")


# -------------------------------------------------------------------------------------------------- point map
def _feed(pm: PointMap, seed: int) -> list[object]:
    rng = np.random.default_rng(seed)
    stats: list[object] = []
    for i in range(12):
        n = int(rng.integers(200, 3000))
        centre = np.array([0.4 * i, 0.1 * np.sin(i), 0.0])
        p = centre + rng.normal(0, [0.6, 0.4, 0.02], (n, 3))
        attrs: dict[str, np.ndarray] = {"rgb": rng.uniform(0, 255, (n, 3)), "count": rng.integers(1, 9, n)}
        t = rng.normal(20, 2, n)
        t[rng.random(n) < 0.3] = np.nan
        attrs["temperature_degc"] = t
        if i >= 5:  # an attribute that appears later: NaN for the points already in the map
            attrs["ndvi"] = rng.uniform(-1, 1, n)
        if i == 7:
            p[:5] = np.nan  # dropped
        stats.append(pm.add(p, attrs))
    stats.append(pm.add(np.zeros((0, 3))))
    stats.append(pm.add(np.array([[500.0, 500.0, 0.0]])))  # apart from the map: appended
    return stats


def _assert_same_map(a: PointMapResult, b: PointMapResult) -> None:
    assert a.points_world.shape == b.points_world.shape
    np.testing.assert_allclose(b.points_world, a.points_world, rtol=0, atol=1e-12)  # same order
    assert a.attributes.keys() == b.attributes.keys()
    for name in a.attributes:
        np.testing.assert_allclose(b.attributes[name], a.attributes[name], rtol=1e-6, equal_nan=True, err_msg=name)


@pytest.mark.parametrize(("cell_m", "tile_m"), [(0.02, 1.0), (0.05, 0.3), (0.01, 0.01)])
def test_native_point_map_merges_like_the_numpy_reference_point_for_point(cell_m: float, tile_m: float) -> None:
    ref, got = PointMap(cell_m, tile_m=tile_m, method="numpy"), PointMap(cell_m, tile_m=tile_m, method="native")
    assert _feed(ref, 7) == _feed(got, 7)
    assert len(ref) == len(got) and ref.attribute_names == got.attribute_names
    _assert_same_map(ref.result(), got.result())


def test_point_map_rejects_an_unknown_method() -> None:
    with pytest.raises(InputError):
        PointMap(0.02, method="fast")  # type: ignore[arg-type]
