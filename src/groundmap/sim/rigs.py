"""The simulated sensor box: one :class:`~groundmap.rig.Rig` per profile, and the sensor-model parameters that the
rig does not carry (noise, VIS-NIR band width, rates).

Every rendering parameter of a camera or of the scan line is read from the Rig object: the rig written to
``rig.yaml`` is the rig used to render.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from groundmap.errors import InputError
from groundmap.geometry import invert, make_transform, transform_points
from groundmap.rig import CameraModel, GnssMount, ImuMount, Rig, StereoRig, ThermalCamera, VisNirScanner
from groundmap.types import FloatArray

RATES_HZ = {"stereo": 7.5, "thermal": 15.0, "visnir": 128.0, "imu": 128.0}
#: Nominal rates per recording stream (FolderWriter keys).
STREAM_RATES_HZ = {"left": 7.5, "right": 7.5, "thermal": 15.0, "visnir": 128.0, "imu": 128.0}
CLOCK_OFFSETS_NS = {"stereo": 800_000, "thermal": -12_500_000, "visnir": 4_200_000, "imu": -2_100_000}
STAMP_JITTER_NS = {"stereo": 150_000, "thermal": 250_000, "visnir": 100_000, "imu": 50_000}

LEFT_IN_VEHICLE_M = (0.20, 0.02, 1.00)  # the box on a mast ~1 m above the ground
CAMERA_PITCH_DOWN_DEG = 35.0
BASELINE_M = 0.040
SCAN_LINE_AHEAD_M = 2.0  # ground line of the VIS-NIR scanner, x in the vehicle frame
SCANNER_FOV_DEG = 44.0
SCANNER_OFFSET_M = 0.045  # scanner centre from the left camera centre, towards the scan line (in the scan plane)
IMU_IN_VEHICLE_M = (0.12, -0.03, 0.93)


@dataclass(frozen=True)
class Profile:
    """Sizes and sensor-model parameters of a simulation profile."""

    name: str
    width_px: int
    height_px: int
    focal_px: float
    visnir_pixels: int
    visnir_start_nm: float
    visnir_step_nm: float
    visnir_bands: int
    visnir_fwhm_nm: float
    terrain_cell_m: float
    disparity_every: int  # truth disparity for every n-th stereo frame
    rgb_noise_dn: float = 1.5
    thermal_netd_k: float = 0.08
    visnir_noise: float = 0.003
    accel_noise_mps2: float = 0.005
    gyro_noise_radps: float = 0.002
    # The mount and the sensors carried (the rover's box by default; docs/simulator.md "Profiles").
    left_in_vehicle_m: tuple[float, float, float] = LEFT_IN_VEHICLE_M
    pitch_down_deg: float = CAMERA_PITCH_DOWN_DEG
    baseline_m: float = BASELINE_M
    stereo_hz: float = RATES_HZ["stereo"]
    thermal: bool = True
    visnir: bool = True
    imu_in_vehicle_m: tuple[float, float, float] = IMU_IN_VEHICLE_M
    wheelbase_m: float = 0.40  # the chassis the motion model's four wheels sit on
    track_m: float = 0.60
    view_range_m: float = 8.0  # horizontal ground distance to which the terrain is built around the frustum
    max_range_m: float = 40.0  # ray length of the renderer (beyond: sky)
    terrain_half_width_m: float | None = None  # the terrain's lateral half width around the path (None: the view)
    truth_cell_m: float = 0.01
    # The GNSS antenna's phase centre (vehicle frame, m), used when a GNSS stream is simulated (sim/gnss.py):
    # the rover's on a short pole at the back of the chassis, clear of the camera mast.
    gnss_in_vehicle_m: tuple[float, float, float] = (-0.15, 0.0, 0.65)

    @property
    def wavelengths_nm(self) -> FloatArray:
        return np.asarray(self.visnir_start_nm + self.visnir_step_nm * np.arange(self.visnir_bands), np.float64)

    @property
    def rates_hz(self) -> dict[str, float]:
        """Sample rates per sensor of this profile."""
        return {**RATES_HZ, "stereo": self.stereo_hz}

    @property
    def stream_rates_hz(self) -> dict[str, float]:
        """Nominal rates per recording stream written (FolderWriter keys); absent sensors left out."""
        rates = {**STREAM_RATES_HZ, "left": self.stereo_hz, "right": self.stereo_hz}
        return {k: v for k, v in rates.items() if (k != "thermal" or self.thermal) and (k != "visnir" or self.visnir)}


#: The car (issue 17): a forward-looking stereo pair as on the KITTI car (1242x375, f ~720 px, 0.54 m baseline,
#: 1.65 m above the road, 10 Hz), pitched 5 deg down, with an IMU; no thermal camera or VIS-NIR scanner (the rig
#: makes every sensor optional). The terrain is built 60 m ahead, past the 47 m the automatic depth limit keeps
#: (docs/stereo.md "Mount geometry"), on 2 cm cells: a pixel sees 6 mm across at the image's bottom edge and 6 cm
#: at the depth limit; ±15 m across the road (beyond: sky). The cameras sit on the car's centre line.
CAR_PROFILE = Profile(
    "car",
    1242,
    375,
    720.0,
    0,
    400.0,
    15.0,
    0,
    15.0,
    0.02,
    2,
    left_in_vehicle_m=(1.20, 0.27, 1.65),
    pitch_down_deg=5.0,
    baseline_m=0.54,
    stereo_hz=10.0,
    thermal=False,
    visnir=False,
    imu_in_vehicle_m=(0.0, 0.0, 0.50),
    wheelbase_m=2.70,
    track_m=1.60,
    view_range_m=60.0,
    max_range_m=80.0,
    terrain_half_width_m=15.0,
    truth_cell_m=0.04,
    gnss_in_vehicle_m=(-0.30, 0.0, 1.72),  # on the roof, behind the cameras
)

PROFILES: dict[str, Profile] = {
    "demo": Profile("demo", 640, 480, 560.0, 320, 400.0, 15.0, 41, 15.0, 0.005, 1),
    "paper": Profile("paper", 1600, 1200, 1400.0, 1920, 400.0, 2.0, 301, 8.0, 0.005, 4),
    "car": CAR_PROFILE,
}


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise InputError(f"unknown profile {name!r} (known: {', '.join(PROFILES)})")
    return PROFILES[name]


def _rot(rx_deg: float, ry_deg: float, rz_deg: float) -> FloatArray:
    return np.asarray(Rotation.from_euler("xyz", [rx_deg, ry_deg, rz_deg], degrees=True).as_matrix())


def vehicle_from_left(
    pitch_down_deg: float = CAMERA_PITCH_DOWN_DEG, left_in_vehicle_m: tuple[float, float, float] = LEFT_IN_VEHICLE_M
) -> FloatArray:
    """Left camera optical frame in the vehicle frame: forward, pitched down by ``pitch_down_deg``."""
    R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: cam x, y, z in vehicle
    Ry = Rotation.from_euler("y", pitch_down_deg, degrees=True).as_matrix()  # nose-down about vehicle y
    return make_transform(Ry @ R0, left_in_vehicle_m)


def scanner_geometry(profile: Profile) -> tuple[FloatArray, FloatArray, float]:
    """The physical VIS-NIR scanner in the vehicle frame: centre (3,), rotation vehicle_from_scanner (3, 3)
    (x along the line, z the optical axis, y normal to the scan plane) and focal length in px.

    The scan plane contains the left camera's optical centre and the ground line x = SCAN_LINE_AHEAD_M."""
    c = np.asarray(LEFT_IN_VEHICLE_M)
    line_centre = np.array([SCAN_LINE_AHEAD_M, c[1], 0.0])
    toward = (line_centre - c) / np.linalg.norm(line_centre - c)
    centre = c + SCANNER_OFFSET_M * toward
    z = (line_centre - centre) / np.linalg.norm(line_centre - centre)
    x = np.array([0.0, -1.0, 0.0])  # spatial pixels run to the right (vehicle -y), in the plane
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    f = 0.5 * profile.visnir_pixels / np.tan(np.radians(SCANNER_FOV_DEG / 2))
    return centre, np.stack([x, y, z], axis=1), float(f)


