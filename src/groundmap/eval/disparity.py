"""Disparity error statistics against ground truth (Middlebury conventions)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError


@dataclass(frozen=True)
class DisparityErrors:
    """density: valid estimates / scored pixels; bad_px_fraction: |d - gt| > threshold among scored pixels
    *with* an estimate (the Middlebury "non-occluded, valid" convention, what OpenCV's reference quotes);
    bad_or_missing_fraction counts missing estimates as bad too; epe_px: mean absolute error on valid pixels."""

    n_scored: int
    density: float
    bad_px_fraction: float
    bad_or_missing_fraction: float
    epe_px: float
    threshold_px: float


def disparity_errors(
    disparity_px: npt.ArrayLike, truth_px: npt.ArrayLike, threshold_px: float = 2.0, mask: npt.ArrayLike | None = None
) -> DisparityErrors:
    """Compare (H, W) disparities on pixels where the truth is finite (and ``mask`` is True).

    disparity_px: estimate, NaN = invalid; truth_px: NaN or +-inf = unknown (Middlebury uses +inf).
    """
    d = np.asarray(disparity_px, dtype=np.float64)
    gt = np.asarray(truth_px, dtype=np.float64)
    if d.shape != gt.shape:
        raise InputError(f"disparity_errors: estimate has shape {d.shape}, truth {gt.shape}")
    scored = np.isfinite(gt)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != gt.shape:
            raise InputError(f"disparity_errors: mask has shape {m.shape}, truth {gt.shape}")
        scored &= m
    n = int(scored.sum())
    if n == 0:
        raise InputError("disparity_errors: no pixel with finite ground truth to score")
    valid = scored & np.isfinite(d)
    nv = int(valid.sum())
    err = np.abs(d[valid] - gt[valid])
    bad = int(np.sum(err > threshold_px))
    return DisparityErrors(
        n,
        nv / n,
        bad / nv if nv else float("nan"),
        (bad + n - nv) / n,
        float(err.mean()) if nv else float("nan"),
        float(threshold_px),
    )
