"""KITTI sources (groundmap.io.kitti): raw drives and odometry sequences written from a simulated run, their rigs
against the calibration files, runs against the folder run, eval against the ground truth they carry, bad input.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundmap.cli.main import EXIT_DATA_ERROR, main
from groundmap.errors import RecordingError
from groundmap.geometry import OutOfRange, Trajectory, invert
from groundmap.io import guess_source, open_recording
from groundmap.io.kitti import (
    KITTI_VELO_HEIGHT_M,
    KittiOdometryRecording,
    KittiRawRecording,
    write_kitti_odometry,
    write_kitti_raw,
)
from groundmap.io.tum import read_tum
from groundmap.types import Sensor

RUN_FAST = ["-q", "--set", "run.figures=false", "--set", "run.cloud=false"]


@pytest.fixture(scope="module")
def kitti(sim_recording, tmp_path_factory) -> dict[str, Path]:
    """The session's 2 s simulated recording as a KITTI raw drive (sync and extract) and odometry sequence."""
    root = tmp_path_factory.mktemp("kitti")
    return {
        "sync": write_kitti_raw(sim_recording, root / "raw"),
        "extract": write_kitti_raw(sim_recording, root / "raw", drive=2, kind="extract"),
        "odometry": write_kitti_odometry(sim_recording, root / "odometry", sequence=4),
    }


def _calib(path: Path) -> dict[str, np.ndarray]:
    """The numeric lines of a KITTI calibration file, parsed here independently of the reader."""
    out = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        with contextlib.suppress(ValueError):  # calib_time
            out[key] = np.array([float(x) for x in rest.split()])
    return out


