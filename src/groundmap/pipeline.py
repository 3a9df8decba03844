"""The streaming pipeline: one loop over time-ordered messages drives every stage.

The offline run is the online run fed from a file: :class:`Pipeline` takes one message at a time
(:meth:`Pipeline.feed`) and keeps only what later messages still need (the last stereo frames, recent thermal
frames, VIS-NIR lines since the last frame). A stereo frame is *finalised* when the next one arrives: by then
every thermal frame and VIS-NIR line nearest to it has been seen, and the pose after it is known, so motion
between a frame's stamp and a thermal or VIS-NIR stamp is interpolated, not extrapolated.

Stages whose sensor (or rig section) is absent are skipped with a reason, never faked.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from groundmap.config import PipelineConfig
from groundmap.errors import GroundmapError, InputError
from groundmap.geometry import FloatArray, OutOfRange, Trajectory, invert, transform_points
from groundmap.mapping.grid import MapGeometry
from groundmap.rig import Rig, Sensor
from groundmap.types import ImuSample, Message, PoseSample, StereoPair, ThermalFrame, VisNirLine

# Cells of the world-anchored accumulation grid: +-BIG_EXTENT_M around the world origin. Cells are aligned to
# multiples of the cell size, as MapGeometry.covering aligns the final layers, so they map one to one.
BIG_EXTENT_M = 5000.0


@dataclass
class StageStatus:
    """What one stage did: used or skipped (with why), how many inputs, how long it took."""

    name: str
    sensor: str
    used: bool
    reason: str = ""
    count: int = 0
    time_s: float = 0.0


@dataclass
class _Frame:
    t_ns: int
    world_from_vehicle: FloatArray
    result: Any  # groundmap.stereo.StereoResult
    odometry: Any  # groundmap.odometry.OdometryStep


@dataclass
class PipelineResult:
    """Everything a run produced, in memory (the writers turn it into files)."""

    trajectory: Trajectory | None
    trajectory_source: str
    map_points_m: FloatArray  # (M, 3) world
    map_attributes: dict[str, npt.NDArray[Any]]  # per map point: rgb (M, 3), temperature_degc (M,), count (M,)
    geometry: MapGeometry | None
    layers: dict[str, tuple[npt.NDArray[Any], str]]  # name -> (array, unit)
    visnir_points_m: FloatArray  # (V, 3) world positions of VIS-NIR samples
    visnir_ndvi: npt.NDArray[np.float32]  # (V,)
    imu_t_ns: npt.NDArray[np.int64]
    imu_vertical_mps2: FloatArray
    stages: list[StageStatus]
    warnings: list[str]
    odometry_steps: list[Any]
    patches: list[Any] = field(default_factory=list)
    changes: list[Any] = field(default_factory=list)
    estimation: Any = None
    recording_span_ns: tuple[int, int] | None = None
    world_from_vehicle0: FloatArray | None = None  # (4, 4) the world frame relative to the first vehicle pose
    world_levelled: bool = False  # True when the IMU's gravity levelled the world (z up)


class Pipeline:
    """Drive every stage from one stream of messages. Build once per run; ``feed`` messages in stamp order;
    ``finish`` returns the :class:`PipelineResult`.

    sensors: the sensors the source has (stages without theirs are skipped and reported).
    visnir_wavelengths_nm: band centres of the VIS-NIR stream (checked against NDVI's 670/800 nm).
    external_odometry: world_from_vehicle from another source (used when there is no stereo, and by the visual
    odometry as a fallback when tracking fails).
    """

    def __init__(self, rig: Rig, config: PipelineConfig | None = None, *, sensors: Iterable[Sensor],
                 visnir_wavelengths_nm: npt.ArrayLike | None = None, external_odometry: Trajectory | None = None,
                 on_warning: Callable[[str], None] | None = None) -> None:
        self.rig = rig
        self.config = config or PipelineConfig()
        self.sensors = {Sensor(s) for s in sensors}
        self.external_odometry = external_odometry
        self.warnings: list[str] = []
        self._on_warning = on_warning
        self.stages: dict[str, StageStatus] = {}
        self._frames: deque[_Frame] = deque()
        self._n_stereo_seen = 0
        self._thermal: deque[ThermalFrame] = deque(maxlen=16)
        self._lines: list[VisNirLine] = []
        self._imu: list[ImuSample] = []  # received, not yet gravity compensated
        self._imu_t: list[npt.NDArray[np.int64]] = []
        self._imu_az: list[FloatArray] = []
        self._imu_last_ns: int | None = None
        self._imu_quat_last: tuple[int, FloatArray] | None = None  # (t_ns, earth_from_imu wxyz) of the last sample
        # world_from_vehicle0: the world is the vehicle frame at the first pose, levelled with the IMU's gravity
        # (roll and pitch removed, heading kept) when there is one; None until the first pose.
        self.world_from_vehicle0: FloatArray | None = None
        self.world_levelled = False
        self._attitude: Any = None
        self._patches: list[Any] = []
        self._vo_t: list[int] = []
        self._vo_T: list[FloatArray] = []
        self._odometry_steps: list[Any] = []
        self._visnir_xy: list[FloatArray] = []
        self._visnir_ndvi: list[npt.NDArray[np.float32]] = []
        self._cell_spectra: Any = None
        self._span: list[int] = []
        self._setup(visnir_wavelengths_nm)

    # ------------------------------------------------------------------ setup
    def _stage(self, name: str, sensor: Sensor, used: bool, reason: str = "") -> None:
        self.stages[name] = StageStatus(name, sensor.value, used, reason)
        if not used and reason:
            self.warn(f"{name}: skipped ({reason})")

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        if self._on_warning is not None:
            self._on_warning(message)

    def _setup(self, wavelengths: npt.ArrayLike | None) -> None:
        cfg = self.config
        rig = self.rig
        self.processor: Any = None
        self.odometry: Any = None
        self.point_map: Any = None
        has_stereo = Sensor.STEREO in self.sensors
        if not has_stereo:
            self._stage("stereo", Sensor.STEREO, False, "no stereo stream in the recording")
        elif rig.stereo is None:
            self._stage("stereo", Sensor.STEREO, False, "the rig has no stereo section")
        else:
            from groundmap.mapping.pointmap import PointMap
            from groundmap.odometry.stereo import StereoOdometry
            from groundmap.stereo.processor import StereoProcessor

            self.processor = StereoProcessor(rig, cfg.stereo)
            self.odometry = StereoOdometry(self.processor.rect, rig.vehicle_from_left, cfg.odometry,
                                           external_odometry=self.external_odometry)
            self.point_map = PointMap(cell_m=cfg.map.merge_cell_m)
            self._stage("stereo", Sensor.STEREO, True)
            self._stage("odometry", Sensor.STEREO, True)
        stereo_ok = self.processor is not None
        # Thermal
        if Sensor.THERMAL not in self.sensors:
            self._stage("thermal", Sensor.THERMAL, False, "no thermal stream in the recording")
        elif rig.thermal is None:
            self._stage("thermal", Sensor.THERMAL, False, "the rig has no thermal section (thermal_from_left, "
                        "intrinsics); calibrate it with `groundmap calibrate thermal-stereo`")
        elif not stereo_ok:
            self._stage("thermal", Sensor.THERMAL, False, "thermal is projected onto stereo points: no stereo")
        else:
            self._stage("thermal", Sensor.THERMAL, True)
        # VIS-NIR
        self.visnir_wavelengths_nm: FloatArray | None = None
        if Sensor.VISNIR not in self.sensors:
            self._stage("visnir", Sensor.VISNIR, False, "no VIS-NIR stream in the recording")
        elif rig.visnir is None:
            self._stage("visnir", Sensor.VISNIR, False, "the rig has no visnir section (scan line in the left "
                        "image); calibrate it with `groundmap calibrate visnir-line`")
        elif not stereo_ok:
            self._stage("visnir", Sensor.VISNIR, False, "VIS-NIR lines are placed on stereo points: no stereo")
        else:
            from groundmap.fusion.spectral import check_covers

            wl = np.asarray(wavelengths if wavelengths is not None else rig.visnir.wavelengths_nm, dtype=np.float64)
            try:
                check_covers(wl, [cfg.fusion.ndvi_red_nm, cfg.fusion.ndvi_nir_nm], "NDVI")
            except InputError as err:
                self._stage("visnir", Sensor.VISNIR, False, str(err))
            else:
                if wl.size != rig.visnir.wavelengths_nm.size:
                    self._stage("visnir", Sensor.VISNIR, False, f"the recording has {wl.size} VIS-NIR bands, "
                                f"the rig {rig.visnir.wavelengths_nm.size}")
                else:
                    self.visnir_wavelengths_nm = wl
                    self._stage("visnir", Sensor.VISNIR, True)
        # IMU / vibration
        if Sensor.IMU not in self.sensors:
            self._stage("vibration", Sensor.IMU, False, "no IMU stream in the recording")
        elif not stereo_ok and self.external_odometry is None:
            self._stage("vibration", Sensor.IMU, False, "IMU samples are placed on the map by the trajectory: "
                        "neither stereo nor external odometry")
        else:
            self._stage("vibration", Sensor.IMU, True)
        self.patch_builder: Any = None
        if stereo_ok:
            from groundmap.estimation import PatchBuilder

            f = cfg.fusion
            self.patch_builder = PatchBuilder(cfg.estimation.patch_config(f.footprint_length_m, f.footprint_width_m))
            self._stage("estimation", Sensor.STEREO, True)
        elif self.used("vibration"):
            self._stage("estimation", Sensor.IMU, True, "vibration feature only (no stereo)")
        else:
            self._stage("estimation", Sensor.STEREO, False, "ground patches need stereo, or an IMU with external "
                        "odometry")
        if not stereo_ok:
            if self.external_odometry is not None:
                self._stage("odometry", Sensor.ODOMETRY, True, "external odometry (no stereo)")
            else:
                self._stage("odometry", Sensor.STEREO, False, "no stereo and no external odometry")

    def used(self, name: str) -> bool:
        s = self.stages.get(name)
        return bool(s and s.used)

    # ------------------------------------------------------------------ streaming
    def feed(self, msg: Message) -> None:
        """One message, in stamp order."""
        t = int(msg.t_ns)
        if not self._span:
            self._span = [t, t]
        self._span[1] = max(self._span[1], t)
        if isinstance(msg, StereoPair):
            self._on_stereo(msg)
        elif isinstance(msg, ThermalFrame):
            if self.used("thermal"):
                self._thermal.append(msg)
        elif isinstance(msg, VisNirLine):
            if self.used("visnir"):
                self._lines.append(msg)
        elif isinstance(msg, ImuSample):
            if self.used("vibration"):
                self._imu.append(msg)
        elif isinstance(msg, PoseSample):
            pass  # external odometry is read whole by the source and given to the constructor

    def _timed(self, name: str, t0: float, n: int = 1) -> None:
        s = self.stages[name]
        s.time_s += time.perf_counter() - t0
        s.count += n

    def _on_stereo(self, pair: StereoPair) -> None:
        if self.processor is None:
            return
        self._n_stereo_seen += 1
        run = self.config.run
        if (self._n_stereo_seen - 1) % run.stereo_every:
            return
        if run.max_stereo_frames is not None and len(self._vo_t) >= run.max_stereo_frames:
            return
        t0 = time.perf_counter()
        try:
            left, right = pair.left.load(), pair.right.load()
            result = self.processor.process(left, right)
        except GroundmapError as err:
            self.warn(f"stereo frame at {pair.t_ns} ns skipped: {err}")
            return
        self._timed("stereo", t0)
        if result.reason:
            self.warn(f"stereo frame at {pair.t_ns} ns: {result.reason}")
        t0 = time.perf_counter()
        if self._vo_t and pair.t_ns <= self._vo_t[-1]:
            self.warn(f"stereo frame at {pair.t_ns} ns skipped: stamp not after the previous frame")
            return
        step = self.odometry.update(pair.t_ns, result.left_rect, result.right_rect)
        self._timed("odometry", t0)
        if self.world_from_vehicle0 is None:
            self._process_imu(pair.t_ns)  # the IMU's attitude just before the first frame levels the world
            self.world_from_vehicle0 = self._levelling(pair.t_ns)
        world_from_vehicle = self.world_from_vehicle0 @ step.world_from_vehicle
        if step.status.value != "ok" or step.gap:
            why = step.reason or step.status.value
            self.warn(f"odometry at {pair.t_ns} ns: {why}" + (" (stamp gap)" if step.gap else "")
                      + f", motion from {step.source.value}")
        self._odometry_steps.append(step)
        self._vo_t.append(int(pair.t_ns))
        self._vo_T.append(world_from_vehicle)
        self._frames.append(_Frame(int(pair.t_ns), world_from_vehicle, result, step))
        while len(self._frames) > 1:
            self._finalise(self._frames.popleft(), next_t_ns=self._frames[0].t_ns)

    def _levelling(self, t_ns: int) -> FloatArray:
        """``world_from_vehicle0``: the rotation that removes the vehicle's roll and pitch at ``t_ns`` (from the IMU
        attitude within 50 ms before it), keeping its heading; identity without an IMU or its mount."""
        from groundmap.geometry import rotation_from_quat_wxyz

        last = self._imu_quat_last
        if last is None or self.rig.imu is None or abs(t_ns - last[0]) > 50_000_000:
            return np.eye(4)
        earth_from_imu = rotation_from_quat_wxyz(last[1]).as_matrix()
        R = earth_from_imu @ invert(self.rig.imu.vehicle_from_imu)[:3, :3]  # earth_from_vehicle
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        c, s = np.cos(-yaw), np.sin(-yaw)
        out = np.eye(4)
        out[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
        self.world_levelled = True
        return out

    def _recent_trajectory(self) -> Trajectory:
        n = min(len(self._vo_t), 6)
        return Trajectory(np.asarray(self._vo_t[-n:], dtype=np.int64), np.stack(self._vo_T[-n:]))

    def _finalise(self, frame: _Frame, next_t_ns: int | None) -> None:
        """Fuse thermal and VIS-NIR into one stereo frame and add it to the map."""
        res = frame.result
        vfl = self.rig.vehicle_from_left
        self._process_imu(frame.t_ns)
        cloud_world = np.zeros((0, 3))
        rgb = np.zeros((0, 3), np.float32)
        temperature = np.zeros(0, np.float32)
        if res.cloud_vehicle_m.shape[0]:
            t0 = time.perf_counter()
            cloud_world = transform_points(frame.world_from_vehicle, res.cloud_vehicle_m)
            rgb = res.cloud_rgb.astype(np.float32)
            temperature = np.full(cloud_world.shape[0], np.nan, dtype=np.float32)
            if self.used("thermal"):
                temperature = self._thermal_for(frame, transform_points(invert(vfl), res.cloud_vehicle_m))
            self.point_map.add(cloud_world, {"rgb": rgb, "temperature_degc": temperature})
            self.stages["stereo"].time_s += time.perf_counter() - t0
        visnir_world, visnir_ndvi = np.zeros((0, 3)), np.zeros(0, np.float32)
        if self.used("visnir"):
            visnir_world, visnir_ndvi = self._visnir_for(frame, next_t_ns)
        if self.patch_builder is not None:
            t0 = time.perf_counter()
            # The frame's map cloud carries colour and temperature, its VIS-NIR samples NDVI: one point set.
            n, m = cloud_world.shape[0], visnir_world.shape[0]
            points = np.concatenate([cloud_world, visnir_world])
            rgb_all = np.concatenate([rgb, np.full((m, 3), np.nan, np.float32)])
            temp_all = np.concatenate([temperature, np.full(m, np.nan, np.float32)])
            ndvi_all = np.concatenate([np.full(n, np.nan, np.float32), visnir_ndvi])
            self._patches += self.patch_builder.add_frame(
                frame.t_ns, frame.world_from_vehicle, points, rgb=rgb_all,
                temperature_degc=temp_all if self.used("thermal") else None,
                ndvi=ndvi_all if self.used("visnir") else None)
            self._timed("estimation", t0)
        frame.result = None  # release images and raw points

    def _thermal_for(self, frame: _Frame, points_left_m: FloatArray) -> npt.NDArray[np.float32]:
        from groundmap.fusion.thermal import sample_thermal_from_trajectory

        assert self.rig.thermal is not None
        t0 = time.perf_counter()
        tol = int(self.config.fusion.thermal_tolerance_ms * 1e6)
        best = min(self._thermal, key=lambda m: abs(m.t_ns - frame.t_ns), default=None)
        out = np.full(points_left_m.shape[0], np.nan, dtype=np.float32)
        if best is None or abs(best.t_ns - frame.t_ns) > tol:
            self.stages["thermal"].time_s += time.perf_counter() - t0
            return out
        try:
            counts = best.counts.load()
            sample = sample_thermal_from_trajectory(points_left_m, frame.t_ns, counts, best.t_ns, self.rig.thermal,
                                                    self._recent_trajectory(), self.rig.vehicle_from_left,
                                                    max_depth_m=self.config.fusion.thermal_max_depth_m)
        except GroundmapError as err:
            self.warn(f"thermal frame at {best.t_ns} ns skipped: {err}")
            return out
        self._timed("thermal", t0)
        return sample.temperature_degc

    def _visnir_for(self, frame: _Frame, next_t_ns: int | None) -> tuple[FloatArray, npt.NDArray[np.float32]]:
        """Place the VIS-NIR lines nearest to this frame on its points; returns their world points and NDVI."""
        from groundmap.fusion.spectral import ndvi
        from groundmap.fusion.visnir import project_lines
        from groundmap.mapping.layers import CellSpectra

        assert self.rig.visnir is not None and self.rig.stereo is not None and self.visnir_wavelengths_nm is not None
        t0 = time.perf_counter()
        tol = int(self.config.fusion.visnir_tolerance_ms * 1e6)
        limit = frame.t_ns + tol if next_t_ns is None else min((frame.t_ns + next_t_ns) // 2, frame.t_ns + tol)
        mine = [ln for ln in self._lines if frame.t_ns - tol <= ln.t_ns <= limit]
        self._lines = [ln for ln in self._lines if ln.t_ns > limit]
        res = frame.result
        none = (np.zeros((0, 3)), np.zeros(0, np.float32))
        if not mine or res.points_left_m.shape[0] == 0:
            return none
        # Index only the points near the scan line's image: a k-d tree over the whole cloud costs 10x more.
        v_line = self.rig.visnir.line_in_left_px()[:, 1]
        band = self.config.fusion.visnir_band_px
        v = res.pixel_left_raw_px[:, 1]
        near = (v >= v_line.min() - band) & (v <= v_line.max() + band)
        if not np.any(near):
            return none
        try:
            pts = project_lines(np.asarray([ln.t_ns for ln in mine], dtype=np.int64),
                                np.stack([ln.reflectance for ln in mine]), frame.t_ns, res.pixel_left_raw_px[near],
                                res.points_left_m[near], self.rig.visnir, self.rig.stereo.left,
                                self._recent_trajectory(),
                                self.rig.vehicle_from_left, line_index=np.asarray([ln.index for ln in mine]))
        except GroundmapError as err:
            self.warn(f"VIS-NIR lines near {frame.t_ns} ns skipped: {err}")
            return none
        self._timed("visnir", t0, len(mine))
        if not len(pts):
            return none
        wl = self.visnir_wavelengths_nm
        f = self.config.fusion
        point_ndvi = ndvi(pts.spectra, wl, f.ndvi_width_nm).astype(np.float32)
        self._visnir_xy.append(pts.world_m)
        self._visnir_ndvi.append(point_ndvi)
        store = CellSpectra.from_points(self._big_geometry(), pts.world_m, pts.spectra, wl)
        self._cell_spectra = store if self._cell_spectra is None else self._cell_spectra.merge(store)
        return pts.world_m, point_ndvi

    def _big_geometry(self) -> MapGeometry:
        c = self.config.map.cell_m
        n = round(2 * BIG_EXTENT_M / c)
        return MapGeometry(-BIG_EXTENT_M, BIG_EXTENT_M, c, n, n)

    def _process_imu(self, until_ns: int | None) -> None:
        """Gravity-compensate the IMU samples received before ``until_ns`` (all when None), in stamp order, and
        hand them to the patch builder. Stamps repeated or out of order are dropped with a warning."""
        if not self.used("vibration") or not self._imu:
            return
        from groundmap.fusion.imu import AttitudeFilter, dynamic_acceleration_earth

        t0 = time.perf_counter()
        take = [s for s in self._imu if until_ns is None or s.t_ns < until_ns]
        if not take:
            return
        self._imu = [s for s in self._imu if not (until_ns is None or s.t_ns < until_ns)]
        take.sort(key=lambda s: s.t_ns)
        t = np.asarray([s.t_ns for s in take], dtype=np.int64)
        keep = np.r_[True, np.diff(t) > 0]
        if self._imu_last_ns is not None:
            keep &= t > self._imu_last_ns
        if not np.all(keep):
            self.warn(f"vibration: {int((~keep).sum())} IMU samples with repeated or late stamps dropped")
        take = [s for s, k in zip(take, keep, strict=True) if k]
        t = t[keep]
        if t.size == 0:
            return
        acc = np.stack([s.accel_mps2 for s in take])
        if all(s.quat_wxyz is not None for s in take) and self._attitude is None:
            quat = np.stack([np.asarray(s.quat_wxyz) for s in take])
        else:
            # No orientation from the IMU: x-io's Fusion AHRS, run across chunks so its state carries over.
            if self._attitude is None:
                self._attitude = AttitudeFilter()
                self.warn("vibration: the IMU gives no orientation; attitude estimated with the Fusion AHRS")
            quat = self._attitude.update(t, np.stack([s.gyro_radps for s in take]), acc)
        az = dynamic_acceleration_earth(acc, quat)[:, 2]
        self._imu_quat_last = (int(t[-1]), np.asarray(quat[-1], dtype=np.float64))
        self._imu_t.append(t)
        self._imu_az.append(az)
        self._imu_last_ns = int(t[-1])
        if self.patch_builder is not None:
            self.patch_builder.add_imu(t, az)
        self._timed("vibration", t0, int(t.size))

    # ------------------------------------------------------------------ finish
    def finish(self) -> PipelineResult:
        while self._frames:
            self._finalise(self._frames.popleft(), next_t_ns=None)
        self._process_imu(None)
        trajectory: Trajectory | None = None
        source = "none"
        if self.odometry is not None and self._vo_t:
            vo = self.odometry.result()
            assert self.world_from_vehicle0 is not None
            trajectory = Trajectory(vo.t_ns, self.world_from_vehicle0 @ vo.world_from_body)
            source = "stereo visual odometry"
        elif self.external_odometry is not None:
            ext = self.external_odometry
            self.world_from_vehicle0 = self._levelling(int(ext.t_ns[0]))
            T0 = self.world_from_vehicle0 @ invert(ext.world_from_body[0])
            trajectory = Trajectory(ext.t_ns, T0 @ ext.world_from_body)
            source = "external odometry"
        if self.point_map is not None:
            pm = self.point_map.result()
            pts, attrs = pm.points_world, dict(pm.attributes)
        else:
            pts, attrs = np.zeros((0, 3)), {}
        visnir_xy = np.concatenate(self._visnir_xy) if self._visnir_xy else np.zeros((0, 3))
        visnir_ndvi = np.concatenate(self._visnir_ndvi) if self._visnir_ndvi else np.zeros(0, np.float32)
        imu_t, imu_az, imu_pose = self._vibration(trajectory)
        table, changes = self._estimation(trajectory, imu_t, imu_az)
        geometry = self._geometry(pts, trajectory)
        layers = self._layers(geometry, pts, attrs, imu_pose, imu_az) if geometry is not None else {}
        return PipelineResult(
            trajectory=trajectory, trajectory_source=source, map_points_m=pts, map_attributes=attrs,
            geometry=geometry, layers=layers, visnir_points_m=visnir_xy, visnir_ndvi=visnir_ndvi,
            imu_t_ns=imu_t, imu_vertical_mps2=imu_az, stages=list(self.stages.values()), warnings=self.warnings,
            odometry_steps=self._odometry_steps, patches=list(self._patches), changes=changes, estimation=table,
            recording_span_ns=(self._span[0], self._span[1]) if self._span else None,
            world_from_vehicle0=self.world_from_vehicle0, world_levelled=self.world_levelled)

    def _vibration(self, trajectory: Trajectory | None) -> tuple[npt.NDArray[np.int64], FloatArray, FloatArray]:
        """The gravity-compensated IMU samples inside the trajectory's span, with the vehicle pose at each."""
        empty = (np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 4, 4)))
        if not self._imu_t or trajectory is None:
            return empty
        t = np.concatenate(self._imu_t)
        az = np.concatenate(self._imu_az)
        poses, inside = trajectory.interpolate_with_mask(t, OutOfRange.NAN)
        if not np.all(inside):
            self.warn(f"vibration: {int((~inside).sum())} IMU samples outside the trajectory's time span were "
                      "not placed on the map")
        return t[inside], az[inside], poses[inside]

    def _estimation(self, trajectory: Trajectory | None, imu_t: npt.NDArray[np.int64], imu_az: FloatArray
                    ) -> tuple[Any, list[Any]]:
        """Close the patches and run CUSUM over them (the same test, row by row, as online)."""
        if not self.used("estimation"):
            return None, []
        from groundmap.estimation import patch_table, vibration_patches

        t0 = time.perf_counter()
        est = self.config.estimation
        if self.patch_builder is not None:
            self._patches += self.patch_builder.finish()
        elif trajectory is not None and imu_t.size:
            f = self.config.fusion
            self._patches = vibration_patches(imu_t, imu_az, trajectory, spacing_m=est.pose_spacing_m,
                                              config=est.patch_config(f.footprint_length_m, f.footprint_width_m))
        table = patch_table(self._patches)
        if len(table):
            table = table.with_detection(est.detector_config())
            changes = table.changes()
        else:
            changes = []
        self._timed("estimation", t0, 0)
        return table, changes

    def _geometry(self, pts: FloatArray, trajectory: Trajectory | None) -> MapGeometry | None:
        xy = [pts[:, :2]] if pts.shape[0] else []
        if trajectory is not None:
            xy.append(trajectory.world_from_body[:, :2, 3])
        if not xy:
            return None
        allxy = np.concatenate(xy)
        allxy = allxy[np.all(np.isfinite(allxy), axis=1)]
        if allxy.shape[0] == 0:
            return None
        lo = np.percentile(allxy, 0.05, axis=0) if allxy.shape[0] > 1000 else allxy.min(axis=0)
        hi = np.percentile(allxy, 99.95, axis=0) if allxy.shape[0] > 1000 else allxy.max(axis=0)
        m = self.config.map
        fp = max(m.corridor_half_width_m, self.config.fusion.footprint_width_m)
        return MapGeometry.covering(lo[0] - fp, lo[1] - fp, hi[0] + fp, hi[1] + fp, m.cell_m, m.margin_m)

    def _layers(self, g: MapGeometry, pts: FloatArray, attrs: dict[str, npt.NDArray[Any]], imu_pose: FloatArray,
                imu_az: FloatArray) -> dict[str, tuple[npt.NDArray[Any], str]]:
        from groundmap.mapping import layers as lay
        from groundmap.mapping.grid import rasterize_mean
        from groundmap.mapping.vibration import rasterize_vibration_rms

        out: dict[str, tuple[npt.NDArray[Any], str]] = {}
        if pts.shape[0]:
            out["elevation"] = (lay.rasterize_elevation(g, pts, self.config.map.elevation_statistic), "m")
            rgb_u8, _ = lay.rgb_to_uint8(lay.rasterize_rgb(g, pts, attrs["rgb"]))
            out["rgb"] = (rgb_u8, "8-bit sRGB")
            out["density"] = (lay.rasterize_density(g, pts), "points/m^2")
            if self.used("thermal"):
                out["thermal"] = (lay.rasterize_thermal(g, pts, attrs["temperature_degc"]), "degC")
        if self.used("visnir") and self._cell_spectra is not None:
            from groundmap.fusion.spectral import false_colour, ndvi

            store = self._cell_spectra
            big = self._big_geometry()
            r, c = store.rows_cols
            x = big.x_min_m + (c + 0.5) * big.cell_m
            y = big.y_max_m - (r + 0.5) * big.cell_m
            mean = store.mean
            out["ndvi"] = (rasterize_mean(g, x, y, ndvi(mean, store.wavelengths_nm, self.config.fusion.ndvi_width_nm)),
                           "1")
            fc = false_colour(mean)
            out["visnir_false_colour"] = (np.stack([rasterize_mean(g, x, y, fc[:, k]) for k in range(3)], axis=-1),
                                          "reflectance")
            self.cell_spectra_final = (store, x, y)
        if self.used("vibration") and imu_az.size:
            f = self.config.fusion
            rms, _ = rasterize_vibration_rms(g, imu_pose, imu_az, f.footprint_length_m, f.footprint_width_m)
            out["vibration_rms"] = (rms, "m/s^2")
        return out
