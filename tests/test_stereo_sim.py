"""Stereo depth on simulated frames (``groundmap.sim``) against the simulator's truth (issue 4, second bar)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from scipy.ndimage import map_coordinates

from conftest import load_benchmark
from groundmap.eval.disparity import disparity_errors
from groundmap.geometry import Trajectory, transform_points
from groundmap.io.images import read_image
from groundmap.mapping.grid import MapGeometry
from groundmap.rig import Rig
from groundmap.stereo import (
    StereoConfig,
    StereoProcessor,
    disparity_to_points,
    statistical_outlier_filter,
    voxel_grid,
)

simulate_mod = pytest.importorskip("groundmap.sim.simulate")


class Truth:
    """The few truth files the stereo checks need: rig, elevation on its MapGeometry, poses, disparities."""

    def __init__(self, rec: Path) -> None:
        self.rec = rec
        t = rec / "truth"
        self.rig = Rig.load(t / "rig.yaml")
        self.geometry = MapGeometry.from_dict(yaml.safe_load((t / "map.yaml").read_text())["geometry"])
        self.elevation_m = np.load(t / "elevation_m.npy")
        rows = np.loadtxt(t / "poses.csv", delimiter=",", skiprows=1)
        t_ns = np.loadtxt(t / "poses.csv", delimiter=",", skiprows=1, usecols=0, dtype=np.int64)
        self.traj = Trajectory.from_positions_quats(t_ns, rows[:, 1:4], np.c_[rows[:, 7], rows[:, 4:7]])
        self.frames = np.loadtxt(t / "disparity" / "index.csv", delimiter=",", skiprows=1, dtype=np.int64).reshape(
            -1, 2
        )

    def elevation_at(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        g = self.geometry
        col = (x_m - g.x_min_m) / g.cell_m - 0.5
        row = (g.y_max_m - y_m) / g.cell_m - 0.5
        return map_coordinates(self.elevation_m, [row, col], order=1, mode="nearest")

    def frame(self, k: int) -> dict[str, Any]:
        stamp, t_ns = (int(v) for v in self.frames[k])
        return {
            "left": read_image(self.rec / "cam0" / "data" / f"{stamp}.png"),
            "right": read_image(self.rec / "cam1" / "data" / f"{stamp}.png"),
            "disparity": np.load(self.rec / "truth" / "disparity" / f"{stamp}.npy"),
            "world_from_vehicle": self.traj.interpolate([t_ns])[0],
        }


ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def truth(tmp_path_factory: pytest.TempPathFactory) -> Truth:
    rec = simulate_mod.simulate(
        tmp_path_factory.mktemp("sim") / "run", "grass-to-paved", duration_s=0.5, profile="demo", seed=4
    )
    return Truth(Path(rec))


def ground_mask(truth: Truth, proc: StereoProcessor, f: dict[str, Any]) -> np.ndarray:
    """Rectified-left pixels whose truth point lies on the terrain (within 3 cm of the truth elevation)."""
    p_left, idx = disparity_to_points(proc.rect, f["disparity"])
    p_world = transform_points(f["world_from_vehicle"] @ truth.rig.vehicle_from_left, p_left)
    dz = p_world[:, 2] - truth.elevation_at(p_world[:, 0], p_world[:, 1])
    mask = np.zeros(f["disparity"].shape, bool)
    mask.reshape(-1)[idx[np.abs(dz) < 0.03]] = True
    return mask


def _dz_at_2m(truth: Truth, p: np.ndarray, sel: np.ndarray, f: dict[str, Any]) -> np.ndarray:
    cam = truth.rig.vehicle_from_left[:3, 3]
    rng = np.hypot(p[:, 0] - cam[0], p[:, 1] - cam[1])
    p_world = transform_points(f["world_from_vehicle"], p[sel & (rng > 1.75) & (rng < 2.25)])
    return np.asarray(p_world[:, 2] - truth.elevation_at(p_world[:, 0], p_world[:, 1]))


def height_errors_at_2m(truth: Truth, result: Any, mask: np.ndarray, f: dict[str, Any]) -> np.ndarray:
    """Vehicle-frame ground points 1.75-2.25 m (horizontal) from the left camera: height minus truth elevation."""
    return _dz_at_2m(truth, result.points_vehicle_m, mask.reshape(-1)[result.pixel_index], f)


def cloud_height_errors_at_2m(
    truth: Truth, proc: StereoProcessor, result: Any, mask: np.ndarray, f: dict[str, Any]
) -> np.ndarray:
    """The same on the voxelised cloud (``cloud_vehicle_m``, what the map is built from), voxels made only of
    ground pixels: the processor's voxel grid and filter again, carrying each voxel's ground fraction."""
    c = proc.config
    vox, frac, _ = voxel_grid(
        result.points_vehicle_m, mask.reshape(-1)[result.pixel_index].astype(np.float32), c.voxel_m
    )
    keep = statistical_outlier_filter(vox, c.outlier_k, c.outlier_std_ratio)
    assert int(keep.sum()) == result.cloud_vehicle_m.shape[0]
    return _dz_at_2m(truth, vox[keep], frac[keep, 0] == 1.0, f)


def test_simulated_ground_pixels_have_bad2_at_most_2pct_with_the_default_config(truth: Truth) -> None:
    proc = StereoProcessor(truth.rig)
    assert len(truth.frames) >= 3
    for k in range(len(truth.frames)):
        f = truth.frame(k)
        mask = ground_mask(truth, proc, f)
        assert mask.mean() > 0.5
        err = disparity_errors(proc.process(f["left"], f["right"]).disparity_px, f["disparity"], mask=mask)
        assert err.bad_px_fraction <= 0.02
        assert err.density >= 0.9


def test_simulated_ground_height_at_2m_is_within_2p5cm_rms_and_unbiased(truth: Truth) -> None:
    proc = StereoProcessor(truth.rig)
    errs = []
    for k in range(0, len(truth.frames), 2):
        f = truth.frame(k)
        errs.append(height_errors_at_2m(truth, proc.process(f["left"], f["right"]), ground_mask(truth, proc, f), f))
    dz = np.concatenate(errs)
    assert dz.size > 5000
    assert abs(float(np.median(dz))) < 0.005  # no bias: the geometry (rig, rectification, frames) is right
    assert float(np.median(np.abs(dz))) < 0.012
    assert float(np.sqrt(np.mean(dz**2))) < 0.025


@pytest.mark.xfail(
    strict=True,
    reason="issue 4 asks for <= 1 cm RMS at 2 m; at the demo profile (640x480, "
    "f = 560 px, 4 cm baseline) 1 cm is ~0.1 px of disparity, SGBM's sub-pixel error; the best block "
    "(9) gives 1.39 cm on raw points, 1.42 cm on the voxel cloud here (default block 5: 1.57 / 1.70); "
    "the paper profile meets it on the cloud (docs/stereo.md)",
)
def test_simulated_ground_height_rms_at_2m_meets_the_1cm_goal_at_the_demo_profile(truth: Truth) -> None:
    proc = StereoProcessor(truth.rig, StereoConfig(block_size_px=9))
    f = truth.frame(0)
    res = proc.process(f["left"], f["right"])
    mask = ground_mask(truth, proc, f)
    cloud = cloud_height_errors_at_2m(truth, proc, res, mask, f)
    assert float(np.sqrt(np.mean(cloud**2))) <= 0.01


def test_demo_profile_height_rms_at_2m_stays_at_the_figures_the_xfail_states(truth: Truth) -> None:
    """Keeps the xfail above honest: its reason quotes these figures (block 9, frame 0)."""
    proc = StereoProcessor(truth.rig, StereoConfig(block_size_px=9))
    f = truth.frame(0)
    res = proc.process(f["left"], f["right"])
    mask = ground_mask(truth, proc, f)
    raw = float(np.sqrt(np.mean(height_errors_at_2m(truth, res, mask, f) ** 2)))
    cloud = float(np.sqrt(np.mean(cloud_height_errors_at_2m(truth, proc, res, mask, f) ** 2)))
    print(f"demo profile, block 9, frame 0: raw {raw * 100:.2f} cm, cloud {cloud * 100:.2f} cm")
    assert 0.0125 < raw < 0.0150 and 0.0125 < cloud < 0.0155


def test_stereo_benchmark_measures_a_recording_with_truth(truth: Truth, capsys: pytest.CaptureFixture[str]) -> None:
    mod: Any = load_benchmark(ROOT / "benchmarks" / "bench_stereo.py")
    out = mod.run_recording(truth.rec, 1, 1, None)
    assert out["default"]["cpu_ms"] > 0 and set(out["default"]["steps"]) >= {"disparity", "outliers"}
    assert 0.5 < out["default"]["raw points"] < 2.5 and 0.5 < out["default"]["voxel cloud"] < 2.5  # cm
    assert "height error at 1.75-2.25 m, voxel cloud" in capsys.readouterr().out


@pytest.fixture(scope="module")
def paper_truth(tmp_path_factory: pytest.TempPathFactory) -> Truth:
    rec = simulate_mod.simulate(
        tmp_path_factory.mktemp("sim_paper") / "run", "grass-to-paved", duration_s=0.3, profile="paper", seed=4
    )
    return Truth(Path(rec))


@pytest.mark.slow
def test_paper_profile_cloud_meets_the_1cm_ground_height_rms_at_2m(paper_truth: Truth) -> None:
    """Issue 4's bar at the paper's camera (1600x1200, f = 1400 px, 4 cm baseline), default config, one frame:
    0.83 cm on the voxel cloud, which the map is built from (raw points: 1.01 cm on this frame, so not them)."""
    proc = StereoProcessor(paper_truth.rig)
    f = paper_truth.frame(0)
    assert f["left"].shape[:2] == (1200, 1600)
    res = proc.process(f["left"], f["right"])
    mask = ground_mask(paper_truth, proc, f)
    cloud = cloud_height_errors_at_2m(paper_truth, proc, res, mask, f)
    raw = height_errors_at_2m(paper_truth, res, mask, f)
    print(
        f"paper profile, frame 0: raw {np.sqrt(np.mean(raw**2)) * 100:.2f} cm, "
        f"cloud {np.sqrt(np.mean(cloud**2)) * 100:.2f} cm"
    )
    assert cloud.size > 2000 and raw.size > 100_000
    assert abs(float(np.median(cloud))) < 0.003
    assert float(np.sqrt(np.mean(cloud**2))) <= 0.01
    assert float(np.sqrt(np.mean(raw**2))) < 0.0125