def scanner_rays_vehicle(profile: Profile) -> tuple[FloatArray, FloatArray]:
    """Origin (3,) and (P, 3) ray directions of the physical scanner's pixels, vehicle frame."""
    centre, R, f = scanner_geometry(profile)
    p = np.arange(profile.visnir_pixels, dtype=np.float64)
    rays = np.stack([(p - 0.5 * (profile.visnir_pixels - 1)) / f, np.zeros_like(p), np.ones_like(p)], axis=1)
    return centre, rays @ R.T


def fit_scan_line(
    profile: Profile, left: CameraModel, v_from_left: FloatArray, degree: int = 3
) -> tuple[FloatArray, FloatArray]:
    """u/v polynomial coefficients (low order first) of the scan line in the raw left image, fitted from the
    scanner's pixels intersected with the flat ground (z = 0 in the vehicle frame at rest)."""
    centre, dirs = scanner_rays_vehicle(profile)
    t = -centre[2] / dirs[:, 2]
    ground = centre + t[:, None] * dirs
    uv, inside = left.project(transform_points(invert(v_from_left), ground))
    if not np.all(inside):
        raise InputError("simulated rig: the VIS-NIR scan line leaves the left image; reduce SCANNER_FOV_DEG")
    p = np.arange(profile.visnir_pixels, dtype=np.float64)
    u = np.polynomial.polynomial.polyfit(p, uv[:, 0], degree)
    v = np.polynomial.polynomial.polyfit(p, uv[:, 1], degree)
    return np.asarray(u, np.float64), np.asarray(v, np.float64)


