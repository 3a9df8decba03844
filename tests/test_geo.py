"""The geodesy every georeferenced part shares (groundmap.geo): pyproj's conversions, round trips, the UTM zone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundmap.errors import InputError
from groundmap.geo import (
    GeodeticPoint,
    Georeference,
    crs_to_geodetic,
    enu_to_geodetic,
    geodetic_to_crs,
    geodetic_to_enu,
    utm_crs,
    world_to_crs,
)
from groundmap.geometry import make_transform

BARI = GeodeticPoint(41.0185, 16.8720, 140.0)


def test_enu_and_crs_round_trips_are_sub_millimetre_over_a_field():
    rng = np.random.default_rng(3)
    enu = rng.uniform(-500, 500, size=(200, 3)) * np.array([1.0, 1.0, 0.02])
    lla = enu_to_geodetic(BARI, enu)
    assert np.abs(geodetic_to_enu(BARI, lla) - enu).max() < 1e-6
    xyz = geodetic_to_crs("EPSG:32633", lla)
    assert np.abs(geodetic_to_enu(BARI, crs_to_geodetic("EPSG:32633", xyz)) - enu).max() < 1e-6


def test_one_degree_of_latitude_north_is_about_111_km_north_in_enu():
    enu = geodetic_to_enu(BARI, [[BARI.latitude_deg + 1.0, BARI.longitude_deg, BARI.altitude_m]])[0]
    assert enu[1] == pytest.approx(111_100, rel=2e-3) and abs(enu[0]) < 1.0
    assert enu[2] < -900  # the Earth curves away from the tangent plane (~970 m at 111 km)


def test_world_to_crs_applies_the_worlds_heading_and_the_grid_convergence():
    # world x at 30 deg east of north (yaw 60 deg from east): a point 100 m ahead is ~50 m east, ~86.6 m north
    yaw = math.radians(60.0)
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    g = Georeference(BARI, "EPSG:32633", make_transform(R, np.zeros(3)))
    p = world_to_crs(g, [[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    d = p[1] - p[0]
    assert np.hypot(d[0], d[1]) == pytest.approx(100.0, abs=0.05)  # UTM scale factor ~0.9997-1.0004
    grid_azimuth = math.degrees(math.atan2(d[0], d[1]))
    # the field lies ~1.9 deg east of zone 33's central meridian (15 E): convergence ~1.2 deg at 41 N
    assert 30.0 - grid_azimuth == pytest.approx(math.degrees(math.atan(math.tan(math.radians(1.872)) * 0.656)), abs=0.1)


def test_utm_zone_of_a_point_and_its_limits():
    assert utm_crs(41.0185, 16.8720) == "EPSG:32633"
    assert utm_crs(-33.9, 18.4) == "EPSG:32734"  # Cape Town, southern hemisphere
    assert utm_crs(60.0, 5.5) == "EPSG:32632"  # Norway's exception: zone 32V is widened west
    assert utm_crs(60.0, 2.5) == "EPSG:32631"
    assert utm_crs(78.2, 15.6) == "EPSG:32633"  # Longyearbyen, Svalbard
    assert utm_crs(0.0, 6.0) == "EPSG:32632"  # on a border: the east zone
    with pytest.raises(InputError, match="UTM covers"):
        utm_crs(85.0, 0.0)
