"""``groundmap run``: a recording in, the output folder out.

Opens the source, streams its messages through :class:`groundmap.pipeline.Pipeline` with a progress bar, and
writes the outputs as one transaction (groundmap.atomic.StagedOutput): into a hidden staging folder beside OUT,
renamed to OUT once run.json is written; a failed or interrupted run leaves OUT as it was:

    OUT/config.yaml          effective configuration
    OUT/layers/<name>.tif    top-view layers (GeoTIFF, float32 NaN nodata; rgb.tif 3-band uint8)
    OUT/cloud.ply            merged point map, binary PLY with every per-point attribute
    OUT/trajectory.tum       vehicle trajectory (TUM: t_s x y z qx qy qz qw), world = first vehicle pose, levelled
    OUT/patches.gpkg         with a georeference: one polygon per patch (its ground) with its features and alarms
    OUT/trajectory.gpkg      with a georeference: the driven path (a line) and its poses (points), in the CRS
    OUT/run.json             version, input, sensors used and skipped, per-stage time, real-time factor, warnings
                             (each kind once: "warnings" the lines, "warning_records" code, count, out_of,
                             first/last stamp, hint), "complete": true (written last)
    OUT/figures/*.png        the report's figures  } written by ``report`` (the CLI passes
    OUT/report.html          self-contained report } groundmap.report.build.write_run_report)

The runner does not import the report (matplotlib): a run pays for plotting only when it writes the figures,
and the CLI imports the report writer then.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from groundmap import __version__
from groundmap.atomic import RUN_MARKERS, StagedOutput, pause_for_test, pause_requested, paused_midway
from groundmap.config import section_to_dict
from groundmap.errors import GroundmapError, RecordingError, RigError
from groundmap.estimation.table import PatchTable
from groundmap.eval.changes import score_changes
from groundmap.io import open_recording
from groundmap.io.base import Recording
from groundmap.io.estimation import read_truth_changes, write_changes, write_patch_table
from groundmap.io.tum import write_tum
from groundmap.io.writers import (
    GeoOrigin,
    VectorLayer,
    wkb_linestring,
    wkb_points,
    wkb_polygon,
    write_geopackage,
    write_geotiff,
    write_json,
    write_ply,
)
from groundmap.mapping.catalog import LAYERS
from groundmap.mapping.projection import MapProjection, footprint_polygons
from groundmap.mapping.terrain_layer import TERRAIN_COLOURS
from groundmap.odometry.gnss_quality import GnssQuality
from groundmap.odometry.health import fallback_counts
from groundmap.odometry.stereo import OdometryStatus, OdometryStep
from groundmap.pipeline import Pipeline
from groundmap.pipeline_config import PipelineConfig
from groundmap.result import PipelineResult
from groundmap.rig import Rig
from groundmap.stage import RunWarning
from groundmap.stereo.config import AUTO
from groundmap.types import Sensor

# The free-space pre-flight's estimate of a run's outputs (estimated_run_output_bytes).
RUN_OUTPUT_BASE_BYTES = 16_000_000
RUN_OUTPUT_BYTES_PER_S = 4_000_000
#: The point map's spill folder in the run's staging root (map.spill_tiles), beside the staged output folder.
SPILL_FOLDER = "map-tiles"

# How a user finds a stream in a recording folder, for the error when a run needs one the recording lacks.
_STREAM_NAMES = {Sensor.IMU: "IMU stream (imu0/data.csv)", Sensor.ODOMETRY: "external odometry (odom0/data.csv)"}


class ReportWriter(Protocol):
    """Writes OUT/figures/*.png and OUT/report.html (:func:`groundmap.report.build.write_run_report`)."""

    def __call__(
        self, out: Path, result: PipelineResult, doc: dict[str, Any], *, truth_change_ns: list[int]
    ) -> None: ...


def progress_total(rec: Recording, use: set[Sensor]) -> int:
    """How many messages ``rec.messages(use)`` gives: a stereo pair is one (its right image is not counted)."""
    by_stream = {"left": Sensor.STEREO, **{s.value: s for s in Sensor}}  # StreamSummary.name -> its sensor
    return sum(s.count for s in rec.summary() if by_stream.get(s.name) in use)


def run_recording(
    recording: str | Path,
    out_dir: str | Path,
    *,
    rig_path: str | Path | None = None,
    config: PipelineConfig | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    sensors: set[Sensor] | None = None,
    report: ReportWriter | None = None,
    overwrite: bool = False,
    source_options: dict[str, Any] | None = None,
    patch_classifier: Callable[[PatchTable, Recording], PatchTable] | None = None,
    input_hash: str | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run the whole pipeline on a recording and write the outputs. Returns the run.json document.

    ``input_hash``: stored as run.json's ``"input_hash"`` (``groundmap batch`` computes it over the recording's
    content, the rig file and the effective configuration, groundmap.season.batch; a plain run does not pay for
    reading the whole recording once more). ``on_progress(done, total)``: messages fed so far, every 64 messages
    and at the end, when there is no progress bar (a batch's worker reports it to the batch's display).

    ``patch_classifier``: adds columns to the patch table before it is written (``run --terrain-model``: the
    terrain classifier's posterior per patch, :func:`groundmap.estimation.terrain.classify_recording_patches`).

    ``source_options`` go to the recording's reader (``open_recording``: e.g. a KITTI drive's ``cameras``).

    The outputs appear at ``out_dir`` only when all are written (a staged output, groundmap.atomic); an earlier
    run there is refused unless ``overwrite``, which replaces it whole. An interrupted or failed run leaves
    ``out_dir`` as it was.

    ``sensors``: use only these of the recording's streams, each of which it must have (default: all it has;
    ``groundmap vibration`` takes the IMU and the external odometry). ``report``: writes the figures and
    report.html when the configuration asks for figures (None: no report)."""
    out = Path(out_dir)
    rig = Rig.load(rig_path) if rig_path is not None else None
    options = source_options or {}
    rec = open_recording(recording, rig, **options)
    missing = [s for s in Sensor if s in (sensors or set()) - rec.sensors]
    if missing:
        needs = ", ".join(_STREAM_NAMES.get(s, f"{s.value} stream") for s in sorted(sensors or set()))
        raise RecordingError(
            "no "
            + " and no ".join(_STREAM_NAMES.get(s, f"{s.value} stream") for s in missing)
            + f": this run needs {needs}",
            recording,
        )
    use = rec.sensors if sensors is None else sensors
    rig_source = str(rig_path) if rig_path is not None else getattr(rec, "rig_source", None)
    if rec.rig is None:
        cameras = use & {Sensor.STEREO, Sensor.THERMAL, Sensor.VISNIR}
        if cameras:
            raise RigError(f"{recording}: no rig.yaml in the recording; pass --rig RIG.yaml (see docs/rig.md)")
        # IMU + external odometry needs no calibration: vertical acceleration is taken in the Earth frame.
        rec = open_recording(recording, Rig(name="none: IMU and odometry only"), **options)
        rig_source = "none (IMU and odometry only)"
    the_rig = rec.rig
    assert the_rig is not None  # loaded, given, or the empty rig above
    cfg = config or PipelineConfig()
    # The pre-flight (output location, free space) before any heavy work; every output goes into the staging
    # folder, which becomes OUT only when run.json is written (an earlier run there is replaced whole).
    inputs = [Path(recording), *([Path(rig_path)] if rig_path is not None else [])]
    stage = StagedOutput(
        out,
        overwrite=overwrite,
        inputs=inputs,
        markers=RUN_MARKERS,
        need_bytes=estimated_run_output_bytes(rec),
        what="run",
    )
    with stage:
        spill_dir = stage.root / SPILL_FOLDER  # beside the staged output: removed with the staging folder
        return _run_staged(
            rec,
            the_rig,
            use,
            cfg,
            stage.path,
            recording,
            out,
            progress,
            log,
            report,
            rig_source=rig_source,
            spill_dir=spill_dir,
            patch_classifier=patch_classifier,
            input_hash=input_hash,
            on_progress=on_progress,
        )


def _stereo_resolved(cfg: PipelineConfig, pipeline: Pipeline) -> dict[str, Any] | None:
    """The values the stereo stage used for the keys the configuration gave as ``auto`` (None: no stereo)."""
    if pipeline.stereo is None:
        return None
    used = pipeline.stereo.processor.config
    return {k: getattr(used, k) for k in ("max_depth_m", "max_disparity_px") if getattr(cfg.stereo, k) == AUTO}


#: Below this IMU rate the vibration layer is said to be coarse: a patch (~0.5 s at walking speed) then holds
#: only a few samples and the band the paper's RMS measures (wheel-ground vibration up to tens of Hz) is aliased.
#: The paper's IMU gives 128 Hz, BorealTC's 100 Hz; a KITTI _sync drive's OXTS 10 Hz.
MIN_VIBRATION_IMU_RATE_HZ = 50.0


def _slow_imu_warning(rec: Recording) -> RunWarning | None:
    """A warning when the IMU stream's measured rate is too low for a meaningful vibration layer (None: fine)."""
    imu = [s for s in rec.summary() if s.name == "imu" and s.rate_hz]
    if not imu or imu[0].rate_hz is None or imu[0].rate_hz >= MIN_VIBRATION_IMU_RATE_HZ:
        return None
    return RunWarning(
        f"the IMU stream runs at {imu[0].rate_hz:.1f} Hz: the vibration layer and feature take the RMS of so few "
        f"samples a patch, aliased, that they say little about the ground (the paper's IMU: 128 Hz)",
        "vibration.imu_rate_low",
        hint=f"record the IMU at >= {MIN_VIBRATION_IMU_RATE_HZ:g} Hz (a KITTI _extract drive's OXTS is ~100 Hz)",
    )


def estimated_run_output_bytes(rec: Recording) -> int:
    """What a run's outputs take on disk, for the free-space pre-flight: RUN_OUTPUT_BASE_BYTES plus
    RUN_OUTPUT_BYTES_PER_S per recorded second (the longest stream's span). The point cloud dominates and grows with
    the ground covered; a demo run writes ~3 MB per recorded second (3 s: 9.5 MB with the report), so the
    estimate has about 1.5x margin at walking speed (docs/reliability.md)."""
    duration_s = max((s.duration_s for s in rec.summary()), default=0.0)
    return int(RUN_OUTPUT_BASE_BYTES + RUN_OUTPUT_BYTES_PER_S * duration_s)


def _run_staged(
    rec: Recording,
    the_rig: Rig,
    use: set[Sensor],
    cfg: PipelineConfig,
    work: Path,
    recording: str | Path,
    out: Path,
    progress: bool,
    log: Callable[[str], None] | None,
    report: ReportWriter | None,
    *,
    rig_source: str | None = None,
    spill_dir: Path | None = None,
    patch_classifier: Callable[[PatchTable, Recording], PatchTable] | None = None,
    input_hash: str | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """The run itself, writing into the staging folder ``work`` (``out`` is where it will be). ``spill_dir``: where
    the point map's spilled tiles go (beside ``work`` in the staging root: never part of the outputs, removed with
    the staging folder on success, failure or interrupt)."""
    cfg.save(work / "config.yaml")
    pause_for_test("start")
    say = log or (lambda s: None)
    pipeline = Pipeline(
        the_rig,
        cfg,
        sensors=use,
        visnir_wavelengths_nm=rec.visnir_wavelengths_nm(),
        on_warning=lambda w: say(f"warning: {w}"),
        spill_dir=spill_dir,
    )
    for issue in rec.issues:  # what the reader found (unpaired or unlisted images, outliers, gaps): said, counted
        if not issue.is_error:
            pipeline.warn(RunWarning(f"{recording}: {issue}", f"recording.{issue.kind.value}"))
    slow = _slow_imu_warning(rec) if pipeline.vibration is not None else None
    if slow is not None:
        pipeline.warn(slow)
    total = progress_total(rec, use)
    messages = rec.messages(use)
    if pause_requested():
        messages = paused_midway(messages, total)
    t_wall = time.perf_counter()
    span: list[int] = []
    try:
        if progress:
            columns = (
                TextColumn("[bold]run"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[rec]}"),
                TextColumn("{task.fields[rtf]}"),
                TimeElapsedColumn(),
            )
            with Progress(*columns, transient=False) as bar:
                task = bar.add_task("run", total=total, rec="", rtf="")
                for i, msg in enumerate(messages):
                    pipeline.feed(msg)
                    if not span:
                        span = [msg.t_ns, msg.t_ns]
                    span[1] = msg.t_ns
                    if i % 64 == 0:
                        covered = (span[1] - span[0]) * 1e-9
                        wall = time.perf_counter() - t_wall
                        bar.update(
                            task,
                            completed=i + 1,
                            rec=f"{covered:6.1f} s recorded",
                            rtf=f"x{covered / wall:4.2f} real time" if wall > 0 else "",
                        )
                bar.update(task, completed=total)
        else:
            for i, msg in enumerate(messages):
                pipeline.feed(msg)
                if on_progress is not None and i % 64 == 0:
                    on_progress(i + 1, total)
            if on_progress is not None:
                on_progress(total, total)
    except BaseException:
        pipeline.close()  # the stereo worker stops after its pair; nothing is written for a failed run
        raise
    t_loop = time.perf_counter() - t_wall
    stereo_resolved = _stereo_resolved(cfg, pipeline)  # finish() frees the stages
    t0 = time.perf_counter()
    result = pipeline.finish()
    if patch_classifier is not None and len(result.estimation):
        result.estimation = patch_classifier(result.estimation, rec)
    t_finish = time.perf_counter() - t0
    t0 = time.perf_counter()
    truth_changes_ns = _truth_changes(Path(recording))
    written = write_outputs(result, work, cfg, truth_changes_ns=truth_changes_ns)
    t_write = time.perf_counter() - t0
    # The cloud is written and no figure draws the map's points: they go before the report (issue 16: the point
    # map is the largest thing the end of a run holds, ~45 bytes a point, 75 MiB at 1.8 M points)
    n_map_points = int(result.map_points_m.shape[0])
    result.map_points_m, result.map_attributes = np.zeros((0, 3)), {}
    wall = time.perf_counter() - t_wall
    duration_s = (result.recording_span_ns[1] - result.recording_span_ns[0]) * 1e-9 if result.recording_span_ns else 0.0
    doc = {
        "groundmap_version": __version__,
        "input": str(recording),
        # groundmap batch's content hash of the inputs (a run whose hash is unchanged is not recomputed)
        **({"input_hash": input_hash} if input_hash is not None else {}),
        "output": str(out),
        "rig": the_rig.name,
        # Where the rig came from (a --rig file, the recording's rig.yaml, the data's own calibration: EuRoC
        # sensor.yaml, a bag's CameraInfo and /tf_static), as the source says it.
        "rig_source": rig_source,
        "sensors_in_recording": sorted(s.value for s in rec.sensors),
        "stages": [s.to_dict() for s in result.stages],
        "sensors_used": sorted({s.sensor.value for s in result.stages if s.used}),
        "skipped": {s.name.value: s.reason for s in result.stages if not s.used},
        "trajectory_source": result.trajectory_source,
        "world_frame": (
            "the vehicle frame at the first pose, levelled with the IMU's gravity (z up; roll and pitch "
            "removed, heading kept)"
            if result.world_levelled
            else "the vehicle frame at the first pose (no IMU attitude to level it)"
        ),
        "world_from_vehicle0": (
            result.world_from_vehicle0.tolist() if result.world_from_vehicle0 is not None else None
        ),
        "recording_duration_s": duration_s,
        "wall_time_s": wall,
        "time_s": {"loop": t_loop, "finish": t_finish, "write": t_write},
        "real_time_factor": duration_s / wall if wall > 0 else None,
        "map_points": n_map_points,
        # The stereo keys given as "auto" (config.yaml keeps "auto") as this rig resolved them (docs/stereo.md).
        "stereo_resolved": stereo_resolved,
        "geometry": result.geometry.to_dict() if result.geometry else None,
        # With a georeference the geometry is in its CRS (easting/northing of the grid's corner, m), and the world
        # frame (the TUM trajectory's, cloud.ply's) is placed on the Earth: ENU origin, CRS, enu_from_world
        **({"georeference": result.georeference.to_dict()} if result.georeference is not None else {}),
        "layers": {k: v[1] for k, v in result.layers.items()},
        "outputs": written,
        "warnings": result.warnings,
        "warning_records": [r.to_dict() for r in result.warning_records],
        "odometry": _odometry_summary(result),
        "patches": len(result.estimation),
        "changes": [
            {"t_s": (c.t_ns - result.recording_span_ns[0]) * 1e-9 if result.recording_span_ns else None, **c.to_dict()}
            for c in result.changes
        ],
    }
    if result.gnss is not None:  # only with GNSS: a run without it writes the run.json it always did
        doc["gnss"] = result.gnss
    if cfg.run.figures and report is not None:
        report(work, result, doc, truth_change_ns=truth_changes_ns)
    # run.json last: a folder named OUT always holds a complete run (the staging folder is renamed only now).
    doc["complete"] = True
    write_json(work / "run.json", doc)
    pause_for_test("written")
    return doc


def _truth_changes(recording: Path) -> list[int]:
    """True change stamps of a simulated recording (shown in the report's feature plot), else none."""
    f = recording / "truth" / "changes.csv"
    if not f.is_file():
        return []
    try:
        return [int(t) for t in read_truth_changes(f).t_ns]
    except GroundmapError:  # a malformed truth file must not fail a run: it only decorates a figure
        return []


def _odometry_summary(result: PipelineResult) -> dict[str, Any]:
    steps = result.odometry_steps
    if not steps:
        return {}
    status = [s.status for s in steps]
    inl = np.asarray([s.n_inliers for s in steps[1:]]) if len(steps) > 1 else np.zeros(0)
    return {
        "frames": len(steps),
        **{k.value: status.count(k) for k in OdometryStatus},
        "gaps": int(sum(bool(s.gap) for s in steps)),
        "median_inliers": float(np.median(inl)) if inl.size else None,
        # frames whose motion did not come from their images, by reason code (odometry.health.FallbackReason)
        "fallbacks": fallback_counts(steps),
        **_odometry_health(steps),
    }


def _odometry_health(steps: list[OdometryStep]) -> dict[str, Any]:
    """Medians of the measured steps' standard deviations and of the gyro prior's error (None: not measured)."""
    sig = np.asarray([s.sigmas for s in steps if s.information is not None], dtype=np.float64).reshape(-1, 2)
    prior = np.asarray([s.prior_error_deg for s in steps], dtype=np.float64)
    prior = prior[np.isfinite(prior)]

    def median(a: npt.NDArray[np.float64]) -> float | None:
        a = a[np.isfinite(a)]
        return float(np.median(a)) if a.size else None

    return {
        "median_sigma_rotation_deg": median(sig[:, 0]),
        "median_sigma_translation_m": median(sig[:, 1]),
        "gyro_prior_frames": int(prior.size),
        # frames whose first tracking had a weak consensus, tracked again from other seeds (weak_inlier_ratio)
        "searched_again_frames": int(sum(bool(s.searched_again) for s in steps)),
        "median_gyro_prior_error_deg": median(prior),
    }


def write_outputs(
    result: PipelineResult, out: Path, cfg: PipelineConfig, *, truth_changes_ns: list[int] | None = None
) -> list[str]:
    """Write layers, cloud, trajectory, patches and changes. Returns the paths written, relative to ``out``.

    With the true change stamps of a simulated (or labelled) recording, ``changes.json`` also scores the alarms.
    """
    written: list[str] = []
    origin = None
    projection = MapProjection(result.georeference) if result.georeference is not None else None
    crs = projection.crs_name if projection is not None else None
    tags: dict[str, str] = {}
    descriptions = {name: info.description for name, info in LAYERS.items()}
    if projection is not None:
        # The layers were gridded north up on the CRS's axes (pipeline finish); map.origin is only the fallback.
        tags["georeference"] = json.dumps(result.georeference.to_dict() if result.georeference else None)
        descriptions["elevation"] = "ground height, WGS84 ellipsoidal (m), mean per cell"
    elif cfg.map.origin is not None and cfg.map.origin.crs:
        o = cfg.map.origin
        origin = GeoOrigin(o.crs, o.easting_m, o.northing_m, o.heading_deg)
    if result.geometry is not None:
        for name, (arr, unit) in result.layers.items():
            path = out / "layers" / f"{name}.tif"
            if arr.ndim == 3 and arr.dtype != np.uint8:
                # Reflectance false colour: keep the numbers (float32, 3 bands) in one file per band.
                for k, c in enumerate(("red", "green", "blue")):
                    p = out / "layers" / f"{name}_{c}.tif"
                    write_geotiff(
                        p,
                        arr[..., k],
                        result.geometry,
                        name=f"{name}_{c}",
                        unit=unit,
                        description=descriptions[name],
                        origin=origin,
                        crs=crs,
                        tags=tags,
                    )
                    written.append(str(p.relative_to(out)))
                continue
            write_geotiff(
                path,
                arr,
                result.geometry,
                name=name,
                unit=unit,
                description=descriptions[name],
                origin=origin,
                crs=crs,
                tags=tags,
                colormap=TERRAIN_COLOURS if LAYERS[name].categorical else None,
            )
            written.append(str(path.relative_to(out)))
            pause_for_test("layers")
    if cfg.run.cloud and result.map_points_m.shape[0]:
        write_ply(
            out / "cloud.ply",
            result.map_points_m,
            result.map_attributes,
            comments=[
                "frame: world = the first vehicle pose, levelled by the IMU when present "
                "(x forward, y left, z up), metres"
            ],
        )
        written.append("cloud.ply")
    if result.trajectory is not None:
        write_tum(out / "trajectory.tum", result.trajectory)
        written.append("trajectory.tum")
    if len(result.estimation):
        meta: dict[str, Any] = {
            "detector": "CUSUM per feature, per group and over all features",
            "config": section_to_dict(cfg.estimation),
            "n_patches": len(result.estimation),
            "attitude": result.imu_attitude,
        }
        if truth_changes_ns and result.recording_span_ns is not None:
            span = result.recording_span_ns
            alarms = np.asarray([c.t_ns for c in result.changes], dtype=np.int64)
            meta["score"] = score_changes(
                alarms,
                np.asarray(truth_changes_ns, dtype=np.int64),
                max_delay_s=cfg.estimation.max_delay_s,
                duration_s=(span[1] - span[0]) * 1e-9,
            ).to_dict()
            meta["truth_t_ns"] = [int(t) for t in truth_changes_ns]
        write_patch_table(out, result.estimation)
        write_changes(out, result.changes, meta)
        written += ["patches.parquet", "patches.csv", "changes.json"]
    if projection is not None:
        written += write_georeferenced_vectors(result, out, cfg, projection)
    return written


def write_georeferenced_vectors(
    result: PipelineResult, out: Path, cfg: PipelineConfig, projection: MapProjection
) -> list[str]:
    """``trajectory.gpkg`` (layers ``trajectory``: the driven path as one line, ``poses``: a point per pose) and
    ``patches.gpkg`` (layer ``patches``: one polygon per patch with the patch table's columns), in the CRS.
    Returns the paths written, relative to ``out``."""
    written: list[str] = []
    crs = projection.crs_name
    poses = projection.trajectory(result.trajectory)
    if poses is None:
        return written
    xyz = poses.world_from_body[:, :3, 3]
    t0 = int(poses.t_ns[0])
    x_axis = poses.world_from_body[:, :3, 0]
    heading = np.degrees(np.arctan2(x_axis[:, 0], x_axis[:, 1])) % 360.0  # grid azimuth, clockwise from north
    vectors = []
    if len(poses) >= 2:
        step = np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1)
        vectors.append(
            VectorLayer(
                "trajectory",
                "LineString Z",
                [wkb_linestring(xyz)],
                {
                    "start_ns": np.array([t0], np.int64),
                    "end_ns": np.array([int(poses.t_ns[-1])], np.int64),
                    "duration_s": np.array([(int(poses.t_ns[-1]) - t0) * 1e-9]),
                    "poses": np.array([len(poses)], np.int64),
                    "length_m": np.array([float(np.nansum(step)) / projection.scale_factor]),
                    "source": [result.trajectory_source],
                },
            )
        )
    pose_fields: dict[str, Any] = {"t_ns": poses.t_ns, "t_s": (poses.t_ns - t0) * 1e-9, "heading_deg": heading}
    quality = result.gnss_quality
    if quality is not None and np.array_equal(quality.pose_t_ns, poses.t_ns):
        pose_fields.update(_pose_fix_fields(quality))
    vectors.append(VectorLayer("poses", "Point Z", wkb_points(xyz), pose_fields))
    if quality is not None:
        fixes = _fixes_layer(quality, projection, t0)
        if fixes is not None:
            vectors.append(fixes)
    # the data's time as the layers' last_change: the same run gives the same bytes
    last_change_ns = int(poses.t_ns[-1])
    write_geopackage(out / "trajectory.gpkg", vectors, crs, last_change_ns=last_change_ns)
    written.append("trajectory.gpkg")
    table = result.estimation
    if len(table):
        patch = cfg.estimation.patch
        rings = footprint_polygons(
            poses,
            table.start_ns,
            table.end_ns,
            patch.footprint_length_m,
            patch.footprint_width_m,
            patch.footprint_offset_x_m,
        )
        centre = projection.points(table.center_m)
        # "id" clashes with the GeoPackage's feature id; x_m/y_m/z_m are the world frame's, said so beside the CRS's
        renamed = {"id": "patch_id", "x_m": "world_x_m", "y_m": "world_y_m", "z_m": "world_z_m"}
        fields: dict[str, Any] = {renamed.get(k, k): v for k, v in table.columns().items()}
        fields.update({"easting_m": centre[:, 0], "northing_m": centre[:, 1], "height_m": centre[:, 2]})
        fields["changed"] = np.isin(table.id, [c.patch_id for c in result.changes])
        write_geopackage(
            out / "patches.gpkg",
            [VectorLayer("patches", "Polygon", [wkb_polygon(r) for r in rings], fields)],
            crs,
            last_change_ns=last_change_ns,
        )
        written.append("patches.gpkg")
    return written


def _pose_fix_fields(q: GnssQuality) -> dict[str, Any]:
    """The ``poses`` layer's fix quality (docs/georeferencing.md): the latest fix at or before each pose (its type,
    claimed sigmas, what the fusion did with it, its age), the time since the last used fix and the outage flag."""
    k = q.pose_fix_index
    has = k >= 0
    kk = np.maximum(k, 0)
    n_fix = len(q.fix_t_ns)

    def pick(per_fix: npt.NDArray[Any]) -> npt.NDArray[np.float64]:
        return np.where(has, per_fix[kk], np.nan) if n_fix else np.full(k.shape, np.nan)

    return {
        "fix": np.asarray([*q.fix_type, ""], dtype=object)[np.where(has, k, n_fix)].tolist(),
        "fix_status": np.asarray([*q.fix_status, ""], dtype=object)[np.where(has, k, n_fix)].tolist(),
        "fix_sigma_h_m": pick(q.sigma_h_m),
        "fix_sigma_v_m": pick(q.sigma_v_m),
        "fix_age_s": np.where(has, (q.pose_t_ns - q.fix_t_ns[kk]) * 1e-9, np.nan) if n_fix else pick(q.sigma_h_m),
        "since_used_fix_s": q.pose_since_used_s,
        "outage": q.pose_outage,
    }


def _fixes_layer(q: GnssQuality, projection: MapProjection, t0_ns: int) -> VectorLayer | None:
    """Layer ``fixes``: every received fix with a position, where the receiver put it, with its type, sigmas,
    outcome and its residual against the fused trajectory (ENU m)."""
    ok = np.isfinite(q.fix_world_m).all(axis=1)
    if not ok.any():
        return None
    idx = np.flatnonzero(ok)
    xyz = projection.points(q.fix_world_m[idx])
    res = q.residual_enu_m[idx]
    return VectorLayer(
        "fixes",
        "Point Z",
        wkb_points(xyz),
        {
            "t_ns": q.fix_t_ns[idx],
            "t_s": (q.fix_t_ns[idx] - t0_ns) * 1e-9,
            "fix": np.asarray(q.fix_type, dtype=object)[idx].tolist(),
            "status": np.asarray(q.fix_status, dtype=object)[idx].tolist(),
            "sigma_h_m": q.sigma_h_m[idx],
            "sigma_v_m": q.sigma_v_m[idx],
            "latitude_deg": q.fix_lla[idx, 0],
            "longitude_deg": q.fix_lla[idx, 1],
            "altitude_m": q.fix_lla[idx, 2],
            "residual_east_m": res[:, 0],
            "residual_north_m": res[:, 1],
            "residual_up_m": res[:, 2],
            "residual_h_m": np.hypot(res[:, 0], res[:, 1]),
            "mahalanobis": q.mahalanobis[idx],
        },
    )
