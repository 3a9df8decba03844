"""Score a calibrated rig against a true one (the simulator's ``truth/rig.yaml``): the issue's bars.

Figures (keys of :func:`compare_rigs`' result, every one present only when both rigs have that section):
``<cam>_f_rel`` / ``<cam>_c_rel`` largest relative error of fx, fy / cx, cy; ``<transform>_rot_deg`` and
``<transform>_t_m`` the rotation angle and translation distance between estimated and true transforms;
``scan_line_px`` the largest image distance between the estimated and true scan lines over all scanner pixels.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from groundmap.geometry import FloatArray, rotation_angle_deg
from groundmap.rig import CameraModel, Rig

BARS = {"f_rel": 0.005, "c_rel": 0.005, "rot_deg": 0.2, "t_m": 0.002, "scan_line_px": 1.0}


def _camera(out: dict[str, float], name: str, est: CameraModel, true: CameraModel) -> None:
    out[f"{name}_f_rel"] = float(max(abs(est.fx_px / true.fx_px - 1), abs(est.fy_px / true.fy_px - 1)))
    out[f"{name}_c_rel"] = float(max(abs(est.cx_px / true.cx_px - 1), abs(est.cy_px / true.cy_px - 1)))


def _transform(out: dict[str, float], name: str, est: FloatArray, true: FloatArray) -> None:
    out[f"{name}_rot_deg"] = rotation_angle_deg(est[:3, :3] @ true[:3, :3].T)
    out[f"{name}_t_m"] = float(np.linalg.norm(est[:3, 3] - true[:3, 3]))


def compare_rigs(estimated: Rig, truth: Rig) -> dict[str, float]:
    """Errors of ``estimated`` against ``truth`` (see the module docstring for the keys)."""
    out: dict[str, float] = {}
    if estimated.stereo is not None and truth.stereo is not None:
        _camera(out, "left", estimated.stereo.left, truth.stereo.left)
        _camera(out, "right", estimated.stereo.right, truth.stereo.right)
        _transform(out, "right_from_left", estimated.stereo.right_from_left, truth.stereo.right_from_left)
    if estimated.thermal is not None and truth.thermal is not None:
        _camera(out, "thermal", estimated.thermal.camera, truth.thermal.camera)
        _transform(out, "thermal_from_left", estimated.thermal.thermal_from_left, truth.thermal.thermal_from_left)
    if estimated.visnir is not None and truth.visnir is not None:
        p = np.arange(truth.visnir.n_pixels, dtype=np.float64)
        d = np.linalg.norm(estimated.visnir.line_in_left_px(p) - truth.visnir.line_in_left_px(p), axis=1)
        out["scan_line_px"] = float(d.max())
    _transform(out, "vehicle_from_left", estimated.vehicle_from_left, truth.vehicle_from_left)
    return out


def bars_met(errors: dict[str, float]) -> dict[str, Any]:
    """For each figure, whether it meets the issue's bar (focal/principal point 0.5 %, rotation 0.2 deg,
    translation 2 mm, scan line 1 px)."""
    verdict: dict[str, Any] = {}
    for key, value in errors.items():
        bar = next((b for suffix, b in BARS.items() if key.endswith(suffix)), None)
        if bar is not None:
            verdict[key] = {"error": value, "bar": bar, "met": bool(value <= bar)}
    return verdict
