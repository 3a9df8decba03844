"""``groundmap eval``: score a run's outputs against a simulated recording's truth, or its trajectory against the
ground truth poses a recording carries (KITTI OXTS, KITTI odometry poses); writes ``metrics.json``.

Frames: the run's world is the vehicle frame at its first pose; the truth's world is the simulator's terrain
frame. ``truth_from_run = truth_pose(t_first)`` (the true pose at the first estimated stamp) maps one into the
other, so layer cells are compared where they really are, including the odometry's drift.

A georeferenced run (run.json ``georeference``, from GNSS) of a recording whose truth is on the Earth
(``truth/georef.json``) is scored absolutely instead: its world and its CRS layers are taken to the truth's world
through the geodesy (run world -> ENU at the run's first fix -> WGS84 -> ENU at the truth's origin -> truth
world), with no anchoring at the first pose, so a wrong heading or a GNSS offset shows. The trajectory metrics
then add ``georeferenced``: the ATE so measured in 3D and horizontally in the truth's CRS (UTM).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rasterio
from rich.console import Console
from rich.table import Table
from scipy import ndimage
from scipy.spatial import cKDTree

from groundmap.errors import InputError, RecordingError
from groundmap.estimation import FEATURE_GROUPS
from groundmap.estimation.config import EstimationConfig
from groundmap.eval.changes import score_changes
from groundmap.eval.layers import manhole_edge_error
from groundmap.eval.trajectory import Alignment, absolute_trajectory_error, relative_errors
from groundmap.geo import (
    GeodeticPoint,
    Georeference,
    crs_to_geodetic,
    enu_to_geodetic,
    geodetic_to_crs,
    geodetic_to_enu,
)
from groundmap.geometry import FloatArray, OutOfRange, Trajectory, invert, transform_from_pose
from groundmap.io.registry import open_recording
from groundmap.io.tum import read_tum
from groundmap.io.writers import write_json
from groundmap.mapping.grid import MapGeometry
from groundmap.yamlio import load_yaml

LAYER_TRUTH = {"elevation": "elevation_m", "thermal": "temperature_degc", "ndvi": "ndvi"}


class Truth:
    """The ``truth/`` folder of a simulated recording (docs/simulator.md)."""

    def __init__(self, recording: str | Path) -> None:
        self.root = Path(recording) / "truth"
        if not self.root.is_dir():
            raise RecordingError("no truth/ folder: evaluation needs a simulated recording", Path(recording))
        # A simulated run has every part; imported real data (e.g. BorealTC) may have only changes.csv.
        map_file, poses_file = self.root / "map.yaml", self.root / "poses.csv"
        self.meta: dict[str, Any] = load_yaml(map_file.read_text(encoding="utf-8")) or {} if map_file.is_file() else {}
        self.geometry = MapGeometry.from_dict(self.meta["geometry"]) if "geometry" in self.meta else None
        self.materials = {int(k): str(v) for k, v in self.meta.get("materials", {}).items()}
        self.georeference = _read_georeference(self.root / "georef.json")
        self.trajectory: Trajectory | None = None
        if poses_file.is_file():
            rows = np.loadtxt(poses_file, delimiter=",", skiprows=1, dtype=str, ndmin=2)
            t = rows[:, 0].astype(np.int64)
            v = rows[:, 1:].astype(np.float64)
            quat_wxyz = np.concatenate([v[:, 6:7], v[:, 3:6]], axis=1)
            self.trajectory = Trajectory(t, transform_from_pose(v[:, 0:3], quat_wxyz))

    def raster(self, name: str) -> npt.NDArray[Any]:
        arr: npt.NDArray[Any] = np.load(self.root / f"{name}.npy")
        return arr

    def changes(self) -> list[dict[str, Any]]:
        f = self.root / "changes.csv"
        if not f.is_file():
            return []
        lines = [ln.split(",") for ln in f.read_text(encoding="utf-8").splitlines()[1:] if ln.strip()]
        return [{"t_ns": int(a[0]), "x_m": float(a[1]), "y_m": float(a[2]), "from": a[3], "to": a[4]} for a in lines]


def _read_georeference(path: Path) -> Georeference | None:
    """A ``georeference`` mapping (run.json's, or a simulated truth's ``georef.json``), or None when absent."""
    doc: Any = None
    if path.is_file():
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise RecordingError(f"not JSON ({err})", path) from err
    if isinstance(doc, dict) and path.name == "run.json":
        doc = doc.get("georeference")
    if not isinstance(doc, dict):
        return None
    try:
        o = doc["enu_origin"]
        origin = GeodeticPoint(float(o["latitude_deg"]), float(o["longitude_deg"]), float(o["altitude_m"]))
        return Georeference(origin, str(doc["crs"]), np.asarray(doc["enu_from_world"], dtype=np.float64))
    except (KeyError, TypeError, ValueError) as err:
        raise RecordingError(f"georeference: missing or malformed field ({err})", path) from err


PointMap = Callable[[FloatArray], FloatArray]


def _rigid(T: FloatArray) -> PointMap:
    def apply(p: FloatArray) -> FloatArray:
        out: FloatArray = p @ T[:3, :3].T + T[:3, 3]
        return out

    return apply


def _georeferenced_maps(run: Georeference, truth: Georeference) -> tuple[PointMap, PointMap, PointMap]:
    """(run world -> truth world, run CRS -> truth world, truth world -> run CRS): exact, through WGS84."""
    Tr, Tt = np.asarray(run.enu_from_world), np.asarray(truth.enu_from_world)

    def truth_world_from_lla(lla: FloatArray) -> FloatArray:
        enu = geodetic_to_enu(truth.enu_origin, lla)
        out: FloatArray = (enu - Tt[:3, 3]) @ Tt[:3, :3]
        return out

    def run_world_to_truth(p: FloatArray) -> FloatArray:
        return truth_world_from_lla(enu_to_geodetic(run.enu_origin, p @ Tr[:3, :3].T + Tr[:3, 3]))

    def run_crs_to_truth(p: FloatArray) -> FloatArray:
        return truth_world_from_lla(crs_to_geodetic(run.crs, p))

    def truth_to_run_crs(p: FloatArray) -> FloatArray:
        return geodetic_to_crs(run.crs, enu_to_geodetic(truth.enu_origin, p @ Tt[:3, :3].T + Tt[:3, 3]))

    return run_world_to_truth, run_crs_to_truth, truth_to_run_crs


def _georeferenced_ate(
    truth: Trajectory, est: Trajectory, run_world_to_truth: PointMap, crs: Georeference
) -> dict[str, Any]:
    """The fused trajectory against the truth with no alignment at all: 3D, and horizontally in the CRS."""
    T, inside = truth.interpolate_with_mask(est.t_ns, OutOfRange.NAN)
    if not inside.any():
        return {}
    p_truth = T[inside][:, :3, 3]
    p_est = run_world_to_truth(est.world_from_body[inside][:, :3, 3])
    d3 = np.linalg.norm(p_est - p_truth, axis=1)
    Tt = np.asarray(crs.enu_from_world, dtype=np.float64)

    def to_crs(p: FloatArray) -> FloatArray:
        return geodetic_to_crs(crs.crs, enu_to_geodetic(crs.enu_origin, p @ Tt[:3, :3].T + Tt[:3, 3]))

    dh = np.linalg.norm((to_crs(p_est) - to_crs(p_truth))[:, :2], axis=1)
    return {
        "crs": crs.crs,
        "ate_rmse_m": float(np.sqrt(np.mean(d3**2))),
        "ate_max_m": float(d3.max()),
        "ate_horizontal_rmse_m": float(np.sqrt(np.mean(dh**2))),
        "ate_horizontal_max_m": float(dh.max()),
        "poses": int(d3.size),
    }


def _read_layer(path: Path) -> tuple[npt.NDArray[Any], MapGeometry]:
    with rasterio.open(path) as src:
        data = src.read()
        t = src.transform
        g = MapGeometry(t.c, t.f, t.a, src.height, src.width)
    return (data[0] if data.shape[0] == 1 else np.moveaxis(data, 0, -1)), g


def _sample(truth: npt.NDArray[Any], g: MapGeometry, xy: FloatArray) -> FloatArray:
    r, c, inside = g.cell_of(xy[:, 0], xy[:, 1])
    out = np.full(xy.shape[0], np.nan)
    out[inside] = truth[r[inside], c[inside]]
    return out


def corridor_mask(geometry: MapGeometry, path_xy_m: FloatArray, half_width_m: float) -> npt.NDArray[np.bool_]:
    """Cells whose centre lies within ``half_width_m`` of the driven path (the polyline of poses)."""
    X, Y = geometry.centres()
    # Densify the path to cell spacing so point-to-polyline distance is point-to-nearest-sample.
    seg = np.linalg.norm(np.diff(path_xy_m, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        dense = path_xy_m[:1]
    else:
        q = np.arange(0.0, s[-1], geometry.cell_m / 2)
        dense = np.stack([np.interp(q, s, path_xy_m[:, 0]), np.interp(q, s, path_xy_m[:, 1])], axis=1)
    d, _ = cKDTree(dense).query(np.stack([X.ravel(), Y.ravel()], axis=1), distance_upper_bound=half_width_m * 2)
    mask: npt.NDArray[np.bool_] = (d <= half_width_m).reshape(geometry.shape)
    return mask


def evaluate_run(out_dir: str | Path, recording: str | Path, *, write: bool = True) -> dict[str, Any]:
    """Every metric we have for a run against its truth. Writes OUT/metrics.json when ``write``.

    ``recording``: a simulated recording (its ``truth/``: trajectory, layers, changes) or a recording whose
    source carries ground truth poses (KITTI: OXTS, ``poses/NN.txt``): the trajectory only, the one metric such
    truth supports."""
    out = Path(out_dir)
    if not (Path(recording) / "truth").is_dir():
        return _evaluate_trajectory_only(out, Path(recording), write=write)
    truth = Truth(recording)
    metrics: dict[str, Any] = {"recording": str(recording), "run": str(out)}
    traj_file = out / "trajectory.tum"
    est: Trajectory | None = read_tum(traj_file) if traj_file.is_file() else None
    truth_from_run = np.eye(4)
    run_geo = _read_georeference(out / "run.json")
    maps = _georeferenced_maps(run_geo, truth.georeference) if run_geo and truth.georeference else None
    if est is not None and truth.trajectory is not None:
        truth_from_run = _truth_from_run(out, truth.trajectory, est)
        metrics["trajectory"] = {**_trajectory_metrics(truth.trajectory, est, truth_from_run), **_fallbacks(out)}
        if maps is not None and truth.georeference is not None:
            metrics["trajectory"]["georeferenced"] = _georeferenced_ate(
                truth.trajectory, est, maps[0], truth.georeference
            )
    span = (int(est.t_ns[0]), int(est.t_ns[-1])) if est is not None else None
    if maps is not None:  # layers in the run's CRS, placed on the truth through the geodesy
        to_truth, to_layers = maps[1], maps[2]
    else:
        to_truth, to_layers = _rigid(truth_from_run), _rigid(invert(truth_from_run))
    metrics["layers"] = _layer_metrics(out, truth, to_truth, to_layers, span) if truth.geometry is not None else {}
    metrics["changes"] = _change_metrics(out, truth, span)
    if write:
        write_json(out / "metrics.json", metrics)
    return metrics


def _truth_from_run(out: Path, truth: Trajectory, est: Trajectory) -> FloatArray:
    """The run's world in the truth's: the true pose at the first estimated stamp, after the run's levelled
    ``world_from_vehicle0`` (run.json; identity if absent)."""
    run_doc = out / "run.json"
    w0 = None
    if run_doc.is_file():
        w0 = json.loads(run_doc.read_text(encoding="utf-8")).get("world_from_vehicle0")
    world_from_vehicle0 = np.asarray(w0, dtype=np.float64) if w0 is not None else np.eye(4)
    out_T: FloatArray = truth.interpolate(est.t_ns[:1], OutOfRange.CLAMP)[0] @ invert(world_from_vehicle0)
    return out_T


def _fallbacks(out: Path) -> dict[str, Any]:
    """The odometry's fallbacks as the run counted them (run.json ``odometry``): frames whose motion did not come
    from their images, in all and by reason code; empty when the run had no visual odometry."""
    run_doc = out / "run.json"
    if not run_doc.is_file():
        return {}
    try:
        odo = json.loads(run_doc.read_text(encoding="utf-8")).get("odometry") or {}
    except (json.JSONDecodeError, AttributeError) as err:
        raise RecordingError(f"run.json is not a groundmap run document ({err})", run_doc) from err
    if not isinstance(odo, dict) or "frames" not in odo:
        return {}
    by_reason = odo.get("fallbacks")
    n = int(odo.get("predicted", 0)) + int(odo.get("lost", 0))
    return {
        "fallback_frames": n,
        "fallbacks": {str(k): int(v) for k, v in by_reason.items()} if isinstance(by_reason, dict) else None,
        "odometry_frames": int(odo["frames"]),
    }


def _anchor(truth: Trajectory, est: Trajectory) -> FloatArray:
    """``truth_from_run`` at the first estimated pose inside the truth's span: a real recording's ground truth
    (KITTI's OXTS at its own stamps) may begin a few ms after the first image, and a pose clamped there would
    shift the whole estimate by the distance driven meanwhile."""
    inside = np.flatnonzero((est.t_ns >= truth.t_ns[0]) & (est.t_ns <= truth.t_ns[-1]))
    if inside.size == 0:
        raise InputError(
            f"trajectory evaluation: the run's stamps [{est.t_ns[0]}, {est.t_ns[-1]}] ns do not overlap the ground "
            f"truth's [{truth.t_ns[0]}, {truth.t_ns[-1]}] ns"
        )
    k = int(inside[0])
    out: FloatArray = truth.interpolate(est.t_ns[k : k + 1])[0] @ invert(est.world_from_body[k])
    return out


def _trajectory_metrics(truth: Trajectory, est: Trajectory, truth_from_run: FloatArray) -> dict[str, Any]:
    """KITTI-style relative errors and the ATE of ``est`` (the run's world) against ``truth``."""
    m: dict[str, Any] = {"frames": len(est)}
    try:
        rel = relative_errors(truth, est, lengths_m=_lengths(truth, est))
        m.update(
            translation_error_pct=rel.translation_pct,
            rotation_error_deg_per_m=rel.rotation_deg_per_m,
            pairs=rel.n_pairs,
            per_length_m={str(k): list(v) for k, v in rel.per_length.items()},
        )
    except InputError as err:
        m["relative_error"] = f"not computed: {err}"
    aligned = Trajectory(est.t_ns, truth_from_run @ est.world_from_body)
    ate = absolute_trajectory_error(truth, aligned, Alignment.NONE)
    m.update(ate_rmse_m=ate.rmse_m, ate_max_m=ate.max_m)
    return m


def _evaluate_trajectory_only(out: Path, recording: Path, *, write: bool) -> dict[str, Any]:
    """A run against the ground truth poses its recording's source carries (``ground_truth()``: KITTI OXTS or
    odometry poses, ``world_from_vehicle`` in the same vehicle frame as the run's)."""
    rec = open_recording(recording, strict=False)
    ground_truth = getattr(rec, "ground_truth", None)
    truth = ground_truth() if callable(ground_truth) else None
    if not isinstance(truth, Trajectory):
        raise RecordingError(
            "no ground truth: evaluation needs a simulated recording (truth/), a KITTI raw drive with oxts/ or a "
            "KITTI odometry sequence with poses/NN.txt",
            recording,
        )
    traj_file = out / "trajectory.tum"
    if not traj_file.is_file():
        raise RecordingError("the run wrote no trajectory.tum: nothing to score against the ground truth", out)
    est = read_tum(traj_file)
    metrics: dict[str, Any] = {
        "recording": str(recording),
        "run": str(out),
        "truth_source": str(getattr(rec, "truth_source", "")) or "the recording's ground truth",
        "trajectory": {**_trajectory_metrics(truth, est, _anchor(truth, est)), **_fallbacks(out)},
    }
    if write:
        write_json(out / "metrics.json", metrics)
    return metrics


#: KITTI's own sub-sequence lengths (devkit evaluate_odometry.cpp), for paths long enough to hold them.
KITTI_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


def _lengths(truth: Trajectory, est: Trajectory) -> tuple[float, ...]:
    """groundmap's 2..10 m for rover runs; KITTI's 100..800 m once the path is longer than 200 m (a car drive)."""
    p = truth.interpolate(est.t_ns, OutOfRange.CLAMP)[:, :3, 3]
    length = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    if length > 2 * KITTI_LENGTHS_M[0]:
        return tuple(L for L in KITTI_LENGTHS_M if length > L)
    return tuple(L for L in (2.0, 4.0, 6.0, 8.0, 10.0) if length > L) or (max(length * 0.5, 0.5),)


def _layer_metrics(
    out: Path, truth: Truth, to_truth: PointMap, to_layers: PointMap, span_ns: tuple[int, int] | None
) -> dict[str, Any]:
    """Every layer's cells against the truth's rasters. ``to_truth`` takes (N, 3) points of the layers' frame (x,
    y, the cell's elevation) to the truth's world, ``to_layers`` the truth's world to the layers' frame."""
    res: dict[str, Any] = {}
    layers_dir = out / "layers"
    geometry, tt = truth.geometry, truth.trajectory
    if not layers_dir.is_dir() or geometry is None or tt is None:
        return res
    material = truth.raster("material")
    # The corridor the vehicle drove while the run's trajectory covers it (truth poses may extend beyond).
    sel = np.ones(len(tt), bool) if span_ns is None else (tt.t_ns >= span_ns[0]) & (tt.t_ns <= span_ns[1])
    path_truth = tt.world_from_body[sel] if sel.sum() > 1 else tt.world_from_body
    path_run = to_layers(path_truth[:, :3, 3])[:, :2]
    elev_file = layers_dir / "elevation.tif"
    elev = _read_layer(elev_file)[0] if elev_file.is_file() else None
    for f in sorted(layers_dir.glob("*.tif")):
        name = f.stem
        data, g = _read_layer(f)
        X, Y = g.centres()
        z = elev if (elev is not None and elev.shape == data.shape[:2]) else np.zeros(g.shape)
        p = np.stack([X.ravel(), Y.ravel(), np.nan_to_num(z.ravel())], axis=1)
        pt = to_truth(p)
        has = np.isfinite(data) if data.ndim == 2 else np.any(data > 0, axis=-1)
        has = has.ravel()
        # Coverage of the corridor the vehicle drove (its width), on the layer's own grid.
        corridor = corridor_mask(g, path_run, 0.35).ravel()
        entry: dict[str, Any] = {
            "cells_with_data": int(has.sum()),
            "corridor_coverage": float(has[corridor].mean()) if corridor.any() else None,
        }
        mat = _sample(material.astype(np.float64), geometry, pt[:, :2])
        if name in LAYER_TRUTH and data.ndim == 2:
            tv = _sample(truth.raster(LAYER_TRUTH[name]), geometry, pt[:, :2])
            mine = data.ravel().astype(np.float64)
            if name == "elevation":
                mine = pt[:, 2]  # the cell's height, in the truth frame
            ok = has & np.isfinite(tv) & np.isfinite(mine)
            err = mine[ok] - tv[ok]
            if err.size:
                entry.update(
                    mae=float(np.mean(np.abs(err))),
                    median_abs_error=float(np.median(np.abs(err))),
                    rmse=float(np.sqrt(np.mean(err**2))),
                    bias=float(np.mean(err)),
                    n=int(err.size),
                )
                per = {}
                for mid, mname in truth.materials.items():
                    sel = mat[ok] == mid
                    if np.count_nonzero(sel) >= 20:
                        per[mname] = {
                            "mae": float(np.mean(np.abs(err[sel]))),
                            "mean": float(np.mean(mine[ok][sel])),
                            "truth_mean": float(np.mean(tv[ok][sel])),
                        }
                entry["per_material"] = per
        if name == "thermal" and data.ndim == 2:
            manhole = [k for k, v in truth.materials.items() if v == "manhole"]
            if manhole:
                frac = (mat == manhole[0]).reshape(g.shape).astype(np.float32)
                entry.update(manhole_edge_error(data.astype(np.float64), frac))
        if name == "vibration_rms":
            target = truth.meta.get("expected_rms_vertical_accel_mps2") or truth.meta.get(
                "target_rms_vertical_accel_mps2", {}
            )
            v = data.ravel().astype(np.float64)
            vib: dict[str, dict[str, Any]] = {}
            # A cell's samples were taken while the footprint covered it; within half the footprint's diagonal
            # of another material they mix both grounds, while the truth is per material under all wheels.
            r = int(np.ceil(0.45 / g.cell_m))
            disk = np.hypot(*np.mgrid[-r : r + 1, -r : r + 1]) <= r
            mat2 = mat.reshape(g.shape)
            for mid, mname in truth.materials.items():
                pure = ndimage.binary_erosion(mat2 == mid, structure=disk).ravel()
                sel = has & pure & np.isfinite(v)
                if np.count_nonzero(sel) >= 20:
                    # The RMS over the material is the root of the mean of the cells' mean squares; the median
                    # cell is lower on impulsive ground (sett joints), so it is reported beside it, not compared.
                    val = float(np.sqrt(np.mean(v[sel] ** 2)))
                    t = target.get(mname)
                    vib[mname] = {
                        "rms_mps2": val,
                        "median_cell_rms_mps2": float(np.median(v[sel])),
                        "truth_mps2": t,
                        "rel_error": (val - t) / t if t else None,
                    }
            entry["per_material"] = vib
        res[name] = entry
    return res


def _change_metrics(out: Path, truth: Truth, span_ns: tuple[int, int] | None) -> dict[str, Any]:
    """Detection delay and false alarms of every detector (all features, each group) against the true changes."""
    true_changes = truth.changes()
    f = out / "changes.json"
    if not f.is_file():
        return {"truth": true_changes, "detectors": None, "note": "the run wrote no changes.json"}
    doc = json.loads(f.read_text(encoding="utf-8"))
    cfg = doc.get("config") or {}
    max_delay_s = float(cfg.get("max_delay_s") or EstimationConfig().max_delay_s)  # older runs did not write it
    t_true = np.asarray([c["t_ns"] for c in true_changes], dtype=np.int64)
    if span_ns is not None:
        t_true = t_true[(t_true >= span_ns[0]) & (t_true <= span_ns[1])]
    duration_s = (span_ns[1] - span_ns[0]) * 1e-9 if span_ns is not None else None
    res: dict[str, Any] = {"truth_t_ns": [int(t) for t in t_true], "max_delay_s": max_delay_s, "detectors": {}}
    for det in ("all", *FEATURE_GROUPS):
        alarms = np.asarray(
            [c["t_ns"] for c in doc.get("changes", []) if det in c.get("detectors", [])], dtype=np.int64
        )
        res["detectors"][det] = score_changes(alarms, t_true, max_delay_s=max_delay_s, duration_s=duration_s).to_dict()
    return res


def print_metrics(metrics: dict[str, Any], console: Console) -> None:
    source = metrics.get("truth_source")
    t = Table(title=f"scores against {source}" if source else "scores against the simulator's truth")
    t.add_column("metric")
    t.add_column("value", justify="right")
    tr = metrics.get("trajectory", {})
    for k in ("translation_error_pct", "rotation_error_deg_per_m", "ate_rmse_m"):
        if isinstance(tr.get(k), float):
            t.add_row(f"trajectory {k}", f"{tr[k]:.4g}")
    if "fallback_frames" in tr:
        reasons = ", ".join(f"{k}: {v}" for k, v in (tr.get("fallbacks") or {}).items())
        t.add_row(
            "odometry fallbacks",
            f"{tr['fallback_frames']} of {tr['odometry_frames']} frames" + (f" ({reasons})" if reasons else ""),
        )
    for det, sc in (metrics.get("changes", {}).get("detectors") or {}).items():
        delays = ", ".join("missed" if d is None else f"{d:.2f} s" for d in sc["delays_s"]) or "no true change"
        t.add_row(f"change detection ({det})", f"delay {delays}; {sc['false_alarms']} false alarm(s)")
    for name, e in metrics.get("layers", {}).items():
        if e.get("corridor_coverage") is not None:
            t.add_row(f"{name} corridor coverage", f"{100 * e['corridor_coverage']:.1f} %")
        if "median_abs_error" in e:
            t.add_row(f"{name} median |error|", f"{e['median_abs_error']:.4g}")
        for mname, pm in (e.get("per_material") or {}).items():
            if "rms_mps2" in pm:
                truth_v = pm["truth_mps2"]
                t.add_row(
                    f"{name} on {mname}",
                    f"{pm['rms_mps2']:.4f} m/s^2 (truth " + (f"{truth_v:.4f})" if isinstance(truth_v, float) else "-)"),
                )
    console.print(t)
