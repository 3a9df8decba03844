"""Top-view layers on MapGeometry: known points in known cells, NaN where empty, the per-cell spectrum store."""

from __future__ import annotations

import numpy as np
import pytest

from groundmap.errors import InputError
from groundmap.fusion.spectral import LayerBands, false_colour, ndvi
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.layers import (
    CellBandAccumulator,
    CellBands,
    CellSpectra,
    flat_cells,
    rasterize_density,
    rasterize_elevation,
    rasterize_ndvi,
    rasterize_rgb,
    rasterize_thermal,
    rasterize_visnir_false_colour,
    rgb_to_uint8,
)

GEOM = MapGeometry(x_min_m=0.0, y_max_m=1.0, cell_m=0.5, rows=2, cols=3)  # x 0..1.5, y -0..1
# Cell (0, 0): x 0..0.5, y 0.5..1;  cell (1, 2): x 1..1.5, y 0..0.5.
PTS = np.array([[0.1, 0.9, 1.0], [0.2, 0.6, 3.0], [1.2, 0.1, -0.5], [5.0, 5.0, 9.0]])  # the last is outside


def test_elevation_is_the_mean_max_or_min_z_of_the_points_in_each_cell() -> None:
    mean = rasterize_elevation(GEOM, PTS)
    assert mean.shape == (2, 3) and mean.dtype == np.float32
    assert mean[0, 0] == pytest.approx(2.0) and mean[1, 2] == pytest.approx(-0.5)
    assert np.isnan(mean).sum() == 4
    assert rasterize_elevation(GEOM, PTS, "max")[0, 0] == pytest.approx(3.0)
    mn = rasterize_elevation(GEOM, PTS, "min")
    assert mn[0, 0] == pytest.approx(1.0) and mn.dtype == np.float32 and np.isnan(mn[0, 1])
    with pytest.raises(ValueError, match="median"):
        rasterize_elevation(GEOM, PTS, "median")


def test_density_is_points_per_square_metre_and_nan_where_empty() -> None:
    d = rasterize_density(GEOM, PTS)
    assert d[0, 0] == pytest.approx(2 / 0.25) and d[1, 2] == pytest.approx(4.0)
    assert np.isnan(d[1, 0])


def test_rgb_layer_is_the_mean_colour_and_converts_to_an_image_with_a_mask() -> None:
    rgb = np.array([[255, 0, 10], [0, 255, 20], [1, 2, 3], [9, 9, 9]], dtype=np.uint8)
    layer = rasterize_rgb(GEOM, PTS, rgb)
    assert layer.shape == (2, 3, 3) and layer.dtype == np.float32
    np.testing.assert_allclose(layer[0, 0], [127.5, 127.5, 15.0])
    img, valid = rgb_to_uint8(layer)
    assert img.dtype == np.uint8 and img[0, 0].tolist() == [128, 128, 15] and img[1, 2].tolist() == [1, 2, 3]
    assert valid.sum() == 2 and img[0, 1].tolist() == [0, 0, 0]


def test_thermal_and_ndvi_layers_average_the_point_values_ignoring_nan() -> None:
    t = np.array([20.0, np.nan, 30.0, 40.0])
    th = rasterize_thermal(GEOM, PTS, t)
    assert th[0, 0] == pytest.approx(20.0) and th[1, 2] == pytest.approx(30.0)
    nd = rasterize_ndvi(GEOM, PTS, np.array([0.8, 0.6, -0.1, 0.0]))
    assert nd[0, 0] == pytest.approx(0.7) and nd.dtype == np.float32


def test_visnir_false_colour_layer_averages_the_thirds_of_the_bands() -> None:
    spectra = np.tile(np.arange(6, dtype=np.float32), (4, 1))
    spectra[1] *= 3
    fc = rasterize_visnir_false_colour(GEOM, PTS, spectra)
    np.testing.assert_allclose(fc[0, 0], 2 * false_colour(np.arange(6.0)))
    assert np.isnan(fc[0, 1]).all()


def test_attributes_whose_length_differs_from_the_points_are_rejected() -> None:
    with pytest.raises(InputError, match="N = 4 points"):
        rasterize_thermal(GEOM, PTS, np.zeros(3))
    with pytest.raises(InputError, match=r"expected shape \(N, 3\)"):
        rasterize_rgb(GEOM, PTS, np.zeros((4, 4), np.uint8))
    with pytest.raises(InputError, match="points_world_m"):
        rasterize_density(GEOM, np.zeros((4, 2)))


def test_cell_spectra_store_only_cells_with_data_and_give_their_mean_spectra() -> None:
    wl = np.array([500.0, 670.0, 800.0, 900.0])
    spectra = np.array([[0.1, 0.1, 0.5, 0.5], [0.1, 0.1, 0.7, 0.7], [0.2, 0.2, 0.2, 0.2], [1, 1, 1, 1.0]])
    cells = CellSpectra.from_points(GEOM, PTS, spectra, wl)
    assert len(cells) == 2 and cells.cell_index.tolist() == [0, 5] and cells.count.tolist() == [2, 1]
    assert cells.sum.dtype == np.float32 and cells.mean.dtype == np.float32
    np.testing.assert_allclose(cells.mean[0], [0.1, 0.1, 0.6, 0.6], atol=1e-7)
    layer = cells.ndvi()
    assert layer.shape == (2, 3) and layer[0, 0] == pytest.approx(ndvi(cells.mean[0], wl))
    assert layer[1, 2] == pytest.approx(0.0) and np.isnan(layer[0, 1])
    assert cells.false_colour().shape == (2, 3, 3)
    assert cells.count_layer()[0, 0] == 2
    rows, cols = cells.rows_cols
    assert rows.tolist() == [0, 1] and cols.tolist() == [0, 2]
    custom = cells.index_layer(lambda m, w: m[:, np.searchsorted(w, 900.0)])
    assert custom[0, 0] == pytest.approx(0.6)


