"""Calibration sequences: boards where the true rig says, a heated board in the thermal camera, a lamp on the line."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest
import yaml

from groundmap.calib import Board, Polarity, calibrate_camera, calibrate_thermal_to_left
from groundmap.eval.calibration import bars_met, compare_rigs
from groundmap.io.folder import FolderRecording
from groundmap.rig import Rig
from groundmap.sim.calibration import simulate_calibration


@pytest.fixture(scope="module")
def calib(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate_calibration(
        tmp_path_factory.mktemp("cal") / "cal", n_views=3, lamp_duration_s=3.0, n_thermal_views=18
    )


def _views(path: Path) -> tuple[npt.NDArray[Any], npt.NDArray[Any]]:
    a = np.loadtxt(path, delimiter=",", skiprows=1)
    return a[:, 0].astype(np.int64), a[:, 1:].reshape(-1, 4, 4)


def test_checkerboard_corners_are_where_the_true_rig_projects_them(calib: Path) -> None:
    rig = Rig.load(calib / "rig.yaml")
    board = yaml.safe_load((calib / "board.yaml").read_text())["stereo"]
    stamps, poses = _views(calib / "truth" / "stereo_views.csv")
    assert rig.stereo is not None
    cols, rows, sq = board["cols"], board["rows"], board["square_m"]
    obj = np.stack(np.meshgrid(np.arange(cols) * sq, np.arange(rows) * sq), axis=-1).reshape(-1, 2)
    obj = np.concatenate([obj, np.zeros((obj.shape[0], 1))], axis=1)
    for cam, folder, c_from_l in (
        (rig.stereo.left, "cam0", np.eye(4)),
        (rig.stereo.right, "cam1", rig.stereo.right_from_left),
    ):
        img = cv2.imread(str(calib / "stereo" / folder / "data" / f"{stamps[0]}.png"), cv2.IMREAD_GRAYSCALE)
        assert img is not None
        ok, corners = cv2.findChessboardCornersSB(img, (cols, rows), flags=cv2.CALIB_CB_ACCURACY)
        assert ok
        T = c_from_l @ poses[0]
        uv, inside = cam.project(obj @ T[:3, :3].T + T[:3, 3])
        assert inside.all()
        found = corners.reshape(-1, 2)
        # detection order may start at either end
        err = min(np.abs(found - uv).max(), np.abs(found[::-1] - uv).max())
        assert err < 0.5, err


def test_heated_board_is_hotter_than_the_room_in_thermal_counts(calib: Path) -> None:
    rec = FolderRecording(calib / "thermal")
    rig = Rig.load(calib / "rig.yaml")
    assert rig.thermal is not None
    frame = next(rec.thermal_frames())
    t = rig.thermal.radiometric.counts_to_degc(frame.counts.load())
    assert abs(np.median(t) - 21.0) < 3.0 or np.median(t) > 21.0
    assert t.max() > 38.0 and t.min() < 23.0


def test_lamp_is_seen_by_the_scanner_and_the_left_camera(calib: Path) -> None:
    rec = FolderRecording(calib / "visnir")
    cube, scale, _ = rec.visnir_cube()
    peak = np.asarray(cube, dtype=np.float64).max(axis=(1, 2)) / scale
    assert peak.max() > 2.0  # the lamp crosses the scan line
    assert np.median(peak) < 1.0  # most lines see only the floor
    left = next(rec.stereo_pairs()).left.load()
    assert left.max() > 240  # the lamp in the left image


def _thermal_views(calib: Path, rig: Rig) -> list[tuple[str, npt.NDArray[Any], npt.NDArray[Any]]]:
    rec = FolderRecording(calib / "thermal", rig)
    thermal = list(rec.thermal_frames())
    views = []
    for pair in rec.stereo_pairs():
        frame = min(thermal, key=lambda f: abs(f.t_ns - pair.t_ns))
        views.append((str(pair.t_ns), pair.left.load(), frame.counts.load()))
    return views


def test_heated_board_views_cover_the_thermal_image_and_bring_the_thermal_calibration_to_the_bars(calib: Path) -> None:
    """The heated-board views reach every region of the 160x120 image, so the thermal step pins the principal
    point, and the thermal-stereo step (joint refinement, the CLI default) meets the issue's bars for the focal
    length, the principal point and thermal_from_left against the true rig. 18 views is the small end: with the
    saddle-refined corners, random 18-view subsets of a 116-view render gave the principal point within 0.08-0.38 %
    (bar 0.5 %), see docs/calibration.md."""
    truth = Rig.load(calib / "truth" / "rig.yaml")
    assert truth.stereo is not None and truth.thermal is not None
    board = Board(**yaml.safe_load((calib / "board.yaml").read_text())["thermal"])
    views = _thermal_views(calib, truth)
    cam, report = calibrate_camera(
        [(n, t) for n, _, t in views], board, camera="thermal", polarity=Polarity.THERMAL, step="thermal"
    )
    assert report.coverage["thermal"] >= 0.55 and report.uncovered["thermal"] == []
    assert not any("poor coverage" in a for a in report.advice)
    T, cam_out, _ = calibrate_thermal_to_left(views, board, truth.stereo.left, cam)
    est = dataclasses.replace(truth, thermal=dataclasses.replace(truth.thermal, camera=cam_out, thermal_from_left=T))
    errors = compare_rigs(est, truth)
    verdict = bars_met({k: v for k, v in errors.items() if k.startswith("thermal")})
    assert set(verdict) == {"thermal_f_rel", "thermal_c_rel", "thermal_from_left_rot_deg", "thermal_from_left_t_m"}
    assert all(v["met"] for v in verdict.values()), verdict


def test_mount_set_gives_vehicle_from_left_within_the_extrinsic_bars_through_the_cli(
    calib: Path, tmp_path: Path
) -> None:
    """The simulator's mount set (the board laid flat at surveyed places on the floor) runs through `groundmap
    calibrate mount` as documented and recovers the true vehicle_from_left within 0.2 deg and 2 mm."""
    from groundmap.cli.main import main

    truth = Rig.load(calib / "truth" / "rig.yaml")
    start = truth.replace(vehicle_from_left=np.eye(4))  # everything but the mount is known here
    start.save(tmp_path / "rig.yaml")
    board = yaml.safe_load((calib / "board.yaml").read_text())["mount"]
    assert (
        main(
            [
                "calibrate",
                "mount",
                "--left",
                str(calib / "mount" / "left_*.png"),
                "--board-pose",
                str(calib / "mount" / "board_poses.yaml"),
                "--board",
                f"{board['cols']}x{board['rows']}",
                "--square-m",
                str(board["square_m"]),
                "--rig",
                str(tmp_path / "rig.yaml"),
            ]
        )
        == 0
    )
    errors = compare_rigs(Rig.load(tmp_path / "rig.yaml"), truth)
    assert errors["vehicle_from_left_rot_deg"] < 0.2 and errors["vehicle_from_left_t_m"] < 0.002, errors
