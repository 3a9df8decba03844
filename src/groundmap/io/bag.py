"""ROS 1 (``.bag``), ROS 2 (``.db3`` / bag folder) and MCAP recordings: a source with the folder's reader interface,
and writers for every output format (:func:`write_recording`).

Reading needs no ROS installation: the pure-Python ``rosbags`` library parses the bags; message definitions come
from the bag itself (every format here embeds them). Conventions (docs/bags.md):

- stereo: two ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``sensor_msgs/CompressedImage`` topics,
  paired by nearest stamp within a tolerance, as in the folder source;
- thermal: ``sensor_msgs/Image`` mono16 / 16UC1 radiometric counts (or a PNG ``CompressedImage``);
- VIS-NIR: one ``sensor_msgs/Image`` per scan line, height = n_bands, width = n_pixels (a height-1 image is a
  one-band line); mono16 / 16UC1 hold reflectance x 10000, 32FC1 the reflectance fraction. Wavelengths come from
  the rig's ``visnir`` section, else from the ``/groundmap/meta`` topic groundmap writes;
- IMU: ``sensor_msgs/Imu``; the orientation is used when ``orientation_covariance[0] != -1`` (REP-145);
- external odometry: ``nav_msgs/Odometry`` or ``geometry_msgs/PoseStamped``, pose = ``world_from_vehicle``.

``t_ns`` of a message is its header stamp (or, with ``stamps="receive"``, the time the recorder logged it) plus the
rig's clock offset for that sensor, exactly as the folder source adds it to the stamps in ``data.csv``. A message
the source cannot use (unknown encoding, data size that does not match width x height) is skipped and reported in
:attr:`BagRecording.issues`; a bag that cannot be read at all raises :class:`RecordingError`.
"""

from __future__ import annotations

import contextlib
import heapq
import os
import re
import shutil
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, fields
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import yaml

from groundmap.errors import ConfigError, RecordingError, StampError
from groundmap.geometry import FloatArray, Trajectory, pose_from_transform, transform_from_pose
from groundmap.io.folder import (
    DEFAULT_STEREO_TOLERANCE_NS,
    StampIssue,
    StampIssueKind,
    StreamSummary,
    stamp_issues,
)
from groundmap.rig import CameraModel, CameraModelName, Rig, StereoRig
from groundmap.sync import nearest
from groundmap.types import (
    ImageRef,
    ImuSeries,
    Message,
    PoseSample,
    Sensor,
    StereoPair,
    ThermalFrame,
    VisNirLine,
)

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag2 import Reader as Reader2
    from rosbags.typesys.store import Typestore

    from groundmap.io.registry import Recording

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
STRING = "std_msgs/msg/String"
IMAGE_TYPES = (IMAGE, COMPRESSED)
POSE_TYPES = (ODOMETRY, POSE_STAMPED)
META_TOPIC = "/groundmap/meta"
VISNIR_SCALE = 10000.0
BAG_SUFFIXES = (".bag", ".db3", ".mcap")

# Supported raw encodings per role: encoding -> (numpy dtype, channels).
COLOUR_ENCODINGS: dict[str, tuple[str, int]] = {"rgb8": ("u1", 3), "bgr8": ("u1", 3), "rgba8": ("u1", 4),
                                                "bgra8": ("u1", 4), "mono8": ("u1", 1), "8UC1": ("u1", 1)}
COUNT_ENCODINGS: dict[str, tuple[str, int]] = {"mono16": ("u2", 1), "16UC1": ("u2", 1)}
VISNIR_ENCODINGS: dict[str, tuple[str, int]] = {"mono16": ("u2", 1), "16UC1": ("u2", 1), "32FC1": ("f4", 1)}


class BagFormat(StrEnum):
    """Output formats of :func:`write_recording` (``--format`` on the command line)."""

    FOLDER = "folder"  # the recording folder (docs/recording-format.md)
    ROSBAG1 = "rosbag1"  # one ROS 1 ``.bag`` file
    ROSBAG2 = "rosbag2"  # a ROS 2 bag folder with sqlite3 (``.db3``) storage
    MCAP = "mcap"  # a ROS 2 bag folder with MCAP storage; OUT ending in ``.mcap`` -> that single file


class StampSource(StrEnum):
    """Which time a bag message is stamped with."""

    HEADER = "header"  # ``header.stamp``: when the sensor took the data (default)
    RECEIVE = "receive"  # the recorder's log time: for drivers that leave the header stamp at zero


class Role(StrEnum):
    """The streams a bag topic can feed; the names of :class:`BagTopics` fields and of ``--topic ROLE=TOPIC``."""

    LEFT = "left"
    RIGHT = "right"
    THERMAL = "thermal"
    VISNIR = "visnir"
    IMU = "imu"
    ODOMETRY = "odometry"


ROLE_TYPES: dict[Role, tuple[str, ...]] = {Role.LEFT: IMAGE_TYPES, Role.RIGHT: IMAGE_TYPES,
                                           Role.THERMAL: IMAGE_TYPES, Role.VISNIR: (IMAGE,), Role.IMU: (IMU,),
                                           Role.ODOMETRY: POSE_TYPES}
# Topic-name words that suggest a role (the name is split at '/', '_', '-' and '.').
ROLE_WORDS: dict[Role, frozenset[str]] = {
    Role.LEFT: frozenset({"left", "cam0", "l"}),
    Role.RIGHT: frozenset({"right", "cam1", "r"}),
    Role.THERMAL: frozenset({"thermal", "therm", "ir", "lwir", "flir", "optris", "tir", "thermal0"}),
    Role.VISNIR: frozenset({"visnir", "vnir", "nir", "hyperspectral", "spectral", "hsi", "linescan", "visnir0"}),
}
ROLE_SENSOR: dict[Role, Sensor] = {Role.LEFT: Sensor.STEREO, Role.RIGHT: Sensor.STEREO, Role.THERMAL: Sensor.THERMAL,
                                   Role.VISNIR: Sensor.VISNIR, Role.IMU: Sensor.IMU, Role.ODOMETRY: Sensor.ODOMETRY}


