"""External odometry (wheel odometry, GNSS/INS) received as a stream of ``PoseSample`` messages.

The pipeline feeds the samples in stamp order like any other stream (the online run is the offline run fed from
a file); :class:`PoseBuffer` keeps them and answers as a :class:`~groundmap.geometry.Trajectory` of what has
arrived so far, which the visual odometry uses to bridge frames the images fail on, and which is the run's
trajectory when there is no stereo.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from groundmap.geometry import FloatArray, OutOfRange, Trajectory
from groundmap.types import PoseSample


class PoseBuffer:
    """Poses ``world_from_vehicle`` received so far (any world). Samples not after the last one are refused."""

    def __init__(self) -> None:
        self._t: list[int] = []
        self._T: list[FloatArray] = []
        self._cached: Trajectory | None = None

    def __len__(self) -> int:
        return len(self._t)

    def add(self, sample: PoseSample) -> bool:
        """Keep one sample; False (and nothing kept) when its stamp is not after the last one's."""
        t = int(sample.t_ns)
        if self._t and t <= self._t[-1]:
            return False
        self._t.append(t)
        self._T.append(np.asarray(sample.world_from_vehicle, dtype=np.float64))
        self._cached = None
        return True

    def trajectory(self) -> Trajectory | None:
        """Everything received as one trajectory (built once per new sample, on demand), None before any."""
        if not self._t:
            return None
        if self._cached is None:
            self._cached = Trajectory(np.asarray(self._t, dtype=np.int64), np.stack(self._T))
        return self._cached

    def interpolate_with_mask(
        self, t_query_ns: npt.ArrayLike, out_of_range: OutOfRange = OutOfRange.RAISE
    ) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """As :meth:`Trajectory.interpolate_with_mask` over the samples so far (nothing inside before any)."""
        traj = self.trajectory()
        if traj is None:
            q = np.atleast_1d(np.asarray(t_query_ns))
            return np.full((q.size, 4, 4), np.nan), np.zeros(q.size, dtype=bool)
        return traj.interpolate_with_mask(t_query_ns, out_of_range)
