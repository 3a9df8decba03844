"""The IMU-only path: vibration patches from an IMU and external odometry (no stereo).

Pose-only frames are cut from the odometry by distance travelled (:func:`frames_from_trajectory`), so patches
have the same ground length as the stereo pipeline's (``frames_per_patch`` x ``spacing_m`` + the footprint),
and are fed to the same :class:`PatchBuilder` as the pipeline's stereo frames, in stamp order.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

# scipy.signal is loaded on first use through scipy's lazy submodules (``scipy.signal`` is an attribute that
# imports itself when read): it costs ~1.5 CPU-s to import (it pulls in scipy.stats, interpolate, optimize) and
# only a pose-only vibration run with a band filter needs it, never a stereo `groundmap run`.
import scipy

from groundmap.errors import InputError
from groundmap.estimation.cusum import DetectorConfig
from groundmap.estimation.features import FEATURE_NAMES
from groundmap.estimation.patches import Patch, PatchBuilder, PatchConfig, frames_from_trajectory
from groundmap.estimation.table import PatchTable, patch_table
from groundmap.geometry import FloatArray, Trajectory

#: The paper's frame spacing: 0.8 m/s at 7.5 Hz.
PAPER_FRAME_SPACING_M = 0.8 / 7.5
_RMS = FEATURE_NAMES.index("accel_z_rms")


def vibration_patches(
    imu_t_ns: npt.ArrayLike,
    accel_z_mps2: npt.ArrayLike,
    trajectory: Trajectory,
    *,
    spacing_m: float = PAPER_FRAME_SPACING_M,
    config: PatchConfig | None = None,
) -> list[Patch]:
    """Patches (with only the vibration feature) from an IMU stream located on an external trajectory.

    Args:
        imu_t_ns: (M,) int64 IMU stamps, increasing, on the trajectory's clock.
        accel_z_mps2: (M,) vertical dynamic acceleration, m/s^2 (``groundmap.fusion.imu``).
        trajectory: ``world_from_vehicle`` from external odometry (wheel odometry, GNSS/INS).
        spacing_m: distance travelled between two pose-only frames.
        config: patch geometry; ``min_speed_mps`` drops IMU samples taken while (nearly) standing still.

    Returns:
        The emitted patches in order, the completed ones still waiting at the end included.
    """
    t = np.asarray(imu_t_ns)
    a = np.asarray(accel_z_mps2, dtype=np.float64)
    if t.ndim != 1 or a.shape != t.shape or not np.issubdtype(t.dtype, np.integer):
        raise InputError(
            f"vibration_patches: expected (M,) int ns stamps and (M,) accelerations, got "
            f"{t.shape} {t.dtype} and {a.shape}"
        )
    frame_t, frame_T = frames_from_trajectory(trajectory, spacing_m)
    builder = PatchBuilder(config)
    out: list[Patch] = []
    cut = np.searchsorted(t, frame_t, side="left")
    prev = 0
    for k in range(frame_t.size):
        builder.add_imu(t[prev : cut[k]], a[prev : cut[k]])
        prev = int(cut[k])
        out += builder.add_frame(int(frame_t[k]), frame_T[k])
    builder.add_imu(t[prev:], a[prev:])
    out += builder.finish()
    return out


class SpeedGate:
    """Tells the change detector when the vehicle speed has changed enough to restart it.

    The vibration a ground excites grows with speed (on BorealTC asphalt the RMS vertical acceleration is
    about 0.34 m/s^2 at 0.23 m/s and 1.0 m/s^2 at 0.79 m/s), so a CUSUM that learnt its reference at one speed
    alarms on a change of speed as if the ground had changed. ``update(speed_mps)`` returns True when the
    patch speed differs from the mean speed of the patches since the last restart by more than
    ``tolerance`` (relative); that patch then opens a new speed segment. NaN speeds are ignored.
    """

    def __init__(self, tolerance: float = 0.25) -> None:
        if not tolerance > 0:
            raise InputError(f"speed tolerance must be > 0, got {tolerance}")
        self.tolerance = float(tolerance)
        self._sum = 0.0
        self._n = 0

    def update(self, speed_mps: float) -> bool:
        v = float(speed_mps)
        if not np.isfinite(v):
            return False
        if self._n and abs(v - self._sum / self._n) > self.tolerance * max(self._sum / self._n, 1e-6):
            self._sum, self._n = v, 1
            return True
        self._sum += v
        self._n += 1
        return False


def speed_restarts(speed_mps: npt.ArrayLike, tolerance: float = 0.25) -> npt.NDArray[np.bool_]:
    """(P,) bool: the patches before which a :class:`SpeedGate` restarts the detector (offline helper)."""
    gate = SpeedGate(tolerance)
    return np.array([gate.update(v) for v in np.asarray(speed_mps, dtype=np.float64).ravel()], dtype=bool)


def band_limited_acceleration(
    t_ns: npt.ArrayLike,
    accel_z_mps2: npt.ArrayLike,
    *,
    low_hz: float | None = None,
    high_hz: float | None = None,
    order: int = 2,
) -> FloatArray:
    """The vertical dynamic acceleration restricted to a frequency band (causal Butterworth, scipy ``sosfilt``).

    Args:
        t_ns: (M,) int64 IMU stamps, increasing; the sample rate is taken from their median spacing.
        accel_z_mps2: (M,) vertical dynamic acceleration, m/s^2 (``groundmap.fusion.imu``).
        low_hz: high-pass corner, Hz (None: no high-pass).
        high_hz: low-pass corner, Hz (None: no low-pass); below the Nyquist frequency.
        order: Butterworth order of each side.

    Returns:
        (M,) float64 filtered acceleration, m/s^2 (the input unchanged when both corners are None). The filter
        is causal, as an online run would apply it: a sample depends only on the samples before it.
    """
    t = np.asarray(t_ns)
    a = np.asarray(accel_z_mps2, dtype=np.float64)
    if t.ndim != 1 or a.shape != t.shape:
        raise InputError(
            f"band_limited_acceleration: expected (M,) stamps and (M,) accelerations, got {t.shape} and {a.shape}"
        )
    if low_hz is None and high_hz is None:
        return a.copy()
    if t.size < 2:
        raise InputError("band_limited_acceleration: need at least 2 IMU samples to know the sample rate")
    fs = 1.0 / (float(np.median(np.diff(t.astype(np.int64)))) * 1e-9)
    for name, f in (("low", low_hz), ("high", high_hz)):
        if f is not None and not 0 < f < fs / 2:
            raise InputError(
                f"vibration band: {name} corner {f} Hz must be in (0, {fs / 2:.1f}) Hz (IMU at {fs:.1f} Hz)"
            )
    if low_hz is not None and high_hz is not None:
        if not low_hz < high_hz:
            raise InputError(f"vibration band: low corner {low_hz} Hz must be below the high corner {high_hz} Hz")
        sos = scipy.signal.butter(order, [low_hz, high_hz], "bandpass", fs=fs, output="sos")
    elif low_hz is not None:
        sos = scipy.signal.butter(order, low_hz, "highpass", fs=fs, output="sos")
    else:
        sos = scipy.signal.butter(order, high_hz, "lowpass", fs=fs, output="sos")
    return np.asarray(scipy.signal.sosfilt(sos, a), dtype=np.float64)


def motion_mask(
    imu_t_ns: npt.ArrayLike,
    trajectory: Trajectory,
    *,
    forward_only: bool = False,
    min_speed_mps: float = 0.0,
    max_accel_mps2: float = float("inf"),
    settle_s: float = 0.5,
) -> npt.NDArray[np.bool_]:
    """(M,) bool: the IMU samples taken in steady driving, by the odometry.

    Args:
        imu_t_ns: (M,) int64 IMU stamps.
        trajectory: ``world_from_vehicle`` (external odometry); the speed over each trajectory interval is the
            displacement along the vehicle's x axis (forward) divided by the interval.
        forward_only: drop the samples taken while the vehicle drives backwards or slower than
            ``min_speed_mps`` forwards (a skid-steer vehicle reversing shakes differently).
        min_speed_mps: with ``forward_only``, the slowest forward speed kept, m/s.
        max_accel_mps2: drop the samples within ``settle_s`` of a speed change faster than this (starting,
            stopping, changing speed: pitching and load transfer, not the ground), m/s^2; inf: off.
        settle_s: half-width of the window dropped around each such change, s.

    Samples outside the trajectory's time span are kept (nothing is known against them).
    """
    t = np.asarray(imu_t_ns, dtype=np.int64)
    keep = np.ones(t.shape, dtype=bool)
    tt = trajectory.t_ns
    if tt.size < 2 or (not forward_only and not np.isfinite(max_accel_mps2)):
        return keep
    T = trajectory.world_from_body
    dt = np.diff(tt).astype(np.float64) * 1e-9
    v = np.einsum("ki,ki->k", T[1:, :3, 3] - T[:-1, :3, 3], T[:-1, :3, 0]) / np.where(dt > 0, dt, np.inf)
    seg = np.searchsorted(tt, t, side="right") - 1
    inside = (seg >= 0) & (seg < tt.size - 1)
    if forward_only:
        keep[inside] &= v[seg[inside]] >= min_speed_mps
    if np.isfinite(max_accel_mps2) and v.size >= 2:
        mid = 0.5 * (tt[1:] + tt[:-1]).astype(np.float64)
        acc = np.diff(v) / (np.diff(mid) * 1e-9)
        jumps = 0.5 * (mid[1:] + mid[:-1])[np.abs(acc) > max_accel_mps2]  # stamps of fast speed changes, ns
        if jumps.size:
            k = np.searchsorted(jumps, t.astype(np.float64))
            near = np.full(t.shape, np.inf)
            for j in (k - 1, k):
                ok = (j >= 0) & (j < jumps.size)
                near[ok] = np.minimum(near[ok], np.abs(t[ok] - jumps[j[ok]]) * 1e-9)
            keep &= near > settle_s
    return keep


@dataclass(frozen=True)
class VibrationDetection:
    """What the vibration CUSUM watches, from the paper's RMS (all defaults) to a speed-normalised log RMS.

    - ``low_hz`` / ``high_hz``: the RMS is taken of the vertical acceleration in this band
      (:func:`band_limited_acceleration`; None: that side open);
    - ``log``: the test watches ``log(RMS / 1 m/s^2)`` (RMS is close to log-normal; a change of roughness is a
      ratio);
    - ``speed_exponent`` ``b`` (needs ``log``): it watches ``log(RMS) - b log(v / 1 m/s)``, i.e. the RMS divided
      by ``v^b``, with ``v`` the patch speed from the odometry: the vibration a ground excites grows with speed;
    - ``min_sigma``: floor on the CUSUM's reference sigma, in the watched feature's units (a short reference of
      correlated patches underestimates the spread of the ground);
    - ``ratio_low_hz``: > 0 watches the ratio of the band RMS to the RMS above this frequency (the spectral
      shape: a soft ground adds slow heave and damps the fast vibration of the drive train);
    - ``forward_only``, ``max_accel_mps2``, ``settle_s``: leave out of the watched RMS the samples taken while
      reversing or around a fast speed change (:func:`motion_mask`; ``PatchConfig.min_speed_mps`` is the
      forward speed floor).

    The patch table keeps the paper's ``accel_z_rms``; the watched value is its ``vibration_detection`` column.
    """

    low_hz: float | None = None
    high_hz: float | None = None
    log: bool = False
    speed_exponent: float = 0.0
    min_sigma: float = 0.0
    ratio_low_hz: float = 0.0
    forward_only: bool = False
    max_accel_mps2: float = float("inf")
    settle_s: float = 0.5
    order: int = 2

    def __post_init__(self) -> None:
        if self.speed_exponent != 0.0 and not self.log:
            raise InputError("a vibration speed exponent needs the log feature (log RMS - b log speed)")
        if not (np.isfinite(self.speed_exponent) and self.min_sigma >= 0):
            raise InputError(
                f"vibration detection: speed exponent must be finite and min sigma >= 0, got "
                f"{self.speed_exponent} and {self.min_sigma}"
            )

    @property
    def is_paper(self) -> bool:
        """True when the test watches the paper's feature unchanged."""
        return (
            self.low_hz is None
            and self.high_hz is None
            and not self.log
            and not self.ratio_low_hz
            and not self.forward_only
            and not np.isfinite(self.max_accel_mps2)
        )

    def feature(self, rms_mps2: npt.ArrayLike, speed_mps: npt.ArrayLike) -> FloatArray:
        """(P,) watched value from (P,) band RMS (m/s^2) and (P,) patch speeds (m/s); NaN where undefined."""
        r = np.asarray(rms_mps2, dtype=np.float64)
        if not self.log:
            return r.copy()
        v = np.asarray(speed_mps, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.log(r)
            if self.speed_exponent != 0.0:
                x = x - self.speed_exponent * np.log(v)
        return np.where(np.isfinite(x), x, np.nan)


def vibration_table(
    imu_t_ns: npt.ArrayLike,
    accel_z_mps2: npt.ArrayLike,
    trajectory: Trajectory,
    *,
    spacing_m: float = PAPER_FRAME_SPACING_M,
    config: PatchConfig | None = None,
    detection: VibrationDetection | None = None,
    detector: DetectorConfig | None = None,
    speed_tolerance: float = 0.0,
) -> PatchTable:
    """The IMU-only path end to end: vibration patches, the watched vibration value, and the CUSUM alarms.

    Args:
        imu_t_ns, accel_z_mps2, trajectory, spacing_m, config: as :func:`vibration_patches`.
        detection: what the vibration tests watch (default: the paper's RMS).
        detector: CUSUM parameters (``detection.min_sigma`` raises their ``min_sigma``).
        speed_tolerance: > 0 restarts the tests when the patch speed changes by more than this fraction
            (:class:`SpeedGate`).

    Returns:
        The patch table (the paper's features, ``vibration_detection`` when it differs) with its alarms.
    """
    det = detection or VibrationDetection()
    table = patch_table(vibration_patches(imu_t_ns, accel_z_mps2, trajectory, spacing_m=spacing_m, config=config))
    cfg = detector or DetectorConfig()
    if det.min_sigma > 0:
        cfg = DetectorConfig(
            feature=replace(cfg.feature, min_sigma=max(cfg.feature.min_sigma, det.min_sigma)),
            combined=replace(cfg.combined, min_sigma=max(cfg.combined.min_sigma, det.min_sigma)),
        )
    restarts = (
        speed_restarts(table.speed_mps, speed_tolerance)
        if speed_tolerance > 0 and table.speed_mps is not None
        else None
    )
    if det.is_paper:
        return table.with_detection(cfg, restart_before=restarts)
    pcfg = config or PatchConfig()
    keep = motion_mask(
        imu_t_ns,
        trajectory,
        forward_only=det.forward_only,
        min_speed_mps=pcfg.min_speed_mps,
        max_accel_mps2=det.max_accel_mps2,
        settle_s=det.settle_s,
    )

    def watched_rms(low: float | None, high: float | None) -> FloatArray:
        a = band_limited_acceleration(imu_t_ns, accel_z_mps2, low_hz=low, high_hz=high, order=det.order)
        a = np.where(keep, a, np.nan)  # filtered on the whole stream first, as online
        t2 = patch_table(vibration_patches(imu_t_ns, a, trajectory, spacing_m=spacing_m, config=config))
        if not np.array_equal(t2.start_ns, table.start_ns):
            raise InputError("vibration_table: the band-limited patches do not match the raw ones")  # same frames
        return t2.features[:, _RMS]

    rms = watched_rms(det.low_hz, det.high_hz)
    if det.ratio_low_hz > 0:
        rms = rms / watched_rms(det.ratio_low_hz, None)
    speed = table.speed_mps if table.speed_mps is not None else np.full(len(table), np.nan)
    x = det.feature(rms, speed)
    watched = table.features.copy()
    watched[:, _RMS] = x
    return table.with_detection(cfg, detection_features=watched, restart_before=restarts, vibration_detection=x)
