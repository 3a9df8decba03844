"""Bounded fuzzing of every reader (issue 16): a mutated input is read or refused with groundmap's own error.

The mutations and readers are those of ``benchmarks/fuzz_readers.py`` (the long campaign); hypothesis draws the
mutation seeds here, a fixed number per reader, so CI stays bounded and a failure names a reproducible seed.
"""

from __future__ import annotations

import random
import tempfile
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import load_benchmark

FUZZ: Any = load_benchmark(Path(__file__).parents[1] / "benchmarks" / "fuzz_readers.py")
READERS = [
    "imu_csv", "cam0_csv", "cam1_csv", "thermal_csv", "visnir_csv", "sensor_yaml", "envi_header", "envi_cube",
    "rig_yaml", "kalibr_yaml", "opencv_yaml", "png_stereo", "png_thermal", "bag_rosbag1", "bag_mcap", "bag_rosbag2",
]  # fmt: skip


@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> Path:
    return FUZZ.make_seeds(tmp_path_factory.mktemp("fuzz") / "seeds")


def test_the_campaign_covers_every_reader(seeds):
    assert [t.name for t in FUZZ.targets(seeds)] == READERS


def test_an_unmutated_seed_reads_cleanly_with_every_reader(seeds, tmp_path):
    """The seeds are valid: a reader that refused them would make every mutation a trivial "refused"."""
    for target in FUZZ.targets(seeds):
        arg = seeds / target.file if target.single_file else seeds / "recording"
        if target.name == "bag_rosbag2":
            arg = seeds / "bags" / "rec_ros2"
        target.read(arg)


def test_mutations_change_the_input_and_say_what_they_did():
    rng = random.Random(4)
    data = b"#t,a,b\n1,2,3\n4,5,6\n"
    kinds = set()
    changed = 0
    for _ in range(200):
        out, what = FUZZ.mutate(data, rng, text=True)
        kinds.add(what.split(" ")[0])
        changed += out != data
        assert what
    assert changed > 170  # a swap of a line with itself is the only no-op
    assert {"truncate", "flip", "insert", "delete", "copy", "swap", "drop", "field", "empty"} <= kinds


@pytest.mark.slow
@pytest.mark.parametrize("name", READERS)
def test_a_mutated_input_is_read_or_refused_with_our_error(seeds, name):
    target = next(t for t in FUZZ.targets(seeds) if t.name == name)
    work = Path(tempfile.mkdtemp(prefix=f"fuzz_{name}_"))

    @settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(st.integers(0, 2**32 - 1))
    def check(rng_seed: int) -> None:
        outcome, _ = FUZZ.try_one(seeds, target, work / "copy", random.Random(rng_seed))
        assert outcome.result != "FINDING", f"{outcome.mutation}: {outcome.error}"

    check()
