"""The sensor rig: camera models, extrinsics, the VIS-NIR scan-line model, the IMU mount, clock offsets.

One YAML file (``rig.yaml``, schema in docs/rig.md) is loaded into frozen records and validated:
wrong shapes, non-orthonormal rotations and missing fields raise :class:`RigError` naming the field.
Kalibr camchains and OpenCV stereo calibration files import into the same model.

Frames: camera optical (x right, y down, z forward); vehicle (x forward, y left, z up, REP-103).
Clock offsets: ``t_common_ns = t_sensor_ns + clock_offsets_ns[sensor]``.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import yaml

from groundmap.atomic import atomic_write_text
from groundmap.errors import InputError, RigError
from groundmap.geometry import check_array, check_transform, invert
from groundmap.schema import (
    Field,
    FieldError,
    any_value,
    check_mapping,
    choice,
    integer,
    join,
    mapping,
    matrix,
    number,
    numbers,
)
from groundmap.types import FloatArray, Sensor
from groundmap.yamlio import load_yaml

# Sensor is defined in groundmap.types and re-exported here while modules still import it from here.
__all__ = [
    "RIG_SCHEMA_VERSION",
    "CameraModel",
    "CameraModelName",
    "ImuMount",
    "PlanckModel",
    "Radiometric",
    "RadiometricModel",
    "RadiometricModelName",
    "Rig",
    "Sensor",
    "StereoRig",
    "ThermalCamera",
    "VisNirScanner",
]

RIG_SCHEMA_VERSION = 1


class CameraModelName(StrEnum):
    """Projection + distortion model; names follow Kalibr (camera_model-distortion_model)."""

    PINHOLE_RADTAN = "pinhole-radtan"  # OpenCV's k1 k2 p1 p2 [k3 [k4 k5 k6]]
    PINHOLE_EQUI = "pinhole-equi"  # OpenCV fisheye / Kalibr equidistant k1 k2 k3 k4


def _matrix(value: Any, shape: tuple[int, ...], where: str) -> FloatArray:
    try:
        arr = check_array(value, shape, where)
    except InputError as err:
        raise RigError(str(err)) from err
    if not np.all(np.isfinite(arr)):
        raise RigError(f"{where}: contains non-finite values")
    return arr


def _transform(value: Any, where: str) -> FloatArray:
    T = _matrix(value, (4, 4), where)
    try:
        return check_transform(T, where)
    except InputError as err:
        raise RigError(str(err)) from err


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics of one camera: image size in px, K (3x3), distortion coefficients (OpenCV order)."""

    width_px: int
    height_px: int
    K: FloatArray
    dist: FloatArray
    model: CameraModelName = CameraModelName.PINHOLE_RADTAN
    name: str = ""

    def __post_init__(self) -> None:
        where = f"camera '{self.name}'" if self.name else "camera"
        if int(self.width_px) <= 0 or int(self.height_px) <= 0:
            raise RigError(f"{where}: image size must be positive, got {self.width_px}x{self.height_px}")
        K = _matrix(self.K, (3, 3), f"{where} K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
            raise RigError(f"{where} K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        if abs(K[0, 1]) > 1e-9 * K[0, 0]:
            raise RigError(
                f"{where} K: skew K[0][1] = {K[0, 1]} is not supported (OpenCV's and Kalibr's camera "
                "models have none); recalibrate without skew"
            )
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        allowed = {CameraModelName.PINHOLE_RADTAN: (0, 4, 5, 8), CameraModelName.PINHOLE_EQUI: (4,)}
        model = CameraModelName(self.model)
        if dist.size not in allowed[model]:
            raise RigError(f"{where}: {model.value} takes {allowed[model]} distortion coefficients, got {dist.size}")
        object.__setattr__(self, "width_px", int(self.width_px))
        object.__setattr__(self, "height_px", int(self.height_px))
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "model", model)

    @property
    def size_px(self) -> tuple[int, int]:
        """(width, height), the order OpenCV wants."""
        return (self.width_px, self.height_px)

    @property
    def fx_px(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy_px(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx_px(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy_px(self) -> float:
        return float(self.K[1, 2])

    def project(self, p_cam: npt.ArrayLike) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """Project (N, 3) points in this camera's optical frame to (N, 2) pixels with distortion.

        Returns the pixels and a mask of points in front of the camera and inside the image.
        """
        p = np.asarray(p_cam, dtype=np.float64).reshape(-1, 3)
        front = p[:, 2] > 1e-6
        uv = np.full((p.shape[0], 2), np.nan)
        if np.any(front):
            pf = p[front]
            if self.model is CameraModelName.PINHOLE_EQUI:
                zero = np.zeros(3)
                img, _ = cv2.fisheye.projectPoints(pf.reshape(-1, 1, 3), zero, zero, self.K, self.dist)
                uv[front] = img.reshape(-1, 2)
            else:
                # OpenCV's radial-tangential model written out: cv2.projectPoints also builds Jacobians and is
                # ~20x slower on the 1e5-1e6 points of a stereo cloud.
                uv[front] = self._project_radtan(pf[:, 0] / pf[:, 2], pf[:, 1] / pf[:, 2])
        inside = front & (uv[:, 0] >= -0.5) & (uv[:, 0] < self.width_px - 0.5)
        inside &= (uv[:, 1] >= -0.5) & (uv[:, 1] < self.height_px - 0.5)
        return uv, inside

    def _project_radtan(self, x: FloatArray, y: FloatArray) -> FloatArray:
        d = np.zeros(8)
        d[: self.dist.size] = self.dist
        k1, k2, p1, p2, k3, k4, k5, k6 = d
        r2 = x * x + y * y
        r4 = r2 * r2
        r6 = r4 * r2
        radial = (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6)
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        K = self.K
        return np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "model": self.model.value,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
        }

    @classmethod
    def from_dict(cls, d: Any, where: str) -> CameraModel:
        """A camera from its rig.yaml mapping (:data:`CAMERA_SCHEMA`); errors name the field under ``where``."""
        c = check_mapping(d, where, CAMERA_SCHEMA)
        try:
            return cls(c["width_px"], c["height_px"], c["K"], c["dist"], CameraModelName(c["model"]), c["name"])
        except RigError as err:
            raise RigError(f"{where}: {err}") from err


@dataclass(frozen=True, eq=False)
class StereoRig:
    """The stereo pair: two cameras and ``right_from_left`` (the left camera is the reference)."""

    left: CameraModel
    right: CameraModel
    right_from_left: FloatArray

    def __post_init__(self) -> None:
        T = _transform(self.right_from_left, "stereo.right_from_left")
        object.__setattr__(self, "right_from_left", T)
        if self.left.size_px != self.right.size_px:
            raise RigError(f"stereo: left and right image sizes differ ({self.left.size_px} vs {self.right.size_px})")
        if self.baseline_m < 1e-4:
            raise RigError(f"stereo.right_from_left: baseline {self.baseline_m:.2e} m is too small to triangulate")

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.right_from_left[:3, 3]))


class RadiometricModelName(StrEnum):
    LINEAR = "linear"  # t_degc = gain_degc_per_count * counts + offset_degc
    PLANCK = "planck"  # FLIR radiometric raw counts: the camera's Planck constants, emissivity, reflection, air


@dataclass(frozen=True)
class RadiometricModel:
    """16-bit thermal counts -> degrees C.

    The default is the Optris/Micro-Epsilon TIM160 convention (the paper's camera): t = (counts - 1000) / 10.
    """

    gain_degc_per_count: float = 0.1
    offset_degc: float = -100.0
    model: RadiometricModelName = RadiometricModelName.LINEAR

    def __post_init__(self) -> None:
        if not np.isfinite(self.gain_degc_per_count) or self.gain_degc_per_count == 0:
            raise RigError("thermal.radiometric.gain_degc_per_count must be finite and non-zero")
        if not np.isfinite(self.offset_degc):
            raise RigError("thermal.radiometric.offset_degc must be finite")
        object.__setattr__(self, "model", RadiometricModelName(self.model))

    def counts_to_degc(self, counts: npt.ArrayLike) -> npt.NDArray[np.float32]:
        c = np.asarray(counts, dtype=np.float32)
        return (c * np.float32(self.gain_degc_per_count) + np.float32(self.offset_degc)).astype(np.float32)

    def degc_to_counts(self, t_degc: npt.ArrayLike) -> npt.NDArray[np.uint16]:
        c = (np.asarray(t_degc, dtype=np.float64) - self.offset_degc) / self.gain_degc_per_count
        return np.clip(np.rint(c), 0, 65535).astype(np.uint16)

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.value,
            "gain_degc_per_count": self.gain_degc_per_count,
            "offset_degc": self.offset_degc,
        }


