"""Deprecated location of :mod:`groundmap.atomic` (atomic file writing moved to the core so that ``rig.py``
does not import ``io``). Kept only while modules owned by other work in progress (config, sim, eval) still
import it from here; import from :mod:`groundmap.atomic` in new code. Remove once nothing imports this module."""

from __future__ import annotations

from groundmap.atomic import atomic_open, atomic_path, atomic_write_bytes, atomic_write_text

__all__ = ["atomic_open", "atomic_path", "atomic_write_bytes", "atomic_write_text"]
