from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from groundmap.errors import RigError
from groundmap.rig import CameraModel, CameraModelName, RadiometricModel, Rig


def _same_rig(a: Rig, b: Rig) -> None:
    assert a.to_dict() == b.to_dict()
    assert np.array_equal(a.vehicle_from_left, b.vehicle_from_left)


def test_rig_round_trips_through_yaml(rig, tmp_path):
    path = tmp_path / "rig.yaml"
    rig.save(path)
    loaded = Rig.load(path)
    _same_rig(rig, loaded)
    # And the YAML written from the loaded rig is byte-identical: no drift on repeated saves.
    path2 = tmp_path / "rig2.yaml"
    loaded.save(path2)
    assert path.read_text() == path2.read_text()


def test_loaded_rig_exposes_typed_records(rig, tmp_path):
    rig.save(tmp_path / "rig.yaml")
    r = Rig.load(tmp_path / "rig.yaml")
    assert r.stereo is not None and r.thermal is not None and r.visnir is not None
    assert r.stereo.left.model is CameraModelName.PINHOLE_RADTAN
    assert r.stereo.baseline_m == pytest.approx(0.04, abs=1e-3)
    assert r.clock_offset_ns("thermal") == 1_500_000
    assert r.visnir.line_in_left_px().shape == (64, 2)
    assert r.thermal.radiometric.counts_to_degc(np.array([1250]))[0] == pytest.approx(25.0)


def test_radiometric_model_inverts():
    m = RadiometricModel(gain_degc_per_count=0.04, offset_degc=-273.15)
    t = np.array([-10.0, 0.0, 21.5, 60.0])
    assert np.allclose(m.counts_to_degc(m.degc_to_counts(t)), t, atol=0.02)


