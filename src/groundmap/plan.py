"""Which stages a run can have: a pure function of the recording's sensors, the rig and the configuration.

Every stage the sensors or the rig do not allow is planned as skipped with the reason a user can act on (the
missing stream, the rig section to calibrate), never faked.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.fusion.spectral import check_covers
from groundmap.pipeline_config import PipelineConfig
from groundmap.rig import Rig
from groundmap.stage import Stage, StageStatus
from groundmap.types import Sensor


def plan_stages(
    sensors: Iterable[Sensor], rig: Rig, config: PipelineConfig, *, visnir_wavelengths_nm: npt.ArrayLike | None = None
) -> dict[Stage, StageStatus]:
    """Which stages run on these sensors with this rig, and why each other one cannot (pure)."""
    have = {Sensor(s) for s in sensors}
    plan: dict[Stage, StageStatus] = {}

    def decide(stage: Stage, sensor: Sensor, why_not: str, reason: str = "") -> bool:
        plan[stage] = StageStatus(stage, sensor, not why_not, why_not or reason)
        return not why_not

    stereo = decide(
        Stage.STEREO,
        Sensor.STEREO,
        "no stereo stream in the recording"
        if Sensor.STEREO not in have
        else "the rig has no stereo section"
        if rig.stereo is None
        else "",
    )
    external = Sensor.ODOMETRY in have
    if stereo:
        decide(Stage.ODOMETRY, Sensor.STEREO, "")
    else:
        decide(
            Stage.ODOMETRY,
            Sensor.ODOMETRY if external else Sensor.STEREO,
            "" if external else "no stereo and no external odometry",
            "external odometry (no stereo)",
        )
    decide(
        Stage.THERMAL,
        Sensor.THERMAL,
        "no thermal stream in the recording"
        if Sensor.THERMAL not in have
        else "the rig has no thermal section (thermal_from_left, intrinsics); calibrate it with `groundmap "
        "calibrate thermal-stereo`"
        if rig.thermal is None
        else "thermal is projected onto stereo points: no stereo"
        if not stereo
        else "",
    )
    decide(Stage.VISNIR, Sensor.VISNIR, _visnir_problem(have, rig, config, stereo, visnir_wavelengths_nm))
    vibration = decide(
        Stage.VIBRATION,
        Sensor.IMU,
        "no IMU stream in the recording"
        if Sensor.IMU not in have
        else "IMU samples are placed on the map by the trajectory: neither stereo nor external odometry"
        if not (stereo or external)
        else "",
    )
    if stereo:
        decide(Stage.ESTIMATION, Sensor.STEREO, "")
    else:
        decide(
            Stage.ESTIMATION,
            Sensor.IMU if vibration else Sensor.STEREO,
            "" if vibration else "ground patches need stereo, or an IMU with external odometry",
            "vibration feature only (no stereo)",
        )
    return plan


def _visnir_problem(
    have: set[Sensor], rig: Rig, config: PipelineConfig, stereo: bool, wavelengths_nm: npt.ArrayLike | None
) -> str:
    if Sensor.VISNIR not in have:
        return "no VIS-NIR stream in the recording"
    if rig.visnir is None:
        return (
            "the rig has no visnir section (scan line in the left image); calibrate it with `groundmap "
            "calibrate visnir-line`"
        )
    if not stereo:
        return "VIS-NIR lines are placed on stereo points: no stereo"
    wl = np.asarray(wavelengths_nm if wavelengths_nm is not None else rig.visnir.wavelengths_nm, dtype=np.float64)
    try:
        check_covers(wl, [config.fusion.ndvi_red_nm, config.fusion.ndvi_nir_nm], "NDVI")
    except InputError as err:
        return str(err)
    if wl.size != rig.visnir.wavelengths_nm.size:
        return f"the recording has {wl.size} VIS-NIR bands, the rig {rig.visnir.wavelengths_nm.size}"
    return ""
