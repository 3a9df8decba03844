"""CUSUM change detection (Page 1954) over the patch feature sequence.

Per feature, the test watches the standardised prediction errors ``e_t = (x_t - mean_before_t) / sigma``
(paper, "Change detection algorithm"): after each (re)start a reference window of ``reference`` finite values
learns the in-control mean and standard deviation (sample std, ddof 1); from then on the two one-sided sums

    S+_t = max(0, S+_{t-1} + e_t - drift)        S-_t = max(0, S-_{t-1} - e_t - drift)

are accumulated and an alarm is raised when either exceeds ``threshold`` (both in units of sigma). With a
finite ``clip`` each ``e_t`` is first limited to +-clip (winsorised), so that a single wild patch (a bump) cannot
alarm alone: it takes about ``threshold / (clip - drift)`` patches of sustained change. After an
alarm the test restarts: sums cleared, the alarming value is the first of a new reference window (it belongs to
the new ground). With ``adapt=True`` the mean and sigma keep being updated with every value before ``x_t``
(a running mean of the process since the restart) instead of being frozen after the reference window.

Combined detectors (a feature group, or all 21 features) pool the group's standardised errors into one
statistic, a standardised chi-square ``z_t = (sum_j u_tj - sum_j E[u]) / sqrt(sum_j Var[u])`` over the ``p_t``
finite features, with ``u = min(e^2, clip^2) / (1 + 1/n)`` (one wild value cannot alarm a whole group) whose
H0 law with ``n`` reference values is F(1, n - 1), and run a one-sided CUSUM ``S_t = max(0, S_{t-1} + z_t -
drift)`` on it: a change in any direction of any feature raises
it, several features changing together raise it faster. A group of one feature is that feature's two-sided
test. The combined test restarts its own reference windows after its alarm, independently of the per-feature
tests.

NaN values are skipped (no update, no alarm): a patch without thermal data does not move the thermal tests.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.estimation.features import FEATURE_GROUPS, FEATURE_NAMES
from groundmap.geometry import FloatArray

BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class CusumConfig:
    """Parameters of one CUSUM test. ``drift`` and ``threshold`` are in units of the reference sigma.

    Threshold 8 with a 6-patch reference (not the textbook 5 / 10, which ``groundmap.presets`` keeps as
    ``textbook-cusum``): on simulated 14 s grass-to-paved runs (seeds 0, 11, 23) grass alone varies enough (dry
    tufts, soil, slow temperature drift) that h = 5 raised an alarm before the change on 2 of 3 runs; h = 8
    raised none, at the cost of the vibration group flagging 2.4 s after the change on seed 23. On the demo's
    seed 7 every group flags 0.8-1.4 s after the change (docs/estimation.md).
    """

    drift: float = 0.5
    threshold: float = 8.0
    reference: int = 6
    adapt: bool = False
    clip: float = float("inf")  # standardised errors are clipped to +-clip (inf: not clipped, as in the paper)
    min_sigma: float = 1e-12  # absolute floor on the reference sigma (a constant reference would divide by 0)

    def __post_init__(self) -> None:
        if not (self.drift >= 0 and np.isfinite(self.drift)):
            raise InputError(f"CUSUM drift must be finite and >= 0, got {self.drift}")
        if not (self.threshold > 0 and np.isfinite(self.threshold)):
            raise InputError(f"CUSUM threshold must be finite and > 0, got {self.threshold}")
        if int(self.reference) < 2:
            raise InputError(f"CUSUM reference window must hold at least 2 values to learn sigma, got {self.reference}")
        if not self.clip > 0:
            raise InputError(f"CUSUM clip must be > 0, got {self.clip}")
        if not self.min_sigma > 0:
            raise InputError(f"CUSUM min_sigma must be > 0, got {self.min_sigma}")


class _Reference:
    """Per-feature running mean / variance since the last restart (Welford), vectorised over features."""

    def __init__(self, p: int, cfg: CusumConfig) -> None:
        self.cfg = cfg
        self.n = np.zeros(p, dtype=np.int64)
        self.mean = np.zeros(p)
        self.m2 = np.zeros(p)

    def add(self, x: FloatArray, mask: BoolArray) -> None:
        if not np.any(mask):
            return
        self.n[mask] += 1
        d = x[mask] - self.mean[mask]
        self.mean[mask] += d / self.n[mask]
        self.m2[mask] += d * (x[mask] - self.mean[mask])

    def ready(self) -> BoolArray:
        return self.n >= self.cfg.reference

    def sigma(self) -> FloatArray:
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.sqrt(self.m2 / np.maximum(self.n - 1, 1))
        floor = np.maximum(self.cfg.min_sigma, 1e-9 * np.abs(self.mean))
        return np.maximum(s, floor)

    def errors(self, x: FloatArray) -> FloatArray:
        return (x - self.mean) / self.sigma()

    def reset(self, mask: BoolArray) -> None:
        self.n[mask] = 0
        self.mean[mask] = 0.0
        self.m2[mask] = 0.0


class Cusum:
    """Two-sided CUSUM tests on ``n_features`` parallel series (one independent test per feature).

    ``update(x)`` takes (n_features,) values (NaN = missing) and returns (n_features,) bool alarms.
    """

    def __init__(self, n_features: int = 1, config: CusumConfig | None = None) -> None:
        if int(n_features) < 1:
            raise InputError(f"Cusum needs at least one feature, got {n_features}")
        self.config = config or CusumConfig()
        self.n_features = int(n_features)
        self._ref = _Reference(self.n_features, self.config)
        self.pos = np.zeros(self.n_features)
        self.neg = np.zeros(self.n_features)
        self.last_errors = np.full(self.n_features, np.nan)
        self._t = 0
        self._alarms: list[tuple[int, int]] = []

    @property
    def learning(self) -> BoolArray:
        """(n_features,) True while a test is still filling its reference window."""
        return ~self._ref.ready()

    @property
    def mean(self) -> FloatArray:
        return self._ref.mean.copy()

    @property
    def sigma(self) -> FloatArray:
        return self._ref.sigma()

    def _values(self, x: npt.ArrayLike) -> FloatArray:
        v = np.atleast_1d(np.asarray(x, dtype=np.float64))
        if v.shape != (self.n_features,):
            raise InputError(f"Cusum.update: expected {self.n_features} value(s), got shape {v.shape}")
        return v

    def update(self, x: npt.ArrayLike) -> BoolArray:
        """Feed one value per feature; returns which features alarm at this step."""
        v = self._values(x)
        finite = np.isfinite(v)
        ready = self._ref.ready()
        watch = finite & ready
        e = np.full(self.n_features, np.nan)
        alarm = np.zeros(self.n_features, dtype=bool)
        if np.any(watch):
            e[watch] = np.clip(self._ref.errors(v)[watch], -self.config.clip, self.config.clip)
            k = self.config.drift
            self.pos[watch] = np.maximum(0.0, self.pos[watch] + e[watch] - k)
            self.neg[watch] = np.maximum(0.0, self.neg[watch] - e[watch] - k)
            alarm = watch & ((self.pos > self.config.threshold) | (self.neg > self.config.threshold))
        self.last_errors = e
        # Learning values, and (with adapt) watched values that did not alarm, join the reference.
        grow = finite & (~ready | (self.config.adapt & ~alarm))
        self._ref.add(v, grow)
        if np.any(alarm):
            self.restart(alarm)
            self._ref.add(v, alarm)  # the alarming value opens the new reference window
            for j in np.flatnonzero(alarm):
                self._alarms.append((self._t, int(j)))
        self._t += 1
        return alarm

    def restart(self, mask: npt.ArrayLike | None = None) -> None:
        """Clear the sums and the reference of the features in ``mask`` (all when None)."""
        m = np.ones(self.n_features, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self.pos[m] = 0.0
        self.neg[m] = 0.0
        self._ref.reset(m)

    def result(self) -> list[tuple[int, int]]:
        """Every alarm so far as (step index, feature index)."""
        return list(self._alarms)


MIN_COMBINED_REFERENCE = 6


def _pooled_statistic(e: FloatArray, n_ref: npt.NDArray[np.int64], clip: float) -> float:
    """Standardised chi-square-like statistic of p standardised errors, exact in mean and variance under H0.

    With mean and sigma estimated from ``n`` Gaussian reference values, ``u = e^2 / (1 + 1/n)`` follows
    F(1, n - 1), mean ``nu / (nu - 2)``, variance ``2 nu^2 (nu - 1) / ((nu - 2)^2 (nu - 4))``: the sum over the
    group is centred and scaled with those, so a group is not biased towards alarms by a short reference.
    """
    nu = np.maximum(n_ref.astype(np.float64) - 1.0, 5.0)
    u = np.minimum(e * e, clip * clip) / (1.0 + 1.0 / np.maximum(n_ref, 1))
    mean = nu / (nu - 2.0)
    var = 2.0 * nu * nu * (nu - 1.0) / ((nu - 2.0) ** 2 * (nu - 4.0))
    return float((np.sum(u) - np.sum(mean)) / np.sqrt(np.sum(var)))


class CombinedCusum:
    """One CUSUM over a group of features: one-sided test on the standardised chi-square of their errors.

    With one feature it is that feature's two-sided test. ``update(x)`` takes (n_features,) and returns bool.
    """

    def __init__(self, n_features: int, config: CusumConfig | None = None) -> None:
        if int(n_features) < 1:
            raise InputError(f"CombinedCusum needs at least one feature, got {n_features}")
        self.config = config or DetectorConfig().combined
        self.n_features = int(n_features)
        if self.n_features > 1 and self.config.reference < MIN_COMBINED_REFERENCE:
            raise InputError(
                f"a combined CUSUM needs a reference window of at least {MIN_COMBINED_REFERENCE} "
                f"values (the F-distribution variance of its errors is finite only then), "
                f"got {self.config.reference}"
            )
        self._single = Cusum(1, self.config) if self.n_features == 1 else None
        self._ref = _Reference(self.n_features, self.config)
        self.stat = 0.0
        self._t = 0
        self._alarms: list[int] = []

    def update(self, x: npt.ArrayLike) -> bool:
        v = np.atleast_1d(np.asarray(x, dtype=np.float64))
        if v.shape != (self.n_features,):
            raise InputError(f"CombinedCusum.update: expected {self.n_features} value(s), got shape {v.shape}")
        if self._single is not None:
            alarm = bool(self._single.update(v)[0])
            self.stat = float(max(self._single.pos[0], self._single.neg[0]))
        else:
            finite = np.isfinite(v)
            ready = self._ref.ready()
            watch = finite & ready
            alarm = False
            p = int(np.count_nonzero(watch))
            if p:
                z = _pooled_statistic(self._ref.errors(v)[watch], self._ref.n[watch], self.config.clip)
                self.stat = max(0.0, self.stat + z - self.config.drift)
                alarm = self.stat > self.config.threshold
            grow = finite & (~ready | (self.config.adapt & (not alarm)))
            self._ref.add(v, grow)
            if alarm:
                self.restart()
                self._ref.add(v, finite)
        if alarm:
            self._alarms.append(self._t)
        self._t += 1
        return alarm

    def restart(self) -> None:
        self.stat = 0.0
        self._ref.reset(np.ones(self.n_features, dtype=bool))
        if self._single is not None:
            self._single.restart()

    def result(self) -> list[int]:
        """Step indices of every alarm so far."""
        return list(self._alarms)


@dataclass(frozen=True)
class DetectorConfig:
    """The parameters of the per-feature tests and of the combined (group / all) tests."""

    feature: CusumConfig = field(default_factory=CusumConfig)
    combined: CusumConfig = field(default_factory=lambda: CusumConfig(clip=5.0))


@dataclass(frozen=True)
class DetectionStep:
    """What one ``ChangeDetector.update`` found: per-feature alarms, per-group alarms, the all-feature alarm."""

    feature_alarms: BoolArray  # (n_features,)
    group_alarms: dict[str, bool]
    all_alarm: bool

    @property
    def any(self) -> bool:
        return self.all_alarm or any(self.group_alarms.values()) or bool(np.any(self.feature_alarms))

    def detectors(self, feature_names: tuple[str, ...]) -> list[str]:
        """Names of the detectors that alarmed: ``"all"``, group names, then feature names."""
        out = ["all"] if self.all_alarm else []
        out += [g for g, a in self.group_alarms.items() if a]
        out += [feature_names[j] for j in np.flatnonzero(self.feature_alarms)]
        return out


class ChangeDetector:
    """Per-feature, per-group and all-feature CUSUM over a feature-vector sequence (one vector per patch).

    Args:
        feature_names: column names (default the 21 features).
        groups: group name -> its feature names (default :data:`FEATURE_GROUPS`); groups whose features are all
            absent from ``feature_names`` are dropped.
        config: the test parameters.
        absent: features the run cannot have (its sensor is not there: every value NaN). They are left out of the
            group and all-feature tests, so that a run with one feature (IMU + odometry: the vibration) has one
            test of it, not the same test again with the combined test's parameters.
    """

    def __init__(
        self,
        feature_names: tuple[str, ...] = FEATURE_NAMES,
        groups: Mapping[str, tuple[str, ...]] | None = None,
        config: DetectorConfig | None = None,
        absent: Collection[str] = (),
    ) -> None:
        self.feature_names = tuple(feature_names)
        self.config = config or DetectorConfig()
        index = {n: j for j, n in enumerate(self.feature_names) if n not in absent}
        groups = FEATURE_GROUPS if groups is None else groups
        self.groups: dict[str, npt.NDArray[np.intp]] = {}
        for g, names in groups.items():
            cols = [index[n] for n in names if n in index]
            if cols:
                self.groups[g] = np.asarray(cols, dtype=np.intp)
        f, c = self.config.feature, self.config.combined
        self._features = Cusum(len(self.feature_names), f)

        def combined(p: int) -> CombinedCusum:
            # a group of one feature is exactly that feature's test (same parameters)
            return CombinedCusum(p, f if p == 1 else c)

        self._groups = {g: combined(cols.size) for g, cols in self.groups.items()}
        present = [j for j, n in enumerate(self.feature_names) if n not in absent]
        self._all_cols = np.asarray(present or range(len(self.feature_names)), dtype=np.intp)
        self._all = combined(self._all_cols.size)
        self._steps: list[DetectionStep] = []

    def update(self, x: npt.ArrayLike) -> DetectionStep:
        """Feed one feature vector (n_features,) float (NaN = missing); returns the alarms of this step."""
        v = np.atleast_1d(np.asarray(x, dtype=np.float64))
        if v.shape != (len(self.feature_names),):
            raise InputError(f"ChangeDetector.update: expected {len(self.feature_names)} features, got shape {v.shape}")
        step = DetectionStep(
            self._features.update(v),
            {g: self._groups[g].update(v[cols]) for g, cols in self.groups.items()},
            self._all.update(v[self._all_cols]),
        )
        self._steps.append(step)
        return step

    def restart(self) -> None:
        """Restart every test (sums cleared, references re-learnt), e.g. when a nuisance such as the vehicle
        speed changes and the learnt in-control behaviour no longer applies."""
        self._features.restart()
        for g in self._groups.values():
            g.restart()
        self._all.restart()

    def result(self) -> list[DetectionStep]:
        return list(self._steps)


@dataclass(frozen=True)
class DetectionTable:
    """Alarms of an offline run: (P, n_features) per feature, per group (P,), all features (P,)."""

    feature_alarms: BoolArray
    group_alarms: dict[str, BoolArray]
    all_alarms: BoolArray
    feature_names: tuple[str, ...]

    def detector_alarms(self, detector: str) -> BoolArray:
        """(P,) alarms of one detector: ``"all"``, a group name or a feature name."""
        if detector == "all":
            return self.all_alarms
        if detector in self.group_alarms:
            return self.group_alarms[detector]
        if detector in self.feature_names:
            return self.feature_alarms[:, self.feature_names.index(detector)]
        known = ["all", *self.group_alarms, *self.feature_names]
        raise InputError(f"unknown detector {detector!r} (known: {', '.join(known)})")


def detect_changes(
    features: npt.ArrayLike,
    feature_names: tuple[str, ...] = FEATURE_NAMES,
    groups: Mapping[str, tuple[str, ...]] | None = None,
    config: DetectorConfig | None = None,
    restart_before: npt.ArrayLike | None = None,
) -> DetectionTable:
    """Run a :class:`ChangeDetector` over a (P, n_features) table, row by row (the online run, offline).

    ``restart_before`` (P,) bool restarts every test just before the marked rows. Features without a finite value
    in any row are the run's absent ones (:class:`ChangeDetector`).
    """
    table = np.asarray(features, dtype=np.float64)
    if table.ndim != 2 or table.shape[1] != len(feature_names):
        raise InputError(f"detect_changes: expected a (P, {len(feature_names)}) feature table, got {table.shape}")
    restart = np.zeros(table.shape[0], dtype=bool) if restart_before is None else np.asarray(restart_before, dtype=bool)
    if restart.shape != (table.shape[0],):
        raise InputError(f"restart_before: expected shape ({table.shape[0]},), got {restart.shape}")
    has_value: BoolArray = np.asarray(np.isfinite(table).any(axis=0), dtype=bool)
    absent = [n for j, n in enumerate(feature_names) if not has_value[j]]
    det = ChangeDetector(tuple(feature_names), groups, config, absent if table.shape[0] else ())
    steps = []
    for row, r in zip(table, restart, strict=True):
        if r:
            det.restart()
        steps.append(det.update(row))
    p = table.shape[0]
    fa = np.stack([s.feature_alarms for s in steps]) if steps else np.zeros((0, table.shape[1]), dtype=bool)
    ga = {g: np.array([s.group_alarms[g] for s in steps], dtype=bool).reshape(p) for g in det.groups}
    for g, names in (FEATURE_GROUPS if groups is None else groups).items():  # absent groups: listed, silent
        if g not in ga and any(n in feature_names for n in names):
            ga[g] = np.zeros(p, dtype=bool)
    aa = np.array([s.all_alarm for s in steps], dtype=bool).reshape(p)
    return DetectionTable(fa, ga, aa, tuple(feature_names))
