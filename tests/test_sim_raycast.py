"""The simulator's ray caster (groundmap.sim.raycast.RaycastScene) against brute-force references."""

from __future__ import annotations

import numpy as np
import pytest

from groundmap.errors import InputError
from groundmap.sim.raycast import (
    RaycastScene,
    Shading,
    obstacle_look,
    obstacle_mix,
    obstacle_texture_xy,
    sample_fields,
    shade_rgb,
)

CELL_M = 0.005


def _bilinear(h: np.ndarray, x_min: float, y_max: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    gx = (x - x_min) / CELL_M - 0.5
    gy = (y_max - y) / CELL_M - 0.5
    j = np.clip(np.floor(gx).astype(int), 0, h.shape[1] - 2)
    i = np.clip(np.floor(gy).astype(int), 0, h.shape[0] - 2)
    fx, fy = gx - j, gy - i
    return (1 - fy) * ((1 - fx) * h[i, j] + fx * h[i, j + 1]) + fy * ((1 - fx) * h[i + 1, j] + fx * h[i + 1, j + 1])


def _rough_field(rng: np.random.Generator, rows: int = 240, cols: int = 320) -> np.ndarray:
    """Spiky micro-relief (grass-tuft-like, +-4 mm per cell) on a slow 3 cm undulation."""
    yy, xx = np.mgrid[0:rows, 0:cols]
    slow = 0.03 * np.sin(xx / 37.0) * np.cos(yy / 23.0)
    return (slow + 0.004 * rng.standard_normal((rows, cols))).astype(np.float32)


def _first_crossing(
    h: np.ndarray, x_min: float, y_max: float, o: np.ndarray, d: np.ndarray, t_hi: float, n: int = 40000
) -> np.ndarray:
    """First t where each ray is at or under the bilinear surface, by dense sampling (NaN if never)."""
    ts = np.linspace(0.0, t_hi, n)
    out = np.full(o.shape[0], np.nan)
    for k in range(o.shape[0]):
        p = o[k][None, :] + ts[:, None] * d[k][None, :]
        inside = (
            (p[:, 0] > x_min + CELL_M / 2)
            & (p[:, 0] < x_min + (h.shape[1] - 0.5) * CELL_M)
            & (p[:, 1] < y_max - CELL_M / 2)
            & (p[:, 1] > y_max - (h.shape[0] - 0.5) * CELL_M)
        )
        under = inside & (p[:, 2] <= _bilinear(h, x_min, y_max, p[:, 0], p[:, 1]))
        if np.any(under):
            out[k] = ts[np.argmax(under)]
    return out


def test_grazing_rays_hit_the_first_rise_of_a_spiky_heightfield_as_dense_sampling_finds() -> None:
    rng = np.random.default_rng(3)
    h = _rough_field(rng)
    x_min, y_max = 0.0, 1.2
    scene = RaycastScene(h, x_min, y_max, CELL_M)
    n = 150
    o = np.column_stack([rng.uniform(0.05, 0.3, n), rng.uniform(0.2, 1.0, n), rng.uniform(0.05, 0.25, n)])
    elev = np.deg2rad(rng.uniform(3.0, 40.0, n))  # down to very grazing rays, where thin tips occlude
    az = rng.uniform(-0.6, 0.6, n)
    d = np.column_stack([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), -np.sin(elev)])
    t, nrm, ids = scene.cast(o, d, 5.0, 2)
    step = 3.0 / 40000
    ref = _first_crossing(h, x_min, y_max, o, d, 3.0)
    hit = ~np.isnan(ref)
    assert hit.sum() > 100
    assert np.array_equal(np.isnan(t), ~hit)
    assert np.array_equal(ids >= 0, hit)
    # the caster solves each bilinear patch exactly: it is at most one sampling step before the sampled crossing
    dt = ref[hit] - t[hit]
    assert np.all(dt >= -1e-9) and np.all(dt <= step + 1e-9)
    p = o[hit] + t[hit, None] * d[hit]
    assert np.allclose(p[:, 2], _bilinear(h, x_min, y_max, p[:, 0], p[:, 1]), atol=1e-7)
    assert np.allclose(np.linalg.norm(nrm[hit], axis=1), 1.0, atol=1e-5)


