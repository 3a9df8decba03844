"""Half-resolution copy of a recording, for the "match at 800x600" experiment of issue 15 (docs/performance.md).

    .venv/bin/python benchmarks/bench_halfres_recording.py SRC_RECORDING DST_RECORDING

The stereo images are INTER_AREA-downscaled 2x, the rig's stereo intrinsics and VIS-NIR scan line scaled to
match (pixel centres: u' = (u + 0.5) / 2 - 0.5); every other stream (and truth/) is linked, not copied. Running
`groundmap run` + `groundmap eval` on both gives what matching (and odometry) at half resolution costs in
accuracy and saves in CPU, without changing the pipeline.
"""

from __future__ import annotations

import argparse
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    args = ap.parse_args(argv)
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
