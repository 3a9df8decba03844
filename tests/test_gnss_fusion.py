"""GNSS fused with the odometry (groundmap.odometry.gnss): the estimator on synthetic sequences with truth (issue
19's bars: rtk-fixed ATE <= 3 cm, single fixes ATE <= 1/3 of their noise, a 30 s outage bridged, jumps not
obeyed), the alignment, the configuration, and the pipeline: a recording with GNSS gets a georeference and its
fused trajectory; without GNSS (or with ``gnss.fuse: false``) the run is the odometry's."""

from __future__ import annotations

import dataclasses
import heapq
import math
from pathlib import Path

import numpy as np
import pytest

from groundmap.errors import ConfigError, InputError
from groundmap.eval.trajectory import relative_errors
from groundmap.geo import GeodeticPoint, utm_crs
from groundmap.geometry import Trajectory
from groundmap.odometry.gnss import EnuFrame, GnssConfig, GnssFusion, fit_alignment
from groundmap.odometry.gnss_quality import gnss_quality
from groundmap.odometry.synthetic_gnss import SyntheticGnssRun, field_path, synthetic_fixes, synthetic_run
from groundmap.pipeline_config import PipelineConfig
from groundmap.sim.gnss import GNSS_MODELS, gauss_markov
from groundmap.stage import RunWarning, Stage, WarningLog
from groundmap.types import FixType, GnssFix, Sensor

RATE_HZ = 7.5
#: Every fix into the filter (the default keeps fixes coarser than 0.1 m out of it after the alignment: a rigid
#: georeference, test_correlated_single_fixes_keep_the_odometrys_shape); the filter's own tests say so
FILTER_ALL = GnssConfig(filter_max_sigma_m=math.inf)


def _run(fix: FixType, duration_s: float = 120.0, seed: int = 0, **kw: object) -> SyntheticGnssRun:
    T = field_path(duration_s, 1.0, RATE_HZ)
    t = (np.arange(len(T)) * 1e9 / RATE_HZ).astype(np.int64) + 10**12
    return synthetic_run(T, t, fix=fix, seed=seed, **kw)  # type: ignore[arg-type]


def _fuse(run: SyntheticGnssRun, config: GnssConfig | None = None) -> tuple[GnssFusion, np.ndarray, WarningLog]:
    log = WarningLog()
    f = GnssFusion(config, vehicle_from_gnss=run.vehicle_from_gnss, warn=log.warn)
    poses, i = [], 0
    for k, t in enumerate(run.t_ns):
        while i < len(run.fixes) and run.fixes[i].t_ns <= t:
            f.add_fix(run.fixes[i])
            i += 1
        poses.append(f.update(int(t), run.odometry_world_from_vehicle[k]))
    f.finish()
    return f, np.stack(poses), log


def _errors(run: SyntheticGnssRun, f: GnssFusion, world_from_vehicle: np.ndarray) -> np.ndarray:
    """(N, 3) fused minus truth, both in the fusion's ENU frame (the truth moved there through geodetic)."""
    assert f.enu_from_world is not None and f.enu is not None
    est = np.einsum("ij,njk->nik", f.enu_from_world, world_from_vehicle)[:, :3, 3]
    geo = EnuFrame(run.origin).geodetic(run.truth_enu_from_vehicle[:, :3, 3])
    return est - f.enu.enu(geo[:, 0], geo[:, 1], geo[:, 2])


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def test_rtk_fixed_fusion_is_within_3_cm_of_the_truth_in_enu():
    run = _run(FixType.RTK_FIXED)
    f, poses, _ = _fuse(run)
    err = _errors(run, f, poses)
    assert f.aligned and f.align_distance_m < 5.0  # rtk: aligned after the first metres
    assert _rms(err) <= 0.03
    # the odometry alone drifts (0.5 % scale, 0.02 deg/m): the fixes are what bounds it
    A = f.alignment.enu_from_world  # type: ignore[union-attr]
    vo = np.einsum("ij,njk->nik", A, run.odometry_world_from_vehicle)
    assert _rms(_errors(run, f, np.einsum("ij,njk->nik", np.linalg.inv(A), vo))) > 5 * _rms(err)


