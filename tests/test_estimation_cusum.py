"""CUSUM (Page 1954): per feature, combined over groups and all features, offline over a table."""

from __future__ import annotations

import numpy as np
import pytest

from groundmap.errors import InputError
from groundmap.estimation.cusum import (
    ChangeDetector,
    CombinedCusum,
    Cusum,
    CusumConfig,
    DetectorConfig,
    detect_changes,
)
from groundmap.estimation.features import FEATURE_NAMES, N_FEATURES, group_slice

# The textbook parameters (h 5, reference 10) these behaviours were written for; the default is h 8 / ref 6.
TEXTBOOK = DetectorConfig(
    feature=CusumConfig(threshold=5.0, reference=10), combined=CusumConfig(threshold=5.0, reference=10, clip=5.0)
)


def _hand_cusum(x: np.ndarray, k: float, h: float, ref: int) -> list[int]:
    """An independent scalar implementation with restart, to check the estimator against."""
    alarms, i = [], 0
    while i < len(x):
        r = x[i : i + ref]
        if len(r) < ref:
            break
        mu, sd = r.mean(), r.std(ddof=1)
        sp = sn = 0.0
        j = i + ref
        while j < len(x):
            e = (x[j] - mu) / sd
            sp, sn = max(0.0, sp + e - k), max(0.0, sn - e - k)
            if sp > h or sn > h:
                alarms.append(j)
                break
            j += 1
        else:
            break
        i = j  # the alarming value opens the next reference window
    return alarms


def test_the_estimator_matches_a_hand_written_two_sided_cusum_with_restart() -> None:
    rng = np.random.default_rng(11)
    x = np.concatenate([rng.normal(0, 1, 60), rng.normal(3, 1, 60), rng.normal(-1, 1, 60)])
    c = Cusum(1, CusumConfig(drift=0.5, threshold=5.0, reference=10))
    got = [i for i, v in enumerate(x) if c.update(v)[0]]
    assert got == _hand_cusum(x, 0.5, 5.0, 10)
    assert any(60 <= g <= 64 for g in got) and any(120 <= g <= 124 for g in got)


def test_a_step_up_and_a_step_down_both_alarm_at_the_step() -> None:
    base = np.tile([1.0, -1.0], 10) * 0.1
    for step in (+5.0, -5.0):
        c = Cusum(1, CusumConfig(reference=20, threshold=5.0))
        out = [bool(c.update(v)[0]) for v in np.concatenate([base, base[:4] + step])]
        assert out.index(True) == 20


def test_no_alarm_while_learning_and_nan_values_are_skipped() -> None:
    c = Cusum(2, CusumConfig(reference=5, threshold=5.0))
    for v in ([0.0, np.nan], [1e6, 1.0], [0.0, 2.0], [1.0, 1.0], [2.0, 2.0]):
        assert not c.update(v).any()
    assert list(c.learning) == [False, True]
    assert not c.update([np.nan, 1.0]).any()


def test_a_stationary_gaussian_series_rarely_alarms() -> None:
    rng = np.random.default_rng(2)
    c = Cusum(1, CusumConfig(drift=0.5, threshold=5.0, reference=50))
    n = sum(bool(c.update(v)[0]) for v in rng.normal(0, 1, 3000))
    assert n <= 6  # ARL0 of (k=0.5, h=5) is several hundred samples


def test_the_combined_test_pools_small_shifts_of_many_features() -> None:
    rng = np.random.default_rng(4)
    p = 12
    x = rng.normal(0, 1, (80, p))
    x[40:] += 1.2  # 1.2 sigma everywhere: weak per feature, strong together
    comb = CombinedCusum(p, CusumConfig(reference=30, threshold=5.0, clip=5.0))
    first = next(i for i, row in enumerate(x) if comb.update(row))
    per = Cusum(p, CusumConfig(reference=30, threshold=5.0))
    per_first = next((i for i, row in enumerate(x) if per.update(row).any()), 999)
    assert 40 <= first <= 44 and first <= per_first


def test_one_wild_value_cannot_alarm_a_big_group_because_errors_are_clipped() -> None:
    rng = np.random.default_rng(9)
    comb = CombinedCusum(12, CusumConfig(reference=20, threshold=5.0, clip=5.0))
    for row in rng.normal(0, 1, (20, 12)):
        comb.update(row)
    row = rng.normal(0, 1, 12)
    row[3] = 1e6
    assert not comb.update(row)


