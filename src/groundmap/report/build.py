"""Assemble the run report (report.html + figures/*.png) from a pipeline result and its run.json document."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from groundmap.estimation import FEATURE_NAMES
from groundmap.mapping.catalog import LAYERS
from groundmap.mapping.projection import MapProjection
from groundmap.mapping.terrain_layer import TERRAIN_COLOURS
from groundmap.odometry.health import FallbackReason, fallback_counts
from groundmap.report.figures import (
    DEFAULT_CMAPS,
    LayerView,
    gnss_figure,
    layer_image_png,
    layers_figure,
    save_png,
    time_series_figure,
    trajectory_figure,
)
from groundmap.report.html import Figure, Section, write_report
from groundmap.result import PipelineResult
from groundmap.types import FixType

LAYER_ORDER = ("rgb", "elevation", "density", "thermal", "visnir_false_colour", "ndvi", "vibration_rms")


def layer_views(result: PipelineResult) -> list[LayerView]:
    views = []
    for name in sorted(result.layers, key=lambda n: LAYER_ORDER.index(n) if n in LAYER_ORDER else 99):
        arr, unit = result.layers[name]
        if name in LAYERS and LAYERS[name].categorical:
            # class indices drawn in the GeoTIFF's own colour table; NO_CLASS is (0, 0, 0): not drawn
            lut = np.array([TERRAIN_COLOURS[k][:3] for k in range(256)], dtype=np.uint8)
            arr = lut[np.asarray(arr, dtype=np.uint8)]
        elif arr.ndim == 3 and arr.dtype != np.uint8:
            # Reflectance false colour: stretch each band to 0..255 for display (2-98 percentile).
            disp = np.zeros(arr.shape, dtype=np.uint8)
            for k in range(3):
                band = cast("npt.NDArray[np.floating[Any]]", arr[..., k])
                ok = np.isfinite(band)
                if ok.any():
                    lo, hi = np.percentile(band[ok], [2, 98])
                    disp[..., k][ok] = np.clip((band[ok] - lo) / max(hi - lo, 1e-9) * 254 + 1, 1, 255).astype(np.uint8)
            arr = disp
        vmin, vmax = (-1.0, 1.0) if name == "ndvi" else (None, None)
        views.append(LayerView(name, arr, unit, DEFAULT_CMAPS.get(name, "viridis"), vmin, vmax))
    return views


def _estimation_section(table: Any, result: PipelineResult, add: Any, truth_change_ns: list[int]) -> Section:
    """The paper's Fig 15: each feature over time with the CUSUM alarms (and, on simulated runs, the true change)."""
    t_start = result.recording_span_ns[0] if result.recording_span_ns else int(table.emitted_ns[0])
    t_s = (table.emitted_ns - t_start) * 1e-9
    series = {name: table.features[:, j] for j, name in enumerate(FEATURE_NAMES)}
    flags: dict[str, list[float]] = {}
    if table.alarms is not None:
        for j, name in enumerate(FEATURE_NAMES):
            flags[name] = [float(x) for x in t_s[table.alarms.feature_alarms[:, j]]]
    truth_s = [(t - t_start) * 1e-9 for t in truth_change_ns]
    sec = Section("Ground estimation: patch features and change detection")
    rows = []
    for c in result.changes:
        rows.append(
            (
                f"{(c.t_ns - t_start) * 1e-9:.2f}",
                c.patch_id,
                f"{c.position_m[0]:.2f}",
                f"{c.position_m[1]:.2f}",
                ", ".join(c.detectors),
            )
        )
    sec.paragraphs.append(
        f"{len(table)} patches of {int(np.median(table.n_points))} points (median) along the path; "
        f"{len(result.changes)} patch(es) with a CUSUM alarm. Time is when each patch was complete (the vehicle had "
        "left it): the moment a detector could know it." + (" Dashed: the true change (simulator)." if truth_s else "")
    )
    if rows:
        sec.tables.append((("t [s]", "patch", "x [m]", "y [m]", "alarmed"), rows))
    all_flags = [float(x) for x in t_s[table.alarms.all_alarms]] if table.alarms is not None else []
    series_all = {
        "accel_z_rms [m/s^2]": series["accel_z_rms"],
        "c1_mean": series["c1_mean"],
        "temp_mean [degC]": series["temp_mean"],
        "ndvi_mean": series["ndvi_mean"],
    }
    sec.figures.append(
        add(
            "features-summary",
            time_series_figure(
                t_s,
                series_all,
                dict.fromkeys(series_all, all_flags),
                truth_s,
                title="all-feature CUSUM alarms",
                ncols=4,
            ),
            "One feature per group; red: alarms of the combined (all-feature) CUSUM",
        )
    )
    sec.figures.append(
        add(
            "features",
            time_series_figure(t_s, series, flags, truth_s, ncols=4),
            "Each of the 21 features over time with its own CUSUM alarms (paper Fig 15)",
        )
    )
    return sec