@pytest.mark.parametrize("config", [FILTER_ALL, None], ids=["filtered", "rigid"])
def test_single_fixes_fused_with_odometry_reach_a_third_of_their_noise(config: GnssConfig | None):
    # filtered: every fix into the filter; rigid (the default for 2 m fixes): the odometry placed by the fit of all
    run = _run(FixType.SINGLE)
    f, poses, _ = _fuse(run, config)
    err = _errors(run, f, poses)
    assert f.aligned
    assert _rms(err[:, :2]) <= 2.0 / 3  # horizontal, the fixes' 2 m per axis
    assert _rms(err) <= 2.0 / 3 * 1.5  # with the vertical (4 m sigma)


def test_a_30_s_outage_is_bridged_without_a_jump_at_its_end():
    run = _run(FixType.SINGLE, duration_s=180.0, outages_s=[(100.0, 130.0)])
    f, poses, _ = _fuse(run, FILTER_ALL)
    err = _errors(run, f, poses)
    A = f.alignment.enu_from_world  # type: ignore[union-attr]
    t_s = (run.t_ns - run.t_ns[0]) * 1e-9
    est = np.einsum("ij,njk->nik", A, poses)[:, :3, 3]
    vo = np.einsum("ij,njk->nik", A, run.odometry_world_from_vehicle)[:, :3, 3]
    correction = np.linalg.norm(np.diff(est, axis=0) - np.diff(vo, axis=0), axis=1)  # beyond the odometry's step
    during = (t_s[1:] >= 100.0) & (t_s[1:] < 130.0)
    after = (t_s[1:] >= 130.0) & (t_s[1:] < 132.0)
    # no fix: the odometry's steps alone, turned by the filter's heading (a fraction of a degree from A's)
    assert correction[during].max() < 1e-3
    assert correction[after].max() < 2.0  # no jump larger than the fixes' noise when they return
    assert np.linalg.norm(err[t_s < 130.0][-1, :2]) < 2.0  # and the bridged position was still within it


def _correlated_single(run: SyntheticGnssRun, seed: int = 5) -> tuple[list[GnssFix], np.ndarray]:
    """The run's (rtk-fixed, near-exact) fixes with the simulator's single-fix receiver error added instead: per
    ENU axis a Gauss-Markov offset (1.35 m horizontal, 2.7 m vertical, tau 120 s) plus white noise
    (groundmap.sim.gnss.GNSS_MODELS), the model's total variance claimed as the covariance; and the (N, 3) errors."""
    m = GNSS_MODELS[FixType.SINGLE]
    rng = np.random.default_rng(seed)
    n = len(run.fixes)
    dt = (run.fixes[1].t_ns - run.fixes[0].t_ns) * 1e-9
    err = np.stack([gauss_markov(n, dt, s, m.tau_s, rng) for s in (m.gm_h_m, m.gm_h_m, m.gm_v_m)], axis=1)
    err += rng.normal(0.0, 1.0, (n, 3)) * [m.white_h_m, m.white_h_m, m.white_v_m]
    frame = EnuFrame(run.origin)
    cov = np.diag([m.sigma_h_m**2, m.sigma_h_m**2, m.sigma_v_m**2])
    out = []
    for fx, e in zip(run.fixes, err, strict=True):
        lla = frame.geodetic(frame.enu(fx.latitude_deg, fx.longitude_deg, fx.altitude_m) + e)
        out.append(
            dataclasses.replace(
                fx,
                latitude_deg=lla[0],
                longitude_deg=lla[1],
                altitude_m=lla[2],
                covariance_enu_m2=cov,
                fix=FixType.SINGLE,
            )
        )
    return out, err


