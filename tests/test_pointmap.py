"""The world point map: box grid merge (pcmerge semantics), weights, attributes, bounded memory."""

from __future__ import annotations

import numpy as np
import pytest

from groundmap.errors import InputError
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.pointmap import PointMap


def ground_patch(
    rng: np.random.Generator, x0: float, n: int = 20_000, noise_m: float = 0.002, size_m: float = 1.0
) -> np.ndarray:
    return np.stack([rng.uniform(x0, x0 + size_m, n), rng.uniform(0.0, size_m, n), rng.normal(0, noise_m, n)], 1)


def test_the_first_cloud_is_kept_as_it_is() -> None:
    rng = np.random.default_rng(0)
    p = ground_patch(rng, 0.0, 1000)
    pm = PointMap(0.05)
    stats = pm.add(p, {"temperature_degc": p[:, 0]})
    res = pm.result()
    assert stats.n_after == len(pm) == len(res) == 1000
    order = np.lexsort(res.points_world.T)
    assert np.allclose(res.points_world[order], p[np.lexsort(p.T)])
    assert res.attributes["count"].dtype == np.float32 and np.all(res.attributes["count"] == 1)


def test_points_outside_the_overlap_box_are_untouched_and_inside_become_cell_means() -> None:
    cell = 0.1
    a = np.array([[0.01, 0.01, 0.0], [0.02, 0.03, 0.0], [0.52, 0.5, 0.0], [5.0, 5.0, 0.0]])
    b = np.array([[0.05, 0.05, 0.0], [0.55, 0.55, 0.0], [9.0, 9.0, 0.0]])
    pm = PointMap(cell)
    pm.add(a, {"v": np.array([1.0, 2.0, 3.0, 4.0])})
    pm.add(b, {"v": np.array([6.0, 9.0, 7.0])})
    res = pm.result()
    got = {
        tuple(np.round(p, 6)): (float(v), float(c))
        for p, v, c in zip(res.points_world, res.attributes["v"], res.attributes["count"], strict=True)
    }
    # overlap box = [0.05, 5] x [0.05, 5] x [0, 0]: the map's first two points and (9, 9) are outside it
    assert got[(0.01, 0.01, 0.0)] == (1.0, 1.0)
    assert got[(0.02, 0.03, 0.0)] == (2.0, 1.0)
    assert got[(9.0, 9.0, 0.0)] == (7.0, 1.0)
    assert got[(0.05, 0.05, 0.0)] == (6.0, 1.0)  # inside, alone in its cell
    assert got[(5.0, 5.0, 0.0)] == (4.0, 1.0)
    assert got[(0.535, 0.525, 0.0)] == pytest.approx((6.0, 2.0))  # inside, one map + one new point
    assert len(res) == 6


def test_merges_weight_points_by_the_raw_points_they_stand_for() -> None:
    pm = PointMap(1.0)
    pm.add(np.array([[0.5, 0.5, 0.5], [2.5, 2.5, 2.5]]), {"count": np.array([9.0, 1.0]), "v": np.array([0.0, 0.0])})
    pm.add(np.array([[0.5, 0.5, 0.5], [2.5, 2.5, 2.5]]), {"v": np.array([10.0, 10.0])})
    res = pm.result()
    v = dict(zip(res.attributes["count"].tolist(), res.attributes["v"].tolist(), strict=True))
    assert v[10.0] == pytest.approx(1.0)  # 9 points at 0 and one at 10
    assert v[2.0] == pytest.approx(5.0)


def test_missing_values_are_left_out_of_each_attributes_mean() -> None:
    pm = PointMap(1.0)
    pm.add(
        np.array([[0.5, 0.5, 0.5], [0.6, 0.6, 0.6]]),
        {"rgb": np.array([[10.0, 20.0, 30.0], [np.nan, np.nan, np.nan]]), "t": np.array([np.nan, 5.0])},
    )
    pm.add(
        np.array([[0.5, 0.5, 0.5], [0.6, 0.6, 0.6]]), {"rgb": np.array([[30.0, 40.0, 50.0], [np.nan, np.nan, np.nan]])}
    )  # no "t" at all
    res = pm.result()
    assert len(res) == 1
    assert res.attributes["rgb"].shape == (1, 3)
    assert np.allclose(res.attributes["rgb"][0], [20.0, 30.0, 40.0])
    assert res.attributes["t"][0] == pytest.approx(5.0)
    assert res.attributes["count"][0] == 4.0
    assert np.allclose(res.points_world[0], [0.55, 0.55, 0.55])


