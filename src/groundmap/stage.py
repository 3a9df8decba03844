"""The stages of one run, what each did, and the clock that times them.

A stage (stereo, odometry, thermal, VIS-NIR, vibration, estimation) is an object owned by its package, built
from its own configuration section; :func:`groundmap.pipeline.plan_stages` decides which run and why the others
do not, and :class:`groundmap.pipeline.Pipeline` routes messages to them. This module holds only what every
layer shares: the names, the status record written to ``run.json`` and the timer.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from enum import StrEnum

from groundmap.types import Sensor


class Stage(StrEnum):
    """The stages of a run, in the order ``run.json`` and the report list them."""

    STEREO = "stereo"
    ODOMETRY = "odometry"
    THERMAL = "thermal"
    VISNIR = "visnir"
    VIBRATION = "vibration"
    ESTIMATION = "estimation"


class CpuClock(StrEnum):
    """Which CPU time a stage's ``cpu_s`` counts."""

    PROCESS = "process"  # every thread of the process: exact when one stage runs at a time
    THREAD = "thread"  # the thread that runs the stage: what stays meaningful when stages overlap

    @property
    def now(self) -> Callable[[], float]:
        return time.process_time if self is CpuClock.PROCESS else time.thread_time


@dataclass
class StageStatus:
    """What one stage did: used or skipped (with why), from which sensor, how many inputs, how long it took.

    ``time_s`` is wall-clock seconds spent inside the stage (:meth:`timed`), summed over the run; ``cpu_s`` the
    CPU seconds over the same spans, steadier than wall time on a shared machine: of the whole process (all
    threads) in a sequential run, of the calling thread only (``cpu_clock = "thread"``) when stages run
    concurrently, where the process clock would count the other stages' work too (threads that a native kernel
    starts for itself are then not counted).
    """

    name: Stage
    sensor: Sensor
    used: bool
    reason: str = ""
    count: int = 0
    time_s: float = 0.0
    cpu_s: float = 0.0
    cpu_clock: CpuClock = CpuClock.PROCESS

    @contextmanager
    def timed(self, n: int = 1) -> Iterator[None]:
        """Add the wall time of the ``with`` body to ``time_s`` (always) and ``n`` to ``count`` (when it returns)."""
        cpu = self.cpu_clock.now
        t0, c0 = time.perf_counter(), cpu()
        try:
            yield
        finally:
            self.time_s += time.perf_counter() - t0
            self.cpu_s += cpu() - c0
        self.count += n

    def add(self, time_s: float, cpu_s: float, n: int = 1) -> None:
        """Work timed elsewhere (a worker thread, with :meth:`CpuClock.now` of ``cpu_clock``)."""
        self.time_s += time_s
        self.cpu_s += cpu_s
        self.count += n

    def to_dict(self) -> dict[str, object]:
        return {
            "name": self.name.value,
            "sensor": self.sensor.value,
            "used": self.used,
            "reason": self.reason,
            "count": self.count,
            "time_s": self.time_s,
            "cpu_s": self.cpu_s,
            "cpu_clock": self.cpu_clock.value,
        }


class WarningLog:
    """A run's warnings, each said once: a message that differs from an earlier one only in its numbers (a
    stamp, a count) is counted, not repeated. ``on_warning`` hears the first of each kind as it happens;
    :meth:`result` lists each kind once, with how many times it came when more than once."""

    _NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")

    def __init__(self, on_warning: Callable[[str], None] | None = None) -> None:
        self._on_warning = on_warning
        self._index: dict[str, int] = {}
        self._messages: list[str] = []
        self._counts: list[int] = []

    def warn(self, message: str) -> None:
        kind = self._NUMBER.sub("#", message)
        if kind in self._index:
            self._counts[self._index[kind]] += 1
            return
        self._index[kind] = len(self._messages)
        self._messages.append(message)
        self._counts.append(1)
        if self._on_warning is not None:
            self._on_warning(message)

    def result(self) -> list[str]:
        return [
            m if n == 1 else f"{m} ({n} times in all; this is the first)"
            for m, n in zip(self._messages, self._counts, strict=True)
        ]
