"""The GNSS stream in every source: the folder's gnss0/data.csv (writer, reader, bad rows), ROS NavSatFix in bags
both ways, KITTI OXTS fixes, the rig's antenna and `groundmap info`'s GNSS line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from groundmap.cli.main import main
from groundmap.errors import RecordingError, RigError, StampError
from groundmap.io import open_recording
from groundmap.io.bag import DEFAULT_TOPICS, BagFormat, BagRecording, write_bag
from groundmap.io.convert import write_recording
from groundmap.io.euroc import rig_from_sensor_yamls, write_sensor_yamls
from groundmap.io.folder import GNSS_FULL_HEADER, GNSS_HEADER, FolderRecording, FolderWriter
from groundmap.io.gnss import GnssTrack, default_covariance_enu_m2, gnss_stats
from groundmap.io.kitti import KittiRawRecording, write_kitti_raw
from groundmap.rig import GnssMount, Rig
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


# ---------------------------------------------------------------------- bags
BAG_FORMATS = [("rosbag1", "run.bag"), ("rosbag2", "run_ros2"), ("mcap", "run.mcap")]


def _lever_rig(base: Rig | None = None) -> Rig:
    T = np.eye(4)
    T[:3, 3] = [-0.4, 0.1, 1.6]  # antenna behind, left and above the vehicle origin
    return (base or Rig()).replace(gnss=GnssMount(T), clock_offsets_ns={"gnss": 4_000_000})


@pytest.mark.parametrize(("fmt", "name"), BAG_FORMATS)
def test_gnss_travels_folder_to_bag_to_folder_exactly(tmp_path, fmt, name):
    fixes = _fixes()
    src = FolderRecording(_write(tmp_path / "rec", fixes, _lever_rig()))
    bag = open_recording(write_recording(src, tmp_path / name, fmt))
    assert bag.sensors == {Sensor.GNSS} and bag.issues == []
    _same(list(bag.messages()), fixes, 4_000_000)
    assert [s.count for s in bag.summary() if s.name == "gnss"] == [len(fixes)]
    back = FolderRecording(write_recording(bag, tmp_path / "back", "folder"))
    assert (tmp_path / "back" / "gnss0" / "data.csv").read_text() == (
        tmp_path / "rec" / "gnss0" / "data.csv"
    ).read_text()
    _same(list(back.messages()), fixes, 4_000_000)
    assert back.rig is not None and back.rig.to_dict() == src.rig.to_dict()


class _NavSatBag:
    """Hand-written NavSatFix messages, as a ROS driver records them."""

    def __init__(self, path: Path, fmt: str = "rosbag1") -> None:
        self.ros1 = fmt == "rosbag1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        self.w: Any = Writer1(path) if self.ros1 else Writer2(path, version=9)
        self.w.open()
        self.conn: Any = None
        self.path = path

    def fix(self, t_ns: int, status: int, lat: float, cov: list[float], cov_type: int, alt: float = 110.0) -> None:
        T = self.ts.types
        stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
        header = T["std_msgs/msg/Header"](**({"seq": 0} if self.ros1 else {}), stamp=stamp, frame_id="gps")
        msg = T["sensor_msgs/msg/NavSatFix"](
            header=header,
            status=T["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
            latitude=lat,
            longitude=8.4,
            altitude=alt,
            position_covariance=np.asarray(cov, np.float64),
            position_covariance_type=cov_type,
        )
        if self.conn is None:
            self.conn = self.w.add_connection("/ublox/fix", "sensor_msgs/msg/NavSatFix", typestore=self.ts)
        raw = (
            self.ts.serialize_ros1(msg, self.conn.msgtype)
            if self.ros1
            else self.ts.serialize_cdr(msg, self.conn.msgtype)
        )
        self.w.write(self.conn, t_ns, raw)

    def close(self) -> Path:
        self.w.close()
        return self.path


def _diag(e: float, n: float, u: float) -> list[float]:
    return [e, 0, 0, 0, n, 0, 0, 0, u]


@pytest.mark.parametrize("fmt", ["rosbag1", "rosbag2"])
def test_navsatfix_status_and_covariance_types_map_as_documented(tmp_path, fmt):
    b = _NavSatBag(tmp_path / ("g.bag" if fmt == "rosbag1" else "g"), fmt)
    full = [0.0004, 0.0001, 0.0, 0.0001, 0.0009, 0.0, 0.0, 0.0, 0.0025]
    rows = [
        (-1, float("nan"), _diag(0, 0, 0), 0),  # no fix: kept as none
        (0, 49.0, _diag(0, 0, 0), 0),  # single, covariance unknown: the default
        (1, 49.0, _diag(0.25, 0.25, 1.0), 2),  # SBAS: dgps, diagonal known
        (2, 49.0, full, 3),  # GBAS, 2-3 cm: rtk-fixed, full covariance
        (2, 49.0, _diag(0.04, 0.04, 0.16), 1),  # GBAS, 20 cm: rtk-float
        (2, 49.0, _diag(0, 0, 0), 0),  # GBAS, covariance unknown: rtk-fixed (ROS's meaning), its default
        (-2, 49.0, _diag(0, 0, 0), 0),  # ROS 2's STATUS_UNKNOWN: none
    ]
    for k, (status, lat, cov, ctype) in enumerate(rows):
        b.fix(T0 + k * PERIOD, status, lat, cov, ctype)
    rec = open_recording(b.close())
    assert rec.issues == [] and rec.sensors == {Sensor.GNSS}
    got = list(rec.messages())
    assert [m.fix.value for m in got] == ["none", "single", "dgps", "rtk-fixed", "rtk-float", "rtk-fixed", "none"]
    np.testing.assert_array_equal(got[1].covariance_enu_m2, np.diag([4.0, 4.0, 16.0]))
    np.testing.assert_array_equal(got[2].covariance_enu_m2, np.diag([0.25, 0.25, 1.0]))
    np.testing.assert_array_equal(got[3].covariance_enu_m2, np.asarray(full).reshape(3, 3))
    np.testing.assert_allclose(got[5].covariance_enu_m2, np.diag([0.0004, 0.0004, 0.0016]))


def test_unusable_navsatfix_messages_are_counted_skips_naming_the_topic_and_message(tmp_path):
    b = _NavSatBag(tmp_path / "bad.bag")
    b.fix(T0, 0, 49.0, _diag(4, 4, 16), 2)
    b.fix(T0 + PERIOD, 0, float("nan"), _diag(4, 4, 16), 2)
    b.fix(T0 + 2 * PERIOD, 5, 49.0, _diag(4, 4, 16), 2)
    b.fix(T0 + 3 * PERIOD, 1, 49.0, _diag(4, -4, 16), 2)
    b.fix(T0 + 4 * PERIOD, 0, 91.0, _diag(4, 4, 16), 2)
    b.fix(T0 + 5 * PERIOD, 0, 49.0, _diag(4, 4, 16), 2)
    rec = open_recording(b.close())
    assert [str(i) for i in rec.issues] == [
        "gnss: skipped at message 3: topic /ublox/fix: 1 of 6 NavSatFix message(s) skipped; first: status 5 is not a "
        "NavSatStatus (-1 no fix, 0 fix, 1 SBAS, 2 GBAS)",
        "gnss: skipped at message 2: topic /ublox/fix: 2 of 6 NavSatFix message(s) skipped; first: no valid position "
        "(latitude nan, longitude 8.4, altitude 110.0)",
        "gnss: skipped at message 4: topic /ublox/fix: 1 of 6 NavSatFix message(s) skipped; first: "
        "position_covariance_type 2 with position_covariance 4, 0, 0, 0, -4, 0, 0, 0, 16 is no covariance (types "
        "0-3, finite, positive semi-definite)",
    ]
    assert [m.t_ns for m in rec.messages()] == [T0, T0 + 5 * PERIOD]


def test_the_antenna_frame_on_tf_static_becomes_the_rigs_gnss_mount(tmp_path, rig):
    """A bag as a driver records it (no groundmap meta, no rig file): CameraInfo + /tf_static give the rig, and the
    antenna's frame under base_link its lever arm."""
    full = _lever_rig(rig)
    rng = np.random.default_rng(2)
    with FolderWriter(tmp_path / "rec", full) as w:
        for k in range(2):
            img = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
            w.add_stereo(T0 + k * PERIOD, img, img)
        for f in _fixes(3):
            w.add_gnss(f.t_ns, f.latitude_deg, f.longitude_deg, f.altitude_m, f.covariance_enu_m2, f.fix)
    bag = tmp_path / "plain.bag"
    write_bag(FolderRecording(tmp_path / "rec"), bag, BagFormat.ROSBAG1, DEFAULT_TOPICS, None, meta=False)
    rec = BagRecording(bag)
    assert rec.rig is not None and rec.rig.gnss is not None
    np.testing.assert_allclose(rec.rig.gnss.lever_arm_vehicle_m, [-0.4, 0.1, 1.6], atol=1e-12)
    assert rec.rig_source.endswith("+ /tf_static (base_link -> gnss)")


