"""groundmap.sync.nearest: the one nearest-stamp matcher, checked against a brute-force O(N M) reference and
against the hand-written matchers it replaced (copied here verbatim), so that results stay identical."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundmap.errors import InputError
from groundmap.sync import nearest, nearest_within

I64 = npt.NDArray[np.int64]

stamps = st.lists(st.integers(-1_000, 1_000), max_size=30).map(lambda v: np.asarray(v, dtype=np.int64))
sorted_stamps = stamps.map(np.sort)
unique_sorted = st.lists(st.integers(-1_000, 1_000), max_size=30, unique=True).map(
    lambda v: np.asarray(sorted(v), dtype=np.int64)
)
tolerances = st.integers(0, 300)


def brute_force(q: I64, ref: I64, tol: int) -> tuple[I64, np.ndarray]:
    """O(N M): the nearest stamp value, the earlier one on a tie; index = first reference row holding it."""
    idx = np.full(q.size, -1, np.int64)
    ok = np.zeros(q.size, bool)
    for i, t in enumerate(q.tolist()):
        if ref.size == 0:
            continue
        d = np.abs(ref - t)
        dmin = int(d.min())
        value = t - dmin if np.any(ref == t - dmin) else t + dmin
        idx[i] = int(np.flatnonzero(ref == value)[0])
        ok[i] = dmin <= tol
    return idx, ok


# ---------------------------------------------------------------- the implementations sync.nearest replaced
def legacy_pair_nearest(tl: I64, tr: I64, tolerance_ns: int) -> tuple[list[tuple[int, int]], I64]:
    """io/bag.py pair_nearest and io/folder.py _pair_stereo before groundmap.sync (same code)."""
    if tl.size == 0 or tr.size == 0:
        return [], np.arange(tl.size, dtype=np.int64)
    order = np.argsort(tr, kind="stable")
    trs = tr[order]
    j = np.clip(np.searchsorted(trs, tl), 1, max(trs.size - 1, 1))
    cand = np.stack([j - 1, np.minimum(j, trs.size - 1)], axis=1)
    err = np.abs(trs[cand] - tl[:, None])
    best = cand[np.arange(tl.size), np.argmin(err, axis=1)]
    ok = np.abs(trs[best] - tl) <= tolerance_ns
    pairs = [(int(i), int(order[best[i]])) for i in np.flatnonzero(ok)]
    return pairs, np.flatnonzero(~ok).astype(np.int64)


def legacy_associate_nearest(q: I64, ref: I64, tolerance_ns: int) -> I64:
    """fusion/thermal.py associate_nearest before groundmap.sync (sorted reference only)."""
    out = np.full(q.size, -1, dtype=np.int64)
    if ref.size == 0 or q.size == 0:
        return out
    hi = np.clip(np.searchsorted(ref, q, side="left"), 0, ref.size - 1)
    lo = np.clip(hi - 1, 0, ref.size - 1)
    d_lo = np.abs(q - ref[lo])
    d_hi = np.abs(ref[hi] - q)
    best = np.where(d_lo <= d_hi, lo, hi)
    ok = np.minimum(d_lo, d_hi) <= tolerance_ns
    out[ok] = best[ok]
    return out


def legacy_calibrate(t_left: I64, t_th: I64, tol: int) -> tuple[I64, np.ndarray]:
    """cli/calibrate.py thermal-stereo before groundmap.sync: the O(N M) matrix."""
    nearest_ = np.abs(t_th[None, :] - t_left[:, None]).argmin(axis=1)
    gap_ns = np.abs(t_th[nearest_] - t_left)
    return nearest_, gap_ns <= tol


# ---------------------------------------------------------------- properties
@settings(max_examples=300, deadline=None)
@given(stamps, unique_sorted, tolerances)
def test_matches_brute_force_on_distinct_sorted_references(q: I64, ref: I64, tol: int) -> None:
    idx, ok = nearest(q, ref, tol)
    bidx, bok = brute_force(q, ref, tol)
    assert idx.tolist() == bidx.tolist()
    assert ok.tolist() == bok.tolist()


@settings(max_examples=300, deadline=None)
@given(stamps, stamps, tolerances)
def test_any_reference_gives_the_nearest_stamp_value_and_the_earlier_on_ties(q: I64, ref: I64, tol: int) -> None:
    idx, ok = nearest(q, ref, tol)
    bidx, bok = brute_force(q, ref, tol)
    assert ok.tolist() == bok.tolist()
    if ref.size:
        # Duplicated reference stamps: which copy is unspecified, the stamp is not.
        assert ref[idx].tolist() == ref[bidx].tolist()
    else:
        assert idx.tolist() == [-1] * q.size


@settings(max_examples=300, deadline=None)
@given(stamps, stamps, tolerances)
def test_identical_to_the_old_stereo_pairing_even_with_unsorted_and_repeated_stamps(tl: I64, tr: I64, tol: int) -> None:
    idx, ok = nearest(tl, tr, tol)
    pairs, unpaired = legacy_pair_nearest(tl, tr, tol)
    assert [(int(i), int(idx[i])) for i in np.flatnonzero(ok)] == pairs
    assert np.flatnonzero(~ok).tolist() == unpaired.tolist()


@settings(max_examples=300, deadline=None)
@given(stamps, sorted_stamps, tolerances)
def test_identical_to_the_old_thermal_association_on_sorted_references(q: I64, ref: I64, tol: int) -> None:
    assert nearest_within(q, ref, tol).tolist() == legacy_associate_nearest(q, ref, tol).tolist()


@settings(max_examples=300, deadline=None)
@given(stamps, unique_sorted.filter(lambda r: r.size > 0), tolerances)
def test_identical_to_the_old_calibration_matrix_on_strictly_increasing_stamps(q: I64, ref: I64, tol: int) -> None:
    # The calibration recordings are opened strict, so their thermal stamps are strictly increasing.
    idx, ok = nearest(q, ref, tol)
    lidx, lok = legacy_calibrate(q, ref, tol)
    assert idx.tolist() == lidx.tolist()
    assert ok.tolist() == lok.tolist()


# ---------------------------------------------------------------- examples and errors
def test_tolerance_is_inclusive_and_ties_go_to_the_earlier_stamp() -> None:
    ref = np.array([0, 100, 200, 300], dtype=np.int64)
    q = np.array([-30, 49, 50, 151, 260, 390, 1000], dtype=np.int64)
    idx, ok = nearest(q, ref, 50)
    assert idx.tolist() == [0, 0, 0, 2, 3, 3, 3]
    assert ok.tolist() == [True, True, True, True, True, False, False]
    assert nearest_within(q, ref, 50).tolist() == [0, 0, 0, 2, 3, -1, -1]
    assert nearest(q, ref)[1].all()


def test_unsorted_reference_indexes_the_original_order() -> None:
    ref = np.array([300, 0, 200, 100], dtype=np.int64)
    assert nearest_within(np.array([10, 190, 290, 110]), ref, 20).tolist() == [1, 2, 0, 3]


def test_empty_inputs() -> None:
    idx, ok = nearest(np.arange(3), np.zeros(0, np.int64), 50)
    assert idx.tolist() == [-1, -1, -1]
    assert not ok.any()
    idx, ok = nearest(np.zeros(0, np.int64), np.arange(3), 50)
    assert idx.size == 0
    assert ok.size == 0


def test_bad_inputs_raise_input_error() -> None:
    ref = np.arange(4, dtype=np.int64)
    with pytest.raises(InputError, match="integer ns"):
        nearest(np.array([0.5]), ref, 10)
    with pytest.raises(InputError, match="integer ns"):
        nearest(np.arange(3), np.zeros((2, 2), np.int64), 10)
    with pytest.raises(InputError, match=">= 0"):
        nearest(np.arange(3), ref, -1)
