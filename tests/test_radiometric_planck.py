"""FLIR radiometric cameras as they come: their raw 16-bit counts through the Planck model FLIR publishes with
them (issue 17, item 4), checked against FLIR's own software, both directions, and read strictly from rig.yaml."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import rasterio
import yaml

from groundmap.errors import RigError
from groundmap.fusion.thermal import sample_thermal
from groundmap.rig import PlanckModel, RadiometricModel, Rig, ThermalCamera
from groundmap.runner import run_recording
from test_fusion_thermal import _away_from_disc_edge, _plane_points, _render_counts, _temperature_degc, _thermal_camera

# The FLIR SC660 of gtatters/ThermimageCalibration (IguanaImageData/IguanaImage.jpg): its Planck constants as
# `exiftool -Planck*` prints them (ThermimageCheckCalculations.md), raw counts of the image's first row (every
# 20th pixel and the two hottest, IguanaImageData/IguanaRawR&D.csv, exported by FLIR ResearchIR) and the
# temperatures FLIR ThermaCAM Researcher Pro computed from them, exported to csv (0.1 degC resolution), with:
#   E0.96: emissivity 0.96, object distance 1 m, reflected = air = window temperature 20 degC, RH 50 %, no window
#          (IguanaImageData/IguanaActualTemperatureE0.96Temps20Thermcam.csv)
#   E0.9:  the same with emissivity 0.9 (Iguana_E0.9.csv)
#   RT40:  the same as E0.96 with reflected = air = window temperature 40 degC (IguanaImageData/Iguana_RT40.csv)
#   T0.7:  the same as E0.96 behind an IR window of transmission 0.7 (IguanaImageData/Iguana_T0.7.csv)
SC660 = {"planck_r1": 21106.77, "planck_r2": 0.012545258, "planck_b": 1501.0, "planck_f": 1.0, "planck_o": -7340.0}
RAW = [19852, 19898, 19621, 19218, 19272, 19180, 19011, 19228, 19523, 19798, 20285, 20493, 20344, 19730, 19249, 19912,
       20218, 20380, 20355, 20365, 21144, 21192, 21268, 21221, 20887, 20480, 20381, 20319, 19958, 19657, 19022, 18714,
       18689, 18847]  # fmt: skip
FLIR_DEGC = {
    "E0.96": [33.2, 33.4, 32.0, 29.9, 30.2, 29.7, 28.8, 29.9, 31.5, 32.9, 35.4, 36.5, 35.7, 32.6, 30.0, 33.5, 35.1,
              35.9, 35.8, 35.8, 39.7, 39.9, 40.3, 40.0, 38.4, 36.4, 35.9, 35.6, 33.7, 32.2, 28.8, 27.2, 27.0, 27.9],
    "E0.9": [34.0, 34.3, 32.8, 30.5, 30.8, 30.3, 29.3, 30.6, 32.2, 33.7, 36.4, 37.5, 36.7, 33.4, 30.7, 34.3, 36.0,
             36.9, 36.7, 36.8, 40.8, 41.1, 41.5, 41.2, 39.5, 37.4, 36.9, 36.5, 34.6, 33.0, 29.4, 27.6, 27.5, 28.4],
    "RT40": [32.2, 32.5, 31.0, 28.9, 29.2, 28.7, 27.7, 28.9, 30.5, 32.0, 34.5, 35.5, 34.8, 31.6, 29.0, 32.5, 34.1,
             35.0, 34.8, 34.9, 38.8, 39.0, 39.4, 39.1, 37.5, 35.5, 35.0, 34.6, 32.8, 31.2, 27.8, 26.1, 26.0, 26.8],
    "T0.7": [38.4, 38.7, 36.7, 33.8, 34.2, 33.6, 32.3, 33.9, 36.0, 38.0, 41.4, 42.8, 41.8, 37.5, 34.1, 38.8, 40.9,
             42.0, 41.8, 41.9, 47.1, 47.4, 47.9, 47.6, 45.4, 42.7, 42.0, 41.6, 39.1, 37.0, 32.4, 30.1, 29.9, 31.1],
}  # fmt: skip
SCENES = {
    "E0.96": {"emissivity": 0.96},
    "E0.9": {"emissivity": 0.9},
    "RT40": {"emissivity": 0.96, "reflected_temperature_degc": 40.0},  # air and window follow the reflected one
    "T0.7": {"emissivity": 0.96, "window_transmission": 0.7},
}


@pytest.mark.parametrize("scene", SCENES)
def test_raw_counts_give_the_temperatures_flir_software_computes(scene: str) -> None:
    model = PlanckModel(**SC660, **SCENES[scene])
    t = model.counts_to_degc(np.asarray(RAW, np.uint16))
    assert t.dtype == np.float32 and t.shape == (len(RAW),)
    err = t - np.asarray(FLIR_DEGC[scene])
    # FLIR rounds to 0.1 degC; Thermimage's author finds raw2temp 0.03-0.05 degC from ThermaCAM over the whole image
    # (ThermimageCheckCalculations.md), which is the SC660's resolution
    assert np.max(np.abs(err)) < 0.15 and abs(float(np.mean(err))) < 0.06


def test_black_body_counts_follow_the_published_planck_equation() -> None:
    """E = 1, no air, no window: T = B / ln(R1 / (R2 (S + O)) + F) - 273.15 exactly (ExifTool forum thread 4898,
    Thermimage man/raw2temp.Rd; raw 18109 is the example pixel there for these constants)."""
    model = PlanckModel(**SC660, atmospheric_transmission=1.0)
    s = np.array([18109.0, 19852.0, 25000.0])
    expected = SC660["planck_b"] / np.log(SC660["planck_r1"] / (SC660["planck_r2"] * (s + SC660["planck_o"])) + 1.0)
    np.testing.assert_allclose(model.counts_to_degc(s), expected - 273.15, atol=2e-5)  # float32 output


@pytest.mark.parametrize("scene", SCENES)
def test_degc_to_counts_inverts_counts_to_degc(scene: str) -> None:
    """Both directions: the simulator renders a FLIR camera's counts with degc_to_counts."""
    model = PlanckModel(**SC660, **SCENES[scene])
    raw = np.arange(17000, 26000, 7, dtype=np.uint16)
    np.testing.assert_array_equal(model.degc_to_counts(model.counts_to_degc(raw)), raw)
    t = np.linspace(-10.0, 80.0, 91)
    # one count is ~0.06 degC at 30 degC on the SC660
    np.testing.assert_allclose(model.counts_to_degc(model.degc_to_counts(t)), t, atol=0.06)


