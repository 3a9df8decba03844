"""Speed of the thermal and VIS-NIR fusion stages and of the layer rasterisation, on synthetic inputs of the
paper's sizes (1600 x 1200 stereo, 160 x 120 thermal, 1920-pixel x 301-band VIS-NIR lines at 128 Hz).

    .venv/bin/python benchmarks/bench_fusion.py            # paper sizes
    .venv/bin/python benchmarks/bench_fusion.py --quick    # tiny sizes (the smoke test runs this)

Prints one line per stage: its input size and the median wall time over ``--repeat`` runs (one stereo period of
133 ms covers one cloud's thermal lookup and the ~17 lines that fall in it).

Then the VIS-NIR stage as the pipeline runs it (``VisNirStage.place`` over consecutive stereo frames of flat,
terraced ground seen by the simulator's rig, uint16 BIL lines read from the stored integers, the per-cell store
growing frame after frame), against the stage before issue 15 (k-d tree over the band's points, a 64-neighbour
plane fit per pixel, every line converted to float32, 301-band cell spectra merged each frame), kept below as
``_ReferenceVisNirStage``: CPU ms per line of both and their ratio, in the same run, plus how far the new
stage's points and NDVI are from the reference's.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from groundmap.fusion.config import FusionConfig
from groundmap.fusion.spectral import ndvi
from groundmap.fusion.stages import VisNirStage, accumulation_geometry
from groundmap.fusion.thermal import left_motion_between, sample_thermal
from groundmap.fusion.visnir import PixelPointIndex, line_points, pixel_rays, project_lines
from groundmap.geometry import OutOfRange, Trajectory, make_transform
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.layers import CellSpectra, rasterize_thermal
from groundmap.rig import CameraModel, Rig, ThermalCamera, VisNirScanner
from groundmap.sim.rigs import get_profile, make_rig
from groundmap.types import VisNirLine


def _timed(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny inputs, for the smoke test")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    n_points = 2_000 if args.quick else 400_000
    n_px, n_bands, n_lines = (64, 12, 4) if args.quick else (1920, 301, 17)
    w, h, f = (160, 120, 140.0) if args.quick else (1600, 1200, 1400.0)

    thermal = ThermalCamera(
        CameraModel(
            160, 120, [[235.0, 0, 80.5], [0, 235.0, 59.5], [0, 0, 1]], np.array([-0.15, 0.05, 3e-4, -2e-4, 0.0])
        ),
        np.eye(4),
    )
    z = rng.uniform(2.0, 6.0, n_points)
    pts = np.column_stack([rng.uniform(-0.6, 0.6, n_points) * z, rng.uniform(-0.4, 0.4, n_points) * z, z])
    counts = rng.integers(11000, 13000, (120, 120 + 40), dtype=np.uint16)
    motion = make_transform(t=[0.0, 0.0, -0.03])
    results: dict[str, float] = {}
    results["thermal_s"] = _timed(lambda: sample_thermal(pts, counts, thermal, motion), args.repeat)

    left = CameraModel(w, h, [[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], np.array([-0.08, 0.03, 2e-4, -1e-4, 0.0]))
    pix = np.column_stack([rng.uniform(0, w, n_points), rng.uniform(0, h, n_points)])
    pix_pts = np.column_stack([(pix[:, 0] - w / 2) / f * 3.0, (pix[:, 1] - h / 2) / f * 3.0, np.full(n_points, 3.0)])
    wl = np.linspace(400.0, 1000.0, n_bands)
    scanner = VisNirScanner(n_px, wl, np.array([0.05 * w, 0.9 * w / (n_px - 1)]), np.array([0.7 * h]))
    refl = rng.uniform(0, 1, (n_lines, n_px, n_bands)).astype(np.float32)
    t_lines = np.arange(n_lines, dtype=np.int64) * 7_812_500
    traj = Trajectory(np.array([0, 10**9], dtype=np.int64), np.stack([np.eye(4), make_transform(t=[0.8, 0, 0])]))
    vfl = make_transform(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), [0.2, 0, 1.0])
    results["visnir_index_s"] = _timed(lambda: PixelPointIndex(pix, pix_pts), args.repeat)
    index = PixelPointIndex(pix, pix_pts)
    results["visnir_lines_s"] = _timed(
        lambda: project_lines(t_lines, refl, int(t_lines[n_lines // 2]), index, None, scanner, left, traj, vfl),
        args.repeat,
    )
    flat = refl.reshape(-1, n_bands)
    results["ndvi_s"] = _timed(lambda: ndvi(flat, wl, 10.0), args.repeat)

    geom = MapGeometry(-5.0, 5.0, 0.05, 200, 200)
    world = np.column_stack([rng.uniform(-5, 5, n_points), rng.uniform(-5, 5, n_points), np.zeros(n_points)])
    temp = rng.normal(20, 2, n_points)
    results["layer_thermal_s"] = _timed(lambda: rasterize_thermal(geom, world, temp), args.repeat)
    m = flat.shape[0]
    results["cell_spectra_s"] = _timed(lambda: CellSpectra.from_points(geom, world[:m], flat, wl), args.repeat)

    sizes = {
        "thermal_s": f"{n_points} points -> 160x120",
        "visnir_index_s": f"{n_points} points",
        "visnir_lines_s": f"{n_lines} lines x {n_px} px x {n_bands} bands",
        "ndvi_s": f"{m} spectra",
        "layer_thermal_s": f"{n_points} points -> 200x200",
        "cell_spectra_s": f"{m} spectra x {n_bands} bands",
    }
    for k, v in results.items():
        print(f"{k:18s} {sizes[k]:42s} {v * 1e3:9.1f} ms")
    results.update(bench_visnir_stage("demo" if args.quick else "paper", 3 if args.quick else 6))
    return results


# ----------------------------------------------------------------------------- the VIS-NIR stage, old and new
class _ReferenceIndex:
    """The stereo-point index before issue 15: k-d trees over the raw pixels (nearest point; every 12th point for
    a 64-neighbour inverse-depth plane fit per query)."""

    def __init__(self, pixel_left_raw_px: np.ndarray, points_left_m: np.ndarray) -> None:
        good = np.all(np.isfinite(pixel_left_raw_px), axis=1) & np.all(np.isfinite(points_left_m), axis=1)
        self.pixel_px, self.points_left_m = pixel_left_raw_px[good], points_left_m[good]
        self._tree = cKDTree(self.pixel_px)
        self._sparse: tuple[cKDTree, np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return int(self.points_left_m.shape[0])

    def depth_at(self, uv_px: np.ndarray, radius_px: float = 15.0, k: int = 64) -> np.ndarray:
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        out = np.full(uv.shape[0], np.nan)
        good = np.all(np.isfinite(uv), axis=1)
        if len(self) < 144 or not np.any(good):
            return out
        if self._sparse is None:
            self._sparse = (cKDTree(self.pixel_px[::12]), self.pixel_px[::12], self.points_left_m[::12, 2].copy())
        tree, pix, zs = self._sparse
        n, rows = pix.shape[0], np.flatnonzero(good)
        _, idx = tree.query(uv[rows], k=min(k, n), distance_upper_bound=radius_px)
        idx = idx.reshape(rows.size, -1)
        valid = idx < n
        safe = np.where(valid, idx, 0)
        w = valid.astype(np.float64)
        du = (pix[safe, 0] - uv[rows, :1]) * w
        dv = (pix[safe, 1] - uv[rows, 1:]) * w
        b = np.where(valid, 1.0 / zs[safe], 0.0)
        s_u, s_v = du.sum(axis=1), dv.sum(axis=1)
        s_uu, s_uv, s_vv = (du * du).sum(axis=1), (du * dv).sum(axis=1), (dv * dv).sum(axis=1)
        ata = np.stack(
            [np.stack([w.sum(1), s_u, s_v], -1), np.stack([s_u, s_uu, s_uv], -1), np.stack([s_v, s_uv, s_vv], -1)],
            axis=-2,
        ) + 1e-9 * np.eye(3)
        atb = np.stack([b.sum(axis=1), (b * du).sum(axis=1), (b * dv).sum(axis=1)], axis=-1)
        ok = (valid.sum(axis=1) >= 12) & (np.abs(np.linalg.det(ata)) > 1e-6)
        sol = np.zeros((rows.size, 3))
        sol[ok] = np.linalg.solve(ata[ok], atb[ok][..., None])[..., 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            out[rows] = np.where(ok & (sol[:, 0] > 0), 1.0 / sol[:, 0], np.nan)
        return out

    def query(self, uv_px: np.ndarray, radius_px: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        out = np.full((uv.shape[0], 3), np.nan)
        found = np.zeros(uv.shape[0], dtype=bool)
        good = np.all(np.isfinite(uv), axis=1)
        _, idx = self._tree.query(uv[good], k=1, distance_upper_bound=radius_px)
        hit = idx < len(self)
        rows = np.flatnonzero(good)[hit]
        out[rows] = self.points_left_m[idx[hit]]
        found[rows] = True
        return out, found


class _ReferenceVisNirStage:
    """``VisNirStage.place`` before issue 15 (same association; the lookup and the spectra as they were)."""

    def __init__(self, rig: Rig, config: FusionConfig, wavelengths_nm: np.ndarray, cell_m: float) -> None:
        assert rig.visnir is not None and rig.stereo is not None
        self.rig, self.scanner, self.left = rig, rig.visnir, rig.stereo.left
        self.config, self.wl = config, wavelengths_nm
        self.geometry = accumulation_geometry(cell_m)
        self.lines: list[VisNirLine] = []
        self.cells: CellSpectra | None = None
        self._v_line = self.scanner.line_in_left_px()[:, 1]

    def place(self, t_ns: int, next_t_ns: int | None, px: np.ndarray, pts: np.ndarray, traj: Trajectory):
        tol = self.config.visnir_tolerance_ns
        limit = t_ns + tol if next_t_ns is None else min((t_ns + next_t_ns) // 2, t_ns + tol)
        mine = [ln for ln in self.lines if t_ns - tol <= ln.t_ns <= limit]
        self.lines = [ln for ln in self.lines if ln.t_ns > limit]
        band = self.config.visnir_band_px
        near = (px[:, 1] >= self._v_line.min() - band) & (px[:, 1] <= self._v_line.max() + band)
        index = _ReferenceIndex(px[near], pts[near])
        t_lines = np.asarray([ln.t_ns for ln in mine], dtype=np.int64)
        refl = np.asarray(np.stack([ln.reflectance for ln in mine]), dtype=np.float32)
        vfl = self.rig.vehicle_from_left
        motion = left_motion_between(traj, vfl, t_lines, t_ns)
        # line_points is unchanged but for the rays it may be given; the reference computes them every frame.
        found_pts, found = line_points(self.scanner.line_in_left_px(), index, self.left, motion)  # type: ignore[arg-type]
        wfl = traj.interpolate(np.asarray([t_ns], dtype=np.int64), OutOfRange.CLAMP)[0] @ vfl
        li, pi = np.nonzero(found)
        world = found_pts[li, pi] @ wfl[:3, :3].T + wfl[:3, 3]
        spectra = refl[li, pi]
        point_ndvi = ndvi(spectra, self.wl, self.config.ndvi_width_nm).astype(np.float32)
        store = CellSpectra.from_points(self.geometry, world, spectra, self.wl)
        self.cells = store if self.cells is None else self.cells.merge(store)
        return world, point_ndvi, len(mine)


def _flat_ground_frame(rig: Rig, world_from_left: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """The stereo points of a frame over flat ground z = 0, as the pipeline gets them: raw left pixels of a
    regular grid (jittered by the rectification's sub-pixel offsets) and their left-frame points, the depth
    quantised to 1/16 px of disparity (40 mm baseline) as SGM gives it, row-major like a disparity image."""
    assert rig.stereo is not None
    cam = rig.stereo.left
    u, v = np.meshgrid(np.arange(cam.width_px, dtype=np.float64), np.arange(cam.height_px, dtype=np.float64))
    uv = np.column_stack([u.ravel(), v.ravel()]) + rng.uniform(-0.3, 0.3, (u.size, 2))
    rays = pixel_rays(cam, uv) @ world_from_left[:3, :3].T
    o = world_from_left[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -o[2] / rays[:, 2]
    ground = (s > 0) & (s < 20)
    pts_world = o + s[ground, None] * rays[ground]
    pts_left = (pts_world - o) @ world_from_left[:3, :3]
    fb = cam.K[0, 0] * 0.04
    d_q = np.round(fb / pts_left[:, 2] * 16.0) / 16.0
    return uv[ground], pts_left * ((fb / d_q) / pts_left[:, 2])[:, None]


def bench_visnir_stage(profile_name: str, n_frames: int) -> dict[str, float]:
    """CPU ms per VIS-NIR line of the stage now and of the reference, same frames and lines, one run."""
    rng = np.random.default_rng(1)
    profile = get_profile(profile_name)
    rig = make_rig(profile)
    assert rig.visnir is not None
    wl = profile.wavelengths_nm
    cfg = FusionConfig()
    period_ns, line_ns = 133_333_333, 7_812_500
    span_ns = (n_frames + 2) * period_ns
    traj = Trajectory(
        np.array([0, span_ns], dtype=np.int64), np.stack([np.eye(4), make_transform(t=[0.8 * span_ns / 1e9, 0, 0])])
    )
    n_lines = span_ns // line_ns
    # The lines as a folder recording gives them: views of a uint16 BIL cube (bands x pixels per line).
    cube = rng.integers(200, 6000, (int(n_lines), wl.size, rig.visnir.n_pixels), dtype=np.uint16)
    lines = [VisNirLine(int(i * line_ns), cube[i].T, int(i), scale=10000.0) for i in range(int(n_lines))]
    frames = []
    for k in range(1, n_frames + 1):
        t = k * period_ns
        wfl = traj.interpolate(np.asarray([t]))[0] @ rig.vehicle_from_left
        frames.append((t, *_flat_ground_frame(rig, wfl, rng)))
    new = VisNirStage(rig, cfg, wl, 0.02, lambda msg: None)
    ref = _ReferenceVisNirStage(rig, cfg, wl, 0.02)
    for ln in lines:  # both stages hold every line; each frame takes its own (nearest-frame association)
        new.update(ln)
    ref.lines = list(lines)
    cpu = {"new": 0.0, "ref": 0.0}
    placed: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"new": [], "ref": []}
    n_placed = 0
    for k, (t, px, pts) in enumerate(frames):
        nxt = frames[k + 1][0] if k + 1 < len(frames) else None
        for name in ("ref", "new"):
            t0 = time.process_time()
            if name == "ref":
                world, nd, count = ref.place(t, nxt, px, pts, traj)
            else:  # the pipeline's stage asks for the points of the scan line's rows
                world, nd, count = new.place(t, nxt, lambda lo, hi, px=px, pts=pts: (px, pts), traj)
            cpu[name] += time.process_time() - t0
            placed[name].append((world, nd))
        n_placed += count
    t0 = time.process_time()
    cells = new.result()[0]
    cpu["new"] += time.process_time() - t0
    assert cells is not None and ref.cells is not None
    w_new = np.concatenate([w for w, _ in placed["new"]])
    w_ref = np.concatenate([w for w, _ in placed["ref"]])
    n_new = np.concatenate([n for _, n in placed["new"]])
    n_ref = np.concatenate([n for _, n in placed["ref"]])
    same = w_new.shape == w_ref.shape
    out = {
        "visnir_stage_ms_per_line": 1e3 * cpu["new"] / max(n_placed, 1),
        "visnir_stage_ref_ms_per_line": 1e3 * cpu["ref"] / max(n_placed, 1),
        "visnir_stage_speedup": cpu["ref"] / max(cpu["new"], 1e-9),
        "visnir_stage_point_shift_mm_p99": float(np.percentile(np.linalg.norm(w_new - w_ref, axis=1), 99)) * 1e3
        if same
        else float("nan"),
        "visnir_stage_ndvi_max_abs_diff": float(np.nanmax(np.abs(n_new - n_ref))) if same else float("nan"),
        "visnir_stage_points_ratio": w_new.shape[0] / max(w_ref.shape[0], 1),
    }
    print(
        f"VIS-NIR stage ({profile_name}: {rig.visnir.n_pixels} px x {wl.size} bands, {n_placed} lines on "
        f"{n_frames} frames of {frames[0][1].shape[0]} stereo points): {out['visnir_stage_ms_per_line']:.2f} "
        f"CPU-ms/line now, {out['visnir_stage_ref_ms_per_line']:.2f} before: {out['visnir_stage_speedup']:.1f}x; "
        f"points {out['visnir_stage_points_ratio']:.4f} of before, p99 shift "
        f"{out['visnir_stage_point_shift_mm_p99']:.2f} mm, NDVI max diff {out['visnir_stage_ndvi_max_abs_diff']:.2e}"
    )
    return out


if __name__ == "__main__":
    main()