#: FLIR's atmospheric transmission constants as most FLIR cameras publish them (ExifTool AtmosphericTransAlpha1,
#: AtmosphericTransAlpha2, AtmosphericTransBeta1, AtmosphericTransBeta2, AtmosphericTransX; these are the FLIR
#: SC660's, the values Thermimage's raw2temp defaults to).
FLIR_ATMOSPHERE = {"alpha1": 0.006569, "alpha2": 0.01262, "beta1": -0.002276, "beta2": -0.00667, "x": 1.9}
_KELVIN = 273.15


@dataclass(frozen=True)
class PlanckModel:
    """FLIR radiometric cameras' raw 16-bit counts -> degrees C (the model FLIR publishes with the counts).

    The camera's factory calibration maps a black body's temperature T (K) to the counts it gives:
    ``S(T) = R1 / (R2 * (exp(B / T) - F)) - O`` (ExifTool tags PlanckR1, PlanckR2, PlanckB, PlanckF, PlanckO), so
    ``T = B / ln(R1 / (R2 * (S + O)) + F)``. What reaches the sensor is not the object's black-body signal alone:
    an object of emissivity E also reflects its surroundings (ReflectedApparentTemperature), the air between
    transmits tau and emits the rest at AtmosphericTemperature, and an IR window (IRWindowTransmission,
    IRWindowTemperature) does the same. Counts are linear in radiance, so the recorded counts are

        S_raw = tau2 * (W * (tau1 * (E * S_obj + (1 - E) * S_refl) + (1 - tau1) * S_atm) + (1 - W) * S_win)
                + (1 - tau2) * S_atm

    with the air split in two halves around the window (tau1 = tau2; Minkina & Dudzik 2009, the conversion of
    ExifTool's FLIR forum thread and of Thermimage's raw2temp). The object's S_obj is solved from S_raw and turned
    into its temperature. ``atmospheric_transmission`` gives the whole path's tau directly; without it tau follows
    from ``object_distance_m``, ``relative_humidity_percent`` and the air temperature with FLIR's constants
    (:data:`FLIR_ATMOSPHERE`). Temperatures in degrees C; the air and window temperatures default to the reflected
    one (as FLIR's software does). See docs/rig.md for where each constant is on a camera.
    """

    planck_r1: float
    planck_r2: float
    planck_b: float
    planck_f: float
    planck_o: float
    emissivity: float = 1.0
    reflected_temperature_degc: float = 20.0
    atmospheric_temperature_degc: float | None = None  # None: the reflected temperature
    atmospheric_transmission: float | None = None  # whole path; None: from object distance and humidity
    object_distance_m: float = 1.0
    relative_humidity_percent: float = 50.0
    window_transmission: float = 1.0
    window_temperature_degc: float | None = None  # None: the reflected temperature
    atmospheric_trans_alpha1: float = FLIR_ATMOSPHERE["alpha1"]
    atmospheric_trans_alpha2: float = FLIR_ATMOSPHERE["alpha2"]
    atmospheric_trans_beta1: float = FLIR_ATMOSPHERE["beta1"]
    atmospheric_trans_beta2: float = FLIR_ATMOSPHERE["beta2"]
    atmospheric_trans_x: float = FLIR_ATMOSPHERE["x"]
    model: RadiometricModelName = RadiometricModelName.PLANCK

    def __post_init__(self) -> None:
        object.__setattr__(self, "model", RadiometricModelName(self.model))
        where = "thermal.radiometric"
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name != "model" and value is not None and not np.isfinite(value):
                raise RigError(f"{where}.{f.name} must be finite, got {value}")
        for name in ("planck_r1", "planck_r2", "planck_b"):
            if not getattr(self, name) > 0:
                raise RigError(f"{where}.{name} must be > 0, got {getattr(self, name)}")
        for name in ("emissivity", "window_transmission", "atmospheric_transmission"):
            value = getattr(self, name)
            if value is not None and not 0 < value <= 1:
                raise RigError(f"{where}.{name} must be in (0, 1], got {value}")
        if self.object_distance_m < 0:
            raise RigError(f"{where}.object_distance_m must be >= 0, got {self.object_distance_m}")
        if not 0 <= self.relative_humidity_percent <= 100:
            raise RigError(
                f"{where}.relative_humidity_percent must be in [0, 100], got {self.relative_humidity_percent} "
                "(exiftool -n gives RelativeHumidity as a fraction: multiply by 100)"
            )
        g, _ = self._gain_offset_counts
        if not (np.isfinite(g) and g > 0):
            raise RigError(f"{where}: emissivity and transmissions give no signal of the object (gain {g})")

    def blackbody_counts(self, t_degc: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The counts a black body at ``t_degc`` gives (the factory calibration), float64."""
        t_k = np.asarray(t_degc, dtype=np.float64) + _KELVIN
        return self.planck_r1 / (self.planck_r2 * (np.exp(self.planck_b / t_k) - self.planck_f)) - self.planck_o

    @property
    def air_transmission_half(self) -> float:
        """tau of half the path (tau1 = tau2), given or from FLIR's humidity model."""
        if self.atmospheric_transmission is not None:
            return float(np.sqrt(self.atmospheric_transmission))
        t = self._air_degc
        # water vapour from relative humidity and air temperature (FLIR's polynomial, as in ExifTool's thread)
        h2o = (self.relative_humidity_percent / 100.0) * np.exp(
            1.5587 + 0.06939 * t - 0.00027816 * t**2 + 0.00000068455 * t**3
        )
        d = np.sqrt(self.object_distance_m / 2.0)
        x = self.atmospheric_trans_x
        a1 = self.atmospheric_trans_alpha1 + self.atmospheric_trans_beta1 * np.sqrt(h2o)
        a2 = self.atmospheric_trans_alpha2 + self.atmospheric_trans_beta2 * np.sqrt(h2o)
        return float(x * np.exp(-d * a1) + (1.0 - x) * np.exp(-d * a2))

    @property
    def _air_degc(self) -> float:
        a = self.atmospheric_temperature_degc
        return self.reflected_temperature_degc if a is None else a

    @property
    def _gain_offset_counts(self) -> tuple[float, float]:
        """(g, c0) with ``S_raw = g * S_obj + c0``: what the object's own signal is scaled by, and what the
        surroundings, the air and the window add."""
        e, w, tau = self.emissivity, self.window_transmission, self.air_transmission_half
        win = self.reflected_temperature_degc if self.window_temperature_degc is None else self.window_temperature_degc
        s_refl, s_atm, s_win = (
            float(v) for v in self.blackbody_counts([self.reflected_temperature_degc, self._air_degc, win])
        )
        gain = tau * w * tau * e
        offset = tau * (w * (tau * (1.0 - e) * s_refl + (1.0 - tau) * s_atm) + (1.0 - w) * s_win) + (1.0 - tau) * s_atm
        return gain, offset

    def counts_to_degc(self, counts: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Raw counts (any shape, integer or bilinearly sampled) -> degC, float32; NaN where the counts are below
        what any object temperature gives (the log's argument is not > 1)."""
        g, c0 = self._gain_offset_counts
        s_obj = (np.asarray(counts, dtype=np.float64) - c0) / g
        with np.errstate(divide="ignore", invalid="ignore"):
            arg = self.planck_r1 / (self.planck_r2 * (s_obj + self.planck_o)) + self.planck_f
            t = self.planck_b / np.log(arg) - _KELVIN
        t = np.where((s_obj + self.planck_o > 0) & (arg > 1), t, np.nan)
        return t.astype(np.float32)

    def degc_to_counts(self, t_degc: npt.ArrayLike) -> npt.NDArray[np.uint16]:
        """The raw counts an object at ``t_degc`` gives through this scene (the simulator's camera), uint16."""
        g, c0 = self._gain_offset_counts
        raw = g * self.blackbody_counts(t_degc) + c0
        return np.clip(np.rint(np.nan_to_num(raw, nan=0.0)), 0, 65535).astype(np.uint16)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"model": self.model.value}
        for f in dataclasses.fields(self):
            if f.name != "model" and (value := getattr(self, f.name)) is not None:
                d[f.name] = value
        return d


#: A thermal camera's counts-to-degrees model: linear (gain, offset) or FLIR's Planck model.
Radiometric = RadiometricModel | PlanckModel


@dataclass(frozen=True, eq=False)
class ThermalCamera:
    camera: CameraModel
    thermal_from_left: FloatArray
    radiometric: Radiometric = field(default_factory=RadiometricModel)

    def __post_init__(self) -> None:
        object.__setattr__(self, "thermal_from_left", _transform(self.thermal_from_left, "thermal.thermal_from_left"))


@dataclass(frozen=True, eq=False)
class VisNirScanner:
    """A VIS-NIR line-scan camera registered to the left camera by its scan line.

    Spatial pixel ``p`` (0 .. n_pixels-1) images the scene point seen at left-image (raw, distorted) pixel
    ``(u(p), v(p))``, with ``u`` and ``v`` polynomials in ``p`` (coefficients low order first). This is the
    paper's lamp-sweep calibration; it is exact when the scan plane contains the left camera's optical centre
    and a good approximation when the two are a few cm apart and the ground is metres away.
    """

    n_pixels: int
    wavelengths_nm: FloatArray
    u_coeffs: FloatArray
    v_coeffs: FloatArray

    def __post_init__(self) -> None:
        if int(self.n_pixels) < 1:
            raise RigError(f"visnir.n_pixels must be >= 1, got {self.n_pixels}")
        wl = np.asarray(self.wavelengths_nm, dtype=np.float64).reshape(-1)
        if wl.size < 1 or not np.all(np.isfinite(wl)) or np.any(np.diff(wl) <= 0):
            raise RigError("visnir.wavelengths_nm must be a non-empty, strictly increasing list of wavelengths in nm")
        for name in ("u_coeffs", "v_coeffs"):
            c = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if c.size < 1 or not np.all(np.isfinite(c)):
                raise RigError(f"visnir.scan_line_in_left.{name} must be a non-empty list of finite numbers")
            object.__setattr__(self, name, c)
        object.__setattr__(self, "n_pixels", int(self.n_pixels))
        object.__setattr__(self, "wavelengths_nm", wl)

    def line_in_left_px(self, pixel: npt.ArrayLike | None = None) -> FloatArray:
        """(P, 2) left-image (u, v) of the given spatial pixels (all pixels when None)."""
        p = np.arange(self.n_pixels, dtype=np.float64) if pixel is None else np.asarray(pixel, dtype=np.float64)
        return np.stack(
            [np.polynomial.polynomial.polyval(p, self.u_coeffs), np.polynomial.polynomial.polyval(p, self.v_coeffs)],
            axis=-1,
        )


@dataclass(frozen=True, eq=False)
class ImuMount:
    vehicle_from_imu: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "vehicle_from_imu", _transform(self.vehicle_from_imu, "imu.vehicle_from_imu"))


@dataclass(frozen=True, eq=False)
class GnssMount:
    """Where the GNSS antenna's phase centre sits on the vehicle: ``vehicle_from_gnss`` (only its translation, the
    lever arm, matters for a position fix; a full transform is kept so a dual-antenna heading can use it)."""

    vehicle_from_gnss: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "vehicle_from_gnss", _transform(self.vehicle_from_gnss, "gnss.vehicle_from_gnss"))

    @property
    def lever_arm_vehicle_m(self) -> FloatArray:
        return np.asarray(self.vehicle_from_gnss[:3, 3], dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Rig:
    """Everything needed to put every sensor's data in the vehicle frame and on one clock.

    Every sensor section is optional: a layer whose sensor is absent is skipped, never faked.
    """

    vehicle_from_left: FloatArray = field(default_factory=lambda: np.eye(4))
    stereo: StereoRig | None = None
    thermal: ThermalCamera | None = None
    visnir: VisNirScanner | None = None
    imu: ImuMount | None = None
    clock_offsets_ns: dict[str, int] = field(default_factory=dict)
    name: str = ""
    gnss: GnssMount | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "vehicle_from_left", _transform(self.vehicle_from_left, "vehicle_from_left"))
        offsets: dict[str, int] = {}
        for key, value in dict(self.clock_offsets_ns).items():
            try:
                sensor = Sensor(key)
            except ValueError as err:
                known = ", ".join(s.value for s in Sensor)
                raise RigError(f"clock_offsets_ns: unknown sensor {key!r} (known: {known})") from err
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise RigError(f"clock_offsets_ns.{key}: must be an integer number of nanoseconds, got {value!r}")
            offsets[sensor.value] = int(value)
        object.__setattr__(self, "clock_offsets_ns", offsets)

    def clock_offset_ns(self, sensor: Sensor | str) -> int:
        return self.clock_offsets_ns.get(Sensor(sensor).value, 0)

    @property
    def left_from_vehicle(self) -> FloatArray:
        return invert(self.vehicle_from_left)

    def replace(self, **changes: Any) -> Rig:
        return dataclasses.replace(self, **changes)

    # ---------------------------------------------------------------- YAML
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "groundmap_rig": RIG_SCHEMA_VERSION,
            "name": self.name,
            "vehicle_from_left": self.vehicle_from_left.tolist(),
        }
        if self.stereo is not None:
            d["stereo"] = {
                "left": self.stereo.left.to_dict(),
                "right": self.stereo.right.to_dict(),
                "right_from_left": self.stereo.right_from_left.tolist(),
            }
        if self.thermal is not None:
            d["thermal"] = {
                "camera": self.thermal.camera.to_dict(),
                "thermal_from_left": self.thermal.thermal_from_left.tolist(),
                "radiometric": self.thermal.radiometric.to_dict(),
            }
        if self.visnir is not None:
            d["visnir"] = {
                "n_pixels": self.visnir.n_pixels,
                "wavelengths_nm": self.visnir.wavelengths_nm.tolist(),
                "scan_line_in_left": {
                    "u_coeffs": self.visnir.u_coeffs.tolist(),
                    "v_coeffs": self.visnir.v_coeffs.tolist(),
                },
            }
        if self.imu is not None:
            d["imu"] = {"vehicle_from_imu": self.imu.vehicle_from_imu.tolist()}
        if self.gnss is not None:
            d["gnss"] = {"vehicle_from_gnss": self.gnss.vehicle_from_gnss.tolist()}
        d["clock_offsets_ns"] = dict(self.clock_offsets_ns)
        return d

    @classmethod
    def from_dict(cls, d: Any, source: str = "rig") -> Rig:
        """A rig from its YAML mapping (schema: docs/rig.md, :data:`RIG_SCHEMA`). Every key at every level must be
        known: a typo (``distortion:`` for ``dist:``) would otherwise drop a calibration without a word."""
        if not isinstance(d, dict):
            raise RigError(f"{source}: expected a mapping, got {type(d).__name__}")
        version = d.get("groundmap_rig")
        if version is None:
            raise RigError(
                f"{source}: not a groundmap rig (no 'groundmap_rig' version key); "
                "import Kalibr or OpenCV files with Rig.from_kalibr / Rig.from_opencv"
            )
        if version != RIG_SCHEMA_VERSION:
            raise RigError(f"{source}: rig schema version {version!r} is not supported (expected {RIG_SCHEMA_VERSION})")
        try:
            r = check_mapping(d, "", RIG_SCHEMA)
            return cls._from_checked(r)
        except FieldError as err:
            raise RigError(f"{source}: {err}") from err
        except RigError as err:
            raise RigError(f"{source}: {err}") from err

    @classmethod
    def _from_checked(cls, r: dict[str, Any]) -> Rig:
        stereo = thermal = visnir = imu = None
        if (s := r["stereo"]) is not None:
            stereo = StereoRig(
                CameraModel.from_dict(s["left"], "stereo.left"),
                CameraModel.from_dict(s["right"], "stereo.right"),
                s["right_from_left"],
            )
        if (t := r["thermal"]) is not None:
            radiometric = t["radiometric"] or RadiometricModel()  # parsed by _radiometric (its model's keys)
            thermal = ThermalCamera(
                CameraModel.from_dict(t["camera"], "thermal.camera"), t["thermal_from_left"], radiometric
            )
        if (v := r["visnir"]) is not None:
            line = v["scan_line_in_left"]
            visnir = VisNirScanner(v["n_pixels"], v["wavelengths_nm"], line["u_coeffs"], line["v_coeffs"])
        if (i := r["imu"]) is not None:
            imu = ImuMount(i["vehicle_from_imu"])
        gnss = GnssMount(g["vehicle_from_gnss"]) if (g := r["gnss"]) is not None else None
        offsets = {k: n for k, n in (r["clock_offsets_ns"] or {}).items() if n is not None}
        return cls(
            vehicle_from_left=r["vehicle_from_left"] if r["vehicle_from_left"] is not None else np.eye(4),
            stereo=stereo,
            thermal=thermal,
            visnir=visnir,
            imu=imu,
            clock_offsets_ns=offsets,
            name=r["name"],
            gnss=gnss,
        )

    def save(self, path: str | Path) -> None:
        """Write the rig as YAML (atomically: a temporary file, then a rename)."""
        atomic_write_text(
            Path(path),
            "# groundmap rig, schema: docs/rig.md\n"
            + yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, width=120),
        )

    @classmethod
    def load(cls, path: str | Path) -> Rig:
        """Load ``rig.yaml``; Kalibr camchains and OpenCV calibration files are recognised and imported."""
        path = Path(path)
        text = _read_text(path)
        if "%YAML:1.0" in text.splitlines()[0:1] or path.suffix == ".xml":
            return cls.from_opencv(path)
        try:
            data = load_yaml(text)
        except yaml.YAMLError as err:
            raise RigError(f"{path}: not valid YAML ({_yaml_where(err)})") from err
        if isinstance(data, dict) and "cam0" in data and "groundmap_rig" not in data:
            return cls.from_kalibr(path)
        if isinstance(data, dict) and "imu0" in data and "groundmap_rig" not in data:
            raise RigError(
                f"{path}: a Kalibr IMU file (imu0: noise densities, rate) holds no camera and no IMU mount; load the "
                "camchain-imucam.yaml Kalibr wrote beside it (its cam0.T_cam_imu is the IMU mount)"
            )
        try:
            return cls.from_dict(data, str(path))
        except RigError as err:
            msg = str(err)
            raise RigError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from err

    # ---------------------------------------------------------------- imports
    @classmethod
    def from_kalibr(cls, path: str | Path, vehicle_from_left: FloatArray | None = None) -> Rig:
        """Import a Kalibr camchain (``camchain.yaml`` or ``camchain-imucam.yaml``).

        cam0 -> left, cam1 -> right, cam2 (optional) -> thermal. ``T_cn_cnm1`` chains each camera to the previous
        one; ``T_cam_imu`` of cam0 gives the IMU mount; ``timeshift_cam_imu`` (s, t_imu = t_cam + shift) gives
        the IMU clock offset relative to the cameras.
        """
        path = Path(path)
        try:
            data = load_yaml(_read_text(path))
        except yaml.YAMLError as err:
            raise RigError(f"{path}: not valid YAML ({_yaml_where(err)})") from err
        if not isinstance(data, dict) or "cam0" not in data or "cam1" not in data:
            raise RigError(f"{path}: not a Kalibr stereo camchain (needs cam0 and cam1)")
        try:
            chain = check_mapping(data, "", KALIBR_SCHEMA)
            cams = [_kalibr_camera(chain[f"cam{i}"], f"cam{i}") for i in range(3) if chain[f"cam{i}"] is not None]
            right_from_left = _transform(_kalibr_field(chain["cam1"], "T_cn_cnm1", "cam1"), "cam1.T_cn_cnm1")
            stereo = StereoRig(cams[0], cams[1], right_from_left)
            thermal = None
            if len(cams) > 2:
                thermal_from_right = _transform(_kalibr_field(chain["cam2"], "T_cn_cnm1", "cam2"), "cam2.T_cn_cnm1")
                thermal = ThermalCamera(cams[2], thermal_from_right @ right_from_left)
            vfl = np.eye(4) if vehicle_from_left is None else vehicle_from_left
            imu = None
            offsets: dict[str, int] = {}
            cam0 = chain["cam0"]
            if cam0["T_cam_imu"] is not None:
                left_from_imu = _transform(cam0["T_cam_imu"], "cam0.T_cam_imu")
                imu = ImuMount(vfl @ left_from_imu)
                # Kalibr: t_imu = t_cam + timeshift. With the cameras as the common clock, IMU stamps map back.
                shift_s = cam0["timeshift_cam_imu"] or 0.0
                offsets["imu"] = -round(shift_s * 1e9)
            return cls(
                vehicle_from_left=vfl, stereo=stereo, thermal=thermal, imu=imu, clock_offsets_ns=offsets, name=path.stem
            )
        except (RigError, FieldError) as err:
            raise RigError(f"{path}: {err}") from err

    @classmethod
    def from_opencv(
        cls, path: str | Path, image_size_px: tuple[int, int] | None = None, vehicle_from_left: FloatArray | None = None
    ) -> Rig:
        """Import an OpenCV stereo calibration (FileStorage YAML/XML with M1 D1 M2 D2 R T).

        ``stereo_calib.cpp`` writes intrinsics and extrinsics to two files; give either and the other is
        looked for beside it (``intrinsics.yml`` / ``extrinsics.yml``). The image size is read from
        ``image_width``/``image_height`` or ``imageSize`` when present, else it must be passed.
        """
        path = Path(path)
        _read_text(path)  # existence and readability, with our message
        nodes: dict[str, Any] = {}
        candidates = [path] + [path.with_name(n) for n in ("intrinsics.yml", "extrinsics.yml") if path.name != n]
        for p in candidates:
            if not p.is_file():
                continue
            try:
                fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
            except (cv2.error, SystemError) as err:  # a parse error comes as a SystemError caused by cv2.error
                raise RigError(f"{p}: OpenCV could not parse this calibration file ({_cv_reason(err)})") from err
            if not fs.isOpened():
                raise RigError(f"{p}: OpenCV could not parse this calibration file")
            values: dict[str, Any] = {}
            try:
                root = fs.root()
                if not root.isMap():
                    raise RigError(f"{p}: not an OpenCV calibration (the file's top level is no mapping of nodes)")
                for key in root.keys():  # noqa: SIM118 (a FileNode, no dict)
                    try:
                        values[str(key)] = _opencv_value(root.getNode(key))
                    except (cv2.error, SystemError) as err:  # a matrix node without its dt, rows or data
                        raise RigError(f"{p}: {key}: OpenCV cannot read this node ({_cv_reason(err)})") from err
            finally:
                fs.release()
            try:
                checked = check_mapping(values, "", OPENCV_SCHEMA)
            except FieldError as err:
                raise RigError(f"{p}: {err}") from err
            for key, value in checked.items():
                if value is not None and nodes.get(key) is None:
                    nodes[key] = value
        missing = [k for k in ("M1", "D1", "M2", "D2", "R", "T") if nodes.get(k) is None]
        if missing:
            raise RigError(
                f"{path}: OpenCV stereo calibration lacks {missing} (looked in "
                f"{[str(p) for p in candidates if p.is_file()]})"
            )
        if image_size_px is None:
            if nodes.get("imageSize") is not None:
                w, h = (int(v) for v in np.asarray(nodes["imageSize"]).reshape(-1)[:2])
            elif nodes.get("image_width") is not None and nodes.get("image_height") is not None:
                w, h = int(nodes["image_width"]), int(nodes["image_height"])
            else:
                raise RigError(f"{path}: no image size in the file; pass image_size_px=(width, height)")
        else:
            w, h = image_size_px
        try:
            left = CameraModel(w, h, nodes["M1"], np.asarray(nodes["D1"]).reshape(-1), name="left")
            right = CameraModel(w, h, nodes["M2"], np.asarray(nodes["D2"]).reshape(-1), name="right")
            R: FloatArray = np.asarray(nodes["R"], dtype=np.float64)
            if R.size == 3:
                R = np.asarray(cv2.Rodrigues(R.reshape(3))[0], dtype=np.float64)
            right_from_left = np.eye(4)
            right_from_left[:3, :3] = R
            right_from_left[:3, 3] = np.asarray(nodes["T"], dtype=np.float64).reshape(3)
            stereo = StereoRig(left, right, right_from_left)
        except RigError as err:
            raise RigError(f"{path}: {err}") from err
        return cls(
            vehicle_from_left=np.eye(4) if vehicle_from_left is None else vehicle_from_left,
            stereo=stereo,
            name=path.stem,
        )