def test_emissivity_and_a_warm_surrounding_move_the_temperature_the_way_physics_says() -> None:
    raw = np.asarray(RAW, np.uint16)
    black = PlanckModel(**SC660, emissivity=1.0).counts_to_degc(raw)
    grey = PlanckModel(**SC660, emissivity=0.9).counts_to_degc(raw)
    warm = PlanckModel(**SC660, emissivity=0.9, reflected_temperature_degc=40.0).counts_to_degc(raw)
    assert np.all(grey > black)  # less emissive: the same signal needs a hotter object ...
    assert np.all(warm < grey)  # ... unless what it reflects is warm
    far = PlanckModel(**SC660, object_distance_m=50.0, relative_humidity_percent=90.0).counts_to_degc(raw)
    near = PlanckModel(**SC660, object_distance_m=0.5, relative_humidity_percent=90.0).counts_to_degc(raw)
    assert np.all(far > near)  # the objects are warmer than the 20 degC air, which absorbs more over 50 m


def test_counts_below_any_object_temperature_are_nan_not_a_number_from_a_negative_log() -> None:
    t = PlanckModel(**SC660).counts_to_degc(np.array([0, 100, 7000, 18000], np.uint16))
    assert np.isnan(t[:3]).all() and np.isfinite(t[3])


def test_the_thermal_fusion_recovers_temperatures_through_a_planck_camera() -> None:
    linear = _thermal_camera()
    thermal = ThermalCamera(linear.camera, linear.thermal_from_left, PlanckModel(**SC660, emissivity=0.95))
    counts = _render_counts(thermal, np.eye(4))
    assert counts.dtype == np.uint16 and counts.min() > 15000  # ~15-35 degC on the SC660 scale
    p = _plane_points(4000)
    out = sample_thermal(p, counts, thermal)
    ok = out.visible & _away_from_disc_edge(p)
    assert ok.sum() > 2000
    err = np.abs(out.temperature_degc[ok] - _temperature_degc(p[ok]))
    assert np.max(err) < 0.1  # counts quantised at ~0.06 degC


PLANCK_YAML = """
model: planck
planck_r1: 21106.77
planck_r2: 0.012545258
planck_b: 1501
planck_f: 1
planck_o: -7340
emissivity: 0.95
reflected_temperature_degc: 22.0
object_distance_m: 2.0
relative_humidity_percent: 40.0
"""


def _rig_with(radiometric: object, rig: Rig) -> dict:
    d = rig.to_dict()
    d["thermal"]["radiometric"] = radiometric
    return d


