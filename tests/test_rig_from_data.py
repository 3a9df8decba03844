"""Rigs from the data's own calibration (issue 17, item 1): EuRoC/ASL ``sensor.yaml`` and bags with ``CameraInfo`` +
``/tf_static``, used when no rig.yaml is given; the rig equals the source's values and ``groundmap run`` gives the
trajectory the equivalent rig.yaml gives."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from rosbags.rosbag1 import Writer as Writer1
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

from groundmap.cli.main import main
from groundmap.errors import ConfigError, RigError
from groundmap.geometry import invert, make_transform
from groundmap.io import open_recording
from groundmap.io.bag import DEFAULT_TOPICS, BagFormat, BagRecording
from groundmap.io.bag.decode import camera_model_from_info, stereo_from_infos
from groundmap.io.bag.tf import TF_MESSAGE, TfTree
from groundmap.io.bag.writer import write_bag
from groundmap.io.euroc import rig_from_sensor_yamls, write_sensor_yamls
from groundmap.rig import CameraModelName, Rig

# The first lines of EuRoC MH_01_easy's mav0/cam0/sensor.yaml and imu0/sensor.yaml, as ETH ASL distributes them.
EUROC_CAM0 = """# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""
EUROC_CAM1 = """# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam1 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556,
         0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024,
        -0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [457.587, 456.134, 379.999, 255.238] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28368365,  0.07451284, -0.00010473, -3.55590700e-05]
"""
EUROC_IMU0 = """#Default imu sensor yaml file
sensor_type: imu
comment: VI-Sensor IMU (ADIS16448)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0,
         0.0, 1.0, 0.0, 0.0,
         0.0, 0.0, 1.0, 0.0,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 200

# inertial sensor noise model parameters (static)
gyroscope_noise_density: 1.6968e-04     # [ rad / s / sqrt(Hz) ]   ( gyro "white noise" )
gyroscope_random_walk: 1.9393e-05       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )
accelerometer_noise_density: 2.0000e-3  # [ m / s^2 / sqrt(Hz) ]   ( accel "white noise" )
accelerometer_random_walk: 3.0000e-3    # [ m / s^3 / sqrt(Hz) ]
"""
IMAGE_CSV = "#timestamp [ns],filename\n1403636579763555584,1403636579763555584.png\n"
IMU_CSV = "#timestamp [ns],w x,w y,w z,a x,a y,a z\n" + "".join(
    f"{1403636579758555392 + i * 5_000_000},-0.0991,0.1403,0.0213,8.1477,-0.3759,-2.4026\n" for i in range(3)
)


def _t_bs(text: str) -> np.ndarray[Any, Any]:
    return np.asarray(yaml.safe_load(text)["T_BS"]["data"], dtype=np.float64).reshape(4, 4)


def _euroc_calibration(root: Path, cam0: str = EUROC_CAM0, cam1: str = EUROC_CAM1, imu0: str = EUROC_IMU0) -> Path:
    """A mav0/ with the three sensor.yaml files and one image row per camera (stamps only: nothing is decoded)."""
    mav = root / "mav0"
    for folder, text in (("cam0", cam0), ("cam1", cam1), ("imu0", imu0)):
        (mav / folder).mkdir(parents=True)
        (mav / folder / "sensor.yaml").write_text(text, encoding="utf-8")
        (mav / folder / "data.csv").write_text(IMU_CSV if folder == "imu0" else IMAGE_CSV, encoding="utf-8")
    return root


def _close(a: np.ndarray[Any, Any], b: np.ndarray[Any, Any], tol: float = 1e-9) -> bool:
    return a.shape == b.shape and bool(np.abs(a - b).max() <= tol)


