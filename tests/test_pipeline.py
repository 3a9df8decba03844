"""End-to-end runs of the pipeline on a short simulated recording (outputs, sensor subsets, the report)."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio

from groundmap.cli.main import main
from groundmap.io.tum import read_tum
from groundmap.runner import run_recording

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).parent / "artifacts"


def test_run_writes_every_output_in_a_readable_format(sim_run):
    rasterio = pytest.importorskip("rasterio")
    plyfile = pytest.importorskip("plyfile")
    doc = json.loads((sim_run / "run.json").read_text())
    assert doc["real_time_factor"] > 0 and doc["recording_duration_s"] == pytest.approx(2.0, abs=0.2)
    assert set(doc["sensors_used"]) == {"stereo", "thermal", "visnir", "imu"}
    assert doc["skipped"] == {}
    for name in ("elevation", "rgb", "density", "thermal", "ndvi", "vibration_rms"):
        with rasterio.open(sim_run / "layers" / f"{name}.tif") as src:
            assert src.descriptions[0].startswith(name)
            band = src.read(1).astype(np.float64)
            if name != "rgb":
                assert src.tags()["unit"] and np.isnan(src.nodata)
                assert np.isfinite(band).sum() > 100, name
    ply = plyfile.PlyData.read(str(sim_run / "cloud.ply"))
    props = [p.name for p in ply["vertex"].properties]
    assert props[:6] == ["x", "y", "z", "red", "green", "blue"] and "temperature_degc" in props
    assert ply["vertex"].count == doc["map_points"] > 1000
    traj = read_tum(sim_run / "trajectory.tum")
    assert len(traj) == doc["odometry"]["frames"] >= 10
    # world = the vehicle at the first pose (origin there), levelled by the IMU: what run.json says it is.
    w0 = np.asarray(doc["world_from_vehicle0"])
    assert np.allclose(traj.world_from_body[0], w0, atol=1e-9) and np.allclose(w0[:3, 3], 0.0)
    assert "levelled" in doc["world_frame"]
    # TUM lines are "t x y z qx qy qz qw": 8 numbers, what evo reads.
    line = next(ln for ln in (sim_run / "trajectory.tum").read_text().splitlines() if not ln.startswith("#"))
    assert len(line.split()) == 8
    assert (sim_run / "config.yaml").is_file()


def test_every_layer_is_on_the_ground_where_the_truth_is(sim_run, sim_recording, tmp_path):
    from groundmap.eval.score_run import evaluate_run

    run = shutil.copytree(sim_run, tmp_path / "run")  # eval writes metrics.json: the shared run stays as made
    m = evaluate_run(run, sim_recording)
    assert m["trajectory"]["ate_rmse_m"] < 0.05
    layers = m["layers"]
    assert layers["thermal"]["median_abs_error"] < 0.5
    assert layers["ndvi"]["mae"] < 0.05
    assert layers["elevation"]["median_abs_error"] < 0.03
    assert (run / "metrics.json").is_file() and not (sim_run / "metrics.json").exists()


def _copy_without(src: Path, dst: Path, drop: tuple[str, ...]) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(*drop, "truth"))
    return dst


def test_stereo_only_recording_runs_and_reports_every_skip(sim_recording, tmp_path):
    rec = _copy_without(sim_recording, tmp_path / "stereo_only", ("thermal0", "visnir0", "imu0"))
    doc = run_recording(rec, tmp_path / "out", progress=False)
    assert doc["sensors_used"] == ["stereo"]
    assert set(doc["skipped"]) == {"thermal", "visnir", "vibration"}
    assert "no thermal stream" in doc["skipped"]["thermal"]
    assert (tmp_path / "out" / "layers" / "elevation.tif").is_file()
    assert not (tmp_path / "out" / "layers" / "thermal.tif").exists()


def test_stereo_and_imu_recording_gets_a_vibration_layer(sim_recording, tmp_path):
    rec = _copy_without(sim_recording, tmp_path / "stereo_imu", ("thermal0", "visnir0"))
    doc = run_recording(rec, tmp_path / "out", progress=False)
    assert doc["sensors_used"] == ["imu", "stereo"]
    assert set(doc["skipped"]) == {"thermal", "visnir"}
    assert (tmp_path / "out" / "layers" / "vibration_rms.tif").is_file()


def test_a_thermal_stream_without_a_rig_entry_is_skipped_with_a_message(sim_recording, tmp_path):
    import yaml

    rec = _copy_without(sim_recording, tmp_path / "no_thermal_rig", ("visnir0", "imu0"))
    rig = yaml.safe_load((rec / "rig.yaml").read_text())
    del rig["thermal"]
    (rec / "rig.yaml").write_text(yaml.safe_dump(rig))
    doc = run_recording(rec, tmp_path / "out", progress=False)
    assert "the rig has no thermal section" in doc["skipped"]["thermal"]
    assert any("thermal: skipped" in w for w in doc["warnings"])


def test_run_cli_without_a_rig_is_one_clear_error(sim_recording, tmp_path, capsys):
    rec = _copy_without(sim_recording, tmp_path / "norig", ())
    (rec / "rig.yaml").unlink()
    assert main(["run", str(rec), "--out", str(tmp_path / "o"), "-q"]) == 1
    err = capsys.readouterr().err
    assert "no rig.yaml" in err and "--rig" in err and "Traceback" not in err


def test_report_renders_in_headless_chromium_with_every_layer(sim_run, tmp_path):
    if not CHROMIUM.exists():
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")
    report = sim_run / "report.html"
    page = report.read_text()
    layers = sorted(p.stem for p in (sim_run / "layers").glob("*.tif"))
    shown = set(re.findall(r'data-figure="layer-([a-z_]+)"', page))
    for name in layers:
        assert re.sub(r"_(red|green|blue)$", "", name) in shown, name
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "report.png"
    common = [
        str(CHROMIUM),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--enable-logging=stderr",
        "--v=0",
        "--window-size=1280,3000",
        f"--user-data-dir={tmp_path / 'profile'}",
    ]
    proc = subprocess.run(
        [*common, f"--screenshot={shot}", report.as_uri()], capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    console = [ln for ln in proc.stderr.splitlines() if "CONSOLE" in ln or "Uncaught" in ln]
    assert not console, console
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[0] > 1000 and img.std() > 10  # a real page, not a blank one
    dom = subprocess.run(
        [*common, "--dump-dom", report.as_uri()], capture_output=True, text=True, timeout=120, check=True
    ).stdout
    images = re.findall(r'data-figure="([^"]+)" src="data:image/png;base64,([^"]+)"', dom)
    assert {f"layer-{n}" for n in shown} <= {fid for fid, _ in images}
    for fid, b64 in images:
        decoded = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
        assert decoded is not None and decoded.shape[0] > 50, fid


def test_grass_to_paved_change_is_flagged_by_every_feature_group_within_two_seconds(demo_run, demo_recording):
    """Issue 8's bar on the demo scenario: the combined detector and each group alarm 0-2 s after the true change
    (the footprint entering the paved road), never before it, and nothing else."""
    from groundmap.eval.score_run import evaluate_run

    m = evaluate_run(demo_run, demo_recording)["changes"]
    assert len(m["truth_t_ns"]) == 1
    for det in ("all", "colour", "thermal", "ndvi", "vibration"):
        score = m["detectors"][det]
        assert score["detected"] == 1 and score["false_alarms"] == 0, (det, score)
        assert 0.0 <= score["delays_s"][0] <= 2.0, (det, score)


def test_the_world_is_levelled_by_the_imu_so_map_z_is_up(sim_run, sim_recording):
    """The first pose's roll and pitch are the true vehicle's (truth world z is up); its heading is zero."""
    from scipy.spatial.transform import Rotation

    from groundmap.eval.score_run import Truth
    from groundmap.geometry import OutOfRange

    traj = read_tum(sim_run / "trajectory.tum")
    truth = Truth(sim_recording).trajectory.interpolate(traj.t_ns[:1], OutOfRange.CLAMP)[0]
    yaw, pitch, roll = Rotation.from_matrix(traj.world_from_body[0, :3, :3]).as_euler("ZYX", degrees=True)
    _, t_pitch, t_roll = Rotation.from_matrix(truth[:3, :3]).as_euler("ZYX", degrees=True)
    assert abs(yaw) < 1e-6
    assert abs(pitch - t_pitch) < 0.1 and abs(roll - t_roll) < 0.1


@pytest.fixture(scope="module")
def borealtc_recording(tmp_path_factory):
    """Real BorealTC runs ASPHALT/3 then SANDY_LOAM/8 as an IMU + wheel-odometry recording (no camera)."""
    rec = tmp_path_factory.mktemp("bor") / "bor"
    args = [
        "import-borealtc",
        str(Path(__file__).parent / "data" / "borealtc"),
        "--run",
        "ASPHALT/3",
        "--run",
        "SANDY_LOAM/8",
    ]
    assert main([*args, "--out", str(rec)]) == 0
    return rec


def test_imu_and_external_odometry_without_a_rig_run_the_vibration_path(tmp_path, borealtc_recording):
    """The 'IMU + external odometry' subset: no camera, so no calibration is needed (real BorealTC data)."""
    rec = borealtc_recording
    doc = run_recording(rec, tmp_path / "out", progress=False)
    assert doc["sensors_used"] == ["imu", "odometry"] and doc["trajectory_source"] == "external odometry"
    assert {"stereo", "thermal", "visnir"} <= set(doc["skipped"])
    assert doc["patches"] > 20 and (tmp_path / "out" / "layers" / "vibration_rms.tif").is_file()


def test_vibration_is_run_on_the_imu_and_odometry_and_gives_the_same_changes(tmp_path, borealtc_recording):
    """`groundmap vibration` is `groundmap run` with the IMU + odometry plan: same config, same changes.json."""
    rec = borealtc_recording
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(
        "estimation:\n  patch: {footprint_length_m: 0.99, footprint_width_m: 0.67}\nrun: {figures: false}\n",
        encoding="utf-8",
    )
    assert main(["run", str(rec), "--out", str(tmp_path / "run"), "--config", str(cfg), "-q"]) == 0
    assert main(["vibration", str(rec), "--out", str(tmp_path / "vib"), "--config", str(cfg), "-q"]) == 0
    run_doc = json.loads((tmp_path / "run" / "changes.json").read_text())
    vib_doc = json.loads((tmp_path / "vib" / "changes.json").read_text())
    assert run_doc == vib_doc and run_doc["changes"], run_doc
    # the shorthand options are the configuration keys: the same values given as options change nothing
    assert (
        main(
            [
                "vibration",
                str(rec),
                "--out",
                str(tmp_path / "opt"),
                "--footprint-length",
                "0.99",
                "--footprint-width",
                "0.67",
                "--set",
                "run.figures=false",
                "-q",
            ]
        )
        == 0
    )
    assert json.loads((tmp_path / "opt" / "changes.json").read_text()) == run_doc


def test_8_bit_thermal_images_are_skipped_with_one_warning_not_turned_into_temperatures(sim_recording, tmp_path):
    """An 8-bit grey thermal image (a preview, not radiometric counts) gave a -90 degC layer without a word."""
    rec = shutil.copytree(sim_recording, tmp_path / "rec")
    frames = sorted((rec / "thermal0" / "data").glob("*.png"))
    for f in frames:
        counts = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(f), (counts >> 8).astype(np.uint8))
    doc = run_recording(rec, tmp_path / "run", progress=False, report=None)
    said = [w for w in doc["warnings"] if "thermal image is uint8" in w]
    assert len(said) == 1 and frames[0].parent.name in said[0]
    (rec,) = [r for r in doc["warning_records"] if r["code"] == "thermal.frame_skipped"]
    assert said[0].startswith(f"{rec['count']} of {rec['out_of']} stereo frames got no temperature")
    assert rec["count"] > 1 and rec["first_t_ns"] < rec["last_t_ns"]
    with rasterio.open(tmp_path / "run" / "layers" / "thermal.tif") as src:
        assert np.isnan(src.read(1)).all()


def test_a_rig_for_other_image_sizes_stops_the_run_with_the_cause(sim_recording, tmp_path, capsys):
    """A wrong stereo resolution in the rig skipped every frame and wrote an empty map with exit 0."""
    rec = shutil.copytree(sim_recording, tmp_path / "rec")
    rig = (rec / "rig.yaml").read_text()
    (rec / "rig.yaml").write_text(
        rig.replace("width_px: 640", "width_px: 1280").replace("height_px: 480", "height_px: 960")
    )
    assert main(["run", str(rec), "--out", str(tmp_path / "o"), "-q"]) == 1
    err = capsys.readouterr().err
    assert "left image is 640x480, the rig says 1280x960" in err and "is this the recording's rig" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) <= 3


def test_the_field_laptop_preset_halves_the_stereo_work_and_still_places_every_vis_nir_line(
    sim_run, sim_recording, tmp_path
):
    from groundmap.presets import preset

    doc = run_recording(sim_recording, tmp_path / "field", progress=False, config=preset("field-laptop"))
    full = json.loads((sim_run / "run.json").read_text(encoding="utf-8"))
    stages = {s["name"]: s for s in doc["stages"]}
    stages_full = {s["name"]: s for s in full["stages"]}
    assert stages["stereo"]["count"] == (stages_full["stereo"]["count"] + 1) // 2
    assert stages["visnir"]["count"] >= stages_full["visnir"]["count"]
    # Frames 267 ms apart: the 140 ms tolerance reaches every line between two of them (at 100 ms, a quarter
    # of the lines would be lost); only lines after the last pair may be left.
    lost = sum(w["count"] for w in doc["warning_records"] if w["code"] == "visnir.lines_unmatched")
    assert lost <= 0.05 * stages["visnir"]["count"], lost
    assert doc["patches"] >= 1
    # These are 640x480 pairs: the run says once that half-scale matching is for larger cameras.
    codes = [w["code"] for w in doc["warning_records"]]
    assert codes.count("stereo.match_scale_small") == 1
    assert "stereo.match_scale_small" not in [w["code"] for w in full["warning_records"]]
