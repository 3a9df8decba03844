"""The simulator: a terrain with measured-spectrum materials, a skid-steer rover, and ray-cast sensors.

``simulate(out, scenario, duration_s, profile, seed)`` writes a recording folder with ``truth/``
(docs/simulator.md).
"""

from __future__ import annotations

from groundmap.sim.rigs import PROFILES, make_rig
from groundmap.sim.scenario import SCENARIOS, Material
from groundmap.sim.simulate import simulate

__all__ = ["PROFILES", "SCENARIOS", "Material", "make_rig", "simulate"]
