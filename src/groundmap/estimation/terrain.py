"""Terrain classification from what the wheels feel: proprioceptive features per window (or patch) and a classifier.

Features (:func:`window_features`, one row per time interval ``[start_ns, end_ns)``; the rule is fixed here, not
tuned on any data set, docs/estimation.md "Terrain classification"):

- **Band powers of the IMU.** Six channels: the gravity-compensated acceleration on the IMU's three axes and the
  gyro's three axes. Gravity is removed by the Welch segments' own mean (``detrend="constant"``): gravity's
  projection on the axes moves with the attitude, far slower than the lowest band edge (1 Hz), so no orientation
  is needed (BorealTC has none). Welch spectra (``scipy.signal.spectrogram``: Hann segments of ``nperseg`` samples,
  50 % overlap, averaged over the segments inside the interval, which is exactly ``scipy.signal.welch`` on it)
  with ``nperseg`` the largest power of two <= half a window (64 at 100-128 Hz and 1.7 s: at least 3 segments per
  window). Bands: octaves from ``f_low_hz`` (1 Hz) up, ``[1, 2), [2, 4), ...``, the last one ending at Nyquist.
  Each band's power (unit^2) as ``log10``: ``<chan>_b<lo>_<hi>``; and speed-normalised,
  ``log10(P / v^2)`` (vibration amplitude grows about linearly with speed), ``<chan>_b<lo>_<hi>_per_v2``, NaN when
  the speed is unknown or below ``min_speed_mps``.
- **Wheels and motors** (when the recording has a wheel stream, e.g. BorealTC ``pro_NN.csv``): mean and standard
  deviation of each motor current, mean wheel speed (forward, m/s), ``|v|``, the current per speed, the wheels'
  yaw rate ``(v_r - v_l) / track`` and the skid-steer **slip** ``wheel yaw rate - gyro yaw rate`` (rad/s; what the
  wheels turn that the body does not), the left-right speed difference.
- ``log10_speed``: the speed itself, so the classifier can tell standing still from driving.

A missing sensor gives NaN columns (HistGradientBoosting routes NaN by what it learnt).

Classifier (:class:`TerrainModel`): scikit-learn ``HistGradientBoostingClassifier`` with fixed documented
hyper-parameters (:data:`DEFAULT_HGB_PARAMS`, chosen before any result, not tuned), saved with skops and loaded with
an explicit list of trusted types (never a bare pickle). :func:`cross_validate_by_run` is the leave-runs-out
evaluation (``StratifiedGroupKFold`` by run: every run tested once by a model that never saw it).
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.signal
import skops.io as sio
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.inspection import permutation_importance
from sklearn.metrics import confusion_matrix, precision_recall_fscore_support
from sklearn.model_selection import StratifiedGroupKFold

from groundmap.errors import InputError
from groundmap.estimation.table import PatchTable
from groundmap.geometry import FloatArray
from groundmap.io.base import Recording
from groundmap.io.folder import FolderRecording, WheelSeries, folder_wheels

IntArray = npt.NDArray[np.int64]

IMU_CHANNELS = ("ax", "ay", "az", "wx", "wy", "wz")
WHEEL_FEATURES = (
    "cur_l_mean",
    "cur_r_mean",
    "cur_l_std",
    "cur_r_std",
    "speed_mean_mps",
    "speed_abs_mps",
    "speed_diff_mps",
    "current_per_speed",
    "yaw_rate_wheels_radps",
    "slip_yaw_radps",
)
#: Per IMU channel, over the interval's samples: log10 of the standard deviation, skewness, excess kurtosis (impacts
#: and stick-slip make heavy tails that band powers average away).
STAT_FEATURES = ("log10_std", "skew", "kurt")
#: Pearson correlation of every pair of the six IMU channels over the interval's samples: how the vibration couples
#: the axes (a wheel hitting a bump pitches and heaves together; slip on ice yaws without the lateral shake).
CORR_PAIRS = tuple(
    (IMU_CHANNELS[i], IMU_CHANNELS[j]) for i in range(len(IMU_CHANNELS)) for j in range(i + 1, len(IMU_CHANNELS))
)
#: Mean accelerometer direction (gravity's, i.e. pitch and roll of the ground under the vehicle) and mean gyro.
ATTITUDE_FEATURES = ("g_dir_x", "g_dir_y", "g_dir_z", "wx_mean", "wy_mean", "wz_mean")
#: Fixed before any result (sklearn's defaults except: a small L2, no early stopping so training
#: is deterministic on the whole set, class weights balanced because the classes' run counts differ 7 to 27).
DEFAULT_HGB_PARAMS: dict[str, Any] = {
    "learning_rate": 0.1,
    "max_iter": 100,
    "max_leaf_nodes": 31,
    "min_samples_leaf": 20,
    "l2_regularization": 1.0,
    "early_stopping": False,
    "class_weight": "balanced",
    "random_state": 0,
}


@dataclass(frozen=True)
class TerrainFeatureConfig:
    """How intervals are cut and described (docs/estimation.md).

    window_s / hop_s: fixed windows for training and evaluation (1.7 s, 50 % overlap).
    f_low_hz: lowest band edge. bands_per_octave: 1 octave bands, 3 third-octaves (measured no better at 100 Hz).
    min_speed_mps: below it the speed-normalised powers are NaN.
    track_m: wheel track for the wheels' yaw rate (BorealTC Husky 0.555 m).
    min_imu_fraction: an interval with fewer IMU segments than this fraction of a full window's gets NaN powers.
    """

    window_s: float = 1.7
    hop_s: float = 0.85
    f_low_hz: float = 1.0
    bands_per_octave: int = 1
    min_speed_mps: float = 0.05
    track_m: float = 0.555
    min_imu_fraction: float = 0.5

    def __post_init__(self) -> None:
        if not (self.window_s > 0 and self.hop_s > 0 and self.f_low_hz > 0 and self.track_m > 0):
            raise InputError(
                f"terrain features: window_s, hop_s, f_low_hz and track_m must be > 0, got {self.window_s}, "
                f"{self.hop_s}, {self.f_low_hz}, {self.track_m}"
            )
        if self.bands_per_octave < 1:
            raise InputError(f"terrain features: bands_per_octave must be >= 1, got {self.bands_per_octave}")

    def to_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def octave_bands(fs_hz: float, f_low_hz: float = 1.0, per_octave: int = 1) -> list[tuple[float, float]]:
    """Bands ``[f_low 2^(k/n), f_low 2^((k+1)/n))`` (n per octave: 1 octaves, 3 third-octaves) up to Nyquist; the
    last band ends at Nyquist."""
    nyq = fs_hz / 2.0
    edges = [f_low_hz]
    while (edge := f_low_hz * 2.0 ** (len(edges) / per_octave)) < nyq:
        edges.append(edge)
    edges.append(nyq)
    return list(itertools.pairwise(edges))


def welch_nperseg(fs_hz: float, window_s: float) -> int:
    """The largest power of two <= half a window (>= 8): Welch then averages >= 3 half-overlapping segments."""
    half = max(8.0, fs_hz * window_s / 2.0)
    return int(2 ** np.floor(np.log2(half)))


def _band_label(lo: float, hi: float) -> str:
    return f"b{lo:.3g}_{hi:.3g}".replace(".", "p")


def feature_names(fs_hz: float, config: TerrainFeatureConfig | None = None) -> tuple[str, ...]:
    """Column names of :func:`window_features` for an IMU sampled at ``fs_hz``."""
    cfg = config or TerrainFeatureConfig()
    bands = [_band_label(lo, hi) for lo, hi in octave_bands(fs_hz, cfg.f_low_hz, cfg.bands_per_octave)]
    raw = [f"{c}_{b}" for c in IMU_CHANNELS for b in bands]
    stats = [f"{c}_{m}" for c in IMU_CHANNELS for m in STAT_FEATURES]
    corr = [f"corr_{a}_{b}" for a, b in CORR_PAIRS]
    return (
        *raw,
        *(f"{n}_per_v2" for n in raw),
        *stats,
        *corr,
        *ATTITUDE_FEATURES,
        *WHEEL_FEATURES,
        "log10_speed",
    )


def fixed_windows(t0_ns: int, t1_ns: int, config: TerrainFeatureConfig | None = None) -> tuple[IntArray, IntArray]:
    """Windows of ``window_s`` every ``hop_s`` that fit inside ``[t0_ns, t1_ns]``: (start_ns, end_ns)."""
    cfg = config or TerrainFeatureConfig()
    w, h = round(cfg.window_s * 1e9), round(cfg.hop_s * 1e9)
    if t1_ns - t0_ns < w:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    start = np.arange(int(t0_ns), int(t1_ns) - w + 1, h, dtype=np.int64)
    return start, start + w


def imu_rate_hz(t_ns: npt.ArrayLike) -> float:
    t = np.asarray(t_ns, dtype=np.int64)
    if t.size < 2:
        raise InputError("terrain features: an IMU stream needs at least 2 samples")
    return float(1e9 / np.median(np.diff(t)))


def _interval_mean(
    seg_t_ns: IntArray, values: FloatArray, start_ns: IntArray, end_ns: IntArray
) -> tuple[FloatArray, IntArray]:
    """Mean over the rows of ``values`` (S, ...) whose stamp is in each [start, end), by cumulative sums."""
    lo = np.searchsorted(seg_t_ns, start_ns, side="left")
    hi = np.searchsorted(seg_t_ns, end_ns, side="left")
    csum = np.concatenate([np.zeros((1, *values.shape[1:])), np.cumsum(values, axis=0)])
    n = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (csum[hi] - csum[lo]) / n.reshape((-1,) + (1,) * (values.ndim - 1))
    return mean, n.astype(np.int64)


def imu_band_powers(
    t_ns: npt.ArrayLike,
    gyro_radps: npt.ArrayLike,
    accel_mps2: npt.ArrayLike,
    start_ns: npt.ArrayLike,
    end_ns: npt.ArrayLike,
    config: TerrainFeatureConfig | None = None,
) -> tuple[FloatArray, float]:
    """(W, 6 x B) band powers (unit^2: (m/s^2)^2 and (rad/s)^2), channels ax ay az wx wy wz, octave bands; and fs.

    A Welch segment belongs to an interval when it lies wholly inside it (its first sample at or after the
    start, its last before the end); intervals with too few segments get NaN."""
    cfg = config or TerrainFeatureConfig()
    t = np.asarray(t_ns, dtype=np.int64)
    fs = imu_rate_hz(t)
    x = np.concatenate([np.asarray(accel_mps2, np.float64), np.asarray(gyro_radps, np.float64)], axis=1).T
    nper = welch_nperseg(fs, cfg.window_s)
    s = np.asarray(start_ns, dtype=np.int64)
    e = np.asarray(end_ns, dtype=np.int64)
    bands = octave_bands(fs, cfg.f_low_hz, cfg.bands_per_octave)
    out = np.full((s.size, len(IMU_CHANNELS) * len(bands)), np.nan)
    if t.size < nper or s.size == 0:
        return out, fs
    f, _, sxx = scipy.signal.spectrogram(
        x, fs=fs, window="hann", nperseg=nper, noverlap=nper // 2, detrend="constant", scaling="density", axis=-1
    )  # sxx (6, F, S): each segment's one-sided PSD, the terms Welch averages
    step = nper - nper // 2
    first = np.arange(sxx.shape[-1]) * step
    seg_start = t[first]
    seg_last = t[first + nper - 1]
    df = float(f[1] - f[0])
    band_power = np.stack(
        [
            sxx[:, (f >= lo) & ((f < hi) if k < len(bands) - 1 else (f <= hi)), :].sum(axis=1) * df
            for k, (lo, hi) in enumerate(bands)
        ],
        axis=1,
    )  # (6, B, S)
    per_seg = band_power.reshape(-1, band_power.shape[-1]).T  # (S, 6B), channel-major as the names
    lo = np.searchsorted(seg_start, s, side="left")
    hi = np.searchsorted(seg_last, e, side="left")  # segments whose last sample is before the end
    csum = np.concatenate([np.zeros((1, per_seg.shape[1])), np.cumsum(per_seg, axis=0)])
    n = np.maximum(hi - lo, 0)
    full = max(1, int((cfg.window_s * fs - nper) // step) + 1)
    ok = n >= max(1, int(np.ceil(cfg.min_imu_fraction * full)))
    out[ok] = (csum[hi[ok]] - csum[lo[ok]]) / n[ok, None]
    # Empty bands (finer than the bin spacing) stay NaN, not log10(0).
    out[:, ~np.isfinite(out).any(axis=0) | (np.nan_to_num(out) <= 0).all(axis=0)] = np.nan
    return out, fs


def imu_stats(
    t_ns: IntArray, gyro_radps: FloatArray, accel_mps2: FloatArray, start_ns: IntArray, end_ns: IntArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(W, 6 x 3) per-channel log10 std, skewness, excess kurtosis, (W, 6) mean gravity direction + mean gyro and
    (W, 15) the correlation of every pair of channels (CORR_PAIRS), from running sums of the powers and products
    (channels first centred on their median so the sums do not cancel)."""
    x = np.concatenate([accel_mps2, gyro_radps], axis=1)
    x = x - np.median(x, axis=0)
    mom, n = _interval_mean(t_ns, np.concatenate([x, x**2, x**3, x**4], axis=1), start_ns, end_ns)
    c = x.shape[1]
    m1, m2, m3, m4 = mom[:, :c], mom[:, c : 2 * c], mom[:, 2 * c : 3 * c], mom[:, 3 * c :]
    var = np.maximum(m2 - m1**2, 0.0)
    mu3 = m3 - 3 * m1 * m2 + 2 * m1**3
    mu4 = m4 - 4 * m1 * m3 + 6 * m1**2 * m2 - 3 * m1**4
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = (n >= 8)[:, None] & (var > 0)
        stats = np.stack(
            [
                np.where(ok, 0.5 * np.log10(var), np.nan),
                np.where(ok, mu3 / var**1.5, np.nan),
                np.where(ok, mu4 / var**2 - 3.0, np.nan),
            ],
            axis=2,
        ).reshape(start_ns.size, -1)  # channel-major: ax_log10_std, ax_skew, ax_kurt, ay_...
    iu, ju = np.triu_indices(c, 1)
    cross, _ = _interval_mean(t_ns, x[:, iu] * x[:, ju], start_ns, end_ns)
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = (cross - m1[:, iu] * m1[:, ju]) / np.sqrt(var[:, iu] * var[:, ju])
    corr[~(ok[:, iu] & ok[:, ju])] = np.nan
    raw_mean, _ = _interval_mean(t_ns, np.concatenate([accel_mps2, gyro_radps], axis=1), start_ns, end_ns)
    a_mean = raw_mean[:, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        g_dir = a_mean / np.linalg.norm(a_mean, axis=1, keepdims=True)
    attitude = np.concatenate([g_dir, raw_mean[:, 3:]], axis=1)
    attitude[n < 1] = np.nan
    return stats, attitude, np.clip(corr, -1.0, 1.0)


def wheel_features(
    wheels: WheelSeries | None,
    start_ns: npt.ArrayLike,
    end_ns: npt.ArrayLike,
    gyro_z_mean_radps: FloatArray | None,
    config: TerrainFeatureConfig | None = None,
) -> FloatArray:
    """(W, len(WHEEL_FEATURES)); NaN rows where an interval holds no wheel sample or there is no stream."""
    cfg = config or TerrainFeatureConfig()
    s = np.asarray(start_ns, dtype=np.int64)
    e = np.asarray(end_ns, dtype=np.int64)
    out = np.full((s.size, len(WHEEL_FEATURES)), np.nan)
    if wheels is None or wheels.t_ns.size == 0 or s.size == 0:
        return out
    vl, vr = wheels.left_speed_mps, wheels.right_speed_mps
    cl, cr = wheels.left_current_a, wheels.right_current_a
    v = 0.5 * (vl + vr)
    cols = np.stack([cl, cr, cl**2, cr**2, v, np.abs(v), vr - vl, (vr - vl) / cfg.track_m], axis=1)
    mean, n = _interval_mean(wheels.t_ns, cols, s, e)
    ok = n > 0
    m = mean[ok]
    out[ok, 0], out[ok, 1] = m[:, 0], m[:, 1]
    out[ok, 2] = np.sqrt(np.maximum(m[:, 2] - m[:, 0] ** 2, 0.0))
    out[ok, 3] = np.sqrt(np.maximum(m[:, 3] - m[:, 1] ** 2, 0.0))
    out[ok, 4], out[ok, 5], out[ok, 6] = m[:, 4], m[:, 5], m[:, 6]
    out[ok, 7] = 0.5 * (m[:, 0] + m[:, 1]) / np.maximum(m[:, 5], cfg.min_speed_mps)
    out[ok, 8] = m[:, 7]
    if gyro_z_mean_radps is not None:
        out[ok, 9] = m[:, 7] - gyro_z_mean_radps[ok]
    return out


def window_features(
    start_ns: npt.ArrayLike,
    end_ns: npt.ArrayLike,
    *,
    imu_t_ns: npt.ArrayLike | None = None,
    gyro_radps: npt.ArrayLike | None = None,
    accel_mps2: npt.ArrayLike | None = None,
    wheels: WheelSeries | None = None,
    speed_t_ns: npt.ArrayLike | None = None,
    speed_mps: npt.ArrayLike | None = None,
    imu_rate: float | None = None,
    config: TerrainFeatureConfig | None = None,
) -> tuple[FloatArray, tuple[str, ...]]:
    """The feature rows (W, F) of the intervals ``[start_ns, end_ns)`` and their names (see the module doc).

    Speed: ``speed_t_ns``/``speed_mps`` (e.g. from odometry) if given, else the wheels' mean forward speed, else
    unknown. ``imu_rate``: the rate the names are built for when there is no IMU (a model's rate)."""
    cfg = config or TerrainFeatureConfig()
    s = np.asarray(start_ns, dtype=np.int64)
    e = np.asarray(end_ns, dtype=np.int64)
    if s.shape != e.shape or s.ndim != 1:
        raise InputError(f"terrain features: start and end stamps must be (W,) arrays, got {s.shape} and {e.shape}")
    gz: FloatArray | None = None
    n_ch = len(IMU_CHANNELS)
    if imu_t_ns is not None and gyro_radps is not None and accel_mps2 is not None:
        t = np.asarray(imu_t_ns, dtype=np.int64)
        g = np.asarray(gyro_radps, np.float64)
        powers, fs = imu_band_powers(t, g, accel_mps2, s, e, cfg)
        stats, attitude, corr = imu_stats(t, g, np.asarray(accel_mps2, np.float64), s, e)
        gz = attitude[:, 5]
    else:
        fs = float(imu_rate or 100.0)
        powers = np.full((s.size, n_ch * len(octave_bands(fs, cfg.f_low_hz, cfg.bands_per_octave))), np.nan)
        stats = np.full((s.size, n_ch * len(STAT_FEATURES)), np.nan)
        corr = np.full((s.size, len(CORR_PAIRS)), np.nan)
        attitude = np.full((s.size, len(ATTITUDE_FEATURES)), np.nan)
    names = feature_names(fs, cfg)
    wf = wheel_features(wheels, s, e, gz, cfg)
    if speed_t_ns is not None and speed_mps is not None:
        sm, ns = _interval_mean(
            np.asarray(speed_t_ns, np.int64), np.abs(np.asarray(speed_mps, np.float64))[:, None], s, e
        )
        speed = np.where(ns > 0, sm[:, 0], np.nan)
    else:
        speed = wf[:, WHEEL_FEATURES.index("speed_abs_mps")]
    with np.errstate(divide="ignore", invalid="ignore"):
        logp = np.log10(powers)
        moving = speed >= cfg.min_speed_mps
        logv = np.where(moving, np.log10(np.where(moving, speed, 1.0)), np.nan)
        norm = logp - 2.0 * logv[:, None]
        log_speed = np.log10(np.maximum(speed, 1e-3))
    x = np.concatenate([logp, norm, stats, corr, attitude, wf, log_speed[:, None]], axis=1)
    return x, names


# ---------------------------------------------------------------------- the classifier
#: The only types a model file may hold (skops.io.load refuses anything else): what HistGradientBoosting and its
#: predictors are made of, and numpy scalars/arrays.
TRUSTED_TYPES: tuple[str, ...] = (
    "sklearn.ensemble._hist_gradient_boosting.gradient_boosting.HistGradientBoostingClassifier",
    "sklearn.ensemble._hist_gradient_boosting.binning._BinMapper",
    "sklearn.ensemble._hist_gradient_boosting.predictor.TreePredictor",
    "sklearn._loss.loss.HalfMultinomialLoss",
    "sklearn._loss.loss.HalfBinomialLoss",
    "sklearn._loss.link.MultinomialLogit",
    "sklearn._loss.link.LogitLink",
    "sklearn._loss.link.Interval",
    "sklearn._loss._loss.CyHalfMultinomialLoss",
    "sklearn._loss._loss.CyHalfBinomialLoss",
    "numpy.dtype",
    "numpy.ndarray",
    "numpy.float64",
    "numpy.int64",
    "numpy.random.mtrand.RandomState",
    "builtins.slice",
    "collections.OrderedDict",
)
MODEL_FORMAT = "groundmap-terrain-model/1"


@dataclass(eq=False)
class TerrainModel:
    """A trained classifier with what it needs to be applied: feature names, classes, the feature config."""

    estimator: Any
    classes: tuple[str, ...]
    feature_names: tuple[str, ...]
    config: TerrainFeatureConfig = field(default_factory=TerrainFeatureConfig)
    imu_rate_hz: float = 100.0
    train_seconds: float = float("nan")
    n_train_windows: int = 0
    # the features' bin edges the estimator was fitted on (:func:`bin_edges`); None: raw features (model files
    # written before the edges were kept)
    bin_edges: tuple[FloatArray, ...] | None = None

    def predict_proba(self, x: npt.ArrayLike) -> FloatArray:
        """(W, C) posterior per window, columns in :attr:`classes` order."""
        a = np.asarray(x, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != len(self.feature_names):
            raise InputError(f"terrain model expects (W, {len(self.feature_names)}) features, got {a.shape}")
        p: FloatArray = self.estimator.predict_proba(a if self.bin_edges is None else binned(a, self.bin_edges))
        return p

    def predict(self, x: npt.ArrayLike) -> tuple[npt.NDArray[np.str_], FloatArray]:
        """Class name and its probability per window."""
        p = self.predict_proba(x)
        k = np.argmax(p, axis=1)
        return np.asarray(self.classes)[k], p[np.arange(p.shape[0]), k]

    def save(self, path: str | Path) -> Path:

        doc = {
            "format": MODEL_FORMAT,
            "estimator": self.estimator,
            "classes": list(self.classes),
            "feature_names": list(self.feature_names),
            "config": self.config.to_dict(),
            "imu_rate_hz": float(self.imu_rate_hz),
            "train_seconds": float(self.train_seconds),
            "n_train_windows": int(self.n_train_windows),
            "bin_edges": None if self.bin_edges is None else [np.asarray(e, np.float64) for e in self.bin_edges],
        }
        p = Path(path)
        tmp = p.with_name(f".{p.name}.tmp")
        sio.dump(doc, tmp)
        tmp.replace(p)
        return p


def load_model(path: str | Path) -> TerrainModel:
    """Load a model written by :meth:`TerrainModel.save`; refuses a file holding any type not in TRUSTED_TYPES."""

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: terrain model file not found")
    try:
        untrusted = [t for t in sio.get_untrusted_types(file=p) if t not in TRUSTED_TYPES]
        if untrusted:
            raise InputError(f"{p}: model holds types that are not trusted: {', '.join(sorted(untrusted))}")
        doc = sio.load(p, trusted=list(TRUSTED_TYPES))
    except InputError:
        raise
    except Exception as err:  # a corrupt or foreign file: zip, json or skops errors
        raise InputError(f"{p}: not a groundmap terrain model ({type(err).__name__}: {err})") from err
    if not isinstance(doc, dict) or doc.get("format") != MODEL_FORMAT:
        raise InputError(f"{p}: not a groundmap terrain model (format {MODEL_FORMAT} expected)")
    missing = [k for k in ("estimator", "classes", "feature_names", "config", "imu_rate_hz") if k not in doc]
    if missing:
        raise InputError(f"{p}: not a groundmap terrain model (no {', '.join(missing)})")
    if not isinstance(doc["estimator"], HistGradientBoostingClassifier):
        raise InputError(f"{p}: the model is a {type(doc['estimator']).__name__}, not a HistGradientBoostingClassifier")
    # Each value as its field's type (a model file from before a field has that field's default).
    default = TerrainFeatureConfig()
    unknown = sorted(set(doc["config"]) - set(default.__dataclass_fields__))
    if unknown:
        raise InputError(f"{p}: the model's feature configuration has unknown keys {unknown}")
    values: dict[str, Any] = {k: type(getattr(default, k))(v) for k, v in doc["config"].items()}
    cfg = TerrainFeatureConfig(**values)
    return TerrainModel(
        doc["estimator"],
        tuple(doc["classes"]),
        tuple(doc["feature_names"]),
        cfg,
        float(doc["imu_rate_hz"]),
        float(doc.get("train_seconds", float("nan"))),
        int(doc.get("n_train_windows", 0)),
        _edges(p, doc.get("bin_edges"), len(doc["feature_names"])),
    )


def _edges(p: Path, edges: Any, n_features: int) -> tuple[FloatArray, ...] | None:
    if edges is None:
        return None
    if not isinstance(edges, list) or len(edges) != n_features or not all(isinstance(e, np.ndarray) for e in edges):
        raise InputError(f"{p}: the model's bin edges are not one array per feature ({n_features})")
    return tuple(np.asarray(e, np.float64) for e in edges)


def _estimator(params: dict[str, Any] | None) -> Any:

    return HistGradientBoostingClassifier(**{**DEFAULT_HGB_PARAMS, **(params or {})})


#: Bins of each feature column, as HistGradientBoosting's own binning makes them (its ``max_bins``).
MAX_BINS = 255


def bin_edges(a: FloatArray, max_bins: int = MAX_BINS) -> tuple[FloatArray, ...]:
    """Per column, the edges HistGradientBoosting's unweighted binning would take: midpoints between its finite
    distinct values when there are at most ``max_bins``, else ``max_bins - 1`` quantiles.

    Why not HistGradientBoosting's own binning: scikit-learn 1.9 made it weight-aware, and with sample weights
    (our balanced classes) it computes each of the 254 quantiles of each column in a Python loop: 20 of the 21
    CPU-s of a fit on 1166 windows were binning (cProfile; scikit-learn#34248 speeds it up in a later release).
    Unweighted edges are what LightGBM and scikit-learn <= 1.8 use; :func:`binned` then gives HistGradientBoosting
    at most ``max_bins`` distinct values a column, which it splits between as they are (its fast path)."""
    q = np.linspace(0.0, 1.0, max_bins + 1)[1:-1]
    edges = []
    for j in range(a.shape[1]):  # one sort per column (~122), not per value
        col = a[np.isfinite(a[:, j]), j]
        u = np.unique(col)
        if u.size <= max_bins:
            edges.append(0.5 * (u[:-1] + u[1:]))
        else:
            edges.append(np.unique(np.quantile(col, q, method="averaged_inverted_cdf")))
    return tuple(edges)


def binned(a: FloatArray, edges: Sequence[FloatArray]) -> FloatArray:
    """Each column's bin index (0 .. len(edges)) as a float, NaN (and +-inf) kept as NaN: missing, as learnt."""
    out = np.full(a.shape, np.nan)
    for j, e in enumerate(edges):  # one vectorised search per column (~122), not per value
        col = a[:, j]
        ok = np.isfinite(col)
        out[ok, j] = np.searchsorted(e, col[ok], side="left")
    return out


def _fit(est: Any, a: FloatArray, y: npt.NDArray[np.str_]) -> tuple[FloatArray, ...]:
    """Fit on the binned features; returns the bin edges (part of the model). A column without any finite value
    (every wheel column of runs without a wheel stream, or a band finer than the spectrum's bins) is set to 0:
    scikit-learn 1.9's binning fails on an all-NaN column, and a constant column is never split on."""
    edges = bin_edges(a)
    b = binned(a, edges)
    empty = ~np.isfinite(b).any(axis=0)
    b[:, empty] = 0.0
    est.fit(b, y)
    return edges


def train(
    x: npt.ArrayLike,
    labels: Sequence[str] | npt.NDArray[np.str_],
    feature_names: Sequence[str],
    *,
    config: TerrainFeatureConfig | None = None,
    imu_rate_hz: float = 100.0,
    params: dict[str, Any] | None = None,
) -> TerrainModel:
    """Fit the classifier on feature rows ``x`` (W, F) and their class names."""
    a = np.asarray(x, dtype=np.float64)
    y = np.asarray(labels).astype(str)
    if a.ndim != 2 or a.shape[0] != y.size or a.shape[1] != len(feature_names):
        raise InputError(f"terrain train: {a.shape} features for {y.size} labels and {len(feature_names)} names")
    classes = tuple(sorted(set(y.tolist())))
    if len(classes) < 2:
        raise InputError(f"terrain train: need at least 2 classes, got {list(classes)}")
    est = _estimator(params)
    t0 = time.process_time()
    edges = _fit(est, a, y)
    dt = time.process_time() - t0
    if tuple(str(c) for c in est.classes_) != classes:
        raise RuntimeError("classifier classes out of order")
    cfg = config or TerrainFeatureConfig()
    return TerrainModel(est, classes, tuple(feature_names), cfg, imu_rate_hz, dt, y.size, edges)


@dataclass(frozen=True)
class CrossValidation:
    """Leave-runs-out results: per-window predictions (every window predicted by a model that never saw its run)."""

    classes: tuple[str, ...]
    y_true: npt.NDArray[np.str_]
    y_pred: npt.NDArray[np.str_]
    proba: FloatArray
    fold: IntArray
    accuracy: float
    macro_f1: float
    precision: FloatArray
    recall: FloatArray
    f1: FloatArray
    support: IntArray
    confusion: IntArray  # rows true, columns predicted, in `classes` order
    importance: FloatArray  # (F,) mean permutation importance (accuracy drop) over the test folds
    importance_std: FloatArray
    train_cpu_s: float  # mean per fold
    n_runs: int = 0

    def to_dict(self, feature_names: Sequence[str]) -> dict[str, Any]:
        return {
            "classes": list(self.classes),
            "n_windows": int(self.y_true.size),
            "n_runs": self.n_runs,
            "accuracy": self.accuracy,
            "macro_f1": self.macro_f1,
            "precision": dict(zip(self.classes, map(float, self.precision), strict=True)),
            "recall": dict(zip(self.classes, map(float, self.recall), strict=True)),
            "f1": dict(zip(self.classes, map(float, self.f1), strict=True)),
            "support": dict(zip(self.classes, map(int, self.support), strict=True)),
            "confusion": self.confusion.tolist(),
            "importance": dict(zip(feature_names, map(float, self.importance), strict=True)),
            "train_cpu_s_per_fold": self.train_cpu_s,
        }


def report_lines(cv: CrossValidation, feature_names: Sequence[str], top: int = 15) -> list[str]:
    """The cross-validation as text: headline, per-class table, confusion matrix, the top features."""
    w = max(len(c) for c in cv.classes)
    out = [
        f"leave-runs-out: {cv.y_true.size} windows, {cv.n_runs} runs, {len(cv.classes)} classes",
        f"accuracy {100 * cv.accuracy:.2f} %, macro F1 {cv.macro_f1:.3f}",
        "",
        f"{'class':<{w}}  precision  recall     F1  windows",
    ]
    for k, c in enumerate(cv.classes):
        out.append(f"{c:<{w}}  {cv.precision[k]:9.3f}  {cv.recall[k]:6.3f}  {cv.f1[k]:5.3f}  {cv.support[k]:7d}")
    out += [
        "",
        "confusion (rows: true, columns: predicted)",
        " " * (w + 2) + " ".join(f"{c[:8]:>8}" for c in cv.classes),
    ]
    for k, c in enumerate(cv.classes):
        out.append(f"{c:<{w}}  " + " ".join(f"{v:8d}" for v in cv.confusion[k]))
    if top and np.isfinite(cv.importance).any():
        order = np.argsort(-np.nan_to_num(cv.importance, nan=-np.inf))[:top]
        out += ["", "permutation importance (accuracy drop, mean over the test folds)"]
        out += [f"  {feature_names[i]:<28} {cv.importance[i]:+.4f} +- {cv.importance_std[i]:.4f}" for i in order]
    return out


def cross_validate_by_run(
    x: npt.ArrayLike,
    labels: Sequence[str] | npt.NDArray[np.str_],
    groups: Sequence[str] | npt.NDArray[np.str_],
    *,
    n_splits: int = 5,
    params: dict[str, Any] | None = None,
    permutation_repeats: int = 3,
    seed: int = 0,
) -> CrossValidation:
    """Stratified group k-fold by run: each run's windows are tested once, by a model fitted without that run."""

    a = np.asarray(x, dtype=np.float64)
    y = np.asarray(labels).astype(str)
    g = np.asarray(groups).astype(str)
    classes = tuple(sorted(set(y.tolist())))
    n_groups = len(set(g.tolist()))
    k = min(n_splits, n_groups)
    if k < 2:
        raise InputError(f"terrain cross-validation needs at least 2 runs, got {n_groups}")
    pred = np.empty(y.size, dtype=object)
    proba = np.zeros((y.size, len(classes)))
    fold = np.full(y.size, -1, np.int64)
    imps, cpu = [], []
    for i, (tr, te) in enumerate(StratifiedGroupKFold(n_splits=k, shuffle=True, random_state=seed).split(a, y, g)):
        est = _estimator(params)
        t0 = time.process_time()
        edges = _fit(est, a[tr], y[tr])  # the edges from the training folds only
        cpu.append(time.process_time() - t0)
        cols = [list(est.classes_).index(c) if c in est.classes_ else -1 for c in classes]
        b_te = binned(a[te], edges)
        p = est.predict_proba(b_te)
        proba[te] = np.stack([p[:, j] if j >= 0 else np.zeros(te.size) for j in cols], axis=1)
        pred[te] = np.asarray(classes)[np.argmax(proba[te], axis=1)]
        fold[te] = i
        if permutation_repeats > 0:
            # binning is monotone per column, so permuting binned values is permuting the features
            r = permutation_importance(est, b_te, y[te], n_repeats=permutation_repeats, random_state=seed, n_jobs=1)
            imps.append(r.importances_mean)
    yp = pred.astype(str)
    prec, rec, f1, sup = precision_recall_fscore_support(y, yp, labels=list(classes), zero_division=0)
    imp = np.mean(imps, axis=0) if imps else np.full(a.shape[1], np.nan)
    imp_sd = np.std(imps, axis=0) if imps else np.full(a.shape[1], np.nan)
    return CrossValidation(
        classes,
        y,
        yp,
        proba,
        fold,
        float(np.mean(yp == y)),
        float(np.mean(f1)),
        prec,
        rec,
        f1,
        sup.astype(np.int64),
        confusion_matrix(y, yp, labels=list(classes)).astype(np.int64),
        imp,
        imp_sd,
        float(np.mean(cpu)),
        n_groups,
    )


def patch_windows(table: PatchTable, config: TerrainFeatureConfig | None = None) -> tuple[IntArray, IntArray]:
    """The interval each patch is classified on: the ``window_s`` (the model's training window) ending at the
    patch's ``end_ns``, i.e. the last samples of the ground the vehicle has just crossed, known when the patch
    closes (causal). A patch shorter than a window (0.43 m at 0.8 m/s is 0.54 s) borrows the samples before it."""
    cfg = config or TerrainFeatureConfig()
    end = np.asarray(table.end_ns, dtype=np.int64)
    return end - round(cfg.window_s * 1e9), end


def classify_patches(
    table: PatchTable,
    model: TerrainModel,
    *,
    imu_t_ns: npt.ArrayLike | None = None,
    gyro_radps: npt.ArrayLike | None = None,
    accel_mps2: npt.ArrayLike | None = None,
    wheels: WheelSeries | None = None,
    speed_t_ns: npt.ArrayLike | None = None,
    speed_mps: npt.ArrayLike | None = None,
) -> PatchTable:
    """The table with each patch's terrain posterior (``terrain_class``, ``terrain_prob``, ``terrain_p_<class>``
    in patches.parquet). Features per patch as :func:`window_features` over :func:`patch_windows`; a patch whose
    window holds neither IMU nor wheel data gets NaN probabilities (class '')."""
    s, e = patch_windows(table, model.config)
    x, names = window_features(
        s,
        e,
        imu_t_ns=imu_t_ns,
        gyro_radps=gyro_radps,
        accel_mps2=accel_mps2,
        wheels=wheels,
        speed_t_ns=speed_t_ns,
        speed_mps=speed_mps,
        imu_rate=model.imu_rate_hz,
        config=model.config,
    )
    if names != model.feature_names:
        raise InputError(
            f"terrain model was trained on {len(model.feature_names)} features for a {model.imu_rate_hz:.0f} Hz IMU; "
            f"this recording gives {len(names)} (another IMU rate: octave bands up to its Nyquist)"
        )
    proba = np.full((len(table), len(model.classes)), np.nan)
    have = np.isfinite(x).any(axis=1)
    if have.any():
        proba[have] = model.predict_proba(x[have])
    return dataclasses.replace(table, terrain_proba=proba, terrain_classes=model.classes)


def recording_speed(recording: Recording) -> tuple[IntArray | None, FloatArray | None]:
    """Speed from the recording's external odometry (finite differences of its positions), or (None, None)."""
    odo = recording.odometry()
    if odo is None or len(odo.t_ns) < 2:
        return None, None
    p = odo.world_from_body[:, :3, 3]
    dt = np.diff(odo.t_ns) * 1e-9
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.maximum(dt, 1e-9)
    return np.asarray(odo.t_ns[1:], np.int64), speed


def recording_signals(recording: Recording) -> dict[str, Any]:
    """The keyword arguments of :func:`window_features` / :func:`classify_patches` a recording gives: its IMU,
    its wheels0/ stream (folder recordings) and, without wheels, the speed of its external odometry."""
    imu = recording.imu()
    wheels = folder_wheels(recording) if isinstance(recording, FolderRecording) else None
    speed_t, speed = recording_speed(recording) if wheels is None else (None, None)
    return {
        "imu_t_ns": None if imu is None else imu.t_ns,
        "gyro_radps": None if imu is None else imu.gyro_radps,
        "accel_mps2": None if imu is None else imu.accel_mps2,
        "wheels": wheels,
        "speed_t_ns": speed_t,
        "speed_mps": speed,
    }


def classify_recording_patches(table: PatchTable, model: TerrainModel, recording: Recording) -> PatchTable:
    """:func:`classify_patches` with :func:`recording_signals`."""
    return classify_patches(table, model, **recording_signals(recording))
