"""Vibration change detection on real data (BorealTC asphalt / sandy loam), cross-validated.

The issue's real-data bar: BorealTC runs joined end to end, run through the vibration feature and CUSUM
(speed from the wheel data): the join detected within 5 s, at most one false alarm per 5 minutes.

Protocol (nothing here is tuned on the runs it is scored on):

- the runs that drive forward (ASPHALT 0 1 3 4 5 6, SANDY_LOAM 0 1 5 6 8 9 12; the others turn on the spot) are
  split into two folds by alternating within each terrain: fold A = ASPHALT 0 3 5 + SANDY_LOAM 0 5 8 12,
  fold B = ASPHALT 1 4 6 + SANDY_LOAM 1 6 9;
- each variant of the watched vibration value (``VARIANTS``) is computed per run through
  :func:`groundmap.estimation.vibration_table` (the code ``groundmap vibration`` runs), AHRS attitude, Husky
  footprint, wheel odometry, ``imu-complete`` emission, samples slower than 0.05 m/s left out;
- on the training fold: the speed exponent ``b`` (least squares of the watched log value on log speed, one
  intercept per terrain) and the within-terrain spread ``s`` of the residual; then the CUSUM parameters from
  ``GRID`` that detect the most training joins with at most one false alarm per 5 minutes over the training
  sequences (fewest false alarms, then shortest mean delay, break ties; when none stays under one per 5 minutes,
  the fewest false alarms);
- scored on the other fold, then the folds swap. Sequences of a fold: every (asphalt, sandy loam) pair in both
  orders, and all its asphalt runs then all its sandy-loam runs, and the reverse (runs in index order). A join
  counts as detected when the vibration test alarms within 5 s after it; every other alarm is false (also those
  at joins of two runs of one terrain), over the sequence's whole duration.

The sequences are joined at the patch level (each run's patches computed on its own, as
``groundmap import-borealtc`` + ``groundmap vibration`` would compute them on the joined recording up to the
attitude filter's state at a join), and the CUSUM is the vibration group's test (one feature: exactly
:class:`groundmap.estimation.Cusum`).

    .venv/bin/python benchmarks/bench_estimation_borealtc.py                 # all variants, both folds
    .venv/bin/python benchmarks/bench_estimation_borealtc.py --variant ratio-2f --joins
    .venv/bin/python benchmarks/bench_estimation_borealtc.py --spectra       # band RMS of every forward run
    .venv/bin/python benchmarks/bench_estimation_borealtc.py --quick         # the vendored excerpt (smoke test)
"""

from __future__ import annotations

import argparse
import itertools
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from groundmap.estimation import (
    Cusum,
    CusumConfig,
    EmitRule,
    PatchConfig,
    VibrationDetection,
    vibration_table,
)
from groundmap.eval.changes import score_changes
from groundmap.fusion.imu import vertical_dynamic_acceleration
from groundmap.io.borealtc import HUSKY_LENGTH_M, HUSKY_TRACK_M, HUSKY_WIDTH_M, read_borealtc_run
from groundmap.odometry.wheel import wheel_odometry

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "imu_terrain" / "borealtc"
EXCERPT = ROOT / "tests" / "data" / "borealtc"
FORWARD = {"ASPHALT": (0, 1, 3, 4, 5, 6), "SANDY_LOAM": (0, 1, 5, 6, 8, 9, 12)}
MAX_DELAY_S = 5.0
GAP_NS = 10_000_000  # as groundmap.io.borealtc.join_runs

Run = tuple[str, int]


@dataclass(frozen=True)
class Variant:
    """A watched vibration value: ``watch`` (its speed exponent and sigma floor are learnt) and patch length."""

    watch: VibrationDetection
    frames_per_patch: int = 4
    cli: str = ""  # the groundmap vibration options that select it (b, s and the CUSUM are appended)


