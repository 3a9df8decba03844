from __future__ import annotations

import numpy as np
import pytest

from groundmap.eval.layers import manhole_edge_error


def _disk(shape, centre, radius):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return ((yy - centre[0]) ** 2 + (xx - centre[1]) ** 2 <= radius**2).astype(np.float32)


def test_a_thermal_layer_that_matches_the_manhole_has_no_edge_error():
    truth = _disk((60, 60), (30, 30), 12)
    layer = 20.0 + 10.0 * truth.astype(np.float64)
    m = manhole_edge_error(layer, truth)
    assert m["manhole_edge_max_err_cells"] == 0.0 and m["manhole_wrong_cells"] == 0
    assert m["manhole_inside_degc"] == pytest.approx(30.0) and m["manhole_ring_degc"] == pytest.approx(20.0)


def test_a_manhole_seen_two_cells_off_has_an_edge_error_of_about_two_cells():
    truth = _disk((60, 60), (30, 30), 12)
    layer = 20.0 + 10.0 * _disk((60, 60), (30, 32), 12).astype(np.float64)
    m = manhole_edge_error(layer, truth)
    assert 1.5 <= m["manhole_edge_max_err_cells"] <= 2.5