def make_rig(
    profile: Profile, gnss_in_vehicle_m: tuple[float, float, float] | None = None, gnss_clock_offset_ns: int = 0
) -> Rig:
    """The simulated rig for a profile (mild radtan distortion, a slightly rotated right camera, the profile's
    baseline, mount and sensors). ``gnss_in_vehicle_m``: a GNSS antenna there (and the GNSS clock's offset);
    None: no GNSS section, the rig of a recording without GNSS as before."""
    s = profile.width_px / 640.0
    f = profile.focal_px
    K_left = np.array(
        [
            [f, 0.0, 0.5 * profile.width_px + 1.3 * s],
            [0.0, f * 1.0008, 0.5 * profile.height_px - 1.1 * s],
            [0.0, 0.0, 1.0],
        ]
    )
    K_right = np.array(
        [
            [f * 1.002, 0.0, 0.5 * profile.width_px - 0.9 * s],
            [0.0, f * 1.0011, 0.5 * profile.height_px + 0.8 * s],
            [0.0, 0.0, 1.0],
        ]
    )
    left = CameraModel(
        profile.width_px, profile.height_px, K_left, np.array([-0.08, 0.03, 2e-4, -1e-4, 0.0]), name="left"
    )
    right = CameraModel(
        profile.width_px, profile.height_px, K_right, np.array([-0.075, 0.025, -1e-4, 1.5e-4, 0.0]), name="right"
    )
    R_rl = _rot(0.25, -0.40, 0.15)  # right_from_left rotation: a fraction of a degree about each axis
    c_right_in_left = np.array([profile.baseline_m, 0.0004, -0.0003])
    right_from_left = make_transform(R_rl, -R_rl @ c_right_in_left)
    thermal = None
    if profile.thermal:
        K_th = np.array([[235.0, 0.0, 80.6], [0.0, 235.3, 59.2], [0.0, 0.0, 1.0]])
        thermal_cam = CameraModel(160, 120, K_th, np.array([-0.15, 0.05, 3e-4, -2e-4, 0.0]), name="thermal")
        left_from_thermal = make_transform(_rot(0.6, -0.4, 0.3), [0.021, 0.034, 0.004])
        thermal = ThermalCamera(thermal_cam, invert(left_from_thermal))
    v_from_left = vehicle_from_left(profile.pitch_down_deg, profile.left_in_vehicle_m)
    visnir = None
    if profile.visnir:
        u, v = fit_scan_line(profile, left, v_from_left)
        visnir = VisNirScanner(profile.visnir_pixels, profile.wavelengths_nm, u, v)
    imu = ImuMount(make_transform(_rot(0.3, -0.2, 0.4), profile.imu_in_vehicle_m))
    offsets = {
        k: v
        for k, v in CLOCK_OFFSETS_NS.items()
        if (k != "thermal" or profile.thermal) and (k != "visnir" or profile.visnir)
    }
    gnss = None
    if gnss_in_vehicle_m is not None:
        gnss = GnssMount(make_transform(np.eye(3), gnss_in_vehicle_m))
        offsets["gnss"] = int(gnss_clock_offset_ns)
    return Rig(
        vehicle_from_left=v_from_left,
        stereo=StereoRig(left, right, right_from_left),
        thermal=thermal,
        visnir=visnir,
        imu=imu,
        clock_offsets_ns=offsets,
        name=f"groundmap-sim-{profile.name}",
        gnss=gnss,
    )