def test_vertical_and_upward_rays_and_a_pole_in_front_of_the_ground() -> None:
    rng = np.random.default_rng(5)
    h = _rough_field(rng, 120, 160)
    x_min, y_max = 0.0, 0.6
    pole = [0.4, 0.3, -0.1, 0.4, 0.3, 0.5, 0.02, 7.0]  # p0, p1, radius, id
    scene = RaycastScene(h, x_min, y_max, CELL_M, cylinders=np.array([pole]))
    xy = rng.uniform(0.05, 0.75, (50, 2))
    xy[:, 1] = np.clip(xy[:, 1], 0.05, 0.55)
    far = np.hypot(xy[:, 0] - 0.4, xy[:, 1] - 0.3) > 0.03
    xy = xy[far]
    o = np.column_stack([xy, np.full(len(xy), 1.0)])
    t, _, ids = scene.cast(o, np.tile([0.0, 0.0, -1.0], (len(xy), 1)), 5.0, 1)
    assert np.all(ids == 0)
    assert np.allclose(1.0 - t, _bilinear(h, x_min, y_max, xy[:, 0], xy[:, 1]), atol=1e-7)
    t_up, _, ids_up = scene.cast(o, np.tile([0.1, 0.0, 1.0], (len(xy), 1)), 5.0, 1)
    assert np.all(ids_up == -1) and np.all(np.isnan(t_up))
    # a ray towards the pole's foot hits the pole, not the ground behind it
    o2 = np.array([[0.1, 0.3, 0.3]])
    d2 = np.array([[0.3, 0.0, -0.25]])  # reaches z = 0.05 at the pole's axis
    t2, n2, id2 = scene.cast(o2, d2, 5.0, 1)
    assert id2[0] == 7
    assert t2[0] == pytest.approx((0.3 - 0.02) / 0.3, abs=1e-9)
    assert np.allclose(n2[0], [-1.0, 0.0, 0.0], atol=1e-6)


def test_one_pass_colour_image_has_the_pixels_of_the_separate_steps_with_obstacles_in_view() -> None:
    from groundmap.sim.render import Renderer
    from groundmap.sim.rigs import get_profile, make_rig
    from groundmap.sim.scenario import get_scenario
    from groundmap.sim.simulate import build_world, sample_times

    prof = get_profile("demo")
    rig = make_rig(prof)
    assert rig.stereo is not None
    terrain, motion = build_world(get_scenario("tour"), 10.0, prof.terrain_cell_m, 2, rig)
    r = Renderer(terrain, rig, prof)
    t = sample_times("stereo", 10.0)
    pose = motion.interpolate(t[np.abs(t - 8.5).argmin() :][:1])[0] @ rig.vehicle_from_left  # wall, poles ahead
    ids = terrain.scene.render(pose, r.rays_left, 40.0, 2, False)[2]
    assert np.count_nonzero(ids > 0) > 1000
    one = r.render_rgb(pose, r.rays_left, rig.stereo.left, np.random.default_rng(1))
    steps = r.render_rgb_unfused(pose, r.rays_left, rig.stereo.left, np.random.default_rng(1))
    assert one.shape == (480, 640, 3)
    assert np.array_equal(one, steps)


def _scene_with_a_pole(rng: np.random.Generator) -> tuple[RaycastScene, np.ndarray, np.ndarray, np.ndarray]:
    """A rough 0.8 x 0.6 m terrain with 5 fields and one pole (id 1, material 3, 31 degC), a camera looking at
    it and its rays, and the fields."""
    h = _rough_field(rng, 120, 160)
    pole = [0.4, 0.3, -0.1, 0.4, 0.3, 0.5, 0.05, 1.0]
    scene = RaycastScene(h, 0.0, 0.6, CELL_M, cylinders=np.array([pole]))
    fields = np.stack([h, *(rng.uniform(0.2, 1.4, h.shape).astype(np.float32) for _ in range(4))])
    scene.set_fields(fields, rng.integers(1, 3, h.shape).astype(np.uint8))
    scene.set_obstacle_looks(np.array([0, 3], np.uint8), np.array([0.0, 31.0]))
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]  # optical axis along +x
    world_from_cam[:3, 3] = [0.1, 0.3, 0.2]
    u, v = np.meshgrid(np.linspace(-0.4, 0.4, 96), np.linspace(-0.3, 0.5, 64))
    rays = np.column_stack([u.ravel(), v.ravel(), np.ones(u.size)])
    return scene, world_from_cam, rays, fields


