"""The car's street scenario (issue 18): its path, its buildings in the images, and the camera effects."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from groundmap.sim import simulate
from groundmap.sim.camera import IDEAL, CameraEffects, exposure_schedule, gamma_tables
from groundmap.sim.render import AMBIENT, SUN_DIRECTION, Renderer
from groundmap.sim.rigs import get_profile, make_rig
from groundmap.sim.scenario import STREET_CAMERA, Material, get_scenario, path_distance
from groundmap.sim.simulate import build_world
from groundmap.sim.terrain import obstacle_id


def test_street_path_is_over_250_m_with_turns_both_ways() -> None:
    scen = get_scenario("street")
    assert scen.speed_mps == 8.0 and scen.default_duration_s * scen.speed_mps >= 250.0
    s = np.arange(0.0, scen.default_duration_s * scen.speed_mps, 0.25)
    x, y, yaw = scen.path(s, scen.default_duration_s)
    assert np.sum(np.hypot(np.diff(x), np.diff(y))) >= 250.0
    curvature = np.diff(np.unwrap(yaw)) / 0.25  # 1/m, + left
    assert np.degrees(np.sum(curvature[curvature > 0]) * 0.25) > 170.0  # two left 90s (+ the S-bend's)
    assert np.degrees(np.sum(curvature[curvature < 0]) * 0.25) < -170.0  # two right 90s
    assert np.max(np.abs(curvature)) == pytest.approx(1 / 15.0, rel=1e-3)
    # the road follows the path; every building keeps off it
    assert np.all(scen.ground_material(x, y) == Material.PAVED)
    kinds = {o.material for o in scen.obstacles}
    assert {Material.FACADE, Material.CAR, Material.POLE} <= kinds
    facades = [o for o in scen.obstacles if o.material == Material.FACADE]
    assert len(facades) >= 15 and all(o.facade for o in facades)
    for o in facades:
        c, sn = np.cos(o.yaw_rad), np.sin(o.yaw_rad)
        hx, hy = o.half_m[0], o.half_m[1]
        corners = np.array(
            [[o.centre[0] + c * u - sn * v, o.centre[1] + sn * u + c * v] for u in (-hx, hx) for v in (-hy, hy)]
        )
        d = path_distance(scen.segments, corners[:, 0], corners[:, 1], extend_m=200.0)
        assert d.min() > 3.5 + 2.9  # the facade is 4-10 m back from the kerb (corners of turned boxes: a bit less)


@pytest.fixture(scope="module")
def coarse_street() -> tuple[Renderer, object]:
    """The street's world on 10 cm cells (fast), with the car's rig."""
    prof = get_profile("car")
    rig = make_rig(prof)
    terrain, motion = build_world(get_scenario("street"), 3.0, 0.10, 1, rig, prof)
    return Renderer(terrain, rig, prof, n_threads=2), motion


def test_buildings_poles_and_parked_cars_are_seen_by_the_car(coarse_street) -> None:  # type: ignore[no-untyped-def]
    renderer, motion = coarse_street
    pose = motion.interpolate([1.5])[0] @ renderer.rig.vehicle_from_left
    _, _, ids, label, _ = renderer.terrain.scene.render(pose, renderer.rays_left, renderer.max_range_m, 2)
    share = {m: float(np.mean(label == m)) for m in (Material.FACADE, Material.POLE, Material.CAR, Material.PAVED)}
    assert share[Material.FACADE] > 0.10  # buildings line the street
    assert share[Material.PAVED] > 0.10
    assert share[Material.POLE] > 0.001 and share[Material.CAR] > 0.002
    # the facade look: windows make a facade's albedo bimodal (dark glass, light plaster)
    facade_ids = [obstacle_id(i) for i, o in enumerate(renderer.terrain.obstacles) if o.facade]
    _, _, _, _, f = renderer.terrain.scene.render(pose, renderer.rays_left, renderer.max_range_m, 2)
    albedo = f[np.isin(ids, facade_ids), 3]
    assert np.mean(albedo < 0.5) > 0.03 and np.mean(albedo > 0.85) > 0.5


def test_exposure_follows_the_shadowed_stretch_with_lag_steps_and_drift() -> None:
    scen = get_scenario("street")
    t = 0.013 + np.arange(320) / 10.0
    s = scen.speed_mps * t
    sch = exposure_schedule(STREET_CAMERA, t, s, AMBIENT, float(SUN_DIRECTION[2]), np.random.default_rng(1))
    shade = (s > 130.0) & (s < 155.0)
    open_ = s < 100.0
    assert np.all(sch.sun_share[shade] == pytest.approx(STREET_CAMERA.shadow_sun_share))
    assert np.median(sch.gain_left[shade]) > 2.0 * np.median(sch.gain_left[open_])  # AE opens up in the shade
    assert np.all(sch.analog_gain == 1.0) and np.max(sch.exposure_time_s) > 2.0 * STREET_CAMERA.exposure_time_s
    short = dataclasses.replace(STREET_CAMERA, max_exposure_time_s=0.005)
    capped = exposure_schedule(short, t, s, AMBIENT, float(SUN_DIRECTION[2]), np.random.default_rng(1))
    assert np.max(capped.exposure_time_s) == pytest.approx(0.005)
    assert np.max(capped.analog_gain) > 1.2  # beyond the longest exposure: analog gain (more noise)
    assert np.allclose(capped.exposure_time_s * capped.analog_gain, sch.exposure_time_s)
    entering = int(np.argmax(s > 125.0 + 2.0))
    assert sch.gain_left[entering] < 0.8 * np.median(sch.gain_left[shade])  # the AE lags
    ratio = sch.gain_right / sch.gain_left
    assert np.median(ratio) == pytest.approx(1.04, abs=0.003) and np.std(ratio) > 0.002
    step = np.abs(np.diff(np.log2(sch.gain_left[open_])))
    assert np.max(step) < 0.2 and np.std(sch.gain_left[open_]) > 0.01  # drift and flicker, no jumps in the open
    again = exposure_schedule(STREET_CAMERA, t, s, AMBIENT, float(SUN_DIRECTION[2]), np.random.default_rng(1))
    assert np.array_equal(again.gain_left, sch.gain_left)
    ideal = exposure_schedule(IDEAL, t, s, AMBIENT, float(SUN_DIRECTION[2]), np.random.default_rng(1))
    assert np.all(ideal.gain_left == 1.0) and np.all(ideal.sun_share == 1.0)


def test_camera_effects_render_deterministically_and_change_the_image(coarse_street) -> None:  # type: ignore[no-untyped-def]
    renderer, motion = coarse_street
    v = renderer.rig.vehicle_from_left
    t = 1.0 + np.array([-0.006, 0.0, 0.006])
    sub = motion.interpolate(t) @ v
    rng = np.random.default_rng(5)
    noise = renderer.stereo_noise(rng)
    args = (STREET_CAMERA, (1.0, 1.04), 1.0, 1.0, noise)
    a = renderer.render_stereo_effects(sub, *args)
    b = renderer.render_stereo_effects(sub, *args)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    ideal_left, _ = renderer.render_stereo(sub[1], rng, noise)
    # vignetting darkens the corners against the ideal image; the centre keeps its brightness
    h, w = ideal_left.shape[:2]
    corner = (slice(0, h // 6), slice(0, w // 10))
    centre = (slice(h // 2 - 20, h // 2 + 20), slice(w // 2 - 60, w // 2 + 60))
    assert a[0][corner].mean() < 0.93 * ideal_left[corner].mean()
    assert abs(a[0][centre].mean() - ideal_left[centre].mean()) < 6.0
    # a darker gain gives a darker image; no blur and no vignetting gives the single-pass image's brightness
    dark, _ = renderer.render_stereo_effects(sub, STREET_CAMERA, (0.5, 0.5), 1.0, 1.0, noise)
    assert dark.mean() < 0.8 * a[0].mean()
    plain = dataclasses.replace(IDEAL, auto_exposure=True)
    one, _ = renderer.render_stereo_effects(sub[1:2], plain, (1.0, 1.0), 1.0, 1.0, noise)
    assert np.array_equal(one, ideal_left)


def test_gamma_tables_invert_the_tone_curve() -> None:
    lut = (np.linspace(0.0, 1.0, 4096) ** (1 / 2.2) * 255.0).astype(np.float32)
    lin, _ = gamma_tables(lut)
    assert lin[0] == pytest.approx(0.0, abs=1e-4) and lin[255] > 0.99
    dn = np.floor(np.interp(lin, np.linspace(0, 1, 4096), lut) + 0.5)
    assert np.max(np.abs(dn[1:] - np.arange(1, 256))) <= 1


def test_camera_effects_are_refused_when_out_of_range() -> None:
    from groundmap.errors import InputError

    with pytest.raises(InputError, match="blur_samples"):
        CameraEffects(blur_samples=0)
    with pytest.raises(InputError, match="vignetting"):
        CameraEffects(vignetting=1.0)


def test_street_recording_writes_its_exposure_and_is_the_same_for_a_seed(tmp_path: Path) -> None:
    a = simulate(tmp_path / "a", scenario="street", duration_s=0.12, profile="car", seed=4, disparity_every=10)
    rows = (a / "truth" / "exposure.csv").read_text().splitlines()
    assert rows[0] == "stamp_ns,t_ns,sun_share,gain_left,gain_right,exposure_time_s,analog_gain"
    assert len(rows) == 1 + 2
    gains = np.array([[float(v) for v in r.split(",")[3:5]] for r in rows[1:]])
    assert np.all(gains[:, 1] > gains[:, 0])  # the right sensor is the brighter one
    b = simulate(tmp_path / "b", scenario="street", duration_s=0.12, profile="car", seed=4, disparity_every=10)
    for sub in ("cam0/data", "cam1/data"):
        fa, fb = sorted((a / sub).iterdir()), sorted((b / sub).iterdir())
        assert [f.name for f in fa] == [f.name for f in fb]
        assert all(x.read_bytes() == y.read_bytes() for x, y in zip(fa, fb, strict=True))
    assert (a / "truth" / "poses.tum").read_bytes() == (b / "truth" / "poses.tum").read_bytes()
