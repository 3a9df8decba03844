"""Terrain change detection on real data: joins of two BorealTC runs of different classes, leave-runs-out.

The issue's bar (issue 20): joins of two runs of different classes, every ordered pair of classes, several pairs
of runs each, every join scored by a model that never saw either run: >= 90 % of the joins detected within 5 s,
<= 1 false alarm per 5 minutes; the MIXED run's label changes scored the same way.

Protocol (fixed before any score was looked at; nothing is chosen on the runs it is scored on):

- runs: every BorealTC run with both ``imu_NN.csv`` and ``pro_NN.csv`` (ASPHALT 7, FLOORING 8, ICE 12,
  SANDY_LOAM 14, SNOW 27);
- folds: within each class the runs in index order are dealt round robin into ``N_FOLDS`` = 5 folds, so every
  fold holds runs of every class and every run is in exactly one test fold;
- joins of a test fold: for every ordered pair of classes (A, B), ``PAIRS_PER_FOLD`` pairs of that fold's runs
  (the k-th A run with the k-th B run, cyclically), laid end to end with a continuous time base (B starts 10 ms
  after A's last sample; :func:`groundmap.io.borealtc.join_runs` for the IMU and wheel streams, the motor
  currents alongside); the true change is B's first stamp;
- windows: ``WINDOW_S`` = 1.7 s ending every ``HOP_S`` = 0.5 s on the joined stream (windows straddle the join as
  an online detector's would); each window's stamp is its end (causal); the features (:func:`window_features`)
  are computed on the joined stream;
- the classifier of a test fold is trained on the windows of the other folds' runs only (scikit-learn
  HistGradientBoosting, fixed hyper-parameters), and gives the posterior of every window of the fold's joins;
- detectors watch the posterior (windows where the vehicle stands still, mean wheel speed magnitude under
  ``MOVING_MPS``, carry no terrain evidence and are skipped): :class:`PosteriorCusum` (CUSUM on the log
  likelihood ratios) and :class:`Bocpd` (Adams & MacKay on the log posterior), and for reference the paper's
  combined CUSUM on the standardised features without any classifier;
- scoring: :func:`groundmap.eval.changes.score_changes` with a 5 s window over each join's whole stream; a
  join counts as detected when an alarm falls within 5 s after it; every other alarm is false. False alarms per
  5 minutes over the total duration of all joins.
- MIXED (wheel data only, per-row labels): a classifier on the wheel features alone trained on every labelled
  run (MIXED is never in training), the same detector; true changes where the label differs from the last
  labelled class (blank rows are unlabelled: alarms there are not scored).

Local features (until the terrain-clf branch's proprioceptive features join): per window, log band powers
(Welch, 64-sample segments) of each accelerometer axis (mean removed: gravity) and each gyro axis in octave bands
1-2-4-8-16-32-50 Hz (the rule: octaves up to Nyquist; not chosen by looking at any run), mean and spread of the
wheel speed, yaw rate from the wheel speeds, mean left / right motor current and its spread.

    .venv/bin/python benchmarks/bench_terrain_changes.py               # the whole evaluation (~ minutes)
    .venv/bin/python benchmarks/bench_terrain_changes.py --json out.json
    .venv/bin/python benchmarks/bench_terrain_changes.py --sim DIR --seeds 1 2 3 4 5 --durations 14 20

``--sim`` is the simulated bar instead: ``groundmap simulate DIR/dD_sS/rec --scenario grass-to-paved
--duration-s D --seed S`` (kept in DIR and reused), ``groundmap run``, ``groundmap eval``; every detector (all,
colour, thermal, NDVI, vibration) must flag the grass-to-paved change within 2 s, none before, no other alarm.
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.signal import welch
from sklearn.ensemble import HistGradientBoostingClassifier
from threadpoolctl import threadpool_limits

from groundmap.estimation.changepoint import (
    Bocpd,
    BocpdConfig,
    PosteriorCusum,
    PosteriorCusumConfig,
    run_detector,
)
from groundmap.estimation.cusum import CombinedCusum, CusumConfig
from groundmap.eval.changes import score_changes
from groundmap.io.borealtc import HUSKY_TRACK_M

ROOT = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "imu_terrain" / "borealtc"
CLASSES = ("ASPHALT", "FLOORING", "ICE", "SANDY_LOAM", "SNOW")
N_FOLDS = 5
PAIRS_PER_FOLD = 2
PAIRS = [PAIRS_PER_FOLD]  # --pairs sets it
WINDOW_S = 1.7
HOP_S = 0.5
IMU_HZ = 100.0
MOVING_MPS = 0.05
MAX_DELAY_S = 5.0
BANDS_HZ = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 50.0)
JOIN_GAP_NS = 10_000_000
FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Stream:
    """A run or a join: IMU (t, gyro (N, 3), accel (N, 3)), wheels (t, vl, vr, cl, cr), true change stamps."""

    name: str
    imu_t_ns: npt.NDArray[np.int64]
    imu: FloatArray  # (N, 6): gyro xyz rad/s, accel xyz m/s^2
    wheel_t_ns: npt.NDArray[np.int64]
    wheel: FloatArray  # (M, 4): vl, vr m/s, cl, cr A
    changes_ns: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    labels: tuple[tuple[int, int, int], ...] = ()  # (start_ns, end_ns, class index) spans

    @property
    def span_ns(self) -> tuple[int, int]:
        t0 = int(self.wheel_t_ns[0]) if self.imu_t_ns.size == 0 else int(min(self.imu_t_ns[0], self.wheel_t_ns[0]))
        t1 = int(self.wheel_t_ns[-1]) if self.imu_t_ns.size == 0 else int(max(self.imu_t_ns[-1], self.wheel_t_ns[-1]))
        return t0, t1


def _csv(path: Path) -> FloatArray:
    return np.asarray(np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2), dtype=np.float64)


def load_run(root: Path, terrain: str, index: int) -> Stream:
    imu = _csv(root / terrain / f"imu_{index:02d}.csv")
    pro = _csv(root / terrain / f"pro_{index:02d}.csv")
    c = CLASSES.index(terrain)
    t_imu = np.rint(imu[:, 0] * 1e9).astype(np.int64)
    t_w = np.rint(pro[:, 0] * 1e9).astype(np.int64)
    end = int(max(t_imu[-1], t_w[-1]))
    return Stream(f"{terrain[:2]}{index}", t_imu, imu[:, 1:7], t_w, pro[:, [3, 4, 1, 2]], labels=((0, end, c),))


def list_runs(root: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for cls in CLASSES:
        idx = sorted(int(p.stem[4:]) for p in (root / cls).glob("imu_*.csv"))
        out[cls] = [i for i in idx if (root / cls / f"pro_{i:02d}.csv").is_file()]
    return out


def join(a: Stream, b: Stream) -> Stream:
    """b after a on one clock: b's first stamp JOIN_GAP_NS after a's last."""
    off = a.span_ns[1] + JOIN_GAP_NS - b.span_ns[0]
    labels = a.labels + tuple((s + off, e + off, c) for s, e, c in b.labels)
    return Stream(
        f"{a.name}>{b.name}",
        np.concatenate([a.imu_t_ns, b.imu_t_ns + off]),
        np.concatenate([a.imu, b.imu]),
        np.concatenate([a.wheel_t_ns, b.wheel_t_ns + off]),
        np.concatenate([a.wheel, b.wheel]),
        np.array([b.span_ns[0] + off], dtype=np.int64),
        labels,
    )


def window_ends(s: Stream) -> npt.NDArray[np.int64]:
    t0, t1 = s.span_ns
    return np.arange(t0 + round(WINDOW_S * 1e9), t1 + 1, round(HOP_S * 1e9), dtype=np.int64)


def _window_means(t: npt.NDArray[np.int64], x: FloatArray, ends: npt.NDArray[np.int64]) -> tuple[FloatArray, ...]:
    """Per window [end - WINDOW_S, end): mean and standard deviation of each column of x, and the count."""
    lo = np.searchsorted(t, ends - round(WINDOW_S * 1e9), side="left")
    hi = np.searchsorted(t, ends, side="left")
    cs = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    cs2 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x * x, axis=0)])
    n = np.maximum(hi - lo, 1)[:, None].astype(np.float64)
    m = (cs[hi] - cs[lo]) / n
    v = np.maximum((cs2[hi] - cs2[lo]) / n - m * m, 0.0)
    return m, np.sqrt(v), (hi - lo).astype(np.float64)


WHEEL_FEATURES = ("speed", "speed_std", "abs_speed", "yaw_rate", "cur_l", "cur_r", "cur_l_std", "cur_r_std")


def wheel_features(s: Stream, ends: npt.NDArray[np.int64]) -> tuple[FloatArray, FloatArray]:
    """(W, 8) wheel features (WHEEL_FEATURES) and (W,) mean wheel speed magnitude of each window."""
    vl, vr, cl, cr = s.wheel.T
    cols = np.stack([(vl + vr) / 2, np.abs(vl) + np.abs(vr), (vr - vl) / HUSKY_TRACK_M, cl, cr], axis=1)
    m, sd, n = _window_means(s.wheel_t_ns, cols, ends)
    f = np.stack([m[:, 0], sd[:, 0], m[:, 1] / 2, m[:, 2], m[:, 3], m[:, 4], sd[:, 3], sd[:, 4]], axis=1)
    f[n < 2] = np.nan
    return f, m[:, 1] / 2


def imu_features(s: Stream, ends: npt.NDArray[np.int64]) -> FloatArray:
    """(W, 6 * 6) log band powers of the 6 IMU channels in the octave bands BANDS_HZ."""
    L = round(WINDOW_S * IMU_HZ)
    hi = np.searchsorted(s.imu_t_ns, ends, side="left")
    ok = hi >= L
    idx = np.clip(hi, L, None)[:, None] - L + np.arange(L)[None, :]
    seg = s.imu[idx]  # (W, L, 6)
    seg = seg - seg.mean(axis=1, keepdims=True)
    f, pxx = welch(seg, fs=IMU_HZ, nperseg=64, axis=1)  # (W, F, 6)
    bands = []
    for lo_hz, hi_hz in itertools.pairwise(BANDS_HZ):
        sel = (f >= lo_hz) & (f < hi_hz) if hi_hz < BANDS_HZ[-1] else (f >= lo_hz)
        bands.append(np.log(pxx[:, sel, :].mean(axis=1) + 1e-12))  # (W, 6)
    out = np.concatenate(bands, axis=1)
    # the window must be all in the stream: no missing samples (a stamp gap over 2 sample periods)
    span = s.imu_t_ns[np.clip(hi - 1, 0, None)] - s.imu_t_ns[np.clip(hi - L, 0, None)]
    ok &= span <= (L + 2) * 1e9 / IMU_HZ
    out[~ok] = np.nan
    return np.asarray(out, dtype=np.float64)


def features(s: Stream, with_imu: bool = True) -> tuple[npt.NDArray[np.int64], FloatArray, FloatArray, FloatArray]:
    """Window ends, (W, F) features, (W,) speed magnitude, (W,) true class (-1: unlabelled / mixed)."""
    ends = window_ends(s)
    wf, speed = wheel_features(s, ends)
    x = np.concatenate([imu_features(s, ends), wf], axis=1) if with_imu else wf
    y = np.full(ends.size, -1.0)
    start = ends - round(WINDOW_S * 1e9)
    for a, b, c in s.labels:
        y[(start >= a) & (ends <= b)] = c
    return ends, x, speed, y


def classifier() -> HistGradientBoostingClassifier:
    return HistGradientBoostingClassifier(max_iter=150, learning_rate=0.1, max_leaf_nodes=31, random_state=0)


def posterior(model: HistGradientBoostingClassifier, x: FloatArray) -> FloatArray:
    """(W, n_classes) posterior over CLASSES (classes missing from training: 0)."""
    p = np.zeros((x.shape[0], len(CLASSES)))
    ok = np.all(np.isfinite(x), axis=1)
    if np.any(ok):
        p[np.ix_(ok, model.classes_.astype(int))] = model.predict_proba(x[ok])
    p[~ok] = np.nan
    return p


# ------------------------------------------------------------------ detectors


Detector = Callable[[FloatArray, FloatArray], npt.NDArray[np.bool_]]


def cusum_detector(cfg: PosteriorCusumConfig) -> Detector:
    def run(p: FloatArray, x: FloatArray) -> npt.NDArray[np.bool_]:
        return run_detector(PosteriorCusum(p.shape[1], cfg), p)

    return run


def bocpd_detector(cfg: BocpdConfig) -> Detector:
    def run(p: FloatArray, x: FloatArray) -> npt.NDArray[np.bool_]:
        lp = np.log(np.maximum(p, 1e-3))
        return run_detector(Bocpd(p.shape[1], cfg), lp)

    return run


def feature_cusum_detector(cfg: CusumConfig, scale: tuple[FloatArray, FloatArray]) -> Detector:
    """The paper's combined CUSUM over the standardised features, no classifier (the unsupervised baseline)."""

    def run(p: FloatArray, x: FloatArray) -> npt.NDArray[np.bool_]:
        z = (x - scale[0]) / scale[1]
        det = CombinedCusum(z.shape[1], cfg)
        return np.array([det.update(row) for row in z], dtype=bool).reshape(z.shape[0])

    return run


