"""Checkerboard detection and the calibration steps of the paper (docs/calibration.md).

Each step is a plain function over images/arrays returning its result and a :class:`CalibrationReport`:

- :func:`calibrate_stereo` -- both cameras' intrinsics and ``right_from_left``;
- :func:`calibrate_camera` -- one camera's intrinsics (the thermal camera, with inverted/low-contrast boards);
- :func:`calibrate_thermal_to_left` -- ``thermal_from_left`` from simultaneous views;
- :func:`calibrate_visnir_line` -- the VIS-NIR scan line in the left image from a lamp sweep;
- :func:`calibrate_mount` -- ``vehicle_from_left`` from a board at a known place in the vehicle frame.

The CLI (``groundmap calibrate ...``) reads the files and writes ``rig.yaml``; nothing here opens a file.
"""

from groundmap.calib.board import Board, Detection, Polarity, detect_board
from groundmap.calib.camera import calibrate_camera, calibrate_stereo
from groundmap.calib.extrinsic import calibrate_mount, calibrate_thermal_to_left
from groundmap.calib.report import CalibrationFailedError, CalibrationReport, RejectedView, ViewError
from groundmap.calib.visnir import calibrate_visnir_line, fit_scan_line, lamp_in_image_px, lamp_peaks_px

__all__ = [
    "Board",
    "CalibrationFailedError",
    "CalibrationReport",
    "Detection",
    "Polarity",
    "RejectedView",
    "ViewError",
    "calibrate_camera",
    "calibrate_mount",
    "calibrate_stereo",
    "calibrate_thermal_to_left",
    "calibrate_visnir_line",
    "detect_board",
    "fit_scan_line",
    "lamp_in_image_px",
    "lamp_peaks_px",
]
