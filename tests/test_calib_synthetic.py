"""Calibration steps on rendered views of known cameras (groundmap.calib.synthetic): known answers."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundmap.calib import (
    Board,
    CalibrationFailedError,
    Polarity,
    calibrate_camera,
    calibrate_mount,
    calibrate_stereo,
    calibrate_thermal_to_left,
    detect_board,
)
from groundmap.calib.synthetic import (
    example_cameras,
    random_board_poses,
    render_board_gray,
    render_board_thermal,
)
from groundmap.cli.main import main
from groundmap.geometry import invert, make_transform, rotation_angle_deg
from groundmap.io import FolderWriter
from groundmap.io.images import write_image
from groundmap.rig import Rig, StereoRig, ThermalCamera

CAMS = example_cameras()
THERMAL_BOARD = Board(8, 5, 0.04)  # 9x6 squares: odd + even, so the numbering is decidable from the colours


@pytest.fixture(scope="module")
def thermal_views() -> list[tuple[str, Any, Any]]:
    """12 simultaneous (left, thermal) views of a heated board whose black squares are the hot ones."""
    rng = np.random.default_rng(7)
    poses = random_board_poses(
        [(CAMS["left"], np.eye(4)), (CAMS["thermal"], CAMS["thermal_from_left"])],
        THERMAL_BOARD,
        12,
        rng,
        distance_m=(0.55, 0.95),
        max_tilt_deg=40,
    )
    return [
        (
            f"v{i:02d}",
            render_board_gray(CAMS["left"], THERMAL_BOARD, T, rng),
            render_board_thermal(CAMS["thermal"], THERMAL_BOARD, CAMS["thermal_from_left"] @ T, rng),
        )
        for i, T in enumerate(poses)
    ]


def test_thermal_intrinsics_from_low_contrast_inverted_boards(thermal_views: list[tuple[str, Any, Any]]) -> None:
    model, report = calibrate_camera(
        [(n, t) for n, _, t in thermal_views],
        THERMAL_BOARD,
        camera="thermal",
        polarity=Polarity.THERMAL,
        step="thermal",
    )
    true = CAMS["thermal"]
    assert report.ok and report.views_used >= 10
    assert report.rms_px is not None and report.rms_px < 0.3
    assert model.size_px == (160, 120)
    for got, want in (
        (model.fx_px, true.fx_px),
        (model.fy_px, true.fy_px),
        (model.cx_px, true.cx_px),
        (model.cy_px, true.cy_px),
    ):
        assert got == pytest.approx(want, rel=0.01)


def test_thermal_detection_says_it_used_the_normalised_image() -> None:
    rng = np.random.default_rng(3)
    T = random_board_poses([(CAMS["thermal"], np.eye(4))], THERMAL_BOARD, 1, rng, distance_m=(0.6, 0.7))[0]
    counts = render_board_thermal(CAMS["thermal"], THERMAL_BOARD, T, rng)
    assert counts.dtype == np.uint16 and int(counts.max()) - int(counts.min()) < 120  # truly low contrast
    det = detect_board(counts, THERMAL_BOARD, Polarity.THERMAL)
    assert det is not None and "clahe" in det.method and "/x2" in det.method
    assert det.corners_px.shape == (THERMAL_BOARD.n_corners, 2) and det.corners_px.dtype == np.float32


def test_thermal_to_left_recovers_the_extrinsics_within_the_bars(thermal_views: list[tuple[str, Any, Any]]) -> None:
    """With the thermal intrinsics given exactly, the fixed-intrinsics solve meets 0.2 deg and 2 mm."""
    T, same, report = calibrate_thermal_to_left(
        thermal_views, THERMAL_BOARD, CAMS["left"], CAMS["thermal"], refine_thermal_intrinsics=False
    )
    true = CAMS["thermal_from_left"]
    assert same is CAMS["thermal"]
    assert rotation_angle_deg(T[:3, :3] @ true[:3, :3].T) < 0.2
    assert np.linalg.norm(T[:3, 3] - true[:3, 3]) < 0.002
    # Hot black squares invert the thermal image: the thermal numbering is the reverse of the left one.
    assert report.figures["thermal_corner_numbering_reversed"] is True
    assert report.rms_px is not None and report.rms_px < 0.5
    np.testing.assert_allclose(report.to_dict()["thermal_from_left"], T)


def test_joint_refinement_beats_fixed_estimated_thermal_intrinsics(thermal_views: list[tuple[str, Any, Any]]) -> None:
    """From the thermal step's own (imperfect) intrinsics, refining them jointly with the left-pinned board poses
    gives better intrinsics and extrinsics than keeping them fixed."""
    mono, _ = calibrate_camera(
        [(n, t) for n, _, t in thermal_views],
        THERMAL_BOARD,
        camera="thermal",
        polarity=Polarity.THERMAL,
        tangential=False,
    )
    true = CAMS["thermal_from_left"]
    errs = {}
    for refine in (False, True):
        T, cam, _ = calibrate_thermal_to_left(
            thermal_views, THERMAL_BOARD, CAMS["left"], mono, refine_thermal_intrinsics=refine
        )
        errs[refine] = (
            rotation_angle_deg(T[:3, :3] @ true[:3, :3].T),
            float(np.linalg.norm(T[:3, 3] - true[:3, 3])),
            abs(cam.fx_px / CAMS["thermal"].fx_px - 1),
        )
    assert errs[True][2] <= errs[False][2] + 1e-4
    assert errs[True][0] < 0.5 and errs[True][1] < 0.003
    assert errs[True][1] <= errs[False][1] + 5e-4


def test_thermal_to_left_with_too_few_common_views_fails_with_advice(thermal_views: list[tuple[str, Any, Any]]) -> None:
    blank = np.full((120, 160), 1200, np.uint16)
    views = [(n, left, blank) for n, left, _ in thermal_views[:4]]
    with pytest.raises(CalibrationFailedError, match="not found in both images of any of 4 views") as info:
        calibrate_thermal_to_left(views, THERMAL_BOARD, CAMS["left"], CAMS["thermal"])
    assert [r.reason for r in info.value.report.rejected] == ["board 8x5 not found in the thermal image"] * 4


def test_stereo_on_rendered_views_recovers_the_pair() -> None:
    rng = np.random.default_rng(11)
    board = Board(9, 6, 0.04)
    poses = random_board_poses(
        [(CAMS["left"], np.eye(4)), (CAMS["right"], CAMS["right_from_left"])],
        board,
        14,
        rng,
        distance_m=(0.3, 0.7),
        max_tilt_deg=45,
    )
    pairs = [
        (
            f"p{i}",
            render_board_gray(CAMS["left"], board, T, rng),
            render_board_gray(CAMS["right"], board, CAMS["right_from_left"] @ T, rng),
        )
        for i, T in enumerate(poses)
    ]
    stereo, report = calibrate_stereo(pairs, board)
    true = CAMS["right_from_left"]
    assert report.rms_px is not None and report.rms_px < 0.2
    assert stereo.baseline_m == pytest.approx(0.060, rel=0.01)
    assert np.linalg.norm(stereo.right_from_left[:3, 3] - true[:3, 3]) < 0.002
    assert rotation_angle_deg(stereo.right_from_left[:3, :3] @ true[:3, :3].T) < 0.25
    for got, want in ((stereo.left, CAMS["left"]), (stereo.right, CAMS["right"])):
        assert got.fx_px == pytest.approx(want.fx_px, rel=0.005)
        assert got.cx_px == pytest.approx(want.cx_px, rel=0.01)


def _mount_truth() -> tuple[Any, list[Any]]:
    """The left camera 1 m up, 35 deg down; two placements of a board lying flat on the ground ahead."""
    z_c = np.array([np.cos(np.radians(35)), 0.0, -np.sin(np.radians(35))])
    x_c = np.array([0.0, -1.0, 0.0])
    R = np.stack([x_c, np.cross(z_c, x_c), z_c], axis=1)
    vehicle_from_left = make_transform(R, [0.30, 0.02, 1.00])
    R_board = np.stack([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], axis=1)  # face up, z down
    poses = [make_transform(R_board, [1.75, 0.30, 0.0]), make_transform(R_board, [2.05, 0.10, 0.0])]
    return vehicle_from_left, poses


def test_mount_recovers_vehicle_from_left_from_boards_at_known_places() -> None:
    vehicle_from_left, poses = _mount_truth()
    board = Board(9, 6, 0.06)
    rng = np.random.default_rng(5)
    views = [
        (f"m{i}", render_board_gray(CAMS["left"], board, invert(vehicle_from_left) @ P, rng), P)
        for i, P in enumerate(poses)
    ]
    T, report = calibrate_mount(views, board, CAMS["left"])
    assert rotation_angle_deg(T[:3, :3] @ vehicle_from_left[:3, :3].T) < 0.2
    assert np.linalg.norm(T[:3, 3] - vehicle_from_left[:3, 3]) < 0.01
    assert report.figures["optical_axis_pitch_down_deg"] == pytest.approx(35.0, abs=0.2)
    assert report.rms_px is not None and report.rms_px < 0.3 and report.views_used == 2


def test_mount_with_a_wrong_board_pose_is_flagged() -> None:
    vehicle_from_left, poses = _mount_truth()
    board = Board(9, 6, 0.06)
    rng = np.random.default_rng(5)
    img = render_board_gray(CAMS["left"], board, invert(vehicle_from_left) @ poses[0], rng)
    wrong = poses[1]  # the pose of the other placement
    img2 = render_board_gray(CAMS["left"], board, invert(vehicle_from_left) @ poses[1], rng)
    _, report = calibrate_mount(
        [("a", img, poses[0]), ("b", img2, wrong @ make_transform(None, [0.1, 0, 0]))], board, CAMS["left"]
    )
    assert any("do not match the images" in a for a in report.advice)


def test_mount_rejects_a_non_rigid_board_pose() -> None:
    board = Board(9, 6, 0.06)
    with pytest.raises(CalibrationFailedError, match="vehicle_from_board"):
        calibrate_mount([("a", np.zeros((240, 320), np.uint8), np.eye(4) * 2)], board, CAMS["left"])


def test_cli_thermal_then_thermal_stereo_then_mount_update_one_rig(
    tmp_path: Path, thermal_views: list[tuple[str, Any, Any]]
) -> None:
    for name, left, counts in thermal_views[:8]:  # plumbing: the accuracy is measured above
        write_image(tmp_path / "left" / f"{name}.png", left)
        write_image(tmp_path / "thermal" / f"{name}.png", counts)
    rig_path = tmp_path / "rig.yaml"
    stereo = StereoRig(CAMS["left"], CAMS["right"], CAMS["right_from_left"])
    Rig(stereo=stereo, name="cli").save(rig_path)
    b = ["--board", "8x5", "--square-m", "0.04", "--rig", str(rig_path)]
    assert (
        main(
            [
                "calibrate",
                "thermal",
                "--images",
                str(tmp_path / "thermal"),
                *b,
                "--report",
                str(tmp_path / "thermal.json"),
            ]
        )
        == 0
    )
    rig = Rig.load(rig_path)
    assert rig.thermal is not None and rig.thermal.camera.fx_px == pytest.approx(CAMS["thermal"].fx_px, rel=0.02)
    assert np.allclose(rig.thermal.thermal_from_left, np.eye(4))  # not calibrated yet, and the report says so
    doc = json.loads((tmp_path / "thermal.json").read_text())
    assert any("thermal-stereo" in a for a in doc["advice"])
    assert (
        main(
            [
                "calibrate",
                "thermal-stereo",
                "--left",
                str(tmp_path / "left" / "*.png"),
                "--thermal",
                str(tmp_path / "thermal"),
                *b,
                "--report",
                str(tmp_path / "ts.json"),
            ]
        )
        == 0
    )
    rig2 = Rig.load(rig_path)
    assert rig2.thermal is not None and rig2.stereo is not None
    true = CAMS["thermal_from_left"]
    assert np.linalg.norm(rig2.thermal.thermal_from_left[:3, 3] - true[:3, 3]) < 0.01
    # thermal-stereo refines the thermal intrinsics with every board pose pinned by the left view
    assert rig2.thermal.camera.fx_px == pytest.approx(CAMS["thermal"].fx_px, rel=0.01)
    assert np.allclose(rig2.stereo.right_from_left, CAMS["right_from_left"])
    doc = json.loads((tmp_path / "ts.json").read_text())
    assert doc["step"] == "thermal-stereo" and len(doc["per_view"]) >= 6

    vehicle_from_left, poses = _mount_truth()
    board = Board(9, 6, 0.06)
    rng = np.random.default_rng(5)
    for i, P in enumerate(poses):
        write_image(
            tmp_path / "mount" / f"m{i}.png", render_board_gray(CAMS["left"], board, invert(vehicle_from_left) @ P, rng)
        )
    (tmp_path / "poses.yaml").write_text(
        "views:\n" + "".join(f"  m{i}.png: {P.tolist()}\n" for i, P in enumerate(poses))
    )
    assert (
        main(
            [
                "calibrate",
                "mount",
                "--left",
                str(tmp_path / "mount"),
                "--board-pose",
                str(tmp_path / "poses.yaml"),
                "--board",
                "9x6",
                "--square-m",
                "0.06",
                "--rig",
                str(rig_path),
            ]
        )
        == 0
    )
    rig3 = Rig.load(rig_path)
    assert np.linalg.norm(rig3.vehicle_from_left[:3, 3] - vehicle_from_left[:3, 3]) < 0.01
    assert rig3.thermal is not None
    assert np.allclose(rig3.thermal.thermal_from_left, rig2.thermal.thermal_from_left)


def test_cli_thermal_stereo_without_intrinsics_says_what_to_run_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rig_path = tmp_path / "rig.yaml"
    Rig(stereo=StereoRig(CAMS["left"], CAMS["right"], CAMS["right_from_left"])).save(rig_path)
    write_image(tmp_path / "l.png", np.zeros((240, 320), np.uint8))
    write_image(tmp_path / "t.png", np.zeros((120, 160), np.uint16))
    code = main(
        [
            "calibrate",
            "thermal-stereo",
            "--left",
            str(tmp_path / "l.png"),
            "--thermal",
            str(tmp_path / "t.png"),
            "--board",
            "8x5",
            "--square-m",
            "0.04",
            "--rig",
            str(rig_path),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "groundmap calibrate thermal" in err[0]
    assert Rig.load(rig_path).thermal is None


def test_cli_thermal_stereo_reads_a_recording_and_pairs_frames_by_stamp(
    tmp_path: Path, thermal_views: list[tuple[str, Any, Any]]
) -> None:
    rig_path = tmp_path / "rig.yaml"
    Rig(
        stereo=StereoRig(CAMS["left"], CAMS["right"], CAMS["right_from_left"]),
        thermal=ThermalCamera(CAMS["thermal"], np.eye(4)),
    ).save(rig_path)
    with FolderWriter(tmp_path / "rec") as w:
        for k, (_, left, counts) in enumerate(thermal_views[:8]):
            t = 1_000_000_000 + k * 500_000_000
            w.add_stereo(t, np.repeat(left[..., None], 3, axis=2), np.repeat(left[..., None], 3, axis=2))
            if k != 5:  # frame 5 has no thermal partner
                w.add_thermal(t + 3_000_000, counts)
    report = tmp_path / "ts.json"
    assert (
        main(
            [
                "calibrate",
                "thermal-stereo",
                "--recording",
                str(tmp_path / "rec"),
                "--board",
                "8x5",
                "--square-m",
                "0.04",
                "--rig",
                str(rig_path),
                "--report",
                str(report),
                "--fixed-intrinsics",
            ]
        )
        == 0
    )
    doc = json.loads(report.read_text())
    assert {"name": "t=3500000000", "reason": "no thermal frame within 20 ms"} in doc["rejected"]
    rig = Rig.load(rig_path)
    assert rig.thermal is not None
    true = CAMS["thermal_from_left"]
    assert np.linalg.norm(rig.thermal.thermal_from_left[:3, 3] - true[:3, 3]) < 0.004
    assert rotation_angle_deg(rig.thermal.thermal_from_left[:3, :3] @ true[:3, :3].T) < 0.3


def test_compare_rigs_scores_each_section_against_the_bars() -> None:
    from groundmap.eval.calibration import bars_met, compare_rigs

    true = Rig(
        stereo=StereoRig(CAMS["left"], CAMS["right"], CAMS["right_from_left"]),
        thermal=ThermalCamera(CAMS["thermal"], CAMS["thermal_from_left"]),
    )
    K = CAMS["left"].K.copy()
    K[0, 0] *= 1.01
    from groundmap.rig import CameraModel

    left = CameraModel(320, 240, K, CAMS["left"].dist)
    est = Rig(
        stereo=StereoRig(left, CAMS["right"], make_transform(None, [0.001, 0, 0]) @ CAMS["right_from_left"]),
        thermal=ThermalCamera(CAMS["thermal"], CAMS["thermal_from_left"]),
    )
    errors = compare_rigs(est, true)
    assert errors["left_f_rel"] == pytest.approx(0.01) and errors["right_f_rel"] == 0.0
    assert errors["right_from_left_t_m"] == pytest.approx(0.001) and errors["thermal_from_left_rot_deg"] < 1e-6
    assert "scan_line_px" not in errors
    verdict = bars_met(errors)
    assert verdict["left_f_rel"]["met"] is False and verdict["right_from_left_t_m"]["met"] is True