def test_correlated_single_fixes_keep_the_odometrys_shape():
    # a good odometry (0.03 % scale, like the simulated tour's stereo) and a cheap receiver's 2 m class fixes at
    # 10 Hz whose error wanders over minutes, with a 30 s outage: fused fix by fix, every fix pulled the poses and
    # the trajectory's 2-10 m relative error was ~100x the odometry's (5.8 % against 0.027 % on the tour)
    T = field_path(90.0, 1.0, RATE_HZ)
    t = (np.arange(len(T)) * 1e9 / RATE_HZ).astype(np.int64) + 10**12
    run = synthetic_run(
        T,
        t,
        fix=FixType.RTK_FIXED,
        gnss_rate_hz=10.0,
        seed=2,
        vo_scale_error=0.0003,
        vo_noise_frac=0.0005,
        vo_yaw_drift_deg_per_m=0.0,
        vo_yaw_noise_deg=0.002,
        outages_s=[(40.0, 70.0)],
    )
    fixes, fix_err = _correlated_single(run)
    run = dataclasses.replace(run, fixes=fixes)
    f, poses, _ = _fuse(run)
    truth = Trajectory(run.t_ns, run.truth_enu_from_vehicle)
    vo = relative_errors(truth, Trajectory(run.t_ns, run.odometry_world_from_vehicle))
    fused = relative_errors(truth, Trajectory(run.t_ns, poses))
    assert fused.translation_pct <= 1.5 * vo.translation_pct + 0.005
    assert fused.rotation_deg_per_m <= 1.5 * vo.rotation_deg_per_m + 0.001
    # still on the Earth: the georeferenced track no further off than the fixes themselves
    err = _errors(run, f, poses)
    assert _rms(err[:, :2]) <= _rms(fix_err[:, :2])
    assert f.summary()["georeference"].startswith("rigid") and f.counts.for_georeference > 0
    # and the outage bridged without a jump when the fixes return
    q = gnss_quality(f, Trajectory(run.t_ns, poses))
    (o,) = [o for o in q.outages if o.duration_s > 10.0]
    assert o.jump_m is not None and o.jump_m < 0.01


def test_a_jumping_fix_is_rejected_counted_and_not_obeyed():
    run = _run(FixType.RTK_FIXED, jumps=[(60.0, 2.0, 5.0)])
    f, poses, log = _fuse(run)
    err = _errors(run, f, poses)
    assert np.linalg.norm(err, axis=1).max() < 0.1  # a 5 m jump moved the estimate by less than 10 cm
    assert f.counts.rejected == 10  # 2 s at 5 Hz
    (record,) = [r for r in log.records() if r.code == "gnss.fix_rejected"]
    assert record.count == 10 and record.counted == "GNSS fixes"
    assert f.summary()["fixes"]["rejected"] == 10


def test_fixes_rejected_for_reset_after_s_restart_the_filter():
    # the receiver moved 5 m for good (the odometry is what is wrong when every fix disagrees for 10 s)
    run = _run(FixType.RTK_FIXED, duration_s=60.0, jumps=[(20.0, 100.0, 5.0)])
    f, poses, log = _fuse(run)
    assert f.counts.resets == 1
    assert [r.code for r in log.records()].count("gnss.filter_reset") == 1
    est = np.einsum("ij,njk->nik", f.alignment.enu_from_world, poses)[:, :3, 3]  # type: ignore[union-attr]
    err = _errors(run, f, poses)
    assert abs(err[-1, 0] - 5.0) < 0.1 and np.isfinite(est).all()  # it follows the fixes again


def test_fixes_below_min_fix_or_with_a_bad_covariance_are_not_used():
    run = _run(FixType.RTK_FIXED, duration_s=20.0)
    bad = dataclasses.replace(run.fixes[40], covariance_enu_m2=np.full((3, 3), np.nan))
    none = dataclasses.replace(run.fixes[41], fix=FixType.NONE)
    fixes = [*run.fixes[:40], bad, none, *run.fixes[42:]]
    f, _, log = _fuse(dataclasses.replace(run, fixes=fixes), GnssConfig(min_fix=FixType.RTK_FLOAT))
    assert f.counts.bad_covariance == 1 and f.counts.below_min_fix == 1
    assert any(r.code == "gnss.bad_fix" and r.count == 1 for r in log.records())
    float_only = [dataclasses.replace(x, fix=FixType.DGPS) for x in run.fixes]
    g, poses, log = _fuse(dataclasses.replace(run, fixes=float_only), GnssConfig(min_fix=FixType.RTK_FLOAT))
    assert not g.aligned and g.georeference() is None
    assert np.allclose(poses, run.odometry_world_from_vehicle)  # no usable fix: the odometry's poses
    assert [r.code for r in log.records()] == ["gnss.not_aligned"]


