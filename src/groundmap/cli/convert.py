"""``groundmap convert IN OUT --format folder|rosbag1|rosbag2|mcap``: between recording folders and bags.

The ``--format`` option is shared: other commands that write recordings (``groundmap simulate``) take it with
:func:`format_option` and write with :func:`groundmap.io.convert.write_recording`.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Any

import typer


class OutputFormat(StrEnum):
    """The ``--format`` choices; the same values as :class:`groundmap.io.bag.BagFormat` (a test checks it).

    Kept here so that parsing the command line does not import the I/O stack.
    """

    FOLDER = "folder"
    ROSBAG1 = "rosbag1"
    ROSBAG2 = "rosbag2"
    MCAP = "mcap"


FORMAT_HELP = (
    "Output format: folder (recording folder, rig.yaml inside), rosbag1 (OUT.bag + OUT.bag.rig.yaml), "
    "rosbag2 (ROS 2 bag folder, sqlite3 storage, rig.yaml inside), mcap (ROS 2 bag folder with MCAP "
    "storage; a single file + OUT.mcap.rig.yaml when OUT ends in .mcap). See docs/bags.md."
)


def format_option(default: OutputFormat = OutputFormat.FOLDER) -> Any:
    """The ``--format/-f`` option, for every command that writes a recording."""
    return typer.Option(default, "--format", "-f", help=FORMAT_HELP, case_sensitive=False)


def register(app: typer.Typer) -> None:
    app.command(
        "convert",
        help=(
            "Convert a recording between the folder format and ROS 1, ROS 2 and MCAP bags (both directions), "
            "without a ROS installation. Stamps and pixels are kept exactly; the rig travels with the data "
            "(inside the output folder, or as FILE.rig.yaml beside a bag file, and inside every bag on "
            "/groundmap/meta).\n\nExamples:\n\n"
            "  groundmap convert runs/field1 runs/field1.bag --format rosbag1\n\n"
            "  groundmap convert runs/field1 runs/field1_ros2 --format rosbag2\n\n"
            "  groundmap convert runs/field1 runs/field1.mcap --format mcap\n\n"
            "  groundmap convert drive.bag runs/drive --format folder --rig calib/rig.yaml "
            "--topic left=/zed/left/image_raw --topic right=/zed/right/image_raw\n\n"
            "  groundmap convert drive.bag runs/drive --stamps receive   (drivers that leave header stamps at 0)"
        ),
    )(convert)


def convert(
    source: Path = typer.Argument(..., help="Input: recording folder, .bag, ROS 2 bag folder, .db3 or .mcap."),
    out: Path = typer.Argument(..., help="Output path (see --format)."),
    fmt: OutputFormat = format_option(),
    rig: Path | None = typer.Option(
        None,
        "--rig",
        help="Rig YAML for the input (default: the one that travels "
        "with it; for a bag without one, stereo is seeded from CameraInfo).",
    ),
    topic: list[str] = typer.Option(
        [],
        "--topic",
        "-t",
        help="Bag input: map a topic, ROLE=TOPIC; roles left, "
        "right, thermal, visnir, imu, odometry, gnss, left_info, right_info, "
        "thermal_info. Unmapped roles are guessed from topic types and names.",
    ),
    stamps: str = typer.Option(
        "header", "--stamps", help="Bag input: 'header' (header.stamp) or 'receive' (the recorder's log time)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT if it exists."),
    lenient: bool = typer.Option(
        False, "--lenient", help="Convert even when stamps are out of order or duplicated (they are reported)."
    ),
) -> None:
    from groundmap.errors import ConfigError
    from groundmap.io import guess_source, open_recording
    from groundmap.io.bag import BagFormat, BagTopics, StampSource
    from groundmap.io.convert import write_recording
    from groundmap.rig import Rig

    options: dict[str, Any] = {}
    if guess_source(source) == "bag":
        try:
            options = {"topics": BagTopics.parse(topic), "stamps": StampSource(stamps)}
        except ValueError as err:
            raise ConfigError(f"--stamps {stamps!r}: expected 'header' or 'receive'") from err
    elif topic or stamps != "header":
        raise ConfigError(f"{source}: --topic and --stamps apply to bag inputs only")
    rec = open_recording(source, Rig.load(rig) if rig is not None else None, strict=not lenient, **options)
    for issue in rec.issues[:20]:
        typer.secho(f"warning: {issue}", fg=typer.colors.YELLOW, err=True)
    count = [0]

    def progress(n: int) -> None:
        count[0] = n

    written = write_recording(rec, out, BagFormat(fmt.value), overwrite=overwrite, progress=progress)
    rig_note = "" if rec.rig is not None else " (no rig: give one with --rig to carry the calibration)"
    typer.echo(f"wrote {written} ({fmt.value}, {count[0]} messages){rig_note}")