def test_an_attribute_first_seen_later_is_nan_for_older_points() -> None:
    pm = PointMap(0.1)
    pm.add(np.array([[0.0, 0.0, 0.0]]))
    pm.add(np.array([[7.0, 7.0, 7.0]]), {"ndvi": np.array([0.4])})
    res = pm.result()
    nd = res.attributes["ndvi"][np.argsort(res.points_world[:, 0])]
    assert np.isnan(nd[0]) and nd[1] == pytest.approx(0.4)


def test_revisiting_the_same_ground_does_not_grow_the_map_but_new_ground_does() -> None:
    rng = np.random.default_rng(1)
    pm = PointMap(0.02)
    for _ in range(10):
        pm.add(ground_patch(rng, 0.0))
    n_one = len(pm)
    assert n_one <= (1.0 / 0.02 + 1) ** 2 * 2  # about one point per cell of the 1 m^2 patch
    for _ in range(10):
        pm.add(ground_patch(rng, 0.0))
    assert len(pm) == pytest.approx(n_one, rel=0.02)
    for k in range(1, 6):  # drive on: 0.5 m of new ground per cloud
        pm.add(ground_patch(rng, 0.5 * k))
    assert len(pm) > 2.5 * n_one
    assert pm.result().attributes["count"].sum() == pytest.approx(25 * 20_000)


def test_height_spread_within_a_map_cell_of_merged_flat_ground_stays_under_a_centimetre() -> None:
    rng = np.random.default_rng(2)
    pm = PointMap(0.01)
    for k in range(30):  # 30 overlapping noisy clouds with a little pose noise each
        p = ground_patch(rng, 0.1 * k, n=30_000, noise_m=0.004, size_m=1.5)
        p[:, 2] += rng.normal(0, 0.001)
        pm.add(p, {"rgb": rng.uniform(0, 255, (p.shape[0], 3))})
    res = pm.result()
    geo = MapGeometry.covering(0.0, 0.0, 4.4, 1.5, 0.05)
    r, c, inside = geo.cell_of(res.points_world[:, 0], res.points_world[:, 1])
    flat = (r * geo.cols + c)[inside]
    z = res.points_world[inside, 2]
    n = np.bincount(flat, minlength=geo.rows * geo.cols)
    mean = np.bincount(flat, weights=z, minlength=n.size) / np.maximum(n, 1)
    var = np.bincount(flat, weights=z**2, minlength=n.size) / np.maximum(n, 1) - mean**2
    std = np.sqrt(np.maximum(var[n > 10], 0))
    assert np.percentile(std, 95) < 0.01


def test_bad_inputs_raise_input_errors() -> None:
    with pytest.raises(InputError, match="cell_m"):
        PointMap(0.0)
    with pytest.raises(InputError, match="tile_m"):
        PointMap(0.1, tile_m=0.01)
    pm = PointMap(0.1)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        pm.add(np.zeros((4, 2)))
    with pytest.raises(InputError, match="attribute 'v'"):
        pm.add(np.zeros((4, 3)), {"v": np.zeros(3)})
    pm.add(np.zeros((4, 3)), {"v": np.zeros(4)})
    with pytest.raises(InputError, match="per point"):
        pm.add(np.zeros((4, 3)), {"v": np.zeros((4, 2))})
    with pytest.raises(InputError, match="count"):
        pm.add(np.zeros((2, 3)), {"count": np.array([1.0, -1.0])})


def test_non_finite_points_are_dropped_and_an_empty_cloud_is_a_no_op() -> None:
    pm = PointMap(0.1)
    stats = pm.add(np.array([[np.nan, 0, 0], [1.0, 1.0, 1.0]]))
    assert stats.n_new == 1 and len(pm) == 1
    assert pm.add(np.zeros((0, 3))).n_after == 1
    empty = PointMap(0.1).result()
    assert empty.points_world.shape == (0, 3) and empty.attributes["count"].shape == (0,)