@dataclass(frozen=True)
class BagTopics:
    """Which topic feeds which stream. ``None`` = guess it from the bag (or absent, when guessing is off).

    ``*_info`` are the matching ``sensor_msgs/CameraInfo`` topics (guessed as ``<image topic's folder>/camera_info``).
    """

    left: str | None = None
    right: str | None = None
    thermal: str | None = None
    visnir: str | None = None
    imu: str | None = None
    odometry: str | None = None
    left_info: str | None = None
    right_info: str | None = None
    thermal_info: str | None = None

    def get(self, role: Role) -> str | None:
        value: str | None = getattr(self, role.value)
        return value

    def as_dict(self) -> dict[str, str]:
        return {f.name: v for f in fields(self) if (v := getattr(self, f.name)) is not None}

    @classmethod
    def parse(cls, assignments: Iterable[str]) -> BagTopics:
        """``["left=/cam/left/image_raw", "imu=/imu/data"]`` (the CLI's ``--topic``) -> a mapping."""
        known = [f.name for f in fields(cls)]
        values: dict[str, str] = {}
        for item in assignments:
            role, sep, topic = item.partition("=")
            role = role.strip()
            if not sep or not topic.strip():
                raise ConfigError(f"--topic {item!r}: expected ROLE=TOPIC, e.g. left=/stereo/left/image_raw")
            if role not in known:
                raise ConfigError(f"--topic {item!r}: unknown role {role!r} (known: {', '.join(known)})")
            values[role] = topic.strip()
        return cls(**values)


# The topics groundmap writes (and reads back without guessing).
DEFAULT_TOPICS = BagTopics(
    left="/stereo/left/image_raw", right="/stereo/right/image_raw", thermal="/thermal/image_raw",
    visnir="/visnir/reflectance", imu="/imu/data", odometry="/odometry",
    left_info="/stereo/left/camera_info", right_info="/stereo/right/camera_info",
    thermal_info="/thermal/camera_info",
)


