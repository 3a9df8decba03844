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
    stereo = Sensor.STEREO in have and rig.stereo is not None
    external = Sensor.ODOMETRY in have
    vibration = Sensor.IMU in have and (stereo or external)
    # stage -> (its sensor, [(a condition that stops it, why)...] in the order a user should fix them, or a note)
    rules: dict[Stage, tuple[Sensor, list[tuple[bool, str]], str]] = {
        Stage.STEREO: (
            Sensor.STEREO,
            [
                (Sensor.STEREO not in have, "no stereo stream in the recording"),
                (rig.stereo is None, "the rig has no stereo section"),
            ],
            "",
        ),
        Stage.ODOMETRY: (
            Sensor.STEREO if stereo or not external else Sensor.ODOMETRY,
            [(not (stereo or external), "no stereo and no external odometry")],
            "" if stereo else "external odometry (no stereo)",
        ),
        Stage.THERMAL: (
            Sensor.THERMAL,
            [
                (Sensor.THERMAL not in have, "no thermal stream in the recording"),
                (
                    rig.thermal is None,
                    "the rig has no thermal section (thermal_from_left, intrinsics); calibrate it "
                    "with `groundmap calibrate thermal-stereo`",
                ),
                (not stereo, "thermal is projected onto stereo points: no stereo"),
            ],
            "",
        ),
        Stage.VISNIR: (Sensor.VISNIR, [(True, _visnir_problem(have, rig, config, stereo, visnir_wavelengths_nm))], ""),
        Stage.VIBRATION: (
            Sensor.IMU,
            [
                (Sensor.IMU not in have, "no IMU stream in the recording"),
                (
                    not (stereo or external),
                    "IMU samples are placed on the map by the trajectory: neither stereo nor external odometry",
                ),
            ],
            "",
        ),
        Stage.ESTIMATION: (
            Sensor.STEREO if stereo or not vibration else Sensor.IMU,
            [(not (stereo or vibration), "ground patches need stereo, or an IMU with external odometry")],
            "" if stereo else "vibration feature only (no stereo)",
        ),
    }
    if Sensor.GNSS in have:  # planned only then: a run without GNSS lists exactly the stages it always did
        rules[Stage.GNSS] = (
            Sensor.GNSS,
            [
                (not config.gnss.fuse, "gnss.fuse is false"),
                (not stereo, "GNSS is fused with the stereo odometry: no stereo"),
            ],
            ""
            if rig.gnss is not None
            else "the rig has no gnss section (vehicle_from_gnss): the antenna is taken at the vehicle origin",
        )
    plan: dict[Stage, StageStatus] = {}
    for stage, (sensor, stops, note) in rules.items():
        why = next((why for stopped, why in stops if stopped and why), "")
        plan[stage] = StageStatus(stage, sensor, not why, why or note)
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