# ---------------------------------------------------------------------- KITTI raw
def test_kitti_oxts_rows_become_fixes_with_the_documented_fix_types_and_covariance(sim_recording, tmp_path):
    drive = write_kitti_raw(sim_recording, tmp_path / "kitti")
    files = sorted((drive / "oxts" / "data").glob("*.txt"))
    # (navstat, posmode, pos_accuracy) per row: dgps, rtk-fixed, rtk-float, single, not locked, none, no accuracy.
    flags = [(4, 4, 0.5), (4, 6, 0.01), (4, 5, 0.15), (4, 3, 1.5), (2, 6, 0.01), (4, 1, 3.0), (4, 6, 0.0)]
    for f, (navstat, posmode, acc) in zip(files, flags, strict=False):
        v = f.read_text().split()
        v[23], v[25], v[27] = str(acc), str(navstat), str(posmode)
        f.write_text(" ".join(v) + "\n")
    rec = open_recording(drive)
    assert isinstance(rec, KittiRawRecording) and Sensor.GNSS in rec.sensors
    track = rec.gnss()
    oxts = rec.oxts_fixes()
    assert track is not None and oxts is not None and len(track) == len(oxts) == len(files)
    fixes = list(track.messages())
    assert [m.fix.value for m in fixes[: len(flags)]] == [
        "dgps", "rtk-fixed", "rtk-float", "single", "none", "none", "rtk-fixed"
    ]  # fmt: skip
    np.testing.assert_array_equal(fixes[0].covariance_enu_m2, np.diag([0.25, 0.25, 1.0]))
    np.testing.assert_array_equal(fixes[6].covariance_enu_m2, default_covariance_enu_m2(FixType.RTK_FIXED))
    np.testing.assert_array_equal([m.latitude_deg for m in fixes], oxts.lat_deg)
    np.testing.assert_array_equal(track.t_ns, rec.imu().t_ns)  # one OXTS row: one fix and one IMU sample
    assert fixes[0].latitude_deg == pytest.approx(49.011, abs=1e-12)
    # The fixes come with the other messages, in stamp order; the antenna is the OXTS unit (the IMU).
    msgs = list(rec.messages([Sensor.GNSS, Sensor.IMU]))
    assert sum(isinstance(m, GnssFix) for m in msgs) == len(files)
    assert [m.t_ns for m in msgs] == sorted(m.t_ns for m in msgs)
    np.testing.assert_array_equal(rec.rig.gnss.vehicle_from_gnss, rec.rig.imu.vehicle_from_imu)
    assert [s.name for s in rec.summary()][-1] == "gnss"


