"""``groundmap stereo LEFT RIGHT --out DIR``: one stereo pair -> disparity TIFF/PNG and a PLY point cloud."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

HELP = """Match one stereo pair: check a calibration or tune the matcher.

Writes DIR/disparity.tif (float32 disparity of the rectified left image in px, NaN where invalid,
x_right = x_left - d), DIR/disparity.png (colour-mapped, invalid black), DIR/cloud.ply (binary PLY,
x y z in metres + red green blue; voxel-averaged and outlier-filtered, in the vehicle frame of the rig,
or the left camera frame with --rectified) and DIR/stereo_config.yaml (the effective configuration).

Examples:

  groundmap stereo left.png right.png --rig rig.yaml --out out/pair1

  groundmap stereo left.png right.png --rig rig.yaml --out out/banded --ground-band --max-disparity-px 96

  groundmap stereo im0.png im1.png --out out/mb --rectified --focal-px 994.978 --baseline-m 0.193
  --cx-px 311.193 --cy-px 254.877 --doffs-px 31.086

  groundmap stereo l.png r.png --rig rig.yaml --out o --config stereo.yaml --raw-cloud
"""


def register(app: typer.Typer) -> None:
    app.command("stereo", help=HELP)(stereo)


def stereo(
    left: Path = typer.Argument(..., help="Left image (PNG/JPEG, raw unless --rectified)."),
    right: Path = typer.Argument(..., help="Right image, same size as the left."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (created when complete; see --overwrite)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier result in OUT (whole)."),
    rig: Path | None = typer.Option(None, "--rig", help="rig.yaml (or Kalibr / OpenCV calibration) with stereo."),
    rectified: bool = typer.Option(
        False, "--rectified", help="The pair is already rectified (give --focal-px and --baseline-m instead of --rig)."
    ),
    focal_px: float | None = typer.Option(None, "--focal-px", help="Rectified focal length in px."),
    baseline_m: float | None = typer.Option(None, "--baseline-m", help="Stereo baseline in m."),
    cx_px: float | None = typer.Option(None, "--cx-px", help="Left principal point x (default: image centre)."),
    cy_px: float | None = typer.Option(None, "--cy-px", help="Principal point y (default: image centre)."),
    doffs_px: float = typer.Option(
        0.0, "--doffs-px", help="cx_right - cx_left (Middlebury doffs): z = f B / (d + doffs)."
    ),
    config: Path | None = typer.Option(
        None,
        "--config",
        help="YAML with StereoConfig keys (top level or under 'stereo:'); options given here override it.",
    ),
    min_disparity_px: int | None = typer.Option(None, "--min-disparity-px"),
    max_disparity_px: int | None = typer.Option(None, "--max-disparity-px", help="Largest disparity searched."),
    block_size_px: int | None = typer.Option(None, "--block-size-px", help="Odd matching block size."),
    p1: float | None = typer.Option(None, "--p1", help="Small-jump penalty per channel and block pixel."),
    p2: float | None = typer.Option(None, "--p2", help="Large-jump penalty per channel and block pixel."),
    uniqueness: int | None = typer.Option(None, "--uniqueness", help="Uniqueness ratio in percent."),
    mode: str | None = typer.Option(None, "--mode", help="SGBM mode: sgbm, hh, 3way, hh4."),
    ground_band: bool | None = typer.Option(
        None, "--ground-band/--no-ground-band", help="Search each row only around the ground (needs --rig)."
    ),
    voxel_m: float | None = typer.Option(None, "--voxel-m", help="Voxel edge in m (0 = none)."),
    raw_cloud: bool = typer.Option(False, "--raw-cloud", help="Write every triangulated pixel, unfiltered."),
) -> None:
    import numpy as np
    import yaml

    from groundmap.atomic import STEREO_MARKERS, StagedOutput
    from groundmap.errors import ConfigError, InputError
    from groundmap.io.images import read_image
    from groundmap.rig import Rig
    from groundmap.stereo import StereoConfig, StereoProcessor
    from groundmap.yamlio import load_yaml

    if (rig is None) == (not rectified):
        raise InputError("give either --rig RIG.yaml or --rectified --focal-px F --baseline-m B (not both)")
    base: dict[str, Any] = {}
    if config is not None:
        try:
            loaded = load_yaml(config.read_text(encoding="utf-8")) or {}
        except (OSError, yaml.YAMLError) as err:
            raise ConfigError(f"{config}: cannot read the stereo configuration ({err})") from err
        base = loaded.get("stereo", loaded) if isinstance(loaded, dict) else loaded
        if not isinstance(base, dict):
            raise ConfigError(f"{config}: expected a mapping of StereoConfig keys")
    overrides = {
        "min_disparity_px": min_disparity_px,
        "max_disparity_px": max_disparity_px,
        "block_size_px": block_size_px,
        "p1": p1,
        "p2": p2,
        "uniqueness_ratio_pct": uniqueness,
        "mode": mode,
        "ground_band": ground_band,
        "voxel_m": voxel_m,
    }
    base.update({k: v for k, v in overrides.items() if v is not None})
    cfg = StereoConfig.from_dict(base, str(config) if config else "stereo")

    left_img = read_image(left)
    right_img = read_image(right)
    for name, img in (("left", left_img), ("right", right_img)):
        if img.dtype != np.uint8:
            raise InputError(
                f"{name} image {left if name == 'left' else right}: 16-bit images are not supported "
                "by the matcher; convert to 8 bit"
            )
    if left_img.ndim != right_img.ndim:  # one gray, one colour: match in gray
        left_img = left_img if left_img.ndim == 2 else left_img.mean(axis=2).astype(np.uint8)
        right_img = right_img if right_img.ndim == 2 else right_img.mean(axis=2).astype(np.uint8)
    if rectified:
        if focal_px is None or baseline_m is None:
            raise InputError("--rectified needs --focal-px and --baseline-m")
        if cfg.ground_band or cfg.ground_roi:
            raise InputError("--ground-band needs the rig's mounting: use --rig instead of --rectified")
        h, w = left_img.shape[:2]
        proc = StereoProcessor.for_rectified((w, h), focal_px, baseline_m, cx_px, cy_px, doffs_px, cfg)
    elif rig is not None:
        proc = StereoProcessor(Rig.load(rig), cfg)
    else:
        raise InputError("give --rig RIG.yaml")
    # Pre-flight before matching; the files appear in OUT together, when all are written.
    stage = StagedOutput(
        out,
        overwrite=overwrite,
        inputs=[left, right, *(p for p in (rig, config) if p is not None)],
        markers=STEREO_MARKERS,
        need_bytes=STEREO_BYTES_PER_PX * left_img.shape[0] * left_img.shape[1],
        what="stereo result",
    )
    stage.preflight()
    result = proc.process(left_img, right_img)
    with stage:
        _write_result(stage.path, result, cfg, raw_cloud=raw_cloud)
    xyz = result.points_vehicle_m if raw_cloud else result.cloud_vehicle_m
    msg = (
        f"density {result.density:.1%}, {result.points_left_m.shape[0]} points, {xyz.shape[0]} written to "
        f"{out / 'cloud.ply'}; " + ", ".join(f"{k} {v:.0f} ms" for k, v in result.timings_ms.items())
    )
    typer.echo(msg if not result.reason else f"empty result: {result.reason}")


# Output size per pixel of the left image, for the free-space pre-flight: float32 disparity TIFF (<= 4 B), the
# colour PNG (<= 3 B) and a raw cloud of up to one point per pixel (x y z float32 + rgb: 15 B), with margin.
STEREO_BYTES_PER_PX = 32


def _write_result(out: Path, result: Any, cfg: Any, *, raw_cloud: bool) -> None:
    import yaml

    from groundmap.atomic import atomic_write_text
    from groundmap.io.writers import write_image_tiff, write_ply

    write_image_tiff(
        out / "disparity.tif",
        result.disparity_px,
        band_tags={
            "description": "disparity of the rectified left image, px, NaN = invalid, x_right = x_left - d",
            "units": "px",
        },
    )
    _write_png(out / "disparity.png", result.disparity_px)
    if raw_cloud:
        xyz, rgb = result.points_vehicle_m, result.rgb
    else:
        xyz, rgb = result.cloud_vehicle_m, result.cloud_rgb
    write_ply(out / "cloud.ply", xyz, {"rgb": rgb})
    atomic_write_text(
        out / "stereo_config.yaml",
        "# groundmap stereo: effective configuration\n" + yaml.safe_dump({"stereo": cfg.to_dict()}, sort_keys=False),
    )


def _write_png(path: Path, disparity: Any) -> None:
    import cv2
    import numpy as np

    from groundmap.io.images import write_image

    d = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(d)
    img = np.zeros((*d.shape, 3), np.uint8)
    if np.any(valid):
        lo, hi = np.percentile(d[valid], [1, 99])
        scaled = np.clip((np.where(valid, d, lo) - lo) / max(float(hi - lo), 1e-6) * 255, 0, 255).astype(np.uint8)
        img = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
        img[~valid] = 0
    write_image(path, img)
