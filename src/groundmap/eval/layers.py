"""Layer metrics that need more than a per-cell difference (shapes, edges)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy import ndimage


def manhole_edge_error(layer: npt.NDArray[np.float64], truth_label_frac: npt.NDArray[np.float32]) -> dict[str, float]:
    """Threshold the thermal layer midway between the manhole and its surroundings; the largest distance (cells)
    of a misclassified cell from the true edge, and the radius from the area."""
    truth = truth_label_frac >= 0.5
    if not truth.any():
        return {}
    inner = ndimage.binary_erosion(truth, iterations=2)
    ring = ndimage.binary_dilation(truth, iterations=4) & ~ndimage.binary_dilation(truth, iterations=2)
    t_in, t_out = np.nanmedian(layer[inner]), np.nanmedian(layer[ring])
    thr = 0.5 * (t_in + t_out)
    window = ndimage.binary_dilation(truth, iterations=8)
    covered = window & np.isfinite(layer)
    est = covered & ((layer > thr) if t_in > t_out else (layer < thr))
    lab, _ = ndimage.label(est)
    ids = np.unique(lab[truth & est])
    est = np.isin(lab, ids[ids > 0])
    edge = truth ^ ndimage.binary_erosion(truth)
    dist = ndimage.distance_transform_edt(~edge)
    wrong = (est ^ truth) & covered
    return {
        "manhole_edge_max_err_cells": float(dist[wrong].max() - 0.0) if wrong.any() else 0.0,
        "manhole_wrong_cells": int(wrong.sum()),
        "manhole_cells": int(truth.sum()),
        "manhole_covered_frac": float(np.mean(np.isfinite(layer[truth]))),
        "manhole_inside_degc": float(t_in),
        "manhole_ring_degc": float(t_out),
    }
