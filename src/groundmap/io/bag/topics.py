"""Which bag topic feeds which stream: the roles, the message types each accepts, the topic mapping
(:class:`BagTopics`, guessed by :func:`guess_topics` or given as ``--topic ROLE=TOPIC``), and where a bag's rig
file lives (docs/bags.md)."""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, fields
from enum import StrEnum
from pathlib import Path

from groundmap.errors import ConfigError
from groundmap.types import Sensor

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
STRING = "std_msgs/msg/String"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
IMAGE_TYPES = (IMAGE, COMPRESSED)
POSE_TYPES = (ODOMETRY, POSE_STAMPED)
META_TOPIC = "/groundmap/meta"
BAG_SUFFIXES = (".bag", ".db3", ".mcap")


class Role(StrEnum):
    """The streams a bag topic can feed; the names of :class:`BagTopics` fields and of ``--topic ROLE=TOPIC``."""

    LEFT = "left"
    RIGHT = "right"
    THERMAL = "thermal"
    VISNIR = "visnir"
    IMU = "imu"
    ODOMETRY = "odometry"
    GNSS = "gnss"


ROLE_TYPES: dict[Role, tuple[str, ...]] = {
    Role.LEFT: IMAGE_TYPES,
    Role.RIGHT: IMAGE_TYPES,
    Role.THERMAL: IMAGE_TYPES,
    Role.VISNIR: (IMAGE,),
    Role.IMU: (IMU,),
    Role.ODOMETRY: POSE_TYPES,
    Role.GNSS: (NAVSATFIX,),
}
# Topic-name words that suggest a role (the name is split at '/', '_', '-' and '.').
ROLE_WORDS: dict[Role, frozenset[str]] = {
    Role.LEFT: frozenset({"left", "cam0", "l"}),
    Role.RIGHT: frozenset({"right", "cam1", "r"}),
    Role.THERMAL: frozenset({"thermal", "therm", "ir", "lwir", "flir", "optris", "tir", "thermal0"}),
    Role.VISNIR: frozenset({"visnir", "vnir", "nir", "hyperspectral", "spectral", "hsi", "linescan", "visnir0"}),
}
ROLE_SENSOR: dict[Role, Sensor] = {
    Role.LEFT: Sensor.STEREO,
    Role.RIGHT: Sensor.STEREO,
    Role.THERMAL: Sensor.THERMAL,
    Role.VISNIR: Sensor.VISNIR,
    Role.IMU: Sensor.IMU,
    Role.ODOMETRY: Sensor.ODOMETRY,
    Role.GNSS: Sensor.GNSS,
}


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
    gnss: str | None = None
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
    left="/stereo/left/image_raw",
    right="/stereo/right/image_raw",
    thermal="/thermal/image_raw",
    visnir="/visnir/reflectance",
    imu="/imu/data",
    odometry="/odometry",
    gnss="/gnss/fix",
    left_info="/stereo/left/camera_info",
    right_info="/stereo/right/camera_info",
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


def _words(topic: str) -> set[str]:
    return {w for w in re.split(r"[/_\-.]+", topic.lower()) if w}


def guess_topics(types: dict[str, str], given: BagTopics | None = None, *, guess: bool = True) -> BagTopics:
    """Fill the roles ``given`` leaves open from ``types`` (topic -> message type).

    A role with one candidate topic takes it; with several, :class:`ConfigError` lists the candidates and the
    option that chooses (``--topic ROLE=TOPIC`` / ``BagTopics(role=...)``). Camera images are recognised by words
    in the topic name (left/cam0, right/cam1, thermal/ir/lwir, visnir/nir/hyperspectral); IMU and odometry by
    type alone, and so is GNSS (``sensor_msgs/NavSatFix``). An explicitly given topic must exist with a usable type.
    """
    given = given or BagTopics()
    chosen: dict[str, str] = {}
    for role in Role:
        topic = given.get(role)
        if topic is not None:
            if topic not in types:
                raise ConfigError(
                    f"topic {topic!r} given for {role.value} is not in the bag "
                    f"(topics: {', '.join(sorted(types)) or 'none'})"
                )
            if types[topic] not in ROLE_TYPES[role]:
                raise ConfigError(
                    f"topic {topic!r} given for {role.value} has type {types[topic]}; "
                    f"expected {' or '.join(ROLE_TYPES[role])}"
                )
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
                raise ConfigError(
                    f"cannot tell which topic is the {role.value} stream: candidates "
                    f"{', '.join(cands)}; choose one with --topic {role.value}=TOPIC "
                    f"(or BagTopics({role.value}=...))"
                )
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
