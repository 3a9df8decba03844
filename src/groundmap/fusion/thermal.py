"""Temperature for stereo points: project them into the thermal frame nearest in time (paper, "Integration of
stereo and thermal data").

For one stereo cloud (points in the raw left optical frame at the stereo stamp):

1. the motion between the stereo stamp and the thermal stamp, from the trajectory
   (:func:`left_motion_between`), moves the points to where the left camera sees them at the thermal stamp;
2. ``rig.thermal.thermal_from_left`` puts them in the thermal optical frame;
3. the full thermal camera model (intrinsics and distortion, :meth:`CameraModel.project`) gives pixels;
4. a z-buffer keeps, per thermal pixel, only the points within a depth tolerance of the nearest one, so an
   object in front hides the ground behind it while a surface does not hide its own points;
5. the counts are sampled bilinearly and converted to degrees C with the rig's radiometric model.

The frame association is :func:`groundmap.sync.nearest`; the motion helper is shared with the VIS-NIR stage.
All functions are pure and vectorised: no loops over points or pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.ndimage import map_coordinates

from groundmap.errors import InputError
from groundmap.geometry import OutOfRange, Trajectory, check_array, check_transform, invert, transform_points
from groundmap.rig import CameraModelName, ThermalCamera
from groundmap.types import BoolArray, Float32Array, FloatArray

DEFAULT_DEPTH_TOLERANCE_M = 0.05
DEFAULT_DEPTH_TOLERANCE_REL = 0.05


def left_motion_between(
    trajectory: Trajectory,
    vehicle_from_left: npt.ArrayLike,
    t_from_ns: npt.ArrayLike,
    t_to_ns: npt.ArrayLike,
    out_of_range: OutOfRange = OutOfRange.CLAMP,
) -> FloatArray:
    """``left_at_to_from_left_at_from`` (M, 4, 4): the left camera's motion between two stamps.

    ``trajectory`` holds ``world_from_vehicle``; ``vehicle_from_left`` (4, 4) is the rig's mount. A point seen
    in the left optical frame at ``t_from_ns`` has coordinates ``T @ p`` in the left frame at ``t_to_ns``.
    Stamps (M,) int64 ns (broadcast); poses are interpolated (SLERP + linear).
    """
    vfl = check_transform(vehicle_from_left, "vehicle_from_left")
    t_from, t_to = np.broadcast_arrays(np.atleast_1d(np.asarray(t_from_ns)), np.atleast_1d(np.asarray(t_to_ns)))
    w_from = trajectory.interpolate(t_from, out_of_range)
    w_to = trajectory.interpolate(t_to, out_of_range)
    return invert(vfl) @ invert(w_to) @ w_from @ vfl


@dataclass(frozen=True, eq=False)
class ThermalSample:
    """Per-point result of :func:`sample_thermal` for N input points.

    ``temperature_degc`` (N,) float32, NaN where the point is outside the thermal image, behind the camera or
    hidden; ``uv_thermal_px`` (N, 2) float64 thermal pixels (NaN behind the camera or far outside the view);
    ``depth_thermal_m`` (N,) float64 z in the thermal optical frame (NaN for non-finite points);
    ``in_image`` and ``visible`` (N,) bool masks (``visible``: got a temperature, i.e. in the image, not
    hidden and within ``max_depth_m``).
    """

    temperature_degc: Float32Array
    uv_thermal_px: FloatArray
    depth_thermal_m: FloatArray
    in_image: BoolArray
    visible: BoolArray

    @property
    def coverage(self) -> float:
        """Fraction of the input points that received a temperature."""
        n = self.visible.size
        return float(np.count_nonzero(self.visible)) / n if n else 0.0


def zbuffer_visible(
    uv_px: npt.ArrayLike,
    depth_m: npt.ArrayLike,
    size_px: tuple[int, int],
    depth_tolerance_m: float = DEFAULT_DEPTH_TOLERANCE_M,
    depth_tolerance_rel: float = DEFAULT_DEPTH_TOLERANCE_REL,
    splat_radius_px: int = 0,
) -> BoolArray:
    """Which points are not hidden by a nearer point: (N,) bool.

    ``uv_px`` (N, 2) pixel positions, ``depth_m`` (N,) depth along the optical axis (NaN/inf or <= 0 = skip),
    ``size_px`` (width, height). Each point writes its depth into the pixels within ``splat_radius_px`` of its
    own (a (2r+1)^2 square, so a sparse occluder has no holes), keeping the minimum (``np.minimum.at``); a
    point is visible when its depth is within ``depth_tolerance_m + depth_tolerance_rel * depth`` of its own
    pixel's minimum. The tolerance keeps a surface from hiding its own neighbouring points: ground seen from
    height h at depth z spans about z / (h f) of relative depth per pixel (f the focal length in px), 3 % at
    z = 6 m, h = 1.2 m, f = 150 px, hence the 5 % default. Splatting (radius > 0) closes holes in an occluder
    sparser than the thermal pixels, at the price of that tolerance having to cover 2r + 1 pixels of ground;
    stereo clouds are much denser than a 160 x 120 thermal image, so the default is 0.
    """
    uv = check_array(uv_px, (None, 2), "uv_px")
    z = check_array(depth_m, (uv.shape[0],), "depth_m")
    w, h = int(size_px[0]), int(size_px[1])
    if splat_radius_px < 0 or depth_tolerance_m < 0 or depth_tolerance_rel < 0:
        raise InputError("zbuffer_visible: splat radius and depth tolerances must be >= 0")
    with np.errstate(invalid="ignore"):
        col = np.rint(uv[:, 0])
        row = np.rint(uv[:, 1])
        ok = np.isfinite(z) & (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    visible = np.zeros(uv.shape[0], dtype=bool)
    if not np.any(ok):
        return visible
    idx = np.flatnonzero(ok)
    ci = col[idx].astype(np.int64)
    ri = row[idx].astype(np.int64)
    zi = z[idx]
    zbuf = np.full(w * h, np.inf)
    r = int(splat_radius_px)
    for dr in range(-r, r + 1):  # (2r+1)^2 vectorised passes, not a loop over points
        for dc in range(-r, r + 1):
            rr = ri + dr
            cc = ci + dc
            inb = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
            np.minimum.at(zbuf, rr[inb] * w + cc[inb], zi[inb])
    nearest = zbuf[ri * w + ci]
    visible[idx] = zi <= nearest + depth_tolerance_m + depth_tolerance_rel * nearest
    return visible


def bilinear_sample(image: npt.ArrayLike, uv_px: npt.ArrayLike) -> FloatArray:
    """Bilinear interpolation of a (H, W) image at (N, 2) pixel positions (u = column, v = row), (N,) float64.

    Pixel centres are at integer coordinates; positions within half a pixel outside the image use the edge
    value (``scipy.ndimage.map_coordinates`` with mode ``nearest``); NaN positions give NaN.
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise InputError(f"image: expected a (H, W) array, got shape {img.shape}")
    uv = check_array(uv_px, (None, 2), "uv_px")
    good = np.all(np.isfinite(uv), axis=1)
    out = np.full(uv.shape[0], np.nan)
    if np.any(good):
        coords = np.stack([uv[good, 1], uv[good, 0]])
        out[good] = map_coordinates(img.astype(np.float64), coords, order=1, mode="nearest")
    return out


