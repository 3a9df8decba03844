"""The 21 features against independent computations (numpy / scipy.stats)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import stats

from groundmap.errors import InputError
from groundmap.estimation.features import (
    FEATURE_GROUPS,
    FEATURE_NAMES,
    N_FEATURES,
    c1c2c3,
    group_slice,
    moments,
    patch_features,
    rms,
)


def _reference_moments(x: np.ndarray) -> np.ndarray:
    return np.array(
        [np.mean(x), np.var(x, ddof=0), stats.skew(x, bias=True), stats.kurtosis(x, fisher=False, bias=True)]
    )


def test_there_are_21_features_in_four_groups() -> None:
    assert N_FEATURES == 21 == len(FEATURE_NAMES)
    assert [len(v) for v in FEATURE_GROUPS.values()] == [12, 4, 4, 1]
    assert FEATURE_NAMES[group_slice("thermal")] == ("temp_mean", "temp_var", "temp_skew", "temp_kurt")
    with pytest.raises(InputError, match="unknown feature group"):
        group_slice("lidar")


def test_c1c2c3_follows_eqs_4_to_6_with_max_in_the_denominator() -> None:
    rgb = np.array([[200, 100, 50], [10, 20, 30], [255, 0, 0], [0, 0, 0]], dtype=np.uint8)
    c = c1c2c3(rgb)
    np.testing.assert_allclose(c[0], [np.arctan(200 / 100), np.arctan(100 / 200), np.arctan(50 / 200)])
    np.testing.assert_allclose(c[1], [np.arctan(10 / 30), np.arctan(20 / 30), np.arctan(30 / 20)])
    np.testing.assert_allclose(c[2], [np.pi / 2, 0.0, 0.0])
    assert np.all(np.isnan(c[3]))


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.integers(10, 200), elements=st.floats(-50, 50, allow_nan=False)))
def test_moments_equal_numpy_and_scipy_population_moments(x: np.ndarray) -> None:
    m, why = moments(x)
    if np.var(x) > 1e-6:
        assert why is None
        np.testing.assert_allclose(m, _reference_moments(x), rtol=1e-7, atol=1e-9)
    else:
        np.testing.assert_allclose(m[:2], [np.mean(x), np.var(x)], atol=1e-9)


def test_random_patches_give_the_scipy_features_in_every_column() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        n = int(rng.integers(20, 500))
        rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
        temp = rng.normal(25, 3, n)
        ndvi = np.clip(rng.normal(0.5, 0.2, n), -1, 1)
        acc = rng.normal(0, 0.1, int(rng.integers(20, 80)))
        fv = patch_features(rgb, temp, ndvi, acc)
        c = c1c2c3(rgb)
        ok = np.all(np.isfinite(c), axis=1)
        want = np.concatenate(
            [
                *(_reference_moments(c[ok, k]) for k in range(3)),
                _reference_moments(temp),
                _reference_moments(ndvi),
                [np.sqrt(np.mean(acc**2))],
            ]
        )
        np.testing.assert_allclose(fv.values, want, rtol=1e-9)
        assert fv.reasons == {}


def test_missing_sensors_give_nan_columns_with_a_reason() -> None:
    rng = np.random.default_rng(0)
    fv = patch_features(rng.integers(1, 255, (50, 3)), None, None, None)
    assert np.all(np.isfinite(fv.values[group_slice("colour")]))
    assert np.all(np.isnan(fv.values[12:]))
    assert fv.reasons == {"thermal": "no thermal data", "ndvi": "no NDVI data", "vibration": "no IMU data"}


def test_degenerate_patches_give_nan_with_a_reason_not_a_crash() -> None:
    fv = patch_features(np.full((30, 3), 128), np.full(30, 20.0), np.array([0.3, np.nan]), np.zeros(2))
    col = fv.as_dict()
    assert col["c1_mean"] == pytest.approx(np.arctan(1.0)) and col["c1_var"] == 0.0
    assert np.isnan(col["c1_skew"]) and np.isnan(col["temp_kurt"])
    assert "zero variance" in fv.reasons["colour"] and "zero variance" in fv.reasons["thermal"]
    assert np.all(np.isnan(fv.values[group_slice("ndvi")])) and fv.reasons["ndvi"] == "too few points (1 < 10)"
    assert np.isnan(col["accel_z_rms"]) and "too few IMU samples" in fv.reasons["vibration"]


def test_tiny_and_huge_values_neither_underflow_nor_overflow() -> None:
    x = np.array([8.6e-155, *([0.0] * 9)])
    m, why = moments(x)
    assert why is None and np.isfinite(m).all()
    np.testing.assert_allclose(m[2:], _reference_moments(x / 1e-155)[2:], rtol=1e-9)
    big = np.array([1e200, -1e200, 3e200, 0.0, 5e199] * 3)
    np.testing.assert_allclose(moments(big)[0][2:], _reference_moments(big / 1e200)[2:], rtol=1e-9)


def test_per_point_nans_are_dropped_from_their_group_only() -> None:
    rng = np.random.default_rng(5)
    temp = rng.normal(10, 1, 40)
    temp[::2] = np.nan
    m, _ = moments(temp)
    np.testing.assert_allclose(m, _reference_moments(temp[1::2]))


def test_rms_is_eq_11() -> None:
    assert rms([3.0, -4.0, 0.0, 0.0, 0.0])[0] == pytest.approx(np.sqrt(25 / 5))


def test_bad_colour_input_is_rejected() -> None:
    with pytest.raises(InputError, match=r"rgb: expected shape \(N, 3\)"):
        c1c2c3(np.zeros((4, 4)))
    with pytest.raises(InputError, match="non-negative"):
        c1c2c3(np.array([[-1.0, 0.0, 0.0]]))
    with pytest.raises(InputError, match=r"temperature_degc|thermal"):
        patch_features(None, np.zeros((3, 2)))
