"""Speed of bag reading: MB/s and messages/s of ROS 1, ROS 2 (sqlite3) and MCAP bags through the bag source.

A synthetic recording at the paper's sizes and rates (1600 x 1200 RGB stereo at 7.5 Hz, 160 x 120 thermal at
15 Hz, 1920-pixel x 301-band VIS-NIR lines at 128 Hz, IMU at 128 Hz; about 240 MB per recorded second) is written
once per format with :func:`groundmap.io.convert.write_recording`, then read back the way ``groundmap run`` reads it:
open (index pass), then every message in time order with every image decoded.

    .venv/bin/python benchmarks/bench_bag.py                  # paper sizes, 1 s of recording per format
    .venv/bin/python benchmarks/bench_bag.py --duration-s 3   # longer
    .venv/bin/python benchmarks/bench_bag.py --quick          # tiny sizes (the smoke test runs this)

Prints, per format: bag size, open and read times, MB/s and messages/s over open + read, and the real-time
factor (recorded seconds per second of reading; > 1 means reading keeps up with the sensors).
"""

from __future__ import annotations

import argparse
import heapq
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from groundmap.geometry import FloatArray, Trajectory
from groundmap.io.bag import BagRecording
from groundmap.io.base import StampIssue, StreamSummary
from groundmap.io.convert import write_recording
from groundmap.rig import Rig
from groundmap.types import ImageRef, ImuSeries, Message, Sensor, StereoPair, ThermalFrame, VisNirLine

T0 = 1_750_000_000_000_000_000


class SyntheticRecording:
    """An in-memory source with the reader interface; images are generated on demand from a seed."""

    def __init__(self, duration_s: float, stereo_wh: tuple[int, int], visnir_px_bands: tuple[int, int]) -> None:
        self.path = Path("synthetic")
        self.rig: Rig | None = None
        self.issues: list[StampIssue] = []
        self._pairs: list[tuple[int, int]] = []
        self.duration_s = duration_s
        self.stereo_wh = stereo_wh
        self.n_px, self.n_bands = visnir_px_bands
        self.rates = {"stereo": 7.5, "thermal": 15.0, "visnir": 128.0, "imu": 128.0}

    def _t(self, sensor: str) -> np.ndarray:
        n = max(1, int(self.duration_s * self.rates[sensor]))
        return T0 + np.round(np.arange(n) * 1e9 / self.rates[sensor]).astype(np.int64)

    @property
    def sensors(self) -> set[Sensor]:
        return {Sensor.STEREO, Sensor.THERMAL, Sensor.VISNIR, Sensor.IMU}

    def stereo_pairs(self) -> Iterator[StereoPair]:
        rng = np.random.default_rng(1)
        w, h = self.stereo_wh
        for i, t in enumerate(self._t("stereo")):
            yield StereoPair(
                int(t),
                ImageRef.of(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)),
                ImageRef.of(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)),
                i,
            )

    def thermal_frames(self) -> Iterator[ThermalFrame]:
        rng = np.random.default_rng(2)
        for i, t in enumerate(self._t("thermal")):
            yield ThermalFrame(int(t), ImageRef.of(rng.integers(9000, 14000, (120, 160), dtype=np.uint16)), i)

    def visnir_lines(self) -> Iterator[VisNirLine]:
        rng = np.random.default_rng(3)
        for i, t in enumerate(self._t("visnir")):
            yield VisNirLine(int(t), rng.random((self.n_px, self.n_bands), dtype=np.float32), i)

    def visnir_wavelengths_nm(self) -> FloatArray | None:
        return np.linspace(400.0, 1000.0, self.n_bands)

    def imu(self) -> ImuSeries | None:
        t = self._t("imu")
        rng = np.random.default_rng(4)
        accel = rng.normal(size=(t.size, 3)) + np.array([0.0, 0.0, 9.81])
        return ImuSeries(t, rng.normal(size=(t.size, 3)) * 0.01, accel, np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1)))

    def odometry(self) -> Trajectory | None:
        return None

    def messages(self, sensors: Iterable[Sensor] | None = None) -> Iterator[Message]:
        imu = self.imu()
        assert imu is not None
        its: list[Iterator[Message]] = [
            self.stereo_pairs(),
            self.thermal_frames(),
            self.visnir_lines(),
            iter(imu.samples()),
        ]
        return heapq.merge(*its, key=lambda m: m.t_ns)

    def summary(self) -> list[StreamSummary]:
        return []


def _read_all(path: Path) -> tuple[float, float, int]:
    """Open (index pass) and read every message with every image decoded; returns open_s, read_s, messages."""
    t0 = time.perf_counter()
    rec = BagRecording(path)
    t1 = time.perf_counter()
    n = 0
    for m in rec.messages():
        if isinstance(m, StereoPair):
            m.left.load()
            m.right.load()
        elif isinstance(m, ThermalFrame):
            m.counts.load()
        n += 1
    return t1 - t0, time.perf_counter() - t1, n


def _size(path: Path) -> int:
    return path.stat().st_size if path.is_file() else sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny inputs, for the smoke test")
    ap.add_argument("--duration-s", type=float, default=1.0, help="recorded seconds per bag")
    ap.add_argument("--formats", default="rosbag1,rosbag2,mcap", help="comma-separated bag formats")
    args = ap.parse_args(argv)
    duration = 0.25 if args.quick else args.duration_s
    stereo_wh, visnir = ((64, 48), (32, 8)) if args.quick else ((1600, 1200), (1920, 301))
    rec = SyntheticRecording(duration, stereo_wh, visnir)
    # The import of rosbags and its type generation happen once, outside the timings.
    import rosbags.highlevel  # noqa: F401

    results: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="bench_bag_") as tmp:
        for fmt in [f.strip() for f in args.formats.split(",") if f.strip()]:
            name = {"rosbag1": "run.bag", "rosbag2": "run_ros2", "mcap": "run.mcap"}[fmt]
            t0 = time.perf_counter()
            bag = write_recording(rec, Path(tmp) / name, fmt)
            write_s = time.perf_counter() - t0
            size_mb = _size(bag) / 1e6
            _read_all(bag)  # warm-up: type generation and the page cache, as a second run would see
            open_s, read_s, n = _read_all(bag)
            total = open_s + read_s
            results |= {
                f"{fmt}_size_mb": size_mb,
                f"{fmt}_write_s": write_s,
                f"{fmt}_open_s": open_s,
                f"{fmt}_read_s": read_s,
                f"{fmt}_mb_per_s": size_mb / total,
                f"{fmt}_msgs_per_s": n / total,
                f"{fmt}_real_time_factor": duration / total,
            }
            print(
                f"{fmt:8s} {size_mb:8.1f} MB  {n:6d} msgs  write {write_s:6.2f} s  open {open_s:6.2f} s  "
                f"read {read_s:6.2f} s  {size_mb / total:7.1f} MB/s  {n / total:8.0f} msgs/s  "
                f"x{duration / total:5.2f} real time",
                flush=True,
            )
            shutil.rmtree(bag) if bag.is_dir() else bag.unlink()
    return results


if __name__ == "__main__":
    main()
