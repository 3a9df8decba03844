"""The costs of a run outside its sensor stages: what `groundmap run` imports before it works, the report's
time-series decimation, and the exact equivalence of the fast paths of the patches and the vibration layer."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from groundmap.estimation.patches import PatchBuilder, PointSet
from groundmap.geometry import make_transform
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.vibration_layer import _covered_cells, rasterize_vibration_rms
from groundmap.report.figures import decimate_min_max


def test_the_run_path_imports_neither_plotting_nor_scipy_signal() -> None:
    code = (
        "import sys, groundmap.cli.main, groundmap.runner; "
        "print(sorted(m for m in ('matplotlib', 'scipy.signal', 'scipy.stats') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip() == "[]", done.stdout


def test_a_long_series_is_cut_to_its_per_column_envelope_in_time_order() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(10_000) * 0.01
    y = rng.normal(size=t.size)
    y[1234] = 50.0
    tt, yy = decimate_min_max(t, y, 100)
    assert tt.size == 200 and np.all(np.diff(tt) >= 0)
    assert yy.max() == 50.0 and yy.min() == y.min()
    for k in range(100):  # each column's min and max are kept
        col = y[k * 100 : (k + 1) * 100]
        assert yy[2 * k : 2 * k + 2].min() == col.min() and yy[2 * k : 2 * k + 2].max() == col.max()
    short_t, short_y = decimate_min_max(t[:150], y[:150], 100)
    assert short_t.size == 150 and np.array_equal(short_y, y[:150])


def test_covered_cells_are_each_sample_cell_pair_once_in_sorted_order() -> None:
    rng = np.random.default_rng(2)
    n, k, cols = 50, 400, 97
    r0, c0 = rng.integers(0, 60, n), rng.integers(0, 60, n)
    r = r0[:, None] + rng.integers(0, 12, (n, k))
    c = c0[:, None] + rng.integers(0, 9, (n, k))
    inside = rng.random((n, k)) < 0.8
    inside[7] = False  # a sample wholly off the map
    cells, who = _covered_cells(r, c, inside, cols)
    sample = np.broadcast_to(np.arange(n)[:, None], r.shape)
    n_cells = 100 * cols
    key = np.unique(sample[inside] * n_cells + (r * cols + c)[inside])  # the plain formulation
    assert np.array_equal(cells, key % n_cells) and np.array_equal(who, key // n_cells)


def test_the_vibration_layer_is_the_rms_over_the_footprints() -> None:
    g = MapGeometry(0.0, 0.0, 0.02, 100, 200)  # 4 m x 2 m
    still = np.stack([make_transform(None, [1.0, -1.0, 0.0])] * 100)  # 100 samples at one pose
    a = np.linspace(0.1, 1.0, 100)
    rms, count = rasterize_vibration_rms(g, still, a, 0.54, 0.70)
    covered = count > 0
    assert np.all(count[covered] == 100) and 27 * 35 <= covered.sum() <= 28 * 36  # 0.54 m x 0.70 m in 2 cm cells
    assert np.allclose(rms[covered], np.sqrt(np.mean(a**2)), rtol=1e-6) and np.isnan(rms[~covered]).all()
    driving = np.stack([make_transform(None, [1.0 + 0.01 * i, -1.0, 0.0]) for i in range(100)])
    rms, count = rasterize_vibration_rms(g, driving, np.ones(100), 0.54, 0.70)
    assert 50 <= count.max() <= 56 and np.allclose(rms[count > 0], 1.0)  # a cell is under ~54 of the poses


def test_frame_parts_give_the_patches_of_one_concatenated_point_set() -> None:
    rng = np.random.default_rng(3)
    one, parts = PatchBuilder(), PatchBuilder()
    got_one, got_parts = [], []
    for i in range(40):
        T = make_transform(None, [0.107 * i, 0.0, 0.0])
        n, m = 3000, 1500
        cloud = np.stack([rng.uniform(0.107 * i, 0.107 * i + 6, n), rng.uniform(-2, 2, n), np.zeros(n)], axis=1)
        vis = np.stack([rng.uniform(0.107 * i, 0.107 * i + 3, m), rng.uniform(-0.5, 0.5, m), np.zeros(m)], axis=1)
        rgb = rng.uniform(0, 255, (n, 3)).astype(np.float32)
        temp = rng.normal(20, 1, n).astype(np.float32)
        ndvi = rng.uniform(-1, 1, m).astype(np.float32)
        t = 10**9 + i * 133_333_333
        got_one += one.add_frame(
            t,
            T,
            np.concatenate([cloud, vis]),
            rgb=np.concatenate([rgb, np.full((m, 3), np.nan, np.float32)]),
            temperature_degc=np.concatenate([temp, np.full(m, np.nan, np.float32)]),
            ndvi=np.concatenate([np.full(n, np.nan, np.float32), ndvi]),
        )
        got_parts += parts.add_frame_parts(t, T, [PointSet(cloud, rgb, temp), PointSet(vis, ndvi=ndvi)])
    assert len(got_one) == len(got_parts) > 5
    for a, b in zip(got_one, got_parts, strict=True):
        assert a.n_points == b.n_points > 0
        assert np.array_equal(a.features.values, b.features.values, equal_nan=True)
        assert a.reasons == b.reasons