def test_merging_two_stores_equals_the_store_of_all_points() -> None:
    rng = np.random.default_rng(0)
    wl = np.linspace(400, 1000, 31)
    pts = np.column_stack([rng.uniform(-0.2, 1.7, 500), rng.uniform(-0.2, 1.2, 500), np.zeros(500)])
    spectra = rng.uniform(0, 1, (500, wl.size))
    spectra[7, 3] = np.nan  # a spectrum with a bad band is left out
    whole = CellSpectra.from_points(GEOM, pts, spectra, wl)
    merged = CellSpectra.from_points(GEOM, pts[:200], spectra[:200], wl).merge(
        CellSpectra.from_points(GEOM, pts[200:], spectra[200:], wl)
    )
    np.testing.assert_array_equal(merged.cell_index, whole.cell_index)
    np.testing.assert_array_equal(merged.count, whole.count)
    np.testing.assert_allclose(merged.mean, whole.mean, rtol=1e-6)
    _, _, inside = GEOM.cell_of(pts[:, 0], pts[:, 1])
    assert whole.count.sum() == np.count_nonzero(inside & np.all(np.isfinite(spectra), axis=1))
    with pytest.raises(InputError, match="differ"):
        whole.merge(CellSpectra.empty(GEOM, wl[:-1]))
    assert len(CellSpectra.empty(GEOM, wl).merge(CellSpectra.empty(GEOM, wl))) == 0


def test_cell_bands_give_the_ndvi_and_false_colour_of_the_cell_mean_spectra() -> None:
    rng = np.random.default_rng(1)
    wl = np.linspace(400, 1000, 61)
    pts = np.column_stack([rng.uniform(-0.2, 1.7, 400), rng.uniform(-0.2, 1.2, 400), np.zeros(400)])
    spectra = rng.uniform(0, 1, (400, wl.size))
    spectra[5, 2] = np.nan  # a spectrum with a bad band is left out of both stores
    bands = LayerBands.for_layers(wl, 30.0)
    full = CellSpectra.from_points(GEOM, pts, spectra, wl)
    compact = CellBands.from_points(GEOM, pts, bands.channels(spectra), bands)
    np.testing.assert_array_equal(compact.cell_index, full.cell_index)
    np.testing.assert_array_equal(compact.count, full.count)
    np.testing.assert_allclose(compact.ndvi(30.0), full.ndvi(30.0), atol=1e-6)
    np.testing.assert_allclose(compact.false_colour(), full.false_colour(), atol=1e-6)
    assert np.isnan(compact.ndvi()[~np.isfinite(full.ndvi(30.0))]).all()
    with pytest.raises(InputError, match="30 nm windows"):
        compact.ndvi(10.0)
    regridded = compact.regrid(MapGeometry(x_min_m=-0.5, y_max_m=1.5, cell_m=0.5, rows=4, cols=5))
    assert regridded.count.sum() == compact.count.sum() and regridded.ndvi().shape == (4, 5)
    halves = CellBands.from_points(GEOM, pts[:150], bands.channels(spectra[:150]), bands).merge(
        CellBands.from_points(GEOM, pts[150:], bands.channels(spectra[150:]), bands)
    )
    np.testing.assert_allclose(halves.sum, compact.sum, rtol=1e-12)


def test_the_accumulator_adds_frame_after_frame_across_tiles_and_far_apart_points() -> None:
    rng = np.random.default_rng(2)
    geom = MapGeometry(x_min_m=-100.0, y_max_m=100.0, cell_m=0.02, rows=10000, cols=10000)
    bands = LayerBands.for_layers(np.linspace(400, 1000, 31))
    frames = []
    for k in range(6):  # a strip driven along x, each frame crossing tile borders
        xy = np.column_stack([rng.uniform(k * 0.5, k * 0.5 + 1.5, 3000), rng.uniform(-0.8, 0.8, 3000)])
        frames.append((np.column_stack([xy, np.zeros(3000)]), rng.uniform(0, 1, (3000, 5))))
    far = np.array([[95.0, -95.0, 0.0], [-95.0, 95.0, 0.0], [0.01, 0.01, 0.0]])  # far apart in one frame
    frames.append((far, rng.uniform(0, 1, (3, 5))))
    acc = CellBandAccumulator(geom, bands, tile_cells=16)
    for pts, ch in frames:
        acc.add(pts, ch)
    pts_all = np.concatenate([p for p, _ in frames])
    ch_all = np.concatenate([c for _, c in frames])
    flat, inside = flat_cells(geom, pts_all)
    order = np.argsort(flat[inside], kind="stable")
    cells, starts = np.unique(flat[inside][order], return_index=True)
    got = acc.result()
    np.testing.assert_array_equal(got.cell_index, cells)
    np.testing.assert_array_equal(got.count, np.diff(np.r_[starts, inside.sum()]))
    np.testing.assert_allclose(got.sum, np.add.reduceat(ch_all[inside][order], starts, axis=0), rtol=1e-12)
    assert acc.n_points == pts_all.shape[0] and len(CellBandAccumulator(geom, bands).result()) == 0