def _assert_same_rig(got: Rig, want: Rig, tol: float = 1e-9) -> None:
    assert got.stereo is not None and want.stereo is not None
    assert _close(got.vehicle_from_left, want.vehicle_from_left, tol)
    assert _close(got.stereo.right_from_left, want.stereo.right_from_left, tol)
    for g, w in ((got.stereo.left, want.stereo.left), (got.stereo.right, want.stereo.right)):
        assert g.size_px == w.size_px and g.model is w.model
        assert _close(g.K, w.K, tol) and _close(g.dist, w.dist, tol)
    assert (got.imu is None) == (want.imu is None)
    if got.imu is not None and want.imu is not None:
        assert _close(got.imu.vehicle_from_imu, want.imu.vehicle_from_imu, tol)


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    rc = main(args)
    return rc, capsys.readouterr().err.strip()


# ---------------------------------------------------------------------- EuRoC sensor.yaml
def test_euroc_files_as_distributed(tmp_path: Path) -> None:
    """MH_01's own files: K, distortion, size, vehicle = body frame, right_from_left from the two T_BS, IMU mount."""
    rec = open_recording(_euroc_calibration(tmp_path), strict=False)
    rig = rec.rig
    assert rig is not None and rig.stereo is not None and rig.imu is not None
    left, right = rig.stereo.left, rig.stereo.right
    assert left.size_px == (752, 480) and left.model is CameraModelName.PINHOLE_RADTAN
    assert _close(left.K, np.array([[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]]))
    assert _close(left.dist, np.array([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]))
    assert _close(right.dist, np.array([-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05]))
    b0, b1 = _t_bs(EUROC_CAM0), _t_bs(EUROC_CAM1)
    assert _close(rig.vehicle_from_left, b0)
    assert _close(rig.stereo.right_from_left, invert(b1) @ b0)
    assert abs(rig.stereo.baseline_m - 0.110) < 0.001  # EuRoC's VI-sensor: 11 cm
    assert _close(rig.imu.vehicle_from_imu, np.eye(4))
    assert rec.rig_source.startswith("EuRoC sensor.yaml: ") and "cam1/sensor.yaml, imu0/sensor.yaml" in rec.rig_source


def test_euroc_equidistant_and_rig_yaml_wins(tmp_path: Path) -> None:
    cam = EUROC_CAM0.replace("radial-tangential", "equidistant")
    root = _euroc_calibration(tmp_path / "a", cam0=cam, cam1=EUROC_CAM1.replace("radial-tangential", "equidistant"))
    rig = open_recording(root, strict=False).rig
    assert rig is not None and rig.stereo is not None and rig.stereo.left.model is CameraModelName.PINHOLE_EQUI
    other = Rig.from_dict(rig.to_dict() | {"name": "by hand"}, "test")
    other.save(root / "mav0" / "rig.yaml")
    rec = open_recording(root, strict=False)
    assert rec.rig is not None and rec.rig.name == "by hand" and rec.rig_source == str(root / "mav0" / "rig.yaml")


def test_groundmap_sensor_yaml_gives_no_rig(tmp_path: Path) -> None:
    """groundmap's own sensor.yaml (sensor_type, comment, rate_hz) carries no calibration: no rig, as before."""
    plain = "sensor_type: camera\ncomment: groundmap left stream\nrate_hz: 7.5\n"
    root = _euroc_calibration(tmp_path, cam0=plain, cam1=plain, imu0="sensor_type: imu\n")
    rec = open_recording(root, strict=False)
    assert rec.rig is None and rec.rig_source == "none"


