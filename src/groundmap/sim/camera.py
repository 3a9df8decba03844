"""What a real camera adds to the ideal ray-cast image (docs/simulator.md "Camera effects"): auto-exposure with
its lag, steps and drift, a darker (shadowed) stretch of the drive, motion blur from the camera's own motion
during a finite exposure, vignetting, and a read + shot noise sensor model. All off (:data:`IDEAL`) is the ideal
camera the rover scenarios render (their recordings stay as they were).

The schedule of one run (:func:`exposure_schedule`) is computed before rendering from the path and the seed, so
it does not depend on the images: gain G (the product of exposure time and analog gain, relative to the nominal
exposure) follows the scene's brightness through a first-order lag, updated every ``ae_every`` frames and
quantised to ``ae_step_ev`` stops (a real AE loop's visible steps), times a slow drift and a little per-frame
flicker. Exposure time is G times the nominal ``exposure_time_s`` up to ``max_exposure_time_s``; the rest is
analog gain, which the noise model turns into more noise at the same brightness.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.types import FloatArray

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True)
class CameraEffects:
    """Per-scenario camera realism; the defaults are the ideal camera (every effect off)."""

    auto_exposure: bool = False  # gain follows the scene brightness (lag, steps); else fixed at 1
    ae_time_constant_s: float = 0.5  # the AE loop's lag
    ae_every: int = 2  # the AE updates the gain every n-th frame (steps in between are held)
    ae_step_ev: float = 1.0 / 6.0  # gain quantum, stops
    drift: float = 0.0  # relative amplitude of a slow gain drift (period drift_period_s)
    drift_period_s: float = 11.0
    flicker: float = 0.0  # relative sigma of a per-frame random gain change
    right_gain_ratio: float = 1.0  # right camera's gain relative to the left (two sensors never match)
    right_flicker: float = 0.0  # relative sigma of the right's own per-frame gain change
    # Arc-length ranges (m along the path) where the direct sun is blocked (trees, buildings): the car and all
    # it sees get only ``shadow_sun_share`` of the direct light there, ramped over ``shadow_ramp_m``.
    shadow_stretches_m: tuple[tuple[float, float], ...] = ()
    shadow_sun_share: float = 0.15
    shadow_ramp_m: float = 4.0
    exposure_time_s: float = 0.003  # at gain 1
    max_exposure_time_s: float = 0.012  # beyond: analog gain
    blur_samples: int = 1  # sub-exposure renders averaged over the exposure (1 = no motion blur)
    vignetting: float = 0.0  # relative fall-off of the light at the image corner (quadratic in the radius)
    sensor_noise: bool = False  # read + shot noise in electrons (else the profile's flat rgb_noise_dn)
    full_well_e: float = 9000.0  # electrons at linear signal 1 and analog gain 1
    read_noise_e: float = 6.0

    def __post_init__(self) -> None:
        if self.blur_samples < 1 or self.ae_every < 1:
            raise InputError(f"CameraEffects: blur_samples and ae_every must be >= 1, got {self}")
        if not (0.0 <= self.vignetting < 1.0):
            raise InputError(f"CameraEffects: vignetting must be in [0, 1), got {self.vignetting}")

    @property
    def ideal(self) -> bool:
        """Every effect off: the renderer's original single-pass path."""
        return self == IDEAL

    @property
    def post_processed(self) -> bool:
        """Whether images go through the linear post-processing (blur, vignetting, sensor noise)."""
        return self.blur_samples > 1 or self.vignetting > 0.0 or self.sensor_noise


IDEAL = CameraEffects()


@dataclass(frozen=True)
class ExposureSchedule:
    """Per stereo frame (K,): the direct-sun share ``sun_share`` of the scene, the left and right gains (relative
    to the nominal exposure), exposure time (s) and the left's analog gain."""

    sun_share: FloatArray
    gain_left: FloatArray
    gain_right: FloatArray
    exposure_time_s: FloatArray
    analog_gain: FloatArray


def sun_share_along(effects: CameraEffects, s_m: FloatArray) -> FloatArray:
    """Direct-sun share (1 in the open, ``shadow_sun_share`` in a shadowed stretch) at path arc lengths s."""
    share = np.ones_like(np.asarray(s_m, dtype=np.float64))
    ramp = max(effects.shadow_ramp_m, 1e-6)
    for a, b in effects.shadow_stretches_m:
        # 0 outside, 1 inside, linear over the ramp at both ends
        inside = np.clip(np.minimum(s_m - a, b - s_m) / ramp + 0.5, 0.0, 1.0)
        share = np.minimum(share, 1.0 - (1.0 - effects.shadow_sun_share) * inside)
    return share