@dataclass
class Tally:
    joins: int = 0
    detected: int = 0
    false_alarms: int = 0
    duration_s: float = 0.0
    delays: list[float] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)

    def add(self, name: str, alarm_ns: npt.NDArray[np.int64], truth_ns: npt.NDArray[np.int64], dur: float) -> None:
        sc = score_changes(alarm_ns, truth_ns, max_delay_s=MAX_DELAY_S, duration_s=dur)
        self.joins += truth_ns.size
        self.detected += sc.detected
        self.false_alarms += sc.false_alarms
        self.duration_s += dur
        self.delays += [float(d) for d in sc.delays_s if np.isfinite(d)]
        self.rows.append({"join": name, "delays_s": sc.to_dict()["delays_s"], "false_alarms": sc.false_alarms})

    def summary(self) -> dict[str, Any]:
        return {
            "joins": self.joins,
            "detected": self.detected,
            "detected_pct": 100.0 * self.detected / max(self.joins, 1),
            "false_alarms": self.false_alarms,
            "false_alarms_per_5min": self.false_alarms / (self.duration_s / 300.0) if self.duration_s else 0.0,
            "median_delay_s": float(np.median(self.delays)) if self.delays else None,
            "duration_min": self.duration_s / 60.0,
        }


def detect(det: Detector, ends: npt.NDArray[np.int64], p: FloatArray, x: FloatArray, speed: FloatArray) -> Any:
    """Alarm stamps of a detector over one stream; still windows are skipped (NaN)."""
    still = ~(speed >= MOVING_MPS)
    p, x = p.copy(), x.copy()
    p[still] = np.nan
    x[still] = np.nan
    return ends[det(p, x)]