VARIANTS: dict[str, Variant] = {
    "paper": Variant(VibrationDetection(), 4, ""),
    "paper-2f": Variant(VibrationDetection(), 2, "--frames-per-patch 2"),
    "band": Variant(VibrationDetection(low_hz=1.0, high_hz=5.0, log=True), 4, "--band-low 1 --band-high 5 --log"),
    "band-2f": Variant(
        VibrationDetection(low_hz=1.0, high_hz=5.0, log=True),
        2,
        "--frames-per-patch 2 --band-low 1 --band-high 5 --log",
    ),
    "ratio": Variant(
        VibrationDetection(low_hz=1.0, high_hz=5.0, ratio_low_hz=20.0, log=True),
        4,
        "--band-low 1 --band-high 5 --ratio-low 20 --log",
    ),
    "ratio-2f": Variant(
        VibrationDetection(low_hz=1.0, high_hz=5.0, ratio_low_hz=20.0, log=True),
        2,
        "--frames-per-patch 2 --band-low 1 --band-high 5 --ratio-low 20 --log",
    ),
    "ratio-2f-steady": Variant(
        VibrationDetection(low_hz=1.0, high_hz=5.0, ratio_low_hz=20.0, log=True, forward_only=True, max_accel_mps2=0.3),
        2,
        "--frames-per-patch 2 --band-low 1 --band-high 5 --ratio-low 20 --log --forward-only --max-accel 0.3",
    ),
}
#: CUSUM parameters searched on the training fold: drift k, threshold h, reference, adapt, sigma floor (x s).
GRID = {"k": (0.5, 1.0, 1.5), "h": (3.0, 5.0, 8.0, 12.0), "ref": (10, 20), "adapt": (False, True), "floor": (0.0, 1.0)}


@dataclass(frozen=True)
class RunPatches:
    value: npt.NDArray[np.float64]  # (P,) watched value before speed normalisation (log for log variants)
    speed_mps: npt.NDArray[np.float64]  # (P,)
    emitted_ns: npt.NDArray[np.int64]  # (P,) from the run start
    duration_ns: int


def run_patches(root: Path, run: Run, variant: Variant) -> RunPatches:
    r = read_borealtc_run(root, run[0], run[1])
    az = vertical_dynamic_acceleration(r.imu.t_ns, r.imu.accel_mps2, gyro_radps=r.imu.gyro_radps)
    traj = wheel_odometry(r.wheel_t_ns, r.speed_left_mps, r.speed_right_mps, track_m=HUSKY_TRACK_M)
    pcfg = PatchConfig(
        frames_per_patch=variant.frames_per_patch,
        footprint_length_m=HUSKY_LENGTH_M,
        footprint_width_m=HUSKY_WIDTH_M,
        min_speed_mps=0.05,
        emit=EmitRule.IMU_COMPLETE,
    )
    t = vibration_table(r.imu.t_ns, az, traj, config=pcfg, detection=variant.watch)
    value = t.features[:, -1] if t.vibration_detection is None else t.vibration_detection
    speed = t.speed_mps if t.speed_mps is not None else np.full(len(t), np.nan)
    return RunPatches(np.asarray(value, dtype=np.float64), speed, t.emitted_ns, r.duration_ns)


def fit_speed(patches: dict[Run, RunPatches], runs: Sequence[Run], log: bool) -> tuple[float, float, float]:
    """(b, s, d): slope of the watched value on log speed with one intercept per terrain, the residual spread,
    and the separation (sandy-loam intercept - asphalt intercept) / s."""
    ys, xs, gs = [], [], []
    for run in runs:
        p = patches[run]
        ok = np.isfinite(p.value) & np.isfinite(p.speed_mps) & (p.speed_mps > 0)
        ys.append(p.value[ok])
        xs.append(np.log(p.speed_mps[ok]))
        gs.append(np.full(int(ok.sum()), run[0] == "SANDY_LOAM"))
    y, x, g = np.concatenate(ys), np.concatenate(xs), np.concatenate(gs)
    if not log:  # the paper's RMS is not speed-normalised: only the within-terrain spread
        res = y - np.where(g, np.mean(y[g]), np.mean(y[~g]))
        sd = float(np.std(res))
        return 0.0, sd, float((np.mean(y[g]) - np.mean(y[~g])) / sd)
    m = np.stack([~g, g, x], axis=1).astype(np.float64)
    coef, *_ = np.linalg.lstsq(m, y, rcond=None)
    sd = float(np.std(y - m @ coef))
    return float(coef[2]), sd, float((coef[1] - coef[0]) / sd)


@dataclass(frozen=True)
class SequenceScore:
    runs: tuple[Run, ...]
    delays_s: list[float | None]
    false_alarms: int
    duration_s: float
    false_alarm_s: list[tuple[str, float]]  # (run, seconds from that run's start)


