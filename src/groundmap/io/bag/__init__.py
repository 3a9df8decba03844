"""ROS 1 / ROS 2 / MCAP bags: topic roles (:mod:`.topics`), message decoding (:mod:`.decode`), the source
(:mod:`.reader`) and the writer (:mod:`.writer`). Conversion between formats is :mod:`groundmap.io.convert`."""

from __future__ import annotations

from groundmap.io.bag.decode import (
    COLOUR_ENCODINGS,
    COUNT_ENCODINGS,
    VISNIR_ENCODINGS,
    SkipMessage,
    camera_model_from_info,
    decode_compressed,
    decode_image,
    decode_visnir,
    image_layout,
    image_view,
    stereo_from_infos,
)
from groundmap.io.bag.reader import BagRecording, StampSource
from groundmap.io.bag.topics import (
    DEFAULT_TOPICS,
    META_TOPIC,
    BagTopics,
    Role,
    find_rig_sidecar,
    guess_topics,
    is_bag_path,
    rig_sidecar_path,
)
from groundmap.io.bag.writer import BagFormat, write_bag

__all__ = [
    "COLOUR_ENCODINGS",
    "COUNT_ENCODINGS",
    "DEFAULT_TOPICS",
    "META_TOPIC",
    "VISNIR_ENCODINGS",
    "BagFormat",
    "BagRecording",
    "BagTopics",
    "Role",
    "SkipMessage",
    "StampSource",
    "camera_model_from_info",
    "decode_compressed",
    "decode_image",
    "decode_visnir",
    "find_rig_sidecar",
    "guess_topics",
    "image_layout",
    "image_view",
    "is_bag_path",
    "rig_sidecar_path",
    "stereo_from_infos",
    "write_bag",
]