def fold_of_runs(runs: dict[str, list[int]]) -> dict[tuple[str, int], int]:
    return {(c, i): k % N_FOLDS for c, idx in runs.items() for k, i in enumerate(idx)}


def fold_joins(streams: dict[tuple[str, int], Stream], folds: dict[tuple[str, int], int], f: int) -> list[Stream]:
    out = []
    for a in CLASSES:
        for b in CLASSES:
            if a == b:
                continue
            ra = [k for k in streams if k[0] == a and folds[k] == f]
            rb = [k for k in streams if k[0] == b and folds[k] == f]
            if not ra or not rb:
                continue
            for k in range(PAIRS[0]):
                out.append(join(streams[ra[k % len(ra)]], streams[rb[k % len(rb)]]))
    return out


def evaluate(
    root: Path, detectors: dict[str, Detector] | None = None, log: Callable[[str], None] = print, mixed: bool = True
) -> Any:
    t_start = time.process_time()
    runs = list_runs(root)
    streams = {(c, i): load_run(root, c, i) for c, idx in runs.items() for i in idx}
    folds = fold_of_runs(runs)
    per_run = {k: features(s) for k, s in streams.items()}
    log(
        f"{len(streams)} runs, {sum(len(v) for v in runs.values())} with IMU and wheels; "
        f"features in {time.process_time() - t_start:.1f} CPU-s"
    )
    tallies: dict[str, Tally] = {}
    accuracy: list[tuple[int, int]] = []
    for f in range(N_FOLDS):
        train = [k for k in streams if folds[k] != f]
        xs = np.concatenate([per_run[k][1] for k in train])
        ys = np.concatenate([per_run[k][3] for k in train])
        mv = np.concatenate([per_run[k][2] for k in train]) >= MOVING_MPS
        ok = mv & (ys >= 0) & np.all(np.isfinite(xs), axis=1)
        t0 = time.process_time()
        model = classifier().fit(xs[ok], ys[ok].astype(int))
        mu, sd = np.nanmean(xs[ok], axis=0), np.nanstd(xs[ok], axis=0) + 1e-9
        log(
            f"fold {f}: trained on {int(ok.sum())} windows of {len(train)} runs in {time.process_time() - t0:.1f} CPU-s"
        )
        for k in streams:
            if folds[k] == f:
                e, x, sp, y = per_run[k]
                m = (sp >= MOVING_MPS) & (y >= 0) & np.all(np.isfinite(x), axis=1)
                if m.any():
                    pred = np.argmax(posterior(model, x[m]), axis=1)
                    accuracy.append((int(np.sum(pred == y[m])), int(m.sum())))
        dets = detectors or default_detectors((mu, sd))
        for s in fold_joins(streams, folds, f):
            e, x, sp, _ = features(s)
            p = posterior(model, x)
            dur = (s.span_ns[1] - s.span_ns[0]) * 1e-9
            for name, det in dets.items():
                tallies.setdefault(name, Tally()).add(s.name, detect(det, e, p, x, sp), s.changes_ns, dur)
        for name, t in tallies.items():
            log(
                f"  after fold {f}: {name} {t.summary()}",
            )
    acc = sum(a for a, _ in accuracy) / max(sum(n for _, n in accuracy), 1)
    log(f"window accuracy (moving windows, leave-runs-out): {100 * acc:.1f} %")
    out = {name: t.summary() for name, t in tallies.items()}
    for name, sm in out.items():
        log(
            f"{name:28s} {sm['detected']}/{sm['joins']} joins ({sm['detected_pct']:.1f} %) within 5 s, "
            f"{sm['false_alarms']} false ({sm['false_alarms_per_5min']:.2f} per 5 min), median delay "
            f"{sm['median_delay_s']}, {sm['duration_min']:.0f} min"
        )
    mixed_res = evaluate_mixed(root, streams, dets_for_mixed(), log) if mixed else {}
    log(f"total {time.process_time() - t_start:.0f} CPU-s")
    return {"joins": out, "accuracy": acc, "mixed": mixed_res, "rows": {n: t.rows for n, t in tallies.items()}}