def score_sequence(
    patches: dict[Run, RunPatches], runs: Sequence[Run], b: float, cusum: dict[str, Any], floor: float
) -> SequenceScore:
    test = Cusum(
        1,
        CusumConfig(
            drift=cusum["k"],
            threshold=cusum["h"],
            reference=cusum["ref"],
            adapt=cusum["adapt"],
            min_sigma=max(floor, 1e-12),
        ),
    )
    off, alarms, where, truth = 0, [], [], []
    for i, run in enumerate(runs):
        p = patches[run]
        if i and runs[i - 1][0] != run[0]:
            truth.append(off)
        x = p.value - b * np.log(p.speed_mps) if b else p.value
        for j in range(x.size):
            if test.update(x[j])[0]:
                alarms.append(off + int(p.emitted_ns[j]))
                where.append((f"{run[0]}/{run[1]}", float(p.emitted_ns[j] * 1e-9)))
        off += p.duration_ns + GAP_NS
    score = score_changes(
        np.array(alarms, dtype=np.int64),
        np.array(truth, dtype=np.int64),
        max_delay_s=MAX_DELAY_S,
        duration_s=(off - GAP_NS) * 1e-9,
    )
    false = {int(t) for t in score.false_alarm_ns}
    return SequenceScore(
        tuple(runs),
        [None if not np.isfinite(d) else float(d) for d in score.delays_s],
        score.false_alarms,
        score.duration_s,
        [w for a, w in zip(alarms, where, strict=True) if a in false],
    )


def fold_sequences(fold: Sequence[Run]) -> list[list[Run]]:
    asphalt = [r for r in fold if r[0] == "ASPHALT"]
    sand = [r for r in fold if r[0] == "SANDY_LOAM"]
    out: list[list[Run]] = []
    for a, s in itertools.product(asphalt, sand):
        out += [[a, s], [s, a]]
    if len(asphalt) > 1 or len(sand) > 1:
        out += [asphalt + sand, sand + asphalt]
    return out


def totals(scores: Sequence[SequenceScore]) -> dict[str, Any]:
    delays = [d for s in scores for d in s.delays_s]
    found = [d for d in delays if d is not None]
    fa, dur = sum(s.false_alarms for s in scores), sum(s.duration_s for s in scores)
    return {
        "joins": len(delays),
        "detected": len(found),
        "false_alarms": fa,
        "duration_s": dur,
        "false_alarms_per_5min": fa / (dur / 300.0) if dur else float("nan"),
        "mean_delay_s": float(np.mean(found)) if found else None,
    }


def choose_cusum(
    patches: dict[Run, RunPatches], train: Sequence[Run], b: float, s: float, grid: dict[str, Sequence[Any]]
) -> tuple[dict[str, Any], dict[str, Any]]:
    seqs = fold_sequences(train)
    best: tuple[tuple[float, ...], dict[str, Any], dict[str, Any]] | None = None
    for k, h, ref, adapt, floor in itertools.product(grid["k"], grid["h"], grid["ref"], grid["adapt"], grid["floor"]):
        cfg = {"k": k, "h": h, "ref": ref, "adapt": adapt, "floor": floor}
        tot = totals([score_sequence(patches, q, b, cfg, floor * s) for q in seqs])
        far = tot["false_alarms_per_5min"]
        key = (0.0, -tot["detected"], far, tot["mean_delay_s"] or 99.0) if far <= 1.0 else (1.0, far, 0.0, 0.0)
        if best is None or key < best[0]:
            best = (key, cfg, tot)
    assert best is not None
    return best[1], best[2]


