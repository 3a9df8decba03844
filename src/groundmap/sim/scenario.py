"""Scenarios: the driven path, the material layout of the ground and the obstacles.

World frame ("terrain frame"): x east-like along the start heading, y to the left, z up, origin on the ground at
the vehicle's start position; the vehicle starts at (0, 0) heading +x.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.estimation.patches import PatchConfig
from groundmap.types import FloatArray


class Material(IntEnum):
    """Labels of ``truth/material.npy`` (0 = outside the simulated terrain)."""

    NONE = 0
    GRASS = 1
    PAVED = 2
    PLOUGHED = 3
    MANHOLE = 4
    POLE = 10
    WALL = 11
    TRUNK = 12


GROUND_MATERIALS = (Material.GRASS, Material.PAVED, Material.PLOUGHED)

#: Target RMS vertical acceleration of the vehicle on each ground material (paper, Section "Results"), m/s^2.
TARGET_RMS_VERTICAL_ACCEL_MPS2: dict[Material, float] = {
    Material.GRASS: 0.050,
    Material.PLOUGHED: 0.065,
    Material.PAVED: 0.085,
}

SPEED_MPS = 0.8
# The simulated rover is the paper's: its chassis is the footprint patches are cut with (0.54 (L) x 0.70 (W) m).
CHASSIS_LENGTH_M = PatchConfig().footprint_length_m  # along x
CHASSIS_WIDTH_M = PatchConfig().footprint_width_m


@dataclass(frozen=True)
class Obstacle:
    """An analytic obstacle. kind 'cylinder': p0, p1 (axis end points, m), radius_m; kind 'box': centre, half
    extents (m) and yaw_rad. ``material`` is its label, ``temperature_degc`` its mean surface temperature."""

    kind: str
    material: Material
    temperature_degc: float
    p0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    p1: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius_m: float = 0.0
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    half_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """A named run: path segments ('line', length_m) / ('arc', radius_m, angle_rad; positive = left turn),
    the ground layout (``layout`` name, boundary parameters) and obstacles."""

    name: str
    description: str
    segments: tuple[tuple[float, ...], ...]
    layout: str
    default_duration_s: float
    obstacles: tuple[Obstacle, ...] = ()
    manholes: tuple[tuple[float, float, float], ...] = ()  # (x, y, radius_m), flush in the ground
    params: dict[str, float] = field(default_factory=dict)
    speed_mps: float = SPEED_MPS  # the constant speed the path is driven at

    # ------------------------------------------------------------------ ground layout
    def ground_material(self, x_m: npt.ArrayLike, y_m: npt.ArrayLike) -> npt.NDArray[np.uint8]:
        """Ground material label (no obstacles, no manhole) at world points; same shape as the inputs."""
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        out = np.empty(np.broadcast(x, y).shape, dtype=np.uint8)
        if self.layout in ("grass", "paved", "ploughed"):
            out[...] = {"grass": Material.GRASS, "paved": Material.PAVED, "ploughed": Material.PLOUGHED}[self.layout]
        elif self.layout == "grass-to-paved":
            out[...] = np.where(x < self.params["boundary_x_m"], Material.GRASS, Material.PAVED)
        elif self.layout == "road":
            out[...] = np.where(np.abs(y) <= self.params["road_half_width_m"], Material.PAVED, Material.GRASS)
        elif self.layout == "tour":
            bx, by = self.params["boundary_x_m"], self.params["boundary_y_m"]
            out[...] = np.where(x < bx, Material.GRASS, np.where(y < by, Material.PAVED, Material.PLOUGHED))
        else:  # pragma: no cover - scenarios are defined below
            raise InputError(f"scenario {self.name}: unknown layout {self.layout!r}")
        return out

    def surface_material(self, x_m: npt.ArrayLike, y_m: npt.ArrayLike) -> npt.NDArray[np.uint8]:
        """Ground material including flush inclusions (manhole covers)."""
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        out = self.ground_material(x, y)
        for cx, cy, r in self.manholes:
            out[(x - cx) ** 2 + (y - cy) ** 2 <= r * r] = Material.MANHOLE
        return out

    # ------------------------------------------------------------------ path
    def path(self, s_m: npt.ArrayLike, duration_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Planar path at arc lengths s (m): x, y (m) and heading yaw (rad). The last segment is extended as a
        straight line when the run is longer than the defined path."""
        s = np.asarray(s_m, dtype=np.float64)
        x = np.zeros_like(s)
        y = np.zeros_like(s)
        yaw = np.zeros_like(s)
        x0 = y0 = h0 = 0.0
        s0 = 0.0
        segs = list(self.segments)
        total = sum(seg[1] if seg[0] == 0 else abs(seg[1] * seg[2]) for seg in segs)
        need = self.speed_mps * duration_s + 1.0
        if need > total:
            segs.append((0.0, need - total))
        for k, seg in enumerate(segs):
            last = k == len(segs) - 1
            if seg[0] == 0:  # line
                length = seg[1]
                m = ((s >= s0) | (k == 0)) & ((s < s0 + length) | last)
                u = s[m] - s0
                x[m] = x0 + u * np.cos(h0)
                y[m] = y0 + u * np.sin(h0)
                yaw[m] = h0
                x0, y0 = x0 + length * np.cos(h0), y0 + length * np.sin(h0)
            else:  # arc
                radius, angle = seg[1], seg[2]
                length = abs(radius * angle)
                m = (s >= s0) & ((s < s0 + length) | last)
                side = np.sign(angle)
                cx, cy = x0 - side * radius * np.sin(h0), y0 + side * radius * np.cos(h0)
                h = h0 + side * (s[m] - s0) / radius
                x[m] = cx + side * radius * np.sin(h)
                y[m] = cy - side * radius * np.cos(h)
                yaw[m] = h
                h1 = h0 + angle
                x0, y0 = cx + side * radius * np.sin(h1), cy - side * radius * np.cos(h1)
                h0 = h1
            s0 += length
        return x, y, yaw