def _kalibr_camera(d: dict[str, Any], where: str) -> CameraModel:
    proj, distm = d["camera_model"], d["distortion_model"]
    if proj != "pinhole" or distm not in ("radtan", "equidistant", "none"):
        raise RigError(f"{where}: Kalibr model {proj}-{distm} is not supported (pinhole with radtan, equidistant)")
    fu, fv, pu, pv = (float(x) for x in d["intrinsics"])
    w, h = (int(x) for x in d["resolution"])
    coeffs = [] if distm == "none" or d["distortion_coeffs"] is None else list(d["distortion_coeffs"])
    model = CameraModelName.PINHOLE_EQUI if distm == "equidistant" else CameraModelName.PINHOLE_RADTAN
    K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])
    try:
        return CameraModel(w, h, K, np.asarray(coeffs), model, name=d["rostopic"] or where)
    except RigError as err:
        raise RigError(f"{where}: {err}") from err


def _kalibr_field(cam: dict[str, Any], key: str, where: str) -> Any:
    if cam[key] is None:
        raise RigError(f"{where}: missing required field(s) [{key!r}]")
    return cam[key]


def _opencv_value(node: Any) -> Any:
    """A FileStorage node as a Python value: matrices as arrays, sequences as lists, scalars, text."""
    if node.isMap():
        mat = node.mat()
        return mat if mat is not None else {str(k): _opencv_value(node.getNode(k)) for k in node.keys()}  # noqa: SIM118
    if node.isSeq():
        return [_opencv_value(node.at(i)) for i in range(node.size())]
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return float(node.real())
    if node.isString():
        return str(node.string())
    return None


