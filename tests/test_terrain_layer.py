"""The terrain layer: BIC-chosen clusters of patch features, placed on the cells the patch footprints covered."""

from __future__ import annotations

import numpy as np

from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.terrain_layer import NO_CLASS, TERRAIN_COLOURS, cluster_terrain, rasterize_terrain


def test_cluster_terrain_finds_two_grounds_by_bic_and_keeps_nan_rows_out() -> None:
    rng = np.random.default_rng(0)
    x = np.r_[rng.normal(0, 1, (30, 4)), rng.normal(6, 1, (30, 4))]
    x[5, 1] = np.nan  # one missing value: placed by the other features
    x = np.r_[x, np.full((1, 4), np.nan)]
    seg = cluster_terrain(x)
    assert len(seg.names) == 2
    assert min(seg.criterion, key=lambda k: seg.criterion[k]) == 2
    assert seg.label[-1] == -1
    a, b = seg.label[:30], seg.label[30:60]
    assert np.all(a == a[0]) and np.all(b == b[0]) and a[0] != b[0]
    assert np.all(seg.probability[:60] > 0.9)


def test_rasterize_terrain_paints_the_footprints_with_the_majority_class() -> None:
    g = MapGeometry.covering(-1.0, -1.0, 5.0, 1.0, 0.1, 0.0)
    poses = np.tile(np.eye(4), (4, 2, 1, 1))
    for i in range(4):
        for j in range(2):
            poses[i, j, 0, 3] = i * 1.0 + j * 0.25
    cls, prob = rasterize_terrain(g, poses, np.array([0, 0, 1, -1]), np.array([0.9, 0.8, 0.7, 0.5]), 0.5, 0.5)
    r, c, _ = g.cell_of(np.array([0.1, 2.1, 3.1, 0.1]), np.array([0.0, 0.0, 0.0, 0.9]))
    assert cls[r[0], c[0]] == 0 and abs(prob[r[0], c[0]] - 0.9) < 1e-6
    assert cls[r[1], c[1]] == 1
    assert cls[r[2], c[2]] == NO_CLASS  # the unlabelled patch is not placed
    assert cls[r[3], c[3]] == NO_CLASS and np.isnan(prob[r[3], c[3]])
    assert TERRAIN_COLOURS[NO_CLASS][3] == 0