def test_a_group_of_one_feature_is_that_features_two_sided_test() -> None:
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.normal(0, 1, 30), rng.normal(-4, 1, 10)])
    a = CombinedCusum(1, CusumConfig(reference=10, clip=3.0, threshold=5.0))
    b = Cusum(1, CusumConfig(reference=10, clip=3.0, threshold=5.0))
    assert [a.update([v]) for v in x] == [bool(b.update(v)[0]) for v in x]


def test_the_detector_reports_each_group_and_all_on_a_change_of_every_feature() -> None:
    rng = np.random.default_rng(8)
    x = rng.normal(0, 1, (50, N_FEATURES))
    x[30:] += 15.0
    table = detect_changes(x, config=TEXTBOOK)
    assert np.flatnonzero(table.all_alarms).tolist() == [30]
    for g in ("colour", "thermal", "ndvi", "vibration"):
        assert np.flatnonzero(table.detector_alarms(g)).tolist() == [30]
    assert table.feature_alarms[30:].any(axis=0).all()  # every feature flags it too
    det = ChangeDetector(config=TEXTBOOK)
    steps = [det.update(row) for row in x]
    assert steps[30].detectors(FEATURE_NAMES)[:5] == ["all", "colour", "thermal", "ndvi", "vibration"]


def test_absent_sensors_leave_their_group_silent() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(0, 1, (40, N_FEATURES))
    x[:, group_slice("thermal")] = np.nan
    x[25:, -1] += 10
    table = detect_changes(x, config=TEXTBOOK)
    assert not table.detector_alarms("thermal").any()
    assert np.flatnonzero(table.detector_alarms("vibration")).tolist() == [25]


def test_clipped_errors_need_a_sustained_change_to_alarm() -> None:
    x = np.concatenate([np.tile([1.0, -1.0], 10), [50.0, 0.0, 50.0, 50.0, 50.0, 50.0]])
    raw = Cusum(1, CusumConfig(reference=20, threshold=5.0))
    clipped = Cusum(1, CusumConfig(reference=20, clip=3.0, threshold=5.0))
    assert next(i for i, v in enumerate(x) if raw.update(v)[0]) == 20
    assert [i for i, v in enumerate(x) if clipped.update(v)[0]] == [23]  # 2.5, then 2.0, 4.5, 7.0 > 5


def test_a_restart_makes_every_test_learn_again() -> None:
    rng = np.random.default_rng(12)
    x = rng.normal(0, 1, (40, N_FEATURES))
    x[20:] += 20.0
    restart = np.zeros(40, dtype=bool)
    restart[20] = True  # a known nuisance change (e.g. the vehicle speed) at the same patch
    table = detect_changes(x, config=TEXTBOOK, restart_before=restart)
    assert not table.all_alarms[20:].any()
    with pytest.raises(InputError, match="restart_before"):
        detect_changes(x, restart_before=np.zeros(3, dtype=bool))


def test_bad_parameters_and_shapes_are_rejected() -> None:
    with pytest.raises(InputError, match="reference window"):
        CusumConfig(reference=1)
    with pytest.raises(InputError, match="threshold"):
        Cusum(1, CusumConfig(threshold=0.0))
    with pytest.raises(InputError, match="expected 2 value"):
        Cusum(2, CusumConfig(threshold=5.0)).update([1.0])
    with pytest.raises(InputError, match=r"\(P, 21\)"):
        detect_changes(np.zeros((3, 4)))
    with pytest.raises(InputError, match="unknown detector"):
        detect_changes(np.zeros((3, 21))).detector_alarms("sonar")


def test_features_a_run_cannot_have_are_left_out_of_the_combined_tests() -> None:
    """IMU + odometry: only the vibration column has values, so 'all' is the vibration test itself."""
    rng = np.random.default_rng(5)
    x = np.full((60, N_FEATURES), np.nan)
    x[:, -1] = rng.normal(0.0, 1.0, 60)
    x[40:, -1] += 6.0
    table = detect_changes(x, config=TEXTBOOK)
    assert np.array_equal(table.all_alarms, table.detector_alarms("vibration"))
    assert np.array_equal(table.all_alarms, table.detector_alarms("accel_z_rms"))
    assert not table.detector_alarms("thermal").any()  # groups with no feature at all stay silent
    assert table.all_alarms[40:45].any()