def _cv_reason(err: BaseException) -> str:
    """OpenCV's own words, without its source path: ``... in function 'FILE(2): Missing , between the elements'``
    -> ``line 2: Missing , between the elements``."""
    cause = err.__cause__ if isinstance(err, SystemError) and err.__cause__ is not None else err
    text = str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__
    found = re.search(r"\((\d+)\): (.*?)'?$", text)
    return f"line {found.group(1)}: {found.group(2)}" if found else text


def _wavelengths(value: Any, where: str) -> FloatArray:
    """A list of nm, or {start_nm, step_nm, count} for a regular grid."""
    if isinstance(value, dict):
        g = check_mapping(value, where, WAVELENGTH_GRID_SCHEMA)
        grid: FloatArray = g["start_nm"] + g["step_nm"] * np.arange(g["count"], dtype=np.float64)
        return grid
    arr: FloatArray = numbers(min_size=1)(value, where)
    return arr


def _name(value: Any, where: str) -> str:
    """Free text; a number written without quotes (``name: 2024``) is its text."""
    if isinstance(value, dict | list):
        raise FieldError(where, f"expected text, got {type(value).__name__}")
    return str(value)


def _clock_offset(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise FieldError(where, f"must be an integer number of nanoseconds, got {value!r}")
    return int(value)


def _rotation(value: Any, where: str) -> FloatArray:
    """OpenCV's R: a 3x3 matrix or a Rodrigues vector."""
    vector = value.size == 3 if isinstance(value, np.ndarray) else isinstance(value, list) and len(value) == 3
    if vector and not (isinstance(value, list) and any(isinstance(v, list) for v in value)):
        rvec: FloatArray = numbers(sizes=(3,))(value, where)
        return np.asarray(cv2.Rodrigues(rvec.reshape(3))[0], dtype=np.float64)
    R: FloatArray = matrix(3, 3)(value, where)
    return R


_TRANSFORM = matrix(4, 4)

#: A camera model in rig.yaml.
CAMERA_SCHEMA: dict[str, Field] = {
    "name": Field(_name, default=""),
    "model": Field(
        choice((m.value for m in CameraModelName), "camera model"), default=CameraModelName.PINHOLE_RADTAN.value
    ),
    "width_px": Field(integer(lo=1, hi=1_000_000), required=True),
    "height_px": Field(integer(lo=1, hi=1_000_000), required=True),
    "K": Field(matrix(3, 3), required=True),
    "dist": Field(numbers(), default=np.zeros(0)),
}
WAVELENGTH_GRID_SCHEMA: dict[str, Field] = {
    "start_nm": Field(number(positive=True), required=True),
    "step_nm": Field(number(positive=True), required=True),
    "count": Field(integer(lo=1), required=True),
}
_RADIOMETRIC_MODEL = Field(choice((m.value for m in RadiometricModelName), "radiometric model"), default="linear")
#: thermal.radiometric with ``model: linear`` (the default).
LINEAR_RADIOMETRIC_SCHEMA: dict[str, Field] = {
    "model": _RADIOMETRIC_MODEL,
    "gain_degc_per_count": Field(number(nonzero=True), default=0.1),
    "offset_degc": Field(number(), default=-100.0),
}
#: thermal.radiometric with ``model: planck``: FLIR's constants (exiftool -Planck* -Emissivity ... IMAGE).
PLANCK_RADIOMETRIC_SCHEMA: dict[str, Field] = {
    "model": _RADIOMETRIC_MODEL,
    **{k: Field(number(positive=True), required=True) for k in ("planck_r1", "planck_r2", "planck_b")},
    "planck_f": Field(number(), required=True),
    "planck_o": Field(number(), required=True),
    "emissivity": Field(number(positive=True, hi=1.0), default=1.0),
    "reflected_temperature_degc": Field(number(lo=-_KELVIN), default=20.0),
    "atmospheric_temperature_degc": Field(number(lo=-_KELVIN)),
    "atmospheric_transmission": Field(number(positive=True, hi=1.0)),
    "object_distance_m": Field(number(lo=0.0)),
    "relative_humidity_percent": Field(number(lo=0.0, hi=100.0)),
    "window_transmission": Field(number(positive=True, hi=1.0), default=1.0),
    "window_temperature_degc": Field(number(lo=-_KELVIN)),
    **{f"atmospheric_trans_{k}": Field(number(), default=v) for k, v in FLIR_ATMOSPHERE.items()},
}


def _radiometric(value: Any, where: str) -> Radiometric:
    """thermal.radiometric: its ``model`` first, then that model's keys (a key of the other model is unknown)."""
    model = value.get("model") if isinstance(value, dict) else None
    name = RadiometricModelName(
        _RADIOMETRIC_MODEL.check(model, join(where, "model")) if model is not None else "linear"
    )
    # A key of the other model is a model mixed up, not a typo: say so (constants without ``model: planck`` would
    # otherwise be refused as unknown keys, or worse, read as the linear model's defaults if dropped)
    mine, other = (
        (LINEAR_RADIOMETRIC_SCHEMA, PLANCK_RADIOMETRIC_SCHEMA)
        if name is RadiometricModelName.LINEAR
        else (PLANCK_RADIOMETRIC_SCHEMA, LINEAR_RADIOMETRIC_SCHEMA)
    )
    for key in value if isinstance(value, dict) else ():
        if key in other and key not in mine:
            hint = (
                "(add model: planck)" if name is RadiometricModelName.LINEAR else "(docs/rig.md, thermal.radiometric)"
            )
            other_name = "planck" if name is RadiometricModelName.LINEAR else "linear"
            raise FieldError(join(where, key), f"a key of the {other_name} model, not of model: {name.value} {hint}")
    if name is RadiometricModelName.LINEAR:
        r = check_mapping(value, where, LINEAR_RADIOMETRIC_SCHEMA)
        return RadiometricModel(r["gain_degc_per_count"], r["offset_degc"], name)
    r = check_mapping(value, where, PLANCK_RADIOMETRIC_SCHEMA)
    if r["atmospheric_transmission"] is not None and (
        r["object_distance_m"] is not None or r["relative_humidity_percent"] is not None
    ):
        raise FieldError(
            join(where, "atmospheric_transmission"),
            "give the air's transmission or object_distance_m / relative_humidity_percent to compute it, not both",
        )
    r["object_distance_m"] = 1.0 if r["object_distance_m"] is None else r["object_distance_m"]
    r["relative_humidity_percent"] = 50.0 if r["relative_humidity_percent"] is None else r["relative_humidity_percent"]
    del r["model"]
    return PlanckModel(**r)


#: rig.yaml, schema version 1 (docs/rig.md).
RIG_SCHEMA: dict[str, Field] = {
    "groundmap_rig": Field(integer(lo=1), required=True),
    "name": Field(_name, default=""),
    "vehicle_from_left": Field(_TRANSFORM),
    "stereo": Field(
        mapping(
            {
                "left": Field(any_value, required=True),  # checked by CameraModel.from_dict with its own path
                "right": Field(any_value, required=True),
                "right_from_left": Field(_TRANSFORM, required=True),
            }
        )
    ),
    "thermal": Field(
        mapping(
            {
                "camera": Field(any_value, required=True),
                "thermal_from_left": Field(_TRANSFORM, required=True),
                "radiometric": Field(_radiometric),
            }
        )
    ),
    "visnir": Field(
        mapping(
            {
                "n_pixels": Field(integer(lo=1), required=True),
                "wavelengths_nm": Field(_wavelengths, required=True),
                "scan_line_in_left": Field(
                    mapping(
                        {
                            "u_coeffs": Field(numbers(min_size=1), required=True),
                            "v_coeffs": Field(numbers(min_size=1), required=True),
                        }
                    ),
                    required=True,
                ),
            }
        )
    ),
    "imu": Field(mapping({"vehicle_from_imu": Field(_TRANSFORM, required=True)})),
    "gnss": Field(mapping({"vehicle_from_gnss": Field(_TRANSFORM, required=True)})),
    "clock_offsets_ns": Field(mapping({s.value: Field(_clock_offset) for s in Sensor})),
}

#: One camera of a Kalibr camchain (camchain.yaml / camchain-imucam.yaml), as Kalibr writes it.
KALIBR_CAMERA_SCHEMA: dict[str, Field] = {
    "camera_model": Field(choice(("pinhole", "omni", "eucm", "ds"), "Kalibr camera model"), default="pinhole"),
    "distortion_model": Field(
        choice(("radtan", "equidistant", "fov", "none"), "Kalibr distortion model"), default="radtan"
    ),
    "intrinsics": Field(numbers(sizes=(4,), hint="[fu, fv, pu, pv]"), required=True),
    "resolution": Field(numbers(sizes=(2,), hint="[width, height]", ints=True), required=True),
    "distortion_coeffs": Field(numbers()),
    "rostopic": Field(_name),
    "T_cn_cnm1": Field(_TRANSFORM),
    "T_cam_imu": Field(_TRANSFORM),
    "timeshift_cam_imu": Field(number()),
    "cam_overlaps": Field(numbers(ints=True)),
}
KALIBR_SCHEMA: dict[str, Field] = {
    "cam0": Field(mapping(KALIBR_CAMERA_SCHEMA), required=True),
    "cam1": Field(mapping(KALIBR_CAMERA_SCHEMA), required=True),
    "cam2": Field(mapping(KALIBR_CAMERA_SCHEMA)),
}

_MAT = any_value  # OpenCV matrices: shapes are checked where they are used, with the camera named
#: What OpenCV's stereo_calib.cpp and calibration.cpp samples write to a FileStorage file.
OPENCV_SCHEMA: dict[str, Field] = {
    "M1": Field(matrix(3, 3)),
    "M2": Field(matrix(3, 3)),
    "D1": Field(numbers()),
    "D2": Field(numbers()),
    "R": Field(_rotation),
    "T": Field(numbers(sizes=(3,))),
    **{k: Field(_MAT) for k in ("E", "F", "R1", "R2", "P1", "P2", "Q")},
    "imageSize": Field(numbers(sizes=(2,), hint="[width, height]")),
    "image_width": Field(integer(lo=1)),
    "image_height": Field(integer(lo=1)),
    **{
        k: Field(any_value)
        for k in (
            "calibration_time",
            "nframes",
            "rms",
            "avg_reprojection_error",
            "board_width",
            "board_height",
            "square_size",
            "flags",
            "fisheye_model",
            "per_view_reprojection_errors",
            "extrinsic_parameters",
            "image_points",
            "grid_points",
        )
    },
}


def _read_text(path: Path) -> str:
    if not path.exists():
        raise RigError(f"{path}: rig file does not exist")
    if not path.is_file():
        raise RigError(f"{path}: is not a file")
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise RigError(f"{path}: cannot read ({err})") from err


def _yaml_where(err: yaml.YAMLError) -> str:
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None) or "syntax error"
    return f"line {mark.line + 1}: {problem}" if mark is not None else str(problem)
