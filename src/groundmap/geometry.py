"""Rigid transforms, quaternions and pose interpolation.

Conventions (docs/conventions.md):
- a transform is a 4x4 float64 homogeneous matrix named ``a_from_b`` so that ``p_a = a_from_b @ p_b``;
- quaternions are always named with their order, ``quat_wxyz`` or ``quat_xyzw`` (scipy uses xyzw);
- time is int64 nanoseconds (``t_ns``).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation, Slerp

from groundmap.errors import InputError
from groundmap.types import FloatArray, IntArray

# FloatArray and IntArray are defined in groundmap.types and re-exported here: many modules import them from here.
__all__ = [
    "ORTHONORMAL_TOL",
    "FloatArray",
    "IntArray",
    "OutOfRange",
    "Trajectory",
    "check_array",
    "check_rotation",
    "check_transform",
    "invert",
    "make_transform",
    "pose_from_transform",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "rotation_angle_deg",
    "rotation_from_quat_wxyz",
    "transform_from_pose",
    "transform_points",
]

ORTHONORMAL_TOL = 1e-6


def check_array(value: Any, shape: tuple[int | None, ...], name: str, dtype: type = np.float64) -> npt.NDArray[Any]:
    """Return ``value`` as a C-contiguous array of ``dtype``, or raise InputError naming the mismatch.

    ``None`` in ``shape`` matches any length on that axis.
    """
    try:
        arr: npt.NDArray[Any] = np.ascontiguousarray(value, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise InputError(f"{name}: cannot be read as {np.dtype(dtype).name} array ({err})") from err
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=False)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise InputError(f"{name}: expected shape {want}, got {arr.shape}")
    return arr


def check_rotation(value: Any, name: str = "rotation", tol: float = ORTHONORMAL_TOL) -> FloatArray:
    """Validate a 3x3 rotation matrix: orthonormal with determinant +1."""
    R: FloatArray = np.asarray(check_array(value, (3, 3), name), dtype=np.float64)
    if not np.all(np.isfinite(R)):
        raise InputError(f"{name}: contains non-finite values")
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > tol:
        raise InputError(f"{name}: not orthonormal (max |R R^T - I| = {err:.2e} > {tol:.0e})")
    if np.linalg.det(R) < 0:
        raise InputError(f"{name}: determinant is -1 (a reflection, not a rotation)")
    return R


def check_transform(value: Any, name: str = "transform", tol: float = ORTHONORMAL_TOL) -> FloatArray:
    """Validate a 4x4 rigid transform and return it as float64."""
    T: FloatArray = np.asarray(check_array(value, (4, 4), name), dtype=np.float64)
    check_rotation(T[:3, :3], f"{name} rotation", tol)
    if not np.all(np.isfinite(T[:3, 3])):
        raise InputError(f"{name}: translation contains non-finite values")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-12):
        raise InputError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def make_transform(R: Any = None, t: Any = None) -> FloatArray:
    """Build a 4x4 transform from a 3x3 rotation (default identity) and a translation (default zero)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = check_rotation(R)
    if t is not None:
        T[:3, 3] = check_array(t, (3,), "translation")
    return T


def invert(a_from_b: FloatArray) -> FloatArray:
    """Inverse of a rigid transform (``b_from_a``), exact for rotations: R^T, -R^T t."""
    R = a_from_b[..., :3, :3]
    t = a_from_b[..., :3, 3]
    out = np.zeros_like(a_from_b)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(a_from_b: FloatArray, p_b: npt.ArrayLike) -> FloatArray:
    """Apply a 4x4 transform to points of shape (N, 3); returns (N, 3) float64 in frame a."""
    p = np.ascontiguousarray(p_b, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points: expected shape (N, 3), got {p.shape}")
    if p.shape[0] == 0:
        return p.copy()
    # cv2.transform: one pass in C; a numpy (N,3)@(3,3) product goes through BLAS and is several times slower
    # here (thread start-up for a skinny matrix).
    out = np.asarray(
        cv2.transform(p.reshape(-1, 1, 3), np.ascontiguousarray(a_from_b[:3, :], dtype=np.float64)), dtype=np.float64
    )
    return out.reshape(-1, 3)


def quat_wxyz_to_xyzw(quat_wxyz: npt.ArrayLike) -> FloatArray:
    q = np.asarray(quat_wxyz, dtype=np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(quat_xyzw: npt.ArrayLike) -> FloatArray:
    q = np.asarray(quat_xyzw, dtype=np.float64)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def rotation_from_quat_wxyz(quat_wxyz: npt.ArrayLike) -> Rotation:
    """scipy Rotation from (…, 4) wxyz quaternions; rejects zero-norm quaternions (scipy normalises the rest)."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    if q.shape[-1] != 4:
        raise InputError(f"quaternion: expected last axis 4 (w, x, y, z), got shape {q.shape}")
    norm = np.linalg.norm(q, axis=-1)
    if np.any(~np.isfinite(norm)) or np.any(norm < 1e-9):
        raise InputError("quaternion: zero-norm or non-finite quaternion")
    return Rotation.from_quat(quat_wxyz_to_xyzw(q))


def transform_from_pose(position: npt.ArrayLike, quat_wxyz: npt.ArrayLike) -> FloatArray:
    """(…, 3) positions and (…, 4) wxyz quaternions -> (…, 4, 4) transforms."""
    p = np.asarray(position, dtype=np.float64)
    R = rotation_from_quat_wxyz(quat_wxyz).as_matrix()
    T = np.zeros((*p.shape[:-1], 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def pose_from_transform(T: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(…, 4, 4) transforms -> ((…, 3) positions, (…, 4) wxyz quaternions with w >= 0)."""
    q_xyzw = Rotation.from_matrix(T[..., :3, :3]).as_quat()
    q_wxyz = quat_xyzw_to_wxyz(q_xyzw)
    q_wxyz = np.where(q_wxyz[..., :1] < 0, -q_wxyz, q_wxyz)
    return T[..., :3, 3].copy(), q_wxyz


def rotation_angle_deg(R: FloatArray) -> float:
    """Angle of a rotation matrix in degrees (robust near 0 and 180)."""
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))