def default_detectors(scale: tuple[FloatArray, FloatArray]) -> dict[str, Detector]:
    return {
        "posterior-cusum": cusum_detector(PosteriorCusumConfig()),
        "posterior-bocpd": bocpd_detector(BocpdConfig()),
        "feature-cusum (no model)": feature_cusum_detector(
            CusumConfig(drift=0.5, threshold=8.0, reference=10, clip=5.0), scale
        ),
    }


def dets_for_mixed() -> dict[str, Detector]:
    return {"posterior-cusum": cusum_detector(PosteriorCusumConfig()), "posterior-bocpd": bocpd_detector(BocpdConfig())}


def load_mixed(root: Path) -> Stream:
    path = root / "MIXED" / "pro_00.csv"
    rows = [line.rstrip("\n").split(",") for line in path.open(encoding="utf-8").readlines()[1:]]
    t = np.rint(np.array([float(r[0]) for r in rows]) * 1e9).astype(np.int64)
    w = np.array([[float(r[3]), float(r[4]), float(r[1]), float(r[2])] for r in rows])
    lab = [r[5].strip() if len(r) > 5 else "" for r in rows]
    spans: list[tuple[int, int, int]] = []
    changes: list[int] = []
    last: int | None = None
    k = 0
    while k < len(lab):
        j = k
        while j + 1 < len(lab) and lab[j + 1] == lab[k]:
            j += 1
        if lab[k]:
            c = CLASSES.index(lab[k])
            spans.append((int(t[k]), int(t[j]), c))
            if last is not None and c != last:
                changes.append(int(t[k]))
            last = c
        k = j + 1
    return Stream("MIXED", np.zeros(0, np.int64), np.zeros((0, 6)), t, w, np.array(changes, np.int64), tuple(spans))


