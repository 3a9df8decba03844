"""The stereo stage of a run: a raw stereo pair in, its :class:`StereoResult` out (or a reported skip)."""

from __future__ import annotations

import re

from groundmap.errors import GroundmapError, ImageSizeError, RigError
from groundmap.rig import Rig
from groundmap.stage import RunWarning, Warn
from groundmap.stereo.config import StereoConfig
from groundmap.stereo.processor import StereoProcessor, StereoResult
from groundmap.types import StereoPair

#: Below this matched width (px) half-scale matching measured worse maps (640x480 matched at 320x240:
#: elevation 8.9 -> 11.1 mm, thermal 0.073 -> 0.109 degC; at 800x600 from 1600x1200 no loss, docs/performance.md).
SMALL_MATCH_WIDTH_PX = 800

#: Why a matched pair gave no points (the processor's ``reason``), as a warning's code, what the end-of-run line
#: says of the frames it counts, and what to do: (pattern, code, summary (may use the pattern's groups), hint).
_EMPTY_REASONS = (
    (
        re.compile(r"no valid pixel is within max_depth_m = (?P<m>\S+) m"),
        "stereo.no_valid_pixel_within_depth",
        "had no valid pixel within max_depth_m = {m} m",
        "set stereo.max_depth_m or see `groundmap rig show`",
    ),
    (
        re.compile(r"no pixel has a valid disparity"),
        "stereo.no_valid_disparity",
        "had no pixel with a valid disparity (untextured or mismatched pair, or max_disparity_px too small)",
        "check the rig (`groundmap rig show`) and stereo.max_disparity_px; `groundmap stereo` shows one pair's "
        "disparity",
    ),
    (
        re.compile(r"(?P<side>left|right) image is constant"),
        "stereo.constant_image",
        "had a constant {side} image: no texture to match",
        "check exposure and lens cap",
    ),
)


def empty_result_warning(t_ns: int, reason: str) -> RunWarning:
    """The warning for a pair that was matched but gave no points, coded by its reason."""
    message = f"stereo frame at {t_ns} ns: {reason}"
    for pattern, code, summary, hint in _EMPTY_REASONS:
        if m := pattern.search(reason):
            return RunWarning(message, code, t_ns, hint, "stereo frames", summary.format(**m.groupdict()))
    return RunWarning(message, "stereo.no_points", t_ns, "", "stereo frames", f"gave no points (the first: {reason})")


def skipped_warning(t_ns: int, err: GroundmapError) -> RunWarning:
    return RunWarning(
        f"stereo frame at {t_ns} ns skipped: {err}",
        "stereo.frame_skipped",
        t_ns,
        "check the pair's images (`groundmap info RECORDING`)",
        "stereo frames",
        f"were skipped (the first: {err})",
    )


class StereoStage:
    """Decode, rectify, match and triangulate one pair (:class:`StereoProcessor`); an unreadable or unusable
    pair is skipped with one warning naming its stamp, an empty result is kept with the reason said."""

    def __init__(self, rig: Rig, config: StereoConfig, warn: Warn) -> None:
        self.processor = StereoProcessor(rig, config)
        self.warn = warn
        self._matched_any = False  # a pair of the wrong size before any good one: the rig is not this recording's
        w, h = self.processor.match_rect.size_px
        if config.match_scale < 1.0 and w < SMALL_MATCH_WIDTH_PX:
            full_w, full_h = self.processor.rect.size_px
            warn(
                RunWarning(
                    f"stereo.match_scale {config.match_scale:g} matches the {full_w}x{full_h} pairs at {w}x{h}: "
                    f"under {SMALL_MATCH_WIDTH_PX} px wide the coarser disparity costs map accuracy (at 640x480 "
                    "half scale took the elevation error from 8.9 to 11.1 mm, docs/performance.md)",
                    "stereo.match_scale_small",
                    hint="match_scale (and --preset field-laptop) is meant for 1600x1200-class cameras",
                )
            )

    def update(self, pair: StereoPair) -> StereoResult | None:
        result, said = self.compute(pair)
        for message in said:
            self.warn(message)
        return result

    def compute(self, pair: StereoPair) -> tuple[StereoResult | None, list[RunWarning]]:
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
            return None, [skipped_warning(int(pair.t_ns), err)]
        except GroundmapError as err:
            return None, [skipped_warning(int(pair.t_ns), err)]
        self._matched_any = True
        return result, [empty_result_warning(int(pair.t_ns), result.reason)] if result.reason else []
