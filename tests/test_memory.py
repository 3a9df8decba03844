"""Memory bounded by the mapped area, not by time (issue 16, item 5): what a run keeps after a frame is fused."""

from __future__ import annotations

import mmap
from pathlib import Path

import numpy as np

from groundmap.io.pages import release_pages


def _resident_kib(path: Path) -> int:
    """Resident KiB of this process's mappings of ``path`` (/proc/self/smaps)."""
    total, inside = 0, False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        head = line.split()
        if head and "-" in head[0] and not head[0].endswith(":"):
            inside = len(head) > 5 and head[5] == str(path)
        elif inside and head and head[0] == "Rss:":
            total += int(head[1])
    return total


def _cube(tmp_path: Path, lines: int = 64, line_bytes: int = 3 * mmap.PAGESIZE + 100) -> Path:
    f = tmp_path / "cube.bil"
    f.write_bytes(np.random.default_rng(1).integers(0, 256, lines * line_bytes, dtype=np.uint8).tobytes())
    return f


def test_read_lines_of_a_read_only_map_leave_the_resident_set_and_read_the_same_values_again(tmp_path):
    f = _cube(tmp_path)
    cube = np.memmap(f, np.uint8, "r").reshape(64, -1)
    lines = [cube[i] for i in range(64)]
    first = [ln.copy() for ln in lines]
    assert sum(int(ln.sum()) for ln in lines) > 0  # every page read: resident
    before = _resident_kib(f.resolve())
    assert before >= 64 * 3 * mmap.PAGESIZE // 1024
    released = release_pages(lines[:48])
    assert released >= 48 * 3 * mmap.PAGESIZE
    after = _resident_kib(f.resolve())
    assert after <= before - 48 * 3 * mmap.PAGESIZE // 1024 + 8  # only the last 16 lines (and a shared page) left
    for ln, ref in zip(lines, first, strict=True):
        np.testing.assert_array_equal(ln, ref)  # mapped again from the file: the same values


def test_arrays_in_memory_and_writable_maps_are_left_alone(tmp_path):
    f = _cube(tmp_path)
    rw = np.memmap(f, np.uint8, "r+").reshape(64, -1)
    rw[0, :4] = 7  # a change not yet written back must not be dropped
    assert release_pages([rw[0], np.zeros(10_000, np.uint8), np.zeros(0, np.uint8)]) == 0
    assert list(rw[0, :4]) == [7, 7, 7, 7]
    assert release_pages([]) == 0


def test_before_bytes_also_releases_pages_a_fault_mapped_again_before_the_span(tmp_path):
    f = _cube(tmp_path)
    cube = np.memmap(f, np.uint8, "r").reshape(64, -1)
    assert int(cube[:40].sum()) > 0
    release_pages([cube[i] for i in range(40)])
    assert int(cube[10:30].sum()) > 0  # an earlier line read again (as fault-around does): resident again
    again = _resident_kib(f.resolve())
    release_pages([cube[40]], before_bytes=40 * cube.shape[1])
    assert _resident_kib(f.resolve()) <= again - 20 * 3 * mmap.PAGESIZE // 1024
