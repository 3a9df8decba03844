"""The watched vibration value: band limits, the spectral-shape ratio, speed normalisation, steady-driving mask."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from groundmap.cli.main import main
from groundmap.errors import InputError
from groundmap.estimation import VibrationDetection, band_limited_acceleration
from groundmap.estimation.vibration import motion_mask
from groundmap.fusion.imu import vertical_dynamic_acceleration
from groundmap.io.borealtc import read_borealtc_run
from groundmap.io.estimation import read_patch_table
from groundmap.odometry.wheel import wheel_odometry

DATA = Path(__file__).parent / "data" / "borealtc"
FS = 100.0


def _tone(f_hz: float, n: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    t_ns = np.arange(n, dtype=np.int64) * 10_000_000
    return t_ns, np.sin(2 * np.pi * f_hz * t_ns * 1e-9)


def test_the_band_keeps_a_tone_inside_it_and_removes_tones_outside_it() -> None:
    for f_hz, kept in ((3.0, True), (0.2, False), (30.0, False)):
        t, a = _tone(f_hz)
        out = band_limited_acceleration(t, a, low_hz=1.0, high_hz=5.0)
        gain = np.sqrt(np.mean(out[1000:] ** 2) / np.mean(a[1000:] ** 2))
        assert (gain > 0.85) if kept else (gain < 0.1), (f_hz, gain)


def test_the_band_filter_is_causal_and_open_corners_return_the_input() -> None:
    t, a = _tone(3.0)
    b = a.copy()
    b[2000:] = 0.0  # changing the future must not change the past
    np.testing.assert_array_equal(
        band_limited_acceleration(t, a, high_hz=5.0)[:2000], band_limited_acceleration(t, b, high_hz=5.0)[:2000]
    )
    np.testing.assert_array_equal(band_limited_acceleration(t, a), a)


@pytest.mark.parametrize(("low", "high"), [(5.0, 1.0), (0.0, 5.0), (1.0, 60.0)])
def test_a_band_outside_the_imu_rate_or_upside_down_is_refused(low: float, high: float) -> None:
    t, a = _tone(3.0, 100)
    with pytest.raises(InputError, match="vibration band"):
        band_limited_acceleration(t, a, low_hz=low, high_hz=high)


def test_the_speed_exponent_divides_the_rms_by_a_power_of_the_speed() -> None:
    det = VibrationDetection(log=True, speed_exponent=0.5)
    x = det.feature(np.array([1.0, 2.0, np.nan, 0.0]), np.array([4.0, 1.0, 1.0, 1.0]))
    np.testing.assert_allclose(x[:2], [np.log(1.0 / 2.0), np.log(2.0)])
    assert np.isnan(x[2:]).all()
    with pytest.raises(InputError, match="needs the log"):
        VibrationDetection(speed_exponent=0.5)
    assert VibrationDetection().is_paper and not VibrationDetection(high_hz=5.0).is_paper


def test_the_motion_mask_drops_reversing_and_the_samples_around_a_stop() -> None:
    tw = np.arange(0, 41) * 250_000_000  # 10 s of wheel data at 4 Hz
    v = np.where(tw < 2_000_000_000, -0.3, np.where(tw < 8_000_000_000, 0.5, 0.0))
    traj = wheel_odometry(tw, v, v, track_m=0.55)
    t = np.arange(0, 1000, dtype=np.int64) * 10_000_000
    keep = motion_mask(t, traj, forward_only=True, min_speed_mps=0.05)
    assert not keep[t < 1_900_000_000].any() and keep[(t > 2_300_000_000) & (t < 7_700_000_000)].all()
    assert not keep[t > 8_300_000_000].any()  # standing: slower than min speed
    steady = motion_mask(t, traj, max_accel_mps2=0.3, settle_s=0.5)
    assert steady[(t > 3_000_000_000) & (t < 7_000_000_000)].all()
    assert not steady[(t > 7_800_000_000) & (t < 8_200_000_000)].any()
    assert not steady[(t > 1_800_000_000) & (t < 2_200_000_000)].any()


def test_on_borealtc_at_one_speed_the_low_band_separates_sandy_loam_from_asphalt_and_the_paper_rms_does_not() -> None:
    """Vendored excerpts driven at one speed: asphalt 0 (0.22 m/s) and sandy loam 1 (0.24 m/s), 30 s each.

    Separation = difference of the terrains' medians over the pooled within-terrain spread (1.4826 MAD), per
    patch, each run on its own. The paper's RMS puts sandy loam *below* asphalt here; the 1-5 Hz band (slow
    heave on the soft ground) and its ratio to the vibration above 20 Hz put it well above.
    """
    from groundmap.estimation import EmitRule, PatchConfig, vibration_table

    def watched(terrain: str, index: int, det: VibrationDetection) -> np.ndarray:
        r = read_borealtc_run(DATA, terrain, index)
        az = vertical_dynamic_acceleration(r.imu.t_ns, r.imu.accel_mps2, gyro_radps=r.imu.gyro_radps)
        traj = wheel_odometry(r.wheel_t_ns, r.speed_left_mps, r.speed_right_mps, track_m=0.555)
        pc = PatchConfig(
            footprint_length_m=0.99, footprint_width_m=0.67, min_speed_mps=0.05, emit=EmitRule.IMU_COMPLETE
        )
        t = vibration_table(r.imu.t_ns, az, traj, config=pc, detection=det)
        x = np.log(t.features[:, -1]) if t.vibration_detection is None else t.vibration_detection
        return np.asarray(x[np.isfinite(x)])

    def separation(det: VibrationDetection) -> float:
        a, s = watched("ASPHALT", 0, det), watched("SANDY_LOAM", 1, det)
        assert a.size >= 12 and s.size >= 12
        mad = np.median(np.abs(np.concatenate([a - np.median(a), s - np.median(s)])))
        return float((np.median(s) - np.median(a)) / (1.4826 * mad))

    paper = separation(VibrationDetection())
    band = separation(VibrationDetection(low_hz=1.0, high_hz=5.0, log=True))
    ratio = separation(VibrationDetection(low_hz=1.0, high_hz=5.0, ratio_low_hz=20.0, log=True))
    assert abs(paper) < 1.0 and band > 1.5 and ratio > 1.5, (paper, band, ratio)


def test_the_vibration_command_writes_what_it_watched_next_to_the_paper_feature(tmp_path: Path) -> None:
    rec, out = tmp_path / "rec", tmp_path / "out"
    assert main(["import-borealtc", str(DATA), "--run", "ASPHALT/3", "--run", "SANDY_LOAM/8", "--out", str(rec)]) == 0
    assert (
        main(
            [
                "vibration",
                str(rec),
                "--out",
                str(out),
                "--preset",
                "borealtc-husky",
                "-q",
                "--band-low",
                "1",
                "--band-high",
                "5",
                "--ratio-low",
                "20",
                "--log",
                "--speed-exponent",
                "-0.5",
            ]
        )
        == 0
    )
    cols = read_patch_table(out / "patches.parquet")
    ok = np.isfinite(cols["vibration_detection"]) & np.isfinite(cols["accel_z_rms"])
    assert ok.mean() > 0.9
    assert not np.allclose(cols["vibration_detection"][ok], np.log(cols["accel_z_rms"][ok]))
    doc = json.loads((out / "changes.json").read_text())
    assert doc["config"]["vibration"]["ratio_low_hz"] == 20.0 and doc["config"]["vibration"]["log"] is True
    delay = doc["score"]["delays_s"][0]
    assert delay is not None and 0.0 <= delay <= 5.0