def _rt(c: dict[str, np.ndarray]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = c["R"].reshape(3, 3)
    T[:3, 3] = c["T"]
    return T


def _lift(h: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = h
    return T


def _tx(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


# ---------------------------------------------------------------------- rigs from the calibration files
@pytest.mark.parametrize(("cameras", "cl", "cr"), [("gray", 0, 1), ("color", 2, 3)])
def test_raw_rig_equals_the_calibration_files(kitti, cameras, cl, cr):
    drive = kitti["sync"]
    rec = open_recording(drive, cameras=cameras)
    assert guess_source(drive) == "kitti" and isinstance(rec, KittiRawRecording)
    c2c = _calib(drive.parent / "calib_cam_to_cam.txt")
    velo_from_imu = _rt(_calib(drive.parent / "calib_imu_to_velo.txt"))
    cam0_from_velo = _rt(_calib(drive.parent / "calib_velo_to_cam.txt"))
    P_l, P_r = c2c[f"P_rect_0{cl}"].reshape(3, 4), c2c[f"P_rect_0{cr}"].reshape(3, 4)
    rect0 = np.eye(4)
    rect0[:3, :3] = c2c["R_rect_00"].reshape(3, 3)
    vehicle_from_imu = _lift(KITTI_VELO_HEIGHT_M + velo_from_imu[2, 3])
    left_from_vehicle = _tx(P_l[0, 3] / P_l[0, 0]) @ rect0 @ cam0_from_velo @ velo_from_imu @ invert(vehicle_from_imu)
    rig = rec.rig
    st = rig.stereo
    np.testing.assert_allclose(st.left.K, P_l[:, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(st.right.K, P_r[:, :3], rtol=0, atol=1e-9)
    assert st.left.dist.size == 0 and st.right.dist.size == 0
    assert st.left.size_px == tuple(int(v) for v in c2c[f"S_rect_0{cl}"])
    expected_rfl = _tx(P_r[0, 3] / P_r[0, 0] - P_l[0, 3] / P_l[0, 0])
    np.testing.assert_allclose(st.right_from_left, expected_rfl, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rig.vehicle_from_left, invert(left_from_vehicle), rtol=0, atol=1e-9)
    np.testing.assert_allclose(rig.imu.vehicle_from_imu, vehicle_from_imu, rtol=0, atol=1e-9)
    assert rec.rig_source == (
        f"KITTI calibration: {drive.parent / 'calib_cam_to_cam.txt'}, calib_imu_to_velo.txt, calib_velo_to_cam.txt "
        f"(image_0{cl}/image_0{cr})"
    )
    # The simulated rig's rectified baseline (the fixture's cameras 2/3 are the same pair as 0/1).
    assert st.baseline_m == pytest.approx(0.04, abs=1e-4)


def test_a_date_folder_opens_its_one_drive_and_lists_several(kitti, drive_copy):
    assert open_recording(drive_copy.parent).drive == drive_copy
    shutil.copytree(drive_copy, drive_copy.parent / "2011_09_26_drive_0002_sync")
    with pytest.raises(RecordingError) as err:
        open_recording(drive_copy.parent)
    assert str(err.value) == (
        f"{drive_copy.parent}: holds 2 KITTI drives (2011_09_26_drive_0001_sync, 2011_09_26_drive_0002_sync): open "
        "one of them"
    )


def test_odometry_rig_equals_calib_txt(kitti, sim_recording):
    seq = kitti["odometry"]
    rec = open_recording(seq)
    assert guess_source(seq) == "kitti" and isinstance(rec, KittiOdometryRecording)
    c = _calib(seq / "calib.txt")
    P0, P1 = c["P0"].reshape(3, 4), c["P1"].reshape(3, 4)
    rect0_from_velo = np.vstack([c["Tr"].reshape(3, 4), [0, 0, 0, 1]])
    st = rec.rig.stereo
    assert rec.rig_source == f"KITTI calibration: {seq / 'calib.txt'} (P0, P1, Tr)"
    np.testing.assert_allclose(st.left.K, P0[:, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(st.right.K, P1[:, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(st.right_from_left, _tx(P1[0, 3] / P1[0, 0]), rtol=0, atol=1e-9)
    expected = _lift(KITTI_VELO_HEIGHT_M) @ invert(rect0_from_velo)
    np.testing.assert_allclose(rec.rig.vehicle_from_left, expected, rtol=0, atol=1e-9)
    # The writer put the Velodyne 1.73 m above the simulated vehicle's origin: the vehicle frames coincide, and the
    # left camera is the simulated left camera rectified (same position).
    sim_rig = open_recording(sim_recording).rig
    np.testing.assert_allclose(rec.rig.vehicle_from_left[:3, 3], sim_rig.vehicle_from_left[:3, 3], atol=1e-9)
    assert st.left.size_px == sim_rig.stereo.left.size_px


def test_published_calibration_format_reads(tmp_path):
    """The files as distributed: calib_time lines, 7 significant digits (rotations orthonormal to ~1e-7 only),
    trailing spaces, delta_f/delta_c lines; KITTI's 2011_09_26 values. The chain puts the grey left camera ~1.65 m
    above the road, looking forward, 0.54 m left of the right one (the published setup)."""
    date = tmp_path / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    p_rect = "7.215377e+02 0.000000e+00 6.095593e+02 {tx} 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 "
    p_rect += "0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 "
    r_rect = "9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 "
    r_rect += "4.351614e-03 9.999631e-01 "
    cam = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for k, tx in enumerate(("0.000000e+00", "-3.875744e+02", "4.485728e+01", "-3.395242e+02")):
        cam += [
            f"S_rect_0{k}: 1.242000e+03 3.750000e+02",
            f"R_rect_0{k}: {r_rect}",
            f"P_rect_0{k}: " + p_rect.format(tx=tx),
        ]
    date.mkdir()
    (date / "calib_cam_to_cam.txt").write_text("\n".join(cam) + "\n")
    (date / "calib_imu_to_velo.txt").write_text(
        "calib_time: 25-May-2012 16:47:16\nR: 9.999976e-01 7.553071e-04 -2.035826e-03 -7.854027e-04 9.998898e-01 "
        "-1.482298e-02 2.024406e-03 1.482454e-02 9.998881e-01\nT: -8.086759e-01 3.195559e-01 -7.997231e-01\n"
    )
    (date / "calib_velo_to_cam.txt").write_text(
        "calib_time: 15-Mar-2012 11:37:16\nR: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 "
        "-9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02\nT: -4.069766e-03 -7.631618e-02 -2.717806e-01\n"
        "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n"
    )
    for k in range(4):
        (drive / f"image_0{k}" / "data").mkdir(parents=True)
        (drive / f"image_0{k}" / "timestamps.txt").write_text("2011-09-26 13:02:25.964389445\n")
    (drive / "oxts" / "data").mkdir(parents=True)
    (drive / "oxts" / "timestamps.txt").write_text("")
    rec = KittiRawRecording(drive)
    rig = rec.rig
    assert rig.stereo.baseline_m == pytest.approx(387.5744 / 721.5377, abs=1e-12)
    assert rig.stereo.left.size_px == (1242, 375)
    assert rig.vehicle_from_left[2, 3] == pytest.approx(1.65, abs=0.02)  # camera height above the road
    np.testing.assert_allclose(rig.vehicle_from_left[:3, 2], [1, 0, 0], atol=0.02)  # optical axis forward
    np.testing.assert_allclose(rig.vehicle_from_left[:3, 0], [0, -1, 0], atol=0.02)  # image x to the right
    assert rig.imu.vehicle_from_imu[2, 3] == pytest.approx(1.73 - 0.7997231, abs=1e-9)
    assert rec.n_stereo_pairs == 0 and rec.imu() is None
    assert [i.detail for i in rec.issues] == [
        "1 of 1 images of image_00/ are missing, their frames are skipped (first: "
        f"{drive / 'image_00' / 'data' / '0000000000.png'})",
        "1 of 1 images of image_01/ are missing, their frames are skipped (first: "
        f"{drive / 'image_01' / 'data' / '0000000000.png'})",
    ]
    # The colour pair: P_rect_02/03 (their Tx: cameras 2 and 3 sit 6 cm left and 47 cm right of camera 0).
    color = KittiRawRecording(drive, cameras="color").rig
    assert color.stereo.baseline_m == pytest.approx((339.5242 + 44.85728) / 721.5377, abs=1e-12)


# ---------------------------------------------------------------------- streams
def test_raw_streams_oxts_gnss_and_truth(kitti, sim_recording):
    rec = open_recording(kitti["sync"])
    folder = open_recording(sim_recording)
    assert rec.sensors == {Sensor.STEREO, Sensor.IMU, Sensor.GNSS}
    assert rec.n_stereo_pairs == folder.n_stereo_pairs and rec.issues == []
    # Stereo stamps are the folder's common clock (text datetimes keep every nanosecond).
    assert [p.t_ns for p in rec.stereo_pairs()] == [p.t_ns for p in folder.stereo_pairs()]
    imu, gnss, truth = rec.imu(), rec.oxts_fixes(), rec.ground_truth()
    assert imu is not None and gnss is not None and truth is not None
    assert len(imu) == len(gnss) == len(truth) == rec.n_stereo_pairs  # sync: one fix a frame
    assert gnss.lat_deg[0] == pytest.approx(49.011, abs=1e-12) and set(gnss.posmode) == {4}
    # The truth (vehicle = the IMU's axes on the road) against the simulator's, through the IMU mount.
    sim_truth = _sim_truth(sim_recording)
    S = folder.rig.imu.vehicle_from_imu @ invert(rec.rig.imu.vehicle_from_imu)  # sim vehicle from KITTI vehicle
    T = sim_truth.interpolate(truth.t_ns) @ S
    expected = invert(T[0]) @ T
    np.testing.assert_allclose(truth.world_from_body, expected, atol=1e-6)
    # The OXTS orientation is earth (ENU, the terrain's x east) from IMU: the simulator's truth rotation.
    R_imu = (sim_truth.interpolate(imu.t_ns) @ folder.rig.imu.vehicle_from_imu)[:, :3, :3]
    q = imu.quat_wxyz
    R = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(R, R_imu, atol=1e-9)
    assert np.median(np.linalg.norm(imu.accel_mps2, axis=1)) == pytest.approx(9.81, abs=0.1)


def test_extract_images_are_rectified_like_sync(kitti):
    """_extract holds the raw images; the source rectifies them with K, D, R_rect, P_rect to what _sync holds."""
    sync, extract = open_recording(kitti["sync"]), open_recording(kitti["extract"])
    assert not extract.rectified and sync.rectified
    assert len(extract.imu()) > 5 * len(sync.imu())  # every IMU sample, not one a frame
    a, b = next(sync.stereo_pairs()), next(extract.stereo_pairs())
    for x, y in ((a.left.load(), b.left.load()), (a.right.load(), b.right.load())):
        assert x.shape == y.shape
        diff = np.abs(x.astype(np.int16) - y.astype(np.int16))
        # grey-then-remap vs remap-then-grey, both bilinear: rounding only, inside the image.
        assert np.median(diff) <= 1 and np.mean(diff) < 1.0


# ---------------------------------------------------------------------- runs and eval
def _relative(traj: Trajectory) -> np.ndarray:
    return invert(traj.world_from_body[0]) @ traj.world_from_body


def test_run_on_the_raw_drive_matches_the_folder_run_and_eval_scores_it(
    kitti, sim_recording, sim_run, tmp_path, capsys
):
    """The same pairs, rectified by the writer as the stereo stage rectifies them (then an identity remap): the
    trajectory agrees with the folder run's within 1 mm and 0.01 deg over the 1.5 m driven (measured: 14 um,
    0.0007 deg; the rest of the difference is the rounding of grey-then-rectify vs rectify-then-grey). The run's
    vehicle is the IMU's axes, the folder's the simulated chassis: compared through the IMU mount."""
    out = tmp_path / "out"
    assert main(["run", str(kitti["sync"]), "-o", str(out), *RUN_FAST]) == 0
    kitti_traj, folder_traj = read_tum(out / "trajectory.tum"), read_tum(sim_run / "trajectory.tum")
    np.testing.assert_array_equal(kitti_traj.t_ns, folder_traj.t_ns)
    folder_rig, kitti_rig = open_recording(sim_recording).rig, open_recording(kitti["sync"]).rig
    S = folder_rig.imu.vehicle_from_imu @ invert(kitti_rig.imu.vehicle_from_imu)
    mine = S @ _relative(kitti_traj) @ invert(S)
    theirs = _relative(folder_traj)
    assert np.linalg.norm(theirs[-1, :3, 3]) > 1.0
    assert np.abs(mine[:, :3, 3] - theirs[:, :3, 3]).max() < 1e-3
    dR = Rotation.from_matrix(np.swapaxes(mine[:, :3, :3], 1, 2) @ theirs[:, :3, :3]).magnitude()
    assert np.degrees(dR).max() < 0.01
    capsys.readouterr()
    assert main(["eval", str(out), "--truth", str(kitti["sync"]), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out.split("\nmetrics written")[0])
    assert metrics["truth_source"].startswith("KITTI OXTS")
    tr = metrics["trajectory"]
    assert tr["frames"] == len(kitti_traj) and tr["pairs"] > 0
    assert 0 < tr["translation_error_pct"] < 1.0 and tr["ate_rmse_m"] < 2e-3
    assert "layers" not in metrics and "changes" not in metrics
    assert json.loads((out / "metrics.json").read_text()) == metrics


def test_run_on_the_odometry_sequence_and_eval_against_poses(kitti, sim_run, tmp_path, capsys):
    """Vehicle frames coincide here (the Velodyne 1.73 m above the chassis origin); stamps start at 0."""
    out = tmp_path / "out"
    assert main(["run", str(kitti["odometry"]), "-o", str(out), *RUN_FAST]) == 0
    mine, theirs = read_tum(out / "trajectory.tum"), read_tum(sim_run / "trajectory.tum")
    assert mine.t_ns[0] == 0 and len(mine) == len(theirs)
    # times.txt holds microseconds (%e): the stamps agree to 1 us.
    assert np.abs((mine.t_ns - mine.t_ns[0]) - (theirs.t_ns - theirs.t_ns[0])).max() <= 1000
    assert np.abs(_relative(mine)[:, :3, 3] - _relative(theirs)[:, :3, 3]).max() < 1e-3
    capsys.readouterr()
    assert main(["eval", str(out), "--truth", str(kitti["odometry"]), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out.split("\nmetrics written")[0])
    assert metrics["truth_source"] == "KITTI odometry poses (04.txt)"
    assert 0 < metrics["trajectory"]["translation_error_pct"] < 1.0
    assert metrics["trajectory"]["ate_rmse_m"] < 2e-3


def test_eval_without_ground_truth_says_so(kitti, tmp_path, capsys):
    seq = tmp_path / "odometry" / "sequences" / "04"
    shutil.copytree(kitti["odometry"], seq)  # without ../../poses/04.txt
    run = tmp_path / "run"
    run.mkdir()
    assert main(["eval", str(run), "--truth", str(seq)]) == EXIT_DATA_ERROR
    assert capsys.readouterr().err.strip() == (
        f"groundmap: error: {seq}: no ground truth: evaluation needs a simulated recording (truth/), a KITTI raw "
        "drive with oxts/ or a KITTI odometry sequence with poses/NN.txt"
    )


# ---------------------------------------------------------------------- bad input
@pytest.fixture
def drive_copy(kitti, tmp_path) -> Path:
    src = kitti["sync"]
    dst = tmp_path / src.parent.name / src.name
    shutil.copytree(src, dst)
    for f in src.parent.glob("calib_*.txt"):
        shutil.copy(f, dst.parent / f.name)
    return dst


def _error(argv: list[str], capsys) -> tuple[int, str]:
    capsys.readouterr()
    rc = main(argv)
    return rc, capsys.readouterr().err.strip()


def test_missing_calibration_file(drive_copy, tmp_path, capsys):
    (drive_copy.parent / "calib_velo_to_cam.txt").unlink()
    rc, err = _error(["run", str(drive_copy), "-o", str(tmp_path / "out"), "-q"], capsys)
    assert rc == EXIT_DATA_ERROR
    assert err == (
        f"groundmap: error: {drive_copy.parent / 'calib_velo_to_cam.txt'}: calibration file is missing (a KITTI raw "
        "drive keeps calib_cam_to_cam.txt, calib_imu_to_velo.txt and calib_velo_to_cam.txt in the date folder "
        f"beside {drive_copy.name})"
    )
    assert not (tmp_path / "out").exists()


def test_images_without_stamps(drive_copy, tmp_path, capsys):
    stamps = drive_copy / "image_01" / "timestamps.txt"
    lines = stamps.read_text().splitlines()
    stamps.write_text("\n".join(lines[:-1]) + "\n")
    rc, err = _error(["info", str(drive_copy)], capsys)
    assert rc == EXIT_DATA_ERROR
    assert err == (
        f"groundmap: error: {stamps}: {len(lines)} images in image_01/data/ but {len(lines) - 1} stamps (first image "
        f"without a stamp: {len(lines) - 1:010d}.png)"
    )


def test_malformed_oxts_line(drive_copy, tmp_path, capsys):
    f = drive_copy / "oxts" / "data" / "0000000003.txt"
    values = f.read_text().split()
    f.write_text(" ".join(values[:-1]) + "\n")
    rc, err = _error(["run", str(drive_copy), "-o", str(tmp_path / "out"), "-q"], capsys)
    assert rc == EXIT_DATA_ERROR
    assert err == (
        f"groundmap: error: {f}: line 1: expected 30 values (lat lon alt roll pitch yaw ... orimode), got 29"
    )
    f.write_text(" ".join([values[0], "x", *values[2:]]) + "\n")
    rc, err = _error(["info", str(drive_copy)], capsys)
    assert err.endswith(f"{f}: line 1: value 2 (lon) 'x' is not a number") and rc == EXIT_DATA_ERROR


def test_missing_images_are_counted_skips(drive_copy):
    (drive_copy / "image_01" / "data" / "0000000005.png").unlink()
    (drive_copy / "image_01" / "data" / "0000000009.png").unlink()
    rec = open_recording(drive_copy)
    n = len((drive_copy / "image_00" / "timestamps.txt").read_text().splitlines())
    assert rec.n_stereo_pairs == n - 2
    (issue,) = rec.issues
    assert (issue.kind.value, issue.count, issue.index) == ("skipped", 2, 6)
    assert str(issue) == (
        f"right: skipped at line 6: 2 of {n} images of image_01/ are missing, their frames are skipped (first: "
        f"{drive_copy / 'image_01' / 'data' / '0000000005.png'})"
    )


def _sim_truth(recording: Path) -> Trajectory:
    rows = np.loadtxt(recording / "truth" / "poses.csv", delimiter=",", skiprows=1, dtype=str, ndmin=2)
    v = rows[:, 1:].astype(np.float64)
    T = np.tile(np.eye(4), (v.shape[0], 1, 1))
    T[:, :3, :3] = Rotation.from_quat(v[:, 3:7]).as_matrix()  # qx qy qz qw
    T[:, :3, 3] = v[:, :3]
    return Trajectory(rows[:, 0].astype(np.int64), T)


def test_odometry_poses_are_the_left_camera(kitti, sim_recording):
    """poses/NN.txt is rectified camera 0 at frame k in camera 0 at frame 0; the ground truth handed out is the
    vehicle's: the simulator's truth at the image stamps, relative to the first (to the file's 7 digits)."""
    rec = open_recording(kitti["odometry"])
    truth = rec.ground_truth()
    t_sim = np.asarray([p.t_ns for p in open_recording(sim_recording).stereo_pairs()])
    T = _sim_truth(sim_recording).interpolate(t_sim, OutOfRange.CLAMP)
    np.testing.assert_allclose(truth.world_from_body, invert(T[0]) @ T, atol=2e-5)


def test_stamps_out_of_order_name_the_stamp_file_and_line(drive_copy, tmp_path, capsys):
    stamps = drive_copy / "image_00" / "timestamps.txt"
    lines = stamps.read_text().splitlines()
    lines[2], lines[3] = lines[3], lines[2]
    stamps.write_text("\n".join(lines) + "\n")
    rc, err = _error(["run", str(drive_copy), "-o", str(tmp_path / "out"), "-q"], capsys)
    assert rc == EXIT_DATA_ERROR
    # Lines 3 and 4 swapped: line 4's stamp is the one earlier than the line before it.
    t3, t4 = (np.datetime64(ln.replace(" ", "T"), "ns").astype(np.int64) for ln in (lines[2], lines[3]))
    assert err == f"groundmap: error: {stamps}: non-monotonic stamp at line 4: {t4} ns comes after {t3} ns"


def test_odometry_summary_names_the_camera_folders(kitti):
    rec = open_recording(kitti["odometry"])
    assert [(s.name, s.sensor, s.count) for s in rec.summary()] == [
        ("left", "image_0", rec.n_stereo_pairs),
        ("right", "image_1", rec.n_stereo_pairs),
    ]


# ---------------------------------------------------------------------- a forward-looking rig (the car profile)
@pytest.fixture(scope="module")
def car_drive(tmp_path_factory) -> dict[str, Path]:
    """1 s of the simulator's car (forward stereo 1242x375, 0.54 m baseline, 1.65 m up, 10 Hz) on its road, as a
    folder and as the KITTI raw drive and odometry sequence written from it."""
    from groundmap.sim import simulate

    root = tmp_path_factory.mktemp("car")
    rec = simulate(root / "rec", scenario="road", duration_s=1.0, profile="car", seed=3)
    return {
        "folder": rec,
        "sync": write_kitti_raw(rec, root / "raw"),
        "odometry": write_kitti_odometry(rec, root / "odometry", sequence=7),
    }


@pytest.mark.slow
def test_car_rig_through_kitti_runs_as_the_folder_with_its_rig_yaml(car_drive, tmp_path, capsys):
    """A forward-looking rig written as KITTI: the rig read back puts the camera where the simulator mounted it
    (1.65 m over the road, 5 deg down; a raw drive's vehicle has the IMU's axes, which the simulator mounts
    ~0.3 deg off the chassis: measured 5.32 deg), and the KITTI runs give the folder run's trajectory."""
    assert main(["rig", "show", str(car_drive["sync"]), "--json"]) == 0
    mount = json.loads(capsys.readouterr().out)["stereo"]["mount"]
    assert mount["height_m"] == pytest.approx(1.65, abs=0.01) and mount["pitch_down_deg"] == pytest.approx(5, abs=0.5)
    runs = {}
    for kind in ("folder", "sync", "odometry"):
        out = tmp_path / kind
        assert main(["run", str(car_drive[kind]), "-o", str(out), *RUN_FAST]) == 0
        runs[kind] = read_tum(out / "trajectory.tum")
    folder_rig = open_recording(car_drive["folder"]).rig
    theirs = _relative(runs["folder"])
    assert np.linalg.norm(theirs[-1, :3, 3]) > 5.0  # 8 m/s
    for kind in ("sync", "odometry"):
        # times.txt holds seconds from the sequence's start as text: the same frames, spacing within 1 ms
        assert len(runs[kind]) == len(runs["folder"])
        dt_ns = (runs[kind].t_ns - runs[kind].t_ns[0]) - (runs["folder"].t_ns - runs["folder"].t_ns[0])
        assert np.abs(dt_ns).max() < 1_000_000
        # Each vehicle frame differs from the simulated chassis by a fixed transform: compare through the left
        # camera, which all three rigs share.
        rig = open_recording(car_drive[kind]).rig
        S = folder_rig.vehicle_from_left @ invert(rig.vehicle_from_left)
        mine = S @ _relative(runs[kind]) @ invert(S)
        err_m = np.abs(mine[:, :3, 3] - theirs[:, :3, 3]).max()
        dR = Rotation.from_matrix(np.swapaxes(mine[:, :3, :3], 1, 2) @ theirs[:, :3, :3]).magnitude()
        # The writer rectifies (bilinear) what the folder run rectifies itself: a few 0.01 px at 47 m of depth
        # limit is centimetres there. Measured over the 8 m driven: 16 mm (0.2 %) and 0.008 deg (sync).
        # The writer rectifies (bilinear) what the folder run rectifies itself: a few 0.01 px at the 47 m depth
        # limit is centimetres there. Measured over the 8 m driven: 16 mm (0.2 %), 0.008 / 0.012 deg.
        assert err_m < 5e-3 * np.linalg.norm(theirs[-1, :3, 3]) and np.degrees(dR).max() < 0.03
