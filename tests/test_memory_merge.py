"""The point map's z tolerance (issue 16, memory): ground seen again with a height drift merges into its cubes."""

from __future__ import annotations

import numpy as np
import pytest

from groundmap import native
from groundmap.errors import ConfigError, InputError
from groundmap.mapping.config import MapConfig
from groundmap.mapping.pointmap import PointMap

METHODS = ["numpy", *(["native"] if native.available() else [])]
CELL_M = 0.02


def flat_ground(z_m: float) -> np.ndarray:
    """One point at the centre of every 2 cm column of a 1 m square, at a height 5 mm into its cube."""
    ij = (np.arange(50) + 0.5) * CELL_M
    x, y = np.meshgrid(ij, ij)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z_m)], 1)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("offset_m", [0.008, 0.015, -0.012])
def test_a_cloud_seen_again_within_the_tolerance_in_height_gives_no_new_points(method: str, offset_m: float) -> None:
    pm = PointMap(CELL_M, z_tolerance_m=0.02, method=method)
    pm.add(flat_ground(0.005), {"v": np.zeros(2500)})
    stats = pm.add(flat_ground(0.005 + offset_m), {"v": np.ones(2500)})
    res = pm.result()
    assert stats.n_after == len(res) == 2500  # every point of the second cloud joined the one of its column
    assert np.allclose(res.points_world[:, 2], 0.005 + offset_m / 2)
    assert np.all(res.attributes["count"] == 2) and np.allclose(res.attributes["v"], 0.5)


@pytest.mark.parametrize("method", METHODS)
def test_a_cloud_farther_in_height_than_the_tolerance_opens_new_cubes(method: str) -> None:
    pm = PointMap(CELL_M, z_tolerance_m=0.02, method=method)
    pm.add(flat_ground(0.005))
    pm.add(flat_ground(0.005 + 0.025))  # 2.5 cm above: another surface (or a drift beyond the tolerance)
    res = pm.result()
    assert len(res) == 5000 and np.all(res.attributes["count"] == 1)


@pytest.mark.parametrize("method", METHODS)
def test_without_a_tolerance_a_cloud_in_the_next_cube_up_opens_new_cubes(method: str) -> None:
    pm = PointMap(CELL_M, method=method)  # the plain box grid (z_tolerance_m=0)
    pm.add(flat_ground(0.005))
    pm.add(flat_ground(0.005 + 0.018))
    assert len(pm) == 5000


@pytest.mark.parametrize("method", METHODS)
def test_a_point_whose_own_cube_is_in_the_map_merges_there_not_into_a_nearer_one(method: str) -> None:
    pm = PointMap(CELL_M, z_tolerance_m=0.05, method=method)
    pm.add(np.array([[0.01, 0.01, 0.001], [0.01, 0.01, 0.039]]))  # cubes 0 and 1 of one column
    pm.add(np.array([[0.01, 0.01, 0.021]]))  # in cube 1, 2 cm from the lower point, 1.8 cm from the upper
    z = np.sort(pm.result().points_world[:, 2])
    assert z.tolist() == pytest.approx([0.001, 0.03])


@pytest.mark.parametrize("method", METHODS)
def test_a_new_point_joins_the_nearest_map_point_of_its_column_and_only_of_its_column(method: str) -> None:
    pm = PointMap(CELL_M, z_tolerance_m=0.03, method=method)
    pm.add(np.array([[0.01, 0.01, 0.001], [0.01, 0.01, 0.079], [0.03, 0.01, 0.045]]))
    pm.add(np.array([[0.01, 0.01, 0.051], [0.01, 0.01, 0.041], [0.05, 0.01, 0.045]]))
    res = pm.result()
    got = sorted(
        zip(res.points_world[:, 0].round(6), res.points_world[:, 2].round(6), res.attributes["count"], strict=True)
    )
    # 0.051 -> the point at 0.079 (2.8 cm) not 0.001 (5 cm); 0.041 -> 0.001 (4 cm) is beyond the tolerance and
    # 0.079 (3.8 cm) too: its own cube; (0.05, 0.01) has no map point in its column: its own cube
    assert got == [(0.01, 0.001, 1.0), (0.01, 0.041, 1.0), (0.01, 0.065, 2.0), (0.03, 0.045, 1.0), (0.05, 0.045, 1.0)]


def test_native_and_numpy_merge_a_drifting_noisy_ground_into_the_same_points() -> None:
    if not native.available():
        pytest.skip("the compiled core is not built")
    maps = {m: PointMap(CELL_M, z_tolerance_m=0.02, method=m) for m in ("native", "numpy")}
    rng = np.random.default_rng(3)
    for lap in range(6):
        p = np.stack([rng.uniform(0, 1, 20_000), rng.uniform(0, 1, 20_000), rng.normal(-0.004 * lap, 0.02, 20_000)], 1)
        for pm in maps.values():
            pm.add(p, {"v": p[:, 0]})
    a, b = maps["native"].result(), maps["numpy"].result()
    assert len(a) == len(b) and np.allclose(a.points_world, b.points_world, atol=1e-12)
    assert np.allclose(a.attributes["v"], b.attributes["v"], atol=1e-6)


def test_a_negative_tolerance_is_refused() -> None:
    with pytest.raises(InputError, match="z_tolerance_m must be a length >= 0"):
        PointMap(CELL_M, z_tolerance_m=-0.01)
    with pytest.raises(ConfigError, match="merge_z_tolerance_m must be >= 0"):
        MapConfig(merge_z_tolerance_m=-0.01)
