"""The shared stage records: the status timer and the warning log that says each kind of warning once."""

from __future__ import annotations

import pytest

from groundmap.stage import Stage, StageStatus, WarningLog
from groundmap.types import Sensor


def test_a_warning_that_repeats_with_other_numbers_is_said_once_with_its_count() -> None:
    heard: list[str] = []
    log = WarningLog(heard.append)
    for t in (1750000000133333333, 1750000000266666666, 1750000000400000000):
        log.warn(f"stereo frame at {t} ns: no valid pixel is within max_depth_m = 5.0 m")
    log.warn("thermal: skipped (no thermal stream in the recording)")
    assert heard == [
        "stereo frame at 1750000000133333333 ns: no valid pixel is within max_depth_m = 5.0 m",
        "thermal: skipped (no thermal stream in the recording)",
    ]
    assert log.result() == [
        "stereo frame at 1750000000133333333 ns: no valid pixel is within max_depth_m = 5.0 m (3 times in all; "
        "this is the first)",
        "thermal: skipped (no thermal stream in the recording)",
    ]


def test_the_stage_timer_adds_time_always_and_counts_only_what_returned() -> None:
    status = StageStatus(Stage.STEREO, Sensor.STEREO, True)
    with status.timed(2):
        pass
    with pytest.raises(ValueError), status.timed(5):
        raise ValueError("a frame that failed")
    assert status.count == 2 and status.time_s >= 0.0
    assert status.to_dict()["name"] == "stereo" and status.to_dict()["sensor"] == "stereo"