def _odometry_figures(result: PipelineResult, add: Any) -> Section | None:
    """Visual odometry health over time: tracks, inliers, fallbacks (cumulative, and red lines where they are),
    residuals, speed and the motion's uncertainty; a table of the fallbacks by reason."""
    steps = result.odometry_steps[1:]
    if not steps:
        return None
    t0 = result.odometry_steps[0].t_ns
    ts = np.asarray([(s.t_ns - t0) * 1e-9 for s in steps])
    fell = np.asarray([s.fallback is not FallbackReason.NONE for s in steps])
    series = {
        "temporal matches (tracks)": np.asarray([s.n_matches for s in steps], float),
        "inliers": np.asarray([s.n_inliers for s in steps], float),
        "fallbacks (cumulative)": np.cumsum(fell).astype(float),
        "reprojection RMS [px]": np.asarray([s.rms_px for s in steps], float),
        "speed [m/s]": np.asarray([np.linalg.norm(s.previous_from_current[:3, 3]) / max(s.dt_s, 1e-9) for s in steps]),
        "sigma rotation [deg] (worst axis)": np.asarray([s.sigmas[0] for s in steps], float),
    }
    prior = np.asarray([s.prior_error_deg for s in steps], float)
    if np.isfinite(prior).any():
        series["gyro prior error [deg]"] = prior
    fell_s = tuple(float(x) for x in ts[fell])
    flags = dict.fromkeys(series, fell_s)
    sec = Section("Visual odometry health")
    counts = fallback_counts(steps)
    sec.paragraphs.append(
        f"{len(steps) + 1} frames; {int(fell.sum())} took their motion from a fallback (red lines), not from their "
        "images. Tracks: keyframe features matched into the frame that passed the circular check; sigma: the "
        "rotation's standard deviation along its worst axis from the final refinement's information."
        + (
            f" {again} frame(s) had a weak first consensus and were tracked again from other seeds."
            if (again := sum(1 for s in steps if s.searched_again))
            else ""
        )
    )
    if counts:
        sec.tables.append((("fallback reason", "frames"), sorted(counts.items(), key=lambda kv: -kv[1])))
    sec.figures.append(
        add(
            "odometry-health",
            time_series_figure(ts, series, flags, title="visual odometry health", ncols=3),
            "Visual odometry per frame: tracks, inliers, fallbacks, residuals, speed, uncertainty",
        )
    )
    return sec