def is_bag_path(path: str | Path) -> bool:
    """True for a ``.bag`` / ``.db3`` / ``.mcap`` file or a ROS 2 bag folder (one with ``metadata.yaml``)."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.suffix.lower() in BAG_SUFFIXES


def rig_sidecar_path(bag: str | Path) -> Path:
    """Where groundmap writes the rig of a bag: ``BAG/rig.yaml`` in a bag folder, ``FILE.rig.yaml`` beside a bag
    file (``run.bag`` -> ``run.bag.rig.yaml``, so ``run.bag`` and ``run.mcap`` do not share one)."""
    p = Path(bag)
    if p.is_dir() or (not p.exists() and p.suffix == ""):
        return p / "rig.yaml"
    if (p.parent / "metadata.yaml").is_file():  # a storage file inside a ROS 2 bag folder
        return p.parent / "rig.yaml"
    return p.with_name(p.name + ".rig.yaml")


def find_rig_sidecar(bag: str | Path) -> Path | None:
    """The rig file found with a bag: :func:`rig_sidecar_path`, else ``STEM.rig.yaml`` beside a bag file."""
    p = Path(bag)
    for cand in (rig_sidecar_path(p), p.with_name(p.stem + ".rig.yaml")):
        if cand.is_file():
            return cand
    return None


# ---------------------------------------------------------------------- guessing topics
def _words(topic: str) -> set[str]:
    return {w for w in re.split(r"[/_\-.]+", topic.lower()) if w}


def guess_topics(types: dict[str, str], given: BagTopics | None = None, *, guess: bool = True) -> BagTopics:
    """Fill the roles ``given`` leaves open from ``types`` (topic -> message type).

    A role with one candidate topic takes it; with several, :class:`ConfigError` lists the candidates and the
    option that chooses (``--topic ROLE=TOPIC`` / ``BagTopics(role=...)``). Camera images are recognised by words
    in the topic name (left/cam0, right/cam1, thermal/ir/lwir, visnir/nir/hyperspectral); IMU and odometry by
    type alone. An explicitly given topic must exist with a usable type.
    """
    given = given or BagTopics()
    chosen: dict[str, str] = {}
    for role in Role:
        topic = given.get(role)
        if topic is not None:
            if topic not in types:
                raise ConfigError(f"topic {topic!r} given for {role.value} is not in the bag "
                                  f"(topics: {', '.join(sorted(types)) or 'none'})")
            if types[topic] not in ROLE_TYPES[role]:
                raise ConfigError(f"topic {topic!r} given for {role.value} has type {types[topic]}; "
                                  f"expected {' or '.join(ROLE_TYPES[role])}")
            chosen[role.value] = topic
    if guess:
        taken = set(chosen.values())
        for role in Role:
            if role.value in chosen:
                continue
            cands = sorted(t for t, ty in types.items() if ty in ROLE_TYPES[role] and t not in taken)
            if role in ROLE_WORDS:
                cands = [t for t in cands if _words(t) & ROLE_WORDS[role]]
                # A depth/disparity/rectified variant beside the raw image is not a second camera.
                if len(cands) > 1:
                    raw = [t for t in cands if not _words(t) & {"rect", "depth", "disparity", "color", "debayered"}]
                    cands = raw or cands
            if len(cands) == 1:
                chosen[role.value] = cands[0]
            elif len(cands) > 1:
                raise ConfigError(f"cannot tell which topic is the {role.value} stream: candidates "
                                  f"{', '.join(cands)}; choose one with --topic {role.value}=TOPIC "
                                  f"(or BagTopics({role.value}=...))")
    for role, info in ((Role.LEFT, "left_info"), (Role.RIGHT, "right_info"), (Role.THERMAL, "thermal_info")):
        explicit = getattr(given, info)
        if explicit is not None:
            if types.get(explicit) != CAMERA_INFO:
                raise ConfigError(f"topic {explicit!r} given for {info} is not a sensor_msgs/CameraInfo topic")
            chosen[info] = explicit
        elif guess and role.value in chosen:
            base = chosen[role.value].rsplit("/", 1)[0]
            cand = f"{base}/camera_info"
            if types.get(cand) == CAMERA_INFO:
                chosen[info] = cand
    return BagTopics(**chosen)


# ---------------------------------------------------------------------- message decoding
class SkipMessage(Exception):  # noqa: N818 - a control-flow signal, caught inside this module
    """Raised by the decoders for a message the source skips (and reports)."""


def _stamp_ns(msg: Any) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def image_layout(msg: Any, encodings: dict[str, tuple[str, int]]) -> tuple[np.dtype[Any], int, int, int, int]:
    """Check a ``sensor_msgs/Image`` without touching its pixels: returns (dtype, height, width, channels, step).

    Raises :class:`SkipMessage` naming the problem for an encoding not in ``encodings`` or a data buffer that does
    not hold ``height`` rows of ``step`` bytes with ``width`` pixels each.
    """
    enc = str(msg.encoding)
    if enc not in encodings:
        raise SkipMessage(f"encoding {enc!r} is not supported here (supported: {', '.join(encodings)})")
    kind, channels = encodings[enc]
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = w * channels * dtype.itemsize
    size = len(msg.data)
    if h <= 0 or w <= 0:
        raise SkipMessage(f"image size {w}x{h} is empty")
    if step < row_bytes or size < step * (h - 1) + row_bytes:
        raise SkipMessage(f"data of {size} bytes does not hold a {w}x{h} {enc} image "
                          f"(step {step}, needs {row_bytes} bytes per row)")
    return dtype, h, w, channels, step


def image_view(msg: Any, encodings: dict[str, tuple[str, int]]) -> npt.NDArray[Any]:
    """The pixels of a ``sensor_msgs/Image`` as (H, W[, C]) in the message's byte order and channel order,
    without a copy when rows are unpadded: a read-only view of the message buffer. Raises as :func:`image_layout`."""
    dtype, h, w, channels, step = image_layout(msg, encodings)
    data = np.asarray(msg.data, dtype=np.uint8)
    row_bytes = w * channels * dtype.itemsize
    rows = np.lib.stride_tricks.as_strided(data, shape=(h, row_bytes), strides=(step, 1), writeable=False)
    return np.ascontiguousarray(rows).view(dtype).reshape((h, w, channels) if channels > 1 else (h, w))


def decode_image(msg: Any, encodings: dict[str, tuple[str, int]]) -> npt.NDArray[Any]:
    """A ``sensor_msgs/Image`` -> RGB uint8 (H, W, 3), gray uint8 (H, W), uint16 (H, W) or float32 (H, W), in
    native byte order, C-contiguous and writeable (a copy, never a view of the bag's buffer).

    Raises :class:`SkipMessage` as :func:`image_layout` does.
    """
    img = image_view(msg, encodings)
    enc = str(msg.encoding)
    if enc.startswith("bgr"):
        img = img[:, :, 2::-1]
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    return np.array(img, dtype=img.dtype.newbyteorder("="), order="C", copy=True)


def decode_visnir(msg: Any) -> npt.NDArray[np.float32]:
    """A VIS-NIR line image (n_bands, n_pixels) -> reflectance (n_pixels, n_bands) float32, fraction 0..1.

    mono16 / 16UC1 hold reflectance x 10000 and are divided in float32, exactly as the folder source divides its
    ENVI cube; 32FC1 holds the fraction. One pass, transposing as it converts.
    """
    img = image_view(msg, VISNIR_ENCODINGS)
    out = np.empty((img.shape[1], img.shape[0]), dtype=np.float32)
    if img.dtype.kind == "f":
        out[...] = img.T
    else:
        np.divide(img.T, np.float32(VISNIR_SCALE), out=out, dtype=np.float32)
    return out


def decode_compressed(msg: Any, topic: str, t_ns: int) -> npt.NDArray[Any]:
    """A ``sensor_msgs/CompressedImage`` (JPEG, PNG) -> the arrays :func:`decode_image` gives."""
    import cv2

    data = np.asarray(msg.data, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise RecordingError(f"topic {topic}: compressed image at {t_ns} ns ({msg.format!r}) cannot be decoded")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return np.asarray(img)


def _check_compressed(msg: Any) -> None:
    fmt = str(msg.format).lower()
    if not any(k in fmt for k in ("jpeg", "jpg", "png")) or "compresseddepth" in fmt:
        raise SkipMessage(f"compressed format {msg.format!r} is not supported (jpeg, png)")
    if len(msg.data) == 0:
        raise SkipMessage("compressed image has no data")


def camera_model_from_info(msg: Any, name: str = "") -> CameraModel:
    """A ``sensor_msgs/CameraInfo`` -> :class:`CameraModel` (plumb_bob / rational_polynomial / equidistant)."""
    K = np.asarray(_field(msg, "k"), dtype=np.float64).reshape(3, 3)
    D = np.asarray(_field(msg, "d"), dtype=np.float64).reshape(-1)
    dm = str(msg.distortion_model)
    if dm in ("equidistant", "fisheye"):
        return CameraModel(int(msg.width), int(msg.height), K, D[:4], CameraModelName.PINHOLE_EQUI, name)
    n = D.size
    keep = 0 if n == 0 else (4 if n == 4 else (5 if n <= 5 else 8))
    dist = np.zeros(keep)
    dist[: min(n, keep)] = D[: min(n, keep)]
    return CameraModel(int(msg.width), int(msg.height), K, dist, CameraModelName.PINHOLE_RADTAN, name)


def stereo_from_infos(left: Any, right: Any) -> StereoRig:
    """The stereo rig a pair of ROS stereo ``CameraInfo`` messages describes.

    ROS convention: ``R`` rotates each camera into the common rectified frame and the right ``P`` holds
    ``P[0, 3] = -fx * baseline``, so ``right_from_left = R_right^T @ [I | (P[0,3]/fx, P[1,3]/fy, 0)] @ R_left``.
    """
    R1 = np.asarray(_field(left, "r"), dtype=np.float64).reshape(3, 3)
    R2 = np.asarray(_field(right, "r"), dtype=np.float64).reshape(3, 3)
    P2 = np.asarray(_field(right, "p"), dtype=np.float64).reshape(3, 4)
    rect = np.eye(4)
    rect[0, 3] = P2[0, 3] / P2[0, 0]
    rect[1, 3] = P2[1, 3] / P2[1, 1]
    A, B = np.eye(4), np.eye(4)
    A[:3, :3], B[:3, :3] = R1, R2.T
    return StereoRig(camera_model_from_info(left, "left"), camera_model_from_info(right, "right"), B @ rect @ A)


def _field(msg: Any, name: str) -> Any:
    """CameraInfo matrices are ``K`` in ROS 1 and ``k`` in ROS 2."""
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper())


# ---------------------------------------------------------------------- the source
@dataclass
class _Stream:
    role: Role
    topic: str
    msgtype: str
    t_ns: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    keep: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))  # per message in log order


def pair_nearest(tl: npt.NDArray[np.int64], tr: npt.NDArray[np.int64],
                 tolerance_ns: int) -> tuple[list[tuple[int, int]], npt.NDArray[np.int64]]:
    """Pair each left stamp with the nearest right stamp within the tolerance.

    Returns the (left index, right index) pairs and the left indices left unpaired.
    """
    best, ok = nearest(tl, tr, tolerance_ns)
    pairs = [(int(i), int(best[i])) for i in np.flatnonzero(ok)]
    return pairs, np.flatnonzero(~ok).astype(np.int64)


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

    def __init__(self, rec: BagRecording, reader: AnyReader | Reader1 | Reader2,
                 uses: dict[str, dict[int, int]]) -> None:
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
                raise RecordingError(f"topic {self.rec.streams[name].topic} ended before message {n + 1}: the bag "
                                     "changed since it was opened", self.rec.path) from None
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

    def __init__(self, path: str | Path, rig: Rig | None = None, *, strict: bool = True,
                 topics: BagTopics | None = None, guess: bool = True,
                 stamps: StampSource | str = StampSource.HEADER,
                 stereo_tolerance_ns: int = DEFAULT_STEREO_TOLERANCE_NS) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise RecordingError("bag does not exist", self.path)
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
        with self._reader() as reader:
            self._typestore: Typestore = reader.typestore
            self._is2 = bool(reader.is2)
            self.types = {c.topic: c.msgtype for c in reader.connections}
            self.message_count = int(reader.message_count)
            self.topics = guess_topics(self.types, topics, guess=guess)
            self.streams: dict[str, _Stream] = {
                role.value: _Stream(role, t, self.types[t]) for role in Role if (t := self.topics.get(role))}
            if not self.streams:
                listed = ", ".join(f"{t} ({ty})" for t, ty in sorted(self.types.items())) or "none"
                raise RecordingError(f"no topic groundmap can use (topics: {listed}); map one with --topic "
                                     "ROLE=TOPIC (see docs/bags.md)", self.path)
            self._index(reader)
        self.rig = self._resolve_rig(rig)
        if self.rig is not None and self.rig.visnir is not None and "visnir" in self._shapes:
            h, w = self._shapes["visnir"]
            vn = self.rig.visnir
            if (h, w) != (vn.wavelengths_nm.size, vn.n_pixels):
                raise RecordingError(f"VIS-NIR lines on {self.streams['visnir'].topic} are {h} bands x {w} pixels "
                                     f"but the rig's visnir section has {vn.wavelengths_nm.size} wavelengths and "
                                     f"{vn.n_pixels} pixels (lines are images of height n_bands, width n_pixels: "
                                     "docs/bags.md)", self.path)
        if "right" in self.streams and "left" not in self.streams:
            raise RecordingError(f"right images ({self.streams['right'].topic}) without left images; "
                                 "map the left topic with --topic left=TOPIC", self.path)
        self._pairs: list[tuple[int, int]] = []
        if "left" in self.streams and "right" in self.streams:
            pairs, unpaired = pair_nearest(self._valid_t("left"), self._valid_t("right"), self.stereo_tolerance_ns)
            self._pairs = pairs
            tl = self._valid_t("left")
            for i in unpaired[:20]:
                self.issues.append(StampIssue("left", StampIssueKind.UNPAIRED, int(i + 1),
                                              f"no right image within {self.stereo_tolerance_ns * 1e-6:.1f} ms "
                                              f"of {tl[i]} ns"))
        if strict:
            errors = [i for i in self.issues if i.is_error]
            if errors:
                e = errors[0]
                more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
                hint = ""
                if self.stamps is StampSource.HEADER and not np.any(self._valid_t(e.stream)):
                    hint = "; the header stamps are all zero: read with stamps='receive' (--stamps receive)"
                raise StampError(f"topic {self.streams[e.stream].topic}: {e.kind.value} stamp at message "
                                 f"{e.index}: {e.detail}{more}{hint}", self.path)

    # ------------------------------------------------------------------ opening and indexing
    @contextlib.contextmanager
    def _reader(self) -> Iterator[AnyReader]:
        """The bag opened with rosbags' AnyReader (which builds the typestore from the bag's own definitions)."""
        from rosbags.highlevel import AnyReader

        with self._opening():
            reader = AnyReader([self.path])
            reader.open()
        try:
            yield reader
        finally:
            reader.close()

    @contextlib.contextmanager
    def _stream_reader(self) -> Iterator[Reader1 | Reader2]:
        """The bag opened with the plain rosbag1/rosbag2 reader, for the passes after the first: they reuse the
        typestore the first pass built, so no message definition is parsed and no deserialiser generated twice."""
        from rosbags.rosbag1 import Reader as Rosbag1Reader
        from rosbags.rosbag2 import Reader as Rosbag2Reader

        with self._opening():
            reader: Reader1 | Reader2 = Rosbag2Reader(self.path) if self._is2 else Rosbag1Reader(self.path)
            reader.open()
        try:
            yield reader
        finally:
            reader.close()

    @contextlib.contextmanager
    def _opening(self) -> Iterator[None]:
        from rosbags.highlevel import AnyReaderError
        from rosbags.rosbag1 import ReaderError as ReaderError1
        from rosbags.rosbag2 import ReaderError as ReaderError2

        try:
            yield
        except (AnyReaderError, ReaderError1, ReaderError2, OSError, ValueError, KeyError, EOFError,
                IndexError) as err:
            raise RecordingError(f"cannot open bag ({type(err).__name__}: {err}); is the file complete? "
                                 "A bag cut short by a crash can often be repaired with 'rosbag reindex' "
                                 "(ROS 1) or 'ros2 bag reindex' (ROS 2)", self.path) from err

    def _raw(self, reader: AnyReader | Reader1 | Reader2,
             topics: Iterable[str]) -> Iterator[tuple[Connection, int, bytes | memoryview]]:
        """(connection, receive time, serialised message) of ``topics``, in log order; read errors named."""
        from rosbags.highlevel import AnyReaderError
        from rosbags.rosbag1 import ReaderError as ReaderError1
        from rosbags.rosbag2 import ReaderError as ReaderError2

        want = set(topics)
        conns = [c for c in reader.connections if c.topic in want]
        if not conns:
            return
        try:
            for conn, t_recv, raw in reader.messages(connections=conns):
                yield conn, int(t_recv), raw
        except (AnyReaderError, ReaderError1, ReaderError2, OSError, ValueError, KeyError, EOFError,
                IndexError) as err:
            raise RecordingError(f"cannot read bag ({type(err).__name__}: {err}); the file may be truncated "
                                 "or corrupt", self.path) from err

    def _deserialize(self, raw: bytes | memoryview, conn: Connection) -> Any:
        from rosbags.serde import SerdeError

        ts = self._typestore
        try:
            return ts.deserialize_cdr(raw, conn.msgtype) if self._is2 else ts.deserialize_ros1(raw, conn.msgtype)
        except (SerdeError, ValueError, IndexError, KeyError) as err:
            raise RecordingError(f"topic {conn.topic}: message cannot be decoded as {conn.msgtype} "
                                 f"({type(err).__name__}: {err}); the bag may be corrupt", self.path) from err

    def _messages(self, reader: AnyReader | Reader1 | Reader2,
                  topics: Iterable[str]) -> Iterator[tuple[Connection, int, Any]]:
        """(connection, receive time, deserialised message) of ``topics``, in log order."""
        for conn, t_recv, raw in self._raw(reader, topics):
            yield conn, t_recv, self._deserialize(raw, conn)

    def _stamp(self, msg: Any, t_recv: int) -> int:
        return t_recv if self.stamps is StampSource.RECEIVE else _stamp_ns(msg)

    def _index(self, reader: AnyReader) -> None:
        by_topic = {s.topic: s for s in self.streams.values()}
        info_topics = {t: n for n in ("left_info", "right_info", "thermal_info") if (t := getattr(self.topics, n))}
        stamps: dict[str, list[int]] = {s.topic: [] for s in self.streams.values()}
        keep: dict[str, list[bool]] = {s.topic: [] for s in self.streams.values()}
        imu_rows: list[list[float]] = []
        imu_quat: list[bool] = []
        odo_rows: list[list[float]] = []
        first_skip: dict[str, int] = {}
        wanted = [*by_topic, *info_topics, *([META_TOPIC] if META_TOPIC in self.types else [])]
        for conn, t_recv, msg in self._messages(reader, wanted):
            topic = conn.topic
            if topic == META_TOPIC:
                self._read_meta(msg)
                continue
            if topic in info_topics:
                self._infos_raw.setdefault(info_topics[topic], msg)
                continue
            s = by_topic[topic]
            n = len(stamps[topic])
            ok = True
            try:
                self._validate(s, msg)
            except SkipMessage as why:
                ok = False
                first_skip[topic] = first_skip.get(topic, 0) + 1
                if first_skip[topic] <= 20:
                    self.issues.append(StampIssue(s.role.value, StampIssueKind.SKIPPED, n + 1,
                                                  f"topic {topic} ({conn.msgtype}): {why}; message skipped"))
            stamps[topic].append(self._stamp(msg, t_recv))
            keep[topic].append(ok)
            if s.role is Role.IMU:
                q = msg.orientation
                has_q = float(msg.orientation_covariance[0]) != -1.0
                imu_quat.append(has_q)
                imu_rows.append([msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z,
                                 msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z,
                                 q.w, q.x, q.y, q.z])
            elif s.role is Role.ODOMETRY:
                pose = msg.pose.pose if conn.msgtype == ODOMETRY else msg.pose
                p, q = pose.position, pose.orientation
                odo_rows.append([p.x, p.y, p.z, q.w, q.x, q.y, q.z])
        for topic, n in first_skip.items():
            if n > 20:
                s = by_topic[topic]
                self.issues.append(StampIssue(s.role.value, StampIssueKind.SKIPPED, 0,
                                              f"topic {topic}: {n} messages skipped in all"))
        for s in self.streams.values():
            s.t_ns = np.asarray(stamps[s.topic], dtype=np.int64)
            s.keep = np.asarray(keep[s.topic], dtype=bool)
        for name, rows, ncols in (("imu", imu_rows, 6), ("odometry", odo_rows, 7)):
            bad = np.flatnonzero(~np.isfinite(np.asarray(rows, dtype=np.float64).reshape(len(rows), -1)[:, :ncols])
                                 .all(axis=1)) if rows else np.zeros(0, np.int64)
            if bad.size:
                st = self.streams[name]
                st.keep[bad] = False
                self.issues.append(StampIssue(name, StampIssueKind.SKIPPED, int(bad[0]) + 1,
                                              f"topic {st.topic}: {bad.size} message(s) with non-finite values "
                                              "skipped"))
        for s in self.streams.values():
            self.issues += stamp_issues(s.role.value, s.t_ns[s.keep])
        if imu_rows:
            vals = np.asarray(imu_rows, dtype=np.float64)
            all_q = all(imu_quat)
            if any(imu_quat) and not all_q:
                self.issues.append(StampIssue("imu", StampIssueKind.SKIPPED, 0, f"topic {self.topics.imu}: only "
                                              f"{sum(imu_quat)} of {len(imu_quat)} samples carry an orientation; "
                                              "orientations dropped"))
            t = self.streams["imu"].t_ns
            self._imu_raw = (t, vals, all_q)
        if odo_rows:
            self._odo_raw = (self.streams["odometry"].t_ns, np.asarray(odo_rows, dtype=np.float64))

    def _validate(self, s: _Stream, msg: Any) -> None:
        if s.role in (Role.IMU, Role.ODOMETRY):
            return
        if s.msgtype == COMPRESSED:
            _check_compressed(msg)
            return
        enc = {Role.LEFT: COLOUR_ENCODINGS, Role.RIGHT: COLOUR_ENCODINGS, Role.THERMAL: COUNT_ENCODINGS,
               Role.VISNIR: VISNIR_ENCODINGS}[s.role]
        _, h, w, _, _ = image_layout(msg, enc)
        first = self._shapes.setdefault(s.role.value, (h, w))
        if (h, w) != first:
            if s.role is Role.VISNIR:
                raise SkipMessage(f"line of {h} bands x {w} pixels differs from the first line's "
                                  f"{first[0]} x {first[1]}")
            raise SkipMessage(f"image of {w}x{h} px differs from the topic's first image ({first[1]}x{first[0]} px)")

    def _read_meta(self, msg: Any) -> None:
        try:
            doc = yaml.safe_load(str(msg.data))
        except yaml.YAMLError:
            return
        if isinstance(doc, dict) and doc.get("groundmap_meta") == 1:
            self.meta = doc

    def _resolve_rig(self, rig: Rig | None) -> Rig | None:
        if rig is not None:
            return rig
        side = find_rig_sidecar(self.path)
        if side is not None:
            return Rig.load(side)
        if isinstance(self.meta.get("rig"), dict):
            return Rig.from_dict(self.meta["rig"], f"{self.path} ({META_TOPIC})")
        for name, msg in self._infos_raw.items():
            try:
                self.camera_infos[name] = camera_model_from_info(msg, name.removesuffix("_info"))
            except Exception as err:
                self.issues.append(StampIssue(name.removesuffix("_info"), StampIssueKind.SKIPPED, 0,
                                              f"camera info unusable ({err})"))
        if "left_info" in self._infos_raw and "right_info" in self._infos_raw:
            try:
                return Rig(stereo=stereo_from_infos(self._infos_raw["left_info"], self._infos_raw["right_info"]),
                           name=f"{self.path.name} (stereo from CameraInfo)")
            except Exception as err:
                self.issues.append(StampIssue("left", StampIssueKind.SKIPPED, 0,
                                              f"stereo CameraInfo does not give a usable rig ({err})"))
        return None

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
        for name in ("thermal", "visnir", "imu", "odometry"):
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
            return StereoPair(p.t_ns, self._image(left, msgs[0], sensor_t), self._image(right, msgs[1], sensor_t),
                              p.index)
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
            its.append(PoseSample(int(t), T, i) for i, (t, T) in enumerate(zip(odo.t_ns, odo.world_from_body,
                                                                                 strict=True)))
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

    def thermal_frames(self) -> Iterator[ThermalFrame]:
        for m in self.messages([Sensor.THERMAL]):
            if isinstance(m, ThermalFrame):
                yield m

    def visnir_lines(self) -> Iterator[VisNirLine]:
        """Scan lines as (n_pixels, n_bands) float32 reflectance fractions."""
        for m in self.messages([Sensor.VISNIR]):
            if isinstance(m, VisNirLine):
                yield m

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
        return ImuSeries(t[keep] + self._offset(Sensor.IMU), vals[keep, 0:3], vals[keep, 3:6],
                         vals[keep, 6:10] if has_q else None)

    def odometry(self) -> Trajectory | None:
        """External odometry ``world_from_vehicle`` (N, 4, 4), sorted by stamp."""
        raw = self._odo_raw
        if raw is None:
            return None
        t, rows = raw
        t = t + self._offset(Sensor.ODOMETRY)
        order = np.argsort(t, kind="stable")
        try:
            return Trajectory(t[order], transform_from_pose(rows[order, 0:3], rows[order, 3:7]))
        except Exception as err:
            raise RecordingError(f"external odometry on {self.topics.odometry} is unusable ({err})",
                                 self.path) from err

    def summary(self) -> list[StreamSummary]:
        """One row per mapped topic (``sensor`` holds the topic name); counts exclude skipped messages; nominal
        rates are those groundmap wrote to ``/groundmap/meta`` (None for other bags)."""
        out = []
        for name, s in self.streams.items():
            t = self._valid_t(name)
            rate = (t.size - 1) / ((t[-1] - t[0]) * 1e-9) if t.size > 1 and t[-1] > t[0] else None
            nominal = rates.get(name) if isinstance(rates := self.meta.get("nominal_rates_hz"), dict) else None
            out.append(StreamSummary(name, s.topic, int(t.size), int(t[0]) if t.size else None,
                                     int(t[-1]) if t.size else None, rate,
                                     float(nominal) if isinstance(nominal, int | float) else None,
                                     [i for i in self.issues if i.stream == name]))
        return out


def _size_bytes(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size


# ---------------------------------------------------------------------- writing
def write_recording(recording: Recording, out: str | Path, fmt: BagFormat | str = BagFormat.FOLDER, *,
                    overwrite: bool = False, topics: BagTopics = DEFAULT_TOPICS,
                    progress: Callable[[int], None] | None = None) -> Path:
    """Write any source (folder, bag, simulator) as ``fmt``; returns the path written.

    - ``folder``: a recording folder at ``out`` (rig.yaml inside);
    - ``rosbag1``: ``out`` (``.bag`` is appended when missing) + the rig beside it as ``OUT.bag.rig.yaml``;
    - ``rosbag2`` / ``mcap``: a ROS 2 bag folder at ``out`` with ``rig.yaml`` inside; ``mcap`` with ``out`` ending
      in ``.mcap`` writes that single file + ``OUT.mcap.rig.yaml`` beside it.

    Every bag also carries the rig and the VIS-NIR wavelengths in one ``std_msgs/String`` message on
    ``/groundmap/meta`` (YAML), and ``CameraInfo`` for the cameras the rig describes. Stamps are written on each
    sensor's own clock (the message ``t_ns`` minus the rig's clock offset), as header stamp and log time alike,
    so reading the output back gives the same ``t_ns``. A stereo pair is written with the left stamp on both
    images; unpaired images are not written. A simulated run's ``truth/`` folder is copied into folder and ROS 2
    bag folder outputs (not beside single-file bags). The output appears under its final name only when complete.
    """
    fmt = BagFormat(fmt)
    out = Path(out)
    if fmt is BagFormat.ROSBAG1 and out.suffix != ".bag":
        out = out.with_name(out.name + ".bag")
    single_file = fmt is BagFormat.ROSBAG1 or (fmt is BagFormat.MCAP and out.suffix == ".mcap")
    side = None if fmt is BagFormat.FOLDER else rig_sidecar_path(out) if single_file else out / "rig.yaml"
    for p in (out, side if single_file else None):
        if p is not None and p.exists() and not overwrite:
            raise RecordingError("output already exists (choose another path or pass overwrite)", p)
    if fmt is BagFormat.FOLDER:
        return _write_folder(recording, out, overwrite=overwrite, progress=progress)
    # Written inside a hidden work folder beside the output, then moved: the storage files inside a ROS 2 bag
    # folder are named after the folder, so the bag itself gets its final name from the start.
    work = out.with_name(f".{out.name}.partial-{os.getpid()}")
    _remove(work)
    work.mkdir(parents=True)
    try:
        inner = work / (out.stem if single_file and fmt is BagFormat.MCAP else out.name)
        _write_bag(recording, inner, fmt, topics, progress)
        if fmt is BagFormat.MCAP and single_file:
            inner = next(inner.glob("*.mcap"))
        elif not single_file and (truth := _truth_dir(recording)) is not None:
            shutil.copytree(truth, inner / "truth")
        _remove(out)
        inner.replace(out)
    finally:
        _remove(work)
    if recording.rig is not None and side is not None:
        recording.rig.save(side)
    return out


def _remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p)
    elif p.exists():
        p.unlink()


def _truth_dir(recording: Recording) -> Path | None:
    """A simulated run's ``truth/`` folder beside the source's streams (folder or ROS 2 bag folder), if any."""
    p = Path(recording.path) / "truth"
    return p if p.is_dir() else None


def _nominal_rates(recording: Recording) -> dict[str, float]:
    """Stream name -> nominal rate (Hz) as the source states it (folder: sensor.yaml; bag: /groundmap/meta)."""
    return {s.name: float(s.nominal_rate_hz) for s in recording.summary() if s.nominal_rate_hz}


def _sensor_t(recording: Recording, sensor: Sensor, t_ns: int) -> int:
    rig = recording.rig
    return int(t_ns) - (rig.clock_offset_ns(sensor) if rig is not None else 0)


def _write_folder(recording: Recording, out: Path, *, overwrite: bool,
                  progress: Callable[[int], None] | None) -> Path:
    from groundmap.io.folder import FolderWriter

    wl = recording.visnir_wavelengths_nm()
    with FolderWriter(out, recording.rig, overwrite=overwrite, nominal_rates_hz=_nominal_rates(recording)) as w:
        if (truth := _truth_dir(recording)) is not None:
            shutil.copytree(truth, w.truth_dir, dirs_exist_ok=True)
        for n, m in enumerate(recording.messages(), start=1):
            if isinstance(m, StereoPair):
                w.add_stereo(_sensor_t(recording, Sensor.STEREO, m.t_ns), m.left.load(), m.right.load())
            elif isinstance(m, ThermalFrame):
                w.add_thermal(_sensor_t(recording, Sensor.THERMAL, m.t_ns), m.counts.load())
            elif isinstance(m, VisNirLine):
                if wl is None:
                    raise RecordingError("VIS-NIR lines without wavelengths: give a rig with a visnir section",
                                         out)
                w.add_visnir(_sensor_t(recording, Sensor.VISNIR, m.t_ns), m.reflectance, wl)
            elif isinstance(m, PoseSample):
                w.add_odometry(_sensor_t(recording, Sensor.ODOMETRY, m.t_ns), m.world_from_vehicle)
            else:
                w.add_imu(_sensor_t(recording, Sensor.IMU, m.t_ns), m.gyro_radps, m.accel_mps2, m.quat_wxyz)
            if progress is not None:
                progress(n)
    return out


class _BagSink:
    """Builds ROS messages with the right typestore and writes them to a rosbags writer."""

    def __init__(self, path: Path, fmt: BagFormat) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = fmt is BagFormat.ROSBAG1
        self.ts: Typestore = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        self.path = path
        if self.ros1:
            from rosbags.rosbag1 import Writer as Writer1

            self.w1 = Writer1(path)
            self.w1.open()
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            plugin = StoragePlugin.MCAP if fmt is BagFormat.MCAP else StoragePlugin.SQLITE3
            self.w2 = Writer2(path, version=9, storage_plugin=plugin)
            self.w2.open()
        self.conns: dict[str, Connection] = {}
        self.seq: dict[str, int] = {}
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
                (a.dtype.str[1:], a.ndim), "")
            if not encoding:
                raise RecordingError(f"cannot write image of shape {a.shape} dtype {a.dtype} to {topic}", self.path)
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        data = np.frombuffer(a.tobytes(), dtype=np.uint8)
        msg = self.ts.types[IMAGE](header=self.header(topic, t_ns, frame_id), height=a.shape[0], width=a.shape[1],
                                   encoding=encoding, is_bigendian=0, step=data.size // a.shape[0], data=data)
        self.write(topic, IMAGE, t_ns, msg)

    def camera_info(self, topic: str, t_ns: int, frame_id: str, cam: CameraModel, R: FloatArray,
                    P: FloatArray) -> None:
        Roi = self.ts.types["sensor_msgs/msg/RegionOfInterest"]
        dm = "equidistant" if cam.model is CameraModelName.PINHOLE_EQUI else (
            "rational_polynomial" if cam.dist.size == 8 else "plumb_bob")
        mats = {"d": cam.dist.astype(np.float64), "k": cam.K.reshape(-1), "r": R.reshape(-1), "p": P.reshape(-1)}
        if self.ros1:
            mats = {k.upper(): v for k, v in mats.items()}
        msg = self.ts.types[CAMERA_INFO](header=self.header(topic, t_ns, frame_id), height=cam.height_px,
                                         width=cam.width_px, distortion_model=dm, binning_x=0, binning_y=0,
                                         roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
                                         **mats)
        self.write(topic, CAMERA_INFO, t_ns, msg)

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
    import cv2

    st = rig.stereo
    if st is None or st.left.model is not CameraModelName.PINHOLE_RADTAN or \
            st.right.model is not CameraModelName.PINHOLE_RADTAN:
        return None
    R1, R2, P1, P2, *_ = cv2.stereoRectify(st.left.K, st.left.dist, st.right.K, st.right.dist, st.left.size_px,
                                           st.right_from_left[:3, :3], st.right_from_left[:3, 3], alpha=0)
    return np.asarray(R1), np.asarray(P1), np.asarray(R2), np.asarray(P2)


def _write_bag(recording: Recording, path: Path, fmt: BagFormat, topics: BagTopics,
               progress: Callable[[int], None] | None) -> None:
    from rosbags.rosbag1 import WriterError as WriterError1
    from rosbags.rosbag2 import WriterError as WriterError2

    try:
        sink = _BagSink(path, fmt)
    except (WriterError1, WriterError2, OSError) as err:
        raise RecordingError(f"cannot create bag ({err})", path) from err
    rig = recording.rig
    wl = recording.visnir_wavelengths_nm()
    tp = topics
    try:
        meta: dict[str, Any] = {"groundmap_meta": 1, "topics": tp.as_dict()}
        if rates := _nominal_rates(recording):
            meta["nominal_rates_hz"] = rates
        if rig is not None:
            meta["rig"] = rig.to_dict()
        if wl is not None:
            meta["visnir_wavelengths_nm"] = [float(w) for w in wl]
        msgs = recording.messages()
        first = next(msgs, None)
        t0 = 0 if first is None else _sensor_t(recording, first.sensor, first.t_ns)
        meta_msg = sink.ts.types[STRING](data=yaml.safe_dump(meta, sort_keys=False))
        sink.write(META_TOPIC, STRING, t0, meta_msg)
        infos = _stereo_infos(rig) if rig is not None else None
        for n, m in enumerate(_chain(first, msgs), start=1):
            t = _sensor_t(recording, m.sensor, m.t_ns)
            if isinstance(m, StereoPair):
                sink.image(_topic(tp, "left"), t, "left_camera_optical", m.left.load())
                sink.image(_topic(tp, "right"), t, "right_camera_optical", m.right.load())
                if rig is not None and rig.stereo is not None:
                    st = rig.stereo
                    R1, P1, R2, P2 = infos if infos is not None else (
                        np.eye(3), np.c_[st.left.K, np.zeros(3)], np.eye(3), np.c_[st.right.K, np.zeros(3)])
                    if tp.left_info:
                        sink.camera_info(tp.left_info, t, "left_camera_optical", st.left, R1, P1)
                    if tp.right_info:
                        sink.camera_info(tp.right_info, t, "right_camera_optical", st.right, R2, P2)
            elif isinstance(m, ThermalFrame):
                counts = m.counts.load()
                if counts.dtype != np.uint16:
                    raise RecordingError(f"thermal frame {m.index} is {counts.dtype}, expected uint16 counts",
                                         path)
                sink.image(_topic(tp, "thermal"), t, "thermal_camera_optical", counts, "mono16")
                if rig is not None and rig.thermal is not None and tp.thermal_info:
                    cam = rig.thermal.camera
                    sink.camera_info(tp.thermal_info, t, "thermal_camera_optical", cam, np.eye(3),
                                     np.c_[cam.K, np.zeros(3)])
            elif isinstance(m, VisNirLine):
                dn = np.clip(np.rint(np.asarray(m.reflectance, np.float64) * VISNIR_SCALE), 0, 65535)
                sink.image(_topic(tp, "visnir"), t, "visnir", np.ascontiguousarray(dn.T.astype(np.uint16)),
                           "mono16")
            elif isinstance(m, PoseSample):
                _write_pose(sink, _topic(tp, "odometry"), t, m.world_from_vehicle)
            else:
                _write_imu(sink, _topic(tp, "imu"), t, m.gyro_radps, m.accel_mps2, m.quat_wxyz)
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


def _write_imu(sink: _BagSink, topic: str, t_ns: int, gyro: FloatArray, accel: FloatArray,
               quat_wxyz: FloatArray | None) -> None:
    T = sink.ts.types
    q = (1.0, 0.0, 0.0, 0.0) if quat_wxyz is None else tuple(float(x) for x in quat_wxyz)
    cov_q = np.zeros(9)
    if quat_wxyz is None:
        cov_q[0] = -1.0  # REP-145: no orientation estimate
    msg = T[IMU](header=sink.header(topic, t_ns, "imu"),
                 orientation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
                 orientation_covariance=cov_q, angular_velocity=_vec(sink.ts, gyro),
                 angular_velocity_covariance=np.zeros(9), linear_acceleration=_vec(sink.ts, accel),
                 linear_acceleration_covariance=np.zeros(9))
    sink.write(topic, IMU, t_ns, msg)


def _write_pose(sink: _BagSink, topic: str, t_ns: int, world_from_vehicle: FloatArray) -> None:
    T = sink.ts.types
    p, q = pose_from_transform(np.asarray(world_from_vehicle, dtype=np.float64))
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))
    twist = T["geometry_msgs/msg/Twist"](linear=_vec(sink.ts, np.zeros(3)), angular=_vec(sink.ts, np.zeros(3)))
    msg = T[ODOMETRY](header=sink.header(topic, t_ns, "world"), child_frame_id="vehicle",
                      pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                      twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))
    sink.write(topic, ODOMETRY, t_ns, msg)
