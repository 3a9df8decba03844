"""Typed wrappers over the private compiled core ``groundmap._native``: the general kernels, whether the core
loads, and the default thread count of native work. The simulator's ray caster is wrapped in
:mod:`groundmap.sim.raycast`."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError, NativeUnavailableError

try:
    from groundmap import _native  # type: ignore[attr-defined]
except ImportError as err:  # pragma: no cover - only when the package was not built
    _native = None
    _IMPORT_ERROR: ImportError | None = err
else:
    _IMPORT_ERROR = None


_UNAVAILABLE = "groundmap's compiled core is not available ({}); reinstall groundmap"


def _machine_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS tells, else all of the machine's)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


#: Threads of native work unless a caller says otherwise: the machine's cores. Results do not depend on it
#: (every kernel computes each item alone; threads only split the items).
DEFAULT_THREADS = _machine_cores()


def available() -> bool:
    return _native is not None


def core() -> Any:
    """The private binding module ``groundmap._native``, for the typed wrappers; NativeUnavailableError if not built."""
    if _native is None:
        raise NativeUnavailableError(_UNAVAILABLE.format(_IMPORT_ERROR))
    return _native


def abi_version() -> int:
    return int(core().abi_version)


def voxel_average(
    xyz: npt.ArrayLike, attrs: npt.ArrayLike | None, voxel_m: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """Mean position and attributes of the points in each cubic voxel of edge ``voxel_m`` (metres).

    xyz: (N, 3) positions; attrs: (N, K) per-point attributes (NaN = missing, left out of that mean).
    Returns (M, 3) float64 means, (M, K) float32 means and (M,) int64 counts, voxels in order of first point.
    """
    native = core()
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"voxel_average: xyz must have shape (N, 3), got {p.shape}")
    a = np.zeros((p.shape[0], 0), np.float32) if attrs is None else np.asarray(attrs, dtype=np.float32)
    if a.ndim == 1:
        a = a[:, None]
    if a.shape[0] != p.shape[0]:
        raise InputError(f"voxel_average: attrs has {a.shape[0]} rows, xyz has {p.shape[0]}")
    if not voxel_m > 0:
        raise InputError(f"voxel_average: voxel_m must be > 0, got {voxel_m}")
    out_xyz, out_attrs, count = native.voxel_average(p, a, float(voxel_m))
    return out_xyz, out_attrs, count
