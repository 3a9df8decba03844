"""Writing bags: ROS 1 ``.bag``, ROS 2 bag folders with sqlite3 or MCAP storage (rosbags' writers, no ROS
installation). :func:`write_bag` writes the messages; :func:`groundmap.io.convert.write_recording` chooses the
format, the output name and the rig file beside it."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt
import yaml
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag1 import WriterError as WriterError1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.rosbag2 import WriterError as WriterError2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from groundmap.errors import ConfigError, RecordingError
from groundmap.geometry import invert, pose_from_transform
from groundmap.io.bag.decode import (
    COVARIANCE_DIAGONAL_KNOWN,
    COVARIANCE_KNOWN,
    COVARIANCE_UNKNOWN,
    FIX_NAVSAT_STATUS,
)
from groundmap.io.bag.tf import TF_MESSAGE
from groundmap.io.bag.topics import (
    CAMERA_INFO,
    IMAGE,
    IMU,
    META_TOPIC,
    NAVSATFIX,
    ODOMETRY,
    STRING,
    BagTopics,
    Role,
)
from groundmap.io.base import VISNIR_REFLECTANCE_SCALE, Recording, nominal_rates, sensor_clock_ns
from groundmap.rig import CameraModel, CameraModelName, Rig
from groundmap.types import (
    FixType,
    FloatArray,
    GnssFix,
    ImuSample,
    Message,
    PoseSample,
    StereoPair,
    ThermalFrame,
    VisNirLine,
)

if TYPE_CHECKING:
    from rosbags.interfaces import Connection
    from rosbags.typesys.store import Typestore


# The tf frames groundmap writes: the vehicle and, under it on /tf_static, each sensor (REP-105 / REP-103 names).
VEHICLE_FRAME = "base_link"
LEFT_FRAME = "left_camera_optical"
RIGHT_FRAME = "right_camera_optical"
THERMAL_FRAME = "thermal_camera_optical"
IMU_FRAME = "imu"
GNSS_FRAME = "gnss"  # the antenna's phase centre (the reader also finds gps, navsat_link, ...)
TF_STATIC_TOPIC = "/tf_static"


class BagFormat(StrEnum):
    """Output formats of :func:`write_recording` (``--format`` on the command line)."""

    FOLDER = "folder"  # the recording folder (docs/recording-format.md)
    ROSBAG1 = "rosbag1"  # one ROS 1 ``.bag`` file
    ROSBAG2 = "rosbag2"  # a ROS 2 bag folder with sqlite3 (``.db3``) storage
    MCAP = "mcap"  # a ROS 2 bag folder with MCAP storage; OUT ending in ``.mcap`` -> that single file


class _BagSink:
    """Builds ROS messages with the right typestore and writes them to a rosbags writer."""

    def __init__(self, path: Path, fmt: BagFormat) -> None:
        self.ros1 = fmt is BagFormat.ROSBAG1
        self.ts: Typestore = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        self.path = path
        if self.ros1:
            self.w1 = Writer1(path)
            self.w1.open()
        else:
            plugin = StoragePlugin.MCAP if fmt is BagFormat.MCAP else StoragePlugin.SQLITE3
            self.w2 = Writer2(path, version=9, storage_plugin=plugin)
            self.w2.open()
        self.conns: dict[str, Connection] = {}
        self.seq: dict[str, int] = {}
        if TF_MESSAGE not in self.ts.types:  # rosbags' ROS 1 store lacks tf2_msgs: its one-line definition
            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF_MESSAGE))
        T = self.ts.types
        self.Time, self.Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]

    def header(self, topic: str, t_ns: int, frame_id: str) -> Any:
        if t_ns < 0 and self.ros1:
            raise RecordingError(f"stamp {t_ns} ns is negative; ROS 1 times are unsigned", self.path)
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        stamp = self.Time(sec=sec, nanosec=nsec)
        if self.ros1:
            n = self.seq[topic] = self.seq.get(topic, -1) + 1
            return self.Header(seq=n, stamp=stamp, frame_id=frame_id)
        return self.Header(stamp=stamp, frame_id=frame_id)

    def write(self, topic: str, msgtype: str, t_ns: int, msg: Any) -> None:
        if topic not in self.conns:
            if self.ros1:
                self.conns[topic] = self.w1.add_connection(topic, msgtype, typestore=self.ts)
            else:
                self.conns[topic] = self.w2.add_connection(topic, msgtype, typestore=self.ts)
        if self.ros1:
            self.w1.write(self.conns[topic], max(int(t_ns), 0), self.ts.serialize_ros1(msg, msgtype))
        else:
            self.w2.write(self.conns[topic], max(int(t_ns), 0), self.ts.serialize_cdr(msg, msgtype))

    def image(self, topic: str, t_ns: int, frame_id: str, img: npt.NDArray[Any], encoding: str | None = None) -> None:
        a = np.ascontiguousarray(img)
        if encoding is None:
            encoding = {("u1", 3): "rgb8", ("u1", 2): "mono8", ("u2", 2): "mono16", ("f4", 2): "32FC1"}.get(
                (a.dtype.str[1:], a.ndim), ""
            )
            if not encoding:
                raise RecordingError(f"cannot write image of shape {a.shape} dtype {a.dtype} to {topic}", self.path)
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        data = np.frombuffer(a.tobytes(), dtype=np.uint8)
        msg = self.ts.types[IMAGE](
            header=self.header(topic, t_ns, frame_id),
            height=a.shape[0],
            width=a.shape[1],
            encoding=encoding,
            is_bigendian=0,
            step=data.size // a.shape[0],
            data=data,
        )
        self.write(topic, IMAGE, t_ns, msg)

    def camera_info(self, topic: str, t_ns: int, frame_id: str, cam: CameraModel, R: FloatArray, P: FloatArray) -> None:
        Roi = self.ts.types["sensor_msgs/msg/RegionOfInterest"]
        dm = (
            "equidistant"
            if cam.model is CameraModelName.PINHOLE_EQUI
            else ("rational_polynomial" if cam.dist.size == 8 else "plumb_bob")
        )
        mats = {"d": cam.dist.astype(np.float64), "k": cam.K.reshape(-1), "r": R.reshape(-1), "p": P.reshape(-1)}
        if self.ros1:
            mats = {k.upper(): v for k, v in mats.items()}
        msg = self.ts.types[CAMERA_INFO](
            header=self.header(topic, t_ns, frame_id),
            height=cam.height_px,
            width=cam.width_px,
            distortion_model=dm,
            binning_x=0,
            binning_y=0,
            roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            **mats,
        )
        self.write(topic, CAMERA_INFO, t_ns, msg)

    def tf_static(self, t_ns: int, parent: str, children: dict[str, FloatArray]) -> None:
        """One ``/tf_static`` message: ``parent -> child`` for each ``child: parent_from_child`` (4x4)."""
        T = self.ts.types
        transforms = []
        for child, M in children.items():
            p, q = pose_from_transform(np.asarray(M, dtype=np.float64))
            transforms.append(
                T["geometry_msgs/msg/TransformStamped"](
                    header=self.header(TF_STATIC_TOPIC, t_ns, parent),
                    child_frame_id=child,
                    transform=T["geometry_msgs/msg/Transform"](
                        translation=_vec(self.ts, p),
                        rotation=T["geometry_msgs/msg/Quaternion"](
                            x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])
                        ),
                    ),
                )
            )
        self.write(TF_STATIC_TOPIC, TF_MESSAGE, t_ns, T[TF_MESSAGE](transforms=transforms))

    def close(self) -> None:
        if self.ros1:
            self.w1.close()
        else:
            self.w2.close()

    def abort(self) -> None:
        try:
            if self.ros1:
                self.w1.abort()
            else:
                self.w2.abort()
        except Exception as err:  # the partial output is removed by the caller anyway
            del err


def _stereo_infos(rig: Rig) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None:
    """ROS stereo CameraInfo R1, P1, R2, P2 (rectification of the raw pair), radtan models only."""
    st = rig.stereo
    if (
        st is None
        or st.left.model is not CameraModelName.PINHOLE_RADTAN
        or st.right.model is not CameraModelName.PINHOLE_RADTAN
    ):
        return None
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        st.left.K,
        st.left.dist,
        st.right.K,
        st.right.dist,
        st.left.size_px,
        st.right_from_left[:3, :3],
        st.right_from_left[:3, 3],
        alpha=0,
    )
    return np.asarray(R1), np.asarray(P1), np.asarray(R2), np.asarray(P2)


def rig_frames(rig: Rig) -> dict[str, FloatArray]:
    """The rig's sensor frames as ``/tf_static`` children of :data:`VEHICLE_FRAME`: ``vehicle_from_frame`` each."""
    frames: dict[str, FloatArray] = {LEFT_FRAME: rig.vehicle_from_left}
    if rig.stereo is not None:
        frames[RIGHT_FRAME] = rig.vehicle_from_left @ invert(rig.stereo.right_from_left)
    if rig.thermal is not None:
        frames[THERMAL_FRAME] = rig.vehicle_from_left @ invert(rig.thermal.thermal_from_left)
    if rig.imu is not None:
        frames[IMU_FRAME] = rig.imu.vehicle_from_imu
    if rig.gnss is not None:
        frames[GNSS_FRAME] = rig.gnss.vehicle_from_gnss
    return frames