@pytest.mark.parametrize(
    ("cam0", "imu0", "message"),
    [
        (
            EUROC_CAM0.replace("intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv\n", ""),
            EUROC_IMU0,
            "{root}/mav0/cam0/sensor.yaml: (top level): missing required field(s) ['intrinsics']",
        ),
        (
            EUROC_CAM0.replace("distortion_coefficients:", "distortion_coeffs:"),
            EUROC_IMU0,
            "{root}/mav0/cam0/sensor.yaml: distortion_coeffs: unknown key (did you mean 'distortion_coefficients'?)",
        ),
        (
            EUROC_CAM0.replace("radial-tangential", "radtan8"),
            EUROC_IMU0,
            "{root}/mav0/cam0/sensor.yaml: distortion_model: unknown distortion model 'radtan8' "
            "(did you mean 'radtan'?)",
        ),
        (
            EUROC_CAM0.replace("  cols: 4\n", "  cols: 3\n"),
            EUROC_IMU0,
            "{root}/mav0/cam0/sensor.yaml: T_BS.cols: must be >= 4, got 3",
        ),
        (
            EUROC_CAM0,
            EUROC_IMU0.replace("rate_hz: 200", "rate_hz: [200"),
            "{root}/mav0/imu0/sensor.yaml: not valid YAML (line 16: expected ',' or ']', but got '?')",
        ),
    ],
    ids=["missing-intrinsics", "unknown-key", "unknown-model", "bad-T_BS", "damaged-yaml"],
)
def test_euroc_bad_sensor_yaml_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], cam0: str, imu0: str, message: str
) -> None:
    """A damaged sensor.yaml: one line naming the file and the field, exit 1, from info and run alike."""
    root = _euroc_calibration(tmp_path / "rec", cam0=cam0, imu0=imu0)
    want = "groundmap: error: " + message.format(root=root)
    assert _cli(["info", str(root)], capsys) == (1, want)
    assert _cli(["run", str(root), "-o", str(tmp_path / "out"), "-q"], capsys) == (1, want)
    assert not (tmp_path / "out").exists()


