"""NDVI and band math against real measured spectra (USGS splib07 / ECOSTRESS, tests/data/spectra)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from groundmap.errors import InputError
from groundmap.fusion.spectral import (
    LayerBands,
    band_mean,
    band_weights,
    check_covers,
    false_colour,
    false_colour_from_channels,
    ndvi,
    ndvi_from_channels,
)

DATA = Path(__file__).parent / "data" / "spectra"


def _spectra() -> tuple[np.ndarray, list[str], np.ndarray]:
    with (DATA / "spectra_400_1000nm_1nm.csv").open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    names = rows[0][1:]
    table = np.asarray(rows[1:], dtype=np.float64)
    return table[:, 0], names, table[:, 1:].T  # (B,), M names, (M, B)


def _reference() -> dict[str, tuple[float, float, float]]:
    with (DATA / "ndvi_670_800_reference.csv").open(newline="", encoding="utf-8") as f:
        return {
            r["material"]: (float(r["R670"]), float(r["R800"]), float(r["NDVI_670_800"])) for r in csv.DictReader(f)
        }


def test_ndvi_of_real_spectra_reproduces_every_reference_value_to_0_005() -> None:
    wl, names, spectra = _spectra()
    ref = _reference()
    got = ndvi(spectra, wl)
    assert got.shape == (len(names),) and got.dtype == np.float32
    for name, value in zip(names, got, strict=True):
        assert abs(float(value) - ref[name][2]) <= 0.005, name
    assert len(set(names) & set(ref)) == len(ref) == 28


def test_ndvi_matches_the_readme_examples_lawn_grass_and_asphalt() -> None:
    wl, names, spectra = _spectra()
    got = dict(zip(names, ndvi(spectra, wl).tolist(), strict=True))
    assert got["usgs:Lawn Grass GDS91 green"] == pytest.approx(0.894, abs=0.005)
    assert got["usgs:Asphalt GDS376 Blck Road old"] == pytest.approx(0.072, abs=0.005)
    assert got["usgs:Concrete GDS375 Lt Gry Road"] == pytest.approx(0.002, abs=0.005)


def test_band_mean_with_zero_width_is_the_reference_reflectance_at_670_and_800_nm() -> None:
    wl, names, spectra = _spectra()
    ref = _reference()
    r670 = band_mean(spectra, wl, 670.0)
    r800 = band_mean(spectra, wl, 800.0)
    for i, name in enumerate(names):
        assert r670[i] == pytest.approx(ref[name][0], abs=6e-5)
        assert r800[i] == pytest.approx(ref[name][1], abs=6e-5)


def test_band_averaging_window_averages_the_bands_inside_it() -> None:
    wl = np.arange(600.0, 900.0, 10.0)
    w = band_weights(wl, 670.0, width_nm=20.0)
    assert np.flatnonzero(w).tolist() == [6, 7, 8]  # 660, 670, 680 nm
    assert w.sum() == pytest.approx(1.0)
    spectrum = wl / 1000.0
    assert band_mean(spectrum, wl, 670.0, 20.0) == pytest.approx(0.670, abs=1e-6)


def test_zero_width_picks_exactly_the_nearest_band_on_a_coarse_grid() -> None:
    wl = np.array([650.0, 664.0, 678.0, 790.0, 806.0])
    assert np.flatnonzero(band_weights(wl, 670.0, 0.0)).tolist() == [1]
    assert np.flatnonzero(band_weights(wl, 800.0, 0.0)).tolist() == [4]


def test_wider_averaging_changes_ndvi_little_on_smooth_vegetation_spectra() -> None:
    wl, names, spectra = _spectra()
    grass = spectra[names.index("usgs:Lawn Grass GDS91 green")]
    assert ndvi(grass, wl, width_nm=10.0) == pytest.approx(0.894, abs=0.01)
    assert ndvi(grass, wl, width_nm=10.0) != ndvi(grass, wl, width_nm=0.0)


def test_ndvi_is_vectorised_over_leading_axes() -> None:
    wl, _, spectra = _spectra()
    cube = np.broadcast_to(spectra[:4], (5, 4, wl.size))
    out = ndvi(cube, wl)
    assert out.shape == (5, 4)
    np.testing.assert_array_equal(out[0], ndvi(spectra[:4], wl))


def test_ndvi_is_nan_where_red_plus_nir_is_zero() -> None:
    wl = np.array([670.0, 800.0])
    out = ndvi(np.array([[0.0, 0.0], [0.1, 0.3]]), wl)
    assert np.isnan(out[0]) and out[1] == pytest.approx(0.5)


def test_bands_that_miss_800_nm_raise_an_input_error_with_the_covered_range() -> None:
    wl = np.arange(400.0, 651.0, 2.0)
    with pytest.raises(InputError, match=r"cover 400\.0-650\.0 nm; NDVI needs 670 nm, 800 nm"):
        ndvi(np.zeros(wl.size), wl)
    with pytest.raises(InputError, match="NDVI needs 800 nm"):
        check_covers(np.arange(600.0, 701.0), [670.0, 800.0], "NDVI")


def test_spectra_whose_band_axis_disagrees_with_the_wavelengths_are_rejected() -> None:
    with pytest.raises(InputError, match="last axis"):
        ndvi(np.zeros((3, 7)), np.linspace(400, 1000, 8))
    with pytest.raises(InputError, match="strictly increasing"):
        ndvi(np.zeros(3), np.array([800.0, 670.0, 900.0]))
    with pytest.raises(InputError, match=">= 0 nm"):
        band_weights(np.arange(600.0, 900.0), 670.0, -1.0)


def test_false_colour_is_the_mean_of_the_first_second_and_last_third_of_the_bands() -> None:
    r = np.arange(9, dtype=np.float32)[None].repeat(2, axis=0)
    out = false_colour(r)
    assert out.shape == (2, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out[0], [1.0, 4.0, 7.0])
    np.testing.assert_allclose(false_colour(np.arange(10.0)), [1.5, 5.0, 8.0])  # 4 + 3 + 3 bands
    with pytest.raises(InputError, match="B >= 3"):
        false_colour(np.zeros((4, 2)))


def test_layer_bands_from_stored_uint16_lines_give_the_ndvi_and_false_colour_of_the_float_conversion() -> None:
    # A folder recording's line: the ENVI BIL row (bands x pixels, uint16 = reflectance x 10000), seen as
    # (pixels, bands); the channels sum its integers without converting any band to float.
    rng = np.random.default_rng(3)
    wl = 400.0 + 2.0 * np.arange(301)
    bil = rng.integers(0, 65536, (301, 1920), dtype=np.uint16)  # up to the full range: no overflow
    values = bil.T
    refl = values.astype(np.float32) / np.float32(10000.0)  # what VisNirLine.reflectance gives
    for width in (0.0, 10.0, 30.0):
        bands = LayerBands.for_layers(wl, width)
        ch = bands.channels(values, 10000.0)
        assert ch.shape == (1920, 5) and ch.dtype == np.float64
        np.testing.assert_allclose(ndvi_from_channels(ch), ndvi(refl, wl, width), atol=2e-7)
        np.testing.assert_allclose(false_colour_from_channels(ch), false_colour(refl), rtol=2e-7)
        red = np.flatnonzero(band_weights(wl, 670.0, width))
        assert bands.runs[0] == (red[0], red[-1] + 1)
        np.testing.assert_allclose(ch[:, 0], bil[red].astype(np.float64).mean(axis=0) / 10000.0, rtol=1e-12)
    float_ch = LayerBands.for_layers(wl, 10.0).channels(refl)  # float sources (bags) go the same way
    np.testing.assert_allclose(float_ch, LayerBands.for_layers(wl, 10.0).channels(values, 10000.0), rtol=1e-6)


def test_layer_bands_reject_bands_that_miss_ndvi_or_values_with_other_bands() -> None:
    with pytest.raises(InputError, match="NDVI needs 800 nm"):
        LayerBands.for_layers(np.linspace(400.0, 700.0, 31))
    bands = LayerBands.for_layers(np.linspace(400.0, 1000.0, 61))
    with pytest.raises(InputError, match="61 bands"):
        bands.channels(np.zeros((4, 60), np.uint16))
    assert np.isnan(ndvi_from_channels(np.zeros(5)))
