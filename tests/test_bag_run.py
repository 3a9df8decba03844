"""``groundmap run`` on a bag gives what it gives on the folder the bag was converted from.

The simulated recording and its folder run are the session fixtures of conftest (shared with the pipeline tests);
each bag format adds one pipeline run (figures off: they do not change the data outputs).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from groundmap.io import open_recording
from groundmap.io.convert import write_recording
from groundmap.pipeline_config import PipelineConfig, RunConfig

# Written by the run and independent of the input path; run.json, config.yaml and the report name the input.
SKIP = {"run.json", "config.yaml", "report.html"}


def _data_outputs(run: Path) -> list[str]:
    return sorted(
        str(p.relative_to(run)) for p in run.rglob("*") if p.is_file() and p.name not in SKIP and p.suffix != ".png"
    )


@pytest.mark.slow
@pytest.mark.parametrize(("fmt", "name"), [("rosbag1", "sim.bag"), ("rosbag2", "sim_ros2"), ("mcap", "sim.mcap")])
def test_run_on_a_bag_gives_the_same_layers_cloud_trajectory_and_patches_as_on_the_folder(
    sim_recording, sim_run, tmp_path, fmt, name
):
    import rasterio

    from groundmap.runner import run_recording

    bag = write_recording(open_recording(sim_recording), tmp_path / name, fmt)
    out = tmp_path / "run"
    cfg = dataclasses.replace(PipelineConfig(), run=RunConfig(figures=False))
    run_recording(bag, out, config=cfg, progress=False)
    expected = _data_outputs(sim_run)
    assert any(f.endswith(".tif") for f in expected)
    assert _data_outputs(out) == expected
    for f in expected:
        a, b = sim_run / f, out / f
        if f.endswith(".tif"):
            with rasterio.open(a) as ra, rasterio.open(b) as rb:
                A, B = ra.read(), rb.read()
                assert ra.transform == rb.transform, f
            assert A.shape == B.shape and A.dtype == B.dtype, f
            assert np.allclose(A, B, equal_nan=True, rtol=0, atol=1e-6), f
        else:
            assert a.read_bytes() == b.read_bytes(), f
