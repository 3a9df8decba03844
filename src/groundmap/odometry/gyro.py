"""The IMU's gyro as the visual odometry's rotation prior: its rate integrated between two stereo stamps.

The stereo odometry seeds tracking by a prediction of the motion since the previous pair; without an IMU that is
the constant-velocity model, which a turn starting or a jolt puts off by more than the tracking window. The gyro
measures the rotation itself: :class:`GyroPrior` buffers the samples (the pipeline routes them in stamp order),
integrates the rate between the two stamps (trapezoid rule per sample interval, rotations composed in order)
and turns it into the left camera's frame (``inv(vehicle_from_left) @ vehicle_from_imu``). Stamps are on the
common clock: the recording sources already add ``rig.clock_offsets_ns["imu"]`` (``groundmap.io.base``), so it
is not added again here.

A prior is only used when it can be trusted; every refusal is a :class:`GyroIssue` the pipeline says as a
counted warning (never silently): a **gap** (no sample within ``max_gap_s`` of part of the step: dropped or
rejected samples, the IMU starting late or ending early), **saturation** (a rate at the range's end on any axis:
the true rate is unknown), and after the step a **disagreement** with the rotation the images measured beyond
``max_disagreement_deg`` (a wrong ``vehicle_from_imu``, a clock offset, a failing sensor). After
``max_disagreeing_frames`` disagreements in a row the prior is switched off for the rest of the run.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from enum import StrEnum

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.geometry import FloatArray, check_transform, invert


@dataclass(frozen=True)
class GyroConfig:
    """The IMU's gyro as the visual odometry's rotation prior (docs/odometry.md, "Gyro prior").

    prior: when the recording has an IMU, its gyro integrated between two stereo stamps predicts the rotation
      that seeds tracking (instead of the constant-velocity model's); false: the motion model alone.
    max_gap_s: no prior for a step with a gap between gyro samples (or to the step's ends) longer than this.
    saturation_radps: no prior for a step with a rate at or beyond this on any axis (the sensor's range end:
      the true rate is unknown; a 2000 deg/s range is 34.9 rad/s).
    max_disagreement_deg: a step whose measured rotation differs from the prior by more is counted as a
      disagreement; max_disagreeing_frames of them in a row switch the prior off for the rest of the run.
    """

    prior: bool = True
    max_gap_s: float = 0.05
    saturation_radps: float = 34.0
    max_disagreement_deg: float = 1.0
    max_disagreeing_frames: int = 5

    def __post_init__(self) -> None:
        for name in ("max_gap_s", "saturation_radps", "max_disagreement_deg"):
            if not getattr(self, name) > 0:
                raise InputError(f"odometry.gyro: {name} must be > 0, got {getattr(self, name)!r}")
        if self.max_disagreeing_frames < 1:
            raise InputError(f"odometry.gyro: max_disagreeing_frames must be >= 1, got {self.max_disagreeing_frames}")


class GyroIssue(StrEnum):
    """Why a step has no gyro prior, or what the prior did wrong (the warning code's last part)."""

    NONE = ""
    GAP = "gyro_gap"  # no sample within max_gap_s of part of the step
    SATURATED = "gyro_saturated"  # a rate at the range's end
    DISAGREES = "gyro_disagrees"  # the images measured a rotation far from the prior
    OFF = "gyro_prior_off"  # switched off after max_disagreeing_frames disagreements in a row


class GyroPrior:
    """Gyro samples in stamp order -> the left camera's rotation ``previous_from_current`` between two stamps.

    left_from_imu: (4, 4) the IMU's pose in the raw left camera frame (``inv(vehicle_from_left) @
    vehicle_from_imu``).
    """

    def __init__(self, left_from_imu: npt.ArrayLike, config: GyroConfig | None = None) -> None:
        self.config = config or GyroConfig()
        self._R_left_from_imu = check_transform(left_from_imu, "left_from_imu")[:3, :3].copy()
        self._t: list[int] = []
        self._w: list[FloatArray] = []
        self._disagreeing = 0
        self.off = False  # switched off after too many disagreements in a row
        self.counts: dict[GyroIssue, int] = dict.fromkeys(GyroIssue, 0)
        self.n_used = 0  # steps seeded by the prior

    @classmethod
    def for_rig(
        cls, vehicle_from_left: npt.ArrayLike, vehicle_from_imu: npt.ArrayLike, config: GyroConfig | None = None
    ) -> GyroPrior:
        V = check_transform(vehicle_from_left, "vehicle_from_left")
        return cls(invert(V) @ check_transform(vehicle_from_imu, "vehicle_from_imu"), config)

    def add(self, t_ns: int, gyro_radps: npt.ArrayLike) -> None:
        """One sample (common clock, rad/s in the IMU frame). Repeated or late stamps are dropped here (the
        vibration stage, which gets the same samples, says them)."""
        t = int(t_ns)
        w = np.asarray(gyro_radps, dtype=np.float64).reshape(3)
        if (self._t and t <= self._t[-1]) or not np.all(np.isfinite(w)):
            return
        self._t.append(t)
        self._w.append(w)

    def rotation(self, t0_ns: int, t1_ns: int) -> tuple[FloatArray | None, GyroIssue]:
        """The left camera's rotation ``previous_from_current`` from ``t0_ns`` to ``t1_ns`` (or None) and the
        issue that refused it. Samples before the one at or before ``t0_ns`` are dropped (stamps only grow)."""
        if self.off:
            return None, GyroIssue.OFF
        t0, t1 = int(t0_ns), int(t1_ns)
        i0 = max(bisect.bisect_right(self._t, t0) - 1, 0)  # the last sample at or before t0 (or the first)
        i1 = min(bisect.bisect_left(self._t, t1), len(self._t) - 1)  # the first at or after t1 (or the last)
        if self._t and i0 > 0:
            del self._t[:i0], self._w[:i0]
            i1 -= i0
            i0 = 0
        if not self._t or i1 < i0:
            return None, self._count(GyroIssue.GAP)
        ts = np.asarray(self._t[i0 : i1 + 1], dtype=np.int64)
        ws = np.stack(self._w[i0 : i1 + 1])
        # the longest stretch of the step without a sample: between samples, or from an end to the nearest one
        span_ns = np.concatenate([np.diff(ts), [ts[0] - t0, t1 - ts[-1]]])
        if float(np.max(span_ns)) * 1e-9 > self.config.max_gap_s:
            return None, self._count(GyroIssue.GAP)
        edges = np.concatenate([[t0], ts[(ts > t0) & (ts < t1)], [t1]]).astype(np.float64)
        if float(np.max(np.abs(ws))) >= self.config.saturation_radps:
            return None, self._count(GyroIssue.SATURATED)
        # rate at every edge (linear between samples, held beyond the first / last), trapezoid per interval
        rate = np.stack([np.interp(edges, ts.astype(np.float64), ws[:, k]) for k in range(3)], axis=1)
        dt_s = np.diff(edges) * 1e-9
        rotvec = 0.5 * (rate[1:] + rate[:-1]) * dt_s[:, None]
        R = np.eye(3)
        for r in rotvec[dt_s > 0]:  # R(t + dt) = R(t) Exp(w dt): previous_from_current composes in time order
            R = R @ cv2.Rodrigues(r.reshape(3, 1))[0]
        self.n_used += 1
        out: FloatArray = self._R_left_from_imu @ R @ self._R_left_from_imu.T
        return out, GyroIssue.NONE

    def check(self, prior_error_deg: float) -> GyroIssue:
        """After a step seeded by the prior: its angle to the measured rotation (NaN: not measured). DISAGREES
        beyond ``max_disagreement_deg``; OFF when that made ``max_disagreeing_frames`` in a row."""
        if not np.isfinite(prior_error_deg):
            return GyroIssue.NONE
        if prior_error_deg <= self.config.max_disagreement_deg:
            self._disagreeing = 0
            return GyroIssue.NONE
        self._disagreeing += 1
        self._count(GyroIssue.DISAGREES)
        if self._disagreeing >= self.config.max_disagreeing_frames:
            self.off = True
            return self._count(GyroIssue.OFF)
        return GyroIssue.DISAGREES

    def _count(self, issue: GyroIssue) -> GyroIssue:
        self.counts[issue] += 1
        return issue
