"""Run the stereo odometry over a whole recording (any source with ``stereo_pairs()`` and a rig)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.errors import RigError
from groundmap.geometry import Trajectory
from groundmap.odometry.stereo import OdometryConfig, OdometryStep, StereoOdometry
from groundmap.rig import Rig
from groundmap.stereo.rectify import StereoRectification
from groundmap.types import StereoPair


class StereoSource(Protocol):
    rig: Rig | None

    def stereo_pairs(self) -> Iterable[StereoPair]: ...

    def odometry(self) -> Trajectory | None: ...


def to_gray(img: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """RGB (H, W, 3) or gray (H, W) uint8 -> gray (H, W) uint8."""
    if img.ndim == 3:
        return np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), dtype=np.uint8)
    return img


def odometry_from_recording(source: StereoSource, config: OdometryConfig | None = None, *,
                            use_external: bool = True, max_frames: int | None = None
                            ) -> tuple[Trajectory, list[OdometryStep]]:
    """Stereo VO over every stereo pair of ``source``: raw images are rectified with the rig, made gray, fed in.

    Returns the trajectory ``world_from_vehicle`` (world = vehicle at the first pair) and every step's health.
    The recording's external odometry, when it has one and ``use_external``, bridges frames the images fail on.
    """
    rig = source.rig
    if rig is None or rig.stereo is None:
        raise RigError("stereo odometry needs a rig with a stereo section (rig.yaml next to the recording)")
    rect = StereoRectification.from_rig(rig.stereo)
    external = source.odometry() if use_external else None
    vo = StereoOdometry(rect, rig.vehicle_from_left, config, external_odometry=external)
    for k, pair in enumerate(source.stereo_pairs()):
        if max_frames is not None and k >= max_frames:
            break
        left_raw, right_raw = to_gray(pair.left.load()), to_gray(pair.right.load())
        left, right = rect.rectify(left_raw, right_raw)
        vo.update(pair.t_ns, left, right)
    return vo.result(), vo.steps
