"""Half-resolution copy of a recording, for the "match at 800x600" experiment of issue 15 (docs/performance.md).

    .venv/bin/python benchmarks/bench_halfres_recording.py SRC_RECORDING DST_RECORDING

The stereo images are INTER_AREA-downscaled 2x, the rig's stereo intrinsics and VIS-NIR scan line scaled to
match (pixel centres: u' = (u + 0.5) / 2 - 0.5); every other stream (and truth/) is linked, not copied. Running
`groundmap run` + `groundmap eval` on both gives what matching (and odometry) at half resolution costs in
accuracy and saves in CPU, without changing the pipeline.

The pipeline now has it as an option (``stereo.match_scale``: matching alone at reduced scale, the odometry at
full size). ``--frames N`` measures, instead of copying, how a recording's first N stereo pairs (with truth
disparity) match at full size and at half scale by the two ways of getting the half-size rectified pair: the
area average of the full-size rectified images (what ``StereoProcessor`` does) and one remap of the raw images
with maps built for the scaled camera. Per way: ``process()`` CPU ms a frame (its steps' process-CPU ms; the
remap is done outside the processor's clock and counted in the total), and the disparity error against truth in
full-resolution px (truth sampled at the scaled pixel centres): median (bias), median |error|, share > 1 px, and
density:

    .venv/bin/python benchmarks/bench_halfres_recording.py --frames 4 REC
"""

from __future__ import annotations

import argparse
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from groundmap.io.images import read_image
from groundmap.pipeline_config import PIPELINE_STEREO
from groundmap.rig import Rig
from groundmap.stereo.processor import StereoProcessor

LINKED_STREAMS = ("imu0", "thermal0", "visnir0", "truth")


def half_rig(rig: dict[str, Any]) -> dict[str, Any]:
    """The rig.yaml mapping with its stereo cameras and scan line at half resolution (a copy)."""
    out = yaml.safe_load(yaml.safe_dump(rig))
    for side in ("left", "right"):
        cam = out["stereo"][side]
        cam["width_px"] //= 2
        cam["height_px"] //= 2
        K = np.array(cam["K"], dtype=np.float64)
        K[0, 0] /= 2
        K[1, 1] /= 2
        K[0:2, 2] = (K[0:2, 2] + 0.5) / 2 - 0.5
        cam["K"] = K.tolist()
    if out.get("visnir") is not None:
        line = out["visnir"]["scan_line_in_left"]
        for key in ("u_coeffs", "v_coeffs"):
            coeffs = [0.5 * c for c in line[key]]
            coeffs[0] -= 0.25
            line[key] = coeffs
    return out


def _downscale(paths: tuple[Path, Path]) -> None:
    src, dst = paths
    img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SystemExit(f"{src}: not an image OpenCV can read")
    h, w = img.shape[:2]
    cv2.imwrite(str(dst), cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA))


class _RemapProcessor(StereoProcessor):
    """The half-size pair from one remap of the raw images with the scaled camera's maps (the alternative)."""

    _raw_pair: tuple[Any, Any]

    def _match_images(self, left_r: Any, right_r: Any) -> tuple[Any, Any]:
        return self._raw_pair

    def process(self, left_rgb: Any, right_rgb: Any) -> Any:
        self._raw_pair = self.match_rect.rectify(left_rgb, right_rgb)
        return super().process(left_rgb, right_rgb)


def _truth_at(proc: StereoProcessor, truth_full: np.ndarray) -> np.ndarray:
    """Truth disparity (full-size rectified geometry) at the matched pixels' centres, in matched px."""
    if proc.match_rect is proc.rect:
        return truth_full
    (w, h), (wf, hf) = proc.match_rect.size_px, proc.rect.size_px
    sx, sy = w / wf, h / hf
    uu, vv = np.meshgrid(
        ((np.arange(w) + 0.5) / sx - 0.5).astype(np.float32), ((np.arange(h) + 0.5) / sy - 0.5).astype(np.float32)
    )
    d = cv2.remap(truth_full.astype(np.float32), uu, vv, cv2.INTER_LINEAR, borderValue=float("nan"))
    return np.asarray(d, np.float64) * sx