LINE, ARC = 0.0, 1.0
LOOP_RADIUS_M = 4.0
_BOUNDARY_X = 8.0 + CHASSIS_LENGTH_M / 2  # the footprint's front edge reaches it after 10 s at 0.8 m/s

SCENARIOS: dict[str, Scenario] = {
    "grass-to-paved": Scenario(
        "grass-to-paved",
        "straight run: about 10 s on grass, then a stone-paved road (paper Figs 14-15)",
        ((LINE, 40.0),),
        "grass-to-paved",
        20.0,
        params={"boundary_x_m": _BOUNDARY_X},
    ),
    "grass": Scenario("grass", "straight run on grass", ((LINE, 40.0),), "grass", 15.0),
    "paved": Scenario("paved", "straight run on a stone-paved road", ((LINE, 40.0),), "paved", 15.0),
    "ploughed": Scenario(
        "ploughed", "straight run along the furrows of ploughed soil", ((LINE, 40.0),), "ploughed", 15.0
    ),
    # Memory over time at a fixed mapped area (issue 16): laps of one circle on grass, so a 10-minute run maps
    # the ground of a 1-minute run again and again (a straight run maps area in proportion to time).
    "loop": Scenario(
        "loop",
        "laps of a circle of 4 m radius on grass (31 s a lap): the same ground mapped again and again",
        ((ARC, LOOP_RADIUS_M, 2 * np.pi * 200),),
        "grass",
        60.0,
    ),
    # The car's scenario (issue 17, docs/simulator.md): a straight stone-paved street 7 m wide between grass
    # verges, driven at 8 m/s (29 km/h, a residential street) with a few poles at its edges.
    "road": Scenario(
        "road",
        "a car at 8 m/s on a straight paved street 7 m wide between grass verges, poles at its edges",
        ((LINE, 200.0),),
        "road",
        5.0,
        obstacles=tuple(
            Obstacle("cylinder", Material.POLE, 26.0, p0=(x, y, -0.1), p1=(x, y, 2.5), radius_m=0.08)
            for x, y in ((18.0, 4.2), (34.0, -4.2), (50.0, 4.2), (66.0, -4.2), (82.0, 4.2))
        ),
        params={"road_half_width_m": 3.5},
        speed_mps=8.0,
    ),
    "tour": Scenario(
        "tour",
        "grass with a flush manhole cover, a paved road between a wall and poles, a left curve, "
        "then ploughed soil past a fallen trunk",
        ((LINE, 14.0), (ARC, 4.0, np.pi / 2), (LINE, 20.0)),
        "tour",
        40.0,
        obstacles=(
            Obstacle("box", Material.WALL, 28.0, centre=(11.0, -1.35, 0.5), half_m=(2.0, 0.08, 0.5)),
            Obstacle("cylinder", Material.POLE, 26.0, p0=(9.6, 1.1, -0.1), p1=(9.6, 1.1, 1.4), radius_m=0.05),
            Obstacle("cylinder", Material.POLE, 26.0, p0=(12.4, 1.1, -0.1), p1=(12.4, 1.1, 1.4), radius_m=0.05),
            Obstacle("cylinder", Material.POLE, 26.0, p0=(16.2, -0.9, -0.1), p1=(16.2, -0.9, 1.4), radius_m=0.05),
            Obstacle("cylinder", Material.TRUNK, 15.0, p0=(19.05, 8.0, 0.11), p1=(19.25, 10.6, 0.13), radius_m=0.15),
        ),
        manholes=((4.0, 0.05, 0.30),),
        params={"boundary_x_m": _BOUNDARY_X, "boundary_y_m": 3.0, "furrows_along_y": 1.0},
    ),
}


def get_scenario(name: str) -> Scenario:
    if name not in SCENARIOS:
        raise InputError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})")
    return SCENARIOS[name]