def write_bag(
    recording: Recording,
    path: Path,
    fmt: BagFormat,
    topics: BagTopics,
    progress: Callable[[int], None] | None,
    *,
    meta: bool = True,
) -> None:
    """Write every message of ``recording`` to a new bag at ``path`` (a ``.bag`` file for ROS 1, a bag folder
    otherwise), with the ``/groundmap/meta`` message first (unless ``meta`` is False: a bag as a ROS driver would
    record it, whose rig is only in CameraInfo and /tf_static), the rig's frames on ``/tf_static`` and
    ``CameraInfo`` beside the images; stamps on each sensor's own clock. The caller
    (:func:`groundmap.io.convert.write_recording`) names and places the output."""
    try:
        sink = _BagSink(path, fmt)
    except (WriterError1, WriterError2, OSError) as err:
        raise RecordingError(f"cannot create bag ({err})", path) from err
    rig = recording.rig
    wl = recording.visnir_wavelengths_nm()
    tp = topics
    try:
        doc: dict[str, Any] = {"groundmap_meta": 1, "topics": tp.as_dict()}
        if rates := nominal_rates(recording):
            doc["nominal_rates_hz"] = rates
        if rig is not None:
            doc["rig"] = rig.to_dict()
        if wl is not None:
            doc["visnir_wavelengths_nm"] = [float(w) for w in wl]
        msgs = recording.messages()
        first = next(msgs, None)
        t0 = 0 if first is None else sensor_clock_ns(recording, first.sensor, first.t_ns)
        if meta:
            sink.write(META_TOPIC, STRING, t0, sink.ts.types[STRING](data=yaml.safe_dump(doc, sort_keys=False)))
        if rig is not None:
            sink.tf_static(t0, VEHICLE_FRAME, rig_frames(rig))
        infos = _stereo_infos(rig) if rig is not None else None
        for n, m in enumerate(_chain(first, msgs), start=1):
            t = sensor_clock_ns(recording, m.sensor, m.t_ns)
            if isinstance(m, StereoPair):
                sink.image(_topic(tp, "left"), t, LEFT_FRAME, m.left.load())
                sink.image(_topic(tp, "right"), t, RIGHT_FRAME, m.right.load())
                if rig is not None and rig.stereo is not None:
                    st = rig.stereo
                    R1, P1, R2, P2 = (
                        infos
                        if infos is not None
                        else (np.eye(3), np.c_[st.left.K, np.zeros(3)], np.eye(3), np.c_[st.right.K, np.zeros(3)])
                    )
                    if tp.left_info:
                        sink.camera_info(tp.left_info, t, LEFT_FRAME, st.left, R1, P1)
                    if tp.right_info:
                        sink.camera_info(tp.right_info, t, RIGHT_FRAME, st.right, R2, P2)
            elif isinstance(m, ThermalFrame):
                counts = m.counts.load()
                if counts.dtype != np.uint16:
                    raise RecordingError(f"thermal frame {m.index} is {counts.dtype}, expected uint16 counts", path)
                sink.image(_topic(tp, "thermal"), t, THERMAL_FRAME, counts, "mono16")
                if rig is not None and rig.thermal is not None and tp.thermal_info:
                    cam = rig.thermal.camera
                    sink.camera_info(tp.thermal_info, t, THERMAL_FRAME, cam, np.eye(3), np.c_[cam.K, np.zeros(3)])
            elif isinstance(m, VisNirLine):
                dn = np.clip(np.rint(np.asarray(m.reflectance, np.float64) * VISNIR_REFLECTANCE_SCALE), 0, 65535)
                sink.image(_topic(tp, "visnir"), t, "visnir", np.ascontiguousarray(dn.T.astype(np.uint16)), "mono16")
            elif isinstance(m, PoseSample):
                _write_pose(sink, _topic(tp, "odometry"), t, m.world_from_vehicle)
            elif isinstance(m, ImuSample):
                _write_imu(sink, _topic(tp, "imu"), t, m.gyro_radps, m.accel_mps2, m.quat_wxyz)
            elif isinstance(m, GnssFix):
                _write_navsatfix(sink, _topic(tp, "gnss"), t, m)
            # wheel samples are not written to bags yet (issue 20 adds their topic)
            if progress is not None:
                progress(n)
        sink.close()
    except BaseException:
        sink.abort()
        raise


