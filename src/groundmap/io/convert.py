"""Conversion: write any source (folder, bag, simulator) as a recording folder or a bag
(:func:`write_recording`, ``groundmap convert``)."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

from groundmap.errors import RecordingError
from groundmap.io.bag.topics import DEFAULT_TOPICS, BagTopics, rig_sidecar_path
from groundmap.io.bag.writer import BagFormat, write_bag
from groundmap.io.base import Recording, nominal_rates, sensor_clock_ns
from groundmap.io.folder import FolderWriter
from groundmap.types import PoseSample, Sensor, StereoPair, ThermalFrame, VisNirLine


def write_recording(
    recording: Recording,
    out: str | Path,
    fmt: BagFormat | str = BagFormat.FOLDER,
    *,
    overwrite: bool = False,
    topics: BagTopics = DEFAULT_TOPICS,
    progress: Callable[[int], None] | None = None,
) -> Path:
    """Write any source (folder, bag, simulator) as ``fmt``; returns the path written.

    - ``folder``: a recording folder at ``out`` (rig.yaml inside);
    - ``rosbag1``: ``out`` (``.bag`` is appended when missing) + the rig beside it as ``OUT.bag.rig.yaml``;
    - ``rosbag2`` / ``mcap``: a ROS 2 bag folder at ``out`` with ``rig.yaml`` inside; ``mcap`` with ``out`` ending
      in ``.mcap`` writes that single file + ``OUT.mcap.rig.yaml`` beside it.

    Every bag also carries the rig and the VIS-NIR wavelengths in one ``std_msgs/String`` message on
    ``/groundmap/meta`` (YAML), and ``CameraInfo`` for the cameras the rig describes. Stamps are written on each
    sensor's own clock (the message ``t_ns`` minus the rig's clock offset), as header stamp and log time alike,
    so reading the output back gives the same ``t_ns``. A stereo pair is written with the left stamp on both
    images; unpaired images are not written. A simulated run's ``truth/`` folder is copied into folder and ROS 2
    bag folder outputs (not beside single-file bags). The output appears under its final name only when complete.
    """
    fmt = BagFormat(fmt)
    out = Path(out)
    if fmt is BagFormat.ROSBAG1 and out.suffix != ".bag":
        out = out.with_name(out.name + ".bag")
    single_file = fmt is BagFormat.ROSBAG1 or (fmt is BagFormat.MCAP and out.suffix == ".mcap")
    side = None if fmt is BagFormat.FOLDER else rig_sidecar_path(out) if single_file else out / "rig.yaml"
    for p in (out, side if single_file else None):
        if p is not None and p.exists() and not overwrite:
            raise RecordingError("output already exists (choose another path or pass overwrite)", p)
    if fmt is BagFormat.FOLDER:
        return _write_folder(recording, out, overwrite=overwrite, progress=progress)
    # Written inside a hidden work folder beside the output, then moved: the storage files inside a ROS 2 bag
    # folder are named after the folder, so the bag itself gets its final name from the start.
    work = out.with_name(f".{out.name}.partial-{os.getpid()}")
    _remove(work)
    work.mkdir(parents=True)
    try:
        inner = work / (out.stem if single_file and fmt is BagFormat.MCAP else out.name)
        write_bag(recording, inner, fmt, topics, progress)
        if fmt is BagFormat.MCAP and single_file:
            inner = next(inner.glob("*.mcap"))
        elif not single_file and (truth := _truth_dir(recording)) is not None:
            shutil.copytree(truth, inner / "truth")
        _remove(out)
        inner.replace(out)
    finally:
        _remove(work)
    if recording.rig is not None and side is not None:
        recording.rig.save(side)
    return out


def _remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p)
    elif p.exists():
        p.unlink()


def _truth_dir(recording: Recording) -> Path | None:
    """A simulated run's ``truth/`` folder beside the source's streams (folder or ROS 2 bag folder), if any."""
    p = Path(recording.path) / "truth"
    return p if p.is_dir() else None


def _write_folder(recording: Recording, out: Path, *, overwrite: bool, progress: Callable[[int], None] | None) -> Path:
    wl = recording.visnir_wavelengths_nm()
    with FolderWriter(out, recording.rig, overwrite=overwrite, nominal_rates_hz=nominal_rates(recording)) as w:
        if (truth := _truth_dir(recording)) is not None:
            shutil.copytree(truth, w.truth_dir, dirs_exist_ok=True)
        for n, m in enumerate(recording.messages(), start=1):
            if isinstance(m, StereoPair):
                w.add_stereo(sensor_clock_ns(recording, Sensor.STEREO, m.t_ns), m.left.load(), m.right.load())
            elif isinstance(m, ThermalFrame):
                w.add_thermal(sensor_clock_ns(recording, Sensor.THERMAL, m.t_ns), m.counts.load())
            elif isinstance(m, VisNirLine):
                if wl is None:
                    raise RecordingError("VIS-NIR lines without wavelengths: give a rig with a visnir section", out)
                w.add_visnir(sensor_clock_ns(recording, Sensor.VISNIR, m.t_ns), m.reflectance, wl)
            elif isinstance(m, PoseSample):
                w.add_odometry(sensor_clock_ns(recording, Sensor.ODOMETRY, m.t_ns), m.world_from_vehicle)
            else:
                w.add_imu(sensor_clock_ns(recording, Sensor.IMU, m.t_ns), m.gyro_radps, m.accel_mps2, m.quat_wxyz)
            if progress is not None:
                progress(n)
    return out
