"""Calibration sequences: boards where the true rig says, a heated board in the thermal camera, a lamp on the line."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from groundmap.io.folder import FolderRecording
from groundmap.rig import Rig
from groundmap.sim.calibration import simulate_calibration


@pytest.fixture(scope="module")
def calib(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate_calibration(tmp_path_factory.mktemp("cal") / "cal", n_views=3, lamp_duration_s=3.0)


def _views(path: Path) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[type-arg]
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
    for cam, folder, c_from_l in ((rig.stereo.left, "cam0", np.eye(4)), (rig.stereo.right, "cam1",
                                                                       rig.stereo.right_from_left)):
        img = cv2.imread(str(calib / "stereo" / folder / "data" / f"{stamps[0]}.png"), cv2.IMREAD_GRAYSCALE)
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
