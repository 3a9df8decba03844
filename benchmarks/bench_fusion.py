"""Speed of the thermal and VIS-NIR fusion stages and of the layer rasterisation, on synthetic inputs of the
paper's sizes (1600 x 1200 stereo, 160 x 120 thermal, 1920-pixel x 301-band VIS-NIR lines at 128 Hz).

    .venv/bin/python benchmarks/bench_fusion.py            # paper sizes
    .venv/bin/python benchmarks/bench_fusion.py --quick    # tiny sizes (the smoke test runs this)

Prints one line per stage: its input size, the median wall time over ``--repeat`` runs, and the budget a
real-time run has for it (one stereo period of 133 ms covers one cloud's thermal lookup and the ~17 lines
that fall in it).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence

import numpy as np

from groundmap.fusion.spectral import ndvi
from groundmap.fusion.thermal import sample_thermal
from groundmap.fusion.visnir import PixelPointIndex, project_lines
from groundmap.geometry import Trajectory, make_transform
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.layers import CellSpectra, rasterize_thermal
from groundmap.rig import CameraModel, ThermalCamera, VisNirScanner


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
    return results


if __name__ == "__main__":
    main()
