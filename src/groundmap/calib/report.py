"""What a calibration step reports: RMS, per-view errors, rejected views and why, coverage, advice.

The CLI prints it as a table and writes :meth:`CalibrationReport.to_dict` as JSON (``--report FILE.json``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from groundmap.errors import CalibrationError

GOOD_RMS_PX = 1.0  # above this a calibration is suspicious (blur, wrong board size, rolling shutter)
MIN_GOOD_COVERAGE = 0.5  # fraction of the image area the boards should sweep
RECOMMENDED_VIEWS = 10


@dataclass(frozen=True)
class ViewError:
    """One view used in the solution: its name (file or stamp) and RMS reprojection error in px."""

    name: str
    rms_px: float
    method: str = ""  # how the board was found (detector and preprocessing)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "rms_px": self.rms_px, "method": self.method}


@dataclass(frozen=True)
class RejectedView:
    name: str
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "reason": self.reason}


@dataclass
class CalibrationReport:
    """The figures of one calibration step (``step``: stereo | thermal | thermal-stereo | visnir-line | mount).

    ``rms_px`` is the overall RMS reprojection (or fit) error in pixels; ``coverage`` the fraction of the image
    area swept by the boards (per camera); ``figures`` holds step-specific results in SI units with the unit in
    the key (``baseline_m``, ``fx_px``, ``rotation_deg`` ...).
    """

    step: str
    views_total: int = 0
    rms_px: float | None = None
    views: list[ViewError] = field(default_factory=list)
    rejected: list[RejectedView] = field(default_factory=list)
    coverage: dict[str, float] = field(default_factory=dict)
    uncovered: dict[str, list[str]] = field(default_factory=dict)
    figures: dict[str, Any] = field(default_factory=dict)
    advice: list[str] = field(default_factory=list)
    ok: bool = False

    @property
    def views_used(self) -> int:
        return len(self.views)

    def reject(self, name: str, reason: str) -> None:
        self.rejected.append(RejectedView(name, reason))

    def advise(self, text: str) -> None:
        if text not in self.advice:
            self.advice.append(text)

    def check_coverage(self, cameras: tuple[str, ...] | None = None) -> None:
        """Add advice, saying what views to add, for cameras (all, or ``cameras``) whose boards covered too
        little of the image."""
        for cam, frac in self.coverage.items():
            if cameras is not None and cam not in cameras:
                continue
            if frac < MIN_GOOD_COVERAGE:
                where = self.uncovered.get(cam, [])
                regions = f"the {', '.join(where)} of the image" if where else "each corner and each edge of the image"
                self.advise(
                    f"poor coverage of the {cam} image: boards cover {100 * frac:.0f}% of it"
                    + (f" (no board reached: {', '.join(where)})" if where else "")
                    + f", so its principal point and distortion are poorly determined; record more views with the "
                    f"board's edge within about one square of {regions}, the board tilted 20-45 deg about its "
                    "horizontal and its vertical axis (both ways), at two or three distances, until the boards "
                    f"cover {100 * MIN_GOOD_COVERAGE:.0f}% or more; then run this step again"
                )

    def to_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "ok": self.ok,
            "rms_px": self.rms_px,
            "views_total": self.views_total,
            "views_used": self.views_used,
            "per_view": [v.to_dict() for v in self.views],
            "rejected": [r.to_dict() for r in self.rejected],
            "coverage": dict(self.coverage),
            "uncovered": {k: list(v) for k, v in self.uncovered.items()},
            **dict(self.figures),
            "advice": list(self.advice),
        }


class CalibrationFailedError(CalibrationError):
    """A step could not produce a result; ``report`` holds what was found (rejected views, advice)."""

    def __init__(self, message: str, report: CalibrationReport) -> None:
        report.ok = False
        self.report = report
        super().__init__(message)


def fail(report: CalibrationReport, message: str, advice: str) -> CalibrationFailedError:
    """Build the exception for a failed step: one line with what went wrong and what to do."""
    report.advise(advice)
    return CalibrationFailedError(f"{report.step}: {message}; {advice}", report)
