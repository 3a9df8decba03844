"""Terrain classification on BorealTC, leave-runs-out (issue 20; docs/estimation.md "Terrain classification").

    .venv/bin/python benchmarks/bench_terrain.py [--root ../shared/data/imu_terrain/borealtc] [--json out.json]
    .venv/bin/python benchmarks/bench_terrain.py --runs-per-class 3      # a small, quick subset (the CI test)

Per run of the five classes (a run = ``imu_NN.csv`` + ``pro_NN.csv``): fixed windows of 1.7 s every 0.85 s over
the span both files cover, the features of :func:`groundmap.estimation.terrain.window_features` (fixed rule, not
tuned). Then:

1. Leave-runs-out cross-validation: ``StratifiedGroupKFold`` (5 folds, grouped by run, shuffled with seed 0):
   every run is tested once, by a model fitted without any of its windows. The classifier's hyper-parameters are
   the fixed :data:`DEFAULT_HGB_PARAMS` (not tuned on any fold). Accuracy and macro F1 over all windows,
   per-class precision/recall, the confusion matrix, permutation importance (accuracy drop on each test fold,
   3 repeats, averaged over the folds).
2. Training on the whole set: CPU seconds (one thread: OMP_NUM_THREADS=1, set before scikit-learn loads).
3. Inference on one core: features + predict_proba, CPU ms per window in one batch (a run's windows at once) and
   for one window at a time (the latency of a single call).
4. The published protocol (for comparison with the published figures only): every run cut into 5 s blocks,
   blocks shuffled into stratified folds (norlab-ulaval/BorealTC ``utils/preprocessing.partition_data``), so a
   run's other blocks are in training; same features and classifier.
5. MIXED (wheel data only, a label per row): a model on the wheel/motor columns only, trained on all five classes'
   runs, scored on MIXED's labelled windows (a run it never saw).

Also, for reference (not the bar): the leave-runs-out accuracy of the wheel-only and the IMU-only columns.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before numpy/scikit-learn start their thread pools

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from groundmap.estimation.terrain import (
    TRUSTED_TYPES,
    WHEEL_FEATURES,
    CrossValidation,
    TerrainFeatureConfig,
    cross_validate_by_run,
    fixed_windows,
    load_model,
    report_lines,
    train,
    window_features,
)
from groundmap.io.borealtc import BOREALTC_CLASSES, list_runs, read_borealtc_mixed, read_borealtc_run

#: The published BorealTC protocol's block (norlab-ulaval/BorealTC main.py ``PART_WINDOW = 5`` seconds).
PARTITION_NS = 5_000_000_000

DEFAULT_ROOT = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "imu_terrain" / "borealtc"


@dataclass
class DataSet:
    x: npt.NDArray[np.float64]
    y: npt.NDArray[np.str_]
    groups: npt.NDArray[np.str_]
    partition: npt.NDArray[np.int64]  # index of the window's 5 s block of its run (the published protocol's unit)
    names: tuple[str, ...]
    feature_cpu_s: float
    duration_s: float
    n_runs: int


def load(root: Path, runs_per_class: int | None, config: TerrainFeatureConfig) -> DataSet:
    xs, ys, gs, parts = [], [], [], []
    names: tuple[str, ...] = ()
    cpu = 0.0
    dur = 0.0
    n_runs = 0
    for cls in BOREALTC_CLASSES:
        if not (root / cls).is_dir():  # a partial copy (the vendored test excerpt has two classes)
            continue
        idx = list_runs(root, cls)
        if runs_per_class is not None:
            idx = idx[:runs_per_class]
        for i in idx:
            run = read_borealtc_run(root, cls, i)
            t0 = time.process_time()
            start_ns = max(int(run.imu.t_ns[0]), int(run.wheel_t_ns[0]))
            s, e = fixed_windows(start_ns, min(int(run.imu.t_ns[-1]), int(run.wheel_t_ns[-1])), config)
            x, names = window_features(
                s,
                e,
                imu_t_ns=run.imu.t_ns,
                gyro_radps=run.imu.gyro_radps,
                accel_mps2=run.imu.accel_mps2,
                wheels=run.wheels,
                config=config,
            )
            cpu += time.process_time() - t0
            dur += run.duration_ns * 1e-9
            xs.append(x)
            ys += [cls] * s.size
            gs += [f"{cls}/{i}"] * s.size
            # A window belongs to the block holding its start; one that reaches into the next block is marked -1
            # (the published protocol cuts windows inside blocks only).
            first = (s - start_ns) // PARTITION_NS
            last = (e - 1 - start_ns) // PARTITION_NS
            parts.append(np.where(first == last, first, -1))
            n_runs += 1
    return DataSet(np.concatenate(xs), np.asarray(ys), np.asarray(gs), np.concatenate(parts), names, cpu, dur, n_runs)


def columns(names: tuple[str, ...], kind: str) -> npt.NDArray[np.bool_]:
    wheel = np.array([n in WHEEL_FEATURES or n == "log10_speed" for n in names])
    return {"all": np.ones(len(names), bool), "wheels": wheel, "imu": ~wheel}[kind]


def inference_ms(ds: DataSet, root: Path, config: TerrainFeatureConfig, model_path: Path) -> dict[str, float]:
    """CPU ms per window on one core: features + predict_proba, in a batch (one run) and one window at a time."""
    model = load_model(model_path)
    cls = next(c for c in BOREALTC_CLASSES if (root / c).is_dir())
    run = read_borealtc_run(root, cls, list_runs(root, cls)[0])
    s, e = fixed_windows(int(run.imu.t_ns[0]), int(min(run.imu.t_ns[-1], run.wheel_t_ns[-1])), config)
    kw = {"imu_t_ns": run.imu.t_ns, "gyro_radps": run.imu.gyro_radps, "accel_mps2": run.imu.accel_mps2}
    reps = 5
    t0 = time.process_time()
    for _ in range(reps):
        x, _ = window_features(s, e, wheels=run.wheels, config=config, **kw)
        model.predict_proba(x)
    batch = (time.process_time() - t0) / reps / s.size * 1e3
    n_single = min(40, s.size)
    # One window at a time, each with only the samples it covers (what an online classifier sees).
    t0 = time.process_time()
    for k in range(n_single):
        lo, hi = np.searchsorted(run.imu.t_ns, [s[k], e[k]])
        xk, _ = window_features(
            s[k : k + 1],
            e[k : k + 1],
            imu_t_ns=run.imu.t_ns[lo:hi],
            gyro_radps=run.imu.gyro_radps[lo:hi],
            accel_mps2=run.imu.accel_mps2[lo:hi],
            wheels=run.wheels,
            config=config,
        )
        model.predict_proba(xk)
    single = (time.process_time() - t0) / n_single * 1e3
    t0 = time.process_time()
    for k in range(n_single):
        model.predict_proba(x[k : k + 1])
    single_predict = (time.process_time() - t0) / n_single * 1e3
    return {"batch_ms_per_window": batch, "single_ms_per_window": single, "single_predict_ms": single_predict}


def mixed_score(
    ds: DataSet, root: Path, config: TerrainFeatureConfig, params: dict[str, int] | None = None
) -> dict[str, object] | None:
    """Wheel-only model trained on the five classes' runs, scored on MIXED's labelled windows."""
    if not (root / "MIXED" / "pro_00.csv").is_file():
        return None
    m = columns(ds.names, "wheels")
    model = train(ds.x[:, m], ds.y, [n for n, k in zip(ds.names, m, strict=True) if k], config=config, params=params)
    mixed = read_borealtc_mixed(root)
    s_list, e_list, ys = [], [], []
    for lab, s0, e0 in mixed.segments():
        s, e = fixed_windows(s0, e0, config)
        s_list.append(s)
        e_list.append(e)
        ys += [lab] * s.size
    s, e = np.concatenate(s_list), np.concatenate(e_list)
    x, _ = window_features(s, e, wheels=mixed.wheels, config=config)
    pred, _ = model.predict(x[:, m])
    y = np.asarray(ys)
    classes = sorted(set(ys))
    return {
        "windows": int(y.size),
        "accuracy": float(np.mean(pred == y)),
        "recall": {c: float(np.mean(pred[y == c] == c)) for c in classes},
        "support": {c: int(np.sum(y == c)) for c in classes},
    }


def smoothed_accuracy(cv: CrossValidation, groups: npt.NDArray[np.str_], k: int) -> float:
    """Accuracy when each window's posterior is the mean of its run's last ``k`` windows' (causal; the windows
    are in time order within a run). Not the bar (that is one 1.7 s window): what an online map would use."""
    p = np.empty_like(cv.proba)
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        c = np.cumsum(cv.proba[idx], axis=0)
        lag = np.vstack([np.zeros((k, c.shape[1])), c[:-k]]) if idx.size > k else np.zeros_like(c)
        n = np.minimum(np.arange(1, idx.size + 1), k)[:, None]
        p[idx] = (c - lag[: idx.size]) / n
    pred = np.asarray(cv.classes)[np.argmax(p, axis=1)]
    return float(np.mean(pred == cv.y_true))


def published_protocol(ds: DataSet, folds: int, params: dict[str, int] | None = None) -> dict[str, float]:
    """The protocol of the published BorealTC figures (93.96 % CNN): every run cut into 5 s blocks, the blocks
    shuffled into stratified folds, so a test block's neighbours in time, of the same run, are in training.
    Here: the same features and classifier, the windows lying inside one block, grouped by block. For comparison
    with the published figure only; leave-runs-out (above) is what a new field asks of a model."""
    keep = ds.partition >= 0
    blocks = np.char.add(np.char.add(ds.groups[keep], "#"), ds.partition[keep].astype(str))
    cv = cross_validate_by_run(ds.x[keep], ds.y[keep], blocks, n_splits=folds, permutation_repeats=0, params=params)
    print(
        f"published protocol (5 s blocks of every run in shuffled stratified folds; a run's other blocks are in "
        f"training): {int(keep.sum())} windows in {len(set(blocks.tolist()))} blocks, accuracy "
        f"{100 * cv.accuracy:.2f} %, macro F1 {cv.macro_f1:.3f}; recall "
        + ", ".join(f"{c} {r:.3f}" for c, r in zip(cv.classes, cv.recall, strict=True))
    )
    return {"accuracy": cv.accuracy, "macro_f1": cv.macro_f1, "windows": int(keep.sum())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="BorealTC data folder (ASPHALT/, ...).")
    ap.add_argument("--runs-per-class", type=int, default=None, help="Only the first N runs of each class.")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3, help="Permutation-importance repeats per fold.")
    ap.add_argument("--no-ablation", action="store_true", help="Skip the wheel-only / IMU-only CV.")
    ap.add_argument(
        "--no-published",
        action="store_true",
        help="Skip the published protocol's CV (5 s blocks of every run in shuffled stratified folds).",
    )
    ap.add_argument(
        "--max-iter",
        type=int,
        default=None,
        help="Boosting iterations of every fit instead of the fixed parameters' (a smoke run, as in CI; its "
        "accuracies are not the model's).",
    )
    ap.add_argument("--json", type=Path, default=None, help="Write the figures here.")
    args = ap.parse_args(argv)
    params = None if args.max_iter is None else {"max_iter": args.max_iter}
    cfg = TerrainFeatureConfig()
    ds = load(args.root, args.runs_per_class, cfg)
    print(
        f"BorealTC {args.root}: {ds.n_runs} runs, {ds.duration_s / 60:.1f} min, {ds.y.size} windows of "
        f"{cfg.window_s:g} s every {cfg.hop_s:g} s, {len(ds.names)} features; features {ds.feature_cpu_s:.2f} CPU-s"
        + ("" if params is None else f"; SMOKE RUN, {args.max_iter} boosting iterations: not the model's figures")
    )
    t0 = time.process_time()
    cv = cross_validate_by_run(
        ds.x, ds.y, ds.groups, n_splits=args.folds, permutation_repeats=args.repeats, params=params
    )
    cv_cpu = time.process_time() - t0
    for line in report_lines(cv, ds.names):
        print(line)
    smooth = {k: smoothed_accuracy(cv, ds.groups, k) for k in (3, 5)}
    print(
        "posterior averaged over a run's last k windows (causal; not the bar): "
        + ", ".join(f"k={k} ({cfg.window_s + (k - 1) * cfg.hop_s:.2f} s) {100 * a:.2f} %" for k, a in smooth.items())
    )
    out: dict[str, object] = {
        "smoothed_accuracy": {str(k): a for k, a in smooth.items()},
        "runs": ds.n_runs,
        "max_iter": args.max_iter,
        "windows": int(ds.y.size),
        "features": len(ds.names),
        "feature_cpu_s": ds.feature_cpu_s,
        "cv": cv.to_dict(ds.names),
        "cv_cpu_s": cv_cpu,
    }
    t0 = time.process_time()
    model = train(ds.x, ds.y, ds.names, config=cfg, params=params)
    train_cpu = time.process_time() - t0
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"bench_terrain_{os.getpid()}.skops"
    model.save(tmp)
    size = tmp.stat().st_size
    inf = inference_ms(ds, args.root, cfg, tmp)
    tmp.unlink()
    print(
        f"\ntraining on all {ds.y.size} windows: {train_cpu:.1f} CPU-s (one thread); model file {size / 1e6:.2f} MB"
        f" ({len(TRUSTED_TYPES)} trusted types)"
    )
    print(
        f"inference on one core: {inf['batch_ms_per_window']:.3f} ms per window in a batch, "
        f"{inf['single_ms_per_window']:.3f} ms one window at a time (predict_proba alone "
        f"{inf['single_predict_ms']:.3f} ms)"
    )
    out |= {"train_cpu_s": train_cpu, "model_bytes": size, **inf}
    if not args.no_ablation:
        for kind in ("wheels", "imu"):
            m = columns(ds.names, kind)
            part: CrossValidation = cross_validate_by_run(
                ds.x[:, m], ds.y, ds.groups, n_splits=args.folds, permutation_repeats=0, params=params
            )
            print(f"{kind}-only columns ({int(m.sum())}): accuracy {100 * part.accuracy:.2f} %, F1 {part.macro_f1:.3f}")
            out[f"cv_{kind}_only"] = {"accuracy": part.accuracy, "macro_f1": part.macro_f1}
    if not args.no_published:
        out["cv_published_protocol"] = published_protocol(ds, args.folds, params)
    mixed = mixed_score(ds, args.root, cfg, params)
    if mixed is not None:
        print(f"MIXED (wheel-only model trained on the five classes): {mixed}")
        out["mixed"] = mixed
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
