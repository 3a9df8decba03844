"""The simulator: a terrain with measured-spectrum materials, a skid-steer rover, and ray-cast sensors.

``simulate(out, scenario, duration_s, profile, seed)`` writes a recording folder with ``truth/``
(docs/simulator.md).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import groundmap
from groundmap.sim.rigs import PROFILES, make_rig
from groundmap.sim.scenario import SCENARIOS, Material
from groundmap.sim.simulate import simulate

__all__ = ["PROFILES", "SCENARIOS", "Material", "make_rig", "simulate", "source_hash"]


def source_hash() -> str:
    """12 hex digits of the simulator's source and groundmap's version: a cache key for simulated recordings
    (the benchmarks simulate once and reuse the recording until the simulator changes)."""
    h = hashlib.sha256(groundmap.__version__.encode())
    for f in sorted(Path(__file__).parent.rglob("*.py")):
        h.update(f.read_bytes())
    return h.hexdigest()[:12]