def test_a_planck_rig_reads_and_writes_back_the_same(rig: Rig) -> None:
    d = _rig_with(yaml.safe_load(PLANCK_YAML), rig)
    rig = Rig.from_dict(d)
    assert rig.thermal is not None
    m = rig.thermal.radiometric
    assert isinstance(m, PlanckModel)
    assert (m.planck_r1, m.planck_o, m.emissivity, m.object_distance_m) == (21106.77, -7340.0, 0.95, 2.0)
    assert m.atmospheric_temperature_degc is None  # follows the reflected temperature
    again = Rig.from_dict(rig.to_dict())
    assert again.thermal is not None and again.thermal.radiometric == m
    linear = Rig.from_dict(_rig_with({"gain_degc_per_count": 0.04, "offset_degc": -273.15}, rig))
    assert linear.thermal is not None and linear.thermal.radiometric == RadiometricModel(0.04, -273.15)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda r: r.pop("planck_b"), "rig: thermal.radiometric: missing required field(s) ['planck_b']"),
        (
            lambda r: r.update(planck_r3=1.0),
            "rig: thermal.radiometric.planck_r3: unknown key (did you mean 'planck_r2'?)",
        ),
        (
            lambda r: r.update(gain_degc_per_count=0.04),  # a linear key in a planck model: no silent mixture
            "rig: thermal.radiometric.gain_degc_per_count: a key of the linear model, not of model: planck "
            "(docs/rig.md, thermal.radiometric)",
        ),
        (lambda r: r.update(emissivity=1.2), "rig: thermal.radiometric.emissivity: must be <= 1, got 1.2"),
        (
            lambda r: r.update(relative_humidity_percent=0.5, object_distance_m=None) or r.pop("object_distance_m"),
            None,  # 0.5 % is valid (exiftool -n gives a fraction; docs/rig.md says so): accepted
        ),
        (
            lambda r: r.update(atmospheric_transmission=0.98),
            "rig: thermal.radiometric.atmospheric_transmission: give the air's transmission or object_distance_m / "
            "relative_humidity_percent to compute it, not both",
        ),
        (
            lambda r: r.pop("model"),  # Planck constants without model: planck were the linear model's defaults
            "rig: thermal.radiometric.planck_r1: a key of the planck model, not of model: linear (add model: planck)",
        ),
        (
            lambda r: r.update(planck_r1="21106"),
            "rig: thermal.radiometric.planck_r1: expected a number, got str '21106'",
        ),
        (
            lambda r: r.update(model="plank"),
            "rig: thermal.radiometric.model: unknown radiometric model 'plank' (did you mean 'planck'?)",
        ),
    ],
)
def test_a_planck_model_with_a_wrong_or_missing_constant_says_which_in_one_line(
    rig: Rig, edit, message: str | None
) -> None:
    r = yaml.safe_load(PLANCK_YAML)
    edit(r)
    d = _rig_with(r, rig)
    if message is None:
        Rig.from_dict(d)
        return
    with pytest.raises(RigError) as err:
        Rig.from_dict(d)
    assert str(err.value) == message


def test_an_unusable_constant_set_is_refused_when_built_in_code() -> None:
    with pytest.raises(RigError, match=r"thermal.radiometric.planck_r2 must be > 0"):
        PlanckModel(**{**SC660, "planck_r2": 0.0})
    with pytest.raises(RigError, match=r"thermal.radiometric.relative_humidity_percent must be in \[0, 100\]"):
        PlanckModel(**SC660, relative_humidity_percent=150.0)


def test_a_run_on_flir_raw_counts_maps_the_temperatures_the_linear_counts_give(sim_recording, sim_run, tmp_path):
    """The same recording, its thermal frames rewritten as a FLIR SC660's raw counts of the same temperatures and
    its rig given the Planck model: the run's thermal layer is the linear run's, to the counts' resolution."""
    rec = shutil.copytree(sim_recording, tmp_path / "rec")
    rig_doc = yaml.safe_load((rec / "rig.yaml").read_text())
    linear = Rig.from_dict(rig_doc).thermal
    assert linear is not None and isinstance(linear.radiometric, RadiometricModel)
    planck = PlanckModel(**SC660, emissivity=0.95)
    for f in sorted((rec / "thermal0" / "data").glob("*.png")):
        counts = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(f), planck.degc_to_counts(linear.radiometric.counts_to_degc(counts)))
    rig_doc["thermal"]["radiometric"] = planck.to_dict()
    (rec / "rig.yaml").write_text(yaml.safe_dump(rig_doc))
    run_recording(rec, tmp_path / "run", progress=False, report=None)
    with (
        rasterio.open(sim_run / "layers" / "thermal.tif") as a,
        rasterio.open(tmp_path / "run" / "layers" / "thermal.tif") as b,
    ):
        t_linear, t_planck = a.read(1), b.read(1)
    both = np.isfinite(t_linear) & np.isfinite(t_planck)
    assert both.sum() > 0.9 * np.isfinite(t_linear).sum() > 100
    # SC660 counts are ~0.06 degC apart at 20-30 degC, the simulator's linear counts 0.1 degC
    assert np.max(np.abs(t_planck[both] - t_linear[both])) < 0.15