def sample_thermal(
    points_left_m: npt.ArrayLike,
    counts: npt.ArrayLike,
    thermal: ThermalCamera,
    left_at_thermal_from_left_at_stereo: npt.ArrayLike | None = None,
    *,
    depth_tolerance_m: float = DEFAULT_DEPTH_TOLERANCE_M,
    depth_tolerance_rel: float = DEFAULT_DEPTH_TOLERANCE_REL,
    splat_radius_px: int = 0,
    max_depth_m: float | None = None,
    skip_beyond_max_depth: bool = False,
) -> ThermalSample:
    """Temperature of each stereo point from one thermal frame.

    ``points_left_m`` (N, 3) float: points in the raw left optical frame at the stereo stamp (NaN rows are
    skipped). ``counts`` (H, W) uint16 radiometric counts of the thermal frame, at its own stamp, with
    (W, H) the thermal camera's size. ``thermal`` is ``rig.thermal`` (model, ``thermal_from_left``,
    radiometric model). ``left_at_thermal_from_left_at_stereo`` (4, 4): the left camera's motion from the
    stereo stamp to the thermal stamp (:func:`left_motion_between`); identity when None (synchronised
    frames). Occlusion: :func:`zbuffer_visible` with the given tolerances. ``max_depth_m``: points farther
    than this along the thermal optical axis get no temperature (they still hide what is behind them); a
    thermal pixel's ground footprint grows with depth (``z / (f sin(grazing))``: 1.3 cm at 1.7 m, 3.4 cm at
    2.7 m for f = 235 px from 1 m height), so far samples blur edges that nearer frames of the same ground
    see sharply. None keeps all. ``skip_beyond_max_depth``: points farther than ``max_depth_m`` are not
    projected at all (their ``uv_thermal_px`` NaN, ``in_image`` False): the temperatures are the same, since a
    point farther than the limit can only hide points farther still (a pixel's nearest depth is never set by
    it when the pixel holds a point within the limit), and the far part of a cloud (half of it, or more, for a
    2 m limit) costs the projection and the z-buffer nothing. Returns a :class:`ThermalSample`.
    """
    p = check_array(points_left_m, (None, 3), "points_left_m")
    c = np.asarray(counts)
    cam = thermal.camera
    if c.shape != (cam.height_px, cam.width_px):
        raise InputError(
            f"counts: thermal frame is {c.shape[1] if c.ndim == 2 else '?'}x"
            f"{c.shape[0] if c.ndim else '?'} (shape {c.shape}), the rig's thermal camera is "
            f"{cam.width_px}x{cam.height_px}"
        )
    motion = (
        np.eye(4)
        if left_at_thermal_from_left_at_stereo is None
        else check_transform(left_at_thermal_from_left_at_stereo, "left_at_thermal_from_left_at_stereo")
    )
    if max_depth_m is not None and not max_depth_m > 0:
        raise InputError(f"max_depth_m: must be > 0 (or None for no limit), got {max_depth_m}")
    thermal_from_stereo = thermal.thermal_from_left @ motion
    p_th = transform_points(thermal_from_stereo, p)  # cv2: a skinny (N, 3) @ (3, 3) in BLAS costs several times more
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(p_th[:, 0] + p_th[:, 1] + p_th[:, 2])
    depth = np.where(finite, p_th[:, 2], np.nan)
    if skip_beyond_max_depth and max_depth_m is not None:
        with np.errstate(invalid="ignore"):
            finite &= depth <= max_depth_m
    if cam.model is CameraModelName.PINHOLE_RADTAN:
        # Cheap cone test before the (costly) OpenCV projection: drop points far outside the field of view.
        # The margin (twice the image's half-extent in normalised coordinates) dwarfs any radtan distortion.
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = (p_th[:, 0] / p_th[:, 2]) * cam.fx_px + cam.cx_px
            yn = (p_th[:, 1] / p_th[:, 2]) * cam.fy_px + cam.cy_px
        finite &= (p_th[:, 2] > 0) & (np.abs(xn - 0.5 * cam.width_px) < cam.width_px)
        finite &= np.abs(yn - 0.5 * cam.height_px) < cam.height_px
    uv = np.full((p.shape[0], 2), np.nan)
    in_image = np.zeros(p.shape[0], dtype=bool)
    if np.any(finite):
        uv_f, in_f = cam.project(p_th[finite])
        uv[finite] = uv_f
        in_image[finite] = in_f
    uv_in = np.where(in_image[:, None], uv, np.nan)
    visible = zbuffer_visible(
        uv_in, np.where(in_image, depth, np.nan), cam.size_px, depth_tolerance_m, depth_tolerance_rel, splat_radius_px
    )
    if max_depth_m is not None:
        with np.errstate(invalid="ignore"):
            visible = visible & (depth <= max_depth_m)
    temp = np.full(p.shape[0], np.nan, dtype=np.float32)
    if np.any(visible):
        sampled = bilinear_sample(c, uv[visible])
        temp[visible] = thermal.radiometric.counts_to_degc(sampled)
    return ThermalSample(temp, uv, depth, in_image, visible)