def exposure_schedule(
    effects: CameraEffects,
    t_s: FloatArray,
    s_m: FloatArray,
    ambient: float,
    sun_elevation_cos: float,
    rng: np.random.Generator,
) -> ExposureSchedule:
    """The AE's gains over the frames at true times t_s (K,) and path arc lengths s_m (K,).

    The scene's brightness is modelled from the light, not measured in the images (so the schedule is the same
    whatever renders): ambient + (1 - ambient) n.sun sun_share, n.sun = ``sun_elevation_cos`` (the road)."""
    t = np.asarray(t_s, dtype=np.float64)
    k = t.size
    share = sun_share_along(effects, np.asarray(s_m, dtype=np.float64))
    lit = ambient + (1.0 - ambient) * sun_elevation_cos
    brightness = (ambient + (1.0 - ambient) * sun_elevation_cos * share) / lit
    # random draws first, always the same count: the schedule's draws do not depend on which effects are on
    flick = rng.standard_normal(k)
    flick_r = rng.standard_normal(k)
    phase = float(rng.uniform(0.0, 2 * np.pi))
    log_g = np.zeros(k)
    if effects.auto_exposure and k:
        target = -np.log2(np.clip(brightness, 1.0 / 16, 16.0))
        dt = float(np.median(np.diff(t))) if k > 1 else 0.1
        alpha = 1.0 - np.exp(-dt * effects.ae_every / effects.ae_time_constant_s)
        state = target[0]
        held = np.round(state / effects.ae_step_ev) * effects.ae_step_ev
        for i in range(k):  # (K ~ 300 frames: a scalar recursion)
            if i % effects.ae_every == 0:
                state += alpha * (target[i] - state)
                held = np.round(state / effects.ae_step_ev) * effects.ae_step_ev
            log_g[i] = held
    gain = 2.0**log_g
    gain *= 1.0 + effects.drift * np.sin(2 * np.pi * t / effects.drift_period_s + phase)
    gain *= 1.0 + effects.flicker * flick
    gain_r = gain * effects.right_gain_ratio * (1.0 + effects.right_flicker * flick_r)
    exp_t = np.clip(gain * effects.exposure_time_s, None, effects.max_exposure_time_s)
    analog = np.maximum(gain * effects.exposure_time_s / exp_t, 1.0)
    return ExposureSchedule(share, gain, gain_r, exp_t, analog)


def vignetting_map(width_px: int, height_px: int, cx: float, cy: float, amount: float) -> F32:
    """(H, W, 1) float32 relative illumination: 1 at the principal point, 1 - amount at the farthest corner."""
    u = np.arange(width_px, dtype=np.float64) - cx
    v = np.arange(height_px, dtype=np.float64) - cy
    r2 = u[None, :] ** 2 + v[:, None] ** 2
    r2max = max(cx, width_px - cx) ** 2 + max(cy, height_px - cy) ** 2
    return np.asarray((1.0 - amount * r2 / r2max)[..., None], dtype=np.float32)


def gamma_tables(lut: F32) -> tuple[F32, F32]:
    """The linear value of every 8-bit DN under the tone curve ``lut`` (linear [0, 1] -> DN over len(lut)
    entries), and the curve itself: DN images rendered without noise map back to linear for averaging."""
    n = lut.size
    lin_of_lut = np.arange(n, dtype=np.float64) / (n - 1)
    # DN d (rounded from lut + 0.5) covers the lut entries whose floor(lut + 0.5) == d: their mean linear value
    dn = np.clip(np.floor(lut.astype(np.float64) + 0.5), 0, 255).astype(np.int64)
    total = np.bincount(dn, weights=lin_of_lut, minlength=256)
    count = np.bincount(dn, minlength=256)
    lin = np.interp(np.arange(256), np.flatnonzero(count), total[count > 0] / count[count > 0])
    return lin.astype(np.float32), lut


def develop(
    linear: F32,
    lut: F32,
    normal: F32,
    effects: CameraEffects,
    analog_gain: float,
    flat_noise_dn: float,
) -> npt.NDArray[np.uint8]:
    """DN image (uint8, shape of ``linear``) from linear signal (the scene after exposure, vignetting and blur):
    read + shot noise in electrons (or the flat ``flat_noise_dn`` after the tone curve when the sensor model is
    off), the tone curve, rounding. ``normal``: standard normal draws of the image's shape."""
    n_lut = lut.size
    x = linear
    if effects.sensor_noise:
        # electrons = signal * full well / analog gain; var = electrons + read^2; back to signal units
        scale = np.float32(effects.full_well_e / max(analog_gain, 1e-6))
        e = np.maximum(x, 0.0) * scale
        x = (e + np.sqrt(e + np.float32(effects.read_noise_e**2)) * normal) / scale
    idx = np.clip((x * np.float32(n_lut - 1)).astype(np.int64), 0, n_lut - 1)
    dn = lut[idx]
    if not effects.sensor_noise:
        dn = dn + normal * np.float32(flat_noise_dn)
    out: npt.NDArray[np.uint8] = np.clip(dn + np.float32(0.5), 0.0, 255.0).astype(np.uint8)
    return out
