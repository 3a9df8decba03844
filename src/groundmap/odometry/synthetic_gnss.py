"""Synthetic odometry + GNSS sequences with truth, for the fusion's tests and benchmark (docs/odometry.md).

A field path (straight runs joined by U-turns, gentle relief) is driven at a constant speed; the odometry is the
truth's frame-to-frame motion with a drift like the stereo odometry's (a scale error, a yaw drift per metre and
white noise per step), in the world frame of its first pose; the fixes are the antenna's truth positions in ENU
with white noise of the fix type's sigma, at the GNSS rate, with optional outages and jumps, as geodetic
:class:`GnssFix` messages. ``truth_enu_from_vehicle`` is the truth in the ENU frame at ``origin``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from groundmap.geo import GeodeticPoint
from groundmap.geometry import FloatArray, invert
from groundmap.odometry.gnss import EnuFrame
from groundmap.types import FixType, GnssFix

#: Horizontal 1-sigma per fix type (m); vertical is twice that (issue 19's error models).
FIX_SIGMA_M = {FixType.RTK_FIXED: 0.02, FixType.RTK_FLOAT: 0.2, FixType.DGPS: 0.5, FixType.SINGLE: 2.0}


@dataclass(frozen=True)
class SyntheticGnssRun:
    t_ns: np.ndarray  # (N,) frame stamps
    odometry_world_from_vehicle: FloatArray  # (N, 4, 4) the drifting odometry, world = its first pose
    predicted: np.ndarray  # (N,) bool: the step's motion did not come from the images
    fixes: list[GnssFix]
    truth_enu_from_vehicle: FloatArray  # (N, 4, 4) in the ENU frame at ``origin``
    origin: GeodeticPoint
    vehicle_from_gnss: FloatArray
    outages_s: list[tuple[float, float]] = field(default_factory=list)


def field_path(
    duration_s: float, speed_mps: float, rate_hz: float, run_m: float = 20.0, turn_m: float = 3.0
) -> FloatArray:
    """(N, 4, 4) truth poses of a lawnmower path (runs of ``run_m`` joined by half circles of diameter ``turn_m``),
    with a gentle relief (a few cm) tilting the vehicle."""
    n = int(duration_s * rate_hz) + 1
    s = np.arange(n) * speed_mps / rate_hz  # arc length
    r = turn_m / 2
    lap = 2 * run_m + 2 * np.pi * r
    u = np.mod(s, lap)
    k = np.floor_divide(s, lap)
    x, y, yaw = np.zeros(n), np.zeros(n), np.zeros(n)
    a = u < run_m
    x[a], y[a], yaw[a] = u[a], 0.0, 0.0
    b = (u >= run_m) & (u < run_m + np.pi * r)
    th = (u[b] - run_m) / r
    x[b], y[b], yaw[b] = run_m + r * np.sin(th), r - r * np.cos(th), th
    c = (u >= run_m + np.pi * r) & (u < 2 * run_m + np.pi * r)
    v = u[c] - run_m - np.pi * r
    x[c], y[c], yaw[c] = run_m - v, 2 * r, np.pi
    d = u >= 2 * run_m + np.pi * r
    th = (u[d] - 2 * run_m - np.pi * r) / r
    x[d], y[d], yaw[d] = -r * np.sin(th), r + r * np.cos(th), np.pi + th
    y = y + k * 4 * r  # each lap beside the previous one
    z = 0.05 * np.sin(x / 3.0) + 0.03 * np.cos(y / 2.0)
    pitch = -np.arctan(0.05 / 3.0 * np.cos(x / 3.0) * np.cos(yaw))
    roll = np.arctan(0.03 / 2.0 * np.sin(y / 2.0) * np.cos(yaw))
    T = np.tile(np.eye(4), (n, 1, 1))
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    T[:, 0, 0], T[:, 0, 1], T[:, 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    T[:, 1, 0], T[:, 1, 1], T[:, 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    T[:, 2, 0], T[:, 2, 1], T[:, 2, 2] = -sp, cp * sr, cp * cr
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = x, y, z
    return T


def synthetic_run(
    truth_world_from_vehicle: FloatArray,
    t_ns: np.ndarray,
    *,
    fix: FixType = FixType.RTK_FIXED,
    gnss_rate_hz: float = 5.0,
    seed: int = 0,
    vo_scale_error: float = 0.005,
    vo_noise_frac: float = 0.005,
    vo_yaw_drift_deg_per_m: float = 0.02,
    vo_yaw_noise_deg: float = 0.01,
    outages_s: list[tuple[float, float]] | None = None,
    jumps: list[tuple[float, float, float]] | None = None,  # (start s, duration s, offset m east)
    enu_yaw_deg: float = 37.0,
    origin: GeodeticPoint | None = None,
    lever_arm_m: tuple[float, float, float] = (0.2, 0.0, 0.8),
) -> SyntheticGnssRun:
    """Odometry and fixes over a truth trajectory (world = any levelled frame; the ENU frame is that world turned by
    ``enu_yaw_deg`` about the vertical and shifted), see the module docstring."""
    rng = np.random.default_rng(seed)
    origin = origin or GeodeticPoint(52.5200, 13.4050, 40.0)
    enu_from_world = np.eye(4)
    a = np.radians(enu_yaw_deg)
    enu_from_world[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    enu_from_world[:3, 3] = (3.0, -2.0, 0.5)
    truth_enu = enu_from_world @ truth_world_from_vehicle
    n = len(t_ns)
    odo = np.zeros_like(truth_world_from_vehicle)
    odo[0] = np.eye(4)
    # world = the first pose without its heading (the pipeline's levelled world keeps the heading: same thing)
    yaw0 = np.arctan2(truth_world_from_vehicle[0][1, 0], truth_world_from_vehicle[0][0, 0])
    Rz0 = np.array([[np.cos(-yaw0), -np.sin(-yaw0), 0], [np.sin(-yaw0), np.cos(-yaw0), 0], [0, 0, 1]])
    odo[0][:3, :3] = Rz0 @ truth_world_from_vehicle[0][:3, :3]
    for k in range(1, n):
        M = invert(truth_world_from_vehicle[k - 1]) @ truth_world_from_vehicle[k]
        length = float(np.linalg.norm(M[:3, 3]))
        M = M.copy()
        M[:3, 3] = M[:3, 3] * (1 + vo_scale_error) + rng.normal(0, vo_noise_frac * length + 1e-4, 3)
        e = np.radians(vo_yaw_drift_deg_per_m * length + rng.normal(0, vo_yaw_noise_deg))
        E = np.array([[np.cos(e), -np.sin(e), 0], [np.sin(e), np.cos(e), 0], [0, 0, 1]])
        M[:3, :3] = E @ M[:3, :3]
        odo[k] = odo[k - 1] @ M
    lever = np.eye(4)
    lever[:3, 3] = lever_arm_m
    fixes = synthetic_fixes(
        t_ns,
        truth_enu,
        origin,
        fix=fix,
        rate_hz=gnss_rate_hz,
        rng=rng,
        vehicle_from_gnss=lever,
        outages_s=outages_s,
        jumps=jumps,
    )
    return SyntheticGnssRun(
        np.asarray(t_ns, np.int64), odo, np.zeros(n, bool), fixes, truth_enu, origin, lever, list(outages_s or [])
    )


def synthetic_fixes(
    t_ns: np.ndarray,
    truth_enu_from_vehicle: FloatArray,
    origin: GeodeticPoint,
    *,
    fix: FixType = FixType.RTK_FIXED,
    rate_hz: float = 5.0,
    rng: np.random.Generator | None = None,
    vehicle_from_gnss: FloatArray | None = None,
    outages_s: list[tuple[float, float]] | None = None,
    jumps: list[tuple[float, float, float]] | None = None,
) -> list[GnssFix]:
    """Fixes of the antenna on a truth trajectory in the ENU frame at ``origin`` (stamps ``t_ns``, poses (N, 4, 4)):
    white noise of the fix type's sigma, from 3 periods before the first stamp (GNSS starts before the cameras),
    ``outages_s`` (start, end) seconds from the first stamp without fixes, ``jumps`` (start s, duration s, metres
    east) added."""
    rng = rng or np.random.default_rng(0)
    n = len(t_ns)
    lever = np.eye(4) if vehicle_from_gnss is None else vehicle_from_gnss
    sigma = FIX_SIGMA_M[fix]
    cov = np.diag([sigma**2, sigma**2, (2 * sigma) ** 2])
    t0, t1 = int(t_ns[0]), int(t_ns[-1])
    period_ns = int(1e9 / rate_hz)
    t_fix = np.arange(t0 - 3 * period_ns + 12_345_678, t1 + period_ns, period_ns)
    # the antenna's truth at the fix stamps: positions interpolated between the two frames around each
    idx = np.clip(np.searchsorted(t_ns, t_fix), 1, n - 1)
    w = np.clip((t_fix - t_ns[idx - 1]) / (t_ns[idx] - t_ns[idx - 1]), 0.0, 1.0)
    ant = truth_enu_from_vehicle @ lever
    p = ant[idx - 1, :3, 3] * (1 - w)[:, None] + ant[idx, :3, 3] * w[:, None]
    p = p + rng.normal(0, 1, p.shape) * np.array([sigma, sigma, 2 * sigma])
    rel_s = (t_fix - t0) * 1e-9
    for start, dur, offset in jumps or []:
        inside = (rel_s >= start) & (rel_s < start + dur)
        p[inside, 0] += offset
    keep = np.ones(t_fix.size, bool)
    for start, end in outages_s or []:
        keep &= ~((rel_s >= start) & (rel_s < end))
    geo = EnuFrame(origin).geodetic(p)
    return [
        GnssFix(int(t), float(g[0]), float(g[1]), float(g[2]), cov.copy(), fix)
        for t, g, k in zip(t_fix, geo, keep, strict=True)
        if k
    ]
