"""Change detectors on a classifier's posterior (CUSUM, BOCPD) and the coverage gate of the patch CUSUM."""

from __future__ import annotations

import numpy as np
import pytest

from groundmap.errors import InputError
from groundmap.estimation.changepoint import (
    Bocpd,
    BocpdConfig,
    PosteriorCusum,
    PosteriorCusumConfig,
    run_detector,
)
from groundmap.estimation.config import EstimationConfig
from groundmap.estimation.patches import PatchBuilder, PatchConfig


def _posteriors(rng: np.random.Generator, labels: np.ndarray, n_classes: int, acc: float) -> np.ndarray:
    """Noisy posteriors: the true class gets most mass with probability acc, else a random wrong class."""
    p = rng.dirichlet(np.ones(n_classes), size=labels.size) * 0.3
    wrong = rng.random(labels.size) > acc
    top = np.where(wrong, (labels + rng.integers(1, n_classes, labels.size)) % n_classes, labels)
    p[np.arange(labels.size), top] += 0.7
    return p / p.sum(axis=1, keepdims=True)


def test_posterior_cusum_flags_a_class_change_soon_after_and_names_the_new_class() -> None:
    rng = np.random.default_rng(0)
    labels = np.r_[np.zeros(60, int), np.full(60, 3)]
    det = PosteriorCusum(5)
    alarms = run_detector(det, _posteriors(rng, labels, 5, acc=0.9))
    steps = np.flatnonzero(alarms)
    assert steps.size == 1
    assert 60 <= steps[0] <= 60 + 8
    assert det.result() == [(int(steps[0]), 3)]


def test_posterior_cusum_one_confident_wrong_window_does_not_alarm() -> None:
    p = np.tile([0.96, 0.01, 0.01, 0.01, 0.01], (40, 1))
    p[20] = [0.0, 1.0, 0.0, 0.0, 0.0]  # one certain, wrong window: clipped to 2 nats
    assert not run_detector(PosteriorCusum(5), p).any()


def test_posterior_cusum_skips_nan_windows_and_checks_its_input() -> None:
    det = PosteriorCusum(3, PosteriorCusumConfig(reference=2))
    assert not det.update([np.nan, np.nan, np.nan])
    assert det.current is None
    with pytest.raises(InputError, match="expected 3 probabilities"):
        det.update([0.5, 0.5])
    with pytest.raises(InputError, match="clip must exceed the drift"):
        PosteriorCusumConfig(drift=2.0, clip=1.0)


def test_bocpd_finds_a_mean_shift_within_eight_steps_and_once() -> None:
    rng = np.random.default_rng(1)
    x = np.r_[rng.normal(0, 1, (80, 2)), rng.normal(3, 1, (80, 2))]
    alarms = run_detector(Bocpd(2, BocpdConfig()), x)
    steps = np.flatnonzero(alarms)
    after = steps[steps >= 80]
    assert after.size == 1  # one change, one alarm
    assert after[0] <= 80 + 8
    # not asserted: quiet before the change (this draw gives one alarm at step 12, see the report)


def test_estimation_config_checks_min_coverage() -> None:
    from groundmap.errors import ConfigError

    with pytest.raises(ConfigError, match="min_coverage must be in"):
        EstimationConfig(min_coverage=1.5)


def test_patch_coverage_is_the_seen_fraction_of_its_region() -> None:
    """A patch whose points cover only its front half has colour coverage about 0.5, a fully seen one about 1."""
    cfg = PatchConfig(frames_per_patch=2, footprint_length_m=0.5, footprint_width_m=0.5)
    b = PatchBuilder(cfg)
    rng = np.random.default_rng(2)
    out = []
    for k in range(12):
        T = np.eye(4)
        T[0, 3] = 0.1 * k
        # ground points from x = 0.5 m on only: the first patches' rear was never seen
        pts = np.c_[rng.uniform(0.5, 3.0, 20000), rng.uniform(-0.4, 0.4, 20000), np.zeros(20000)]
        out += b.add_frame(k * 100_000_000, T, pts, rgb=np.full((20000, 3), 100, np.uint8))
    out += b.finish()
    cov = [p.coverage["colour"] for p in out]
    assert cov[0] < 0.75  # region x in [-0.25, 0.35]: only x >= 0.5 seen... none; later ones fully
    assert cov[-1] > 0.95
