"""Fuzz groundmap's readers: mutate valid inputs, assert each reader reads them or raises groundmap's own error.

Every reader of a file a user hands groundmap (stream CSVs, ``sensor.yaml``, ``rig.yaml``, Kalibr camchains,
OpenCV calibrations, ENVI headers and cubes, PNG images, ROS 1 / ROS 2 / MCAP bags) gets valid seed files made
here from a short simulated recording, then mutated: truncation, byte flips, inserted and deleted rows or
lines, duplicated and swapped rows, a value replaced by a wrong type or an extreme number. The reader must
either read the mutated input or raise a :class:`groundmap.errors.GroundmapError` (which the CLI prints as one
line); any other exception is a finding, written with its input to ``--findings``.

    python benchmarks/fuzz_readers.py --minutes 10            # a campaign over all readers
    python benchmarks/fuzz_readers.py --minutes 1 --target imu_csv

The bounded version runs in CI (``tests/test_fuzz_readers.py``, hypothesis drives the mutation seeds).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import shutil
import sys
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from groundmap.errors import GroundmapError
from groundmap.io.folder import read_visnir_cube
from groundmap.io.images import read_image
from groundmap.io.registry import open_recording
from groundmap.rig import Rig

# Values a careless exporter or a damaged file puts where a number belongs.
WRONG_VALUES = ("", "nan", "inf", "-inf", "1e30", "-1e30", "abc", "0x1F", "1,5", "[]", "{}", "null", "-1", "0",
                "9223372036854775808", "1.5.3", "true", " ", "\t", "é", "\x00")  # fmt: skip
MUTATIONS = ("truncate", "flip_bytes", "insert_row", "delete_row", "duplicate_row", "swap_rows", "wrong_value",
             "drop_column", "empty")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Target:
    """One reader: the file (relative to the seed folder) that is mutated and how the reader is called on it."""

    name: str
    file: str  # relative path inside the seed folder
    text: bool  # line-based mutations apply
    read: Callable[[Path], object]  # called with the mutated copy's root (or the file itself for single files)
    single_file: bool = False  # read() gets the file path, not the folder


def _consume(rec: Any, images: int = 3) -> None:
    """Read every stream the way ``run`` does: summary, IMU, VIS-NIR, and the first images of each camera."""
    rec.summary()
    rec.imu()
    rec.odometry()
    rec.visnir_raw()
    for i, pair in enumerate(rec.stereo_pairs()):
        if i >= images:
            break
        pair.left.load()
        pair.right.load()
    for i, frame in enumerate(rec.thermal_frames()):
        if i >= images:
            break
        frame.counts.load()
    for _ in rec.visnir_lines():
        pass


def _read_folder(root: Path) -> None:
    _consume(open_recording(root))


def _read_bag(path: Path) -> None:
    _consume(open_recording(path))


def _read_first_png(root: Path) -> None:
    read_image(root)


def _read_rig(path: Path) -> None:
    Rig.load(path)


def _read_visnir(root: Path) -> None:
    read_visnir_cube(root / "visnir0")


def _first_image(folder: Path) -> str:
    return str(sorted((folder / "data").iterdir())[0].relative_to(folder.parent))


def targets(seed: Path) -> list[Target]:
    """The readers and the seed file each one is fuzzed on."""
    rec = seed / "recording"
    out = [
        Target("imu_csv", "recording/imu0/data.csv", True, _read_folder),
        Target("cam0_csv", "recording/cam0/data.csv", True, _read_folder),
        Target("cam1_csv", "recording/cam1/data.csv", True, _read_folder),
        Target("thermal_csv", "recording/thermal0/data.csv", True, _read_folder),
        Target("visnir_csv", "recording/visnir0/data.csv", True, _read_folder),
        Target("sensor_yaml", "recording/cam0/sensor.yaml", True, _read_folder),
        Target("envi_header", "recording/visnir0/cube.hdr", True, _read_visnir),
        Target("envi_cube", "recording/visnir0/cube.bil", False, _read_visnir),
        Target("rig_yaml", "recording/rig.yaml", True, _read_rig, single_file=True),
        Target("kalibr_yaml", "kalibr/camchain-imucam.yaml", True, _read_rig, single_file=True),
        Target("opencv_yaml", "opencv/extrinsics.yml", True, _read_rig, single_file=True),
        Target("png_stereo", "recording/" + _first_image(rec / "cam0"), False, _read_first_png, single_file=True),
        Target("png_thermal", "recording/" + _first_image(rec / "thermal0"), False, _read_first_png, True),
    ]
    out += [Target(f"bag_{fmt}", name, False, _read_bag, single_file=True) for fmt, name in BAGS.items()]
    return out


BAGS = {"rosbag1": "bags/rec.bag", "mcap": "bags/rec.mcap", "rosbag2": "bags/rec_ros2/rec_ros2.db3"}


def _kalibr_from_rig(rig: Rig) -> dict[str, Any]:
    assert rig.stereo is not None and rig.imu is not None
    cams: dict[str, Any] = {}
    for i, (cam, T) in enumerate(((rig.stereo.left, None), (rig.stereo.right, rig.stereo.right_from_left))):
        d: dict[str, Any] = {
            "camera_model": "pinhole",
            "intrinsics": [cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px],
            "distortion_model": "radtan",
            "distortion_coeffs": [float(v) for v in cam.dist[:4]] + [0.0] * max(0, 4 - len(cam.dist)),
            "resolution": list(cam.size_px),
            "rostopic": f"/cam{i}/image_raw",
        }
        if T is not None:
            d["T_cn_cnm1"] = np.asarray(T).tolist()
        else:
            # Kalibr's T_cam_imu maps IMU coordinates into cam0's.
            d["T_cam_imu"] = (rig.left_from_vehicle @ rig.imu.vehicle_from_imu).tolist()
            d["timeshift_cam_imu"] = 0.0021
        cams[f"cam{i}"] = d
    return cams


def make_seeds(folder: Path) -> Path:
    """Valid inputs of every kind, made once: a 0.6 s demo-profile recording, its bags, a Kalibr and an OpenCV
    calibration of its rig."""
    from groundmap.io.convert import write_recording
    from groundmap.sim import simulate

    folder = Path(folder)
    done = folder / "seeds.ok"
    if done.is_file():
        return folder
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    rec = simulate(folder / "recording", scenario="grass-to-paved", duration_s=0.6, profile="demo", seed=1)
    (folder / "bags").mkdir()
    source = open_recording(rec)
    write_recording(source, folder / BAGS["rosbag1"], "rosbag1")
    write_recording(source, folder / BAGS["mcap"], "mcap")
    write_recording(source, folder / "bags" / "rec_ros2", "rosbag2")
    rig = Rig.load(rec / "rig.yaml")
    (folder / "kalibr").mkdir()
    (folder / "kalibr" / "camchain-imucam.yaml").write_text(yaml.safe_dump(_kalibr_from_rig(rig)))
    (folder / "opencv").mkdir()
    assert rig.stereo is not None
    st = rig.stereo
    fs = cv2.FileStorage(str(folder / "opencv" / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for k, cam in (("1", st.left), ("2", st.right)):
        fs.write("M" + k, np.asarray(cam.K))
        fs.write("D" + k, np.asarray(cam.dist, dtype=np.float64).reshape(1, -1))
    fs.release()
    fs = cv2.FileStorage(str(folder / "opencv" / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("R", np.asarray(st.right_from_left)[:3, :3])
    fs.write("T", np.asarray(st.right_from_left)[:3, 3].reshape(3, 1))
    fs.write("imageSize", np.array([list(st.left.size_px)]))
    fs.release()
    done.write_text("ok\n")
    return folder


def mutate(data: bytes, rng: random.Random, text: bool) -> tuple[bytes, str]:
    """One mutation of ``data``; returns the mutated bytes and a short description of what was done."""
    kinds = MUTATIONS if text else ("truncate", "flip_bytes", "empty")
    kind = rng.choice(kinds)
    if kind == "empty" or not data:
        return b"", "empty"
    if kind == "truncate":
        at = rng.randrange(len(data))
        return data[:at], f"truncate at byte {at} of {len(data)}"
    if kind == "flip_bytes":
        buf = bytearray(data)
        n = rng.choice((1, 1, 2, 8, 64))
        where = []
        for _ in range(n):
            i = rng.randrange(len(buf))
            buf[i] = rng.randrange(256)
            where.append(i)
        return bytes(buf), f"flip {n} bytes at {where[:4]}"
    lines = data.split(b"\n")
    i = rng.randrange(len(lines))
    j = rng.randrange(len(lines))
    if kind == "insert_row":
        fields = [rng.choice(WRONG_VALUES) for _ in range(rng.randrange(1, 12))]
        lines.insert(i, ",".join(fields).encode())
        return b"\n".join(lines), f"insert row {i + 1}"
    if kind == "delete_row":
        del lines[i]
        return b"\n".join(lines), f"delete line {i + 1}"
    if kind == "duplicate_row":
        lines.insert(i, lines[j])
        return b"\n".join(lines), f"copy line {j + 1} to {i + 1}"
    if kind == "swap_rows":
        lines[i], lines[j] = lines[j], lines[i]
        return b"\n".join(lines), f"swap lines {i + 1} and {j + 1}"
    sep = b"," if b"," in lines[i] else b" "
    fields = lines[i].split(sep)
    k = rng.randrange(len(fields))
    if kind == "drop_column":
        del fields[k]
        lines[i] = sep.join(fields)
        return b"\n".join(lines), f"drop field {k + 1} of line {i + 1}"
    value = rng.choice(WRONG_VALUES).encode()
    fields[k] = value if rng.random() < 0.5 else fields[k].split(b":")[0] + b": " + value
    lines[i] = sep.join(fields)
    return b"\n".join(lines), f"field {k + 1} of line {i + 1} -> {value!r}"


@dataclasses.dataclass
class Outcome:
    target: str
    mutation: str
    result: str  # "read", "refused" (our error) or "FINDING"
    error: str = ""


def try_one(seed: Path, target: Target, work: Path, rng: random.Random) -> tuple[Outcome, bytes]:
    """Copy the seed (hard links), mutate the target file, call the reader; classify what happened."""
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(seed, work, copy_function=os.link)
    path = work / target.file
    original = (seed / target.file).read_bytes()
    data, what = mutate(original, rng, target.text)
    path.unlink()  # a hard link: replace it, never write through to the seed
    path.write_bytes(data)
    arg = path if target.single_file else work / "recording"
    if target.name.startswith("bag_"):
        arg = work / target.file if target.name != "bag_rosbag2" else work / "bags" / "rec_ros2"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            target.read(arg)
    except GroundmapError as err:
        return Outcome(target.name, what, "refused", str(err).splitlines()[0][:200]), data
    except Exception as err:  # anything else is what the campaign looks for
        tb = traceback.extract_tb(err.__traceback__)[-1]
        where = f"{Path(tb.filename).name}:{tb.lineno}"
        return Outcome(target.name, what, "FINDING", f"{type(err).__name__} at {where}: {err}"[:300]), data
    return Outcome(target.name, what, "read"), data


def campaign(
    seed: Path, work: Path, minutes: float, names: list[str] | None, findings: Path, rng_seed: int
) -> dict[str, Any]:
    tgts = [t for t in targets(seed) if names is None or t.name in names]
    rng = random.Random(rng_seed)
    deadline = time.monotonic() + minutes * 60
    counts: dict[str, Counter[str]] = {t.name: Counter() for t in tgts}
    unique: dict[str, Outcome] = {}
    i = 0
    while time.monotonic() < deadline:
        target = tgts[i % len(tgts)]
        i += 1
        outcome, data = try_one(seed, target, work, rng)
        counts[target.name][outcome.result] += 1
        if outcome.result == "FINDING":
            key = f"{target.name}: {outcome.error.split(': ')[0]}"
            if key not in unique:
                unique[key] = outcome
                findings.mkdir(parents=True, exist_ok=True)
                (findings / f"{len(unique):03d}_{target.name}.bin").write_bytes(data)
                print(f"FINDING {key} ({outcome.mutation}): {outcome.error}", flush=True)
    shutil.rmtree(work, ignore_errors=True)
    return {
        "minutes": minutes,
        "inputs_tried": sum(sum(c.values()) for c in counts.values()),
        "per_reader": {k: dict(v) for k, v in counts.items()},
        "findings": [dataclasses.asdict(o) for o in unique.values()],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=1.0, help="how long to fuzz (all readers in turn)")
    ap.add_argument("--target", action="append", help="only this reader (repeatable); default: all")
    ap.add_argument("--seed-dir", type=Path, default=Path.home() / ".cache" / "groundmap" / "fuzz_seeds")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: beside the seeds)")
    ap.add_argument("--findings", type=Path, default=Path("fuzz_findings"))
    ap.add_argument("--rng-seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="write the summary here")
    ap.add_argument("--list", action="store_true", help="list the readers and exit")
    args = ap.parse_args(argv)
    seed = make_seeds(args.seed_dir)
    if args.list:
        for t in targets(seed):
            print(f"{t.name:14s} {t.file}")
        return 0
    work = args.work or args.seed_dir.with_name(args.seed_dir.name + f"_work{os.getpid()}")
    doc = campaign(seed, work, args.minutes, args.target, args.findings, args.rng_seed)
    print(f"{doc['inputs_tried']} inputs in {args.minutes} min; findings: {len(doc['findings'])}")
    for name, c in doc["per_reader"].items():
        read, refused, found = c.get("read", 0), c.get("refused", 0), c.get("FINDING", 0)
        print(f"  {name:14s} read {read:5d}  refused {refused:5d}  FINDING {found}")
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1))
    return 1 if doc["findings"] else 0


if __name__ == "__main__":
    sys.exit(main())
