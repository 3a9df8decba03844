from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from conftest import load_benchmark
from groundmap.io import open_recording
from groundmap.rig import Rig


def test_halfres_recording_halves_images_and_intrinsics_and_keeps_the_other_streams(sim_recording, tmp_path):
    """The issue-15 half-resolution experiment's recording: images and rig scaled together, so a pixel of the
    half image sees what the 2x2 block it came from saw (pixel centres: u' = (u + 0.5) / 2 - 0.5)."""
    mod: Any = load_benchmark(Path(__file__).parents[1] / "benchmarks" / "bench_halfres_recording.py")
    dst = tmp_path / "half"
    assert mod.main([str(sim_recording), str(dst)]) == 0
    full, half = Rig.load(sim_recording / "rig.yaml"), Rig.load(dst / "rig.yaml")
    assert full.stereo is not None and half.stereo is not None
    assert half.stereo.left.size_px == (full.stereo.left.size_px[0] // 2, full.stereo.left.size_px[1] // 2)
    np.testing.assert_allclose(half.stereo.left.fx_px, full.stereo.left.fx_px / 2)
    np.testing.assert_allclose(half.stereo.left.cx_px, (full.stereo.left.cx_px + 0.5) / 2 - 0.5)
    assert full.visnir is not None and half.visnir is not None
    np.testing.assert_allclose(half.visnir.line_in_left_px(), (full.visnir.line_in_left_px() + 0.5) / 2 - 0.5)
    rec = open_recording(dst)
    pair = next(iter(rec.stereo_pairs()))
    assert pair.left.load().shape[:2] == (half.stereo.left.height_px, half.stereo.left.width_px)
    assert rec.sensors == open_recording(sim_recording).sensors
    assert rec.n_stereo_pairs == open_recording(sim_recording).n_stereo_pairs


def test_halfres_frames_mode_compares_the_ways_of_matching_at_half_scale(sim_recording):
    """--frames N: full size, area average and one remap on the same frames, scored against truth disparity."""
    mod: Any = load_benchmark(Path(__file__).parents[1] / "benchmarks" / "bench_halfres_recording.py")
    rows = mod.compare_downscale(sim_recording, 1)
    assert list(rows) == ["full size", "half, area average", "half, one remap"]
    for row in rows.values():
        assert row["cpu_ms"] > 0 and row["density"] > 0.8 and row["mae_full_px"] < 0.5
    assert "step_downscale_ms" in rows["half, area average"] and "step_downscale_ms" not in rows["full size"]
