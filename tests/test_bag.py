"""Bag source and writers: round trips through every format, message-level equivalence with the folder source,
hand-written bags (the rosbags writer in tmp_path), broken bags, topic guessing, the convert command."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from groundmap.cli.main import main
from groundmap.errors import ConfigError, OutputError, RecordingError, StampError
from groundmap.io import FolderWriter, guess_source, open_recording
from groundmap.io.bag import BagFormat, BagRecording, BagTopics, guess_topics, rig_sidecar_path
from groundmap.io.base import StampIssueKind
from groundmap.io.convert import write_recording
from groundmap.rig import Rig
from groundmap.types import ImuSample, PoseSample, Sensor, StereoPair, ThermalFrame, VisNirLine

T0 = 1_700_000_000_000_000_000
PERIOD = 100_000_000
FORMATS = [("rosbag1", "run.bag"), ("rosbag2", "run_ros2"), ("mcap", "run_mcap"), ("mcap", "run.mcap")]

# The streams a simulated recording holds (the simulator makes no GNSS or wheel stream yet).
SIM_SENSORS = set(Sensor) - {Sensor.GNSS, Sensor.WHEELS}


# ---------------------------------------------------------------------- inputs
def _folder(path: Path, rig: Rig, n: int = 3) -> Path:
    """A small recording with every stream; right stamps equal left ones (a pair is written with one stamp)."""
    rng = np.random.default_rng(7)
    wl = rig.visnir.wavelengths_nm
    with FolderWriter(path, rig, nominal_rates_hz={"left": 10.0, "right": 10.0, "imu": 80.0}) as w:
        for i in range(n):
            w.add_stereo(
                T0 + i * PERIOD,
                rng.integers(0, 256, (240, 320, 3), dtype=np.uint8),
                rng.integers(0, 256, (240, 320, 3), dtype=np.uint8),
            )
            w.add_thermal(T0 + i * PERIOD + 30_000, rng.integers(900, 1500, (120, 160), dtype=np.uint16))
            for k in range(2):
                w.add_visnir(T0 + i * PERIOD + k * PERIOD // 2 + 7, rng.random((64, wl.size)), wl)
        for i in range(8 * n):
            w.add_imu(
                T0 + i * PERIOD // 8 + 11,
                rng.normal(size=3) * 0.01,
                rng.normal(size=3) + np.array([0, 0, 9.81]),
                [1.0, 0.0, 0.0, 0.0],
            )
        for i in range(n):
            T = np.eye(4)
            T[:3, 3] = [0.5 * i, 0.01 * i, 0.0]
            w.add_odometry(T0 + i * PERIOD + 3, T)
    return path


@pytest.fixture
def folder(tmp_path, rig) -> Path:
    return _folder(tmp_path / "rec", rig)


class BagBuilder:
    """Writes arbitrary messages with the rosbags writer: ``add(topic, type, t_recv_ns, **fields)``."""

    def __init__(self, path: Path, fmt: str = "rosbag1") -> None:
        self.ros1 = fmt == "rosbag1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:
            self.w: Any = Writer1(path)
        else:
            self.w = Writer2(
                path, version=9, storage_plugin=StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            )
        self.w.open()
        self.conns: dict[str, Any] = {}
        self.path = path

    def header(self, t_ns: int) -> Any:
        T = self.ts.types
        stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
        if self.ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="f")
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id="f")

    def add(self, topic: str, msgtype: str, t_recv: int, msg: Any) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
        raw = self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)
        self.w.write(self.conns[topic], t_recv, raw)

    def image(
        self,
        topic: str,
        t_ns: int,
        img: np.ndarray,
        encoding: str,
        *,
        step: int | None = None,
        bigendian: bool = False,
        data: np.ndarray | None = None,
        t_recv: int | None = None,
        stamp_ns: int | None = None,
    ) -> None:
        a = np.ascontiguousarray(img)
        if bigendian:
            a = a.astype(a.dtype.newbyteorder(">"))
        rows = a.reshape(a.shape[0], -1).view(np.uint8)
        step = rows.shape[1] if step is None else step
        if data is None:
            buf = np.zeros((a.shape[0], step), np.uint8)
            buf[:, : rows.shape[1]] = rows
            data = buf.reshape(-1)
        msg = self.ts.types["sensor_msgs/msg/Image"](
            header=self.header(t_ns if stamp_ns is None else stamp_ns),
            height=a.shape[0],
            width=a.shape[1],
            encoding=encoding,
            is_bigendian=int(bigendian),
            step=step,
            data=data,
        )
        self.add(topic, "sensor_msgs/msg/Image", t_ns if t_recv is None else t_recv, msg)

    def imu(self, topic: str, t_ns: int, quat_xyzw: tuple[float, ...] | None) -> None:
        T = self.ts.types
        v = T["geometry_msgs/msg/Vector3"]
        q = quat_xyzw or (0.0, 0.0, 0.0, 1.0)
        cov = np.zeros(9)
        cov[0] = 0.0 if quat_xyzw is not None else -1.0
        msg = T["sensor_msgs/msg/Imu"](
            header=self.header(t_ns),
            orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
            orientation_covariance=cov,
            angular_velocity=v(x=0.1, y=0.2, z=0.3),
            angular_velocity_covariance=cov,
            linear_acceleration=v(x=0.0, y=0.0, z=9.81),
            linear_acceleration_covariance=cov,
        )
        self.add(topic, "sensor_msgs/msg/Imu", t_ns, msg)

    def pose(self, topic: str, t_ns: int, xyz: tuple[float, float, float]) -> None:
        T = self.ts.types
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )
        self.add(
            topic,
            "geometry_msgs/msg/PoseStamped",
            t_ns,
            T["geometry_msgs/msg/PoseStamped"](header=self.header(t_ns), pose=pose),
        )

    def close(self) -> Path:
        self.w.close()
        return self.path


def _stereo_bag(path: Path, n: int = 3, fmt: str = "rosbag1") -> tuple[Path, list[np.ndarray]]:
    b = BagBuilder(path, fmt)
    rng = np.random.default_rng(3)
    lefts = []
    for i in range(n):
        img = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
        lefts.append(img)
        b.image("/cam/left/image_raw", T0 + i * PERIOD, img, "rgb8")
        b.image("/cam/right/image_raw", T0 + i * PERIOD, img[:, ::-1], "rgb8")
    return b.close(), lefts


# ---------------------------------------------------------------------- round trips
@pytest.mark.parametrize(("fmt", "name"), FORMATS)
def test_folder_to_bag_to_folder_keeps_every_stamp_and_every_pixel(folder, tmp_path, fmt, name):
    src = open_recording(folder)
    bag = write_recording(src, tmp_path / name, fmt)
    back = open_recording(write_recording(open_recording(bag), tmp_path / "back", "folder"))
    ref, got = list(src.messages()), list(back.messages())
    assert [(type(m), m.t_ns) for m in got] == [(type(m), m.t_ns) for m in ref]
    for a, b in zip(ref, got, strict=True):
        if isinstance(a, StereoPair):
            assert np.array_equal(a.left.load(), b.left.load())
            assert np.array_equal(a.right.load(), b.right.load())
        elif isinstance(a, ThermalFrame):
            assert np.array_equal(a.counts.load(), b.counts.load())
        elif isinstance(a, VisNirLine):
            assert np.array_equal(a.reflectance, b.reflectance)
    # The folders' own index files list the same sensor-clock stamps.
    for stream in ("cam0", "cam1", "thermal0", "visnir0", "imu0", "odom0"):
        stamps = [ln.split(",")[0] for ln in (folder / stream / "data.csv").read_text().splitlines()[1:]]
        again = [ln.split(",")[0] for ln in (tmp_path / "back" / stream / "data.csv").read_text().splitlines()[1:]]
        assert again == stamps, stream
    assert [s.nominal_rate_hz for s in back.summary()] == [s.nominal_rate_hz for s in src.summary()]
    assert np.allclose(back.imu().accel_mps2, src.imu().accel_mps2, atol=1e-7)
    assert np.allclose(back.odometry().world_from_body, src.odometry().world_from_body, atol=1e-8)


@pytest.mark.parametrize(("fmt", "name"), FORMATS)
def test_bag_reader_gives_the_folder_readers_messages_stamps_and_arrays(folder, tmp_path, rig, fmt, name):
    src = open_recording(folder)
    bag = open_recording(write_recording(src, tmp_path / name, fmt))
    assert isinstance(bag, BagRecording)
    assert bag.sensors == src.sensors == SIM_SENSORS
    assert bag.rig is not None and bag.rig.to_dict() == rig.to_dict()
    assert np.array_equal(bag.visnir_wavelengths_nm(), src.visnir_wavelengths_nm())
    ref, got = list(src.messages()), list(bag.messages())
    assert len(got) == len(ref) > 0
    for a, b in zip(ref, got, strict=True):
        assert type(a) is type(b) and a.t_ns == b.t_ns and a.index == b.index
        if isinstance(a, StereoPair):
            assert np.array_equal(a.left.load(), b.left.load()) and a.left.load().dtype == np.uint8
            assert np.array_equal(a.right.load(), b.right.load())
        elif isinstance(a, ThermalFrame):
            assert b.counts.load().dtype == np.uint16 and np.array_equal(a.counts.load(), b.counts.load())
        elif isinstance(a, VisNirLine):
            assert b.reflectance.dtype == np.float32 and b.reflectance.shape == (64, 16)
            assert np.array_equal(a.reflectance, b.reflectance)
        elif isinstance(a, ImuSample):
            assert np.allclose(a.accel_mps2, b.accel_mps2, atol=1e-7) and np.allclose(a.gyro_radps, b.gyro_radps)
            assert np.allclose(a.quat_wxyz, b.quat_wxyz)
        elif isinstance(a, PoseSample):
            assert np.allclose(a.world_from_vehicle, b.world_from_vehicle, atol=1e-8)
    assert [s.count for s in bag.summary()] == [s.count for s in src.summary()]
    assert [s.nominal_rate_hz for s in bag.summary()] == [s.nominal_rate_hz for s in src.summary()]
    assert [s.nominal_rate_hz for s in bag.summary()][:2] == [10.0, 10.0]
    assert not bag.issues


def test_bag_header_stamps_are_on_the_sensor_clock_and_the_rig_offset_is_added_once(folder, tmp_path, rig):
    from rosbags.highlevel import AnyReader

    bag = write_recording(open_recording(folder), tmp_path / "run.bag", "rosbag1")
    with AnyReader([bag]) as r:
        conn = next(c for c in r.connections if c.topic == "/thermal/image_raw")
        stamps = [r.deserialize(raw, conn.msgtype).header.stamp for _, _, raw in r.messages([conn])]
    header_ns = [s.sec * 10**9 + s.nanosec for s in stamps]
    frames = list(open_recording(bag).thermal_frames())
    assert [f.t_ns - rig.clock_offset_ns("thermal") for f in frames] == header_ns
    assert header_ns[0] == T0 + 30_000


def test_rig_travels_beside_a_bag_file_and_inside_a_bag_folder(folder, tmp_path):
    src = open_recording(folder)
    assert write_recording(src, tmp_path / "a", "rosbag1") == tmp_path / "a.bag"
    side = tmp_path / "a.bag.rig.yaml"
    assert side.is_file() and rig_sidecar_path(tmp_path / "a.bag") == side
    write_recording(src, tmp_path / "b", "rosbag2")
    assert (tmp_path / "b" / "rig.yaml").is_file() and (tmp_path / "b" / "b.db3").is_file()
    write_recording(src, tmp_path / "c.mcap", "mcap")
    assert (tmp_path / "c.mcap.rig.yaml").is_file() and (tmp_path / "c.mcap").is_file()
    assert not list(tmp_path.glob(".*groundmap-staging*"))
    # Without the sidecar the rig embedded on /groundmap/meta is used.
    # A hand-made STEM.rig.yaml is found too; without any sidecar the rig embedded on /groundmap/meta is used.
    side.rename(tmp_path / "a.rig.yaml")
    assert open_recording(tmp_path / "a.bag").rig.to_dict() == src.rig.to_dict()
    (tmp_path / "a.rig.yaml").write_text("groundmap_rig: 1\nname: other\n")
    assert open_recording(tmp_path / "a.bag").rig.name == "other"
    (tmp_path / "a.rig.yaml").unlink()
    assert open_recording(tmp_path / "a.bag").rig.to_dict() == src.rig.to_dict()


def test_writing_over_an_existing_output_needs_overwrite(folder, tmp_path):
    src = open_recording(folder)
    write_recording(src, tmp_path / "a.bag", "rosbag1")
    with pytest.raises(OutputError, match="already exists; pass --overwrite"):
        write_recording(src, tmp_path / "a.bag", "rosbag1")
    write_recording(src, tmp_path / "a.bag", "rosbag1", overwrite=True)
    assert open_recording(tmp_path / "a.bag").sensors == SIM_SENSORS


# ---------------------------------------------------------------------- hand-written bags
@pytest.mark.parametrize("fmt", ["rosbag1", "rosbag2", "mcap"])
def test_encodings_are_converted_to_rgb_gray_and_native_uint16(tmp_path, fmt):
    b = BagBuilder(tmp_path / ("x.bag" if fmt == "rosbag1" else "x"), fmt)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    gray = rng.integers(0, 256, (6, 8), dtype=np.uint8)
    counts = rng.integers(0, 65535, (5, 7), dtype=np.uint16)
    b.image("/stereo/left/image_raw", T0, rgb[:, :, ::-1], "bgr8", step=8 * 3 + 4)  # padded rows
    b.image("/stereo/right/image_raw", T0, gray, "mono8")
    b.image("/thermal/image_raw", T0, counts, "16UC1", bigendian=True)
    rec = BagRecording(b.close())
    pair = next(rec.stereo_pairs())
    assert np.array_equal(pair.left.load(), rgb)
    assert np.array_equal(pair.right.load(), gray)
    th = next(rec.thermal_frames()).counts.load()
    assert th.dtype == np.uint16 and th.dtype.byteorder in ("=", "<") and np.array_equal(th, counts)


def test_visnir_lines_are_bands_by_pixels_images_in_reflectance_times_10000_or_float(tmp_path, rig):
    b = BagBuilder(tmp_path / "v.bag")
    refl = np.random.default_rng(1).random((64, 16))
    dn = np.rint(refl * 10000).astype(np.uint16)
    b.image("/visnir/line", T0, dn.T, "mono16")
    b.image("/visnir/line", T0 + 1000, refl.T.astype(np.float32), "32FC1")
    rec = BagRecording(b.close(), rig)
    lines = list(rec.visnir_lines())
    assert [ln.t_ns for ln in lines] == [T0 + rig.clock_offset_ns("visnir"), T0 + 1000 + rig.clock_offset_ns("visnir")]
    assert lines[0].reflectance.shape == (64, 16) and lines[0].reflectance.dtype == np.float32
    assert np.allclose(lines[0].reflectance, refl, atol=0.5e-4)
    assert np.allclose(lines[1].reflectance, refl, atol=1e-7)
    assert np.array_equal(rec.visnir_wavelengths_nm(), rig.visnir.wavelengths_nm)


def test_a_topic_with_an_unknown_encoding_is_skipped_and_reported_by_topic_and_encoding(tmp_path):
    b = BagBuilder(tmp_path / "e.bag")
    img = np.zeros((4, 4, 3), np.uint8)
    for i in range(3):
        b.image("/stereo/left/image_raw", T0 + i * PERIOD, img, "rgb8")
        b.image("/stereo/right/image_raw", T0 + i * PERIOD, img[:, :, 0], "bayer_rggb8" if i == 1 else "mono8")
    rec = BagRecording(b.close())
    skips = [i for i in rec.issues if i.kind is StampIssueKind.SKIPPED]
    assert len(skips) == 1 and not skips[0].is_error
    assert "/stereo/right/image_raw" in str(skips[0]) and "bayer_rggb8" in str(skips[0])
    assert skips[0].stream == "right" and skips[0].index == 2
    assert len(list(rec.stereo_pairs())) == 2  # the left image without its partner is reported as unpaired
    assert any(i.kind is StampIssueKind.UNPAIRED for i in rec.issues)
    assert [s.count for s in rec.summary() if s.name == "right"] == [2]


def test_an_image_whose_data_does_not_match_its_size_is_skipped_and_reported(tmp_path):
    b = BagBuilder(tmp_path / "s_ros2", "rosbag2")
    img = np.zeros((4, 6), np.uint16)
    b.image("/thermal/image_raw", T0, img, "mono16")
    b.image("/thermal/image_raw", T0 + PERIOD, img, "mono16", data=np.zeros(10, np.uint8))  # truncated data
    b.image("/thermal/image_raw", T0 + 2 * PERIOD, np.zeros((5, 6), np.uint16), "mono16")  # other size
    rec = BagRecording(b.close())
    details = [str(i) for i in rec.issues if i.kind is StampIssueKind.SKIPPED]
    assert len(details) == 2
    assert "10 bytes does not hold a 6x4 mono16 image" in details[0]
    assert "differs from the topic's first image (6x4 px)" in details[1]
    assert [f.t_ns for f in rec.thermal_frames()] == [T0]


@pytest.mark.parametrize(("fmt", "name"), [("rosbag1", "t.bag"), ("mcap", "t.mcap")])
def test_a_truncated_bag_is_a_clear_recording_error(folder, tmp_path, fmt, name):
    bag = write_recording(open_recording(folder), tmp_path / name, fmt)
    data = bag.read_bytes()
    bag.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match=r"t\.(bag|mcap): cannot (open|read) bag .*(truncated|complete)"):
        BagRecording(bag)


def test_a_file_that_is_not_a_bag_is_a_recording_error(tmp_path):
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all" * 10)
    with pytest.raises(RecordingError, match="cannot open bag"):
        open_recording(tmp_path / "junk.bag")


def test_compressed_images_decode_lazily_to_rgb(tmp_path):
    b = BagBuilder(tmp_path / "c.bag")
    rgb = np.random.default_rng(2).integers(0, 256, (8, 10, 3), dtype=np.uint8)
    ok, png = cv2.imencode(".png", rgb[:, :, ::-1])
    assert ok
    T = b.ts.types
    for side in ("left", "right"):
        b.add(
            f"/{side}/image/compressed",
            "sensor_msgs/msg/CompressedImage",
            T0,
            T["sensor_msgs/msg/CompressedImage"](header=b.header(T0), format="png", data=png.reshape(-1)),
        )
    b.add(
        "/left/junk/compressed",
        "sensor_msgs/msg/CompressedImage",
        T0,
        T["sensor_msgs/msg/CompressedImage"](header=b.header(T0), format="png", data=np.zeros(0, np.uint8)),
    )
    rec = BagRecording(b.close(), topics=BagTopics(left="/left/image/compressed"))
    pair = next(rec.stereo_pairs())
    assert pair.left.array is None  # not decoded until asked
    assert np.array_equal(pair.left.load(), rgb) and np.array_equal(pair.right.load(), rgb)


def test_stereo_camera_info_seeds_a_rig_when_none_is_given(folder, tmp_path, rig):
    bag = write_recording(open_recording(folder), tmp_path / "ci.bag", "rosbag1")
    (tmp_path / "ci.bag.rig.yaml").unlink()
    # Drop the embedded rig: rewrite the bag without /groundmap/meta.
    from rosbags.highlevel import AnyReader

    plain = tmp_path / "plain.bag"
    with AnyReader([bag]) as r, Writer1(plain) as w:
        conns = {}
        for c in r.connections:
            if c.topic != "/groundmap/meta":
                conns[c.id] = w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
        for c, t, raw in r.messages():
            if c.id in conns:
                w.write(conns[c.id], t, raw)
    rec = BagRecording(plain)
    assert rec.rig is not None and rec.rig.stereo is not None and rec.rig.thermal is None
    assert np.allclose(rec.rig.stereo.right_from_left, rig.stereo.right_from_left, atol=1e-9)
    assert np.allclose(rec.rig.stereo.left.K, rig.stereo.left.K)
    assert np.allclose(rec.rig.stereo.right.dist, rig.stereo.right.dist)
    assert rec.camera_infos["thermal_info"].size_px == rig.thermal.camera.size_px


def test_imu_orientation_is_used_only_when_its_covariance_is_not_minus_one(tmp_path):
    for quat, name in (((0.0, 0.0, 0.0, 1.0), "q.bag"), (None, "noq.bag")):
        b = BagBuilder(tmp_path / name)
        for i in range(4):
            b.imu("/imu/data", T0 + i * 1000, quat)
        imu = BagRecording(b.close()).imu()
        assert imu is not None and len(imu) == 4 and np.allclose(imu.gyro_radps[0], [0.1, 0.2, 0.3])
        if quat is None:
            assert imu.quat_wxyz is None
        else:
            assert np.allclose(imu.quat_wxyz, [[1.0, 0.0, 0.0, 0.0]] * 4)


def test_pose_stamped_is_read_as_external_odometry(tmp_path):
    b = BagBuilder(tmp_path / "p_mcap", "mcap")
    for i in range(3):
        b.pose("/vehicle/pose", T0 + i * PERIOD, (1.0 * i, 2.0, 0.0))
    odo = BagRecording(b.close()).odometry()
    assert odo is not None and np.allclose(odo.world_from_body[:, :3, 3], [[0, 2, 0], [1, 2, 0], [2, 2, 0]])


def test_zero_header_stamps_are_refused_with_a_hint_and_read_with_receive_time(tmp_path):
    b = BagBuilder(tmp_path / "z.bag")
    for i in range(3):
        b.image("/thermal/image_raw", T0 + i * PERIOD, np.zeros((2, 2), np.uint16), "mono16", stamp_ns=0)
    path = b.close()
    with pytest.raises(StampError, match=r"duplicate.*stamps='receive' \(--stamps receive\)"):
        BagRecording(path)
    rec = BagRecording(path, stamps="receive")
    assert [f.t_ns for f in rec.thermal_frames()] == [T0, T0 + PERIOD, T0 + 2 * PERIOD]


def test_receive_time_replaces_the_header_stamp_on_request(tmp_path):
    b = BagBuilder(tmp_path / "r.bag")
    b.image("/thermal/image_raw", T0, np.zeros((2, 2), np.uint16), "mono16", t_recv=T0 + 5_000_000)
    path = b.close()
    assert next(BagRecording(path).thermal_frames()).t_ns == T0
    assert next(BagRecording(path, stamps="receive").thermal_frames()).t_ns == T0 + 5_000_000


def test_header_order_not_log_order_sets_the_merge_order(tmp_path):
    # Images logged 50 ms late: the IMU sample stamped between them must come out between them.
    b = BagBuilder(tmp_path / "o.bag")
    b.image("/thermal/image_raw", T0, np.zeros((2, 2), np.uint16), "mono16", t_recv=T0 + 50_000_000)
    b.imu("/imu/data", T0 + 10_000_000, None)
    b.image("/thermal/image_raw", T0 + 20_000_000, np.zeros((2, 2), np.uint16), "mono16", t_recv=T0 + 70_000_000)
    msgs = list(BagRecording(b.close()).messages())
    assert [type(m).__name__ for m in msgs] == ["ThermalFrame", "ImuSample", "ThermalFrame"]


# ---------------------------------------------------------------------- topic mapping
def test_topics_are_guessed_from_types_and_names():
    types = {
        "/zed/left/image_raw": "sensor_msgs/msg/Image",
        "/zed/right/image_raw": "sensor_msgs/msg/Image",
        "/zed/left/camera_info": "sensor_msgs/msg/CameraInfo",
        "/optris/thermal_image": "sensor_msgs/msg/Image",
        "/specim/visnir": "sensor_msgs/msg/Image",
        "/xsens/imu": "sensor_msgs/msg/Imu",
        "/odom": "nav_msgs/msg/Odometry",
        "/tf": "tf2_msgs/msg/TFMessage",
    }
    t = guess_topics(types)
    assert (t.left, t.right, t.thermal, t.visnir, t.imu, t.odometry) == (
        "/zed/left/image_raw",
        "/zed/right/image_raw",
        "/optris/thermal_image",
        "/specim/visnir",
        "/xsens/imu",
        "/odom",
    )
    assert t.left_info == "/zed/left/camera_info" and t.right_info is None


def test_an_ambiguous_guess_lists_the_candidates_and_the_option_to_choose(tmp_path):
    types = {"/a/left/image_raw": "sensor_msgs/msg/Image", "/b/left/image_raw": "sensor_msgs/msg/Image"}
    with pytest.raises(
        ConfigError,
        match=r"left stream: candidates /a/left/image_raw, /b/left/image_raw; "
        r"choose one with --topic left=TOPIC",
    ):
        guess_topics(types)
    assert guess_topics(types, BagTopics(left="/b/left/image_raw")).left == "/b/left/image_raw"
    assert guess_topics(types, guess=False) == BagTopics()
    imus = {"/imu/a": "sensor_msgs/msg/Imu", "/imu/b": "sensor_msgs/msg/Imu"}
    with pytest.raises(ConfigError, match="imu stream: candidates /imu/a, /imu/b"):
        guess_topics(imus)


def test_a_given_topic_must_exist_and_have_a_usable_type():
    types = {"/imu": "sensor_msgs/msg/Imu"}
    with pytest.raises(ConfigError, match="'/cam' given for left is not in the bag"):
        guess_topics(types, BagTopics(left="/cam"))
    with pytest.raises(ConfigError, match="given for left has type sensor_msgs/msg/Imu"):
        guess_topics(types, BagTopics(left="/imu"))
    with pytest.raises(ConfigError, match="expected ROLE=TOPIC"):
        BagTopics.parse(["left"])
    with pytest.raises(ConfigError, match="unknown role 'lidar'"):
        BagTopics.parse(["lidar=/x"])
    assert BagTopics.parse(["left=/l", "imu=/i"]) == BagTopics(left="/l", imu="/i")


def test_the_source_is_guessed_from_the_path(folder, tmp_path):
    bag, _ = _stereo_bag(tmp_path / "s.bag")
    write_recording(open_recording(folder), tmp_path / "r2", "rosbag2")
    assert guess_source(folder) == "folder"
    assert guess_source(bag) == "bag"
    assert guess_source(tmp_path / "r2") == "bag" and guess_source(tmp_path / "r2" / "r2.db3") == "bag"
    assert open_recording(tmp_path / "r2" / "r2.db3").rig is not None  # rig.yaml of the enclosing bag folder
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(RecordingError, match="not a recording groundmap can read"):
        open_recording(tmp_path / "notes.txt")
    with pytest.raises(ConfigError, match="unknown source 'lidar'"):
        open_recording(folder, source="lidar")


# ---------------------------------------------------------------------- command line
def test_convert_and_info_run_end_to_end_on_every_format(folder, tmp_path, capsys):
    for fmt, name in FORMATS:
        assert main(["convert", str(folder), str(tmp_path / name), "--format", fmt]) == 0
        assert "wrote" in capsys.readouterr().out
        assert main(["info", str(tmp_path / name), "--json"]) == 0
        out = capsys.readouterr().out
        assert '"stereo_pairs": 3' in out and '"/thermal/image_raw"' in out
    assert main(["convert", str(tmp_path / "run.bag"), str(tmp_path / "back"), "-f", "folder"]) == 0
    assert open_recording(tmp_path / "back").sensors == SIM_SENSORS


def test_convert_reports_bad_options_in_one_line(folder, tmp_path, capsys):
    bag, _ = _stereo_bag(tmp_path / "s.bag")
    assert main(["convert", str(folder), str(tmp_path / "o.bag"), "-f", "rosbag1", "--topic", "left=/x"]) == 1
    assert "apply to bag inputs only" in capsys.readouterr().err
    assert main(["convert", str(bag), str(tmp_path / "o"), "--topic", "left=/nope"]) == 1
    assert "'/nope' given for left is not in the bag" in capsys.readouterr().err
    assert main(["convert", str(bag), str(tmp_path / "o"), "--stamps", "sometimes"]) == 1
    assert "expected 'header' or 'receive'" in capsys.readouterr().err


def test_the_cli_format_choices_are_the_writer_formats():
    from groundmap.cli.convert import OutputFormat

    assert [f.value for f in OutputFormat] == [f.value for f in BagFormat]


def test_one_right_image_can_pair_with_two_left_images_and_unused_images_are_not_kept(tmp_path):
    b = BagBuilder(tmp_path / "shared.bag")
    imgs = [np.full((2, 3), v, np.uint8) for v in range(4)]
    b.image("/left/image_raw", T0, imgs[0], "mono8")
    b.image("/right/image_raw", T0 + 1_000_000, imgs[1], "mono8")
    b.image("/left/image_raw", T0 + 2_000_000, imgs[2], "mono8")
    b.image("/right/image_raw", T0 + 900_000_000, imgs[3], "mono8")  # no partner
    rec = BagRecording(b.close())
    pairs = list(rec.stereo_pairs())
    assert [p.t_ns for p in pairs] == [T0, T0 + 2_000_000]
    assert [int(p.left.load()[0, 0]) for p in pairs] == [0, 2]
    assert [int(p.right.load()[0, 0]) for p in pairs] == [1, 1]


def test_a_bag_without_usable_topics_lists_what_it_has(tmp_path):
    b = BagBuilder(tmp_path / "tf.bag")
    b.add("/chatter", "std_msgs/msg/String", T0, b.ts.types["std_msgs/msg/String"](data="hi"))
    with pytest.raises(RecordingError, match=r"no topic groundmap can use \(topics: /chatter \(std_msgs/msg/String\)"):
        BagRecording(b.close())


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(1, 9),
    w=st.integers(1, 9),
    pad=st.integers(0, 7),
    enc=st.sampled_from(["rgb8", "bgr8", "rgba8", "mono8", "mono16", "16UC1"]),
    big=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_decode_image_recovers_any_size_padding_byte_order_and_channel_order(h, w, pad, enc, big, seed):
    from types import SimpleNamespace

    from groundmap.io.bag import COLOUR_ENCODINGS, COUNT_ENCODINGS, decode_image

    rng = np.random.default_rng(seed)
    if enc in ("mono16", "16UC1"):
        want = rng.integers(0, 65536, (h, w), dtype=np.uint16)
        stored = want.astype(">u2" if big else "<u2")
    else:
        ch = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "mono8": 1}[enc]
        stored = rng.integers(0, 256, (h, w, ch) if ch > 1 else (h, w), dtype=np.uint8)
        want = stored[:, :, 2::-1] if enc == "bgr8" else (stored[:, :, :3] if ch == 4 else stored)
    rows = stored.reshape(h, -1).view(np.uint8)
    buf = np.zeros((h, rows.shape[1] + pad), np.uint8)
    buf[:, : rows.shape[1]] = rows
    msg = SimpleNamespace(
        encoding=enc, is_bigendian=int(big), height=h, width=w, step=buf.shape[1], data=buf.reshape(-1)
    )
    got = decode_image(msg, {**COLOUR_ENCODINGS, **COUNT_ENCODINGS})
    assert got.dtype == want.dtype.newbyteorder("=") and got.shape == want.shape and got.flags.writeable
    assert np.array_equal(got, want)


def test_visnir_lines_without_wavelengths_cannot_become_a_folder(tmp_path):
    b = BagBuilder(tmp_path / "v.bag")
    b.image("/visnir/line", T0, np.zeros((4, 8), np.uint16), "mono16")
    rec = BagRecording(b.close())
    assert rec.visnir_wavelengths_nm() is None
    with pytest.raises(RecordingError, match="VIS-NIR lines without wavelengths: give a rig with a visnir section"):
        write_recording(rec, tmp_path / "out", "folder")
    assert not (tmp_path / "out").exists()


def test_convert_lenient_reports_bad_stamps_and_converts_anyway(tmp_path, capsys):
    b = BagBuilder(tmp_path / "d.bag")
    for t in (T0, T0, T0 + PERIOD):  # a duplicated stamp
        b.imu("/imu/data", t, None)
    bag = b.close()
    assert main(["convert", str(bag), str(tmp_path / "o")]) == 1
    assert "duplicate" in capsys.readouterr().err
    assert main(["convert", str(bag), str(tmp_path / "o"), "--lenient"]) == 0
    assert "warning: imu: duplicate" in capsys.readouterr().err
    assert len(open_recording(tmp_path / "o", strict=False).imu()) == 3


def test_a_simulated_runs_truth_travels_into_folder_outputs_but_not_beside_bag_files(folder, tmp_path):
    (folder / "truth").mkdir()
    (folder / "truth" / "trajectory.csv").write_text("#t\n1\n")
    src = open_recording(folder)
    ros2 = write_recording(src, tmp_path / "r2", "rosbag2")
    assert (ros2 / "truth" / "trajectory.csv").read_text() == "#t\n1\n"
    back = write_recording(open_recording(ros2), tmp_path / "back", "folder")
    assert (back / "truth" / "trajectory.csv").read_text() == "#t\n1\n"
    bag = write_recording(src, tmp_path / "f.bag", "rosbag1")
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("f.")) == ["f.bag", "f.bag.rig.yaml"]
    assert open_recording(bag).sensors == SIM_SENSORS


def test_non_finite_imu_samples_are_skipped_and_reported(tmp_path):
    b = BagBuilder(tmp_path / "nan.bag")
    for i in range(3):
        b.imu("/imu/data", T0 + i * 1000, None)
    T = b.ts.types
    v = T["geometry_msgs/msg/Vector3"]
    cov = np.full(9, -1.0)
    b.add(
        "/imu/data",
        "sensor_msgs/msg/Imu",
        T0 + 5000,
        T["sensor_msgs/msg/Imu"](
            header=b.header(T0 + 5000),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=cov,
            angular_velocity=v(x=float("nan"), y=0.0, z=0.0),
            angular_velocity_covariance=cov,
            linear_acceleration=v(x=0.0, y=0.0, z=9.81),
            linear_acceleration_covariance=cov,
        ),
    )
    rec = BagRecording(b.close())
    assert len(rec.imu()) == 3 and np.all(np.isfinite(rec.imu().gyro_radps))
    assert any("1 message(s) with non-finite values skipped" in str(i) for i in rec.issues)


def test_visnir_lines_that_do_not_match_the_rig_are_refused_with_both_shapes(tmp_path, rig):
    b = BagBuilder(tmp_path / "v.bag")
    b.image("/visnir/line", T0, np.zeros((64, 16), np.uint16), "mono16")  # pixels x bands: the wrong way round
    with pytest.raises(
        RecordingError,
        match=r"are 64 bands x 16 pixels but the rig's visnir section has 16 "
        r"wavelengths and 64 pixels",
    ):
        BagRecording(b.close(), rig)


def test_simulate_writes_its_recording_straight_to_a_bag(tmp_path):
    from groundmap.cli.main import main
    from groundmap.io import open_recording

    out = tmp_path / "sim.bag"
    assert main(["simulate", str(out), "--duration-s", "0.5", "--format", "rosbag1", "-q"]) == 0
    assert out.is_file() and not (tmp_path / "sim.bag.simulated").exists()
    rec = open_recording(out)
    assert len(list(rec.stereo_pairs())) >= 3 and rec.imu() is not None and rec.rig is not None