def evaluate_mixed(
    root: Path, streams: dict[tuple[str, int], Stream], dets: dict[str, Detector], log: Callable[[str], None]
) -> dict[str, Any]:
    """MIXED has wheel data only: a wheel-feature classifier trained on every labelled run (never on MIXED).

    Every pro_NN.csv counts here, also those without an IMU file."""
    xs, ys = [], []
    for c in CLASSES:
        for p in sorted((root / c).glob("pro_*.csv")):
            pro = _csv(p)
            t = np.rint(pro[:, 0] * 1e9).astype(np.int64)
            s = Stream(
                p.stem,
                np.zeros(0, np.int64),
                np.zeros((0, 6)),
                t,
                pro[:, [3, 4, 1, 2]],
                labels=((int(t[0]), int(t[-1]), CLASSES.index(c)),),
            )
            e, x, sp, y = features(s, with_imu=False)
            ok = (sp >= MOVING_MPS) & (y >= 0) & np.all(np.isfinite(x), axis=1)
            xs.append(x[ok])
            ys.append(y[ok])
    model = classifier().fit(np.concatenate(xs), np.concatenate(ys).astype(int))
    mixed = load_mixed(root)
    e, x, sp, y = features(mixed, with_imu=False)
    p = posterior(model, x)
    m = (sp >= MOVING_MPS) & (y >= 0) & np.all(np.isfinite(x), axis=1)
    acc = float(np.mean(np.argmax(p[m], axis=1) == y[m])) if m.any() else float("nan")
    # alarms inside unlabelled stretches are not scored (the ground there is not known)
    labelled = np.zeros(e.size, dtype=bool)
    for a, b, _ in mixed.labels:
        labelled |= (e >= a) & (e <= b + round(MAX_DELAY_S * 1e9))
    out: dict[str, Any] = {"window_accuracy": acc, "changes": int(mixed.changes_ns.size)}
    dur = sum((b - a) for a, b, _ in mixed.labels) * 1e-9
    for name, det in dets.items():
        alarms = detect(det, e, p, x, sp)
        alarms = alarms[labelled[np.searchsorted(e, alarms)]]
        sc = score_changes(alarms, mixed.changes_ns, max_delay_s=MAX_DELAY_S, duration_s=dur)
        out[name] = {
            "detected": sc.detected,
            "false_alarms": sc.false_alarms,
            "false_alarms_per_5min": sc.false_alarms_per_5min,
            "delays_s": sc.to_dict()["delays_s"],
        }
        log(
            f"MIXED {name}: {sc.detected}/{mixed.changes_ns.size} changes within 5 s, {sc.false_alarms} false "
            f"({sc.false_alarms_per_5min:.2f} per 5 min over {dur / 60:.1f} labelled min); window accuracy "
            f"{100 * acc:.1f} % (wheel features only)"
        )
    return out


