"""The estimation stage of a run: ground patches from the fused frames (or the trajectory alone), and CUSUM.

With stereo, every finalised frame brings its world points with colour, temperature and NDVI, and the IMU
samples taken before it; patches are emitted online as the vehicle leaves them. Without stereo (IMU and external
odometry only), patches are pose-only frames cut by distance along the trajectory, carrying the vibration
feature alone. Either way the CUSUM runs over the patch table row by row, the same test as online.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from groundmap.estimation.config import EstimationConfig
from groundmap.estimation.features import group_slice
from groundmap.estimation.patches import Patch, PatchBuilder, PointSet
from groundmap.estimation.table import Change, PatchTable, patch_table
from groundmap.estimation.vibration import vibration_table
from groundmap.geometry import FloatArray, Trajectory


class EstimationStage:
    """Patches and change points. ``with_points``: frames bring stereo points (else pose-only patches)."""

    def __init__(self, config: EstimationConfig, *, with_points: bool) -> None:
        self.config = config
        self.with_points = with_points
        self._builder = PatchBuilder(config.patch) if with_points else None
        self._patches: list[Patch] = []

    def add_imu(self, t_ns: npt.NDArray[np.int64], accel_z_mps2: FloatArray) -> None:
        if self._builder is not None and t_ns.size:
            self._builder.add_imu(t_ns, accel_z_mps2)

    def add_frame(
        self,
        t_ns: int,
        world_from_vehicle: FloatArray,
        cloud_world_m: FloatArray,
        rgb: npt.NDArray[np.float32],
        temperature_degc: npt.NDArray[np.float32] | None,
        visnir_world_m: FloatArray,
        ndvi: npt.NDArray[np.float32] | None,
    ) -> None:
        """One fused stereo frame: its map cloud (N, 3) with colour (N, 3) and temperature (N,), and its VIS-NIR
        samples (M, 3) with NDVI (M,); None: that sensor is not used. One point set, NaN where a point has no
        value of an attribute."""
        if self._builder is None:
            raise RuntimeError("EstimationStage.add_frame on a pose-only stage")
        # Two point sets, not one concatenation of every point: the builder keeps only the corridor's.
        self._patches += self._builder.add_frame_parts(
            t_ns,
            world_from_vehicle,
            [PointSet(cloud_world_m, rgb, temperature_degc), PointSet(visnir_world_m, ndvi=ndvi)],
        )

    def result(
        self, trajectory: Trajectory | None, imu_t_ns: npt.NDArray[np.int64], accel_z_mps2: FloatArray
    ) -> tuple[PatchTable, list[Change]]:
        """Close the patches and run the detectors. Pose-only: patches along ``trajectory`` from the IMU
        samples (stamps inside its span)."""
        cfg = self.config
        if self._builder is not None:
            self._patches += self._builder.finish()
            table = patch_table(self._patches)
            if len(table):
                table = table.with_detection(cfg.detector, detection_features=self._seen_features(table.features))
        elif trajectory is not None and imu_t_ns.size:
            table = vibration_table(
                imu_t_ns,
                accel_z_mps2,
                trajectory,
                spacing_m=cfg.pose_spacing_m,
                config=cfg.patch,
                detection=cfg.vibration,
                detector=cfg.detector,
                speed_tolerance=cfg.speed_tolerance,
            )
        else:
            table = patch_table([])
        changes = table.changes() if table.alarms is not None else []
        return table, changes

    def _seen_features(self, features: FloatArray) -> FloatArray:
        """What the detectors watch: the features, with a visual group's values NaN on the patches whose
        region was seen less than ``min_coverage`` by that group's sensor.

        Statistics of a partly seen patch describe only the part that was seen, from the few views that reached
        it: at the start of a run the first metres of ground were never in the camera's view (they were under
        or behind the vehicle), and a patch there holds the ground's far edge only. A reference window learnt
        on those patches mistakes their bias for the ground's spread and alarms on the well-seen ground after
        them (simulated grass-to-paved, 30 s, seed 7: the all-feature and NDVI tests alarmed 0.25 and 0.79 s
        before the change, then missed it, their new reference straddling it). The patch table keeps every
        feature as computed."""
        x = features.copy()
        lim = self.config.min_coverage
        if lim <= 0:
            return x
        for i, p in enumerate(self._patches):
            for group, frac in p.coverage.items():
                if not frac >= lim:
                    x[i, group_slice(group)] = np.nan
        return x