class OutOfRange(Enum):
    """What pose interpolation does for stamps outside the trajectory."""

    RAISE = "raise"  # InputError naming the stamp and the covered span
    CLAMP = "clamp"  # hold the first / last pose
    NAN = "nan"  # return NaN transforms (and a False in the validity mask)


@dataclass(frozen=True)
class Trajectory:
    """A time series of poses ``world_from_body`` (int64 ns stamps, strictly increasing)."""

    t_ns: IntArray
    world_from_body: FloatArray  # (N, 4, 4)

    def __post_init__(self) -> None:
        t = np.asarray(self.t_ns)
        if t.ndim != 1 or t.size == 0:
            raise InputError(f"trajectory: t_ns must be a non-empty 1-D array, got shape {t.shape}")
        if not np.issubdtype(t.dtype, np.integer):
            raise InputError(f"trajectory: t_ns must be integer nanoseconds, got dtype {t.dtype}")
        T = np.asarray(self.world_from_body, dtype=np.float64)
        if T.shape != (t.size, 4, 4):
            raise InputError(f"trajectory: expected poses of shape ({t.size}, 4, 4), got {T.shape}")
        if t.size > 1 and np.any(np.diff(t) <= 0):
            i = int(np.argmax(np.diff(t) <= 0))
            raise InputError(f"trajectory: stamps not strictly increasing at index {i + 1} ({t[i]} -> {t[i + 1]})")
        object.__setattr__(self, "t_ns", t.astype(np.int64))
        object.__setattr__(self, "world_from_body", T)

    def __len__(self) -> int:
        return int(self.t_ns.size)

    @classmethod
    def from_positions_quats(cls, t_ns: npt.ArrayLike, position: npt.ArrayLike, quat_wxyz: npt.ArrayLike) -> Trajectory:
        return cls(np.asarray(t_ns, dtype=np.int64), transform_from_pose(position, quat_wxyz))

    def interpolate(self, t_query_ns: npt.ArrayLike, out_of_range: OutOfRange = OutOfRange.RAISE) -> FloatArray:
        """Poses at the query stamps: SLERP for rotation, linear for translation. Returns (M, 4, 4)."""
        T, _ = self.interpolate_with_mask(t_query_ns, out_of_range)
        return T

    def interpolate_with_mask(
        self, t_query_ns: npt.ArrayLike, out_of_range: OutOfRange = OutOfRange.RAISE
    ) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """As :meth:`interpolate`, also returning which query stamps lie inside the trajectory's span."""
        tq = np.atleast_1d(np.asarray(t_query_ns))
        if not np.issubdtype(tq.dtype, np.integer):
            raise InputError(f"interpolate: query stamps must be integer nanoseconds, got dtype {tq.dtype}")
        tq = tq.astype(np.int64)
        t0, t1 = int(self.t_ns[0]), int(self.t_ns[-1])
        inside = (tq >= t0) & (tq <= t1)
        if out_of_range is OutOfRange.RAISE and not np.all(inside):
            bad = int(tq[~inside][0])
            raise InputError(f"interpolate: stamp {bad} ns is outside the trajectory span [{t0}, {t1}] ns")
        tc = np.clip(tq, t0, t1)
        out = np.empty((tq.size, 4, 4))
        if len(self) == 1:
            out[:] = self.world_from_body[0]
        else:
            # Work relative to t0 in float64 seconds: ns since epoch (~1.7e18) would lose precision.
            rel_s = (self.t_ns - t0).astype(np.float64) * 1e-9
            q_s = (tc - t0).astype(np.float64) * 1e-9
            slerp = Slerp(rel_s, Rotation.from_matrix(self.world_from_body[:, :3, :3]))
            out[:, :3, :3] = slerp(q_s).as_matrix()
            for k in range(3):
                out[:, k, 3] = np.interp(q_s, rel_s, self.world_from_body[:, k, 3])
            out[:, 3] = [0.0, 0.0, 0.0, 1.0]
        if out_of_range is OutOfRange.NAN:
            out[~inside] = np.nan
        return out, inside
