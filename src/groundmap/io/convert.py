"""Conversion: write any source (folder, bag, simulator) as a recording folder or a bag
(:func:`write_recording`, ``groundmap convert``)."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

from groundmap.atomic import RECORDING_MARKERS, StagedOutput, tree_size_bytes
from groundmap.errors import RecordingError
from groundmap.io.bag.topics import DEFAULT_TOPICS, BagTopics, rig_sidecar_path
from groundmap.io.bag.writer import BagFormat, write_bag
from groundmap.io.base import Recording, nominal_rates, sensor_clock_ns
from groundmap.io.folder import FolderWriter
from groundmap.types import GnssFix, ImuSample, PoseSample, Sensor, StereoPair, ThermalFrame, VisNirLine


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
    bag folder outputs (not beside single-file bags). The output appears under its final name only when complete
    (a staged output, groundmap.atomic): an earlier one is refused unless ``overwrite``, which replaces it whole
    (sidecar included); an output inside the input is refused.
    """
    fmt = BagFormat(fmt)
    out, single_file = output_path(out, fmt)
    source = Path(recording.path)
    inputs = [source] if source.exists() else []
    need = estimated_recording_bytes(recording)
    if fmt is BagFormat.FOLDER:
        return _write_folder(recording, out, overwrite=overwrite, progress=progress, inputs=inputs, need_bytes=need)
    side = rig_sidecar_path(out) if single_file else None
    # The storage files inside a ROS 2 bag folder are named after the folder, so the bag is written under its
    # final name inside the staging folder; a single-file bag is written there and renamed into place.
    with StagedOutput(
        out,
        kind="file" if single_file else "folder",
        overwrite=overwrite,
        inputs=inputs,
        markers=RECORDING_MARKERS,
        need_bytes=need,
        sidecars=[side] if side is not None else [],
        what="recording",
        make_folder=False,
    ) as stage:
        if fmt is BagFormat.MCAP and single_file:
            bag_folder = stage.root / out.stem
            write_bag(recording, bag_folder, fmt, topics, progress)
            next(bag_folder.glob("*.mcap")).replace(stage.path)
        else:
            write_bag(recording, stage.path, fmt, topics, progress)
        if not single_file and (truth := _truth_dir(recording)) is not None:
            shutil.copytree(truth, stage.path / "truth")
        if recording.rig is not None:
            recording.rig.save(stage.sidecar(side) if side is not None else stage.path / "rig.yaml")
    return out


def output_path(out: str | Path, fmt: BagFormat | str) -> tuple[Path, bool]:
    """The path ``write_recording(..., out, fmt)`` writes (``.bag`` appended for rosbag1) and whether it is a single
    file (rosbag1, mcap ending in ``.mcap``) rather than a folder."""
    fmt = BagFormat(fmt)
    out = Path(out)
    if fmt is BagFormat.ROSBAG1 and out.suffix != ".bag":
        out = out.with_name(out.name + ".bag")
    return out, fmt is BagFormat.ROSBAG1 or (fmt is BagFormat.MCAP and out.suffix == ".mcap")


def preflight_output(out: str | Path, fmt: BagFormat | str, *, overwrite: bool, need_bytes: int) -> None:
    """The pre-flight of a recording output (groundmap.atomic.StagedOutput.preflight) for a command that does
    heavy work before it writes one (``groundmap simulate``)."""
    path, single_file = output_path(out, fmt)
    side = [rig_sidecar_path(path)] if single_file else []
    StagedOutput(
        path,
        kind="file" if single_file else "folder",
        overwrite=overwrite,
        markers=RECORDING_MARKERS,
        need_bytes=need_bytes,
        sidecars=side,
        what="recording",
    ).preflight()


def estimated_recording_bytes(recording: Recording) -> int:
    """What writing ``recording`` takes on disk, for the free-space pre-flight: 1.5x its size on disk. A bag
    stores raw images where a folder has PNGs (a demo recording without its truth: 54 MB of rosbag1 from 36 MB of
    folder); a folder written from a folder is about its size (docs/reliability.md)."""
    source = Path(recording.path)
    return int(1.5 * tree_size_bytes(source)) if source.exists() else 0


def _truth_dir(recording: Recording) -> Path | None:
    """A simulated run's ``truth/`` folder beside the source's streams (folder or ROS 2 bag folder), if any."""
    p = Path(recording.path) / "truth"
    return p if p.is_dir() else None


def _write_folder(
    recording: Recording,
    out: Path,
    *,
    overwrite: bool,
    progress: Callable[[int], None] | None,
    inputs: list[Path],
    need_bytes: int,
) -> Path:
    wl = recording.visnir_wavelengths_nm()
    with FolderWriter(
        out,
        recording.rig,
        overwrite=overwrite,
        nominal_rates_hz=nominal_rates(recording),
        inputs=inputs,
        need_bytes=need_bytes,
    ) as w:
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
            elif isinstance(m, ImuSample):
                w.add_imu(sensor_clock_ns(recording, Sensor.IMU, m.t_ns), m.gyro_radps, m.accel_mps2, m.quat_wxyz)
            elif isinstance(m, GnssFix):
                w.add_gnss(
                    sensor_clock_ns(recording, Sensor.GNSS, m.t_ns),
                    m.latitude_deg,
                    m.longitude_deg,
                    m.altitude_m,
                    m.covariance_enu_m2,
                    m.fix,
                )
            # wheel samples: the folder writer gains their stream with issue 20
            if progress is not None:
                progress(n)
    return out
