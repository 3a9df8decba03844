"""Nearest-stamp matching: the one place that pairs stamps of two streams (stereo left/right, stereo/thermal,
VIS-NIR lines and frames, calibration views).

Time base: every stamp is an integer number of nanoseconds (int64), and both arrays must be on the same clock
(the common clock of the messages, ``t_ns``, or one sensor's own clock for both). Vectorised: one sort of the
reference (skipped when it is already sorted) and one ``np.searchsorted``, O((M + R) log R).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.types import BoolArray, IntArray


def _stamps(value: npt.ArrayLike, name: str) -> IntArray:
    arr = np.atleast_1d(np.asarray(value))
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"{name}: expected a 1-D array of integer ns stamps, got {arr.dtype} {arr.shape}")
    return arr.astype(np.int64, copy=False)


def nearest(
    t_query_ns: npt.ArrayLike, t_ref_ns: npt.ArrayLike, tolerance_ns: int | None = None
) -> tuple[IntArray, BoolArray]:
    """For each query stamp, the reference stamp nearest in time, and whether it lies within the tolerance.

    ``t_query_ns`` (M,) and ``t_ref_ns`` (R,): integer ns stamps on one clock; the reference need not be sorted.
    Returns ``(index, within)``:

    - ``index`` (M,) int64 into ``t_ref_ns``: the nearest reference stamp whatever the gap (so a caller can
      report the gap of the ones it rejects), or -1 for every query when the reference is empty;
    - ``within`` (M,) bool: ``|t_ref_ns[index] - t_query_ns| <= tolerance_ns`` (inclusive); all True when
      ``tolerance_ns`` is None and the reference is not empty.

    Ties: a query exactly halfway between two reference stamps takes the earlier one. When the reference repeats
    a stamp (an error every source reports), which copy is taken is fixed but not otherwise specified: the one
    just before the query in stamp order, or just after it (the stable sort's order), as the stereo pairing and
    the thermal association always did.

    Raises :class:`InputError` for non-integer or non-1-D stamps and a negative tolerance.
    """
    q = _stamps(t_query_ns, "t_query_ns")
    ref = _stamps(t_ref_ns, "t_ref_ns")
    if tolerance_ns is not None and tolerance_ns < 0:
        raise InputError(f"tolerance_ns: must be >= 0, got {tolerance_ns}")
    if ref.size == 0 or q.size == 0:
        return np.full(q.size, -1, dtype=np.int64), np.zeros(q.size, dtype=bool)
    order: IntArray | None = None
    srt = ref
    if ref.size > 1 and np.any(ref[1:] < ref[:-1]):
        order = np.argsort(ref, kind="stable")
        srt = ref[order]
    hi = np.minimum(np.searchsorted(srt, q, side="left"), srt.size - 1)
    lo = np.maximum(hi - 1, 0)
    d_lo = np.abs(q - srt[lo])
    d_hi = np.abs(srt[hi] - q)
    best = np.where(d_lo <= d_hi, lo, hi)
    within = np.ones(q.size, dtype=bool) if tolerance_ns is None else np.minimum(d_lo, d_hi) <= tolerance_ns
    index = best if order is None else order[best]
    return index.astype(np.int64, copy=False), within


def nearest_within(t_query_ns: npt.ArrayLike, t_ref_ns: npt.ArrayLike, tolerance_ns: int) -> IntArray:
    """:func:`nearest` as one array: the index of the nearest reference stamp, -1 where none is within
    ``tolerance_ns`` (inclusive). Same time base, ties and errors as :func:`nearest`."""
    index, within = nearest(t_query_ns, t_ref_ns, tolerance_ns)
    return np.where(within, index, -1)