def evaluate(
    root: Path, folds: dict[str, list[Run]], names: Sequence[str], grid: dict[str, Sequence[Any]], show_joins: bool
) -> dict[str, Any]:
    runs = sorted({r for f in folds.values() for r in f})
    out: dict[str, Any] = {}
    for name in names:
        variant = VARIANTS[name]
        patches = {r: run_patches(root, r, variant) for r in runs}
        res: dict[str, Any] = {}
        for train_name, train in folds.items():
            test_name = next((n for n in folds if n != train_name), train_name)
            test = folds[test_name]
            b, s, sep = fit_speed(patches, train, variant.watch.log)
            cfg, train_tot = choose_cusum(patches, train, b, s, grid)
            scores = [score_sequence(patches, q, b, cfg, cfg["floor"] * s) for q in fold_sequences(test)]
            tot = totals(scores)
            opts = f"{variant.cli} --speed-exponent {b:.3f}" if variant.watch.log else variant.cli
            opts += f" --min-sigma {cfg['floor'] * s:.3f}" if cfg["floor"] else ""
            opts += f" --drift {cfg['k']} --threshold {cfg['h']} --reference {cfg['ref']}"
            opts += " --adapt" if cfg["adapt"] else ""
            res[f"train {train_name} -> test {test_name}"] = {
                "speed_exponent": b,
                "spread": s,
                "separation": sep,
                "cusum": cfg,
                "train": train_tot,
                "test": tot,
                "cli": opts.strip(),
                "sequences": [
                    {
                        "runs": "->".join(f"{t[0]}/{t[1]}" for t in q.runs),
                        "delays_s": q.delays_s,
                        "false_alarms": q.false_alarms,
                        "duration_s": q.duration_s,
                        "false_alarm_at": q.false_alarm_s,
                    }
                    for q in scores
                ],
            }
            print(
                f"{name:16s} train {train_name}: b {b:+.2f} s {s:.2f} sep {sep:.2f} k {cfg['k']} h {cfg['h']} "
                f"ref {cfg['ref']} "
                f"adapt {cfg['adapt']} floor {cfg['floor']} | train {train_tot['detected']}/{train_tot['joins']} "
                f"FA/5min {train_tot['false_alarms_per_5min']:.2f} | test {test_name} {tot['detected']}/"
                f"{tot['joins']} FA {tot['false_alarms']} FA/5min {tot['false_alarms_per_5min']:.2f}",
                flush=True,
            )
            if show_joins:
                for q in scores:
                    d = ", ".join("missed" if x is None else f"{x:.2f} s" for x in q.delays_s)
                    print(
                        f"    {'->'.join(f'{t[0][0]}{t[1]}' for t in q.runs):28s} {q.duration_s:6.0f} s  join "
                        f"{d:16s} FA {q.false_alarms}  {q.false_alarm_s}"
                    )
        out[name] = res
    return out


def spectra(root: Path) -> dict[str, list[float]]:
    """Per forward run: median speed and the RMS of the vertical dynamic acceleration in bands (Welch, 2.56 s
    segments, samples taken at 0.1 m/s or faster), m/s^2."""
    from scipy.signal import welch

    out: dict[str, list[float]] = {}
    print("run            v m/s  " + "  ".join(f"{lo:>2.0f}-{hi:<2.0f} Hz" for lo, hi in BANDS_HZ))
    for terrain, ids in FORWARD.items():
        for i in ids:
            r = read_borealtc_run(root, terrain, i)
            az = vertical_dynamic_acceleration(r.imu.t_ns, r.imu.accel_mps2, gyro_radps=r.imu.gyro_radps)
            v = np.interp(r.imu.t_ns, r.wheel_t_ns, 0.5 * (r.speed_left_mps + r.speed_right_mps))
            f, psd = welch(az[v > 0.1], fs=100.0, nperseg=256)
            df = float(f[1] - f[0])
            row = [float(np.median(v[v > 0.1]))] + [
                float(np.sqrt(np.sum(psd[(f >= lo) & (f < hi)]) * df)) for lo, hi in BANDS_HZ
            ]
            out[f"{terrain}/{i}"] = row
            print(f"{terrain + '/' + str(i):14s} {row[0]:5.2f}  " + "  ".join(f"{x:8.3f}" for x in row[1:]))
    return out


BANDS_HZ = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 50.0))


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA, help="BorealTC folder with ASPHALT/ and SANDY_LOAM/")
    ap.add_argument("--variant", action="append", choices=sorted(VARIANTS), help="(repeat) default: all")
    ap.add_argument("--joins", action="store_true", help="print every scored sequence")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--spectra", action="store_true", help="only print the band RMS of every forward run")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="the vendored excerpt (ASPHALT 3, SANDY_LOAM 8), one "
        "variant, a small grid; train = test (a smoke run, not an evaluation)",
    )
    args = ap.parse_args(argv)
    if args.spectra:
        return spectra(args.data)
    if args.quick:
        folds = {"excerpt": [("ASPHALT", 3), ("SANDY_LOAM", 8)]}
        grid = {"k": (0.5,), "h": (5.0,), "ref": (10,), "adapt": (False,), "floor": (0.0, 1.0)}
        res = evaluate(EXCERPT, folds, args.variant or ["band"], grid, args.joins)
    else:
        fwd = [(t, i) for t, ids in FORWARD.items() for i in ids]
        fold_a = [r for t in FORWARD for r in [x for x in fwd if x[0] == t][0::2]]
        fold_b = [r for r in fwd if r not in fold_a]
        res = evaluate(args.data, {"A": fold_a, "B": fold_b}, args.variant or list(VARIANTS), GRID, args.joins)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
