"""One run: the stages a recording's sensors allow, and the messages routed to them in stamp order.

The offline run is the online run fed from a file. :func:`plan_stages` decides which stages run (and says why
the others cannot); :class:`Pipeline` builds them and routes each message (:meth:`Pipeline.feed`):

    StereoPair   -> stereo (rectify, SGM, points, filters) -> waits for the next pair
                 -> odometry (when the next pair has arrived: external poses up to it are known)
                 -> finalised when the pose after it is known: thermal and VIS-NIR placed on its points,
                    merged into the point map, IMU samples before it and its fused points to the patches
    ThermalFrame -> thermal (kept until no later frame can use it)
    VisNirLine   -> VIS-NIR (kept until its frame is finalised)
    ImuSample    -> vibration (gravity compensated up to each finalised frame)
                 -> the odometry's gyro prior (``odometry.gyro.prior``: the rotation between two pairs)
    PoseSample   -> external odometry (bridges failed visual odometry; the trajectory when there is no stereo)
    GnssFix      -> GNSS fusion (odometry/gnss.py): each frame's pose, once the fixes have aligned the world
                    to ENU, is the fused one (``inv(enu_from_world) @ enu_from_vehicle``); the georeference

:meth:`Pipeline.finish` closes the patches, runs the change detector and rasterises the layers. Each stage
lives in its package and takes its own configuration section; this module holds no algorithm.

Concurrency (``run.concurrent``): a stereo pair's decoding and matching depend on nothing but the pair, so a
worker thread computes them up to :data:`STEREO_LOOKAHEAD` pairs ahead while the main thread does the rest. Every
message still takes its turn in stamp order: one that arrives after a pair waits in a queue until that pair's
stereo result is ready, so the run routes exactly what the sequential run routes, in the same order, and gives
the same outputs (the heavy work of both threads is OpenCV and the compiled core, which release the GIL).
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from groundmap.estimation.stage import EstimationStage
from groundmap.estimation.table import Change, patch_table
from groundmap.fusion.stages import ThermalStage, VibrationStage, VisNirStage
from groundmap.geo import Georeference
from groundmap.geometry import FloatArray, OutOfRange, Trajectory, invert, transform_points
from groundmap.mapping.pointmap import PointMap
from groundmap.mapping.projection import MapProjection, grid_frame, resample_cells
from groundmap.mapping.raster import LayerInputs, map_geometry, map_layers
from groundmap.mapping.terrain_layer import cluster_terrain
from groundmap.odometry.external import PoseBuffer
from groundmap.odometry.gnss import GnssFusion
from groundmap.odometry.gnss_quality import gnss_quality
from groundmap.odometry.gyro import GyroIssue, GyroPrior
from groundmap.odometry.stereo import OdometryStatus, OdometryStep, StereoOdometry
from groundmap.pipeline_config import PipelineConfig
from groundmap.plan import plan_stages
from groundmap.result import PipelineResult
from groundmap.rig import Rig
from groundmap.stage import CpuClock, RunWarning, Stage, WarningLog, WarningRecord
from groundmap.stereo.processor import StereoResult
from groundmap.stereo.stage import StereoStage
from groundmap.types import GnssFix, ImuSample, Message, PoseSample, Sensor, StereoPair, ThermalFrame, VisNirLine


def _odometry_warning(t_ns: int, step: OdometryStep) -> RunWarning:
    """A frame whose motion did not come from its images (or that follows a stamp gap), said per frame and
    counted per kind (the reason, where the motion came from)."""
    gap = " (stamp gap)" if step.gap else ""
    why = step.reason or step.status.value
    source = step.source.value.replace("_", " ")
    return RunWarning(
        f"odometry at {t_ns} ns: {why}{gap}, motion from {step.source.value}",
        f"odometry.{step.status.value}" + ("_after_gap" if step.gap else ""),
        int(t_ns),
        hint="see the odometry section of the report; odometry.* settings in docs/configuration.md",
        counted="odometry frames",
        summary=(
            f"took their motion from {source}, not from their images (the first: {why}{gap})"
            if step.status is not OdometryStatus.OK
            else f"followed a gap in the stereo stamps (motion from {source})"
        ),
    )


# What a stage that does not run gives: no IMU samples (stamps, accelerations, poses).
_NO_IMU = (np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 4, 4)))

#: Stereo pairs the worker may compute ahead of the main thread. Two keep the worker busy while the main thread
#: finishes a frame (one being matched, one ready); each costs a StereoResult (~0.1 GB at 1600x1200), so more
#: would only raise the peak memory.
STEREO_LOOKAHEAD = 2


@dataclass(frozen=True)
class _StereoOutcome:
    """A stereo pair computed in the worker: its result, the warnings to say on its turn, and its cost."""

    result: StereoResult | None
    warnings: list[RunWarning]
    time_s: float
    cpu_s: float


@dataclass
class _Frame:
    t_ns: int
    result: StereoResult
    world_from_vehicle: FloatArray | None = None  # known once the odometry has run on it


class Pipeline:
    """Route time-ordered messages to the planned stages. ``feed`` messages in stamp order, then ``finish``."""

    def __init__(
        self,
        rig: Rig,
        config: PipelineConfig | None = None,
        *,
        sensors: Iterable[Sensor],
        visnir_wavelengths_nm: npt.ArrayLike | None = None,
        on_warning: Callable[[str], None] | None = None,
        spill_dir: Path | None = None,
    ) -> None:
        self.rig, self.config = rig, config or PipelineConfig()
        self.warnings = WarningLog(on_warning)
        self.warn = self.warnings.warn
        cfg = self.config
        self.plan = plan_stages(sensors, rig, cfg, visnir_wavelengths_nm=visnir_wavelengths_nm)
        for status in self.plan.values():
            if not status.used:
                self.warn(RunWarning(f"{status.name.value}: skipped ({status.reason})", f"{status.name.value}.skipped"))
        used = {s for s, st in self.plan.items() if st.used}
        self.stereo = StereoStage(rig, cfg.stereo, self.warn) if Stage.STEREO in used else None
        self.external = PoseBuffer()
        self.odometry = (
            StereoOdometry(
                self.stereo.processor.rect, rig.vehicle_from_left, cfg.odometry, external_odometry=self.external
            )
            if self.stereo
            else None
        )
        self.gyro = (
            GyroPrior.for_rig(rig.vehicle_from_left, rig.imu.vehicle_from_imu, cfg.odometry.gyro)
            if self.odometry is not None and rig.imu is not None and cfg.odometry.gyro.prior
            else None
        )
        # map.spill_tiles: the tiles the vehicle has left on disk (spill_dir: the run's staging folder; None: a
        # temporary folder), removed at the finish or close
        self.point_map = (
            PointMap(
                cell_m=cfg.map.merge_cell_m,
                z_tolerance_m=cfg.map.merge_z_tolerance_m,
                spill_after_adds=cfg.map.spill_after_frames if cfg.map.spill_tiles else 0,
                spill_dir=spill_dir,
            )
            if self.stereo
            else None
        )
        self.thermal = ThermalStage(rig, cfg.fusion, self.warn) if Stage.THERMAL in used else None
        self.visnir = None
        if Stage.VISNIR in used and rig.visnir is not None:
            wl = rig.visnir.wavelengths_nm if visnir_wavelengths_nm is None else visnir_wavelengths_nm
            self.visnir = VisNirStage(
                rig,
                cfg.fusion,
                np.asarray(wl, np.float64),
                cfg.map.cell_m,
                self.warn,
                keep_samples=False,
                point_spacing_px=1.0 / cfg.stereo.match_scale,
            )
        self.vibration = VibrationStage(self.warn) if Stage.VIBRATION in used else None
        self.estimation = (
            EstimationStage(cfg.estimation, with_points=self.stereo is not None) if Stage.ESTIMATION in used else None
        )
        self.gnss = None
        if self.odometry is not None and self.plan.get(Stage.GNSS) is not None and self.plan[Stage.GNSS].used:
            assert self.stereo is not None
            vehicle_from_rect = rig.vehicle_from_left @ invert(self.stereo.processor.rect.rect_from_left)
            self.gnss = GnssFusion(
                cfg.gnss,
                vehicle_from_gnss=rig.gnss.vehicle_from_gnss if rig.gnss is not None else None,
                vehicle_from_rect=vehicle_from_rect,
                warn=self.warn,
            )
            if rig.gnss is None:
                self.warn(RunWarning(f"gnss: {self.plan[Stage.GNSS].reason}", "gnss.no_lever_arm"))
        self._n_pairs = 0
        self._n_pose_samples = 0  # external odometry samples received (the total their warnings count out of)
        self._worker = ThreadPoolExecutor(1, "groundmap-stereo") if self.stereo and cfg.run.concurrent else None
        self._queue: deque[tuple[Message, Future[_StereoOutcome] | None]] = deque()  # in stamp order
        self._jobs = 0  # stereo pairs in the queue
        if self._worker is not None:
            for status in self.plan.values():
                status.cpu_clock = CpuClock.THREAD
        self._pending: deque[_Frame] = deque()  # stereo done, odometry waiting for the next pair
        self._frames: deque[_Frame] = deque()  # odometry done, fusion waiting for the next pose
        self._poses: list[tuple[int, FloatArray]] = []  # (t_ns, world_from_vehicle) of every frame with a pose
        self._steps: list[OdometryStep] = []
        self._span: tuple[int, int] | None = None
        self.world_from_vehicle0: FloatArray | None = None
        self.world_levelled = False
        #: Where the world frame sits on the Earth (GNSS): set before :meth:`finish`, the layers are gridded north
        #: up in its CRS; None (no GNSS): in the world frame, as before.
        self.georeference: Georeference | None = None

    # ------------------------------------------------------------------ routing
    def feed(self, msg: Message) -> None:
        """One message, in stamp order."""
        t = int(msg.t_ns)
        self._span = (t, t) if self._span is None else (self._span[0], max(self._span[1], t))
        if self._worker is None:
            self._route(msg, None)
            return
        job = None
        if isinstance(msg, StereoPair) and self.stereo is not None:
            if not self._take_pair() or self._at_frame_limit():
                return
            job = self._worker.submit(self._stereo_job, self.stereo, msg)
            self._jobs += 1
        self._queue.append((msg, job))
        self._drain(until_jobs=STEREO_LOOKAHEAD)

    def _drain(self, until_jobs: int) -> None:
        """Route the queue's messages in order while they are ready; wait for stereo results while more than
        ``until_jobs`` pairs are queued."""
        while self._queue:
            msg, job = self._queue[0]
            if job is not None and not job.done() and self._jobs <= until_jobs:
                return
            self._queue.popleft()
            if job is not None:
                self._jobs -= 1
            self._route(msg, job.result() if job is not None else None)

    @staticmethod
    def _stereo_job(stage: StereoStage, pair: StereoPair) -> _StereoOutcome:
        t0, c0 = time.perf_counter(), time.thread_time()
        result, said = stage.compute(pair)
        return _StereoOutcome(result, said, time.perf_counter() - t0, time.thread_time() - c0)

    def _route(self, msg: Message, stereo: _StereoOutcome | None) -> None:
        if isinstance(msg, StereoPair):
            self._on_stereo(msg, stereo)
        elif isinstance(msg, ThermalFrame) and self.thermal is not None:
            self.thermal.update(msg)
        elif isinstance(msg, VisNirLine) and self.visnir is not None:
            self.visnir.update(msg)
        elif isinstance(msg, ImuSample):
            if self.gyro is not None:
                self.gyro.add(msg.t_ns, msg.gyro_radps)
            if self.vibration is not None:
                self.vibration.update(msg)
        elif isinstance(msg, GnssFix):
            if self.gnss is not None:
                with self.plan[Stage.GNSS].timed():
                    self.gnss.add_fix(msg)
        elif isinstance(msg, PoseSample):
            self._n_pose_samples += 1
            if not self.external.add(msg):
                self.warn(
                    RunWarning(
                        f"external odometry sample at {msg.t_ns} ns dropped: stamp not after the previous one",
                        "odometry.external_sample_out_of_order",
                        int(msg.t_ns),
                        hint="check the odometry stream's stamps (`groundmap info RECORDING`)",
                        counted="external odometry samples",
                        summary="were dropped: stamp not after the previous one",
                    )
                )

    def _take_pair(self) -> bool:
        """Count a stereo pair; False when ``run.stereo_every`` skips it."""
        self._n_pairs += 1
        return (self._n_pairs - 1) % self.config.run.stereo_every == 0

    def _at_frame_limit(self) -> bool:
        limit = self.config.run.max_stereo_frames
        return limit is not None and len(self._poses) + len(self._pending) >= limit

    def _on_stereo(self, pair: StereoPair, computed: _StereoOutcome | None) -> None:
        """A pair's turn. ``computed``: its result from the worker (concurrent run), else it is computed here."""
        if self.stereo is None or (computed is None and not self._take_pair()):
            return
        if self._at_frame_limit():
            return  # a concurrent run may have matched it already: that work is dropped, as the limit says
        status = self.plan[Stage.STEREO]
        if computed is None:
            with status.timed():
                result, said = self.stereo.compute(pair)
        else:
            result, said = computed.result, computed.warnings
            status.add(computed.time_s, computed.cpu_s)
        for message in said:
            self.warn(message)
        if result is None:
            return
        last = self._pending[-1].t_ns if self._pending else self._poses[-1][0] if self._poses else None
        if last is not None and pair.t_ns <= last:
            self.warn(
                RunWarning(
                    f"stereo frame at {pair.t_ns} ns skipped: stamp not after the previous frame",
                    "stereo.frame_out_of_order",
                    int(pair.t_ns),
                    hint="check the stereo stream's stamps (`groundmap info RECORDING`)",
                    counted="stereo frames",
                    summary="were skipped: stamp not after the previous frame",
                )
            )
            return
        self._pending.append(_Frame(int(pair.t_ns), result))
        self._advance(final=False)

    def _advance(self, final: bool) -> None:
        """Odometry on every waiting pair but the newest (all at the end), then fuse every frame whose next
        pose is known."""
        assert self.odometry is not None
        while len(self._pending) > (0 if final else 1):
            frame = self._pending.popleft()
            with self.plan[Stage.ODOMETRY].timed():
                prior = self._gyro_prior(frame.t_ns)
                step = self.odometry.update(
                    frame.t_ns, frame.result.left_rect, frame.result.right_rect, rotation_prior_left=prior
                )
            if prior is not None and self.gyro is not None:
                self._gyro_warning(frame.t_ns, self.gyro.check(step.prior_error_deg), step.prior_error_deg)
            if self.world_from_vehicle0 is None:
                self._compensate_imu(frame.t_ns)  # the IMU's attitude just before the first frame levels the world
                self.world_from_vehicle0 = self._levelling(frame.t_ns)
            frame.world_from_vehicle = self.world_from_vehicle0 @ step.world_from_vehicle
            if self.gnss is not None:
                with self.plan[Stage.GNSS].timed(0):
                    frame.world_from_vehicle = self.gnss.update(
                        frame.t_ns,
                        frame.world_from_vehicle,
                        predicted=step.status is not OdometryStatus.OK,
                        info=(step.information, step.rms_px) if step.information is not None else None,
                    )
            if step.status is not OdometryStatus.OK or step.gap:
                self.warn(_odometry_warning(frame.t_ns, step))
            self._steps.append(step)
            self._poses.append((frame.t_ns, frame.world_from_vehicle))
            self._frames.append(frame)
        while len(self._frames) > (0 if final else 1):
            frame = self._frames.popleft()
            self._fuse(frame, self._frames[0].t_ns if self._frames else None)

    def _gyro_prior(self, t_ns: int) -> FloatArray | None:
        """The gyro's rotation of the left camera since the previous pair (None: no IMU, the first pair, or a
        refused prior, said as a warning)."""
        if self.gyro is None or not self._poses:
            return None
        R, issue = self.gyro.rotation(self._poses[-1][0], t_ns)
        if issue is not GyroIssue.OFF:  # said once, when it was switched off
            self._gyro_warning(t_ns, issue, float("nan"))
        return R

    def _gyro_warning(self, t_ns: int, issue: GyroIssue, error_deg: float) -> None:
        """Say a refused or misleading gyro prior, counted per kind."""
        if issue is GyroIssue.NONE:
            return
        assert self.gyro is not None
        cfg = self.gyro.config
        said = {
            GyroIssue.GAP: (
                f"no gyro sample within {cfg.max_gap_s} s of part of the step",
                "had no gyro prior: a gap in the IMU samples (motion model instead)",
            ),
            GyroIssue.SATURATED: (
                f"a gyro rate at or beyond odometry.gyro.saturation_radps ({cfg.saturation_radps} rad/s)",
                "had no gyro prior: the gyro saturated (motion model instead)",
            ),
            GyroIssue.DISAGREES: (
                f"the images measured a rotation {error_deg:.2f} deg from the gyro's (> {cfg.max_disagreement_deg})",
                "measured a rotation far from the gyro's (a misleading seed; check imu.vehicle_from_imu)",
            ),
            GyroIssue.OFF: (
                f"the gyro disagreed with the images {cfg.max_disagreeing_frames} steps in a row "
                f"(last {error_deg:.2f} deg): prior switched off for the rest of the run",
                "switched the gyro prior off after it disagreed with the images",
            ),
        }
        what, summary = said[issue]
        self.warn(
            RunWarning(
                f"odometry at {t_ns} ns: {what}",
                f"odometry.{issue.value}",
                int(t_ns),
                hint="check the IMU stream and imu.vehicle_from_imu; odometry.gyro.* in docs/configuration.md",
                counted="odometry frames",
                summary=summary,
            )
        )

    def _levelling(self, t_ns: int) -> FloatArray:
        """``world_from_vehicle0``: the first pose without its roll and pitch (IMU attitude), heading kept."""
        level = None
        if self.vibration is not None and self.rig.imu is not None:
            level = self.vibration.levelling(t_ns, self.rig.imu.vehicle_from_imu)
        self.world_levelled = self.world_levelled or level is not None
        return np.eye(4) if level is None else level

    def _recent_trajectory(self) -> Trajectory:
        recent = self._poses[-6:]
        return Trajectory(np.asarray([t for t, _ in recent], dtype=np.int64), np.stack([T for _, T in recent]))

    def _compensate_imu(self, until_ns: int | None) -> None:
        if self.vibration is None:
            return
        with self.plan[Stage.VIBRATION].timed(0):
            t, az = self.vibration.process(until_ns)
            self.plan[Stage.VIBRATION].count += int(t.size)
        if self.estimation is not None:
            self.estimation.add_imu(t, az)

    def _fuse(self, frame: _Frame, next_t_ns: int | None) -> None:
        """Thermal and VIS-NIR onto one stereo frame; the frame into the map and the patches."""
        assert frame.world_from_vehicle is not None and self.point_map is not None
        res, T = frame.result, frame.world_from_vehicle
        self._compensate_imu(frame.t_ns)
        cloud_world, rgb = np.zeros((0, 3)), np.zeros((0, 3), np.float32)
        temperature = np.zeros(0, np.float32)
        if res.cloud_vehicle_m.shape[0]:
            cloud_world = transform_points(T, res.cloud_vehicle_m)
            rgb = res.cloud_rgb.astype(np.float32)
            temperature = np.full(cloud_world.shape[0], np.nan, dtype=np.float32)
            if self.thermal is not None:
                with self.plan[Stage.THERMAL].timed():
                    cloud_left = transform_points(invert(self.rig.vehicle_from_left), res.cloud_vehicle_m)
                    temperature = self.thermal.temperatures(frame.t_ns, cloud_left, self._recent_trajectory())
            with self.plan[Stage.STEREO].timed(0):
                self.point_map.add(cloud_world, {"rgb": rgb, "temperature_degc": temperature})
        visnir_world, visnir_ndvi = np.zeros((0, 3)), np.zeros(0, np.float32)
        if self.visnir is not None:
            with self.plan[Stage.VISNIR].timed(0):
                visnir_world, visnir_ndvi, n_lines = self.visnir.place(
                    frame.t_ns, next_t_ns, res.pixels.in_raw_rows, self._recent_trajectory()
                )
                self.plan[Stage.VISNIR].count += n_lines
        if self.estimation is not None:
            with self.plan[Stage.ESTIMATION].timed():
                thermal, visnir = self.thermal is not None, self.visnir is not None
                self.estimation.add_frame(
                    frame.t_ns,
                    T,
                    cloud_world,
                    rgb,
                    temperature if thermal else None,
                    visnir_world,
                    visnir_ndvi if visnir else None,
                )

    def close(self, *, keep_map: bool = False) -> None:
        """Stop the stereo worker (after its current pair); :meth:`finish` calls it, a caller that gives up on
        a run should too. Queued messages are dropped; the point map's spilled tiles too, unless ``keep_map``."""
        if self._worker is not None:
            self._worker.shutdown(wait=True, cancel_futures=True)
            self._worker = None
            self._queue.clear()
            self._jobs = 0
        if self.point_map is not None and not keep_map:
            self.point_map.close()  # the spilled tiles' files
            self.point_map = None

    # ------------------------------------------------------------------ finish
    def finish(self) -> PipelineResult:
        """End the run: the last frames, the trajectory, the patches and changes, the layers. Each stage's state
        is released once its result is taken (the point map's tiles, the patch buffer, the VIS-NIR cell sums),
        so the layers are built beside one copy of the map, not two; the pipeline takes no message after it."""
        try:
            self._drain(until_jobs=-1)
        finally:
            self.close(keep_map=True)
        if self.odometry is not None:
            self._advance(final=True)
        self._compensate_imu(None)
        georeference, gnss_summary = None, None
        if self.gnss is not None:
            self.gnss.finish()
            self.warnings.totals["GNSS fixes"] = self.gnss.counts.received
            georeference, gnss_summary = self.gnss.georeference(self.config.map.crs), self.gnss.summary()
        if georeference is not None:  # the fixes' own frame; a georeference given by hand serves runs without one
            self.georeference = georeference
        trajectory, source = self._trajectory()
        gnss_quality_ = None
        if self.gnss is not None:  # every fix's outcome and the outages, against the trajectory just taken
            gnss_quality_ = gnss_quality(self.gnss, trajectory)
            if gnss_summary is not None:
                t0_ns = self._span[0] if self._span is not None else 0
                gnss_summary.update(gnss_quality_.summary(t0_ns))
        self.gnss = None
        self.stereo = self.odometry = None  # rectification maps, keyframe pyramids
        pm = self.point_map.take() if self.point_map is not None else None  # emptied as read: held once
        if self.point_map is not None:
            self.point_map.close()  # its spill folder, read out and empty
        self.point_map = None
        pts = pm.points_world if pm is not None else np.zeros((0, 3))
        attrs: dict[str, npt.NDArray[np.generic]] = dict(pm.attributes) if pm is not None else {}
        imu_t, imu_az, imu_pose = self.vibration.placed(trajectory) if self.vibration else _NO_IMU
        table, changes = patch_table([]), list[Change]()
        if self.estimation is not None:
            with self.plan[Stage.ESTIMATION].timed(0):
                table, changes = self.estimation.result(trajectory, imu_t, imu_az)
            self.estimation = None  # the corridor's buffered points
        patch = self.config.estimation.patch
        # The grid's frame: the georeference's CRS (north up, docs/georeferencing.md) or the world frame.
        projection = MapProjection(self.georeference) if self.georeference is not None else None
        grid_pts, grid_path, grid_imu_pose = grid_frame(projection, pts, trajectory, imu_pose)
        terrain = None
        if len(table) and grid_path is not None:
            # no terrain model yet: unsupervised segments of the patch features (BIC-chosen Gaussian mixture)
            seg = cluster_terrain(table.features)
            table = dataclasses.replace(table, terrain_cluster=seg.label, terrain_cluster_prob=seg.probability)
            frac = np.linspace(0.0, 1.0, 4)
            t_fp = table.start_ns[:, None] + np.rint(frac[None, :] * (table.end_ns - table.start_ns)[:, None])
            poses = grid_path.interpolate(t_fp.astype(np.int64).ravel(), OutOfRange.CLAMP)
            terrain = (poses.reshape(len(table), frac.size, 4, 4), seg.label, seg.probability)
        geometry = map_geometry(grid_pts, grid_path, self.config.map, patch.footprint_width_m)
        cells = self.visnir.result()[0] if self.visnir else None
        if projection is not None and cells is not None and geometry is not None:
            ground_z = float(np.nanmedian(pts[:, 2])) if pts.shape[0] else 0.0
            cells = resample_cells(cells, projection, geometry, ground_z)
        if self.visnir is not None:
            self.warnings.totals["VIS-NIR lines"] = self.visnir.n_lines
        self.visnir = None  # the accumulator's tiles: `cells` holds the cells with data
        with_thermal, self.thermal = self.thermal is not None, None
        records = self._warning_records()
        warnings = [r.line for r in records]
        inputs = LayerInputs(
            grid_pts,
            attrs.get("rgb", np.zeros((0, 3), np.float32)),
            attrs.get("temperature_degc") if with_thermal else None,
            cells,
            self.config.fusion.ndvi_width_nm,
            grid_imu_pose,
            imu_az,
            patch.footprint_length_m,
            patch.footprint_width_m,
            terrain,
        )
        return PipelineResult(
            trajectory=trajectory,
            trajectory_source=source,
            map_points_m=pts,
            map_attributes=attrs,
            geometry=geometry,
            layers=map_layers(geometry, inputs, self.config.map) if geometry else {},
            imu_t_ns=imu_t,
            imu_vertical_mps2=imu_az,
            stages=[self.plan[s] for s in Stage if s in self.plan],
            warnings=warnings,
            warning_records=records,
            odometry_steps=self._steps,
            estimation=table,
            changes=changes,
            recording_span_ns=self._span,
            world_from_vehicle0=self.world_from_vehicle0,
            world_levelled=self.world_levelled,
            georeference=self.georeference,
            imu_attitude=self.vibration.attitude_source if self.vibration is not None else "",
            gnss=gnss_summary,
            gnss_quality=gnss_quality_,
        )

    def _warning_records(self) -> list[WarningRecord]:
        """Each kind of warning once, with the totals its count is out of and stamps from the run's start."""
        log = self.warnings
        log.start_ns = self._span[0] if self._span is not None else None
        log.totals.update(
            {
                "stereo frames": self.plan[Stage.STEREO].count,
                "odometry frames": self.plan[Stage.ODOMETRY].count,
                "external odometry samples": self._n_pose_samples,
            }
        )
        if self.vibration is not None:
            log.totals["IMU samples"] = self.vibration.n_samples

        return log.records()

    def _trajectory(self) -> tuple[Trajectory | None, str]:
        """The run's trajectory in the world frame, and where it came from."""
        ext = self.external.trajectory()
        if self.gnss is not None and self.gnss.aligned and self._poses:
            # the fused poses the frames were mapped with (the odometry's before the alignment)
            fused = Trajectory(np.asarray([t for t, _ in self._poses], np.int64), np.stack([T for _, T in self._poses]))
            if self.gnss.rigid is not None:  # no fix was fine enough for the filter: the odometry's own shape
                return fused, "stereo visual odometry, placed on the Earth by a rigid fit to the GNSS fixes"
            return fused, "stereo visual odometry fused with GNSS"
        if self.odometry is not None and self._poses:
            vo = self.odometry.result()
            assert self.world_from_vehicle0 is not None
            return Trajectory(vo.t_ns, self.world_from_vehicle0 @ vo.world_from_body), "stereo visual odometry"
        if ext is not None:
            self.world_from_vehicle0 = self._levelling(int(ext.t_ns[0]))
            T0 = self.world_from_vehicle0 @ invert(ext.world_from_body[0])
            return Trajectory(ext.t_ns, T0 @ ext.world_from_body), "external odometry"
        return None, "none"
