"""The stereo stage of a run: a raw stereo pair in, its :class:`StereoResult` out (or a reported skip)."""

from __future__ import annotations

from collections.abc import Callable

from groundmap.errors import GroundmapError, ImageSizeError, RigError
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
        self._matched_any = False  # a pair of the wrong size before any good one: the rig is not this recording's

    def update(self, pair: StereoPair) -> StereoResult | None:
        result, said = self.compute(pair)
        for message in said:
            self.warn(message)
        return result

    def compute(self, pair: StereoPair) -> tuple[StereoResult | None, list[str]]:
        """The result and the warnings it gives, without saying them: safe in a worker thread (the scheduler
        says them when the pair's turn comes, so the run's warnings keep the order of its messages)."""
        try:
            result = self.processor.process(pair.left.load(), pair.right.load())
        except ImageSizeError as err:
            if not self._matched_any:  # every frame would be skipped: stop with the cause, not 0 map points
                raise RigError(
                    f"stereo frame at {pair.t_ns} ns ({pair.left.path or 'left image'}): {err}; "
                    "is this the recording's rig (stereo.left/right size)?"
                ) from err
            return None, [f"stereo frame at {pair.t_ns} ns skipped: {err}"]
        except GroundmapError as err:
            return None, [f"stereo frame at {pair.t_ns} ns skipped: {err}"]
        self._matched_any = True
        return result, [f"stereo frame at {pair.t_ns} ns: {result.reason}"] if result.reason else []