def _topic(topics: BagTopics, role: str) -> str:
    value = topics.get(Role(role))
    if not value:
        raise ConfigError(f"the recording has {role} data but the output topics give no {role} topic")
    return value


def _chain(first: Message | None, rest: Iterator[Message]) -> Iterator[Message]:
    if first is not None:
        yield first
    yield from rest


def _vec(ts: Typestore, v: Sequence[float] | FloatArray) -> Any:
    return ts.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _write_imu(
    sink: _BagSink, topic: str, t_ns: int, gyro: FloatArray, accel: FloatArray, quat_wxyz: FloatArray | None
) -> None:
    T = sink.ts.types
    q = (1.0, 0.0, 0.0, 0.0) if quat_wxyz is None else tuple(float(x) for x in quat_wxyz)
    cov_q = np.zeros(9)
    if quat_wxyz is None:
        cov_q[0] = -1.0  # REP-145: no orientation estimate
    msg = T[IMU](
        header=sink.header(topic, t_ns, IMU_FRAME),
        orientation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
        orientation_covariance=cov_q,
        angular_velocity=_vec(sink.ts, gyro),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=_vec(sink.ts, accel),
        linear_acceleration_covariance=np.zeros(9),
    )
    sink.write(topic, IMU, t_ns, msg)


def _write_pose(sink: _BagSink, topic: str, t_ns: int, world_from_vehicle: FloatArray) -> None:
    T = sink.ts.types
    p, q = pose_from_transform(np.asarray(world_from_vehicle, dtype=np.float64))
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])),
    )
    twist = T["geometry_msgs/msg/Twist"](linear=_vec(sink.ts, np.zeros(3)), angular=_vec(sink.ts, np.zeros(3)))
    msg = T[ODOMETRY](
        header=sink.header(topic, t_ns, "world"),
        child_frame_id="vehicle",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )
    sink.write(topic, ODOMETRY, t_ns, msg)