def test_the_alignment_recovers_yaw_and_translation_with_its_sigma():
    rng = np.random.default_rng(3)
    world = np.c_[np.linspace(0, 10, 50), rng.normal(0, 0.3, 50), np.zeros(50)]
    a = np.radians(-120.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    sigma = 0.5
    enu = world @ R.T + (10.0, -4.0, 2.0) + rng.normal(0, sigma, (50, 3))
    fit = fit_alignment(world, enu, np.tile(np.eye(3) * sigma**2, (50, 1, 1)))
    assert fit is not None
    spread = np.sum((world[:, :2] - world[:, :2].mean(axis=0)) ** 2)
    assert fit.yaw_sigma_deg == pytest.approx(np.degrees(sigma / np.sqrt(spread)), rel=0.05)
    yaw = np.degrees(np.arctan2(fit.enu_from_world[1, 0], fit.enu_from_world[0, 0]))
    assert abs(yaw - -120.0) < 4 * fit.yaw_sigma_deg
    assert np.allclose(fit.enu_from_world[:3, 3], (10.0, -4.0, 2.0), atol=4 * sigma / np.sqrt(50) + 0.1)
    assert fit_alignment(world[:2], enu[:2], np.tile(np.eye(3), (2, 1, 1))) is None


def test_enu_round_trip_and_utm_zone():
    frame = EnuFrame(GeodeticPoint(52.52, 13.405, 40.0))
    p = np.array([[10.0, -20.0, 1.5], [0.0, 0.0, 0.0]])
    assert np.allclose(frame.enu(*frame.geodetic(p).T), p, atol=1e-6)
    assert np.allclose(frame.enu(52.52, 13.405, 40.0), 0.0, atol=1e-9)
    assert utm_crs(52.52, 13.405) == "EPSG:32633"
    assert utm_crs(-33.9, 18.4) == "EPSG:32734"
    # a fix read as numpy scalars gives the same frame (their repr is not a PROJ number)
    numpy_origin = EnuFrame(GeodeticPoint(np.float64(52.52), np.float64(13.405), np.float64(40.0)))  # type: ignore[arg-type]
    assert np.allclose(numpy_origin.enu(*frame.geodetic(p).T), p, atol=1e-6)


def test_the_gnss_section_is_checked_and_documented():
    cfg = PipelineConfig.from_dict({"gnss": {"min_fix": "rtk-fixed", "gate_chi2": 30.0}, "map": {"crs": "EPSG:25833"}})
    assert cfg.gnss.min_fix is FixType.RTK_FIXED and cfg.gnss.gate_chi2 == 30.0 and cfg.map.crs == "EPSG:25833"
    with pytest.raises((ConfigError, InputError), match="gate_chi2 must be > 0"):
        PipelineConfig.from_dict({"gnss": {"gate_chi2": 0}})
    with pytest.raises((ConfigError, InputError), match="min_fix"):
        PipelineConfig.from_dict({"gnss": {"min_fix": "none"}})
    doc = (Path(__file__).parents[1] / "docs" / "configuration.md").read_text()
    assert "### `gnss`" in doc and "align_max_yaw_sigma_deg" in doc


def test_gnss_is_planned_only_when_the_recording_has_it(rig):
    from groundmap.plan import plan_stages

    without = plan_stages({Sensor.STEREO, Sensor.IMU}, rig, PipelineConfig())
    assert Stage.GNSS not in without and len(without) == len(Stage) - 1
    with_gnss = plan_stages({Sensor.STEREO, Sensor.GNSS}, rig, PipelineConfig())[Stage.GNSS]
    assert with_gnss.used and "antenna is taken at the vehicle origin" in with_gnss.reason  # rig without gnss
    off = plan_stages({Sensor.STEREO, Sensor.GNSS}, rig, PipelineConfig.from_dict({"gnss": {"fuse": False}}))
    assert not off[Stage.GNSS].used and off[Stage.GNSS].reason == "gnss.fuse is false"
    no_stereo = plan_stages({Sensor.ODOMETRY, Sensor.GNSS}, rig, PipelineConfig())[Stage.GNSS]
    assert not no_stereo.used and "no stereo" in no_stereo.reason


# ---------------------------------------------------------------------------------------------------- pipeline
def _pipeline_run(recording: Path, fixes: list[GnssFix], config: PipelineConfig, lever: np.ndarray | None):
    from groundmap.io import open_recording
    from groundmap.pipeline import Pipeline
    from groundmap.rig import GnssMount

    rec = open_recording(recording)
    assert rec.rig is not None
    rig = dataclasses.replace(rec.rig, gnss=GnssMount(lever)) if lever is not None else rec.rig
    sensors = rec.sensors | ({Sensor.GNSS} if fixes else set())
    p = Pipeline(rig, config, sensors=sensors, visnir_wavelengths_nm=rec.visnir_wavelengths_nm())
    for m in heapq.merge(rec.messages(), fixes, key=lambda m: m.t_ns):
        p.feed(m)
    return p.finish()


def test_a_recording_with_gnss_gets_a_georeference_and_its_fused_trajectory(sim_recording):
    from groundmap.io.tum import read_tum

    truth = read_tum(sim_recording / "truth" / "poses.tum")
    origin = GeodeticPoint(48.1, 11.6, 520.0)  # Munich: UTM 32N
    a = np.radians(-70.0)
    enu_from_sim = np.eye(4)
    enu_from_sim[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    lever = np.eye(4)
    lever[:3, 3] = (-0.1, 0.05, 0.6)
    truth_enu = enu_from_sim @ truth.world_from_body
    fixes = synthetic_fixes(truth.t_ns, truth_enu, origin, fix=FixType.RTK_FIXED, rate_hz=10.0, vehicle_from_gnss=lever)
    config = PipelineConfig.from_dict({"gnss": {"align_min_distance_m": 0.5}, "run": {"figures": False}})
    fused = _pipeline_run(sim_recording, fixes, config, lever)
    geo = fused.georeference
    assert geo is not None and geo.crs == "EPSG:32632"
    assert geo.enu_origin.latitude_deg == pytest.approx(48.1, abs=1e-5)  # the first fix (2 cm off the origin)
    assert fused.trajectory is not None and fused.trajectory_source == "stereo visual odometry fused with GNSS"
    assert fused.gnss is not None and fused.gnss["alignment"] is not None and fused.gnss["fixes"]["rejected"] == 0
    assert [s.name for s in fused.stages][-1] is Stage.GNSS and fused.stages[-1].count == len(fixes)
    # the georeferenced trajectory against the truth in the same ENU frame
    est = np.einsum("ij,njk->nik", geo.enu_from_world, fused.trajectory.world_from_body)[:, :3, 3]
    idx = np.searchsorted(truth.t_ns, fused.trajectory.t_ns)
    g = EnuFrame(origin).geodetic(truth_enu[idx, :3, 3])
    err = est - EnuFrame(geo.enu_origin).enu(g[:, 0], g[:, 1], g[:, 2])
    assert _rms(err) < 0.03

    # gnss.fuse false with the same fixes: exactly the run without GNSS
    off = _pipeline_run(sim_recording, fixes, config.updated({"gnss": {"fuse": False}}, "test"), lever)
    plain = _pipeline_run(sim_recording, [], config, None)
    assert off.georeference is None and plain.georeference is None and plain.gnss is None
    assert Stage.GNSS not in [s.name for s in plain.stages]
    assert off.trajectory is not None and plain.trajectory is not None
    assert np.array_equal(off.trajectory.world_from_body, plain.trajectory.world_from_body)
    assert np.array_equal(off.map_points_m, plain.map_points_m)
    assert not any(isinstance(w, RunWarning) for w in plain.warnings)

    # every fix counted as coarse (above filter_max_sigma_m): the odometry's own poses, placed by the rigid fit
    rigid = _pipeline_run(sim_recording, fixes, config.updated({"gnss": {"filter_max_sigma_m": 0.01}}, "test"), lever)
    assert rigid.trajectory is not None and rigid.georeference is not None and rigid.gnss is not None
    assert rigid.gnss["georeference"].startswith("rigid") and rigid.gnss["fixes"]["used"] == 0
    assert np.allclose(rigid.trajectory.world_from_body, plain.trajectory.world_from_body, atol=1e-9)
    assert rigid.trajectory_source.endswith("rigid fit to the GNSS fixes")
    est = np.einsum("ij,njk->nik", rigid.georeference.enu_from_world, rigid.trajectory.world_from_body)[:, :3, 3]
    err = est - EnuFrame(rigid.georeference.enu_origin).enu(g[:, 0], g[:, 1], g[:, 2])
    assert _rms(err) < 0.05  # the odometry's shape over 2 s, placed by 2 cm fixes
