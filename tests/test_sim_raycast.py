"""The simulator's ray caster (groundmap.native.RaycastScene) against brute-force references."""

from __future__ import annotations

import numpy as np
import pytest

from groundmap.native import RaycastScene

CELL_M = 0.005


def _bilinear(h: np.ndarray, x_min: float, y_max: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    gx = (x - x_min) / CELL_M - 0.5
    gy = (y_max - y) / CELL_M - 0.5
    j = np.clip(np.floor(gx).astype(int), 0, h.shape[1] - 2)
    i = np.clip(np.floor(gy).astype(int), 0, h.shape[0] - 2)
    fx, fy = gx - j, gy - i
    return ((1 - fy) * ((1 - fx) * h[i, j] + fx * h[i, j + 1]) + fy * ((1 - fx) * h[i + 1, j] + fx * h[i + 1, j + 1]))


def _rough_field(rng: np.random.Generator, rows: int = 240, cols: int = 320) -> np.ndarray:
    """Spiky micro-relief (grass-tuft-like, +-4 mm per cell) on a slow 3 cm undulation."""
    yy, xx = np.mgrid[0:rows, 0:cols]
    slow = 0.03 * np.sin(xx / 37.0) * np.cos(yy / 23.0)
    return (slow + 0.004 * rng.standard_normal((rows, cols))).astype(np.float32)


def _first_crossing(h: np.ndarray, x_min: float, y_max: float, o: np.ndarray, d: np.ndarray,
                    t_hi: float, n: int = 40000) -> np.ndarray:
    """First t where each ray is at or under the bilinear surface, by dense sampling (NaN if never)."""
    ts = np.linspace(0.0, t_hi, n)
    out = np.full(o.shape[0], np.nan)
    for k in range(o.shape[0]):
        p = o[k][None, :] + ts[:, None] * d[k][None, :]
        inside = ((p[:, 0] > x_min + CELL_M / 2) & (p[:, 0] < x_min + (h.shape[1] - 0.5) * CELL_M)
                  & (p[:, 1] < y_max - CELL_M / 2) & (p[:, 1] > y_max - (h.shape[0] - 0.5) * CELL_M))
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
    pose = motion.interpolate(t[np.abs(t - 8.5).argmin():][:1])[0] @ rig.vehicle_from_left  # wall, poles ahead
    ids = terrain.scene.render(pose, r.rays_left, 40.0, 2, False)[2]
    assert np.count_nonzero(ids > 0) > 1000
    one = r.render_rgb(pose, r.rays_left, rig.stereo.left, np.random.default_rng(1))
    steps = r.render_rgb_unfused(pose, r.rays_left, rig.stereo.left, np.random.default_rng(1))
    assert one.shape == (480, 640, 3)
    assert np.array_equal(one, steps)
