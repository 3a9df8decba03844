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
