"""The stereo stage of a run: a raw stereo pair in, its :class:`StereoResult` out (or a reported skip)."""

from __future__ import annotations

from collections.abc import Callable

from groundmap.errors import GroundmapError
from groundmap.rig import Rig
from groundmap.stereo.config import StereoConfig
from groundmap.stereo.processor import StereoProcessor, StereoResult
from groundmap.types import StereoPair


class StereoStage:
    """Decode, rectify, match and triangulate one pair (:class:`StereoProcessor`); an unreadable or unusable
    pair is skipped with one warning naming its stamp, an empty result is kept with the reason said."""

    def __init__(self, rig: Rig, config: StereoConfig, warn: Callable[[str], None]) -> None:
        self.processor = StereoProcessor(rig, config)
        self.warn = warn

    def update(self, pair: StereoPair) -> StereoResult | None:
        try:
            result = self.processor.process(pair.left.load(), pair.right.load())
        except GroundmapError as err:
            self.warn(f"stereo frame at {pair.t_ns} ns skipped: {err}")
            return None
        if result.reason:
            self.warn(f"stereo frame at {pair.t_ns} ns: {result.reason}")
        return result
