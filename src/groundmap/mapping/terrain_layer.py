"""The terrain layer: each patch's terrain class (or cluster) and its probability, on the ground the wheels crossed.

Like the vibration layer (:mod:`groundmap.mapping.vibration_layer`), a patch's value is spread over the cells its
footprints covered (the footprint rectangle at each of its frame poses). A cell several patches covered takes
the class that covered it most often (ties: the later patch, the ground as last crossed); its probability is the
mean probability of the patches of that class over it.

Without a terrain model, :func:`cluster_terrain` segments the patches without labels: a Gaussian mixture
(diagonal covariances) on the standardised patch features, the number of clusters chosen by the Bayesian
information criterion (Schwarz 1978) among 1..``max_k``; a patch's probability is its posterior responsibility.

The class layer is uint8 with ``NO_CLASS`` (255) where no patch was; :data:`TERRAIN_COLOURS` is its colour table.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.mapping.grid import MapGeometry
from groundmap.mapping.vibration_layer import _covered_cells, footprint_offsets_m

NO_CLASS = 255


def _gaussian_mixture() -> Any:
    """scikit-learn's GaussianMixture, or None without the optional ``terrain`` extra: loaded when a run clusters
    its patches, not when the pipeline is imported (scikit-learn pulls scipy.stats: ~1 s on every command)."""
    try:
        return importlib.import_module("sklearn.mixture").GaussianMixture
    except ImportError:
        return None


#: Colour table of the class layer (class index -> RGBA), qualitative (Okabe-Ito, colour-blind safe), cycled.
_PALETTE = (
    (230, 159, 0),
    (86, 180, 233),
    (0, 158, 115),
    (240, 228, 66),
    (0, 114, 178),
    (213, 94, 0),
    (204, 121, 167),
    (153, 153, 153),  # Okabe-Ito's black, lightened: black reads as "no data" on a map
)
TERRAIN_COLOURS: dict[int, tuple[int, int, int, int]] = {
    **{k: (*_PALETTE[k % len(_PALETTE)], 255) for k in range(NO_CLASS)},
    NO_CLASS: (0, 0, 0, 0),
}


@dataclass(frozen=True, eq=False)
class TerrainLabels:
    """Per patch: ``label`` (P,) int (-1: none), ``probability`` (P,); ``names``: one per class (cluster names
    ``cluster 0``... when unsupervised); ``criterion``: k -> BIC of each mixture tried (empty with a model)."""

    label: npt.NDArray[np.int64]
    probability: npt.NDArray[np.float64]
    names: tuple[str, ...]
    criterion: dict[int, float]


def cluster_terrain(features: npt.ArrayLike, max_k: int = 6, seed: int = 0) -> TerrainLabels:
    """Unsupervised terrain segments of (P, F) patch features (NaN: missing), k chosen by BIC in 1..max_k.

    Columns without a finite value or without spread are dropped; a missing value is the column's median (a
    patch without that sensor's data is placed by the others). Patches without any finite feature get -1.
    """
    x = np.asarray(features, dtype=np.float64)
    if x.ndim != 2:
        raise InputError(f"cluster_terrain: expected a (P, F) feature table, got shape {x.shape}")
    p = x.shape[0]
    none = TerrainLabels(np.full(p, -1, np.int64), np.full(p, np.nan), (), {})
    rows = np.any(np.isfinite(x), axis=1)
    if np.count_nonzero(rows) < 2:
        return none
    xr = x[rows]
    # features no patch has (a sensor the recording lacks) are dropped before the median: nanmedian of an all-NaN
    # column warns on stderr, which a command line must not print
    keep = np.any(np.isfinite(xr), axis=0)
    xr = xr[:, keep]
    med = np.nanmedian(np.where(np.isfinite(xr), xr, np.nan), axis=0)
    xr = np.where(np.isfinite(xr), xr, med)
    sd = xr.std(axis=0)
    xr = (xr[:, sd > 0] - xr[:, sd > 0].mean(axis=0)) / sd[sd > 0]
    if xr.shape[1] == 0:
        lab = np.where(rows, 0, -1).astype(np.int64)
        return TerrainLabels(lab, np.where(rows, 1.0, np.nan), ("cluster 0",), {1: 0.0})
    n = xr.shape[0]
    bic: dict[int, float] = {}
    mixture = _gaussian_mixture()
    if mixture is None:
        return none
    models: dict[int, Any] = {}
    for k in range(1, min(max_k, n) + 1):
        gm = mixture(k, covariance_type="diag", reg_covar=1e-3, n_init=3, random_state=seed).fit(xr)
        bic[k] = float(gm.bic(xr))
        models[k] = gm
    best = min(bic, key=lambda k: bic[k])
    resp = models[best].predict_proba(xr)
    lab = np.full(p, -1, np.int64)
    prob = np.full(p, np.nan)
    lab[rows] = np.argmax(resp, axis=1)
    prob[rows] = resp.max(axis=1)
    return TerrainLabels(lab, prob, tuple(f"cluster {k}" for k in range(best)), bic)


def rasterize_terrain(
    geometry: MapGeometry,
    patch_poses: npt.ArrayLike,
    label: npt.ArrayLike,
    probability: npt.ArrayLike,
    length_m: float,
    width_m: float,
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
    """The class layer (uint8, NO_CLASS where no patch) and the probability layer (float32, NaN) on ``geometry``.

    ``patch_poses`` (P, n, 4, 4): each patch's frame poses (world_from_vehicle); ``label`` (P,) int (-1: none,
    not placed); ``probability`` (P,).
    """
    T = np.asarray(patch_poses, dtype=np.float64)
    lab = np.asarray(label, dtype=np.int64).reshape(-1)
    prob = np.asarray(probability, dtype=np.float64).reshape(-1)
    n_cells = geometry.rows * geometry.cols
    cls_out = np.full(n_cells, NO_CLASS, np.uint8)
    prob_out = np.full(n_cells, np.nan, np.float32)
    if T.ndim != 4 or T.shape[2:] != (4, 4) or T.shape[0] != lab.size or prob.shape != lab.shape:
        raise InputError(f"rasterize_terrain: poses {T.shape}, labels {lab.shape}, probabilities {prob.shape}")
    ok = (lab >= 0) & (lab < NO_CLASS)
    if not np.any(ok):
        return cls_out.reshape(geometry.shape), prob_out.reshape(geometry.shape)
    T, lab, prob = T[ok], lab[ok], np.where(np.isfinite(prob[ok]), prob[ok], 0.0)
    k = int(lab.max()) + 1
    P, n = T.shape[:2]
    offsets = footprint_offsets_m(length_m, width_m, geometry.cell_m)
    flat_T = T.reshape(P * n, 4, 4)
    R = flat_T[:, :2, :2]
    xy = R[:, None, :, 0] * offsets[None, :, 0:1] + R[:, None, :, 1] * offsets[None, :, 1:2] + flat_T[:, None, :2, 3]
    # every (patch, cell) pair once: the footprints of one patch are one "sample" of _covered_cells
    r, c, inside = geometry.cell_of(xy[..., 0], xy[..., 1])
    K = offsets.shape[0]
    cells, who = _covered_cells(r.reshape(P, n * K), c.reshape(P, n * K), inside.reshape(P, n * K), geometry.cols)
    votes = np.bincount(cells * k + lab[who], minlength=n_cells * k).reshape(n_cells, k).astype(np.float64)
    # ties go to the later patch: a vote weighs 1 + a tiny increasing amount per patch index
    late = np.bincount(cells * k + lab[who], weights=(who + 1.0) / (P + 1.0) * 1e-3, minlength=n_cells * k)
    score = votes + late.reshape(n_cells, k)
    psum = np.bincount(cells * k + lab[who], weights=prob[who], minlength=n_cells * k).reshape(n_cells, k)
    has = votes.sum(axis=1) > 0
    best = np.argmax(score, axis=1)
    cls_out[has] = best[has].astype(np.uint8)
    idx = np.flatnonzero(has)
    prob_out[idx] = (psum[idx, best[idx]] / votes[idx, best[idx]]).astype(np.float32)
    return cls_out.reshape(geometry.shape), prob_out.reshape(geometry.shape)


__all__ = ["NO_CLASS", "TERRAIN_COLOURS", "TerrainLabels", "cluster_terrain", "rasterize_terrain"]
