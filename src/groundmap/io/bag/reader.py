"""ROS 1 (``.bag``), ROS 2 (``.db3`` / bag folder) and MCAP recordings: a source with the folder's reader interface
(:class:`groundmap.io.base.Recording`).

Reading needs no ROS installation: the pure-Python ``rosbags`` library parses the bags; message definitions come
from the bag itself (every format here embeds them). Conventions (docs/bags.md):

- stereo: two ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``sensor_msgs/CompressedImage`` topics,
  paired by nearest stamp within a tolerance, as in the folder source;
- thermal: ``sensor_msgs/Image`` mono16 / 16UC1 radiometric counts (or a PNG ``CompressedImage``);
- VIS-NIR: one ``sensor_msgs/Image`` per scan line, height = n_bands, width = n_pixels (a height-1 image is a
  one-band line); mono16 / 16UC1 hold reflectance x 10000, 32FC1 the reflectance fraction. Wavelengths come from
  the rig's ``visnir`` section, else from the ``/groundmap/meta`` topic groundmap writes;
- IMU: ``sensor_msgs/Imu``; the orientation is used when ``orientation_covariance[0] != -1`` (REP-145);
- external odometry: ``nav_msgs/Odometry`` or ``geometry_msgs/PoseStamped``, pose = ``world_from_vehicle``;
- GNSS: ``sensor_msgs/NavSatFix``; fix type from ``status.status`` (RTK float told from fixed by the covariance)
  and the ENU ``position_covariance`` by its ``position_covariance_type`` (:mod:`.decode`, docs/bags.md).

``t_ns`` of a message is its header stamp (or, with ``stamps="receive"``, the time the recorder logged it) plus the
rig's clock offset for that sensor, exactly as the folder source adds it to the stamps in ``data.csv``. A message
the source cannot use (unknown encoding, data size that does not match width x height) is skipped and reported in
:attr:`BagRecording.issues`; a bag that cannot be read at all raises :class:`RecordingError`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import heapq
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

import numpy as np
import numpy.typing as npt
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag1 import ReaderError as ReaderError1
from rosbags.rosbag2 import Reader as Reader2
from rosbags.rosbag2 import ReaderError as ReaderError2
from rosbags.serde import SerdeError

try:  # rosbags reads ROS 2 .db3 files through apsw (older releases through the standard library's sqlite3)
    from apsw import Error as _SqliteError
except ImportError:  # pragma: no cover - depends on the rosbags release
    from sqlite3 import Error as _SqliteError  # type: ignore[assignment]

from groundmap.errors import ConfigError, RecordingError, StampError
from groundmap.geometry import Trajectory, invert
from groundmap.io.bag.decode import (
    COLOUR_ENCODINGS,
    COUNT_ENCODINGS,
    VISNIR_ENCODINGS,
    SkipMessage,
    camera_model_from_info,
    check_compressed,
    decode_compressed,
    decode_image,
    decode_visnir,
    header_stamp_ns,
    image_layout,
    navsat_row,
    navsat_track,
    rect_from_raw,
    stereo_from_infos,
)
from groundmap.io.bag.tf import TF_MESSAGE, TF_TOPICS, TfTree
from groundmap.io.bag.topics import (
    CAMERA_INFO,
    COMPRESSED,
    META_TOPIC,
    ODOMETRY,
    ROLE_SENSOR,
    BagTopics,
    Role,
    find_rig_sidecar,
    guess_topics,
)
from groundmap.io.base import (
    DEFAULT_STEREO_TOLERANCE_NS,
    ImuLimits,
    StampIssue,
    StampIssueKind,
    StreamSummary,
    VisNirCube,
    imu_plausibility,
    odometry_trajectory,
    pair_stereo,
    pose_messages,
    rate_issues,
    stamp_issues,
)
from groundmap.io.gnss import GnssTrack
from groundmap.rig import CameraModel, GnssMount, ImuMount, Rig
from groundmap.types import (
    FloatArray,
    ImageRef,
    ImuSeries,
    Message,
    Sensor,
    StereoPair,
    ThermalFrame,
    VisNirLine,
)
from groundmap.yamlio import load_yaml

if TYPE_CHECKING:
    from rosbags.interfaces import Connection
    from rosbags.typesys.store import Typestore


# What the bag libraries raise on a damaged file (a corrupt ROS 2 database raised apsw's CorruptError raw;
# rosbags' ROS 1 reader asserts that a chunk's index and its message agree on the stamp).
_READ_ERRORS = (
    AnyReaderError,
    AssertionError,
    ReaderError1,
    ReaderError2,
    _SqliteError,
    OSError,
    ValueError,
    KeyError,
    EOFError,
    IndexError,
    OverflowError,
)


class _Openable(Protocol):
    def open(self) -> None: ...

    def close(self) -> None: ...


_R = TypeVar("_R", bound=_Openable)


#: tf frame names taken for the GNSS antenna when the NavSatFix frame_id is not in the tree (common driver and
#: URDF names), in this order.
GNSS_FRAMES = ("gnss", "gps", "navsat_link", "gnss_link", "gps_link", "gnss_antenna", "antenna")


class StampSource(StrEnum):
    """Which time a bag message is stamped with."""

    HEADER = "header"  # ``header.stamp``: when the sensor took the data (default)
    RECEIVE = "receive"  # the recorder's log time: for drivers that leave the header stamp at zero


@dataclass
class _Stream:
    role: Role
    topic: str
    msgtype: str
    t_ns: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    keep: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))  # per message in log order


@dataclass(frozen=True)
class _Pending:
    """A message known from the index (stamp, position in the log) but not read yet."""

    t_ns: int
    sensor: Sensor
    index: int
    parts: tuple[tuple[str, int], ...]  # (stream name, index of the message in the topic's log order)


class _Demux:
    """One pass over the image topics in log order, handing out messages by (stream, log index).

    Messages asked for later are held (deserialised) until taken; messages nobody asks for are not decoded.
    """

    def __init__(
        self, rec: BagRecording, reader: AnyReader | Reader1 | Reader2, uses: dict[str, dict[int, int]]
    ) -> None:
        self.rec = rec
        self.by_topic = {rec.streams[n].topic: n for n in uses}
        self.it = rec._raw(reader, self.by_topic)
        self.count = dict.fromkeys(uses, 0)
        self.uses = uses  # stream -> log index -> how many messages still need it
        self.held: dict[tuple[str, int], Any] = {}

    def take(self, name: str, n: int) -> Any:
        key = (name, n)
        while key not in self.held:
            try:
                conn, _, raw = next(self.it)
            except StopIteration:
                raise RecordingError(
                    f"topic {self.rec.streams[name].topic} ended before message {n + 1}: the bag "
                    "changed since it was opened",
                    self.rec.path,
                ) from None
            got = self.by_topic[conn.topic]
            m = self.count[got]
            self.count[got] += 1
            if m in self.uses[got]:
                self.held[(got, m)] = self.rec._deserialize(raw, conn)
        left = self.uses[name][n] = self.uses[name][n] - 1
        return self.held[key] if left > 0 else self.held.pop(key)


class BagRecording:
    """A ROS 1 / ROS 2 / MCAP bag opened for reading, with the reader interface of ``FolderRecording``.

    Opening reads the bag once (messages are deserialised, images are not converted) to map topics, collect
    stamps, check encodings and sizes, and load the IMU and odometry streams; iterating reads the image topics once
    more, in log order, and hands messages out in stamp order. ``rig``: an explicit rig wins, then
    ``find_rig_sidecar(path)``, then the rig embedded in the ``/groundmap/meta`` topic, then a stereo rig seeded
    from the left/right ``CameraInfo``.

    Raises :class:`RecordingError` for a missing, truncated or unreadable bag, :class:`ConfigError` for an
    ambiguous or wrong topic mapping, :class:`StampError` (``strict``) for out-of-order or duplicated stamps.
    """

    def __init__(
        self,
        path: str | Path,
        rig: Rig | None = None,
        *,
        strict: bool = True,
        topics: BagTopics | None = None,
        guess: bool = True,
        stamps: StampSource | str = StampSource.HEADER,
        stereo_tolerance_ns: int = DEFAULT_STEREO_TOLERANCE_NS,
        imu_limits: ImuLimits | None = None,
        vehicle_frame: str | None = None,
    ) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise RecordingError("bag does not exist", self.path)
        #: The tf frame taken for the vehicle when the rig comes from CameraInfo and /tf_static (None: base_link,
        #: and without a base_link the left camera's frame, said in :attr:`issues`).
        self.vehicle_frame = vehicle_frame
        #: Where :attr:`rig` came from, in words for the user (``groundmap info``, run.json).
        self.rig_source = "none"
        self.tf = TfTree()
        #: The first ``header.frame_id`` of each stream (images: the optical frame; IMU: the IMU's frame).
        self.frame_ids: dict[str, str] = {}
        self._all_infos: dict[str, Any] = {}  # first message of every CameraInfo topic
        self.imu_limits = imu_limits or ImuLimits()
        self.stamps = StampSource(stamps)
        self.stereo_tolerance_ns = int(stereo_tolerance_ns)
        self.issues: list[StampIssue] = []
        self.camera_infos: dict[str, CameraModel] = {}
        self.meta: dict[str, Any] = {}
        self.size_bytes = _size_bytes(self.path)
        self._infos_raw: dict[str, Any] = {}
        self._shapes: dict[str, tuple[int, int]] = {}
        self._imu_raw: tuple[npt.NDArray[np.int64], FloatArray, bool] | None = None
        self._odo_raw: tuple[npt.NDArray[np.int64], FloatArray] | None = None
        self._gnss_raw: GnssTrack | None = None  # every NavSatFix message, sensor clock, log order
        with self._reader() as reader:
            self._typestore: Typestore = reader.typestore
            self._is2 = bool(reader.is2)
            self.types = {c.topic: c.msgtype for c in reader.connections}
            self.message_count = int(reader.message_count)
            self.topics = guess_topics(self.types, topics, guess=guess)
            self.streams: dict[str, _Stream] = {
                role.value: _Stream(role, t, self.types[t]) for role in Role if (t := self.topics.get(role))
            }
            if not self.streams:
                listed = ", ".join(f"{t} ({ty})" for t, ty in sorted(self.types.items())) or "none"
                raise RecordingError(
                    f"no topic groundmap can use (topics: {listed}); map one with --topic "
                    "ROLE=TOPIC (see docs/bags.md)",
                    self.path,
                )
            self._index(reader)
        self.rig = self._resolve_rig(rig)
        if self.rig is not None and self.rig.visnir is not None and "visnir" in self._shapes:
            h, w = self._shapes["visnir"]
            vn = self.rig.visnir
            if (h, w) != (vn.wavelengths_nm.size, vn.n_pixels):
                raise RecordingError(
                    f"VIS-NIR lines on {self.streams['visnir'].topic} are {h} bands x {w} pixels "
                    f"but the rig's visnir section has {vn.wavelengths_nm.size} wavelengths and "
                    f"{vn.n_pixels} pixels (lines are images of height n_bands, width n_pixels: "
                    "docs/bags.md)",
                    self.path,
                )
        if "right" in self.streams and "left" not in self.streams:
            raise RecordingError(
                f"right images ({self.streams['right'].topic}) without left images; "
                "map the left topic with --topic left=TOPIC",
                self.path,
            )
        self._pairs: list[tuple[int, int]] = []
        if "left" in self.streams and "right" in self.streams:
            self._pairs, unpaired = pair_stereo(self._valid_t("left"), self._valid_t("right"), self.stereo_tolerance_ns)
            self.issues += [self._as_message(i) for i in unpaired]
        for name in self.streams:
            nominal = rates.get(name) if isinstance(rates := self.meta.get("nominal_rates_hz"), dict) else None
            if isinstance(nominal, int | float):
                self.issues += rate_issues(name, self._valid_t(name), float(nominal))
        # Every bag issue counts the topic's messages from 1.
        self.issues = [dataclasses.replace(i, unit="message") for i in self.issues]
        if strict:
            errors = [i for i in self.issues if i.is_error]
            if errors:
                e = errors[0]
                more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
                hint = ""
                if self.stamps is StampSource.HEADER and not np.any(self._valid_t(e.stream)):
                    hint = "; the header stamps are all zero: read with stamps='receive' (--stamps receive)"
                raise StampError(
                    f"topic {self.streams[e.stream].topic}: {e.kind.value} stamp at message "
                    f"{e.index}: {e.detail}{more}{hint}",
                    self.path,
                )

    # ------------------------------------------------------------------ opening and indexing
    @contextlib.contextmanager
    def _reader(self) -> Iterator[AnyReader]:
        """The bag opened with rosbags' AnyReader (which builds the typestore from the bag's own definitions)."""
        with self._opened(lambda: AnyReader([self.path])) as reader:
            yield reader

    @contextlib.contextmanager
    def _stream_reader(self) -> Iterator[Reader1 | Reader2]:
        """The bag opened with the plain rosbag1/rosbag2 reader, for the passes after the first: they reuse the
        typestore the first pass built, so no message definition is parsed and no deserialiser generated twice."""

        def make() -> Reader1 | Reader2:
            return Reader2(self.path) if self._is2 else Reader1(self.path)

        with self._opened(make) as reader:
            yield reader

    @contextlib.contextmanager
    def _opened(self, make: Callable[[], _R]) -> Iterator[_R]:
        """The reader ``make()`` builds, opened (errors of both named as :meth:`_opening` does), closed after."""
        with self._opening():
            reader = make()
            reader.open()
        try:
            yield reader
        finally:
            reader.close()

    @contextlib.contextmanager
    def _opening(self) -> Iterator[None]:
        try:
            yield
        except _READ_ERRORS as err:
            raise RecordingError(
                f"cannot open bag ({type(err).__name__}: {err}); is the file complete? "
                "A bag cut short by a crash can often be repaired with 'rosbag reindex' "
                "(ROS 1) or 'ros2 bag reindex' (ROS 2)",
                self.path,
            ) from err

    def _raw(
        self, reader: AnyReader | Reader1 | Reader2, topics: Iterable[str]
    ) -> Iterator[tuple[Connection, int, bytes | memoryview]]:
        """(connection, receive time, serialised message) of ``topics``, in log order; read errors named."""
        want = set(topics)
        conns = [c for c in reader.connections if c.topic in want]
        if not conns:
            return
        try:
            for conn, t_recv, raw in reader.messages(connections=conns):
                yield conn, int(t_recv), raw
        except _READ_ERRORS as err:
            raise RecordingError(
                f"cannot read bag ({type(err).__name__}: {err}); the file may be truncated or corrupt", self.path
            ) from err

    def _deserialize(self, raw: bytes | memoryview, conn: Connection) -> Any:
        ts = self._typestore
        try:
            return ts.deserialize_cdr(raw, conn.msgtype) if self._is2 else ts.deserialize_ros1(raw, conn.msgtype)
        except (SerdeError, ValueError, IndexError, KeyError, OverflowError) as err:
            raise RecordingError(
                f"topic {conn.topic}: message cannot be decoded as {conn.msgtype} "
                f"({type(err).__name__}: {err}); the bag may be corrupt",
                self.path,
            ) from err

    def _messages(
        self, reader: AnyReader | Reader1 | Reader2, topics: Iterable[str]
    ) -> Iterator[tuple[Connection, int, Any]]:
        """(connection, receive time, deserialised message) of ``topics``, in log order."""
        for conn, t_recv, raw in self._raw(reader, topics):
            yield conn, t_recv, self._deserialize(raw, conn)

    def _stamp(self, msg: Any, t_recv: int) -> int:
        return t_recv if self.stamps is StampSource.RECEIVE else header_stamp_ns(msg)

    def _index(self, reader: AnyReader) -> None:
        by_topic = {s.topic: s for s in self.streams.values()}
        info_topics = {t: n for n in ("left_info", "right_info", "thermal_info") if (t := getattr(self.topics, n))}
        stamps: dict[str, list[int]] = {s.topic: [] for s in self.streams.values()}
        keep: dict[str, list[bool]] = {s.topic: [] for s in self.streams.values()}
        imu_rows: list[list[float]] = []
        imu_quat: list[bool] = []
        odo_rows: list[list[float]] = []
        gnss_rows: list[list[float]] = []
        first_skip: dict[str, int] = {}
        all_infos = [t for t, ty in self.types.items() if ty == CAMERA_INFO]
        tf_topics = [t for t in TF_TOPICS if self.types.get(t) == TF_MESSAGE]
        wanted = [*by_topic, *all_infos, *tf_topics, *([META_TOPIC] if META_TOPIC in self.types else [])]
        for conn, t_recv, raw in self._raw(reader, wanted):
            topic = conn.topic
            if topic in self._all_infos:  # one CameraInfo per topic is read: the calibration does not change
                continue
            msg = self._deserialize(raw, conn)
            if topic == META_TOPIC:
                self._read_meta(msg)
                continue
            if topic in tf_topics:
                self.tf.add_message(msg, static=topic == "/tf_static")
                continue
            if conn.msgtype == CAMERA_INFO:
                self._all_infos[topic] = msg
                if topic in info_topics:
                    self._infos_raw.setdefault(info_topics[topic], msg)
                continue
            s = by_topic[topic]
            self.frame_ids.setdefault(s.role.value, str(msg.header.frame_id))
            n = len(stamps[topic])
            ok = True
            try:
                self._validate(s, msg)
            except SkipMessage as why:
                ok = False
                first_skip[topic] = first_skip.get(topic, 0) + 1
                if first_skip[topic] <= 20:
                    self.issues.append(
                        StampIssue(
                            s.role.value,
                            StampIssueKind.SKIPPED,
                            n + 1,
                            f"topic {topic} ({conn.msgtype}): {why}; message skipped",
                        )
                    )
            stamps[topic].append(self._stamp(msg, t_recv))
            keep[topic].append(ok)
            if s.role is Role.IMU:
                q = msg.orientation
                has_q = float(msg.orientation_covariance[0]) != -1.0
                imu_quat.append(has_q)
                imu_rows.append(
                    [
                        msg.angular_velocity.x,
                        msg.angular_velocity.y,
                        msg.angular_velocity.z,
                        msg.linear_acceleration.x,
                        msg.linear_acceleration.y,
                        msg.linear_acceleration.z,
                        q.w,
                        q.x,
                        q.y,
                        q.z,
                    ]
                )
            elif s.role is Role.ODOMETRY:
                pose = msg.pose.pose if conn.msgtype == ODOMETRY else msg.pose
                p, q = pose.position, pose.orientation
                odo_rows.append([p.x, p.y, p.z, q.w, q.x, q.y, q.z])
            elif s.role is Role.GNSS:
                gnss_rows.append(navsat_row(msg))
        for topic, n in first_skip.items():
            if n > 20:
                s = by_topic[topic]
                self.issues.append(
                    StampIssue(s.role.value, StampIssueKind.SKIPPED, 0, f"topic {topic}: {n} messages skipped in all")
                )
        for s in self.streams.values():
            s.t_ns = np.asarray(stamps[s.topic], dtype=np.int64)
            s.keep = np.asarray(keep[s.topic], dtype=bool)
        for name, rows, ncols in (("imu", imu_rows, 6), ("odometry", odo_rows, 7)):
            bad = (
                np.flatnonzero(
                    ~np.isfinite(np.asarray(rows, dtype=np.float64).reshape(len(rows), -1)[:, :ncols]).all(axis=1)
                )
                if rows
                else np.zeros(0, np.int64)
            )
            if bad.size:
                st = self.streams[name]
                st.keep[bad] = False
                self.issues.append(
                    StampIssue(
                        name,
                        StampIssueKind.SKIPPED,
                        int(bad[0]) + 1,
                        f"topic {st.topic}: {bad.size} message(s) with non-finite values skipped",
                    )
                )
        if imu_rows:
            vals = np.asarray(imu_rows, dtype=np.float64)
            st = self.streams["imu"]
            valid = np.flatnonzero(st.keep)
            plausible, found = imu_plausibility(
                vals[valid, 0:3],
                vals[valid, 3:6],
                self.path,
                limits=self.imu_limits,
                numbers=valid + 1,
                unit="message",
                prefix=f"topic {st.topic}: ",
            )
            st.keep[valid[~plausible]] = False
            self.issues += found
        if gnss_rows:
            self._index_gnss(np.asarray(gnss_rows, dtype=np.float64))
        for s in self.streams.values():
            self.issues += [self._as_message(i) for i in stamp_issues(s.role.value, s.t_ns[s.keep])]
        if imu_rows:
            all_q = all(imu_quat)
            if any(imu_quat) and not all_q:
                self.issues.append(
                    StampIssue(
                        "imu",
                        StampIssueKind.SKIPPED,
                        0,
                        f"topic {self.topics.imu}: only "
                        f"{sum(imu_quat)} of {len(imu_quat)} samples carry an orientation; "
                        "orientations dropped",
                    )
                )
            t = self.streams["imu"].t_ns
            self._imu_raw = (t, vals, all_q)
        if odo_rows:
            self._odo_raw = (self.streams["odometry"].t_ns, np.asarray(odo_rows, dtype=np.float64))

    def _index_gnss(self, rows: FloatArray) -> None:
        """The NavSatFix messages as a track; the unusable ones (a status ROS does not define, no position on a fix
        that has one, no covariance) are counted skips, one issue per reason naming the first message."""
        st = self.streams["gnss"]
        track, reasons = navsat_track(st.t_ns, rows)
        for mask, what in reasons.values():
            bad = np.flatnonzero(mask & st.keep)
            if bad.size:
                st.keep[bad] = False
                self.issues.append(
                    StampIssue(
                        "gnss",
                        StampIssueKind.SKIPPED,
                        int(bad[0]) + 1,
                        f"topic {st.topic}: {bad.size} of {len(track)} NavSatFix message(s) skipped; first: {what}",
                        int(bad.size),
                    )
                )
        self._gnss_raw = track

    def _as_message(self, issue: StampIssue) -> StampIssue:
        """An issue found on the stream's valid messages, renumbered to the topic's message (1-based)."""
        valid = np.flatnonzero(self.streams[issue.stream].keep)
        if not 1 <= issue.index <= valid.size:
            return issue
        return dataclasses.replace(issue, index=int(valid[issue.index - 1]) + 1)

    def _validate(self, s: _Stream, msg: Any) -> None:
        if s.role in (Role.IMU, Role.ODOMETRY, Role.GNSS):
            return
        if s.msgtype == COMPRESSED:
            check_compressed(msg)
            return
        enc = {
            Role.LEFT: COLOUR_ENCODINGS,
            Role.RIGHT: COLOUR_ENCODINGS,
            Role.THERMAL: COUNT_ENCODINGS,
            Role.VISNIR: VISNIR_ENCODINGS,
        }[s.role]
        _, h, w, _, _ = image_layout(msg, enc)
        first = self._shapes.setdefault(s.role.value, (h, w))
        if (h, w) != first:
            if s.role is Role.VISNIR:
                raise SkipMessage(
                    f"line of {h} bands x {w} pixels differs from the first line's {first[0]} x {first[1]}"
                )
            raise SkipMessage(f"image of {w}x{h} px differs from the topic's first image ({first[1]}x{first[0]} px)")

    def _read_meta(self, msg: Any) -> None:
        try:
            doc = load_yaml(str(msg.data))
        except yaml.YAMLError:
            return
        if isinstance(doc, dict) and doc.get("groundmap_meta") == 1:
            self.meta = doc

    def _resolve_rig(self, rig: Rig | None) -> Rig | None:
        if rig is not None:
            self.rig_source = "given by the caller (--rig)"
            return rig
        side = find_rig_sidecar(self.path)
        if side is not None:
            self.rig_source = str(side)
            return Rig.load(side)
        if isinstance(self.meta.get("rig"), dict):
            self.rig_source = f"{self.path} ({META_TOPIC})"
            return Rig.from_dict(self.meta["rig"], f"{self.path} ({META_TOPIC})")
        self._match_infos_by_frame()
        for name, msg in self._infos_raw.items():
            role = name.removesuffix("_info")
            try:
                self.camera_infos[name] = camera_model_from_info(msg, role, rectified=self._rectified(role))
            except Exception as err:
                self.issues.append(StampIssue(role, StampIssueKind.SKIPPED, 0, f"camera info unusable ({err})"))
        if "left_info" not in self._infos_raw or "right_info" not in self._infos_raw:
            return None
        left_info, right_info = self._infos_raw["left_info"], self._infos_raw["right_info"]
        rectified = self._rectified("left")
        try:
            stereo = stereo_from_infos(left_info, right_info, rectified=rectified)
        except Exception as err:
            self.issues.append(
                StampIssue("left", StampIssueKind.SKIPPED, 0, f"stereo CameraInfo does not give a usable rig ({err})")
            )
            return None
        source = f"CameraInfo {self.topics.left_info}, {self.topics.right_info}" + (
            " (rectified images: P)" if rectified else ""
        )
        vehicle_from_left, imu, frames = self._mounts(left_info, rectified)
        gnss, gnss_frames = self._gnss_mount()
        self.rig_source = source + frames + gnss_frames
        return Rig(
            vehicle_from_left=vehicle_from_left, stereo=stereo, imu=imu, name=f"{self.path.name} ({source})", gnss=gnss
        )

    def _gnss_mount(self) -> tuple[GnssMount | None, str]:
        """The antenna's mount from /tf_static (+ /tf): the frame of the NavSatFix messages' ``frame_id``, else the
        first of :data:`GNSS_FRAMES` the tree knows, looked up from the vehicle frame; and the words saying so. No
        GNSS topic, no vehicle frame or no antenna frame: no mount (a frame_id that is not connected is said)."""
        vehicle = (self.vehicle_frame or "base_link").lstrip("/")
        if "gnss" not in self.streams or vehicle not in self.tf.frames:
            return None, ""
        given = self.frame_ids.get("gnss", "").lstrip("/")
        frame = given if given in self.tf.frames else next((f for f in GNSS_FRAMES if f in self.tf.frames), "")
        vehicle_from_gnss = self.tf.lookup(vehicle, frame) if frame else None
        if vehicle_from_gnss is None:
            self.issues.append(
                StampIssue(
                    "gnss",
                    StampIssueKind.SKIPPED,
                    0,
                    f"the GNSS antenna's frame ({given!r}, the NavSatFix frame_id, or one of {', '.join(GNSS_FRAMES)}) "
                    f"is not connected to {vehicle!r} in /tf_static or /tf: no lever arm (the fixes are taken at the "
                    "vehicle origin); give a rig.yaml with a gnss section",
                )
            )
            return None, ""
        return GnssMount(vehicle_from_gnss), f" + /tf_static ({vehicle} -> {frame})"

    def _rectified(self, role: str) -> bool:
        """Whether the role's images are the rectified ones (``image_rect``, ``image_rect_color``): their camera is
        then CameraInfo's P, undistorted, not K and D."""
        topic = self.topics.get(Role(role))
        return topic is not None and any(w.startswith("rect") for w in re.split(r"[/_\-.]+", topic.lower()))

    def _match_infos_by_frame(self) -> None:
        """A camera whose CameraInfo is not at ``<image folder>/camera_info`` takes the CameraInfo topic with its
        images' ``frame_id``; :class:`ConfigError` lists the candidates when several have it."""
        found: dict[str, str] = {}
        taken = set(self.topics.as_dict().values())
        for role in ("left", "right", "thermal"):
            info = f"{role}_info"
            if getattr(self.topics, info) is not None or role not in self.streams:
                continue
            frame = self.frame_ids.get(role, "").lstrip("/")
            if not frame:
                continue
            cands = sorted(
                t for t, m in self._all_infos.items() if t not in taken and str(m.header.frame_id).lstrip("/") == frame
            )
            if len(cands) > 1:
                raise ConfigError(
                    f"{self.path}: cannot tell which CameraInfo topic belongs to the {role} images (frame "
                    f"{frame!r}): candidates {', '.join(cands)}; choose one with --topic {info}=TOPIC "
                    f"(or BagTopics({info}=...))"
                )
            if cands:
                found[info] = cands[0]
                taken.add(cands[0])
                self._infos_raw[info] = self._all_infos[cands[0]]
        if found:
            self.topics = dataclasses.replace(self.topics, **found)

    def _mounts(self, left_info: Any, rectified: bool) -> tuple[FloatArray, ImuMount | None, str]:
        """``vehicle_from_left`` and the IMU mount from /tf_static (+ /tf), and the words saying so.

        The vehicle is the frame :attr:`vehicle_frame` names (default ``base_link``); the left camera's frame is
        its CameraInfo's ``header.frame_id`` (else its images'); the IMU's is the Imu messages' ``frame_id``. For
        rectified images the left camera is the rectified one: ``vehicle_from_left = vehicle_from_raw @ R^T``."""
        vehicle = (self.vehicle_frame or "base_link").lstrip("/")
        left_frame = (str(left_info.header.frame_id) or self.frame_ids.get("left", "")).lstrip("/")
        known = ", ".join(self.tf.frames) or "none"
        if self.vehicle_frame is not None and vehicle not in self.tf.frames:
            raise ConfigError(f"{self.path}: vehicle frame {vehicle!r} is not in /tf_static or /tf (frames: {known})")
        if vehicle not in self.tf.frames:
            what = (
                "no /tf_static or /tf"
                if not self.tf
                else f"no frame {vehicle!r} in /tf_static or /tf (frames: {known})"
            )
            self.issues.append(
                StampIssue(
                    "left",
                    StampIssueKind.SKIPPED,
                    0,
                    f"{what}: the vehicle frame is the left camera's optical frame (x right, y down, z forward), "
                    "not a z-up vehicle frame; give a rig.yaml or name the vehicle frame (vehicle_frame=...)",
                )
            )
            return np.eye(4), None, ""
        vehicle_from_raw = self.tf.lookup(vehicle, left_frame)
        if vehicle_from_raw is None:
            raise ConfigError(
                f"{self.path}: the left camera's frame {left_frame!r} (its CameraInfo's frame_id) is not connected "
                f"to the vehicle frame {vehicle!r} in /tf_static or /tf (frames: {known})"
            )
        vehicle_from_left = vehicle_from_raw @ invert(rect_from_raw(left_info)) if rectified else vehicle_from_raw
        imu = None
        said = f" + /tf_static ({vehicle} -> {left_frame}"
        if "imu" in self.streams:
            imu_frame = self.frame_ids.get("imu", "").lstrip("/")
            vehicle_from_imu = self.tf.lookup(vehicle, imu_frame) if imu_frame else None
            if vehicle_from_imu is None:
                self.issues.append(
                    StampIssue(
                        "imu",
                        StampIssueKind.SKIPPED,
                        0,
                        f"the IMU's frame {imu_frame!r} is not connected to {vehicle!r} in /tf_static or /tf: no IMU "
                        "mount (the world is not levelled, vibration is not mapped); give a rig.yaml",
                    )
                )
            else:
                imu = ImuMount(vehicle_from_imu)
                said += f", {vehicle} -> {imu_frame}"
        return vehicle_from_left, imu, said + ")"

    def _offset(self, sensor: Sensor) -> int:
        return self.rig.clock_offset_ns(sensor) if self.rig is not None else 0

    def _valid_t(self, name: str) -> npt.NDArray[np.int64]:
        s = self.streams[name]
        return s.t_ns[s.keep]

    # ------------------------------------------------------------------ streams
    @property
    def sensors(self) -> set[Sensor]:
        out: set[Sensor] = set()
        if self._pairs:
            out.add(Sensor.STEREO)
        for name in ("thermal", "visnir", "imu", "odometry", "gnss"):
            if name in self.streams and self._valid_t(name).size:
                out.add(ROLE_SENSOR[Role(name)])
        return out

    def _image(self, s: _Stream, msg: Any, t_ns: int) -> ImageRef:
        if s.msgtype == COMPRESSED:
            return ImageRef(loader=lambda: decode_compressed(msg, s.topic, t_ns))
        enc = COUNT_ENCODINGS if s.role is Role.THERMAL else COLOUR_ENCODINGS
        return ImageRef.of(decode_image(msg, enc))

    def _planned(self, name: str, sensor: Sensor) -> Iterator[_Pending]:
        """The kept messages of one image stream as pending items: stamp and log index, no data yet."""
        if name not in self.streams:
            return
        s = self.streams[name]
        off = self._offset(sensor)
        for k, n in enumerate(np.flatnonzero(s.keep)):
            yield _Pending(int(s.t_ns[n]) + off, sensor, k, ((name, int(n)),))

    def _planned_pairs(self) -> Iterator[_Pending]:
        if not self._pairs:
            return
        kl, kr = np.flatnonzero(self.streams["left"].keep), np.flatnonzero(self.streams["right"].keep)
        tl = self.streams["left"].t_ns
        off = self._offset(Sensor.STEREO)
        for k, (i, j) in enumerate(self._pairs):
            yield _Pending(int(tl[kl[i]]) + off, Sensor.STEREO, k, (("left", int(kl[i])), ("right", int(kr[j]))))

    def _materialise(self, p: _Pending, demux: _Demux) -> Message:
        msgs = [demux.take(name, n) for name, n in p.parts]
        sensor_t = p.t_ns - self._offset(p.sensor)
        if p.sensor is Sensor.STEREO:
            left, right = self.streams["left"], self.streams["right"]
            return StereoPair(
                p.t_ns, self._image(left, msgs[0], sensor_t), self._image(right, msgs[1], sensor_t), p.index
            )
        if p.sensor is Sensor.THERMAL:
            return ThermalFrame(p.t_ns, self._image(self.streams["thermal"], msgs[0], sensor_t), p.index)
        return VisNirLine(p.t_ns, decode_visnir(msgs[0]), p.index)

    def messages(self, sensors: Iterable[Sensor] | None = None) -> Iterator[Message]:
        """All messages of the chosen sensors, merged in common-clock order (stable on equal stamps).

        The order comes from the stamps collected at open; the bag is then read once, in log order, and a message
        logged before its turn is held until then (memory: the messages whose log order and stamp order differ).
        """
        want = set(Sensor) if sensors is None else {Sensor(s) for s in sensors}
        its: list[Iterator[Message | _Pending]] = []
        if Sensor.STEREO in want:
            its.append(self._planned_pairs())
        if Sensor.THERMAL in want:
            its.append(self._planned("thermal", Sensor.THERMAL))
        if Sensor.VISNIR in want:
            its.append(self._planned("visnir", Sensor.VISNIR))
        if Sensor.IMU in want and (imu := self.imu()) is not None:
            its.append(iter(imu.samples()))
        if Sensor.ODOMETRY in want and (odo := self.odometry()) is not None:
            its.append(pose_messages(odo))
        if Sensor.GNSS in want and (gnss := self.gnss()) is not None:
            its.append(gnss.messages())
        merged = heapq.merge(*its, key=lambda m: m.t_ns)
        uses: dict[str, dict[int, int]] = {}
        if Sensor.STEREO in want and self._pairs:
            kl, kr = np.flatnonzero(self.streams["left"].keep), np.flatnonzero(self.streams["right"].keep)
            uses["left"] = {int(kl[i]): 1 for i, _ in self._pairs}
            uses["right"] = {}
            for _, j in self._pairs:
                uses["right"][int(kr[j])] = uses["right"].get(int(kr[j]), 0) + 1
        for name, sensor in (("thermal", Sensor.THERMAL), ("visnir", Sensor.VISNIR)):
            if sensor in want and name in self.streams:
                uses[name] = dict.fromkeys(np.flatnonzero(self.streams[name].keep).tolist(), 1)
        uses = {k: v for k, v in uses.items() if v}
        if not uses:
            yield from (m for m in merged if not isinstance(m, _Pending))
            return
        with self._stream_reader() as reader:
            demux = _Demux(self, reader, uses)
            for m in merged:
                yield self._materialise(m, demux) if isinstance(m, _Pending) else m

    @property
    def n_stereo_pairs(self) -> int:
        return len(self._pairs)

    def stereo_pairs(self) -> Iterator[StereoPair]:
        for m in self.messages([Sensor.STEREO]):
            if isinstance(m, StereoPair):
                yield m

    def left_images(self) -> Iterator[tuple[int, ImageRef]]:
        """Every kept left image, paired with a right image or not: (t_ns on the common clock, image), in log
        order (one more read of the left topic)."""
        if "left" not in self.streams:
            return
        s = self.streams["left"]
        kept = np.flatnonzero(s.keep).tolist()
        if not kept:
            return
        off = self._offset(Sensor.STEREO)
        with self._stream_reader() as reader:
            demux = _Demux(self, reader, {"left": dict.fromkeys(kept, 1)})
            for n in kept:
                t = int(s.t_ns[n])
                yield t + off, self._image(s, demux.take("left", n), t)

    def thermal_frames(self) -> Iterator[ThermalFrame]:
        for m in self.messages([Sensor.THERMAL]):
            if isinstance(m, ThermalFrame):
                yield m

    def visnir_lines(self) -> Iterator[VisNirLine]:
        """Scan lines as (n_pixels, n_bands) float32 reflectance fractions."""
        for m in self.messages([Sensor.VISNIR]):
            if isinstance(m, VisNirLine):
                yield m

    def visnir_raw(self) -> VisNirCube | None:
        """All kept scan lines stacked: (lines, pixels, bands) float32 fractions (scale 1), one read of the topic."""
        if "visnir" not in self.streams:
            return None
        lines = list(self.visnir_lines())
        values = np.stack([m.reflectance for m in lines]) if lines else np.zeros((0, 0, 0), np.float32)
        return VisNirCube(
            np.asarray([m.t_ns for m in lines], dtype=np.int64), values, 1.0, self.visnir_wavelengths_nm()
        )

    def visnir_wavelengths_nm(self) -> FloatArray | None:
        """(n_bands,) float64 band centres in nm: the rig's, else those groundmap wrote to ``/groundmap/meta``."""
        if "visnir" not in self.streams:
            return None
        if self.rig is not None and self.rig.visnir is not None:
            return self.rig.visnir.wavelengths_nm
        wl = self.meta.get("visnir_wavelengths_nm")
        return None if wl is None else np.asarray(wl, dtype=np.float64)

    def imu(self) -> ImuSeries | None:
        """The IMU stream: t_ns (N,), gyro_radps (N, 3), accel_mps2 (N, 3), quat_wxyz (N, 4) or None."""
        raw = self._imu_raw
        if raw is None:
            return None
        t, vals, has_q = raw
        keep = self.streams["imu"].keep
        return ImuSeries(
            t[keep] + self._offset(Sensor.IMU), vals[keep, 0:3], vals[keep, 3:6], vals[keep, 6:10] if has_q else None
        )

    def odometry(self) -> Trajectory | None:
        """External odometry ``world_from_vehicle`` (N, 4, 4), sorted by stamp."""
        raw = self._odo_raw
        if raw is None:
            return None
        t, rows = raw
        return odometry_trajectory(
            t + self._offset(Sensor.ODOMETRY), rows, f"external odometry on {self.topics.odometry}", self.path
        )

    def gnss(self) -> GnssTrack | None:
        """The kept NavSatFix fixes in stamp order, on the common clock (the rig's GNSS clock offset added); None
        without a GNSS topic or without a usable fix."""
        raw = self._gnss_raw
        if raw is None:
            return None
        kept = raw.take(self.streams["gnss"].keep)
        return kept.sorted().shifted(self._offset(Sensor.GNSS)) if len(kept) else None

    def summary(self) -> list[StreamSummary]:
        """One row per mapped topic (``sensor`` holds the topic name); counts exclude skipped messages; nominal
        rates are those groundmap wrote to ``/groundmap/meta`` (None for other bags)."""
        out = []
        for name, s in self.streams.items():
            nominal = rates.get(name) if isinstance(rates := self.meta.get("nominal_rates_hz"), dict) else None
            out.append(
                StreamSummary.of(
                    name,
                    s.topic,
                    self._valid_t(name),
                    float(nominal) if isinstance(nominal, int | float) else None,
                    [i for i in self.issues if i.stream == name],
                )
            )
        return out


def _size_bytes(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size
