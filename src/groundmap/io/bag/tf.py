"""The frames a bag's ``/tf_static`` and ``/tf`` (``tf2_msgs/TFMessage``) describe, without ROS.

Each ``geometry_msgs/TransformStamped`` is an edge ``header.frame_id`` (parent) -> ``child_frame_id`` holding
``parent_from_child`` (translation + rotation quaternion xyzw). Static edges win over dynamic ones; a dynamic edge
keeps its first value (the frames groundmap needs, sensor mounts, are static even when a driver publishes them on
``/tf``; a moving edge such as ``odom -> base_link`` is never on the path from the vehicle to a sensor).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from groundmap.geometry import invert, transform_from_pose
from groundmap.types import FloatArray

TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf_static", "/tf")


def _strip(frame: str) -> str:
    """tf2 frame ids have no leading slash (tf1 allowed one): ``/base_link`` and ``base_link`` are one frame."""
    return str(frame).lstrip("/")


class TfTree:
    """Frames and the rigid transforms between them; :meth:`lookup` chains edges either way."""

    def __init__(self) -> None:
        self._edges: dict[
            tuple[str, str], tuple[FloatArray, bool]
        ] = {}  # (parent, child) -> (parent_from_child, static)

    @property
    def frames(self) -> list[str]:
        return sorted({f for e in self._edges for f in e})

    def __bool__(self) -> bool:
        return bool(self._edges)

    def add(self, parent: str, child: str, parent_from_child: FloatArray, *, static: bool) -> None:
        key = (_strip(parent), _strip(child))
        old = self._edges.get(key)
        if old is None or (static and not old[1]):
            self._edges[key] = (np.asarray(parent_from_child, dtype=np.float64), static)

    def add_message(self, msg: Any, *, static: bool) -> None:
        """Every ``TransformStamped`` of one ``tf2_msgs/TFMessage``."""
        for ts in msg.transforms:
            t, q = ts.transform.translation, ts.transform.rotation
            T = transform_from_pose(np.array([[t.x, t.y, t.z]]), np.array([[q.w, q.x, q.y, q.z]]))[0]
            self.add(ts.header.frame_id, ts.child_frame_id, T, static=static)

    def lookup(self, target: str, source: str) -> FloatArray | None:
        """``target_from_source`` (4, 4), or None when the two frames are not connected (or unknown)."""
        target, source = _strip(target), _strip(source)
        if target == source:
            return np.eye(4)
        adj: dict[str, list[tuple[str, FloatArray]]] = {}
        for (parent, child), (T, _) in self._edges.items():
            adj.setdefault(parent, []).append((child, T))  # parent_from_child: walking parent -> child
            adj.setdefault(child, []).append((parent, invert(T)))
        # Breadth-first from target: reached[f] = target_from_f.
        reached: dict[str, FloatArray] = {target: np.eye(4)}
        todo = deque([target])
        while todo:
            f = todo.popleft()
            for g, f_from_g in adj.get(f, []):
                if g not in reached:
                    reached[g] = reached[f] @ f_from_g
                    if g == source:
                        return reached[g]
                    todo.append(g)
        return None