def _write_navsatfix(sink: _BagSink, topic: str, t_ns: int, fix: GnssFix) -> None:
    """A ``sensor_msgs/NavSatFix``: status as :data:`groundmap.io.bag.decode.FIX_NAVSAT_STATUS` (rtk-float and
    rtk-fixed are both GBAS; the reader tells them apart by the covariance), the ENU covariance row-major, type
    DIAGONAL_KNOWN or KNOWN (UNKNOWN and zeros for a fix of type none, whose position is NaN)."""
    T = sink.ts.types
    cov = np.asarray(fix.covariance_enu_m2, dtype=np.float64).reshape(3, 3)
    fx = FixType(fix.fix)
    if fx is FixType.NONE:
        cov_type, cov = COVARIANCE_UNKNOWN, np.zeros((3, 3))
    else:
        cov_type = COVARIANCE_DIAGONAL_KNOWN if not np.any(cov - np.diag(np.diag(cov))) else COVARIANCE_KNOWN
    status = T["sensor_msgs/msg/NavSatStatus"](status=FIX_NAVSAT_STATUS[fx], service=1)  # SERVICE_GPS
    msg = T[NAVSATFIX](
        header=sink.header(topic, t_ns, GNSS_FRAME),
        status=status,
        latitude=float(fix.latitude_deg),
        longitude=float(fix.longitude_deg),
        altitude=float(fix.altitude_m),
        position_covariance=cov.reshape(-1).copy(),
        position_covariance_type=cov_type,
    )
    sink.write(topic, NAVSATFIX, t_ns, msg)
