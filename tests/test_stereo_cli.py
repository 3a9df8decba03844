"""``groundmap stereo`` end to end, and the stereo benchmark's quick mode."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import rasterio
import yaml
from plyfile import PlyData

from conftest import load_benchmark
from groundmap.cli.main import main
from groundmap.eval.disparity import disparity_errors
from groundmap.stereo.synthetic import demo_rig, render_pair

MB = Path(__file__).parent / "data" / "middlebury_motorcycle"
ROOT = Path(__file__).parent.parent


@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")
def test_stereo_command_on_the_rectified_middlebury_pair_writes_tiff_png_ply_and_config(tmp_path: Path) -> None:
    out = tmp_path / "mb"
    code = main(
        [
            "stereo",
            str(MB / "motorcycle_left.png"),
            str(MB / "motorcycle_right.png"),
            "--out",
            str(out),
            "--rectified",
            "--focal-px",
            "994.978",
            "--baseline-m",
            "0.193001",
            "--cx-px",
            "311.193",
            "--cy-px",
            "254.877",
            "--doffs-px",
            "31.086",
        ]
    )
    assert code == 0
    with rasterio.open(out / "disparity.tif") as src:
        disp = src.read(1)
        assert src.dtypes[0] == "float32"
    gt = np.load(MB / "motorcycle_disp.npz")["arr_0"]
    err = disparity_errors(disp, gt)
    assert err.bad_px_fraction <= 0.06 and err.density >= 0.85
    png = cv2.imread(str(out / "disparity.png"))
    assert png.shape == (500, 741, 3)
    assert np.all(png[np.isnan(disp)] == 0)
    ply = PlyData.read(str(out / "cloud.ply"))
    v = ply["vertex"]
    assert not ply.text and len(v) > 10000
    z = np.asarray(v["z"])
    assert 1.5 < np.median(z) < 4.0  # the motorcycle stands 2-4 m from the camera
    cfg = yaml.safe_load((out / "stereo_config.yaml").read_text())
    assert cfg["stereo"]["max_disparity_px"] == 64
    assert not list(out.glob(".*.part"))


def test_stereo_command_with_a_rig_and_options_writes_the_raw_cloud_in_the_vehicle_frame(tmp_path: Path) -> None:
    rig = demo_rig(160, 120)
    rig.save(tmp_path / "rig.yaml")
    pair = render_pair(rig, (), seed=2, supersample=1)
    cv2.imwrite(str(tmp_path / "l.png"), cv2.cvtColor(pair.left, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "r.png"), cv2.cvtColor(pair.right, cv2.COLOR_RGB2BGR))
    (tmp_path / "s.yaml").write_text("stereo:\n  block_size_px: 3\n")
    out = tmp_path / "o"
    code = main(
        [
            "stereo",
            str(tmp_path / "l.png"),
            str(tmp_path / "r.png"),
            "--out",
            str(out),
            "--rig",
            str(tmp_path / "rig.yaml"),
            "--ground-band",
            "--max-disparity-px",
            "48",
            "--raw-cloud",
            "--config",
            str(tmp_path / "s.yaml"),
        ]
    )
    assert code == 0
    cfg = yaml.safe_load((out / "stereo_config.yaml").read_text())["stereo"]
    assert cfg["ground_band"] is True and cfg["max_disparity_px"] == 48 and cfg["block_size_px"] == 3
    v = PlyData.read(str(out / "cloud.ply"))["vertex"]
    assert np.abs(np.median(np.asarray(v["z"]))) < 0.01  # flat ground at z = 0 in the vehicle frame


def test_stereo_command_needs_either_a_rig_or_rectified_geometry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    left, right = str(MB / "motorcycle_left.png"), str(MB / "motorcycle_right.png")
    assert main(["stereo", left, right, "--out", str(tmp_path)]) == 1
    assert "either --rig" in capsys.readouterr().err
    assert main(["stereo", left, right, "--out", str(tmp_path), "--rectified"]) == 1
    assert "--focal-px" in capsys.readouterr().err
    assert (
        main(
            [
                "stereo",
                str(tmp_path / "missing.png"),
                right,
                "--out",
                str(tmp_path),
                "--rectified",
                "--focal-px",
                "1",
                "--baseline-m",
                "1",
            ]
        )
        == 1
    )
    assert "missing" in capsys.readouterr().err
    assert (
        main(
            [
                "stereo",
                left,
                right,
                "--out",
                str(tmp_path),
                "--rectified",
                "--focal-px",
                "995",
                "--baseline-m",
                "0.19",
                "--block-size-px",
                "4",
            ]
        )
        == 1
    )
    assert "block_size_px" in capsys.readouterr().err


def test_stereo_benchmark_quick_mode_runs() -> None:
    mod: Any = load_benchmark(ROOT / "benchmarks" / "bench_stereo.py")
    assert mod.main(["--quick"]) == 0
