"""The stages of one run, what each did, and the clock that times them.

A stage (stereo, odometry, thermal, VIS-NIR, vibration, estimation, GNSS fusion) is an object owned by its
package, built from its own configuration section; :func:`groundmap.pipeline.plan_stages` decides which run and
why the others do not, and :class:`groundmap.pipeline.Pipeline` routes messages to them. This module holds only
what every layer shares: the names, the status record written to ``run.json`` and the timer.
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
    GNSS = "gnss"  # planned only when the recording has a GNSS stream (runs without it list the six above)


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


@dataclass(frozen=True)
class RunWarning:
    """One occurrence of a warning, as the site that found it says it.

    ``message`` is the line said as it happens (the first occurrence of each kind only). ``code`` is a short
    stable identifier (``stereo.no_valid_pixel_within_depth``) that run.json and tests key on; ``t_ns`` the
    common-clock stamp of the message it is about (None for a warning about the whole run). ``hint`` says what to
    do (which setting, which command). ``counted`` names, in the plural, what each occurrence counts ``n`` of
    ("stereo frames"): the end-of-run line then reads ``"{count} of {out_of} {counted} {summary}"``, with the
    total the run knows for that noun (:meth:`WarningLog.records`)."""

    message: str
    code: str = ""
    t_ns: int | None = None
    hint: str = ""
    counted: str = ""
    summary: str = ""
    n: int = 1


#: How a warning site says a warning: a plain line (counted by its kind, no stamp) or a :class:`RunWarning`.
Warn = Callable[[str | RunWarning], None]


@dataclass
class WarningRecord:
    """One kind of warning over a whole run: what ``run.json`` keeps and the end-of-run line says."""

    code: str
    first_message: str
    count: int = 0
    occurrences: int = 0
    out_of: int | None = None
    counted: str = ""
    summary: str = ""
    hint: str = ""
    first_t_ns: int | None = None
    last_t_ns: int | None = None
    start_ns: int | None = None  # the run's first stamp: the line gives seconds from it

    def _seconds(self, t_ns: int) -> float:
        return (t_ns - self.start_ns) * 1e-9 if self.start_ns is not None else t_ns * 1e-9

    @property
    def first_s(self) -> float | None:
        """The first stamp in seconds from the run's start (None without stamps)."""
        return None if self.first_t_ns is None else self._seconds(self.first_t_ns)

    @property
    def last_s(self) -> float | None:
        return None if self.last_t_ns is None else self._seconds(self.last_t_ns)

    @property
    def when(self) -> str:
        """ "at 0.13 s" or "first at 0.13 s, last at 9.87 s" (from the run's start); "" without stamps."""
        if self.first_t_ns is None or self.last_t_ns is None:
            return ""
        if self.occurrences == 1 or self.first_t_ns == self.last_t_ns:
            return f"at {self._seconds(self.first_t_ns):.2f} s"
        return f"first at {self._seconds(self.first_t_ns):.2f} s, last at {self._seconds(self.last_t_ns):.2f} s"

    @property
    def message(self) -> str:
        """The aggregated sentence, without the hint: "399 of 399 stereo frames had ... (first at ...)"."""
        when = self.when
        if self.counted and self.summary:
            of = f" of {self.out_of}" if self.out_of is not None else ""
            return f"{self.count}{of} {self.counted} {self.summary}" + (f" ({when})" if when else "")
        if self.occurrences == 1:
            return self.first_message
        return (
            f"{self.first_message} ({self.occurrences} times in all"
            + (f", {when}" if when else "")
            + "; this is the first)"
        )

    @property
    def line(self) -> str:
        """The one line a person reads: the sentence and what to do about it."""
        return self.message + (f"; {self.hint}" if self.hint else "")

    def to_dict(self) -> dict[str, object]:
        return {
            "code": self.code,
            "message": self.message,
            "count": self.count,
            "out_of": self.out_of,
            "counted": self.counted,
            "first_t_ns": self.first_t_ns,
            "last_t_ns": self.last_t_ns,
            "first_s": self.first_s,
            "last_s": self.last_s,
            "hint": self.hint,
            "first_message": self.first_message,
        }


class WarningLog:
    """A run's warnings, each kind said once.

    A kind is the warning's code and its message with the numbers taken out (a stamp, a count): a message that
    differs from an earlier one of the same code only in its numbers is counted (with its stamp: the kind keeps
    its first and last), not repeated. ``on_warning`` hears the first of each kind as it happens, with its hint;
    :meth:`records` gives each kind once, with its count, its stamps and, where the run knows it, the total it is
    counted out of; :meth:`result` the same as one line each."""

    _NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")

    def __init__(self, on_warning: Callable[[str], None] | None = None) -> None:
        self._on_warning = on_warning
        self._index: dict[tuple[str, str], WarningRecord] = {}
        self.totals: dict[str, int] = {}  # counted noun -> how many the run had ("stereo frames": 399)
        self.start_ns: int | None = None  # the run's first stamp

    def warn(self, warning: str | RunWarning) -> None:
        w = warning if isinstance(warning, RunWarning) else RunWarning(warning)
        code = w.code or "warning"
        key = (code, self._NUMBER.sub("#", w.message))
        record = self._index.get(key)
        if record is None:
            record = WarningRecord(code, w.message, counted=w.counted, summary=w.summary, hint=w.hint)
            self._index[key] = record
            if self._on_warning is not None:
                self._on_warning(w.message + (f"; {w.hint}" if w.hint else ""))
        record.count += w.n
        record.occurrences += 1
        if w.t_ns is not None:
            t = int(w.t_ns)
            record.first_t_ns = t if record.first_t_ns is None else min(record.first_t_ns, t)
            record.last_t_ns = t if record.last_t_ns is None else max(record.last_t_ns, t)

    def records(self) -> list[WarningRecord]:
        """Each kind once, in the order they first came, with ``out_of`` from :attr:`totals`."""
        out = list(self._index.values())
        for r in out:
            r.start_ns = self.start_ns
            total = self.totals.get(r.counted) if r.counted else None
            # a total smaller than the count would be a sentence that cannot be true: then none is given
            r.out_of = total if total is not None and r.count <= total else None
        return out

    def result(self) -> list[str]:
        """Each kind once, as the line a person reads."""
        return [r.line for r in self.records()]
