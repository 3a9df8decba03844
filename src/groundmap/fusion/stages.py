"""The fusion stages of a run: thermal on stereo points, VIS-NIR lines on stereo points, IMU vibration.

Each stage takes its sensor's messages through ``update`` in stamp order and answers for one stereo frame when
the pipeline finalises it (by then every partner message nearest to the frame has arrived). They hold only what
a later frame can still use, so memory does not grow with the length of the run (the VIS-NIR stage keeps
per-cell sums, which grow with the mapped area).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from groundmap.errors import GroundmapError, RecordingError
from groundmap.fusion.config import FusionConfig
from groundmap.fusion.imu import AttitudeFilter, dynamic_acceleration_earth
from groundmap.fusion.spectral import LayerBands, ndvi_from_channels
from groundmap.fusion.thermal import sample_thermal_from_trajectory
from groundmap.fusion.visnir import DEFAULT_SURFACE_RADIUS_PX, PixelPointIndex, pixel_rays, place_lines
from groundmap.geometry import FloatArray, OutOfRange, Trajectory, invert, rotation_from_quat_wxyz
from groundmap.io.pages import release_pages
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.layers import CellBandAccumulator, CellBands
from groundmap.rig import Rig
from groundmap.stage import RunWarning, Warn
from groundmap.sync import nearest
from groundmap.types import ImuSample, ThermalFrame, VisNirLine

# The world-anchored accumulation grid of the VIS-NIR spectra: +-BIG_EXTENT_M around the world origin. Cells
# are aligned to multiples of the cell size, as MapGeometry.covering aligns the final layers, so they map one to
# one (the map's extent is unknown while driving).
BIG_EXTENT_M = 5000.0
#: How far before the VIS-NIR lines a frame is done with their pages are released again: the earlier lines are
#: done too, and a page fault maps up to 64 KiB of cached pages around it (io/pages.py).
_FAULT_AROUND_BYTES = 1 << 20
LEVELLING_WINDOW_NS = 50_000_000  # the IMU attitude that levels the world is this close to the first pose


def accumulation_geometry(cell_m: float) -> MapGeometry:
    n = round(2 * BIG_EXTENT_M / cell_m)
    return MapGeometry(-BIG_EXTENT_M, BIG_EXTENT_M, cell_m, n, n)


class ThermalStage:
    """Thermal frames -> a temperature for each point of a stereo frame (the nearest frame within tolerance)."""

    def __init__(self, rig: Rig, config: FusionConfig, warn: Warn) -> None:
        if rig.thermal is None:
            raise GroundmapError("ThermalStage needs a rig with a thermal section")
        self.rig, self.thermal, self.config, self.warn = rig, rig.thermal, config, warn
        self._frames: deque[ThermalFrame] = deque()

    def update(self, frame: ThermalFrame) -> None:
        self._frames.append(frame)

    def temperatures(self, t_ns: int, points_left_m: FloatArray, trajectory: Trajectory) -> npt.NDArray[np.float32]:
        """(N,) degC for the (N, 3) points (raw left optical frame) of the stereo frame at ``t_ns``; NaN where
        no thermal frame is near enough or the point is not seen. Frames too old for any later stereo frame
        (stereo stamps increase) are dropped."""
        tol = self.config.thermal_tolerance_ns
        while self._frames and self._frames[0].t_ns < t_ns - tol:
            self._frames.popleft()
        out = np.full(points_left_m.shape[0], np.nan, dtype=np.float32)
        stamps = np.fromiter((f.t_ns for f in self._frames), dtype=np.int64, count=len(self._frames))
        index, found = nearest(np.asarray([t_ns], np.int64), stamps, tol)
        if not found[0]:
            return out
        best = self._frames[int(index[0])]
        try:
            counts = best.counts.load()
            if counts.dtype != np.uint16 or counts.ndim != 2:
                # an 8-bit or colour image (a preview, a screenshot) is no radiometric count: its gain and offset
                # would turn it into temperatures 100 degC off without a word
                raise RecordingError(
                    f"thermal image is {counts.dtype} with shape {counts.shape}; the rig's radiometric model needs "
                    "one-channel 16-bit counts (uint16)",
                    best.counts.path,
                )
            sample = sample_thermal_from_trajectory(
                points_left_m,
                t_ns,
                counts,
                best.t_ns,
                self.thermal,
                trajectory,
                self.rig.vehicle_from_left,
                max_depth_m=self.config.thermal_max_depth_m,
                skip_beyond_max_depth=True,  # only the temperatures are used: far points cost nothing
            )
        except GroundmapError as err:
            self.warn(
                RunWarning(
                    f"thermal frame at {best.t_ns} ns skipped: {err}",
                    "thermal.frame_skipped",
                    int(best.t_ns),
                    hint="the thermal stream must hold the camera's raw 16-bit counts for thermal.radiometric "
                    "(docs/rig.md); `groundmap info RECORDING` checks its images",
                    counted="stereo frames",
                    summary=f"got no temperature: their thermal frame was skipped (the first, at {best.t_ns} ns: "
                    f"{err})",
                )
            )
            return out
        return sample.temperature_degc


class VisNirStage:
    """VIS-NIR lines -> world points with NDVI, placed on the stereo frame nearest to each line, and the per-cell
    sums of the layers' channels.

    Of each line only the five band runs of :class:`LayerBands` (NDVI's red and NIR windows, the false colour's
    thirds) are read, summed in integers straight from the source's values (a folder's memory-mapped uint16
    rows), so no line is converted to float or copied; the per-point NDVI and the cell sums come from those
    channels. The geometry (:func:`place_lines`) indexes only the stereo points within ``visnir_band_px`` rows
    of the scan line's image, with the scanner pixels' rays computed once.
    """

    def __init__(
        self,
        rig: Rig,
        config: FusionConfig,
        wavelengths_nm: FloatArray,
        cell_m: float,
        warn: Warn,
        *,
        keep_samples: bool = True,
        point_spacing_px: float = 1.0,
    ) -> None:
        """``keep_samples``: keep every placed sample's world point and NDVI for :meth:`result` (a run does not:
        they grow with time, ~1 MB per recorded second at the demo profile, and no output uses them).
        ``point_spacing_px``: raw left pixels between neighbouring stereo points (``1 / stereo.match_scale``),
        the cell of the point index (:class:`PixelPointIndex`)."""
        if rig.visnir is None or rig.stereo is None:
            raise GroundmapError("VisNirStage needs a rig with stereo and visnir sections")
        self.rig, self.scanner, self.left = rig, rig.visnir, rig.stereo.left
        self.config, self.wavelengths_nm, self.warn = config, wavelengths_nm, warn
        self.geometry = accumulation_geometry(cell_m)
        self.bands = LayerBands.for_layers(wavelengths_nm, config.ndvi_width_nm, config.ndvi_red_nm, config.ndvi_nir_nm)
        self._lines: list[VisNirLine] = []
        self._cells = CellBandAccumulator(self.geometry, self.bands)
        self._placed = False
        self.n_lines = 0
        self.n_unmatched = 0  # lines no stereo frame was near enough to place (said once, in result())
        self.keep_samples = keep_samples
        self.point_spacing_px = float(point_spacing_px)
        self._points: list[FloatArray] = []
        self._ndvi: list[npt.NDArray[np.float32]] = []
        line_px = self.scanner.line_in_left_px()
        self._v_line = line_px[:, 1]
        self._rays = pixel_rays(self.left, line_px)  # fixed for the rig: undistorted once, not every frame
        self._line_shape = (self.scanner.n_pixels, int(np.asarray(wavelengths_nm).size))

    def update(self, line: VisNirLine) -> None:
        self._lines.append(line)
        self.n_lines += 1

    def place(
        self,
        t_ns: int,
        next_t_ns: int | None,
        points_in_rows: Callable[[float, float], tuple[FloatArray, FloatArray]],
        trajectory: Trajectory,
    ) -> tuple[FloatArray, npt.NDArray[np.float32], int]:
        """World points (V, 3) and NDVI (V,) of the lines nearest to the stereo frame at ``t_ns``, and how many
        lines that was. Lines up to half-way to the next frame (within the tolerance) are this frame's.

        ``points_in_rows(v_min_px, v_max_px)`` gives the frame's stereo points (left camera, m) and their raw
        left pixels, at least those whose raw row is in the range (e.g. ``StereoResult.pixels.in_raw_rows``,
        which computes only that band: the whole frame's per-pixel arrays cost ~30 ms at 1600x1200)."""
        tol = self.config.visnir_tolerance_ns
        limit = t_ns + tol if next_t_ns is None else min((t_ns + next_t_ns) // 2, t_ns + tol)
        mine = [ln for ln in self._lines if t_ns - tol <= ln.t_ns <= limit]
        done = [ln for ln in self._lines if ln.t_ns <= limit]
        self._lines = [ln for ln in self._lines if ln.t_ns > limit]
        self.n_unmatched += len(done) - len(mine)
        try:
            return self._place(mine, t_ns, points_in_rows, trajectory)
        finally:
            # No later frame reads these lines: their memory-mapped pages leave the resident set (a folder's
            # cube would otherwise stay resident as it is read, growing with the recording).
            release_pages((ln.values for ln in done), before_bytes=_FAULT_AROUND_BYTES)

    def _place(
        self,
        mine: list[VisNirLine],
        t_ns: int,
        points_in_rows: Callable[[float, float], tuple[FloatArray, FloatArray]],
        trajectory: Trajectory,
    ) -> tuple[FloatArray, npt.NDArray[np.float32], int]:
        none = (np.zeros((0, 3)), np.zeros(0, np.float32), 0)
        if not mine:
            return none
        bad = [ln for ln in mine if ln.values.shape != self._line_shape]
        if bad:
            self.warn(
                RunWarning(
                    f"VIS-NIR lines near {t_ns} ns skipped: {len(bad)} of {len(mine)} are {bad[0].values.shape}, "
                    f"the scanner gives (pixels, bands) = {self._line_shape}",
                    "visnir.line_shape_mismatch",
                    int(t_ns),
                    hint="visnir.n_pixels and the wavelengths in the rig (docs/rig.md) must match the lines recorded",
                    counted="VIS-NIR lines",
                    summary=f"were skipped: lines of shape {bad[0].values.shape} came where the scanner gives "
                    f"(pixels, bands) = {self._line_shape}",
                    n=len(mine),
                )
            )
            return np.zeros((0, 3)), np.zeros(0, np.float32), len(mine)
        # Index only the points near the scan line's image: the whole cloud costs several times more.
        band = self.config.visnir_band_px
        rows = (float(self._v_line.min()) - band, float(self._v_line.max()) + band)
        pixel_left_raw_px, points_left_m = points_in_rows(*rows)
        if points_left_m.shape[0] == 0:
            return none
        try:
            index = PixelPointIndex(pixel_left_raw_px, points_left_m, rows_px=rows, spacing_px=self.point_spacing_px)
            if not len(index):
                return none
            world, li, pi = place_lines(
                np.asarray([ln.t_ns for ln in mine], dtype=np.int64),
                t_ns,
                index,
                self.scanner,
                self.left,
                trajectory,
                self.rig.vehicle_from_left,
                rays=self._rays,
                use_native=self.config.native_visnir,
                # the surface fit over the same number of points' spacings at any matching scale (a 30 px
                # window at half scale: NDVI median abs error 0.00148 -> 0.00143 on a 3 s paper recording,
                # full scale 0.00142)
                surface_radius_px=DEFAULT_SURFACE_RADIUS_PX * self.point_spacing_px,
            )
        except GroundmapError as err:
            self.warn(
                RunWarning(
                    f"VIS-NIR lines near {t_ns} ns skipped: {err}",
                    "visnir.lines_skipped",
                    int(t_ns),
                    counted="VIS-NIR lines",
                    summary=f"were skipped (the first, near {t_ns} ns: {err})",
                    n=len(mine),
                )
            )
            return none
        if not world.shape[0]:
            return np.zeros((0, 3)), np.zeros(0, np.float32), len(mine)
        # The layers' channels of the lines' found pixels only: 5 integer band sums each, no float spectra.
        channels = np.empty((world.shape[0], self.bands.n_channels))
        bounds = np.searchsorted(li, np.arange(len(mine) + 1))  # li is sorted (np.nonzero order)
        for k, ln in enumerate(mine):  # ~17 lines a frame, each one vectorised pass over its stored values
            a, b = int(bounds[k]), int(bounds[k + 1])
            if b > a:
                channels[a:b] = self.bands.channels(ln.values, ln.scale)[pi[a:b]]
        point_ndvi = ndvi_from_channels(channels)
        if self.keep_samples:
            self._points.append(world)
            self._ndvi.append(point_ndvi)
        self._cells.add(world, channels)
        self._placed = True
        return world, point_ndvi, len(mine)

    def result(self) -> tuple[CellBands | None, FloatArray, npt.NDArray[np.float32]]:
        """The per-cell channel sums (on :func:`accumulation_geometry`; None if no line was placed), every placed
        sample's world point and NDVI (none without ``keep_samples``). Lines no stereo frame was near enough to
        place (before the first pair, after the last, in a gap of the stereo stream) are said once with their
        count: they are data the map does not show."""
        unmatched, self.n_unmatched = self.n_unmatched + len(self._lines), 0
        self._lines = []
        if unmatched:
            where = (
                f"farther than {self.config.visnir_tolerance_ns / 1e6:g} ms from any stereo pair (before the first, "
                "after the last or in a gap of the stereo stream) and are not on the map"
            )
            self.warn(
                RunWarning(
                    f"VIS-NIR: {unmatched} of {self.n_lines} lines are {where}",
                    "visnir.lines_unmatched",
                    hint="fusion.visnir_tolerance_ms sets how far from its stereo pair a line may be",
                    counted="VIS-NIR lines",
                    summary=f"are {where}",
                    n=unmatched,
                )
            )
        pts = np.concatenate(self._points) if self._points else np.zeros((0, 3))
        values = np.concatenate(self._ndvi) if self._ndvi else np.zeros(0, np.float32)
        return (self._cells.result() if self._placed else None), pts, values


class VibrationStage:
    """IMU samples -> gravity-compensated vertical acceleration in the Earth frame, in stamp order.

    Samples are compensated in chunks, when the pipeline asks up to a stereo frame's stamp; the orientation is
    the IMU's quaternion, or x-io's Fusion AHRS (its state carried across chunks) when the IMU gives none.
    """

    def __init__(self, warn: Warn) -> None:
        self.warn = warn
        self._pending: list[ImuSample] = []
        self._t: list[npt.NDArray[np.int64]] = []
        self._az: list[FloatArray] = []
        self._last_ns: int | None = None
        self._attitude: AttitudeFilter | None = None
        self.last_attitude: tuple[int, FloatArray] | None = None  # (t_ns, earth_from_imu wxyz) of the last sample
        self.n_samples = 0  # received: the total the IMU warnings count out of

    def update(self, sample: ImuSample) -> None:
        self._pending.append(sample)
        self.n_samples += 1

    def process(self, until_ns: int | None) -> tuple[npt.NDArray[np.int64], FloatArray]:
        """Compensate the samples received before ``until_ns`` (all when None); returns their stamps and
        vertical accelerations (m/s^2). Stamps repeated or out of order are dropped with a warning."""
        empty = (np.zeros(0, np.int64), np.zeros(0))
        take = [s for s in self._pending if until_ns is None or s.t_ns < until_ns]
        if not take:
            return empty
        self._pending = [s for s in self._pending if not (until_ns is None or s.t_ns < until_ns)]
        take.sort(key=lambda s: s.t_ns)
        t = np.asarray([s.t_ns for s in take], dtype=np.int64)
        keep = np.r_[True, np.diff(t) > 0]
        if self._last_ns is not None:
            keep &= t > self._last_ns
        if not np.all(keep):
            dropped = int((~keep).sum())
            self.warn(
                RunWarning(
                    f"vibration: {dropped} IMU samples with repeated or late stamps dropped",
                    "imu.samples_out_of_order",
                    int(t[~keep][0]),
                    hint="check the IMU stream's stamps (`groundmap info RECORDING`)",
                    counted="IMU samples",
                    summary="were dropped: their stamps repeat or come late",
                    n=dropped,
                )
            )
        take = [s for s, k in zip(take, keep, strict=True) if k]
        t = t[keep]
        if t.size == 0:
            return empty
        acc = np.stack([s.accel_mps2 for s in take])
        if self._attitude is None and all(s.quat_wxyz is not None for s in take):
            quat = np.stack([np.asarray(s.quat_wxyz) for s in take])
        else:
            if self._attitude is None:
                self._attitude = AttitudeFilter()
                self.warn(
                    RunWarning(
                        "vibration: the IMU gives no orientation; attitude estimated with the Fusion AHRS",
                        "imu.no_orientation",
                        int(t[0]),
                    )
                )
            quat = self._attitude.update(t, np.stack([s.gyro_radps for s in take]), acc)
        az = dynamic_acceleration_earth(acc, quat)[:, 2]
        self.last_attitude = (int(t[-1]), np.asarray(quat[-1], dtype=np.float64))
        self._t.append(t)
        self._az.append(az)
        self._last_ns = int(t[-1])
        return t, az

    def levelling(self, t_ns: int, vehicle_from_imu: FloatArray) -> FloatArray | None:
        """The rotation that removes the vehicle's roll and pitch at ``t_ns``, keeping its heading (4, 4), from the
        attitude of the last compensated sample if it is within LEVELLING_WINDOW_NS of ``t_ns``; else None."""
        last = self.last_attitude
        if last is None or abs(t_ns - last[0]) > LEVELLING_WINDOW_NS:
            return None
        R = rotation_from_quat_wxyz(last[1]).as_matrix() @ invert(vehicle_from_imu)[:3, :3]  # earth_from_vehicle
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        c, s = np.cos(-yaw), np.sin(-yaw)
        out = np.eye(4)
        out[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
        return out

    @property
    def attitude_source(self) -> str:
        """Where the orientation came from: "imu quaternion" or "imufusion AHRS" ("" before any sample)."""
        if self._attitude is not None:
            return "imufusion AHRS"
        return "imu quaternion" if self._t else ""

    def placed(self, trajectory: Trajectory | None) -> tuple[npt.NDArray[np.int64], FloatArray, FloatArray]:
        """The compensated samples inside the trajectory's span: stamps (M,), vertical acceleration (M,) and the
        vehicle pose ``world_from_vehicle`` (M, 4, 4) at each; the others are said once and left out."""
        t, az = self.result()
        if trajectory is None or t.size == 0:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 4, 4))
        poses, inside = trajectory.interpolate_with_mask(t, OutOfRange.NAN)
        if not np.all(inside):
            outside = int((~inside).sum())
            self.warn(
                RunWarning(
                    f"vibration: {outside} IMU samples outside the trajectory's time span were not placed on the map",
                    "imu.samples_outside_trajectory",
                    counted="IMU samples",
                    summary="are outside the trajectory's time span and are not on the map",
                    n=outside,
                )
            )
        return t[inside], az[inside], poses[inside]

    def result(self) -> tuple[npt.NDArray[np.int64], FloatArray]:
        """Every compensated sample: (M,) stamps and (M,) vertical dynamic acceleration, m/s^2."""
        if not self._t:
            return np.zeros(0, np.int64), np.zeros(0)
        return np.concatenate(self._t), np.concatenate(self._az)
