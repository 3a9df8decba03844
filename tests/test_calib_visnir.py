"""The VIS-NIR scan line from a synthetic lamp sweep written as a recording folder (FolderWriter)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from groundmap.calib import CalibrationFailedError, calibrate_visnir_line, lamp_in_image_px, lamp_peaks_px
from groundmap.calib.visnir import fit_scan_line
from groundmap.cli.main import main
from groundmap.errors import InputError
from groundmap.io import FolderRecording, FolderWriter
from groundmap.rig import Rig

N_PIXELS = 200
WAVELENGTHS_NM = np.linspace(400.0, 1000.0, 8)
U_TRUE = np.array([30.0, 1.3, 2e-4])  # u(p) = 30 + 1.3 p + 2e-4 p^2 (left image px)
V_TRUE = np.array([170.0, -0.05, 1e-4])
FRAME_NS = 62_500_000  # left camera at 16 Hz
LINE_NS = FRAME_NS // 8  # scanner at 128 Hz: every 8th line is simultaneous with a frame


def _line(p: np.ndarray) -> np.ndarray:
    return np.stack([np.polynomial.polynomial.polyval(p, U_TRUE), np.polynomial.polynomial.polyval(p, V_TRUE)], -1)


def _blob(img: np.ndarray, u: float, v: float, amplitude: float, sigma_px: float = 2.5) -> None:
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    img += amplitude * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma_px**2))


def write_sweep(path: Path, n_frames: int = 48, lamp: bool = True, seed: int = 0) -> Path:
    """A lamp moved along the scan line (small wobble across it; every 7th frame well off it, unseen by the
    scanner), one frame with a brighter reflection elsewhere in the image (an outlier)."""
    rng = np.random.default_rng(seed)
    normal = np.array([0.0, 1.0])
    idx = np.arange(N_PIXELS)
    with FolderWriter(path) as w:
        for k in range(n_frames * 8):
            t = 1_000_000_000 + k * LINE_NS
            frame = k // 8
            p_lamp = 5.0 + 190.0 * (k / 8) / (n_frames - 1)
            off_px = 30.0 if frame % 7 == 3 else 0.6 * np.sin(1.7 * frame)
            profile = 0.2 + rng.normal(0, 0.005, N_PIXELS)
            if lamp and abs(off_px) < 2.0:
                profile += 0.6 * np.exp(-((idx - p_lamp) ** 2) / (2 * 1.5**2))
            w.add_visnir(t, np.repeat(profile[:, None], WAVELENGTHS_NM.size, axis=1), WAVELENGTHS_NM)
            if k % 8:
                continue
            img = 40.0 + rng.normal(0, 3.0, (240, 320))
            if lamp:
                u, v = _line(np.array([p_lamp]))[0] + off_px * normal
                _blob(img, u, v, 180.0)
                if frame == 12:
                    _blob(img, 60.0, 40.0, 215.0, 3.0)  # a reflection brighter than the lamp
            rgb = np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
            w.add_stereo(t, rgb, rgb)
    return path


def test_lamp_peaks_are_found_with_sub_pixel_accuracy_and_nan_without_a_lamp() -> None:
    idx = np.arange(100)
    lines = np.full((3, 100, 4), 0.2)
    lines[0] += (0.5 * np.exp(-((idx - 40.3) ** 2) / 4.0))[:, None]
    lines[2] += (0.5 * np.exp(-((idx - 77.8) ** 2) / 4.0))[:, None]
    p = lamp_peaks_px(lines)
    assert p.shape == (3,) and p.dtype == np.float64
    assert p[0] == pytest.approx(40.3, abs=0.05) and np.isnan(p[1]) and p[2] == pytest.approx(77.8, abs=0.05)
    with pytest.raises(InputError, match="expected"):
        lamp_peaks_px(np.zeros(5))


def test_the_lamp_is_located_in_an_image_or_not_at_all() -> None:
    img = np.full((60, 80), 40.0)
    _blob(img, 23.4, 31.7, 150.0)
    uv = lamp_in_image_px(img.astype(np.uint8))
    assert uv is not None and uv[0] == pytest.approx(23.4, abs=0.1) and uv[1] == pytest.approx(31.7, abs=0.1)
    assert lamp_in_image_px(np.full((60, 80), 40, np.uint8)) is None


def test_the_robust_fit_ignores_gross_outliers() -> None:
    p = np.linspace(0, 199, 40)
    uv = _line(p)
    uv[5] += [40.0, -25.0]
    fit = fit_scan_line(p, uv, N_PIXELS, degree=2)
    assert not fit.inliers[5] and fit.inliers.sum() == 39
    np.testing.assert_allclose(fit.u_coeffs, U_TRUE, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(fit.v_coeffs, V_TRUE, rtol=1e-6, atol=1e-6)


def test_scan_line_from_a_recorded_lamp_sweep_is_within_one_pixel(tmp_path: Path) -> None:
    rec = FolderRecording(write_sweep(tmp_path / "sweep"))
    cube, _, wl = rec.visnir_cube()
    frames = ((p.t_ns, p.left.load()) for p in rec.stereo_pairs())
    scanner, report = calibrate_visnir_line(frames, rec.streams["visnir"].t_ns, cube, wl)
    p = np.arange(N_PIXELS, dtype=np.float64)
    err = np.linalg.norm(scanner.line_in_left_px(p) - _line(p), axis=1)
    assert err.max() < 1.0
    assert scanner.n_pixels == N_PIXELS
    np.testing.assert_allclose(scanner.wavelengths_nm, WAVELENGTHS_NM, atol=1e-3)
    reasons = [r.reason for r in report.rejected]
    assert reasons.count("lamp not seen by the scanner (no peak along the line)") == 7
    assert any("off the fitted line (outlier)" in r for r in reasons)  # the reflection
    assert report.rms_px is not None and report.rms_px < 1.0
    assert report.coverage["scan_line"] > 0.9


def test_cli_visnir_line_writes_the_scan_line_into_the_rig(tmp_path: Path) -> None:
    rec = write_sweep(tmp_path / "sweep")
    rig_path, report_path = tmp_path / "rig.yaml", tmp_path / "visnir.json"
    Rig(name="kept").save(rig_path)
    assert main(["calibrate", "visnir-line", str(rec), "--rig", str(rig_path), "--report", str(report_path)]) == 0
    rig = Rig.load(rig_path)
    assert rig.visnir is not None and rig.name == "kept"
    p = np.arange(N_PIXELS, dtype=np.float64)
    assert np.linalg.norm(rig.visnir.line_in_left_px(p) - _line(p), axis=1).max() < 1.0
    doc = json.loads(report_path.read_text())
    assert doc["step"] == "visnir-line" and doc["n_pixels"] == N_PIXELS and doc["samples"] >= 30


def test_a_sweep_without_a_lamp_fails_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = write_sweep(tmp_path / "dark", n_frames=8, lamp=False)
    code = main(["calibrate", "visnir-line", str(rec), "--rig", str(tmp_path / "rig.yaml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1
    assert "only 0 frames show the lamp" in err[0] and "sweep a bright lamp" in err[0]
    assert not (tmp_path / "rig.yaml").exists()
    with pytest.raises(CalibrationFailedError):
        r = FolderRecording(rec)
        cube, _, wl = r.visnir_cube()
        calibrate_visnir_line(((p.t_ns, p.left.load()) for p in r.stereo_pairs()), r.streams["visnir"].t_ns, cube, wl)