def test_obstacle_hits_get_their_material_and_the_look_the_vis_nir_path_computes_from_the_same_rules() -> None:
    scene, pose, rays, fields = _scene_with_a_pole(np.random.default_rng(8))
    t, _, ids, label, f = scene.render(pose, rays, 5.0, 2)
    pole = ids == 1
    assert pole.sum() > 200 and np.count_nonzero(ids == 0) > 200
    assert np.all(label[pole] == 3)
    assert np.all(f[pole, 1] == obstacle_mix()) and np.all(f[pole, 2] == obstacle_mix())
    points = pose[:3, 3] + t[pole, None] * (rays[pole] @ pose[:3, :3].T)
    q = np.clip(obstacle_texture_xy(points), [0.0, 0.0], [0.8, 0.6])  # as the VIS-NIR path clamps to the grid
    tex = sample_fields(fields, 0.0, 0.6, CELL_M, q)
    albedo, degc = obstacle_look(tex[:, 3], points[:, 2], 31.0)
    assert np.allclose(f[pole, 3], albedo, atol=1e-5)
    assert np.allclose(f[pole, 4], degc, atol=1e-4)


def test_the_thread_count_does_not_change_a_rendered_colour_image() -> None:
    scene, pose, rays, _ = _scene_with_a_pole(np.random.default_rng(9))
    rays = np.repeat(rays, 4, axis=0)  # enough rays that every thread gets chunks
    shading = Shading(
        table=np.random.default_rng(1).uniform(0.0, 0.4, (4, 3, 3)).astype(np.float32),
        sun=np.array([0.0, 0.6, 0.8]),
        ambient=0.3,
        exposure=2.0,
        lut=np.linspace(0.0, 255.0, 256, dtype=np.float32),
        sky=np.full(3, 0.9, np.float32),
    )
    noise = np.random.default_rng(2).normal(0.0, 2.0, (rays.shape[0], 3)).astype(np.float32)
    one = scene.render_rgb(pose, rays, shading, noise, 5.0, n_threads=1)
    for n in (2, 3, 7):
        assert np.array_equal(scene.render_rgb(pose, rays, shading, noise, 5.0, n_threads=n), one)
    t1, nrm1, ids1, label1, f1 = scene.render(pose, rays, 5.0, 1)
    t3, nrm3, ids3, label3, f3 = scene.render(pose, rays, 5.0, 3)
    assert np.array_equal(t1, t3, equal_nan=True) and np.array_equal(f1, f3, equal_nan=True)
    assert np.array_equal(ids1, ids3) and np.array_equal(label1, label3) and np.array_equal(nrm1, nrm3)
    steps = shade_rgb(shading, label1, f1, nrm1, ids1, noise, 2)
    assert np.array_equal(steps, one)


def test_shading_says_which_input_has_the_wrong_shape() -> None:
    ok = {
        "sun": np.array([0.0, 0.0, 1.0]),
        "ambient": 0.3,
        "exposure": 1.0,
        "lut": np.linspace(0.0, 255.0, 8, dtype=np.float32),
        "sky": np.ones(3, np.float32),
    }
    with pytest.raises(InputError, match="table must have shape"):
        Shading(table=np.zeros((2, 2, 3), np.float32), **ok)
    with pytest.raises(InputError, match="sky must have shape"):
        Shading(table=np.zeros((2, 3, 4), np.float32), **ok)
    assert Shading(table=np.zeros((2, 3, 3), np.float32), **ok).n_channels == 3
