"""``simulate()``: render a whole recording (stereo, thermal, VIS-NIR, IMU) with its ground truth."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from groundmap.atomic import atomic_write_text
from groundmap.errors import InputError, RecordingError
from groundmap.io.folder import FolderWriter
from groundmap.mapping.grid import MapGeometry
from groundmap.native import DEFAULT_THREADS
from groundmap.rig import Rig
from groundmap.sim import truth as truthmod
from groundmap.sim.render import Renderer, pixel_rays
from groundmap.sim.rigs import (
    CLOCK_OFFSETS_NS,
    RATES_HZ,
    STAMP_JITTER_NS,
    Profile,
    get_profile,
    make_rig,
)
from groundmap.sim.scenario import (
    CHASSIS_LENGTH_M,
    CHASSIS_WIDTH_M,
    TARGET_RMS_VERTICAL_ACCEL_MPS2,
    Material,
    Scenario,
    get_scenario,
)
from groundmap.sim.terrain import Terrain, build_terrain
from groundmap.sim.vehicle import Motion, imu_measurements, simulate_motion
from groundmap.types import FloatArray

#: True time of the run start (2025-06-15T15:06:40Z), ns since the Unix epoch.
T0_NS = 1_750_000_000_000_000_000
#: Phase of each sensor's first sample after the run start, s.
PHASE_S = {"stereo": 0.013, "thermal": 0.021, "visnir": 0.0031, "imu": 0.0007}

ProgressFn = Callable[[str, int, int], None]


def sample_times(sensor: str, duration_s: float, rates_hz: dict[str, float] | None = None) -> FloatArray:
    """True capture times (s from the run start) of a sensor at its rate (default: the rover's) over
    [0, duration_s]."""
    rate = (rates_hz or RATES_HZ)[sensor]
    n = int(np.floor((duration_s - PHASE_S[sensor]) * rate)) + 1
    return PHASE_S[sensor] + np.arange(max(n, 0)) / rate


def sensor_stamps(sensor: str, t_s: FloatArray, rng: np.random.Generator) -> npt.NDArray[np.int64]:
    """Stamps on the sensor's own clock: t_true - clock offset + jitter (sub-ms, clipped at 3 sigma)."""
    sigma = STAMP_JITTER_NS[sensor]
    jitter = np.clip(rng.normal(0.0, sigma, t_s.size), -3 * sigma, 3 * sigma)
    return (T0_NS + np.rint(t_s * 1e9) + np.rint(jitter)).astype(np.int64) - CLOCK_OFFSETS_NS[sensor]


def terrain_bounds(
    scenario: Scenario, duration_s: float, left_ray_fn: Callable[[FloatArray], FloatArray]
) -> tuple[float, float, float, float]:
    """Bounding box of everything the cameras can see over the run (flat-ground frustum footprint + margin)."""
    t = np.arange(-0.5, duration_s + 0.75, 0.25)
    x, y, yaw = scenario.path(scenario.speed_mps * t, duration_s + 0.5)
    pts = left_ray_fn(yaw)  # (T, K, 2) offsets in world for each pose (rotation applied)
    X = x[:, None] + pts[..., 0]
    Y = y[:, None] + pts[..., 1]
    m = 0.6
    x0, x1 = float(min(X.min(), x.min() - 1.0)) - m, float(max(X.max(), x.max() + 1.0)) + m
    y0, y1 = float(min(Y.min(), y.min() - 1.0)) - m, float(max(Y.max(), y.max() + 1.0)) + m
    if scenario.terrain_margin_m is not None:
        # the path up to 45 m past the run's end, +- the margin: the view beyond is closed by buildings
        s = np.arange(-5.0, scenario.speed_mps * (duration_s + 0.5) + 45.0, 0.5)
        px, py, _ = scenario.path(s, duration_s + 0.5 + 45.0 / scenario.speed_mps)
        mm = scenario.terrain_margin_m
        x0, x1 = max(x0, float(px.min()) - mm), min(x1, float(px.max()) + mm)
        y0, y1 = max(y0, float(py.min()) - mm), min(y1, float(py.max()) + mm)
    return x0, y0, x1, y1


def build_world(
    scen: Scenario, dur: float, cell_m: float, seed: int, rig: Rig, profile: Profile | None = None
) -> tuple[Terrain, Motion]:
    """The terrain (covering the ground the left camera sees during the run, up to the profile's view range
    and lateral half width) and the vehicle's motion."""
    prof = profile if profile is not None else get_profile("demo")
    if rig.stereo is None or rig.imu is None:
        raise InputError("simulated rig needs a stereo pair and an IMU")
    rays = pixel_rays(rig.stereo.left)
    h, w = rig.stereo.left.height_px, rig.stereo.left.width_px
    border = np.concatenate(
        [np.arange(0, w * h, w), np.arange(w - 1, w * h, w), np.arange(0, w, 8), np.arange(w * (h - 1), w * h, 8)]
    )
    rb = rays[border] @ rig.vehicle_from_left[:3, :3].T  # vehicle frame
    cam = rig.vehicle_from_left[:3, 3]
    tt = np.where(rb[:, 2] < -1e-3, -cam[2] / np.minimum(rb[:, 2], -1e-3), 1e9)
    hv = np.hypot(rb[:, 0], rb[:, 1])
    tt = np.minimum(tt, prof.view_range_m / np.maximum(hv, 1e-6))
    ground_v = cam[:2] + tt[:, None] * rb[:, :2]
    if prof.terrain_half_width_m is not None:
        ground_v[:, 1] = np.clip(ground_v[:, 1], -prof.terrain_half_width_m, prof.terrain_half_width_m)

    def offsets(yaw: FloatArray) -> FloatArray:
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        return np.stack(
            [c * ground_v[None, :, 0] - s * ground_v[None, :, 1], s * ground_v[None, :, 0] + c * ground_v[None, :, 1]],
            axis=-1,
        )

    terrain = build_terrain(scen, terrain_bounds(scen, dur, offsets), seed, cell_m)
    motion = simulate_motion(terrain, dur, rig.imu.vehicle_from_imu, wheelbase_m=prof.wheelbase_m, track_m=prof.track_m)
    return terrain, motion


def simulate(
    out: str | Path,
    scenario: str = "grass-to-paved",
    duration_s: float | None = None,
    profile: str = "demo",
    seed: int = 0,
    *,
    overwrite: bool = False,
    n_threads: int = DEFAULT_THREADS,
    progress: ProgressFn | None = None,
    disparity_every: int | None = None,
) -> Path:
    """Simulate a run and write it as a recording folder with ``truth/`` (layout: docs/simulator.md).

    Returns the recording path. Raises InputError for unknown scenario/profile or a non-positive duration.
    """
    scen = get_scenario(scenario)
    prof = get_profile(profile)
    if disparity_every is not None:
        # Truth disparity costs a third of the stereo rendering and most of the disk: a documented subset
        # is enough for runs that are not scoring the matcher (the demo).
        if int(disparity_every) < 1:
            raise InputError(f"disparity_every must be >= 1, got {disparity_every}")
        prof = dataclasses.replace(prof, disparity_every=int(disparity_every))
    dur = float(scen.default_duration_s if duration_s is None else duration_s)
    if not (dur > 0 and np.isfinite(dur)):
        raise InputError(f"duration_s must be a positive number of seconds, got {duration_s}")
    if Path(out).exists() and not overwrite:
        raise RecordingError("output already exists (choose another path or pass overwrite)", out)
    rig = make_rig(prof)
    ss = np.random.SeedSequence([int(seed), 0x51A])
    rngs = {
        k: np.random.default_rng(s)
        for k, s in zip(("stereo", "thermal", "visnir", "imu", "stamps"), ss.spawn(5), strict=True)
    }
    report = progress or (lambda stage, i, n: None)

    report("terrain", 0, 1)
    terrain, motion = build_world(scen, dur, prof.terrain_cell_m, seed, rig, prof)
    report("terrain", 1, 1)
    renderer = Renderer(terrain, rig, prof, n_threads=n_threads)

    # PNG: run-length deflate and one fixed row filter (camera noise defeats LZ77 matching and the per-row
    # filter search anyway): ~40 % less encoding time than the defaults, lossless, same size.
    writer = FolderWriter(
        out,
        rig,
        nominal_rates_hz=prof.stream_rates_hz,
        overwrite=overwrite,
        png_params=(
            cv2.IMWRITE_PNG_STRATEGY,
            cv2.IMWRITE_PNG_STRATEGY_RLE,
            cv2.IMWRITE_PNG_FILTER,
            cv2.IMWRITE_PNG_FILTER_AVG,
        ),
    )
    # One background thread encodes and writes (PNG encoding releases the GIL): files and index rows stay in
    # submission order, and rendering of the next frame overlaps with writing of the last. Another computes the
    # truth rasters meanwhile (they depend on the terrain only), filling the gaps the render loop leaves.
    pool = ThreadPoolExecutor(max_workers=1)
    truth_pool = ThreadPoolExecutor(max_workers=1)
    geo = truthmod.truth_geometry(terrain, prof.truth_cell_m)
    rasters = truth_pool.submit(truthmod.rasters, terrain, geo, 1)
    try:
        _write_streams(writer, renderer, motion, dur, rngs, report, pool)
        pool.shutdown(wait=True)
        _write_truth(writer, terrain, motion, dur, rig, scen, prof.name, seed, renderer, geo, rasters.result(), report)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        writer.abort()
        raise
    finally:
        truth_pool.shutdown(wait=True, cancel_futures=True)
    return writer.close()


def _write_streams(
    writer: FolderWriter,
    renderer: Renderer,
    motion: Motion,
    dur: float,
    rngs: dict[str, np.random.Generator],
    report: ProgressFn,
    pool: ThreadPoolExecutor,
) -> None:
    """Render and write every stream. The stereo pairs are rendered here; thermal frames and VIS-NIR lines in a
    second thread meanwhile, and each pair's image noise is drawn a frame ahead in a third (numpy draws without
    the GIL), so the serial Python parts of one overlap the native casts of the other. Every stream draws from
    its own generator in a fixed order, and the writer keeps each stream's files in submission order: the
    recording does not depend on the timing."""
    rig = renderer.rig
    prof = renderer.profile
    v_from_left = rig.vehicle_from_left
    rates = prof.rates_hz
    t_st = sample_times("stereo", dur, rates)
    st_stamps = sensor_stamps("stereo", t_st, rngs["stamps"])
    # absent sensors draw their stamps all the same: the other streams' stamps do not depend on the profile
    t_th = sample_times("thermal", dur, rates)
    th_stamps = sensor_stamps("thermal", t_th, rngs["stamps"])
    t_vn = sample_times("visnir", dur, rates)
    vn_stamps = sensor_stamps("visnir", t_vn, rngs["stamps"])
    if rig.thermal is None:
        t_th = t_th[:0]
    if rig.visnir is None:
        t_vn = t_vn[:0]
    t_imu = sample_times("imu", dur, rates)
    imu_stamps = sensor_stamps("imu", t_imu, rngs["stamps"])
    total = t_st.size + t_th.size // 4 + t_vn.size // 128 + 1
    progress = {"done": 0}
    lock = threading.Lock()

    def step() -> None:
        with lock:
            progress["done"] += 1
            report("render", progress["done"], total)

    def submitter() -> tuple[Callable[..., None], list[Future[None]]]:
        pending: list[Future[None]] = []

        def submit(fn: Callable[..., None], *args: Any) -> None:
            pending.append(pool.submit(fn, *args))
            while len(pending) > 4:  # bounded queue; re-raises a writer error here
                pending.pop(0).result()

        return submit, pending

    def thermal_and_visnir() -> None:
        submit, pending = submitter()
        poses = motion.interpolate(t_th) @ v_from_left
        for k in range(t_th.size):
            submit(writer.add_thermal, int(th_stamps[k]), renderer.render_thermal(poses[k], rngs["thermal"]))
            if k % 4 == 3:
                step()
        if rig.visnir is None:
            return
        wl = rig.visnir.wavelengths_nm
        for b in range(0, t_vn.size, 128):
            sl = slice(b, min(b + 128, t_vn.size))
            lines = renderer.render_visnir(motion.interpolate(t_vn[sl]) @ v_from_left, rngs["visnir"])
            for i, line in enumerate(lines):
                submit(writer.add_visnir, int(vn_stamps[b + i]), line, wl)
            step()
        for fut in pending:
            fut.result()

    aux = ThreadPoolExecutor(max_workers=2)
    try:
        side = aux.submit(thermal_and_visnir)
        submit, pending = submitter()
        disp_dir = writer.truth_dir / "disparity"
        disp_dir.mkdir(exist_ok=True)
        disp_rows = ["stamp_ns,t_ns"]
        poses = motion.interpolate(t_st) @ v_from_left
        noise = aux.submit(renderer.stereo_noise, rngs["stereo"]) if t_st.size else None
        for k in range(t_st.size):
            assert noise is not None
            pair_noise = noise.result()
            noise = aux.submit(renderer.stereo_noise, rngs["stereo"]) if k + 1 < t_st.size else None
            left, right = renderer.render_stereo(poses[k], rngs["stereo"], pair_noise)
            submit(writer.add_stereo, int(st_stamps[k]), left, right)
            if k % prof.disparity_every == 0:
                submit(truthmod.save_npy, disp_dir / f"{int(st_stamps[k])}.npy", renderer.render_disparity(poses[k]))
                disp_rows.append(f"{int(st_stamps[k])},{T0_NS + round(t_st[k] * 1e9)}")
            step()
        atomic_write_text(disp_dir / "index.csv", "\n".join(disp_rows) + "\n")
        gyro, accel, quat = imu_measurements(motion, t_imu, rngs["imu"], prof.accel_noise_mps2, prof.gyro_noise_radps)
        side.result()
        for fut in pending:
            fut.result()
    finally:
        aux.shutdown(wait=True, cancel_futures=True)
    for k in range(t_imu.size):
        writer.add_imu(int(imu_stamps[k]), gyro[k], accel[k], quat[k])
    report("render", total, total)


def _write_truth(
    writer: FolderWriter,
    terrain: Terrain,
    motion: Motion,
    dur: float,
    rig: Any,
    scen: Scenario,
    profile: str,
    seed: int,
    renderer: Renderer,
    geo: MapGeometry,
    rasters: dict[str, npt.NDArray[Any]],
    report: ProgressFn,
) -> None:
    truth = writer.truth_dir
    report("truth", 0, 1)
    t_pose = np.arange(0.0, dur + 1e-9, 1.0 / 128.0)
    t_pose_ns = T0_NS + np.rint(t_pose * 1e9).astype(np.int64)
    truthmod.write_poses(truth, t_pose_ns, motion.interpolate(t_pose))
    rig.save(truth / "rig.yaml")
    for name, arr in rasters.items():
        truthmod.save_npy(truth / f"{name}.npy", arr)
    changes = truthmod.change_points(terrain, motion, T0_NS, dur)
    atomic_write_text(
        truth / "changes.csv",
        "t_ns,x_m,y_m,from_material,to_material\n"
        + "".join(f"{t},{x:.4f},{y:.4f},{a},{b}\n" for t, x, y, a, b in changes),
    )
    t_imu = sample_times("imu", dur, get_profile(profile).rates_hz)
    az = motion.vertical_accel_at(t_imu)
    ground = np.interp(t_imu, motion.t_s, motion.ground.astype(np.float64)).round().astype(int)
    atomic_write_text(
        truth / "imu_dynamic.csv",
        "t_ns,vertical_dynamic_accel_mps2,ground_material\n"
        + "".join(f"{T0_NS + round(t * 1e9)},{a:.6f},{g}\n" for t, a, g in zip(t_imu, az, ground, strict=True)),
    )
    rms = truthmod.vibration_rms(motion, t_imu)
    meta = {
        "expected_rms_vertical_accel_mps2": rms,
        "rasters": {
            "material": "uint8 labels (materials above)",
            "elevation_m": "float32 top-surface height, m",
            "temperature_degc": "float32 surface temperature, degC",
            "ndvi": "float32 NDVI(670, 800 nm)",
        },
        "scenario": {
            "name": scen.name,
            "description": scen.description,
            "profile": profile,
            "seed": int(seed),
            "duration_s": dur,
            "speed_mps": scen.speed_mps,
            "t0_ns": T0_NS,
            "chassis_m": {"length": CHASSIS_LENGTH_M, "width": CHASSIS_WIDTH_M},
            "obstacles": [
                {
                    "kind": o.kind,
                    "material": o.material.name.lower(),
                    "temperature_degc": o.temperature_degc,
                    **(
                        {"p0": list(o.p0), "p1": list(o.p1), "radius_m": o.radius_m}
                        if o.kind == "cylinder"
                        else {"centre": list(o.centre), "half_m": list(o.half_m), "yaw_rad": o.yaw_rad}
                    ),
                }
                for o in scen.obstacles
            ],
            "manholes": [{"x_m": x, "y_m": y, "radius_m": r} for x, y, r in scen.manholes],
            "vibration_gain": {Material(m).name.lower(): g for m, g in motion.gains.items()},
            "disparity": "truth/disparity/<stereo stamp_ns>.npy, every "
            f"{renderer.profile.disparity_every} stereo frame(s); index.csv maps stamps to t_ns",
            "target_rms_vertical_accel_mps2": {m.name.lower(): v for m, v in TARGET_RMS_VERTICAL_ACCEL_MPS2.items()},
        },
    }
    truthmod.write_map_yaml(truth, geo, meta)
    report("truth", 1, 1)
