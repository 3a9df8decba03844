"""One map geometry for every top-view layer: origin, cell size, shape, affine transform.

Convention (as a GeoTIFF, docs/conventions.md): row 0 is the largest y (north / left of the start), column 0 the
smallest x. ``x_min_m``/``y_max_m`` are the outer corner of cell (0, 0), not its centre.
Cell (row, col) covers x in [x_min + col*cell, x_min + (col+1)*cell), y in (y_max - (row+1)*cell, y_max - row*cell].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError


@dataclass(frozen=True)
class MapGeometry:
    x_min_m: float
    y_max_m: float
    cell_m: float
    rows: int
    cols: int

    def __post_init__(self) -> None:
        if not (self.cell_m > 0 and np.isfinite(self.cell_m)):
            raise InputError(f"map geometry: cell_m must be a positive number, got {self.cell_m}")
        if self.rows < 1 or self.cols < 1:
            raise InputError(f"map geometry: shape must be at least 1x1, got {self.rows}x{self.cols}")

    @classmethod
    def covering(
        cls, x_min_m: float, y_min_m: float, x_max_m: float, y_max_m: float, cell_m: float, margin_m: float = 0.0
    ) -> MapGeometry:
        """The smallest grid aligned to multiples of ``cell_m`` that covers the box (plus a margin)."""
        x0 = np.floor((x_min_m - margin_m) / cell_m) * cell_m
        y1 = np.ceil((y_max_m + margin_m) / cell_m) * cell_m
        cols = int(np.ceil((x_max_m + margin_m - x0) / cell_m - 1e-9)) or 1
        rows = int(np.ceil((y1 - (y_min_m - margin_m)) / cell_m - 1e-9)) or 1
        return cls(float(x0), float(y1), float(cell_m), max(rows, 1), max(cols, 1))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def x_max_m(self) -> float:
        return self.x_min_m + self.cols * self.cell_m

    @property
    def y_min_m(self) -> float:
        return self.y_max_m - self.rows * self.cell_m

    @property
    def affine(self) -> tuple[float, float, float, float, float, float]:
        """GDAL/rasterio affine (a, b, c, d, e, f): x = a*col + b*row + c, y = d*col + e*row + f (corners)."""
        return (self.cell_m, 0.0, self.x_min_m, 0.0, -self.cell_m, self.y_max_m)

    def cell_of(
        self, x_m: npt.ArrayLike, y_m: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """(row, col, inside) of world points; row/col are clipped where outside (use the mask)."""
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        col = np.floor((x - self.x_min_m) / self.cell_m)
        row = np.floor((self.y_max_m - y) / self.cell_m)
        inside = (col >= 0) & (col < self.cols) & (row >= 0) & (row < self.rows) & np.isfinite(x) & np.isfinite(y)
        return (
            np.clip(np.nan_to_num(row), 0, self.rows - 1).astype(np.int64),
            np.clip(np.nan_to_num(col), 0, self.cols - 1).astype(np.int64),
            inside,
        )

    def centres(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(rows, cols) arrays of cell-centre x and y in metres."""
        xs = self.x_min_m + (np.arange(self.cols) + 0.5) * self.cell_m
        ys = self.y_max_m - (np.arange(self.rows) + 0.5) * self.cell_m
        return np.meshgrid(xs, ys)

    def to_dict(self) -> dict[str, Any]:
        return {
            "x_min_m": self.x_min_m,
            "y_max_m": self.y_max_m,
            "cell_m": self.cell_m,
            "rows": self.rows,
            "cols": self.cols,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MapGeometry:
        try:
            return cls(float(d["x_min_m"]), float(d["y_max_m"]), float(d["cell_m"]), int(d["rows"]), int(d["cols"]))
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"map geometry: needs x_min_m, y_max_m, cell_m, rows, cols ({err})") from err


def rasterize_mean(
    geometry: MapGeometry, x_m: npt.ArrayLike, y_m: npt.ArrayLike, values: npt.ArrayLike
) -> npt.NDArray[np.float32]:
    """Mean of ``values`` per cell (NaN values ignored); NaN where a cell has none. Vectorised (bincount)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    r, c, inside = geometry.cell_of(x_m, y_m)
    ok = inside.reshape(-1) & np.isfinite(v)
    flat = (r.reshape(-1) * geometry.cols + c.reshape(-1))[ok]
    n = geometry.rows * geometry.cols
    s = np.bincount(flat, weights=v[ok], minlength=n)
    k = np.bincount(flat, minlength=n)
    out = np.full(n, np.nan, dtype=np.float32)
    has = k > 0
    out[has] = (s[has] / k[has]).astype(np.float32)
    return out.reshape(geometry.shape)
