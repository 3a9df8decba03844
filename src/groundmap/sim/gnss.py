"""The simulated world on the Earth and the GNSS receiver the rover carries (issue 19, docs/simulator.md "GNSS").

:class:`GeoFrame` places the simulated world frame (the terrain frame of the truth: x along the start heading, y
left, z up) on the WGS84 ellipsoid: its origin at a geodetic point, its z axis along the ellipsoid normal there and
its x axis at an azimuth ``heading_deg`` (clockwise from true north). The default field is near Bari, Italy (where
the paper's authors work), with world x at 30 deg east of north: a heading that is neither east nor north, so a
rotation forgotten or applied the wrong way round shows in a test. Every geodetic conversion is
:mod:`groundmap.geo`'s (pyproj: the ``topocentric`` ENU conversion of PROJ over ECEF, and the UTM projection of
the field's zone).

The receiver (:func:`simulate_gnss`): the antenna's phase centre at a lever arm on the vehicle, fixes at a rate,
and per fix type an error that is a first-order Gauss-Markov process (a slowly wandering offset: GNSS errors are
time-correlated: multipath, atmosphere, orbit residuals) plus white noise, with outages (no fixes), multipath
jumps (metres, for a few seconds, that the receiver does not flag) and a fix-type schedule (rtk-fixed dropping to
float and back). Every draw comes from the GNSS stream's own generator: the other streams of a recording draw as
they did without GNSS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import signal

from groundmap.errors import InputError
from groundmap.geo import (
    GeodeticPoint,
    Georeference,
    enu_to_geodetic,
    geodetic_to_crs,
    geodetic_to_enu,
    utm_crs,
)
from groundmap.geometry import make_transform
from groundmap.types import FixType, FloatArray

#: The default field: farmland south-west of Bari, Apulia (41.0185 N, 16.8720 E), 140 m above the WGS84 ellipsoid
#: (about 95 m above sea level: the geoid is ~45 m above the ellipsoid there). UTM zone 33N (EPSG:32633).
DEFAULT_GEO_ORIGIN = GeodeticPoint(41.0185, 16.8720, 140.0)
#: Azimuth of the world x axis, degrees clockwise from true north (the start heading of every scenario).
DEFAULT_HEADING_DEG = 30.0


@dataclass(frozen=True)
class GeoFrame:
    """The simulated world frame on the Earth: origin (the world origin's geodetic position) and the azimuth of
    world x (deg clockwise from true north). World z is the ellipsoid normal at the origin (the ENU up)."""

    origin: GeodeticPoint = DEFAULT_GEO_ORIGIN
    heading_deg: float = DEFAULT_HEADING_DEG

    def __post_init__(self) -> None:
        o = self.origin
        if not (-80.0 <= o.latitude_deg <= 84.0 and -180.0 <= o.longitude_deg <= 180.0):
            raise InputError(
                f"geodetic origin {o.latitude_deg},{o.longitude_deg}: latitude must be in [-80, 84] deg (UTM) "
                "and longitude in [-180, 180] deg"
            )
        if not (math.isfinite(o.altitude_m) and math.isfinite(self.heading_deg)):
            raise InputError("geodetic origin altitude and heading must be finite numbers")

    @property
    def enu_from_world(self) -> FloatArray:
        """4x4: world x at azimuth heading_deg, i.e. rotated (90 - heading) deg counter-clockwise from east."""
        yaw = math.radians(90.0 - self.heading_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        return make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.zeros(3))

    @property
    def epsg(self) -> int:
        return int(self.crs.removeprefix("EPSG:"))

    @property
    def crs(self) -> str:
        return utm_crs(self.origin.latitude_deg, self.origin.longitude_deg)

    # ------------------------------------------------------------------ conversions
    def world_to_enu(self, points_world_m: npt.ArrayLike) -> FloatArray:
        p = np.asarray(points_world_m, dtype=np.float64)
        T = self.enu_from_world
        return np.asarray(p @ T[:3, :3].T + T[:3, 3], dtype=np.float64)

    def enu_to_world(self, points_enu_m: npt.ArrayLike) -> FloatArray:
        p = np.asarray(points_enu_m, dtype=np.float64)
        T = self.enu_from_world
        return np.asarray((p - T[:3, 3]) @ T[:3, :3], dtype=np.float64)

    def enu_to_geodetic(self, points_enu_m: npt.ArrayLike) -> FloatArray:
        """(N, 3) ENU (m) -> (N, 3) latitude_deg, longitude_deg, altitude_m (ellipsoidal)."""
        return enu_to_geodetic(self.origin, points_enu_m)

    def geodetic_to_enu(self, lla: npt.ArrayLike) -> FloatArray:
        """(N, 3) latitude_deg, longitude_deg, altitude_m -> (N, 3) ENU (m)."""
        return geodetic_to_enu(self.origin, lla)

    def world_to_geodetic(self, points_world_m: npt.ArrayLike) -> FloatArray:
        return self.enu_to_geodetic(self.world_to_enu(points_world_m))

    def geodetic_to_world(self, lla: npt.ArrayLike) -> FloatArray:
        return self.enu_to_world(self.geodetic_to_enu(lla))

    def geodetic_to_utm(self, lla: npt.ArrayLike) -> FloatArray:
        """(N, 3) latitude_deg, longitude_deg, altitude_m -> (N, 3) easting_m, northing_m (the field's UTM zone),
        altitude_m (ellipsoidal, unchanged)."""
        return geodetic_to_crs(self.crs, lla)

    def world_to_utm(self, points_world_m: npt.ArrayLike) -> FloatArray:
        return self.geodetic_to_utm(self.world_to_geodetic(points_world_m))

    def georeference(self) -> Georeference:
        """The truth as the pipeline's record: ENU at the world origin, the world's pose in it, the UTM CRS."""
        return Georeference(self.origin, self.crs, self.enu_from_world)

    def to_dict(self) -> dict[str, Any]:
        """truth/georef.json (docs/simulator.md "GNSS")."""
        utm0 = self.world_to_utm(np.zeros((1, 3)))[0]
        ahead = self.world_to_utm(np.array([[10.0, 0.0, 0.0]]))[0]
        grid_az = math.degrees(math.atan2(ahead[0] - utm0[0], ahead[1] - utm0[1]))
        return {
            "frame": "the simulated world frame (truth/poses.*): x along the start heading, y left, z up; origin on "
            "the ground at the first pass's start",
            "enu_origin": self.origin.to_dict(),
            "world_x_azimuth_deg": self.heading_deg,
            "enu_from_world": self.enu_from_world.tolist(),
            "crs": self.crs,
            "utm_epsg": self.epsg,
            "origin_utm_m": {"easting": float(utm0[0]), "northing": float(utm0[1])},
            # world x in the UTM grid: the azimuth above minus the meridian convergence at the field
            "world_x_grid_azimuth_deg": grid_az,
            "conversions": "pyproj: +proj=topocentric (WGS84) between ENU and geodetic, EPSG:4326 -> "
            f"EPSG:{self.epsg} for UTM; altitudes are ellipsoidal",
        }


def parse_geo_origin(text: str) -> GeodeticPoint:
    """``LAT,LON,ALT`` (degrees, degrees, metres above the WGS84 ellipsoid) -> GeodeticPoint; ALT optional (0)."""
    parts = [p.strip() for p in text.split(",")]
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        vals = [float(p) for p in parts]
    except ValueError:
        raise InputError(f"--geo-origin {text!r}: expected LAT,LON[,ALT] in degrees and metres") from None
    if not all(math.isfinite(v) for v in vals):
        raise InputError(f"--geo-origin {text!r}: values must be finite numbers")
    return GeodeticPoint(vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0)


# ---------------------------------------------------------------------- the receiver
@dataclass(frozen=True)
class GnssErrorModel:
    """Position error of one fix type, per ENU axis: a first-order Gauss-Markov process of stationary standard
    deviation ``gm_h_m`` (east and north each) / ``gm_v_m`` (up) and time constant ``tau_s``, plus white noise
    ``white_h_m`` / ``white_v_m``. The receiver reports the model's total variance as its covariance (an honest
    receiver; a multipath jump is not in it)."""

    gm_h_m: float
    gm_v_m: float
    tau_s: float
    white_h_m: float
    white_v_m: float

    @property
    def sigma_h_m(self) -> float:
        """Total standard deviation per horizontal axis (horizontal RMS = sqrt(2) x this)."""
        return math.hypot(self.gm_h_m, self.white_h_m)

    @property
    def sigma_v_m(self) -> float:
        return math.hypot(self.gm_v_m, self.white_v_m)


#: Per fix type (docs/simulator.md "GNSS"): horizontal RMS (2D) ~2 cm rtk-fixed, ~0.2 m rtk-float, ~0.5 m dgps,
#: ~2 m single; vertical about 1.5-2 x horizontal per axis. Time constants: the slow part of each solution's error
#: (rtk-fixed: residual multipath of a moving antenna, tens of seconds; float: the unresolved ambiguities
#: converging, about a minute; dgps and single: atmosphere and orbit residuals, one to two minutes).
GNSS_MODELS: dict[FixType, GnssErrorModel] = {
    FixType.RTK_FIXED: GnssErrorModel(0.013, 0.028, 20.0, 0.0055, 0.010),
    FixType.RTK_FLOAT: GnssErrorModel(0.14, 0.28, 45.0, 0.03, 0.05),
    FixType.DGPS: GnssErrorModel(0.33, 0.65, 90.0, 0.12, 0.20),
    FixType.SINGLE: GnssErrorModel(1.35, 2.70, 120.0, 0.40, 0.70),
}

GNSS_RATE_HZ = 10.0
#: t_common = t_gnss + offset: the host stamps each fix 20 ms after its time of validity (serial latency).
GNSS_CLOCK_OFFSET_NS = -20_000_000
#: Phase of the first fix after the run start (s); fixes are on the receiver's epoch grid, not jittered.
GNSS_PHASE_S = 0.05
#: Multipath jumps: horizontal size, duration, and their vertical share.
JUMP_SIZE_M = (2.0, 6.0)
JUMP_DURATION_S = (1.0, 5.0)
JUMP_VERTICAL_SHARE = 0.5


@dataclass(frozen=True)
class GnssConfig:
    """What the simulated receiver does. ``fix`` at t = 0, then ``schedule`` ((t_s, fix) from t_s on, sorted);
    ``outages`` (start_s, duration_s) without fixes; ``jumps`` multipath jumps at random times;
    ``tau_s`` overrides every model's time constant (None: the models'). Error-model sizes: :data:`GNSS_MODELS`."""

    fix: FixType = FixType.RTK_FIXED
    rate_hz: float = GNSS_RATE_HZ
    outages: tuple[tuple[float, float], ...] = ()
    jumps: int = 0
    schedule: tuple[tuple[float, FixType], ...] = ()
    tau_s: float | None = None
    # the antenna's phase centre in the vehicle frame (m); None: the profile's (groundmap.sim.rigs.Profile)
    lever_arm_m: tuple[float, float, float] | None = None
    models: dict[FixType, GnssErrorModel] = field(default_factory=lambda: dict(GNSS_MODELS))

    def __post_init__(self) -> None:
        if self.fix is FixType.NONE:
            raise InputError("GnssConfig.fix: 'none' means no GNSS stream; pass gnss=None instead")
        if not (math.isfinite(self.rate_hz) and 0.0 < self.rate_hz <= 100.0):
            raise InputError(f"--gnss-rate-hz must be in (0, 100], got {self.rate_hz}")
        if self.jumps < 0:
            raise InputError(f"--gnss-jumps must be >= 0, got {self.jumps}")
        if self.tau_s is not None and not (math.isfinite(self.tau_s) and self.tau_s > 0):
            raise InputError(f"--gnss-tau-s must be a positive number of seconds, got {self.tau_s}")
        for start, dur in self.outages:
            if not (math.isfinite(start) and math.isfinite(dur) and start >= 0 and dur > 0):
                raise InputError(f"--gnss-outage {start}:{dur}: start must be >= 0 s and duration > 0 s")
        times = [t for t, _ in self.schedule]
        if times != sorted(times) or any(t < 0 or not math.isfinite(t) for t in times):
            raise InputError("--gnss-fix-schedule: times must be >= 0 s and increasing")
        if any(f is FixType.NONE for _, f in self.schedule):
            raise InputError("--gnss-fix-schedule: 'none' is not a fix type to schedule (use --gnss-outage)")

    def model(self, fix: FixType) -> GnssErrorModel:
        m = self.models[fix]
        if self.tau_s is None:
            return m
        return GnssErrorModel(m.gm_h_m, m.gm_v_m, self.tau_s, m.white_h_m, m.white_v_m)

    def fix_at(self, t_s: FloatArray) -> npt.NDArray[np.int64]:
        """Index into ``list(FixType)`` of the fix type at each time."""
        out = np.full(t_s.shape, self.fix.rank, np.int64)
        for t0, f in self.schedule:
            out[t_s >= t0] = f.rank
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "fix": self.fix.value,
            "rate_hz": self.rate_hz,
            "schedule": [{"from_s": t, "fix": f.value} for t, f in self.schedule],
            "outages": [{"start_s": s, "duration_s": d} for s, d in self.outages],
            "jumps": self.jumps,
            "tau_s_override": self.tau_s,
            "models": {
                f.value: {
                    "gauss_markov_sigma_h_m": self.model(f).gm_h_m,
                    "gauss_markov_sigma_v_m": self.model(f).gm_v_m,
                    "tau_s": self.model(f).tau_s,
                    "white_sigma_h_m": self.model(f).white_h_m,
                    "white_sigma_v_m": self.model(f).white_v_m,
                }
                for f in self.models
            },
        }


def parse_outage(text: str) -> tuple[float, float]:
    """``START_S:DURATION_S`` -> (start_s, duration_s)."""
    try:
        a, b = text.split(":")
        start, dur = float(a), float(b)
    except ValueError:
        raise InputError(f"--gnss-outage {text!r}: expected START_S:DURATION_S in seconds, e.g. 10:30") from None
    if not (math.isfinite(start) and math.isfinite(dur) and start >= 0 and dur > 0):
        raise InputError(f"--gnss-outage {text!r}: start must be >= 0 s and duration > 0 s")
    return start, dur


def parse_fix(text: str, option: str = "--gnss") -> FixType:
    try:
        return FixType(text.strip())
    except ValueError:
        known = "|".join(f.value for f in FixType)
        raise InputError(f"{option} {text!r}: unknown fix type (known: {known})") from None


def parse_schedule(text: str) -> tuple[tuple[float, FixType], ...]:
    """``T_S:FIX[,T_S:FIX...]`` -> ((t_s, fix), ...): from t_s on the receiver reports FIX."""
    out: list[tuple[float, FixType]] = []
    for item in (p.strip() for p in text.split(",") if p.strip()):
        t, sep, f = item.partition(":")
        try:
            if not sep:
                raise ValueError
            t_s = float(t)
        except ValueError:
            raise InputError(
                f"--gnss-fix-schedule {text!r}: expected T_S:FIX[,T_S:FIX...], e.g. 12:rtk-float,20:rtk-fixed"
            ) from None
        out.append((t_s, parse_fix(f, "--gnss-fix-schedule")))
    return tuple(out)


def gauss_markov(n: int, dt_s: float, sigma: float, tau_s: float, rng: np.random.Generator) -> FloatArray:
    """A stationary first-order Gauss-Markov sequence x[k] = a x[k-1] + w[k], a = exp(-dt/tau), std ``sigma``
    (started from its stationary distribution, so the run's first fix is not special)."""
    if n == 0:
        return np.zeros(0)
    a = math.exp(-dt_s / tau_s)
    w = rng.standard_normal(n)
    w[1:] *= sigma * math.sqrt(1.0 - a * a)
    w[0] *= sigma
    return np.asarray(signal.lfilter([1.0], [1.0, -a], w), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class SimulatedFixes:
    """The simulated fixes (rows written) and their truth. t_s (N,) true time of validity from the run start;
    fix (N,) FixType; antenna_world_m (N, 3) error-free phase centre in the world frame; error_enu_m (N, 3) the
    error added (incl. jumps); jump (N,) bool; measured_lla (N, 3) lat, lon, alt written; covariance_enu_m2 (N, 3)
    the diagonal reported; jumps as (start_s, duration_s, e, n, u)."""

    t_s: FloatArray
    fix: tuple[FixType, ...]
    antenna_world_m: FloatArray
    antenna_enu_m: FloatArray
    error_enu_m: FloatArray
    jump: npt.NDArray[np.bool_]
    measured_lla: FloatArray
    covariance_enu_m2: FloatArray
    jumps: tuple[tuple[float, float, float, float, float], ...]


def fix_times(duration_s: float, rate_hz: float) -> FloatArray:
    """True times of validity of the fixes over [0, duration_s], on the receiver's epoch grid."""
    n = math.floor((duration_s - GNSS_PHASE_S) * rate_hz + 1e-9) + 1
    return GNSS_PHASE_S + np.arange(max(n, 0)) / rate_hz


def simulate_gnss(
    antenna_world_m: FloatArray,
    t_s: FloatArray,
    config: GnssConfig,
    frame: GeoFrame,
    seed: np.random.SeedSequence,
) -> SimulatedFixes:
    """Fixes at ``t_s`` of an antenna whose true positions are ``antenna_world_m`` (N, 3).

    Two child generators of ``seed`` (noise, jumps) so the noise of a run does not change when jumps are asked.
    Every fix type's error process runs over the whole run; a fix takes the process of its current type (a
    schedule change is a step between two solutions, as a receiver's is)."""
    t = np.asarray(t_s, dtype=np.float64)
    n = t.size
    # children by key, not seed.spawn(): the same seed gives the same fixes however often it is used
    g_noise, g_jump = (
        np.random.default_rng(np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, k))) for k in (0, 1)
    )
    dt = 1.0 / config.rate_hz
    fixes = list(FixType)
    which = config.fix_at(t)
    err = np.zeros((n, 3))
    var = np.zeros((n, 3))
    for f in fixes[1:]:  # every fix type draws, used or not: the draws do not depend on the schedule
        m = config.model(f)
        gm = np.stack([gauss_markov(n, dt, s, m.tau_s, g_noise) for s in (m.gm_h_m, m.gm_h_m, m.gm_v_m)], axis=1)
        white = g_noise.standard_normal((n, 3)) * np.array([m.white_h_m, m.white_h_m, m.white_v_m])
        sel = which == fixes.index(f)
        err[sel] = (gm + white)[sel]
        var[sel] = np.array([m.sigma_h_m, m.sigma_h_m, m.sigma_v_m]) ** 2
    keep = np.ones(n, dtype=bool)
    for start, dur in config.outages:
        keep &= ~((t >= start) & (t < start + dur))
    jump = np.zeros(n, dtype=bool)
    jumps: list[tuple[float, float, float, float, float]] = []
    t_end = float(t[-1]) if n else 0.0
    for _ in range(config.jumps):
        dur = float(g_jump.uniform(*JUMP_DURATION_S))
        start = float(g_jump.uniform(0.0, max(t_end - dur, 0.0)))
        size = float(g_jump.uniform(*JUMP_SIZE_M))
        az = float(g_jump.uniform(0.0, 2 * math.pi))
        up = float(g_jump.uniform(-1.0, 1.0)) * JUMP_VERTICAL_SHARE * size
        off = np.array([size * math.sin(az), size * math.cos(az), up])
        sel = (t >= start) & (t < start + dur)
        err[sel] += off
        jump |= sel
        jumps.append((start, dur, float(off[0]), float(off[1]), float(off[2])))
    enu_true = frame.world_to_enu(antenna_world_m)
    measured = frame.enu_to_geodetic(enu_true + err) if n else np.zeros((0, 3))
    return SimulatedFixes(
        t[keep],
        tuple(fixes[int(k)] for k in which[keep]),
        np.asarray(antenna_world_m, dtype=np.float64)[keep],
        enu_true[keep],
        err[keep],
        jump[keep],
        measured[keep],
        var[keep],
        tuple(jumps),
    )


__all__ = [
    "DEFAULT_GEO_ORIGIN",
    "DEFAULT_HEADING_DEG",
    "GNSS_MODELS",
    "GeoFrame",
    "GnssConfig",
    "GnssErrorModel",
    "SimulatedFixes",
    "fix_times",
    "gauss_markov",
    "parse_fix",
    "parse_geo_origin",
    "parse_outage",
    "parse_schedule",
    "simulate_gnss",
]