def test_rig_sections_are_optional(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text("groundmap_rig: 1\nimu:\n  vehicle_from_imu: [[1,0,0,0],[0,1,0,0],[0,0,1,0.2],[0,0,0,1]]\n")
    r = Rig.load(path)
    assert r.stereo is None and r.imu is not None
    assert r.imu.vehicle_from_imu[2, 3] == pytest.approx(0.2)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d["stereo"].pop("right_from_left"), r"stereo: missing required field\(s\) \['right_from_left'\]"),
        (lambda d: d["stereo"]["left"].update(K=[[1, 0], [0, 1]]), r"K: expected shape \(3, 3\)"),
        (
            lambda d: d.update(vehicle_from_left=[[1.1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
            "not orthonormal",
        ),
        (lambda d: d["stereo"]["left"].update(dist=[0.1, 0.2, 0.3]), "distortion coefficients"),
        (lambda d: d["stereo"]["left"]["K"][0].__setitem__(1, 0.7), "skew"),
        (lambda d: d["stereo"]["left"].update(model="kannala"), "unknown camera model"),
        (lambda d: d.update(clock_offsets_ns={"lidar": 3}), r"clock_offsets_ns.lidar: unknown key \(known: gnss, "),
        (lambda d: d.update(clock_offsets_ns={"imu": 0.5}), "integer number of nanoseconds"),
        (lambda d: d["visnir"].update(wavelengths_nm=[500, 400]), "strictly increasing"),
        (lambda d: d.update(extra=1), r"rig.yaml: extra: unknown key \(known: clock_offsets_ns, "),
        (lambda d: d.update(groundmap_rig=7), "schema version 7"),
    ],
)
def test_invalid_rig_files_raise_rig_error_naming_the_field(rig, tmp_path, mutate, message):
    d = rig.to_dict()
    mutate(d)
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(RigError, match=message) as info:
        Rig.load(path)
    assert str(path) in str(info.value)


def test_missing_and_malformed_rig_files_are_clear_errors(tmp_path):
    with pytest.raises(RigError, match="does not exist"):
        Rig.load(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("groundmap_rig: 1\nstereo: [unclosed\n")
    with pytest.raises(RigError, match=r"not valid YAML \(line"):
        Rig.load(bad)


def test_stereo_rig_rejects_mismatched_image_sizes():
    K = [[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]]
    from groundmap.rig import StereoRig

    T = np.eye(4)
    T[0, 3] = -0.04
    with pytest.raises(RigError, match="sizes differ"):
        StereoRig(CameraModel(100, 80, K, []), CameraModel(120, 80, K, []), T)


def test_camera_projection_matches_opencv_with_distortion(rig):
    cam = rig.stereo.left
    p = np.array([[0.1, -0.2, 2.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [50.0, 0.0, 1.0]])
    uv, inside = cam.project(p)
    ref, _ = cv2.projectPoints(p[:2].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)
    assert np.allclose(uv[:2], ref.reshape(-1, 2))
    assert inside.tolist() == [True, True, False, False]


KALIBR = """
cam0:
  T_cam_imu:
  - [0.0, -1.0, 0.0, 0.02]
  - [0.0, 0.0, -1.0, 0.01]
  - [1.0, 0.0, 0.0, -0.05]
  - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  distortion_coeffs: [-0.28, 0.07, 0.0002, 1.7e-05]
  distortion_model: radtan
  intrinsics: [458.654, 457.296, 367.215, 248.375]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
  timeshift_cam_imu: 0.0021
cam1:
  T_cn_cnm1:
  - [0.99999, 0.00231, 0.00034, -0.11007]
  - [-0.00231, 0.99997, -0.00701, 0.00039]
  - [-0.00036, 0.00701, 0.99998, -0.00085]
  - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  distortion_coeffs: [-0.28, 0.07, -0.0001, -3.5e-05]
  distortion_model: radtan
  intrinsics: [457.587, 456.134, 379.999, 255.238]
  resolution: [752, 480]
  rostopic: /cam1/image_raw
"""


def test_kalibr_camchain_imports_into_the_rig(tmp_path):
    path = tmp_path / "camchain-imucam.yaml"
    # The rotation above is rounded to 5 digits: re-orthonormalise as a user's file would be exact.
    d = yaml.safe_load(KALIBR)
    R = np.asarray(d["cam1"]["T_cn_cnm1"])[:3, :3]
    u, _, vt = np.linalg.svd(R)
    T = np.asarray(d["cam1"]["T_cn_cnm1"])
    T[:3, :3] = u @ vt
    d["cam1"]["T_cn_cnm1"] = T.tolist()
    path.write_text(yaml.safe_dump(d))
    rig = Rig.load(path)
    assert rig.stereo is not None and rig.imu is not None
    assert rig.stereo.left.fx_px == pytest.approx(458.654)
    assert rig.stereo.left.size_px == (752, 480)
    assert rig.stereo.baseline_m == pytest.approx(0.11007, rel=1e-3)
    assert np.allclose(rig.stereo.right_from_left, T)
    left_from_imu = np.asarray(d["cam0"]["T_cam_imu"])
    assert np.allclose(rig.imu.vehicle_from_imu, left_from_imu)  # vehicle_from_left defaults to identity
    assert rig.clock_offset_ns("imu") == -2_100_000


def test_kalibr_import_rejects_non_stereo_chain(tmp_path):
    path = tmp_path / "camchain.yaml"
    d = yaml.safe_load(KALIBR)
    del d["cam1"]
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(RigError, match="needs cam0 and cam1"):
        Rig.from_kalibr(path)


def _write_opencv_calibration(folder, with_size: bool):
    K1 = np.array([[534.8, 0, 335.7], [0, 534.8, 240.7], [0, 0, 1]])
    K2 = np.array([[534.8, 0, 334.6], [0, 534.8, 242.1], [0, 0, 1]])
    D1 = np.array([[0.29, -1.03, 0.0, 0.0, 0.0]])
    D2 = np.array([[-0.17, -0.11, 0.0, 0.0, 0.0]])
    R = cv2.Rodrigues(np.array([0.002, -0.004, 0.001]))[0]
    T = np.array([[-0.0836], [0.0010], [0.0013]])
    fs = cv2.FileStorage(str(folder / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for k, v in (("M1", K1), ("D1", D1), ("M2", K2), ("D2", D2)):
        fs.write(k, v)
    fs.release()
    fs = cv2.FileStorage(str(folder / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("R", R)
    fs.write("T", T)
    if with_size:
        fs.write("imageSize", np.array([[640, 480]]))
    fs.release()
    return K1, R, T


def test_opencv_stereo_calibration_imports_from_the_two_sample_files(tmp_path):
    K1, R, T = _write_opencv_calibration(tmp_path, with_size=True)
    rig = Rig.load(tmp_path / "intrinsics.yml")
    assert rig.stereo is not None
    assert np.allclose(rig.stereo.left.K, K1)
    assert np.allclose(rig.stereo.right_from_left[:3, :3], R)
    assert rig.stereo.baseline_m == pytest.approx(float(np.linalg.norm(T)))
    assert rig.stereo.left.size_px == (640, 480)


def test_opencv_import_without_image_size_says_how_to_fix(tmp_path):
    _write_opencv_calibration(tmp_path, with_size=False)
    with pytest.raises(RigError, match="image_size_px"):
        Rig.from_opencv(tmp_path / "extrinsics.yml")
    rig = Rig.from_opencv(tmp_path / "extrinsics.yml", image_size_px=(640, 480))
    assert rig.stereo is not None and rig.stereo.right.size_px == (640, 480)


@pytest.mark.parametrize(
    "dist",
    [
        [],
        [-0.3, 0.1, 0.001, -0.002],
        [-0.3, 0.1, 0.001, -0.002, 0.02],
        [-0.3, 0.1, 0.001, -0.002, 0.02, 0.01, -0.005, 0.002],
    ],
)
def test_radtan_projection_matches_opencv_for_every_coefficient_count(dist):
    cam = CameraModel(640, 480, [[500.0, 0.0, 320.0], [0.0, 505.0, 240.0], [0.0, 0.0, 1.0]], dist)
    p = np.random.default_rng(4).uniform([-1.5, -1.0, 0.5], [1.5, 1.0, 4.0], size=(500, 3))
    uv, _ = cam.project(p)
    ref, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, np.asarray(dist, float))
    assert np.allclose(uv, ref.reshape(-1, 2), atol=1e-6)
