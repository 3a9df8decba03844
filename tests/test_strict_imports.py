"""Strict calibration imports (issue 16): every field of rig.yaml, a Kalibr camchain and an OpenCV FileStorage
file is checked for type, shape and range, unknown keys are refused at every level, and the CLI says so in one
line naming the file and the field path, with exit code 1 (a typo used to drop a calibration without a word)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml

from groundmap.cli.main import main
from groundmap.errors import RigError
from groundmap.io import FolderWriter
from groundmap.rig import Rig
from groundmap.schema import Field, FieldError, check_mapping, integer, matrix, numbers
from test_rig import KALIBR


def _cli_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str]:
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # one line, no traceback
    return rc, err[0]


@pytest.fixture
def tiny_recording(rig, tmp_path) -> Path:
    """A recording the rig is checked against: `groundmap run REC --rig BAD` fails on the rig before any work."""
    with FolderWriter(tmp_path / "rec", None) as w:
        w.add_imu(1_000, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81])
        w.add_imu(2_000, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81])
    return tmp_path / "rec"


def _rig_file(rig: Rig, tmp_path: Path, mutate: Any) -> Path:
    d = rig.to_dict()
    mutate(d)
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def _rename(d: dict[str, Any], old: str, new: str) -> None:
    d[new] = d.pop(old)


RIG_CASES = [
    (
        lambda d: _rename(d["stereo"]["left"], "dist", "distortion"),
        "stereo.left.distortion: unknown key (did you mean 'dist'?)",
    ),
    (
        lambda d: _rename(d["thermal"]["radiometric"], "gain_degc_per_count", "gain_degc_per_cnt"),
        "thermal.radiometric.gain_degc_per_cnt: unknown key (did you mean 'gain_degc_per_count'?)",
    ),
    (
        lambda d: _rename(d["thermal"]["radiometric"], "offset_degc", "ofset_degc"),
        "thermal.radiometric.ofset_degc: unknown key (did you mean 'offset_degc'?)",
    ),
    (
        lambda d: d["stereo"]["right"].update(focal=3),
        "stereo.right.focal: unknown key (known: K, dist, height_px, model, name, width_px)",
    ),
    (
        lambda d: _rename(d["imu"], "vehicle_from_imu", "vehicle_from_IMU"),
        "imu.vehicle_from_IMU: unknown key (did you mean 'vehicle_from_imu'?)",
    ),
    (
        lambda d: _rename(d["visnir"]["scan_line_in_left"], "u_coeffs", "u_coefs"),
        "visnir.scan_line_in_left.u_coefs: unknown key (did you mean 'u_coeffs'?)",
    ),
    (lambda d: d["stereo"]["left"].update(width_px="320"), "stereo.left.width_px: expected an integer, got str '320'"),
    (lambda d: d["stereo"]["left"].update(width_px=0), "stereo.left.width_px: must be >= 1, got 0"),
    (
        lambda d: d["stereo"]["left"].update(dist=[0.1, "x", 0, 0]),
        "stereo.left.dist[1]: expected a number, got str 'x'",
    ),
    (
        lambda d: d["thermal"]["radiometric"].update(gain_degc_per_count="0.04"),
        "thermal.radiometric.gain_degc_per_count: expected a number, got str '0.04'",
    ),
    (
        lambda d: d["thermal"]["radiometric"].update(gain_degc_per_count=0),
        "thermal.radiometric.gain_degc_per_count: must be non-zero",
    ),
    (
        lambda d: d["thermal"]["radiometric"].update(model="linaer"),
        "thermal.radiometric.model: unknown radiometric model 'linaer' (did you mean 'linear'?)",
    ),
    (
        lambda d: d["stereo"]["left"]["K"][1].__setitem__(2, None),
        "stereo.left.K[1][2]: expected a number, got null None",
    ),
    (
        lambda d: d.update(vehicle_from_left=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        "vehicle_from_left: expected shape (4, 4), got 3 rows of 3 values",
    ),
    (lambda d: d["visnir"].update(n_pixels=64.5), "visnir.n_pixels: expected an integer, got float 64.5"),
    (
        lambda d: d["visnir"].update(wavelengths_nm={"start_nm": 400, "step_nm": 2, "cnt": 3}),
        "visnir.wavelengths_nm.cnt: unknown key (did you mean 'count'?)",
    ),
    (
        lambda d: d.update(clock_offsets_ns={"thermal": 0.5}),
        "clock_offsets_ns.thermal: must be an integer number of nanoseconds, got 0.5",
    ),
    (
        lambda d: d.update(clock_offsets_ns={"therml": 5}),
        "clock_offsets_ns.therml: unknown key (did you mean 'thermal'?)",
    ),
    (lambda d: _rename(d, "stereo", "sterep"), "sterep: unknown key (did you mean 'stereo'?)"),
    (lambda d: d["stereo"].update(left=[1, 2]), "stereo.left: expected a mapping, got list [1, 2]"),
]


@pytest.mark.parametrize(("mutate", "message"), RIG_CASES)
def test_a_rig_field_that_is_unknown_or_mistyped_is_one_line_naming_file_and_field(
    rig, tmp_path, tiny_recording, capsys, mutate, message
):
    path = _rig_file(rig, tmp_path, mutate)
    with pytest.raises(RigError) as info:
        Rig.load(path)
    assert str(info.value) == f"{path}: {message}"
    rc, line = _cli_error(capsys, ["run", str(tiny_recording), "-o", str(tmp_path / "out"), "--rig", str(path), "-q"])
    assert (rc, line) == (1, f"groundmap: error: {path}: {message}")


def _kalibr(tmp_path: Path, mutate: Any) -> Path:
    d = yaml.safe_load(KALIBR)
    T = np.asarray(d["cam1"]["T_cn_cnm1"])
    u, _, vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = u @ vt
    d["cam1"]["T_cn_cnm1"] = T.tolist()
    mutate(d)
    path = tmp_path / "camchain-imucam.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


KALIBR_CASES = [
    (
        lambda d: _rename(d["cam0"], "distortion_coeffs", "distortion_coefs"),
        "cam0.distortion_coefs: unknown key (did you mean 'distortion_coeffs'?)",
    ),
    (
        lambda d: _rename(d["cam0"], "T_cam_imu", "T_cam_imu_"),
        "cam0.T_cam_imu_: unknown key (did you mean 'T_cam_imu'?)",
    ),
    (
        lambda d: d["cam1"].update(intrinsics=[457.6, 456.1, 380.0]),
        "cam1.intrinsics: expected 4 numbers [fu, fv, pu, pv], got 3",
    ),
    (
        lambda d: d["cam0"].update(resolution="640x480"),
        "cam0.resolution: expected a list of integers [width, height], got str '640x480'",
    ),
    (lambda d: d["cam0"]["intrinsics"].__setitem__(2, "abc"), "cam0.intrinsics[2]: expected a number, got str 'abc'"),
    (lambda d: d["cam0"].update(resolution=[752.5, 480]), "cam0.resolution[0]: expected an integer, got float 752.5"),
    (
        lambda d: d["cam1"].update(distortion_model="radtn"),
        "cam1.distortion_model: unknown Kalibr distortion model 'radtn' (did you mean 'radtan'?)",
    ),
    (lambda d: d["cam1"].pop("T_cn_cnm1"), "cam1: missing required field(s) ['T_cn_cnm1']"),
    (
        lambda d: d["cam0"].update(timeshift_cam_imu="0.002"),
        "cam0.timeshift_cam_imu: expected a number, got str '0.002'",
    ),
]


def test_a_valid_kalibr_camchain_still_imports(tmp_path):
    rig = Rig.load(_kalibr(tmp_path, lambda d: None))
    assert rig.stereo is not None and rig.imu is not None and rig.stereo.left.dist.size == 4


@pytest.mark.parametrize(("mutate", "message"), KALIBR_CASES)
def test_a_malformed_kalibr_camchain_is_one_line_and_exit_1_not_an_internal_error(
    tmp_path, tiny_recording, capsys, mutate, message
):
    path = _kalibr(tmp_path, mutate)
    with pytest.raises(RigError) as info:
        Rig.load(path)
    assert str(info.value) == f"{path}: {message}"
    rc, line = _cli_error(capsys, ["run", str(tiny_recording), "-o", str(tmp_path / "out"), "--rig", str(path), "-q"])
    assert (rc, line) == (1, f"groundmap: error: {path}: {message}")


def test_a_kalibr_imu_file_is_named_for_what_it_is(tmp_path):
    path = tmp_path / "imu.yaml"
    path.write_text("imu0:\n  accelerometer_noise_density: 0.01\n  update_rate: 200.0\n")
    with pytest.raises(RigError, match=r"imu.yaml: a Kalibr IMU file .* load the camchain-imucam.yaml"):
        Rig.load(path)


def _opencv(tmp_path: Path, **nodes: Any) -> Path:
    K = np.array([[534.8, 0, 335.7], [0, 534.8, 240.7], [0, 0, 1]])
    base: dict[str, Any] = {
        "M1": K,
        "D1": np.zeros((1, 5)),
        "M2": K,
        "D2": np.zeros((1, 5)),
        "R": np.eye(3),
        "T": np.array([[-0.08], [0.0], [0.0]]),
        "imageSize": np.array([[640, 480]]),
    }
    for k, v in nodes.items():
        if v is None:
            base.pop(k.replace("_alias", ""), None)
        else:
            base[k] = v
    path = tmp_path / "stereo.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in base.items():
        fs.write(k, v)
    fs.release()
    return path


def test_opencv_files_refuse_unknown_keys_and_wrong_shapes(tmp_path):
    assert Rig.load(_opencv(tmp_path)).stereo is not None
    assert Rig.load(_opencv(tmp_path, R=np.array([[0.01], [0.0], [0.0]]))).stereo is not None  # Rodrigues
    p = _opencv(tmp_path, D2=None, D_2=np.zeros((1, 5)))
    with pytest.raises(RigError) as info:
        Rig.load(p)
    assert str(info.value) == f"{p}: D_2: unknown key (did you mean 'D2'?)"
    p = _opencv(tmp_path, M1=np.eye(2))
    with pytest.raises(RigError) as info:
        Rig.load(p)
    assert str(info.value) == f"{p}: M1: expected shape (3, 3), got 2 rows of 2 values"
    p = _opencv(tmp_path, T=np.array([[1.0], [2.0]]))
    with pytest.raises(RigError) as info:
        Rig.load(p)
    assert str(info.value) == f"{p}: T: expected 3 numbers, got 2"


def test_an_opencv_file_that_does_not_parse_is_one_line(tmp_path):
    p = tmp_path / "bad.yml"
    p.write_text("%YAML:1.0\nM1: [1, 2\n")
    with pytest.raises(RigError) as info:
        Rig.load(p)
    assert (
        str(info.value) == f"{p}: OpenCV could not parse this calibration file (line 2: Missing , between the elements)"
    )


def test_the_schema_helper_names_the_path_and_suggests_the_key():
    schema = {"a": Field(integer(lo=0), required=True), "m": Field(matrix(2, 2)), "v": Field(numbers(sizes=(3,)))}
    assert check_mapping({"a": 1}, "top", schema) == {"a": 1, "m": None, "v": None}
    with pytest.raises(FieldError, match=r"^top.aa: unknown key \(did you mean 'a'\?\)$"):
        check_mapping({"a": 1, "aa": 2}, "top", schema)
    with pytest.raises(FieldError, match=r"^top: missing required field\(s\) \['a'\]$"):
        check_mapping({}, "top", schema)
    with pytest.raises(FieldError, match=r"^top.a: expected an integer, got bool True$"):
        check_mapping({"a": True}, "top", schema)
    with pytest.raises(FieldError, match=r"^top.m\[1\]\[0\]: must be finite$"):
        check_mapping({"a": 1, "m": [[1, 2], [float("nan"), 3]]}, "top", schema)
    assert copy.deepcopy(schema) is not None