def test_euroc_one_camera_calibrated(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = _euroc_calibration(tmp_path, cam1="sensor_type: camera\nrate_hz: 20\n")
    assert _cli(["info", str(root)], capsys) == (
        1,
        f"groundmap: error: {root}/mav0/cam1/sensor.yaml: no camera calibration (intrinsics, resolution, T_BS) "
        "while cam0/sensor.yaml has one; a stereo rig needs both (or give a rig.yaml)",
    )


def test_write_sensor_yamls_round_trip(tmp_path: Path, rig: Rig) -> None:
    """write_sensor_yamls and rig_from_sensor_yamls are inverse to float rounding of the two transforms."""
    write_sensor_yamls(rig, tmp_path)
    found = rig_from_sensor_yamls(tmp_path)
    assert found is not None
    _assert_same_rig(found.rig, rig.replace(thermal=None, visnir=None), tol=1e-12)


# ---------------------------------------------------------------------- the run on a EuRoC folder
def _stereo_imu_rig(rig: Rig) -> Rig:
    """What EuRoC sensor.yaml can hold of a rig: the stereo pair, the vehicle (body) frame, the IMU mount."""
    return Rig(vehicle_from_left=rig.vehicle_from_left, stereo=rig.stereo, imu=rig.imu, name="equivalent")


@pytest.fixture(scope="module")
def euroc_pair(sim_recording: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Rig]:
    """The simulated recording's stereo + IMU as a EuRoC folder (mav0/, sensor.yaml, no rig.yaml), and the same
    data with the equivalent rig.yaml instead."""
    base = tmp_path_factory.mktemp("euroc")
    rig = _stereo_imu_rig(Rig.load(sim_recording / "rig.yaml"))
    euroc, with_yaml = base / "MH_sim", base / "MH_sim_yaml"
    for folder in ("cam0", "cam1", "imu0"):
        shutil.copytree(sim_recording / folder, euroc / "mav0" / folder)
    write_sensor_yamls(rig, euroc / "mav0", {"cam0": 7.5, "cam1": 7.5})
    shutil.copytree(euroc / "mav0", with_yaml / "mav0")
    for folder in ("cam0", "cam1", "imu0"):  # the equivalent folder is groundmap's own: plain sensor.yaml
        (with_yaml / "mav0" / folder / "sensor.yaml").write_text("sensor_type: camera\nrate_hz: 7.5\n")
    rig.save(with_yaml / "mav0" / "rig.yaml")
    return euroc, with_yaml, rig


def _trajectory(run: Path) -> np.ndarray[Any, Any]:
    return np.loadtxt(run / "trajectory.tum")


def test_euroc_run_uses_its_calibration(
    euroc_pair: tuple[Path, Path, Rig], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    euroc, with_yaml, rig = euroc_pair
    rec = open_recording(euroc)
    assert rec.rig is not None
    _assert_same_rig(rec.rig, rig)
    assert main(["run", str(euroc), "-o", str(tmp_path / "a"), "-q"]) == 0
    assert main(["run", str(with_yaml), "-o", str(tmp_path / "b"), "-q"]) == 0
    capsys.readouterr()
    a, b = _trajectory(tmp_path / "a"), _trajectory(tmp_path / "b")
    assert a.shape == b.shape and a.shape[0] >= 10
    assert np.array_equal(a[:, 0], b[:, 0])
    # right_from_left goes through T_BS of cam1 and back (1e-16 apart): odometry amplifies that to micrometres.
    assert np.abs(a[:, 1:] - b[:, 1:]).max() < 1e-4
    doc = json.loads((tmp_path / "a" / "run.json").read_text())
    assert doc["rig_source"].startswith("EuRoC sensor.yaml: ") and doc["world_frame"].startswith(
        "the vehicle frame at the first pose, levelled"
    )
    assert json.loads((tmp_path / "b" / "run.json").read_text())["rig_source"] == str(with_yaml / "mav0" / "rig.yaml")


# ---------------------------------------------------------------------- bags: CameraInfo + /tf_static
@pytest.fixture(scope="module")
def bags(euroc_pair: tuple[Path, Path, Rig], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The EuRoC fixture's data as bags a ROS driver would record: images, CameraInfo (R, P of the rectification),
    Imu, /tf_static; no /groundmap/meta and no rig file beside them."""
    base = tmp_path_factory.mktemp("bags")
    rec = open_recording(euroc_pair[1])
    out = {}
    for fmt, name in (("rosbag1", "drive.bag"), ("rosbag2", "drive_ros2"), ("mcap", "drive_mcap")):
        write_bag(rec, base / name, BagFormat(fmt), DEFAULT_TOPICS, None, meta=False)
        out[fmt] = base / name
    return out


@pytest.mark.parametrize("fmt", ["rosbag1", "rosbag2", "mcap"])
def test_bag_rig_from_camera_info_and_tf(bags: dict[str, Path], euroc_pair: tuple[Path, Path, Rig], fmt: str) -> None:
    rec = BagRecording(bags[fmt])
    assert rec.rig is not None
    _assert_same_rig(rec.rig, euroc_pair[2])
    assert rec.rig_source == (
        "CameraInfo /stereo/left/camera_info, /stereo/right/camera_info + /tf_static "
        "(base_link -> left_camera_optical, base_link -> imu)"
    )
    assert not rec.issues


def test_bag_run_same_trajectory(
    bags: dict[str, Path], euroc_pair: tuple[Path, Path, Rig], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["run", str(bags["rosbag1"]), "-o", str(tmp_path / "bag"), "-q"]) == 0
    assert main(["run", str(euroc_pair[1]), "-o", str(tmp_path / "folder"), "-q"]) == 0
    capsys.readouterr()
    a, b = _trajectory(tmp_path / "bag"), _trajectory(tmp_path / "folder")
    assert a.shape == b.shape and np.array_equal(a[:, 0], b[:, 0])
    assert np.abs(a[:, 1:] - b[:, 1:]).max() < 1e-4
    assert json.loads((tmp_path / "bag" / "run.json").read_text())["rig_source"].startswith("CameraInfo ")


def test_bag_vehicle_frame(bags: dict[str, Path], euroc_pair: tuple[Path, Path, Rig]) -> None:
    """vehicle_frame names another frame: the camera's mount is then the identity (left_camera_optical itself)."""
    rec = BagRecording(bags["mcap"], vehicle_frame="left_camera_optical")
    assert rec.rig is not None and _close(rec.rig.vehicle_from_left, np.eye(4))
    with pytest.raises(ConfigError, match=r"vehicle frame 'chassis' is not in /tf_static or /tf \(frames: base_link, "):
        BagRecording(bags["mcap"], vehicle_frame="chassis")


# ---------------------------------------------------------------------- CameraInfo decoding, hand-made bags
class _Info:
    """A CameraInfo as rosbags deserialises it (ROS 2 names: k, d, r, p)."""

    def __init__(self, K: Any, D: Any, R: Any, P: Any, model: str, frame: str = "cam", w: int = 640, h: int = 480):
        self.k, self.d = np.asarray(K, float).reshape(-1), np.asarray(D, float)
        self.r, self.p = np.asarray(R, float).reshape(-1), np.asarray(P, float).reshape(-1)
        self.distortion_model, self.width, self.height = model, w, h
        self.header = type("H", (), {"frame_id": frame})()


K = np.array([[500.0, 0, 320], [0, 501.0, 240], [0, 0, 1]])


@pytest.mark.parametrize(
    ("model", "D", "want"),
    [
        ("plumb_bob", [0.1, -0.02, 0.001, 0.002, 0.003], CameraModelName.PINHOLE_RADTAN),
        ("rational_polynomial", [0.1, -0.02, 0.001, 0.002, 0.003, 0.01, 0.002, 0.0001], CameraModelName.PINHOLE_RADTAN),
        ("equidistant", [0.01, 0.002, -0.001, 0.0005], CameraModelName.PINHOLE_EQUI),
    ],
)
def test_camera_info_models(model: str, D: list[float], want: CameraModelName) -> None:
    cam = camera_model_from_info(_Info(K, D, np.eye(3), np.c_[K, np.zeros(3)], model))
    assert cam.model is want and _close(cam.dist, np.asarray(D)) and _close(cam.K, K)


def test_camera_info_bad_models() -> None:
    with pytest.raises(Exception, match=r"distortion_model 'rational_polynomial' takes 8 coefficients in D, got 5"):
        camera_model_from_info(_Info(K, [0.1] * 5, np.eye(3), np.c_[K, np.zeros(3)], "rational_polynomial"))
    with pytest.raises(Exception, match=r"distortion_model 'kannala' is not supported \(supported: plumb_bob, "):
        camera_model_from_info(_Info(K, [0.1] * 4, np.eye(3), np.c_[K, np.zeros(3)], "kannala"))


def test_rectified_pair_from_p() -> None:
    """Rectified images: both cameras are P's (no distortion), baseline -Tx/fx of the right P."""
    R1 = Rotation.from_euler("xyz", [0.5, -1.0, 0.2], degrees=True).as_matrix()
    P1 = np.c_[np.array([[480.0, 0, 300], [0, 480, 230], [0, 0, 1]]), np.zeros(3)]
    P2 = P1.copy()
    P2[0, 3] = -480.0 * 0.12
    left = _Info(K, [0.1, 0.0, 0.0, 0.0, 0.0], R1, P1, "plumb_bob")
    right = _Info(K, [0.1, 0.0, 0.0, 0.0, 0.0], np.eye(3), P2, "plumb_bob")
    st = stereo_from_infos(left, right, rectified=True)
    assert _close(st.left.K, P1[:, :3]) and st.left.dist.size == 0 and st.right.dist.size == 0
    assert _close(st.right_from_left, make_transform(None, [-0.12, 0.0, 0.0]))
    raw = stereo_from_infos(left, right)  # the raw images: R's of both sides respected
    assert _close(raw.right_from_left, make_transform(None, [-0.12, 0, 0]) @ make_transform(R1))


def test_tf_tree_chains_both_ways() -> None:
    tf = TfTree()
    a = make_transform(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [1.0, 2.0, 0.5])
    b = make_transform(Rotation.from_euler("x", -100, degrees=True).as_matrix(), [0.1, 0.0, 0.2])
    tf.add("base_link", "camera_link", a, static=True)
    tf.add("/camera_link", "camera_optical", b, static=True)
    tf.add("odom", "base_link", make_transform(None, [5.0, 0, 0]), static=False)
    tf.add("base_link", "imu_link", make_transform(None, [0.0, 0, 0.3]), static=True)
    got = tf.lookup("base_link", "camera_optical")
    assert got is not None and _close(got, a @ b)
    back = tf.lookup("camera_optical", "imu_link")
    assert back is not None and _close(back, invert(a @ b) @ make_transform(None, [0.0, 0, 0.3]))
    assert tf.lookup("base_link", "nowhere") is None


def _hand_bag(path: Path, infos: dict[str, str], images: list[str]) -> Path:
    """A ROS 1 bag: mono8 images on ``images`` and CameraInfo topics ``infos`` (topic -> frame id), one each."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF_MESSAGE))
    T = ts.types
    w = Writer1(path)
    w.open()
    stamp = T["builtin_interfaces/msg/Time"](sec=1, nanosec=0)
    for topic in images:
        c = w.add_connection(topic, "sensor_msgs/msg/Image", typestore=ts)
        frame = "left_optical" if "left" in topic else "right_optical"
        msg = T["sensor_msgs/msg/Image"](
            header=T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame),
            height=4,
            width=4,
            encoding="mono8",
            is_bigendian=0,
            step=4,
            data=np.zeros(16, np.uint8),
        )
        w.write(c, 1_000_000_000, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
    for topic, frame in infos.items():
        c = w.add_connection(topic, "sensor_msgs/msg/CameraInfo", typestore=ts)
        msg = T["sensor_msgs/msg/CameraInfo"](
            header=T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame),
            height=4,
            width=4,
            distortion_model="plumb_bob",
            D=np.zeros(5),
            K=np.array([4.0, 0, 2, 0, 4, 2, 0, 0, 1]),
            R=np.eye(3).reshape(-1),
            P=np.array([4.0, 0, 2, -0.4 if "right" in frame else 0.0, 0, 4, 2, 0, 0, 0, 1, 0]),
            binning_x=0,
            binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )
        w.write(c, 1_000_000_000, ts.serialize_ros1(msg, "sensor_msgs/msg/CameraInfo"))
    w.close()
    return path


def test_camera_info_matched_by_frame_id(tmp_path: Path) -> None:
    """CameraInfo topics not beside the images are matched to them by frame_id; no /tf_static: said once."""
    bag = _hand_bag(
        tmp_path / "a.bag",
        {"/calib/a": "left_optical", "/calib/b": "right_optical"},
        ["/cam/left/image_raw", "/cam/right/image_raw"],
    )
    rec = BagRecording(bag, strict=False)
    assert rec.topics.left_info == "/calib/a" and rec.topics.right_info == "/calib/b"
    assert rec.rig is not None and rec.rig.stereo is not None and abs(rec.rig.stereo.baseline_m - 0.1) < 1e-12
    assert [str(i) for i in rec.issues] == [
        "left: skipped: no /tf_static or /tf: the vehicle frame is the left camera's optical frame (x right, y "
        "down, z forward), not a z-up vehicle frame; give a rig.yaml or name the vehicle frame (vehicle_frame=...)"
    ]


def test_ambiguous_camera_topics_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = _hand_bag(tmp_path / "b.bag", {}, ["/front/left/image_raw", "/rear/left/image_raw", "/front/right/image_raw"])
    assert _cli(["info", str(bag)], capsys) == (
        1,
        "groundmap: error: cannot tell which topic is the left stream: candidates /front/left/image_raw, "
        "/rear/left/image_raw; choose one with --topic left=TOPIC (or BagTopics(left=...))",
    )


def test_ambiguous_camera_info_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = _hand_bag(
        tmp_path / "c.bag",
        {"/calib/a": "left_optical", "/calib/b": "left_optical", "/calib/c": "right_optical"},
        ["/cam/left/image_raw", "/cam/right/image_raw"],
    )
    assert _cli(["info", str(bag)], capsys) == (
        1,
        f"groundmap: error: {bag}: cannot tell which CameraInfo topic belongs to the left images (frame "
        "'left_optical'): candidates /calib/a, /calib/b; choose one with --topic left_info=TOPIC "
        "(or BagTopics(left_info=...))",
    )


def test_rig_error_is_rig_error(tmp_path: Path) -> None:
    root = _euroc_calibration(tmp_path, cam0=EUROC_CAM0.replace("resolution: [752, 480]", "resolution: [752]"))
    with pytest.raises(RigError, match=r"cam0/sensor.yaml: resolution: expected 2 integers \[width, height\], got 1"):
        open_recording(root, strict=False)
