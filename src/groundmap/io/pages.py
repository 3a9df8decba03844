"""Resident memory of memory-mapped inputs: give back the pages of data a run has finished with.

A folder recording's VIS-NIR cube is one read-only memory map (``io/folder.py``): every line a run reads stays
in the process's resident set until the map is closed, so the resident memory grew with the recording (demo
profile: 3.2 MB per recorded second, 1.9 GB in 10 minutes) although the run needs a few lines at a time. The
pages are clean copies of the file: dropping them from the process (``MADV_DONTNEED``) costs nothing and a
later read of the same bytes maps them again from the page cache, with the same values.
"""

from __future__ import annotations

import mmap
from collections.abc import Iterable
from typing import Any

import numpy as np

try:
    from numpy.lib.array_utils import byte_bounds
except ImportError:  # numpy < 2
    from numpy import byte_bounds  # type: ignore[attr-defined,no-redef]

_PAGE = mmap.PAGESIZE


def _read_only_map(values: Any) -> mmap.mmap | None:
    """The mmap under a view of a read-only ``np.memmap`` (mode "r"), else None (in-memory arrays, writable
    maps: dropping the pages of a private writable map would lose its changes)."""
    a, read_only = values, False
    while a is not None:
        if isinstance(a, np.memmap) and getattr(a, "mode", None) == "r":
            read_only = True
        if isinstance(a, mmap.mmap):
            return a if read_only else None
        a = getattr(a, "base", None)
    return None


def release_pages(arrays: Iterable[Any], *, before_bytes: int = 0) -> int:
    """Drop the pages under each array that is a view of a read-only memory map from the resident set; returns
    the bytes released (0 for arrays in memory). The arrays stay valid: reading them again maps the file again.

    Pages are rounded outwards, so a page shared with a neighbouring line that is still needed is dropped too
    and read back from the page cache when that line is used (a minor fault, no disk read). ``before_bytes``:
    also drop that much of the map before each span, for a caller that has finished with everything before it:
    a page fault maps the cached pages around it too (the kernel's fault-around, 64 KiB by default), which
    brings back pages released earlier (7 MB per recorded minute of the demo's VIS-NIR cube without it)."""
    spans: dict[int, tuple[mmap.mmap, int, int, list[tuple[int, int]]]] = {}
    for values in arrays:
        mm = _read_only_map(values)
        if mm is None or not isinstance(values, np.ndarray) or values.size == 0:
            continue
        key = id(mm)
        if key not in spans:
            base = int(np.frombuffer(mm, np.uint8).ctypes.data)
            spans[key] = (mm, base, len(mm), [])
        _, base, size, ranges = spans[key]
        lo, hi = byte_bounds(values)
        ranges.append((max(0, lo - base), min(size, hi - base)))
    released = 0
    for mm, _, size, ranges in spans.values():
        ranges.sort()
        merged: list[list[int]] = []
        for lo, hi in ranges:  # contiguous lines become one call
            if merged and lo <= merged[-1][1] + _PAGE:
                merged[-1][1] = max(merged[-1][1], hi)
            else:
                merged.append([lo, hi])
        for lo, hi in merged:
            start = max(0, lo - before_bytes) // _PAGE * _PAGE
            end = min(size, -(-hi // _PAGE) * _PAGE)
            if end > start:
                mm.madvise(mmap.MADV_DONTNEED, start, end - start)
                released += end - start
    return released