SIM_DETECTORS = ("all", "colour", "thermal", "ndvi", "vibration")
SIM_MAX_DELAY_S = 2.0


def _cell(r: dict[str, Any]) -> str:
    delay = "missed" if r["delay_s"] is None else f"{r['delay_s']:.2f} s"
    return delay + ("" if r["false_alarms"] == 0 else f" +{r['false_alarms']} false ({r['early']} early)")


def simulated_bar(
    folder: Path, seeds: Sequence[int], durations: Sequence[float], run_args: Sequence[str] = ()
) -> list[dict[str, Any]]:
    """The simulated bar on every (seed, duration): one row per run with each detector's delay and false alarms."""
    exe = str(Path(sys.executable).parent / "groundmap")
    rows = []
    for d, seed in itertools.product(durations, seeds):
        base = folder / f"d{d:g}_s{seed}"
        rec, out = base / "rec", base / "out"
        if not (rec / "truth" / "changes.csv").is_file():
            subprocess.run(
                [
                    exe,
                    "simulate",
                    str(rec),
                    "--scenario",
                    "grass-to-paved",
                    "--duration-s",
                    f"{d:g}",
                    "--seed",
                    str(seed),
                ],
                check=True,
                capture_output=True,
            )
        subprocess.run([exe, "run", str(rec), "-o", str(out), *run_args], check=True, capture_output=True)
        subprocess.run([exe, "eval", str(out), "--truth", str(rec)], check=True, capture_output=True)
        ch = json.loads((out / "metrics.json").read_text())["changes"]
        row: dict[str, Any] = {"duration_s": d, "seed": seed, "ok": True}
        for name in SIM_DETECTORS:
            det = ch["detectors"][name]
            delay = det["delays_s"][0]
            good = delay is not None and delay <= SIM_MAX_DELAY_S and det["false_alarms"] == 0
            row[name] = {"delay_s": delay, "false_alarms": det["false_alarms"], "early": det["early_alarms"]}
            row["ok"] &= good
        rows.append(row)
        cells = ", ".join(f"{n} {_cell(row[n])}" for n in SIM_DETECTORS)
        print(f"{d:g} s seed {seed}: {'PASS' if row['ok'] else 'FAIL'}  {cells}", flush=True)
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=ROOT)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--sim", type=Path, default=None, help="folder of the simulated recordings and runs")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--durations", type=float, nargs="+", default=[14.0, 20.0])
    ap.add_argument("--pairs", type=int, default=PAIRS_PER_FOLD, help="run pairs per ordered class pair and fold")
    ap.add_argument("--quick", action="store_true", help="the posterior CUSUM only, no MIXED (a loaded machine)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="configuration override for the runs")
    args = ap.parse_args(argv)
    if args.sim is not None:
        rows = simulated_bar(args.sim, args.seeds, args.durations, [a for kv in args.sets for a in ("--set", kv)])
        print(f"{sum(r['ok'] for r in rows)}/{len(rows)} runs meet the simulated bar")
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1))
        return
    with threadpool_limits(1):  # the shared machine: OpenMP threads of the boosting oversubscribe its 2 cores
        PAIRS[0] = args.pairs
        quick = {"posterior-cusum": cusum_detector(PosteriorCusumConfig())} if args.quick else None
        res = evaluate(args.root, quick, mixed=not args.quick)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
