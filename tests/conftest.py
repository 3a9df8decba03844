"""Shared fixtures: small rigs and recordings built by the tests themselves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundmap.geometry import make_transform
from groundmap.rig import (
    CameraModel,
    ImuMount,
    Rig,
    StereoRig,
    ThermalCamera,
    VisNirScanner,
)


def small_rig() -> Rig:
    """A complete rig with every section, small images, realistic mounting."""
    K = [[320.0, 0.0, 160.0], [0.0, 320.0, 120.0], [0.0, 0.0, 1.0]]
    left = CameraModel(320, 240, K, [-0.05, 0.01, 0.0005, -0.0003, 0.0], name="left")
    right = CameraModel(320, 240, K, [-0.04, 0.008, 0.0, 0.0, 0.0], name="right")
    right_from_left = make_transform(
        Rotation.from_euler("xyz", [0.1, -0.2, 0.05], degrees=True).as_matrix(), [-0.04, 0.0002, 0.0001]
    )
    thermal = ThermalCamera(
        CameraModel(
            160, 120, [[140.0, 0.0, 80.0], [0.0, 140.0, 60.0], [0.0, 0.0, 1.0]], [-0.1, 0.02, 0, 0], name="thermal"
        ),
        make_transform(Rotation.from_euler("y", 1.0, degrees=True).as_matrix(), [0.03, -0.02, 0.0]),
    )
    visnir = VisNirScanner(64, np.linspace(400.0, 1000.0, 16), [10.0, 4.7], [150.0, 0.0, 1e-4])
    # vehicle_from_left: camera 1 m up, looking forward and 30 deg down (optical z forward, x right, y down).
    R_vehicle_from_cam = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pitch = Rotation.from_euler("y", 30.0, degrees=True).as_matrix()
    vehicle_from_left = make_transform(pitch @ R_vehicle_from_cam, [0.3, 0.02, 1.0])
    imu = ImuMount(make_transform(None, [0.0, 0.0, 0.3]))
    return Rig(
        vehicle_from_left=vehicle_from_left,
        stereo=StereoRig(left, right, right_from_left),
        thermal=thermal,
        visnir=visnir,
        imu=imu,
        clock_offsets_ns={"stereo": 0, "thermal": 1_500_000, "visnir": -250_000, "imu": 3_000_000},
        name="test-rig",
    )


@pytest.fixture
def rig() -> Rig:
    return small_rig()


@pytest.fixture
def data_dir() -> Path:
    return Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def sim_recording(tmp_path_factory) -> Path:
    """A short simulated grass-to-paved recording (demo profile), made once per test session."""
    from groundmap.sim import simulate

    out = tmp_path_factory.mktemp("sim") / "grass2s"
    return simulate(out, scenario="grass-to-paved", duration_s=2.0, profile="demo", seed=3)


@pytest.fixture(scope="session")
def sim_run(sim_recording, tmp_path_factory) -> Path:
    """groundmap run on :func:`sim_recording` (all sensors), with its report."""
    from groundmap.report.build import write_run_report
    from groundmap.runner import run_recording

    out = tmp_path_factory.mktemp("run") / "all"
    run_recording(sim_recording, out, progress=False, report=write_run_report)
    return out


@pytest.fixture(scope="session")
def demo_recording(tmp_path_factory) -> Path:
    """The demo's recording: grass-to-paved, 14 s, demo profile, seed 7 (as `groundmap demo` makes it)."""
    from groundmap.sim import simulate

    return simulate(
        tmp_path_factory.mktemp("demo") / "recording",
        scenario="grass-to-paved",
        duration_s=14.0,
        profile="demo",
        seed=7,
        disparity_every=10,
    )


@pytest.fixture(scope="session")
def demo_run(demo_recording, tmp_path_factory) -> Path:
    """groundmap run on :func:`demo_recording`, default configuration, with its report."""
    from groundmap.report.build import write_run_report
    from groundmap.runner import run_recording

    out = tmp_path_factory.mktemp("demo") / "run"
    run_recording(demo_recording, out, progress=False, report=write_run_report)
    return out


def load_benchmark(path: Path) -> object:
    """Import a benchmark script (benchmarks/ is not a package) so a smoke test can call its ``main``."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = mod  # dataclasses in the script look their module up by name
    spec.loader.exec_module(mod)
    return mod
