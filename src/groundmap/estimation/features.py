"""The 21 ground-patch features of Milella, Reina & Nielsen 2019, exactly as Eqs 4-11 define them.

- colour (12): the c1c2c3 model (Eqs 4-6), ``c1 = atan(R / max(G, B))``, ``c2 = atan(G / max(R, B))``,
  ``c3 = atan(B / max(R, G))`` (radians), then per channel the mean, variance, skewness and kurtosis;
- thermal (4): the same four statistics of the points' temperatures (deg C);
- NDVI (4): the same four statistics of the points' NDVI;
- vibration (1): RMS of the vertical dynamic acceleration (Eq 11, m/s^2).

The statistics are population moments (Eqs 7-10): ``E = mean(x)``, ``var = mean((x - E)^2)`` (ddof 0),
``Sk = m3 / var^1.5``, ``Ku = m4 / var^2`` (Pearson's kurtosis: 3 for a normal law, not the excess). They equal
``np.mean``, ``np.var(ddof=0)``, ``scipy.stats.skew(bias=True)`` and ``scipy.stats.kurtosis(fisher=False,
bias=True)``.

Undefined values are NaN, never a crash, and the reason is reported per feature group: fewer than
``min_points`` valid values; zero variance (skewness and kurtosis are 0/0; mean and variance stay defined);
a sensor that is absent (``None``) gives NaN columns with the reason ``"no <sensor> data"``. Per-point NaNs
(a point the thermal camera did not see, say) are dropped from that group only. A pixel with R = G = B = 0 has
no c1c2c3 value (0/0) and is dropped from the colour statistics. When only the maximum in a denominator is 0
(e.g. pure red), ``atan(R / 0) = pi/2``, the limit, as ``arctan2`` gives it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.geometry import FloatArray

STATS: tuple[str, ...] = ("mean", "var", "skew", "kurt")
COLOUR_CHANNELS: tuple[str, ...] = ("c1", "c2", "c3")

#: Feature groups, in column order. Colour columns are ``c1_mean, c1_var, ..., c3_kurt``.
FEATURE_GROUPS: dict[str, tuple[str, ...]] = {
    "colour": tuple(f"{c}_{s}" for c in COLOUR_CHANNELS for s in STATS),
    "thermal": tuple(f"temp_{s}" for s in STATS),
    "ndvi": tuple(f"ndvi_{s}" for s in STATS),
    "vibration": ("accel_z_rms",),
}
FEATURE_NAMES: tuple[str, ...] = tuple(n for names in FEATURE_GROUPS.values() for n in names)
N_FEATURES = len(FEATURE_NAMES)  # 21
DEFAULT_MIN_POINTS = 10
DEFAULT_MIN_IMU_SAMPLES = 5


def group_slice(group: str) -> slice:
    """Columns of ``group`` ("colour", "thermal", "ndvi", "vibration") in a 21-feature vector."""
    if group not in FEATURE_GROUPS:
        raise InputError(f"unknown feature group {group!r} (known: {', '.join(FEATURE_GROUPS)})")
    start = 0
    for name, cols in FEATURE_GROUPS.items():
        if name == group:
            return slice(start, start + len(cols))
        start += len(cols)
    raise AssertionError("unreachable")  # pragma: no cover


def c1c2c3(rgb: npt.ArrayLike) -> FloatArray:
    """The c1c2c3 colour model (paper Eqs 4-6) of (N, 3) RGB values (any numeric dtype, e.g. uint8).

    Returns (N, 3) float64 angles in radians in [0, pi/2]; NaN where R = G = B = 0 (undefined) or any input
    channel is NaN.
    """
    x = np.asarray(rgb, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"rgb: expected shape (N, 3), got {x.shape}")
    if np.any(x < 0):
        raise InputError("rgb: colour values must be non-negative")
    r, g, b = x[:, 0], x[:, 1], x[:, 2]
    out = np.stack(
        [np.arctan2(r, np.maximum(g, b)), np.arctan2(g, np.maximum(r, b)), np.arctan2(b, np.maximum(r, g))], axis=1
    )
    black = (r == 0) & (g == 0) & (b == 0)
    out[black] = np.nan
    return out


def moments(x: npt.ArrayLike, min_points: int = DEFAULT_MIN_POINTS) -> tuple[FloatArray, str | None]:
    """Population mean, variance, skewness and kurtosis (paper Eqs 7-10) of the finite values of ``x``.

    Args:
        x: (N,) values (NaNs are ignored).
        min_points: fewer finite values than this give all-NaN.

    Returns:
        ((4,) float64 [E, var, Sk, Ku], reason) where reason is None when all four are defined, otherwise a
        short text saying why some are NaN.
    """
    v = np.asarray(x, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    out = np.full(4, np.nan)
    if v.size < max(1, min_points):
        return out, f"too few points ({v.size} < {max(1, min_points)})"
    mean = float(v.mean())
    d = v - mean
    with np.errstate(over="ignore"):  # a variance beyond float64's range is inf, as it should be
        m2 = 0.0 if float(np.ptp(v)) == 0.0 else float(np.mean(d * d))  # all equal: exactly 0, not rounding noise
    out[0], out[1] = mean, m2
    # Skewness and kurtosis are scale-free: compute them on d / scale so that tiny or huge values neither
    # underflow nor overflow. Zero spread relative to the values' magnitude makes them 0/0.
    scale = max(float(np.max(np.abs(v))), np.finfo(np.float64).tiny)
    u = d / scale
    u2 = u * u
    m2u = float(np.mean(u2))
    if m2 == 0.0 or m2u <= (64 * np.finfo(np.float64).eps) ** 2:
        return out, "zero variance: skewness and kurtosis undefined"
    # Powers as products: numpy's u**3 and u**4 call pow() per element, 20x the time of two multiplications
    # (the moments agree to a few ulp; the mean over the points rounds more than that).
    out[2] = float(np.mean(u2 * u)) / m2u**1.5
    out[3] = float(np.mean(u2 * u2)) / m2u**2
    return out, None


def rms(x: npt.ArrayLike, min_samples: int = DEFAULT_MIN_IMU_SAMPLES) -> tuple[float, str | None]:
    """Root mean square (paper Eq 11) of the finite values of ``x``; NaN with a reason below ``min_samples``."""
    v = np.asarray(x, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size < max(1, min_samples):
        return float("nan"), f"too few IMU samples ({v.size} < {max(1, min_samples)})"
    return float(np.sqrt(np.mean(v * v))), None


@dataclass(frozen=True)
class FeatureVector:
    """The 21 features of one patch (order :data:`FEATURE_NAMES`) and why any group is (partly) NaN."""

    values: FloatArray  # (21,) float64
    reasons: dict[str, str] = field(default_factory=dict)  # group -> reason, only for groups with NaNs

    def as_dict(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(FEATURE_NAMES, self.values, strict=True)}


def _column(x: npt.ArrayLike | None, name: str) -> FloatArray | None:
    if x is None:
        return None
    v = np.asarray(x, dtype=np.float64)
    if v.ndim != 1:
        raise InputError(f"{name}: expected shape (N,), got {v.shape}")
    return v


def patch_features(
    rgb: npt.ArrayLike | None = None,
    temperature_degc: npt.ArrayLike | None = None,
    ndvi: npt.ArrayLike | None = None,
    accel_z_mps2: npt.ArrayLike | None = None,
    *,
    min_points: int = DEFAULT_MIN_POINTS,
    min_imu_samples: int = DEFAULT_MIN_IMU_SAMPLES,
) -> FeatureVector:
    """The 21 features of one ground patch.

    Args:
        rgb: (N, 3) colour of the patch's points (uint8 or float, RGB order), or None if there is no colour.
        temperature_degc: (N,) temperature of the points, deg C, NaN where unseen; None without a thermal camera.
        ndvi: (N,) NDVI of the points, NaN where unseen; None without a VIS-NIR scanner.
        accel_z_mps2: (M,) vertical dynamic acceleration samples taken over the patch, m/s^2; None without IMU.
        min_points: fewer valid points than this in a group give NaN for that group.
        min_imu_samples: fewer IMU samples than this give a NaN vibration feature.

    Returns:
        A :class:`FeatureVector` with (21,) float64 values.
    """
    values = np.full(N_FEATURES, np.nan)
    reasons: dict[str, str] = {}
    if rgb is None:
        reasons["colour"] = "no colour data"
    else:
        x = np.asarray(rgb, dtype=np.float64)
        if x.ndim == 2 and x.shape[1] == 3:
            # Points without colour (NaN: a patch's VIS-NIR samples, a third of its points) have no c1c2c3 and
            # would be dropped below: drop them before the arctangents, the statistics are the same.
            x = x[np.isfinite(x[:, 0]) & np.isfinite(x[:, 1]) & np.isfinite(x[:, 2])]
        c = c1c2c3(x)
        ok = np.all(np.isfinite(c), axis=1)
        parts: list[str] = []
        for k in range(3):
            m, why = moments(c[ok, k], min_points)
            values[4 * k : 4 * k + 4] = m
            if why is not None:
                parts.append(f"{COLOUR_CHANNELS[k]}: {why}")
        if parts:
            reasons["colour"] = "; ".join(parts)
    for group, data, label in (("thermal", temperature_degc, "thermal"), ("ndvi", ndvi, "NDVI")):
        col = _column(data, group)
        if col is None:
            reasons[group] = f"no {label} data"
            continue
        m, why = moments(col, min_points)
        values[group_slice(group)] = m
        if why is not None:
            reasons[group] = why
    acc = _column(accel_z_mps2, "accel_z_mps2")
    if acc is None:
        reasons["vibration"] = "no IMU data"
    else:
        r, why = rms(acc, min_imu_samples)
        values[-1] = r
        if why is not None:
            reasons["vibration"] = why
    return FeatureVector(values, reasons)
