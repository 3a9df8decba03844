"""Terrain classifier (issue 20): the feature rule, Welch equivalence, leave-runs-out CV, the model file, wheels0,
the CLI and the benchmark on small input."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.signal
import skops.io as sio
from threadpoolctl import threadpool_limits

from groundmap.cli.main import main
from groundmap.errors import InputError, RecordingError
from groundmap.estimation.terrain import (
    MODEL_FORMAT,
    TerrainFeatureConfig,
    bin_edges,
    binned,
    cross_validate_by_run,
    feature_names,
    fixed_windows,
    imu_band_powers,
    load_model,
    octave_bands,
    train,
    welch_nperseg,
    window_features,
)
from groundmap.io.folder import WheelSeries, read_wheels, write_wheels


class Untrusted:
    """A type no model file may hold."""


ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "borealtc"
SHARED = ROOT.parent / "shared" / "data" / "imu_terrain" / "borealtc"


def test_octave_bands_and_segment_length_follow_the_documented_rule() -> None:
    assert octave_bands(100.0) == [(1, 2), (2, 4), (4, 8), (8, 16), (16, 32), (32, 50)]
    assert octave_bands(128.0)[-1] == (32, 64)
    assert welch_nperseg(100.0, 1.7) == 64 and welch_nperseg(128.0, 1.7) == 64 and welch_nperseg(400.0, 1.7) == 256


def test_band_powers_are_welch_on_the_window() -> None:
    rng = np.random.default_rng(3)
    fs, n = 100.0, 1000
    t = (np.arange(n) * 1e9 / fs).astype(np.int64)
    gyro, accel = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) + np.array([0, 0, 9.81])
    # A window starting on a segment boundary (hop 32 samples) and 160 samples long: 4 whole segments.
    s, e = np.array([t[64]]), np.array([t[64] + int(160 * 1e9 / fs)])
    p, _ = imu_band_powers(t, gyro, accel, s, e)
    f, pxx = scipy.signal.welch(accel[64:224, 2], fs=fs, nperseg=64, noverlap=32, detrend="constant")
    band = (f >= 8) & (f < 16)
    expected = pxx[band].sum() * (f[1] - f[0])
    names = feature_names(fs)[: p.shape[1]]
    assert p[0, names.index("az_b8_16")] == pytest.approx(expected, rel=1e-12)
    # Gravity (the constant 9.81 on z) does not leak into the lowest band.
    assert p[0, names.index("az_b1_2")] < 0.2


def _synthetic_runs(n_runs: int = 4) -> tuple[np.ndarray, list[str], list[str], tuple[str, ...]]:
    """Two 'terrains': rough ground adds 3 Hz heave, smooth ground 25 Hz buzz; each run its own speed and noise."""
    rng = np.random.default_rng(0)
    xs, ys, gs = [], [], []
    names: tuple[str, ...] = ()
    fs = 100.0
    for cls, f0 in (("ROUGH", 3.0), ("SMOOTH", 25.0)):
        for r in range(n_runs):
            n = 3000
            t = (np.arange(n) * 1e9 / fs).astype(np.int64)
            tt = t * 1e-9
            accel = rng.normal(scale=0.3, size=(n, 3)) + np.array([0.0, 0.0, 9.81])
            accel[:, 2] += (0.5 + 0.1 * r) * np.sin(2 * np.pi * f0 * tt + rng.uniform(0, 6))
            gyro = rng.normal(scale=0.02, size=(n, 3))
            tw = np.arange(0, t[-1], int(1e9 / 6.5), dtype=np.int64)
            v = np.full(tw.size, 0.3 + 0.1 * r)
            wheels = WheelSeries(tw, v, v, np.full(tw.size, 5.0), np.full(tw.size, 5.0))
            s, e = fixed_windows(0, int(t[-1]))
            x, names = window_features(s, e, imu_t_ns=t, gyro_radps=gyro, accel_mps2=accel, wheels=wheels)
            xs.append(x)
            ys += [cls] * s.size
            gs += [f"{cls}/{r}"] * s.size
    return np.concatenate(xs), ys, gs, names


def test_leave_runs_out_cv_tests_every_run_once_and_separates_distinct_spectra() -> None:
    x, ys, gs, names = _synthetic_runs()
    cv = cross_validate_by_run(x, ys, gs, n_splits=4, permutation_repeats=1)
    g = np.asarray(gs)
    for run in set(gs):  # every window of a run in exactly one test fold
        assert np.unique(cv.fold[g == run]).size == 1
    assert (cv.fold >= 0).all()
    assert cv.accuracy > 0.95 and cv.macro_f1 > 0.95
    assert cv.confusion.sum() == len(ys)
    # The informative features are the z acceleration's (3 Hz leaks into the 1-2 Hz band through the Hann window).
    top = names[int(np.nanargmax(cv.importance))]
    assert top.startswith("az_"), top


def test_runs_without_a_wheel_stream_train_and_predict() -> None:
    # Every wheel column NaN (an IMU-only rover): scikit-learn's binning alone fails on an all-NaN column.
    x, ys, gs, names = _synthetic_runs(2)
    wheel = np.array([n.startswith(("cur_", "speed_", "current_", "yaw_rate_", "slip_")) for n in names])
    assert wheel.sum() == 10
    x[:, wheel] = np.nan
    cv = cross_validate_by_run(x, ys, gs, n_splits=2, permutation_repeats=0)
    assert cv.accuracy > 0.9
    model = train(x, ys, names)
    pred, prob = model.predict(x)
    assert np.mean(pred == np.asarray(ys)) > 0.9 and np.isfinite(prob).all()


def test_third_octave_bands_keep_the_octave_edges() -> None:
    third = octave_bands(100.0, 1.0, 3)
    assert len(third) == 17 and third[0][0] == 1.0 and third[-1][1] == 50.0
    edges = {round(lo, 9) for lo, _ in third}
    assert {1.0, 2.0, 4.0, 8.0, 16.0, 32.0} <= edges
    # A name per band and channel; bands finer than the spectrum's 1.56 Hz bins come out NaN, not log10(0).
    cfg = TerrainFeatureConfig(bands_per_octave=3)
    names = feature_names(100.0, cfg)
    assert sum(n.startswith("az_b") and not n.endswith("per_v2") for n in names) == 17


def test_model_file_round_trips_and_refuses_untrusted_types(tmp_path: Path) -> None:
    x, ys, _, names = _synthetic_runs(2)
    model = train(x, ys, names, config=TerrainFeatureConfig())
    path = model.save(tmp_path / "m.skops")
    back = load_model(path)
    assert back.classes == ("ROUGH", "SMOOTH") and back.feature_names == names
    np.testing.assert_array_equal(back.predict_proba(x), model.predict_proba(x))
    # A file holding a type outside the trusted list is refused before anything in it is built.
    bad = tmp_path / "bad.skops"
    sio.dump({"format": MODEL_FORMAT, "estimator": Untrusted()}, bad)
    with pytest.raises(InputError, match=r"not trusted: [\w.]*Untrusted"):
        load_model(bad)
    # A trusted but foreign estimator is not taken for a terrain model.
    from sklearn.pipeline import Pipeline

    other = tmp_path / "other.skops"
    doc = {"format": MODEL_FORMAT, "estimator": Pipeline([("m", model.estimator)]), "classes": [], "config": {}}
    sio.dump({**doc, "feature_names": [], "imu_rate_hz": 100.0}, other)
    with pytest.raises(InputError, match="the model is a Pipeline, not a HistGradientBoostingClassifier"):
        load_model(other)
    (tmp_path / "junk.skops").write_text("not a zip")
    with pytest.raises(InputError, match="not a groundmap terrain model"):
        load_model(tmp_path / "junk.skops")


def test_wheels_stream_round_trips_with_unreported_currents(tmp_path: Path) -> None:
    w = WheelSeries(
        np.array([0, 153_846_154, 307_692_308], np.int64),
        np.array([0.2, 0.25, 0.3]),
        np.array([0.21, 0.24, 0.31]),
        np.array([1.5, np.nan, 2.0]),
        np.array([1.4, 1.6, np.nan]),
    )
    write_wheels(tmp_path, w)
    text = (tmp_path / "wheels0" / "data.csv").read_text().splitlines()
    assert text[0] == "#t_ns,left_speed_mps,right_speed_mps,left_current_a,right_current_a"
    assert text[2] == "153846154,0.25,0.24,,1.6"
    back = read_wheels(tmp_path, offset_ns=10)
    assert back is not None
    np.testing.assert_array_equal(back.t_ns, w.t_ns + 10)
    np.testing.assert_array_equal(back.left_current_a, w.left_current_a)
    (tmp_path / "wheels0" / "data.csv").write_text(text[0] + "\n0,0.1,0.1,1,1\n5,0.1,x,1,1\n")
    with pytest.raises(RecordingError, match=r"line 3: right_speed_mps 'x' is not a number"):
        read_wheels(tmp_path)


def test_import_then_train_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "rec"
    args = ["import-borealtc", str(DATA), "--run", "ASPHALT/3", "--run", "SANDY_LOAM/8", "--out", str(rec)]
    assert main(args) == 0
    wheels = read_wheels(rec)
    assert wheels is not None and np.isfinite(wheels.left_current_a).all()
    assert (rec / "truth" / "segments.csv").read_text().splitlines()[1].startswith("ASPHALT,3,0,")
    model = tmp_path / "m.skops"
    assert main(["terrain", "train", str(rec), "--labels", "truth", "-o", str(model)]) == 0
    assert load_model(model).classes == ("ASPHALT", "SANDY_LOAM")
    labels = tmp_path / "labels.csv"
    labels.write_text("recording,class\nelsewhere,ASPHALT\n")
    capsys.readouterr()
    assert main(["terrain", "train", str(rec), "--labels", str(labels), "-o", str(model)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith(f"{labels}: line 2: recording 'elsewhere' is not on the command line"), err


def test_benchmark_runs_on_the_vendored_excerpt(capsys: pytest.CaptureFixture[str]) -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_terrain

    assert bench_terrain.main(["--root", str(DATA), "--folds", "2", "--repeats", "1", "--no-ablation"]) == 0
    out = capsys.readouterr().out
    assert "4 runs" in out and "accuracy" in out and "ms per window" in out


@pytest.mark.skipif(not SHARED.is_dir(), reason="the shared BorealTC set is not on this machine")
def test_benchmark_runs_on_two_runs_per_class_of_the_whole_set(capsys: pytest.CaptureFixture[str]) -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_terrain

    # a smoke run: every section on real files, 20 boosting iterations (the benchmark's figures need the full 100)
    args = ["--root", str(SHARED), "--runs-per-class", "2", "--repeats", "1", "--no-ablation", "--folds", "2"]
    args += ["--max-iter", "20"]
    # one OpenMP thread, as the benchmark sets for itself when it is the process: beside a second test worker,
    # HistGradientBoosting's two spinning threads took 62 s of CI for what takes 5 s alone
    with threadpool_limits(1):
        assert bench_terrain.main(args) == 0
    out = capsys.readouterr().out
    assert "10 runs" in out and "5 classes" in out and "MIXED" in out and "published protocol" in out


def test_patches_get_the_posterior_of_the_window_that_ends_with_them() -> None:
    from groundmap.estimation.table import PatchTable
    from groundmap.estimation.terrain import classify_patches

    x, ys, _, names = _synthetic_runs(2)
    model = train(x, ys, names)
    rng = np.random.default_rng(5)
    fs, n = 100.0, 2000
    t = (np.arange(n) * 1e9 / fs).astype(np.int64)
    accel = rng.normal(scale=0.3, size=(n, 3)) + np.array([0.0, 0.0, 9.81])
    accel[:, 2] += 0.6 * np.sin(2 * np.pi * 25.0 * t * 1e-9)  # SMOOTH's buzz
    gyro = rng.normal(scale=0.02, size=(n, 3))
    tw = np.arange(0, t[-1], int(1e9 / 6.5), dtype=np.int64)
    v = np.full(tw.size, 0.4)
    wheels = WheelSeries(tw, v, v, np.full(tw.size, 5.0), np.full(tw.size, 5.0))
    end = np.array([5, 10, 15, 19], np.int64) * 1_000_000_000
    k = end.size
    table = PatchTable(
        np.arange(k), end - 500_000_000, end, end, np.zeros((k, 3)), np.zeros(k, np.int64), np.zeros(k, np.int64),
        np.full((k, 21), np.nan), tuple({} for _ in range(k)),
    )  # fmt: skip
    out = classify_patches(table, model, imu_t_ns=t, gyro_radps=gyro, accel_mps2=accel, wheels=wheels)
    cols = out.columns()
    assert list(cols["terrain_class"]) == ["SMOOTH"] * k
    assert np.all(np.asarray(cols["terrain_prob"]) > 0.5)
    np.testing.assert_allclose(np.asarray(cols["terrain_p_ROUGH"]) + np.asarray(cols["terrain_p_SMOOTH"]), 1.0)


def test_features_are_binned_by_rank_with_missing_values_kept() -> None:
    rng = np.random.default_rng(2)
    few = rng.integers(0, 7, 400).astype(float)  # 7 distinct values: each its own bin, in order
    many = rng.normal(size=400)  # more than 255: 255 bins of about equal counts
    a = np.column_stack([few, many, np.full(400, np.nan)])
    a[::10, 0] = np.nan
    a[5, 1] = np.inf
    edges = bin_edges(a)
    b = binned(a, edges)
    assert np.array_equal(np.isnan(b[:, 0]), np.isnan(a[:, 0])) and np.isnan(b[5, 1]) and np.isnan(b[:, 2]).all()
    ok = np.isfinite(a[:, 0])
    assert np.array_equal(b[ok, 0], np.unique(a[ok, 0], return_inverse=True)[1])
    counts = np.bincount(b[np.isfinite(b[:, 1]), 1].astype(int))
    assert counts.size == 255 and counts.max() <= 3
    assert np.all(np.diff(b[np.argsort(a[:, 1])[:-1], 1]) >= 0)  # monotone (the inf sorts last and is dropped)
    # a model keeps the edges it was fitted on: a file's predictions equal the trained model's
    x, ys, _, names = _synthetic_runs(2)
    model = train(x, ys, names)
    assert model.bin_edges is not None and len(model.bin_edges) == len(names)
