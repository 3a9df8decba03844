"""Scoring change detections against true change points: detection delay, misses and false alarms."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError


@dataclass(frozen=True)
class ChangeScore:
    """How a detector's alarms compare with the true changes.

    ``delays_s[i]``: seconds from true change ``i`` to the first alarm in ``[truth_i, truth_i + max_delay_s]``
    (and before the next true change), NaN when missed. Every other alarm is a false alarm (``early`` counts
    those that came in the ``max_delay_s`` before a true change: flagged before the ground changed).
    """

    delays_s: npt.NDArray[np.float64]
    matched_alarm_ns: npt.NDArray[np.int64]  # (n_truth,) -1 when missed
    false_alarm_ns: npt.NDArray[np.int64]
    early: int
    duration_s: float

    @property
    def detected(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.delays_s)))

    @property
    def missed(self) -> int:
        return int(self.delays_s.size - self.detected)

    @property
    def false_alarms(self) -> int:
        return int(self.false_alarm_ns.size)

    @property
    def false_alarms_per_5min(self) -> float:
        return float(self.false_alarms / (self.duration_s / 300.0)) if self.duration_s > 0 else float("nan")

    def to_dict(self) -> dict[str, object]:
        return {
            "delays_s": [None if not np.isfinite(d) else float(d) for d in self.delays_s],
            "detected": self.detected,
            "missed": self.missed,
            "false_alarms": self.false_alarms,
            "early_alarms": self.early,
            "false_alarm_ns": [int(t) for t in self.false_alarm_ns],
            "duration_s": self.duration_s,
            "false_alarms_per_5min": self.false_alarms_per_5min,
        }


def score_changes(
    alarm_ns: npt.ArrayLike, truth_ns: npt.ArrayLike, *, max_delay_s: float, duration_s: float | None = None
) -> ChangeScore:
    """Match alarms (K,) int ns to true change stamps (T,) int ns; ``duration_s`` of the scored span."""
    a = np.sort(np.asarray(alarm_ns, dtype=np.int64).ravel())
    tr = np.sort(np.asarray(truth_ns, dtype=np.int64).ravel())
    if not max_delay_s > 0:
        raise InputError(f"max_delay_s must be > 0, got {max_delay_s}")
    win = round(max_delay_s * 1e9)
    used = np.zeros(a.size, dtype=bool)
    delays = np.full(tr.size, np.nan)
    matched = np.full(tr.size, -1, dtype=np.int64)
    for i, t in enumerate(tr):
        stop = min(t + win, int(tr[i + 1]) - 1) if i + 1 < tr.size else t + win
        cand = np.flatnonzero((a >= t) & (a <= stop) & ~used)
        if cand.size:
            used[cand[0]] = True
            delays[i] = (a[cand[0]] - t) * 1e-9
            matched[i] = a[cand[0]]
    false = a[~used]
    early = int(sum(bool(np.any((tr - f > 0) & (tr - f <= win))) for f in false))
    if duration_s is None:
        span = np.concatenate([a, tr])
        duration_s = float((span.max() - span.min()) * 1e-9) if span.size > 1 else 0.0
    return ChangeScore(delays, matched, false, early, float(duration_s))
