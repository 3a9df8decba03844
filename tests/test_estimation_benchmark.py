"""The estimation benchmark runs on a tiny input (its speed is measured by running it in full, not here)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from conftest import load_benchmark

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_estimation.py"


def test_the_estimation_benchmark_runs_quick_and_reports_every_stage() -> None:
    mod: Any = load_benchmark(BENCH)
    out = mod.main(["--quick"])
    assert out["patches"] >= 3
    assert all(out[k] > 0 for k in ("frame_mean_s", "frame_p95_s", "cusum_per_patch_s", "ahrs_per_sample_s"))


def test_the_simulated_recording_evaluation_runs_on_a_tiny_recording(tmp_path: Path) -> None:
    import numpy as np
    import yaml

    from groundmap.io.folder import FolderWriter
    from groundmap.sim.rigs import get_profile, make_rig

    rig = make_rig(get_profile("demo"))
    assert rig.stereo is not None
    w_px, h_px = rig.stereo.left.width_px, rig.stereo.left.height_px
    t0 = 1_750_000_000_000_000_000
    rec = tmp_path / "rec"
    with FolderWriter(rec, rig) as w:
        for k in range(12):
            t = t0 + int(k * 1e9 / 7.5)
            img = np.full((h_px, w_px, 3), 60 + 10 * k, dtype=np.uint8)
            w.add_stereo(t, img, img)
        for k in range(200):
            w.add_imu(t0 + int(k * 1e9 / 128), [0, 0, 0], [0, 0, 9.81 + 0.01 * (-1) ** k], [1, 0, 0, 0])
        truth = w.truth_dir
        (truth / "map.yaml").write_text(
            yaml.safe_dump({"geometry": {"x_min_m": -2.0, "y_max_m": 2.0, "cell_m": 0.05, "rows": 80, "cols": 200}})
        )
        rng = np.random.default_rng(0)
        np.save(truth / "elevation_m.npy", np.zeros((80, 200), np.float32))
        np.save(truth / "temperature_degc.npy", rng.normal(20, 1, (80, 200)).astype(np.float32))
        np.save(truth / "ndvi.npy", rng.uniform(0, 1, (80, 200)).astype(np.float32))
        tp = t0 + np.arange(0, 20) * 100_000_000
        rows = ["t_ns,x_m,y_m,z_m,qx,qy,qz,qw", *[f"{t},{0.08 * i},0,0,0,0,0,1" for i, t in enumerate(tp)]]
        (truth / "poses.csv").write_text("\n".join(rows) + "\n")
        (truth / "changes.csv").write_text(f"t_ns,x_m,y_m,from_material,to_material\n{t0 + 10**9},0.8,0,grass,paved\n")
    mod: Any = load_benchmark(BENCH.with_name("bench_estimation_sim.py"))
    out = mod.main([str(rec), "--spacing-m", "0.1"])
    assert set(out) == {"all", "colour", "thermal", "ndvi", "vibration", "run"}
    assert out["run"]["patches"] >= 1 and out["run"]["truth_s"] == [1.0]


def test_the_borealtc_evaluation_runs_quick_on_the_vendored_excerpt_and_scores_both_orders() -> None:
    mod: Any = load_benchmark(BENCH.with_name("bench_estimation_borealtc.py"))
    out = mod.main(["--quick"])
    res = out["band"]["train excerpt -> test excerpt"]
    assert [s["runs"] for s in res["sequences"]] == ["ASPHALT/3->SANDY_LOAM/8", "SANDY_LOAM/8->ASPHALT/3"]
    assert res["test"]["joins"] == 2 and res["test"]["duration_s"] > 90
    assert res["cli"].startswith("--band-low 1 --band-high 5 --log --speed-exponent")