def compare_downscale(rec: Path, n_frames: int) -> dict[str, dict[str, float]]:
    """process() at full size, at half scale (area average) and at half scale (one remap): CPU and accuracy."""
    rig = Rig.load(rec / "truth" / "rig.yaml")
    index = np.loadtxt(rec / "truth" / "disparity" / "index.csv", delimiter=",", skiprows=1, dtype=np.int64)
    stamps = [int(a) for a, _ in index.reshape(-1, 2)][:n_frames]
    pairs = [
        (s, read_image(rec / "cam0" / "data" / f"{s}.png"), read_image(rec / "cam1" / "data" / f"{s}.png"))
        for s in stamps
    ]
    out: dict[str, dict[str, float]] = {}
    for name, cls, scale in (
        ("full size", StereoProcessor, 1.0),
        ("half, area average", StereoProcessor, 0.5),
        ("half, one remap", _RemapProcessor, 0.5),
    ):
        proc = cls(rig, PIPELINE_STEREO.replace(match_scale=scale))
        cpu, errs, dens, steps = [], [], [], []
        for stamp, left, right in pairs:
            c0 = time.process_time()
            res = proc.process(left, right)
            cpu.append((time.process_time() - c0) * 1e3)
            steps.append(res.cpu_ms)
            truth = _truth_at(proc, np.load(rec / "truth" / "disparity" / f"{stamp}.npy"))
            ok = np.isfinite(res.disparity_px) & np.isfinite(truth)
            errs.append((res.disparity_px[ok] - truth[ok]) * proc.rect.size_px[0] / proc.match_rect.size_px[0])
            dens.append(ok.sum() / max(1, np.isfinite(truth).sum()))
        e = np.concatenate(errs)
        row = {
            "cpu_ms": float(np.median(cpu)),
            **{f"step_{k}_ms": float(np.median([s.get(k, np.nan) for s in steps])) for k in steps[0]},
            "bias_full_px": float(np.median(e)),
            "mae_full_px": float(np.median(np.abs(e))),
            "bad1": float(np.mean(np.abs(e) > 1)),
            "density": float(np.mean(dens)),
        }
        out[name] = row
        print(
            f"{name:20s} process() {row['cpu_ms']:5.0f} CPU ms a frame ("
            + ", ".join(f"{k} {v:.0f}" for k, v in row.items() if k.startswith("step_"))
            + f"); error vs truth in full-size px: median {row['bias_full_px']:+.4f}, median |e| "
            f"{row['mae_full_px']:.4f}, > 1 px {row['bad1']:.3%}; density {row['density']:.1%}",
            flush=True,
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path, nargs="?")
    ap.add_argument("--frames", type=int, help="compare the ways of matching at half scale on N frames of SRC")
    args = ap.parse_args(argv)
    if args.frames:
        compare_downscale(args.src, args.frames)
        return 0
    if args.dst is None:
        ap.error("give DST (the half-resolution copy) or --frames N")
    src, dst = args.src, args.dst
    dst.mkdir(parents=True, exist_ok=True)
    for name in LINKED_STREAMS:
        if (src / name).exists() and not (dst / name).exists():
            (dst / name).symlink_to((src / name).resolve())
    rig = yaml.safe_load((src / "rig.yaml").read_text())
    (dst / "rig.yaml").write_text(yaml.safe_dump(half_rig(rig), sort_keys=False))
    jobs = []
    for cam in ("cam0", "cam1"):
        (dst / cam / "data").mkdir(parents=True, exist_ok=True)
        for f in (src / cam).iterdir():
            if f.is_file():
                shutil.copy(f, dst / cam / f.name)
        jobs += [(f, dst / cam / "data" / f.name) for f in sorted((src / cam / "data").iterdir())]
    with ThreadPoolExecutor(2) as pool:
        list(pool.map(_downscale, jobs))
    print(f"{len(jobs)} images at half resolution in {dst}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