def _gnss_section(result: PipelineResult, add: Any) -> Section | None:
    """The fixes over time (type, residual against the fused trajectory in its sigma bands, outcome), the
    outages the odometry bridged and the correction when the fixes returned (run.json's ``gnss``)."""
    q, doc = result.gnss_quality, result.gnss
    if q is None or doc is None or not len(q.fix_t_ns):
        return None
    t0 = result.recording_span_ns[0] if result.recording_span_ns else int(q.fix_t_ns[0])
    t_s = np.asarray((q.fix_t_ns - t0) * 1e-9, np.float64)
    names = [f.value for f in FixType]
    rank = np.asarray([names.index(f) for f in q.fix_type], np.int64)
    fixes, out, res = doc["fixes"], doc.get("outages", {}), doc.get("residual_h", {})
    align = doc.get("alignment")
    align_s = None if not align else (int(align["t_ns"]) - t0) * 1e-9
    sec = Section("GNSS")
    by_type = ", ".join(f"{k} {v}" for k, v in fixes["by_type"].items())
    sec.paragraphs.append(
        f"{fixes['received']} fixes ({html.escape(by_type)}): {fixes['for_alignment']} for the alignment, "
        f"{fixes['used']} used by the filter of which {fixes['downweighted']} down-weighted (Huber), "
        f"{fixes['rejected']} rejected (too far from the odometry's prediction: not obeyed), "
        f"{fixes['below_min_fix']} below min_fix, {fixes['bad']} with a bad covariance; "
        f"{doc['filter_resets']} filter reset(s). "
        + (
            f"Aligned at {align_s:.1f} s after {align['driven_m']:.1f} m (yaw sigma {align['yaw_sigma_deg']:.2f} deg)."
            if align is not None and align_s is not None
            else '<span class="warn">Never aligned: the run has no georeference.</span>'
        )
    )
    if fixes.get("for_georeference"):
        rigid = doc.get("rigid_fit")
        sec.paragraphs.append(
            f"{fixes['for_georeference']} fixes coarser than gnss.filter_max_sigma_m were kept out of the filter "
            "(their slow error would bend the map). "
            + (
                "The poses are the odometry's, placed by the rigid fit of all the fixes "
                f"({rigid['fixes']} at full weight, RMS {rigid['rms_m']:.2f} m, yaw sigma "
                f"{rigid['yaw_sigma_deg']:.2f} deg)."
                if rigid
                else "The odometry bridged them."
            )
        )
    if res.get("rms_m") is not None:
        within = res["within_sigma"]
        sec.paragraphs.append(
            f"Horizontal residual of the used fixes against the fused trajectory: RMS {res['rms_m']:.3f} m, 95 % "
            f"{res['p95_m']:.3f} m; within 1/2/3 claimed sigmas (DRMS): {within['1']:.0%} / {within['2']:.0%} / "
            f"{within['3']:.0%}. The fused trajectory follows the fixes' slow error where the receiver has one: a "
            "small residual says the fusion agrees with the fixes, not that both are right."
        )
    outages = out.get("list", [])
    sec.paragraphs.append(
        f"{len(outages)} outage(s) (no used fix for over {out.get('threshold_s', 0.0):.1f} s after the alignment), "
        f"longest {out.get('longest_s', 0.0):.1f} s, {out.get('bridged_m', 0.0):.1f} m bridged by the odometry; "
        "the jump at an outage's end is the largest per-frame correction the returning fixes applied in the "
        "2 s after it (the sum over those 2 s beside it)."
    )
    if outages:
        sec.tables.append(
            (
                (
                    "start [s]",
                    "end [s]",
                    "duration [s]",
                    "bridged [m]",
                    "fixes in it",
                    "rejected",
                    "jump [m]",
                    "correction [m]",
                ),
                [
                    (
                        round(o["start_s"], 2),
                        "open at the end" if o["end_s"] is None else round(o["end_s"], 2),
                        round(o["duration_s"], 2),
                        round(o["bridged_m"], 2),
                        o["fixes_received"],
                        o["fixes_rejected"],
                        "" if o["jump_m"] is None else round(o["jump_m"], 3),
                        "" if o["correction_m"] is None else round(o["correction_m"], 3),
                    )
                    for o in outages[:40]
                ],
            )
        )
    spans = [(o["start_s"], o["end_s"] if o["end_s"] is not None else (q.pose_t_ns[-1] - t0) * 1e-9) for o in outages]
    sec.figures.append(
        add(
            "gnss",
            gnss_figure(t_s, rank, names, q.fix_status, q.residual_h_m, q.sigma_h_m, spans, align_s),
            "GNSS fixes over time: type and outcome; horizontal residual against the fused trajectory in the "
            "fixes' claimed 1/2/3-sigma bands; grey: outages",
        )
    )
    return sec


