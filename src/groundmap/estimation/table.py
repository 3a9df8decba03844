"""The patch table (one row per patch) and the change events, as plain arrays ready for the writers."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from groundmap.errors import InputError
from groundmap.estimation.cusum import DetectionTable, DetectorConfig, detect_changes
from groundmap.estimation.features import FEATURE_GROUPS, FEATURE_NAMES, N_FEATURES
from groundmap.estimation.patches import Patch
from groundmap.geometry import FloatArray

IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Change:
    """A detected ground change.

    ``t_ns`` is the stamp at which it could be known: the ``emitted_ns`` of the alarming patch (never a
    back-dated patch start). ``detectors`` names what alarmed: ``"all"``, group names, feature names.
    """

    t_ns: int
    patch_id: int
    position_m: FloatArray  # (3,) world, centre of the alarming patch
    detectors: tuple[str, ...]

    def to_dict(self) -> dict[str, object]:
        return {
            "t_ns": int(self.t_ns),
            "patch_id": int(self.patch_id),
            "position_m": [float(v) for v in self.position_m],
            "detectors": list(self.detectors),
        }


@dataclass(frozen=True, eq=False)
class PatchTable:
    """All patches of a run: (P,) columns, (P, 21) features, and the CUSUM alarms when detection ran."""

    id: IntArray
    start_ns: IntArray
    end_ns: IntArray
    emitted_ns: IntArray
    center_m: FloatArray  # (P, 3)
    n_points: IntArray
    n_imu: IntArray
    features: FloatArray  # (P, 21)
    reasons: tuple[dict[str, str], ...]
    alarms: DetectionTable | None = None
    speed_mps: FloatArray | None = None  # (P,) mean vehicle speed over each patch
    #: (P,) what the vibration detectors watched instead of ``accel_z_rms`` (band-limited, log, speed-normalised:
    #: :func:`groundmap.estimation.vibration_table`); None when they watched the paper's feature
    vibration_detection: FloatArray | None = None
    #: The terrain classifier's posterior per patch (P, C) over ``terrain_classes``
    #: (:func:`groundmap.estimation.terrain.classify_patches`, ``groundmap run --terrain-model``); None without one
    terrain_proba: FloatArray | None = None
    terrain_classes: tuple[str, ...] = ()
    #: (P,) unsupervised terrain segment (cluster index, -1: none) and its probability (the terrain layer's values
    #: without a model: :func:`groundmap.mapping.terrain_layer.cluster_terrain`)
    terrain_cluster: IntArray | None = None
    terrain_cluster_prob: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.id.size)

    def columns(self) -> dict[str, npt.NDArray[np.generic] | list[str]]:
        """Flat named columns (the patches.parquet / patches.csv schema), in order."""
        cols: dict[str, npt.NDArray[np.generic] | list[str]] = {
            "id": self.id,
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "emitted_ns": self.emitted_ns,
            "x_m": self.center_m[:, 0],
            "y_m": self.center_m[:, 1],
            "z_m": self.center_m[:, 2],
            "n_points": self.n_points,
            "n_imu": self.n_imu,
            "speed_mps": self.speed_mps if self.speed_mps is not None else np.full(len(self), np.nan),
        }
        for j, name in enumerate(FEATURE_NAMES):
            cols[name] = self.features[:, j]
        if self.vibration_detection is not None:
            cols["vibration_detection"] = self.vibration_detection
        if self.terrain_cluster is not None and self.terrain_cluster_prob is not None:
            cols["terrain_cluster"] = self.terrain_cluster
            cols["terrain_cluster_prob"] = self.terrain_cluster_prob
        if self.alarms is not None:
            cols["alarm_all"] = self.alarms.all_alarms
            for g, a in self.alarms.group_alarms.items():
                cols[f"alarm_{g}"] = a
            for j, name in enumerate(self.alarms.feature_names):
                cols[f"alarm_{name}"] = self.alarms.feature_alarms[:, j]
        if self.terrain_proba is not None:
            k = np.argmax(np.nan_to_num(self.terrain_proba, nan=-1.0), axis=1)
            known: npt.NDArray[np.bool_] = np.asarray(np.isfinite(self.terrain_proba).all(axis=1))
            cols["terrain_class"] = [
                self.terrain_classes[j] if ok else "" for j, ok in zip(k.tolist(), known.tolist(), strict=True)
            ]
            cols["terrain_prob"] = np.where(known, self.terrain_proba[np.arange(len(self)), k], np.nan)
            for j, c in enumerate(self.terrain_classes):
                cols[f"terrain_p_{c}"] = self.terrain_proba[:, j]
        cols["nan_reasons"] = ["; ".join(f"{g}: {r}" for g, r in d.items()) for d in self.reasons]
        return cols

    def with_detection(
        self,
        config: DetectorConfig | None = None,
        detection_features: FloatArray | None = None,
        restart_before: npt.ArrayLike | None = None,
        vibration_detection: FloatArray | None = None,
    ) -> PatchTable:
        """The same table with CUSUM alarms (per feature, per group, all) computed over its rows in order.

        ``detection_features`` (P, 21), when given, is what the detectors watch instead of ``features`` (e.g.
        a speed-normalised vibration column); the table keeps the paper's features. ``restart_before`` (P,)
        bool restarts every test before the marked rows (see :class:`groundmap.estimation.SpeedGate`).
        ``vibration_detection`` (P,) is kept as the table's ``vibration_detection`` column (what the vibration
        tests watched, when it is not the paper's feature).
        """
        x = self.features if detection_features is None else np.asarray(detection_features, dtype=np.float64)
        if x.shape != self.features.shape:
            raise InputError(f"detection_features: expected shape {self.features.shape}, got {x.shape}")
        det = detect_changes(x, FEATURE_NAMES, FEATURE_GROUPS, config, restart_before)
        return PatchTable(
            self.id,
            self.start_ns,
            self.end_ns,
            self.emitted_ns,
            self.center_m,
            self.n_points,
            self.n_imu,
            self.features,
            self.reasons,
            det,
            self.speed_mps,
            self.vibration_detection
            if vibration_detection is None
            else np.asarray(vibration_detection, dtype=np.float64),
        )

    def changes(self, detector: str | None = None) -> list[Change]:
        """One :class:`Change` per patch where a detector alarmed (only ``detector`` if given)."""
        if self.alarms is None:
            raise InputError("patch table has no alarms: run with_detection() first")
        out: list[Change] = []
        for i in range(len(self)):
            names = ["all"] if self.alarms.all_alarms[i] else []
            names += [g for g, a in self.alarms.group_alarms.items() if a[i]]
            names += [self.alarms.feature_names[j] for j in np.flatnonzero(self.alarms.feature_alarms[i])]
            if detector is not None:
                names = [n for n in names if n == detector]
            if names:
                out.append(Change(int(self.emitted_ns[i]), int(self.id[i]), self.center_m[i].copy(), tuple(names)))
        return out


def patch_table(patches: Sequence[Patch]) -> PatchTable:
    """Collect emitted patches (in emission order) into a :class:`PatchTable`."""
    n = len(patches)

    def ints(attr: str) -> IntArray:
        return np.array([getattr(p, attr) for p in patches], dtype=np.int64).reshape(n)

    feats = np.stack([p.features.values for p in patches]) if n else np.zeros((0, N_FEATURES))
    centre = np.stack([p.center_m for p in patches]) if n else np.zeros((0, 3))
    speed = np.array([p.speed_mps for p in patches], dtype=np.float64).reshape(n)
    return PatchTable(
        ints("id"),
        ints("start_ns"),
        ints("end_ns"),
        ints("emitted_ns"),
        centre,
        ints("n_points"),
        ints("n_imu"),
        feats,
        tuple(dict(p.features.reasons) for p in patches),
        None,
        speed,
    )
