"""The GNSS stream in every source: the folder's gnss0/data.csv (writer, reader, bad rows), ROS NavSatFix in bags
both ways, KITTI OXTS fixes, the rig's antenna and `groundmap info`'s GNSS line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from groundmap.errors import RecordingError, StampError
from groundmap.io.folder import GNSS_FULL_HEADER, GNSS_HEADER, FolderRecording, FolderWriter
from groundmap.io.gnss import GnssTrack, default_covariance_enu_m2, gnss_stats
from groundmap.rig import Rig
from groundmap.types import FixType, GnssFix, ImuSample, Sensor

T0 = 1_700_000_000_000_000_000
PERIOD = 100_000_000  # 10 Hz


def _fixes(n: int = 6) -> list[GnssFix]:
    """A short track with every fix type and one full covariance."""
    kinds = [FixType.RTK_FIXED, FixType.RTK_FIXED, FixType.RTK_FLOAT, FixType.DGPS, FixType.SINGLE, FixType.NONE]
    out = []
    for k in range(n):
        fix = kinds[k % len(kinds)]
        cov = default_covariance_enu_m2(fix)
        if k == 2:
            cov = cov + np.array([[0, 0.01, 0.002], [0.01, 0, -0.003], [0.002, -0.003, 0]])
        lat, lon, alt = (49.011 + k * 1.23456789e-6, 8.4228 - k * 2.3456789e-6, 112.0 + 0.01 * k)
        if fix is FixType.NONE:
            lat = lon = alt = float("nan")
        out.append(GnssFix(T0 + k * PERIOD, lat, lon, alt, cov, fix))
    return out


def _write(path: Path, fixes: list[GnssFix], rig: Rig | None = None) -> Path:
    with FolderWriter(path, rig) as w:
        for f in fixes:
            w.add_gnss(f.t_ns, f.latitude_deg, f.longitude_deg, f.altitude_m, f.covariance_enu_m2, f.fix)
    return path


def _same(got: list[GnssFix], want: list[GnssFix], offset_ns: int = 0) -> None:
    assert [g.t_ns for g in got] == [w.t_ns + offset_ns for w in want]
    assert [g.fix for g in got] == [w.fix for w in want]
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(  # exact: the file keeps every float64 bit
            [g.latitude_deg, g.longitude_deg, g.altitude_m], [w.latitude_deg, w.longitude_deg, w.altitude_m]
        )
        np.testing.assert_array_equal(g.covariance_enu_m2, w.covariance_enu_m2)


def _csv(tmp_path: Path, body: str, header: str = GNSS_HEADER) -> Path:
    (tmp_path / "rec" / "gnss0").mkdir(parents=True)
    (tmp_path / "rec" / "gnss0" / "data.csv").write_text(header + "\n" + body)
    return tmp_path / "rec"


# ---------------------------------------------------------------------- folder
def test_folder_gnss_round_trip_with_the_rigs_clock_offset(tmp_path):
    fixes = _fixes()
    rig = Rig(clock_offsets_ns={"gnss": -2_500_000})
    rec = FolderRecording(_write(tmp_path / "rec", fixes, rig))
    text = (tmp_path / "rec" / "gnss0" / "data.csv").read_text().splitlines()
    assert text[0] == GNSS_FULL_HEADER  # one fix has off-diagonal terms: the full header
    assert text[1].split(",")[1] == "49.011000000"  # >= 9 decimals
    assert text[-1].endswith(",nan,nan,nan,nan,nan,nan,0.0,0.0,0.0,none")
    assert rec.sensors == {Sensor.GNSS} and rec.issues == []
    got = [m for m in rec.messages() if isinstance(m, GnssFix)]
    _same(got, fixes, -2_500_000)
    track = rec.gnss()
    assert track is not None and len(track) == len(fixes)
    assert [m.index for m in got] == list(range(len(fixes)))


def test_a_diagonal_covariance_writes_the_short_header(tmp_path):
    fixes = [GnssFix(T0 + k * PERIOD, 49.0, 8.0, 100.0, np.diag([1.0, 2.0, 3.0]), FixType.SINGLE) for k in range(3)]
    _write(tmp_path / "rec", fixes)
    lines = (tmp_path / "rec" / "gnss0" / "data.csv").read_text().splitlines()
    assert lines[0] == GNSS_HEADER
    assert lines[1] == f"{T0},49.000000000,8.000000000,100.000,1.0,2.0,3.0,single"
    _same(list(FolderRecording(tmp_path / "rec").messages()), fixes)


def test_the_series_writer_and_a_diagonal_given_as_three_values(tmp_path):
    fixes = _fixes(4)
    with FolderWriter(tmp_path / "rec") as w:
        w.add_gnss_series(GnssTrack.from_fixes(fixes))
        w.add_gnss(T0 + 10 * PERIOD, 49.0, 8.0, 100.0, [4.0, 4.0, 16.0], "single")
    got = list(FolderRecording(tmp_path / "rec").messages())
    _same(got[:4], fixes)
    np.testing.assert_array_equal(got[4].covariance_enu_m2, np.diag([4.0, 4.0, 16.0]))


def test_writer_refuses_an_unknown_fix_type_and_a_bad_covariance_shape(tmp_path):
    w = FolderWriter(tmp_path / "rec")
    with pytest.raises(RecordingError, match=r"GNSS fix type 'float' is not one of none, single, dgps, rtk-float, "):
        w.add_gnss(T0, 49.0, 8.0, 100.0, np.eye(3), "float")
    with pytest.raises(RecordingError, match=r"must be 3x3 or its diagonal \(3,\), got shape \(2,\)"):
        w.add_gnss(T0, 49.0, 8.0, 100.0, [1.0, 2.0], "single")
    w.abort()


def test_gnss_merges_in_stamp_order_with_the_other_streams(tmp_path):
    rig = Rig(clock_offsets_ns={"gnss": 30_000_000, "imu": 0})
    with FolderWriter(tmp_path / "rec", rig) as w:
        for k in range(20):
            w.add_imu(T0 + k * 10_000_000, [0, 0, 0], [0, 0, 9.81])
        for f in _fixes(2):
            w.add_gnss(f.t_ns, f.latitude_deg, f.longitude_deg, f.altitude_m, f.covariance_enu_m2, f.fix)
    rec = FolderRecording(tmp_path / "rec")
    msgs = list(rec.messages())
    assert [m.t_ns for m in msgs] == sorted(m.t_ns for m in msgs)
    assert [type(m).__name__ for m in msgs].count("GnssFix") == 2
    assert [m.t_ns for m in msgs if isinstance(m, GnssFix)] == [T0 + 30_000_000, T0 + PERIOD + 30_000_000]
    assert sum(isinstance(m, ImuSample) for m in msgs) == 20
    assert list(rec.messages([Sensor.IMU])) and not any(isinstance(m, GnssFix) for m in rec.messages([Sensor.IMU]))
    assert {s.name: s.count for s in rec.summary()} == {"imu": 20, "gnss": 2}


def test_columns_are_found_by_name(tmp_path):
    rec = _csv(
        tmp_path,
        f"single,{T0},8.5,49.5,100,4,4,16,extra\n",
        header="#fix,t_ns,longitude_deg,latitude_deg,altitude_m,cov_ee_m2,cov_nn_m2,cov_uu_m2,note",
    )
    (m,) = FolderRecording(rec).messages()
    assert (m.t_ns, m.latitude_deg, m.longitude_deg, m.fix) == (T0, 49.5, 8.5, FixType.SINGLE)


BAD_ROWS = (
    f"{T0},49.0,8.4,110.0,4,4,16,single\n"
    f"{T0 + 1 * PERIOD},49.0,8.4,abc,4,4,16,single\n"
    f"{T0 + 2 * PERIOD},49.0,8.4,110.0,4,4,16,float\n"
    f"{T0 + 3 * PERIOD},nan,8.4,110.0,4,4,16,single\n"
    f"{T0 + 4 * PERIOD},49.0,8.4,110.0,4,4,-16,dgps\n"
    f"{T0 + 5 * PERIOD},49.0,8.4\n"
    f"{T0 + 6 * PERIOD},,,,,,,none\n"
    f"{T0 + 7 * PERIOD},49.0,8.4,110.0,4,4,16,rtk-fixed\n"
)
BAD_ROW_ISSUES = [
    "gnss: skipped at line 3: 2 of 8 rows of gnss0/data.csv skipped (malformed); first: altitude_m 'abc' is not a "
    "number",
    "gnss: skipped at line 4: 1 of 8 rows of gnss0/data.csv skipped (unknown fix type); first: fix 'float' is not "
    "one of none, single, dgps, rtk-float, rtk-fixed",
    "gnss: skipped at line 5: 1 of 8 rows of gnss0/data.csv skipped (no valid position); first: latitude_deg nan, "
    "longitude_deg 8.4, altitude_m 110.0 for a single fix",
    "gnss: skipped at line 6: 1 of 8 rows of gnss0/data.csv skipped (covariance not finite or not positive "
    "semi-definite); first: cov_ee/nn/uu_m2 4.0, 4.0, -16.0",
]


def test_bad_rows_are_counted_skips_naming_file_and_line(tmp_path):
    rec = FolderRecording(_csv(tmp_path, BAD_ROWS))
    assert [str(i) for i in rec.issues if i.kind.value == "skipped"] == BAD_ROW_ISSUES
    assert [i.count for i in rec.issues if i.kind.value == "skipped"] == [2, 1, 1, 1]
    got = list(rec.messages())
    assert [m.fix for m in got] == [FixType.SINGLE, FixType.NONE, FixType.RTK_FIXED]
    assert np.isnan(got[1].latitude_deg)  # a 'none' fix needs no position: kept for the gap report
    assert rec.streams["gnss"].lines.tolist() == [2, 8, 9]  # the kept rows' file lines name later issues


def test_stamps_out_of_order_stop_a_strict_open_naming_the_line(tmp_path):
    body = f"{T0},49.0,8.4,110,4,4,16,single\n{T0 + 2 * PERIOD},49.0,8.4,110,4,4,16,single\n" + (
        f"{T0 + PERIOD},49.0,8.4,110,4,4,16,single\n"
    )
    rec = _csv(tmp_path, body)
    with pytest.raises(StampError) as err:
        FolderRecording(rec)
    assert str(err.value) == (
        f"{rec / 'gnss0' / 'data.csv'}: non-monotonic stamp at line 4: {T0 + PERIOD} ns comes after "
        f"{T0 + 2 * PERIOD} ns"
    )
    lax = FolderRecording(rec, strict=False)  # info: reported, and the fixes still come in stamp order
    assert [m.t_ns for m in lax.messages()] == [T0, T0 + PERIOD, T0 + 2 * PERIOD]


@pytest.mark.parametrize(
    ("header", "body", "message"),
    [
        (
            "#t_ns,latitude_deg,longitude_deg,altitude_m,fix",
            "",
            "line 1: the header names no column cov_ee_m2, cov_nn_m2, cov_uu_m2 (expected " + GNSS_HEADER,
        ),
        (
            GNSS_HEADER + ",cov_en_m2",
            "",
            "line 1: the header names cov_en_m2 but not all of cov_en_m2, cov_eu_m2, cov_nu_m2",
        ),
        ("", f"{T0},49,8,1,1,1,1,single\n", "no header line (the first line must be " + GNSS_HEADER + ")"),
        (
            GNSS_HEADER,
            f"{T0},49,8,1,1,1,1,fixed\n{T0 + 1},49,8,1,1,1,1,fixed\n",
            "none of the 2 GNSS rows is usable, first at line 2: fix 'fixed' is not one of none, single, dgps, "
            "rtk-float, rtk-fixed (the format: docs/recording-format.md, gnss0)",
        ),
    ],
)
def test_a_file_not_in_the_format_is_one_error_naming_it(tmp_path, header, body, message):
    rec = _csv(tmp_path, body, header=header)
    with pytest.raises(RecordingError) as err:
        FolderRecording(rec)
    assert str(err.value).startswith(f"{rec / 'gnss0' / 'data.csv'}: {message}")


def test_gnss_stats_counts_fix_types_rate_and_gaps():
    t = T0 + np.array([0, 1, 2, 3, 18, 19, 20, 45, 46], np.int64) * PERIOD
    fix = [FixType.RTK_FIXED.rank] * 6 + [FixType.NONE.rank, FixType.SINGLE.rank, FixType.SINGLE.rank]
    s = gnss_stats(t, np.asarray(fix, np.int8))
    assert s.per_fix == {"none": 1, "single": 2, "dgps": 0, "rtk-float": 0, "rtk-fixed": 6}
    assert (s.count, s.n_gaps) == (9, 2)
    assert s.longest_gap_s == pytest.approx(2.5) and s.rate_hz == pytest.approx(8 / 4.6)
    assert s.line() == "9 fixes: rtk-fixed 6, single 2, none 1; 1.7 Hz; 2 gaps > 1 s, longest 2.50 s"
