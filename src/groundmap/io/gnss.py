"""GNSS fixes as every source hands them out: the array form the readers keep (:class:`GnssTrack`), the default
covariance of a fix type when the source gives none, and the statistics ``groundmap info`` prints (fixes per fix
type, rate, gaps).

A fix of type ``none`` is kept in the stream (gap reports need to see the receiver was there but had no
position); its position and covariance may be NaN and consumers never use it as a measurement.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from groundmap.types import FixType, FloatArray, GnssFix, IntArray

#: The fix types in rank order (worst to best); a track stores each fix as its index here (``FixType.rank``).
FIX_TYPES: tuple[FixType, ...] = tuple(FixType)
FIX_NAMES = ", ".join(f.value for f in FIX_TYPES)

#: 1-sigma east/north and up position error (m) assumed per fix type when the source states no covariance (a
#: NavSatFix with covariance_type 0, a KITTI OXTS row without pos_accuracy): the receivers' typical figures (the
#: simulator's error models use the same), the vertical twice the horizontal as GNSS geometry gives.
DEFAULT_SIGMA_M: dict[FixType, tuple[float, float]] = {
    FixType.NONE: (float("nan"), float("nan")),
    FixType.SINGLE: (2.0, 4.0),
    FixType.DGPS: (0.5, 1.0),
    FixType.RTK_FLOAT: (0.2, 0.4),
    FixType.RTK_FIXED: (0.02, 0.04),
}

#: A gap between two fixes longer than this is counted by :func:`gnss_stats` (a receiver gives 1-20 Hz).
GAP_S = 1.0


def default_covariance_enu_m2(fix: FixType) -> FloatArray:
    """The diagonal ENU covariance (m^2) :data:`DEFAULT_SIGMA_M` gives ``fix`` (NaN for ``none``)."""
    h, v = DEFAULT_SIGMA_M[fix]
    return np.diag([h * h, h * h, v * v]).astype(np.float64)


@dataclass(frozen=True, eq=False)
class GnssTrack:
    """A GNSS stream as arrays, in stamp order: ``t_ns`` (N,) on the common clock, WGS84 latitude / longitude
    (deg), ellipsoidal altitude (m), ``covariance_enu_m2`` (N, 3, 3) and ``fix`` (N,) the rank of each fix's
    :class:`FixType` (index into :data:`FIX_TYPES`)."""

    t_ns: IntArray
    latitude_deg: FloatArray
    longitude_deg: FloatArray
    altitude_m: FloatArray
    covariance_enu_m2: FloatArray
    fix: npt.NDArray[np.int8]

    def __len__(self) -> int:
        return int(self.t_ns.size)

    @classmethod
    def empty(cls) -> GnssTrack:
        z = np.zeros(0)
        return cls(np.zeros(0, np.int64), z, z, z, np.zeros((0, 3, 3)), np.zeros(0, np.int8))

    @classmethod
    def from_fixes(cls, fixes: Iterable[GnssFix]) -> GnssTrack:
        fs = list(fixes)
        if not fs:
            return cls.empty()
        return cls(
            np.asarray([f.t_ns for f in fs], np.int64),
            np.asarray([f.latitude_deg for f in fs], np.float64),
            np.asarray([f.longitude_deg for f in fs], np.float64),
            np.asarray([f.altitude_m for f in fs], np.float64),
            np.asarray([np.asarray(f.covariance_enu_m2, np.float64).reshape(3, 3) for f in fs]),
            np.asarray([FixType(f.fix).rank for f in fs], np.int8),
        )

    def sorted(self) -> GnssTrack:
        """The track in stamp order (stable: equal stamps keep their file order)."""
        if self.t_ns.size < 2 or bool(np.all(np.diff(self.t_ns) >= 0)):
            return self
        o = np.argsort(self.t_ns, kind="stable")
        return GnssTrack(
            self.t_ns[o],
            self.latitude_deg[o],
            self.longitude_deg[o],
            self.altitude_m[o],
            self.covariance_enu_m2[o],
            self.fix[o],
        )

    def shifted(self, offset_ns: int) -> GnssTrack:
        """The same fixes, stamps moved by ``offset_ns`` (the rig's GNSS clock offset)."""
        if not offset_ns:
            return self
        return GnssTrack(
            self.t_ns + int(offset_ns),
            self.latitude_deg,
            self.longitude_deg,
            self.altitude_m,
            self.covariance_enu_m2,
            self.fix,
        )

    def messages(self) -> Iterator[GnssFix]:
        """The fixes as :class:`GnssFix` messages, ``index`` their position in the track."""
        for i in range(self.t_ns.size):
            yield GnssFix(
                int(self.t_ns[i]),
                float(self.latitude_deg[i]),
                float(self.longitude_deg[i]),
                float(self.altitude_m[i]),
                self.covariance_enu_m2[i].copy(),
                FIX_TYPES[int(self.fix[i])],
                i,
            )

    def fixes(self) -> list[GnssFix]:
        return list(self.messages())


@dataclass(frozen=True)
class GnssStats:
    """What ``groundmap info`` says of a GNSS stream: fixes per fix type (every type, zeros included), the rate
    (fixes / span), and the gaps between consecutive fixes longer than :data:`GAP_S` (a fix of type ``none``
    counts as a fix here: it says the receiver was logging, the per-type counts say it had no position)."""

    count: int
    per_fix: dict[str, int]
    rate_hz: float | None
    longest_gap_s: float
    n_gaps: int

    def line(self) -> str:
        """One line: ``120 fixes: rtk-fixed 100, rtk-float 15, none 5; 10.0 Hz; 2 gaps > 1 s, longest 3.20 s``."""
        kinds = ", ".join(f"{k} {n}" for k, n in reversed(self.per_fix.items()) if n) or "no fixes"
        rate = f"{self.rate_hz:.1f} Hz" if self.rate_hz else "rate -"
        gaps = f"{self.n_gaps} gap{'s' if self.n_gaps != 1 else ''} > {GAP_S:g} s"
        return f"{self.count} fixes: {kinds}; {rate}; {gaps}, longest {self.longest_gap_s:.2f} s"


def gnss_stats(t_ns: IntArray, fix: Sequence[int] | npt.NDArray[np.int8]) -> GnssStats:
    """:class:`GnssStats` of fixes at ``t_ns`` with fix ranks ``fix``."""
    t = np.sort(np.asarray(t_ns, np.int64))
    ranks = np.asarray(fix, np.int64)
    counts = np.bincount(ranks, minlength=len(FIX_TYPES)) if ranks.size else np.zeros(len(FIX_TYPES), np.int64)
    per_fix = {f.value: int(counts[f.rank]) for f in FIX_TYPES}
    dt_s = np.diff(t) * 1e-9
    rate = (t.size - 1) / ((t[-1] - t[0]) * 1e-9) if t.size > 1 and t[-1] > t[0] else None
    return GnssStats(
        int(t.size),
        per_fix,
        rate,
        float(dt_s.max()) if dt_s.size else 0.0,
        int(np.count_nonzero(dt_s > GAP_S)),
    )