# ---------------------------------------------------------------------- groundmap info
def test_info_reports_fix_types_rate_and_gaps_and_the_skipped_rows(tmp_path, capsys):
    fixes = [
        GnssFix(T0 + k * PERIOD, 49.0, 8.0, 100.0, default_covariance_enu_m2(fx), fx)
        for k, fx in [(0, FixType.RTK_FIXED), (1, FixType.RTK_FIXED), (2, FixType.RTK_FLOAT), (20, FixType.NONE)]
    ]
    fixes += [GnssFix(T0 + k * PERIOD, 49.0, 8.0, 100.0, np.eye(3), FixType.SINGLE) for k in (35, 36)]
    _write(tmp_path / "rec", fixes)
    assert main(["info", str(tmp_path / "rec")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "gnss: 6 fixes: rtk-fixed 2, rtk-float 1, single 2, none 1; 1.4 Hz; 2 gaps > 1 s, longest 1.80 s" in out
    assert main(["info", str(tmp_path / "rec"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["gnss"]["per_fix"] == {"none": 1, "single": 2, "dgps": 0, "rtk-float": 1, "rtk-fixed": 2}
    assert (doc["gnss"]["count"], doc["gnss"]["n_gaps"]) == (6, 2)
    assert doc["gnss"]["longest_gap_s"] == pytest.approx(1.8) and doc["gnss"]["rate_hz"] == pytest.approx(5 / 3.6)
    assert doc["sensors"] == ["gnss"] and doc["ok"] is True


def test_info_names_the_file_and_line_of_bad_rows_and_stops_on_stamps_out_of_order(tmp_path, capsys):
    rec = _csv(tmp_path, BAD_ROWS)
    assert main(["info", str(rec)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [ln for ln in out if "skipped at" in ln] == BAD_ROW_ISSUES
    (rec / "gnss0" / "data.csv").write_text(
        GNSS_HEADER + f"\n{T0},49,8,1,1,1,1,single\n{T0 + 2 * PERIOD},49,8,1,1,1,1,single\n"
        f"{T0 + PERIOD},49,8,1,1,1,1,single\n"
    )
    assert main(["info", str(rec)]) == 1
    assert f"gnss: non-monotonic at line 4: {T0 + PERIOD} ns comes after {T0 + 2 * PERIOD} ns" in (
        capsys.readouterr().out.splitlines()
    )
    (rec / "gnss0" / "data.csv").write_text("#t_ns,latitude_deg,longitude_deg,altitude_m,fix\n")
    assert main(["info", str(rec)]) == 1
    err = capsys.readouterr().err.strip()
    assert err == (
        f"groundmap: error: {rec / 'gnss0' / 'data.csv'}: line 1: the header names no column cov_ee_m2, cov_nn_m2, "
        f"cov_uu_m2 (expected {GNSS_HEADER}, optionally with cov_en_m2,cov_eu_m2,cov_nu_m2 after cov_uu_m2)"
    )


def test_rig_show_lists_the_gnss_antenna(tmp_path, capsys):
    path = tmp_path / "rig.yaml"
    _lever_rig().save(path)
    assert main(["rig", "show", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["sensors"]["gnss"] is True and doc["gnss"] == {"lever_arm_vehicle_m": [-0.4, 0.1, 1.6]}
    assert main(["rig", "show", str(path)]) == 0
    assert "-0.400, 0.100, 1.600 m" in capsys.readouterr().out


def test_an_asl_folders_gnss0_sensor_yaml_places_the_antenna(tmp_path, rig):
    write_sensor_yamls(rig, tmp_path)
    (tmp_path / "gnss0").mkdir()
    data = [1, 0, 0, -0.4, 0, 1, 0, 0.1, 0, 0, 1, 1.6, 0, 0, 0, 1]
    (tmp_path / "gnss0" / "sensor.yaml").write_text(
        f"sensor_type: gnss\nrate_hz: 10\nT_BS: {{cols: 4, rows: 4, data: {data}}}\n"
    )
    found = rig_from_sensor_yamls(tmp_path)
    assert found is not None and found.rig.gnss is not None
    np.testing.assert_array_equal(found.rig.gnss.lever_arm_vehicle_m, [-0.4, 0.1, 1.6])
    assert found.source.endswith("imu0/sensor.yaml, gnss0/sensor.yaml")
    (tmp_path / "gnss0" / "sensor.yaml").write_text("sensor_type: gnss\nT_SB: 1\n")
    with pytest.raises(RigError, match=r"gnss0/sensor.yaml: T_SB: unknown key \(did you mean 'T_BS'\?\)"):
        rig_from_sensor_yamls(tmp_path)
    (tmp_path / "gnss0" / "sensor.yaml").write_text("sensor_type: gnss\nrate_hz: 10\n")  # FolderWriter's: no mount
    again = rig_from_sensor_yamls(tmp_path)
    assert again is not None and again.rig.gnss is None