def write_run_report(
    out: Path,
    result: PipelineResult,
    doc: dict[str, Any],
    extra_sections: list[Section] | None = None,
    truth_change_ns: list[int] | None = None,
) -> None:
    """Write figures/*.png and report.html. ``extra_sections`` are appended (metrics, estimation...)."""
    fig_dir = out / "figures"
    figures: dict[str, Figure] = {}

    def add(fid: str, png: bytes, caption: str) -> Figure:
        save_png(png, fig_dir / f"{fid}.png")
        figures[fid] = Figure(fid, png, caption)
        return figures[fid]

    path_xy = result.trajectory.world_from_body[:, :2, 3] if result.trajectory is not None else None
    # A georeferenced run's layers are gridded on its CRS (north up): the path is drawn there too.
    projection = MapProjection(result.georeference) if result.georeference is not None else None
    crs = projection.crs_name if projection is not None else None
    if projection is not None and result.trajectory is not None:
        path_xy = projection.points(result.trajectory.world_from_body[:, :3, 3])[:, :2]
    summary = Section("Run summary")
    summary.tables.append(
        (
            ("item", "value"),
            [
                ("input", doc["input"]),
                ("recording duration [s]", float(doc["recording_duration_s"])),
                ("wall time [s]", float(doc["wall_time_s"])),
                ("real-time factor", float(doc["real_time_factor"] or 0.0)),
                ("trajectory", doc["trajectory_source"]),
                ("map points", int(doc["map_points"])),
                ("groundmap", doc["groundmap_version"]),
            ],
        )
    )
    summary.tables.append(
        (
            ("stage", "sensor", "used", "inputs", "time [s]", "note"),
            [
                (s.name, s.sensor, "yes" if s.used else "skipped", s.count, round(s.time_s, 3), s.reason)
                for s in result.stages
            ],
        )
    )
    if result.warning_records:  # each kind of warning once, with its count and stamps (run.json: warning_records)
        shown = result.warning_records[:40]
        more = len(result.warning_records) - len(shown)
        summary.paragraphs.append(
            '<span class="warn">Warnings</span> (each kind once; times from the start of the run)'
            + (f"; {more} more kinds in run.json" if more else "")
        )
        summary.tables.append(
            (
                ("code", "count", "of", "first [s]", "last [s]", "warning", "what to do"),
                [
                    (
                        r.code,
                        r.count,
                        "" if r.out_of is None else r.out_of,
                        "" if r.first_s is None else round(r.first_s, 2),
                        "" if r.last_s is None else round(r.last_s, 2),
                        r.message,
                        r.hint,
                    )
                    for r in shown
                ],
            )
        )
    elif result.warnings:  # a result built without records (older callers): the lines as they are
        summary.paragraphs.append(
            '<span class="warn">Warnings:</span><br>' + "<br>".join(html.escape(w) for w in result.warnings[:40])
        )
    sections = [summary]
    if result.geometry is not None and result.layers:
        views = layer_views(result)
        g = result.geometry
        lay = Section("Map layers (top views)")
        if projection is None:
            lay.paragraphs.append(
                f"Map {g.cols} x {g.rows} cells of {g.cell_m * 100:.0f} cm, x {g.x_min_m:.2f}..{g.x_max_m:.2f} m, "
                f"y {g.y_min_m:.2f}..{g.y_max_m:.2f} m (world = the first vehicle pose, levelled when an IMU gives "
                "gravity; x forward, y left). "
                "The dashed line is the driven path. GeoTIFFs of every layer are in <code>layers/</code>."
            )
        else:
            lay.paragraphs.append(
                f"Map {g.cols} x {g.rows} cells of {g.cell_m * 100:.0f} cm in {html.escape(str(crs))}, north up: "
                f"easting {g.x_min_m:.2f}..{g.x_max_m:.2f} m, northing {g.y_min_m:.2f}..{g.y_max_m:.2f} m; "
                f"elevation is the WGS84 ellipsoidal height. The arrow points to grid north (true north is "
                f"{abs(projection.convergence_deg):.2f} deg {'west' if projection.convergence_deg > 0 else 'east'} "
                "of it here). The dashed line is the driven path. GeoTIFFs of every layer are in "
                "<code>layers/</code>, the patches and the path as GeoPackages (<code>patches.gpkg</code>, "
                "<code>trajectory.gpkg</code>)."
            )
        lay.figures.append(add("layers", layers_figure(views, g, path_xy, crs=crs), "All layers side by side"))
        up = "north up" if projection is not None else "+y up"
        for v in views:
            lay.figures.append(
                add(
                    f"layer-{v.name}",
                    layer_image_png(v, cell_m=g.cell_m, north_up=projection is not None),
                    f"Layer {v.name}: one block per {g.cell_m * 100:.0f} cm cell, {up}, grey = no data",
                )
            )
        sections.append(lay)
    if result.trajectory is not None:
        tr = Section("Trajectory")
        tr.figures.append(
            add(
                "trajectory",
                trajectory_figure(result.trajectory.world_from_body[:, :2, 3]),
                f"Vehicle trajectory ({result.trajectory_source})",
            )
        )
        sections.append(tr)
        odometry = _odometry_figures(result, add)
        if odometry is not None:
            sections.append(odometry)
        gnss = _gnss_section(result, add)
        if gnss is not None:
            sections.append(gnss)
    if result.imu_t_ns.size:
        vib = Section("Vibration")
        t = (result.imu_t_ns - result.imu_t_ns[0]) * 1e-9
        vib.figures.append(
            add(
                "vibration",
                time_series_figure(t, {"vertical dynamic acceleration [m/s^2]": result.imu_vertical_mps2}, ncols=1),
                "Vertical dynamic acceleration (gravity compensated, Earth frame)",
            )
        )
        sections.append(vib)
    table = result.estimation
    if table is not None and len(table):
        sections.append(_estimation_section(table, result, add, truth_change_ns or []))
    sections.extend(extra_sections or [])
    write_report(
        out / "report.html",
        "groundmap run report",
        sections,
        meta={"groundmap": doc["groundmap_version"], "input": doc["input"]},
    )