def sample_thermal_from_trajectory(
    points_left_m: npt.ArrayLike,
    stereo_t_ns: int,
    counts: npt.ArrayLike,
    thermal_t_ns: int,
    thermal: ThermalCamera,
    trajectory: Trajectory,
    vehicle_from_left: npt.ArrayLike,
    *,
    depth_tolerance_m: float = DEFAULT_DEPTH_TOLERANCE_M,
    depth_tolerance_rel: float = DEFAULT_DEPTH_TOLERANCE_REL,
    splat_radius_px: int = 0,
    max_depth_m: float | None = None,
    skip_beyond_max_depth: bool = False,
) -> ThermalSample:
    """:func:`sample_thermal` with the motion between the two stamps taken from ``trajectory``
    (``world_from_vehicle``; stamps outside its span hold the end pose). Shapes as in :func:`sample_thermal`.
    """
    motion = left_motion_between(trajectory, vehicle_from_left, int(stereo_t_ns), int(thermal_t_ns))[0]
    return sample_thermal(
        points_left_m,
        counts,
        thermal,
        motion,
        depth_tolerance_m=depth_tolerance_m,
        depth_tolerance_rel=depth_tolerance_rel,
        splat_radius_px=splat_radius_px,
        max_depth_m=max_depth_m,
        skip_beyond_max_depth=skip_beyond_max_depth,
    )
