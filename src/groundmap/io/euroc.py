"""The rig a EuRoC/ASL folder carries: ``cam0/``, ``cam1/`` and ``imu0/sensor.yaml`` as ETH ASL distributes them.

A camera's sensor.yaml (EuRoC MAV dataset, ``mav0/cam0/sensor.yaml``)::

    sensor_type: camera
    comment: VI-Sensor cam0 (MT9M034)
    T_BS:                       # body_from_sensor, row-major
      cols: 4
      rows: 4
      data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975, ...]
    rate_hz: 20
    resolution: [752, 480]      # width, height
    camera_model: pinhole
    intrinsics: [458.654, 457.296, 367.215, 248.375]   # fu, fv, cu, cv
    distortion_model: radial-tangential                # or equidistant
    distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]

and the IMU's: ``sensor_type: imu``, ``T_BS``, ``rate_hz`` and the four noise densities / random walks. A GNSS
receiver's ``gnss0/sensor.yaml`` (not in EuRoC; the same ASL layout) may give its antenna's ``T_BS``: the rig's
``gnss.vehicle_from_gnss`` (the lever arm).

The rig: the vehicle frame is the body frame ``B`` of the files (``vehicle_from_left = T_BS`` of cam0),
``right_from_left = inv(T_BS cam1) @ T_BS cam0``, the IMU mount ``vehicle_from_imu = T_BS`` of imu0. EuRoC's body
frame is the IMU's (x up on the MAV, not REP-103's z up): docs/your-data.md says what a run makes of that.

A sensor.yaml without any calibration key (groundmap's own: ``sensor_type``, ``comment``, ``rate_hz``) gives no rig;
one with some is checked strictly: every key known (with a did-you-mean), the required ones present, each value of
the right type and shape, and the file and field are named in one line (:class:`RigError`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from groundmap.errors import GroundmapError, RigError
from groundmap.geometry import check_transform, invert
from groundmap.rig import CameraModel, CameraModelName, GnssMount, ImuMount, Rig, StereoRig
from groundmap.schema import Field, FieldError, any_value, check_mapping, choice, integer, number, numbers
from groundmap.types import FloatArray
from groundmap.yamlio import load_yaml

__all__ = [
    "CALIBRATION_KEYS",
    "CAMERA_SENSOR_SCHEMA",
    "GNSS_SENSOR_SCHEMA",
    "IMU_SENSOR_SCHEMA",
    "SensorYamlRig",
    "read_sensor_yaml",
    "rig_from_sensor_yamls",
    "write_sensor_yamls",
]

SENSOR_YAML = "sensor.yaml"
#: Keys that make a camera's sensor.yaml a calibration (groundmap's own sensor.yaml has none of them).
CALIBRATION_KEYS = frozenset(
    {"T_BS", "resolution", "camera_model", "intrinsics", "distortion_model", "distortion_coefficients"}
)
#: EuRoC's distortion model names (and Kalibr's short ones) -> groundmap's camera models.
DISTORTION_MODELS: dict[str, CameraModelName | None] = {
    "radial-tangential": CameraModelName.PINHOLE_RADTAN,
    "radtan": CameraModelName.PINHOLE_RADTAN,
    "plumb_bob": CameraModelName.PINHOLE_RADTAN,
    "equidistant": CameraModelName.PINHOLE_EQUI,
    "equi": CameraModelName.PINHOLE_EQUI,
    "none": None,
}


def _t_bs(value: Any, where: str) -> FloatArray:
    """``{cols: 4, rows: 4, data: [16 numbers, row-major]}`` (EuRoC) or a 4x4 list of rows; a rigid transform."""
    if isinstance(value, dict):
        m = check_mapping(
            value,
            where,
            {
                "cols": Field(integer(lo=4, hi=4), required=True),
                "rows": Field(integer(lo=4, hi=4), required=True),
                "data": Field(numbers(sizes=(16,), hint="(row-major 4x4)"), required=True),
            },
        )
        T = np.asarray(m["data"], dtype=np.float64).reshape(4, 4)
    elif isinstance(value, list) and len(value) == 4 and all(isinstance(r, list) for r in value):
        T = np.asarray(
            [numbers(sizes=(4,))(r, f"{where}[{i}]") for i, r in enumerate(value)], dtype=np.float64
        ).reshape(4, 4)
    else:
        raise FieldError(where, f"expected {{cols: 4, rows: 4, data: [16 numbers]}}, got {type(value).__name__}")
    try:
        return check_transform(T, where)
    except GroundmapError as err:
        raise FieldError(where, str(err).removeprefix(f"{where}: ")) from err


_COMMON: dict[str, Field] = {"comment": Field(any_value), "rate_hz": Field(number(positive=True))}
#: A camera's sensor.yaml as the EuRoC MAV dataset ships it.
CAMERA_SENSOR_SCHEMA: dict[str, Field] = {
    "sensor_type": Field(choice(("camera",), "sensor type")),
    **_COMMON,
    "T_BS": Field(_t_bs, required=True),
    "resolution": Field(numbers(sizes=(2,), hint="[width, height]", ints=True), required=True),
    "camera_model": Field(choice(("pinhole",), "camera model"), default="pinhole"),
    "intrinsics": Field(numbers(sizes=(4,), hint="[fu, fv, cu, cv]"), required=True),
    "distortion_model": Field(choice(DISTORTION_MODELS, "distortion model"), default="radial-tangential"),
    "distortion_coefficients": Field(numbers(), default=np.zeros(0)),
}
#: The IMU's sensor.yaml (noise figures are read and checked, not used: groundmap filters no IMU noise model).
IMU_SENSOR_SCHEMA: dict[str, Field] = {
    "sensor_type": Field(choice(("imu",), "sensor type")),
    **_COMMON,
    "T_BS": Field(_t_bs),
    **{
        k: Field(number(lo=0.0))
        for k in (
            "gyroscope_noise_density",
            "gyroscope_random_walk",
            "accelerometer_noise_density",
            "accelerometer_random_walk",
        )
    },
}

#: A GNSS receiver's sensor.yaml (groundmap's FolderWriter writes sensor_type, comment, rate_hz; T_BS places the
#: antenna's phase centre in the body frame).
GNSS_SENSOR_SCHEMA: dict[str, Field] = {
    "sensor_type": Field(choice(("gnss",), "sensor type")),
    **_COMMON,
    "T_BS": Field(_t_bs),
}


def read_sensor_yaml(path: Path) -> dict[str, Any]:
    """The mapping of one sensor.yaml; :class:`RigError` naming the file for an unreadable or non-YAML one."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise RigError(f"{path}: cannot read ({err})") from err
    try:
        data = load_yaml(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        problem = getattr(err, "problem", None) or "syntax error"
        where = f"line {mark.line + 1}: {problem}" if mark is not None else str(problem)
        raise RigError(f"{path}: not valid YAML ({where})") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise RigError(f"{path}: expected a mapping of sensor fields, got {type(data).__name__}")
    return data


def _camera(path: Path, data: dict[str, Any], name: str) -> tuple[CameraModel, FloatArray]:
    """The camera model and ``body_from_camera`` of a calibrated camera sensor.yaml."""
    try:
        c = check_mapping(data, "", CAMERA_SENSOR_SCHEMA)
        fu, fv, cu, cv = (float(x) for x in c["intrinsics"])
        w, h = (int(x) for x in c["resolution"])
        model = DISTORTION_MODELS[c["distortion_model"]]
        dist = np.asarray(c["distortion_coefficients"], dtype=np.float64)
        if model is None:
            if np.any(dist != 0):
                raise FieldError("distortion_coefficients", "must be empty or zero with distortion_model: none")
            model, dist = CameraModelName.PINHOLE_RADTAN, np.zeros(0)
        K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
        cam = CameraModel(w, h, K, dist, model, name)
    except (FieldError, RigError) as err:
        raise RigError(f"{path}: {err}") from err
    return cam, np.asarray(c["T_BS"], dtype=np.float64)


def _calibrated(data: dict[str, Any]) -> bool:
    return any(k in data for k in CALIBRATION_KEYS)


class SensorYamlRig:
    """What :func:`rig_from_sensor_yamls` found: the rig and the files it came from."""

    def __init__(self, rig: Rig, files: list[Path]) -> None:
        self.rig, self.files = rig, files

    @property
    def source(self) -> str:
        """One line for the user: which files the rig was built from."""
        first, *rest = self.files
        return "EuRoC sensor.yaml: " + ", ".join([str(first), *(f"{p.parent.name}/{p.name}" for p in rest)])


def rig_from_sensor_yamls(root: Path, name: str = "") -> SensorYamlRig | None:
    """The rig of a EuRoC/ASL folder ``root`` (the folder holding cam0/, cam1/, imu0/) from its sensor.yaml files,
    or None when cam0/sensor.yaml carries no calibration (or is absent). Raises :class:`RigError` naming the file
    and field for a damaged file, a calibration on one camera only, or cameras the stereo pair cannot be made of."""
    f0, f1, fi, fg = (root / d / SENSOR_YAML for d in ("cam0", "cam1", "imu0", "gnss0"))
    d0 = read_sensor_yaml(f0) if f0.is_file() else {}
    d1 = read_sensor_yaml(f1) if f1.is_file() else {}
    if not _calibrated(d0) and not _calibrated(d1):
        return None
    for have, hd, other, od in ((f0, d0, f1, d1), (f1, d1, f0, d0)):
        if _calibrated(hd) and not _calibrated(od):
            raise RigError(
                f"{other}: no camera calibration (intrinsics, resolution, T_BS) while {have.parent.name}/"
                f"{SENSOR_YAML} has one; a stereo rig needs both (or give a rig.yaml)"
            )
    left, body_from_left = _camera(f0, d0, "left")
    right, body_from_right = _camera(f1, d1, "right")
    files = [f0, f1]
    imu = None
    if fi.is_file():
        di = read_sensor_yaml(fi)
        try:
            m = check_mapping(di, "", IMU_SENSOR_SCHEMA)
        except FieldError as err:
            raise RigError(f"{fi}: {err}") from err
        if m["T_BS"] is not None:
            imu = ImuMount(m["T_BS"])
            files.append(fi)
    gnss = None
    if fg.is_file():
        try:
            g = check_mapping(read_sensor_yaml(fg), "", GNSS_SENSOR_SCHEMA)
        except FieldError as err:
            raise RigError(f"{fg}: {err}") from err
        if g["T_BS"] is not None:
            gnss = GnssMount(g["T_BS"])
            files.append(fg)
    try:
        stereo = StereoRig(left, right, invert(body_from_right) @ body_from_left)
    except RigError as err:
        raise RigError(f"{f0.parent.parent}: cam0 and cam1 sensor.yaml: {err}") from err
    rig = Rig(vehicle_from_left=body_from_left, stereo=stereo, imu=imu, name=name or "EuRoC sensor.yaml", gnss=gnss)
    return SensorYamlRig(rig, files)


def _t_bs_doc(T: FloatArray) -> dict[str, Any]:
    return {"cols": 4, "rows": 4, "data": [float(v) for v in np.asarray(T, dtype=np.float64).reshape(-1)]}


def write_sensor_yamls(rig: Rig, root: Path, rates_hz: dict[str, float] | None = None) -> list[Path]:
    """Write the rig's stereo pair and IMU mount as EuRoC sensor.yaml files in ``root/cam0``, ``cam1``, ``imu0``
    (the inverse of :func:`rig_from_sensor_yamls`; body frame = the rig's vehicle frame). ``rates_hz``: the
    ``rate_hz`` of each (keys ``cam0``, ``cam1``, ``imu0``). Returns the files written."""
    if rig.stereo is None:
        raise RigError(f"{rig.name or 'rig'}: no stereo section to write as EuRoC cam0/cam1 sensor.yaml")
    rates = dict(rates_hz or {})
    st = rig.stereo
    body_from_right = rig.vehicle_from_left @ invert(st.right_from_left)
    out: list[Path] = []
    for folder, cam, T in (("cam0", st.left, rig.vehicle_from_left), ("cam1", st.right, body_from_right)):
        equi = cam.model is CameraModelName.PINHOLE_EQUI
        doc: dict[str, Any] = {
            "sensor_type": "camera",
            "comment": f"groundmap rig {rig.name!r}, {cam.name or folder}",
            "T_BS": _t_bs_doc(T),
        }
        if folder in rates:
            doc["rate_hz"] = float(rates[folder])
        doc |= {
            "resolution": [cam.width_px, cam.height_px],
            "camera_model": "pinhole",
            "intrinsics": [cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px],
            "distortion_model": "equidistant" if equi else "radial-tangential",
            "distortion_coefficients": [float(v) for v in cam.dist],
        }
        out.append(_dump(root / folder / SENSOR_YAML, doc))
    if rig.imu is not None:
        doc = {
            "sensor_type": "imu",
            "comment": f"groundmap rig {rig.name!r}",
            "T_BS": _t_bs_doc(rig.imu.vehicle_from_imu),
        }
        if "imu0" in rates:
            doc["rate_hz"] = float(rates["imu0"])
        out.append(_dump(root / "imu0" / SENSOR_YAML, doc))
    return out


def _dump(path: Path, doc: dict[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    # safe_dump writes floats with repr: a written rig reads back bit for bit.
    path.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120), encoding="utf-8")
    return path
