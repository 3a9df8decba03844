"""YAML 1.2 numbers everywhere groundmap reads YAML: PyYAML alone reads ``1e9`` and ``2e-4`` as strings."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from groundmap.pipeline_config import PipelineConfig, parse_assignment
from groundmap.rig import Rig
from groundmap.yamlio import load_yaml


def test_exponents_without_a_dot_are_floats_and_the_rest_is_the_safe_loader() -> None:
    assert yaml.safe_load("1e9") == "1e9"  # what PyYAML alone does (YAML 1.1)
    got = load_yaml("[1e9, 2e-4, -8e-2, +3E+2, 1.5, 1.0e+9, .5, 10, 0x10, abc, '1e9', .inf, null]")
    assert got[:7] == [1e9, 2e-4, -8e-2, 3e2, 1.5, 1e9, 0.5]
    assert got[7:10] == [10, 16, "abc"] and isinstance(got[7], int)
    assert got[10] == "1e9" and got[11] == float("inf") and got[12] is None
    with pytest.raises(yaml.constructor.ConstructorError):
        load_yaml("!!python/object:os.system {}")  # still the safe loader


def test_a_set_assignment_with_an_exponent_is_a_number() -> None:
    cfg = PipelineConfig().updated(parse_assignment("gnss.filter_max_sigma_m=1e9"), "--set")
    assert cfg.gnss.filter_max_sigma_m == 1e9


def test_a_rig_with_exponent_distortion_coefficients_loads(sim_recording: Path, tmp_path: Path) -> None:
    text = (sim_recording / "rig.yaml").read_text(encoding="utf-8")
    head, sep, tail = text.partition("dist: [")
    assert sep, "the simulated rig has a distortion list"
    edited = tmp_path / "rig.yaml"
    edited.write_text(head + "dist: [-8e-2, 3e-2, 2e-4, -1e-4, 0.0]" + tail.split("]", 1)[1], encoding="utf-8")
    rig = Rig.load(edited)
    assert rig.stereo is not None
    assert list(rig.stereo.left.dist) == pytest.approx([-0.08, 0.03, 0.0002, -0.0001, 0.0])
