"""The mapping stage's configuration section: point-map merge, top-view layer grid, geo-reference."""

from __future__ import annotations

from dataclasses import dataclass

from groundmap.errors import ConfigError
from groundmap.mapping.layers import ElevationStatistic


@dataclass(frozen=True)
class OriginConfig:
    """The manual geo-reference of a run without GNSS: a projected CRS, the world origin's easting/northing on it
    and the world x axis's heading (None = local frame). A run with GNSS has its own georeference, which wins: its
    layers are gridded north up in its CRS (docs/georeferencing.md)."""

    crs: str = ""
    easting_m: float = 0.0
    northing_m: float = 0.0
    heading_deg: float = 90.0  # compass heading of the world x axis (the vehicle's initial forward direction)


@dataclass(frozen=True)
class MapConfig:
    """Point map and top-view layers.

    cell_m: layer cell edge (m). merge_cell_m: box-grid merge cell (pcmerge gridStep, m).
    merge_z_tolerance_m: a new point whose own merge cube is empty joins the map point of its xy column nearest
      in height when that is at most this far (m), instead of opening a cube: ground seen again after the
      odometry's height drift (~4 mm a lap of the loop benchmark) merges into the cubes it has. 0 (the default):
      the paper's plain box grid. 0.02 bounds a looping run's map better (10 min / 1 min peak RSS 1.47x instead of
      1.56x) but costs ~1 mm of elevation error on the demo and ~12 % more CPU (docs/performance.md, Memory).
      spill_tiles: keep only the point map's tiles near the vehicle in RAM: a 1 m tile that no merged frame has
      touched for spill_after_frames frames is written to disk (the run's staging folder, removed with it) and read
      back when a cloud reaches it again; the outputs are the same, the memory follows the ground near the vehicle,
      not the whole map (a 10-minute loop: docs/performance.md, Memory). spill_after_frames: 15 is 2 s of the
      paper's 7.5 Hz stereo, ~1.6 m of driving at 0.8 m/s: the tiles behind the vehicle's view.
      margin_m: border
    around the mapped area. corridor_half_width_m: half width of the driven corridor used for coverage figures.
    elevation_statistic: mean | max | min per cell.
    crs: the projected CRS of a georeferenced run's outputs (a recording with GNSS: docs/georeferencing.md), e.g.
      "EPSG:32633"; "" = the WGS84 UTM zone of the first fix.
    origin: the manual geo-reference for recordings without GNSS (crs, easting_m, northing_m of the world origin,
      heading_deg of the world x axis, compass degrees): the layers stay on the world grid, rotated into the CRS
      by the GeoTIFF's transform. With GNSS the run's own georeference wins (docs/georeferencing.md).
    """

    cell_m: float = 0.02
    merge_cell_m: float = 0.02
    merge_z_tolerance_m: float = 0.0
    spill_tiles: bool = True
    spill_after_frames: int = 15
    margin_m: float = 0.2
    elevation_statistic: ElevationStatistic = ElevationStatistic.MEAN
    corridor_half_width_m: float = 0.35
    crs: str = ""
    origin: OriginConfig | None = None

    def __post_init__(self) -> None:
        if not self.cell_m > 0 or not self.merge_cell_m > 0:
            raise ConfigError(f"map: cell_m and merge_cell_m must be > 0, got {self.cell_m}, {self.merge_cell_m}")
        if not self.merge_z_tolerance_m >= 0:
            raise ConfigError(f"map: merge_z_tolerance_m must be >= 0 (m), got {self.merge_z_tolerance_m}")
        if isinstance(self.spill_after_frames, bool) or not (
            isinstance(self.spill_after_frames, int) and self.spill_after_frames >= 1
        ):
            raise ConfigError(f"map: spill_after_frames must be an integer >= 1, got {self.spill_after_frames!r}")
