"""Patch table, patches.parquet / patches.csv / changes.json writers, truth reader, change scoring."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from groundmap.errors import InputError, RecordingError
from groundmap.estimation.features import FEATURE_NAMES, FeatureVector
from groundmap.estimation.patches import Patch
from groundmap.estimation.table import patch_table
from groundmap.eval.changes import score_changes
from groundmap.io.estimation import read_patch_table, read_truth_changes, write_changes, write_patch_table


def _patches(n: int = 30, change: int = 20) -> list[Patch]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        v = rng.normal(0, 1, 21) + (10.0 if i >= change else 0.0)
        v[12:16] = np.nan
        fv = FeatureVector(v, {"thermal": "no thermal data"})
        t0 = i * 500_000_000
        out.append(
            Patch(
                i,
                t0,
                t0 + 500_000_000,
                t0 + 1_200_000_000,
                np.array([0.4 * i, 0.0, 0.0]),
                4,
                100,
                64,
                fv,
                np.tile(np.eye(4), (4, 1, 1)),
            )
        )
    return out


def test_the_table_and_its_changes_carry_the_emission_stamp_not_the_patch_start() -> None:
    table = patch_table(_patches()).with_detection()
    assert len(table) == 30 and table.features.shape == (30, 21)
    changes = table.changes("all")
    assert [c.patch_id for c in changes] == [20]
    assert changes[0].t_ns == 20 * 500_000_000 + 1_200_000_000
    assert changes[0].position_m[0] == pytest.approx(8.0)
    at_change = next(c for c in table.changes() if c.patch_id == 20)
    assert "vibration" in at_change.detectors and "thermal" not in at_change.detectors


def test_parquet_and_csv_hold_one_row_per_patch_with_features_and_alarms(tmp_path: Path) -> None:
    table = patch_table(_patches()).with_detection()
    pq_path, csv_path = write_patch_table(tmp_path, table)
    cols = read_patch_table(pq_path)
    for name in (
        "id",
        "start_ns",
        "end_ns",
        "emitted_ns",
        "x_m",
        "y_m",
        "z_m",
        *FEATURE_NAMES,
        "alarm_all",
        "alarm_vibration",
        "alarm_accel_z_rms",
        "nan_reasons",
    ):
        assert name in cols
    np.testing.assert_array_equal(cols["id"], np.arange(30))
    np.testing.assert_allclose(cols["accel_z_rms"], table.features[:, -1])
    assert cols["alarm_all"].tolist() == table.alarms.all_alarms.tolist()  # type: ignore[union-attr]
    rows = list(csv.DictReader(csv_path.open()))
    assert len(rows) == 30 and rows[0]["temp_mean"] == "" and rows[20]["alarm_all"] == "1"
    assert float(rows[3]["c1_mean"]) == table.features[3, 0]
    assert rows[0]["nan_reasons"] == "thermal: no thermal data"
    assert not list(tmp_path.glob(".*part"))
    # A missing value is null in the Parquet file (SQL's avg skips it), NaN once read back as numpy.
    raw = pq.read_table(pq_path).column("temp_mean")
    assert raw.null_count == 30 and np.isnan(cols["temp_mean"]).all()
    assert pq.read_table(pq_path).column("accel_z_rms").null_count == 0


def test_changes_json_lists_each_change_with_stamp_position_and_detectors(tmp_path: Path) -> None:
    table = patch_table(_patches()).with_detection()
    path = write_changes(tmp_path, table.changes("all"), {"detector": "test"})
    doc = json.loads(path.read_text())
    assert doc["detector"] == "test"
    assert doc["changes"][0]["t_ns"] == 11_200_000_000 and "all" in doc["changes"][0]["detectors"]


def test_changes_need_a_detection_run_first() -> None:
    with pytest.raises(InputError, match="with_detection"):
        patch_table(_patches()).changes()


def test_truth_changes_are_read_and_malformed_files_are_named(tmp_path: Path) -> None:
    good = tmp_path / "changes.csv"
    good.write_text("t_ns,x_m,y_m,from_material,to_material\n10000000000,8.0,0.0,grass,paved\n")
    truth = read_truth_changes(good)
    assert truth.t_ns.tolist() == [10_000_000_000] and truth.to_material == ("paved",)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x\n1,2\n")
    with pytest.raises(RecordingError, match=r"bad\.csv.*header"):
        read_truth_changes(bad)
    with pytest.raises(RecordingError, match="does not exist"):
        read_truth_changes(tmp_path / "none.csv")


def test_scoring_gives_delay_misses_false_and_early_alarms() -> None:
    s = 1_000_000_000
    score = score_changes([5 * s, 11 * s, 40 * s, 58 * s], [10 * s, 30 * s, 60 * s], max_delay_s=2.0, duration_s=300.0)
    assert score.delays_s[0] == pytest.approx(1.0)
    assert np.isnan(score.delays_s[1]) and np.isnan(score.delays_s[2])
    assert score.detected == 1 and score.missed == 2
    assert score.false_alarms == 3 and score.early == 1  # 58 s came 2 s before the change at 60 s
    assert score.false_alarms_per_5min == pytest.approx(3.0)
    assert score.to_dict()["delays_s"] == [pytest.approx(1.0), None, None]
    with pytest.raises(InputError, match="max_delay_s"):
        score_changes([], [], max_delay_s=0)
