"""``groundmap`` entry point.

Each command lives in its own module ``groundmap.cli.<name>`` exposing ``register(app)``; heavy imports happen
inside the command functions, after parsing, so ``groundmap --help`` stays fast. Library errors
(:class:`GroundmapError`) become one line on stderr and exit code 1; never a traceback.
"""

from __future__ import annotations

import importlib
import os
import sys

# One OpenBLAS thread, set before numpy loads (the user's own setting wins). numpy's matmuls here are tall and
# thin ((N, 3) points @ (3, 3) rotations): OpenBLAS splits them over its threads, whose spinning costs ~15x the
# CPU of one thread on this 2-core laptop (96k points: 29 vs 2 CPU-ms, same bits), while the stages that need
# the cores (stereo, odometry) have threads of their own.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import typer

from groundmap import __version__
from groundmap.errors import GroundmapError

# Command modules, in the order they appear in --help.
COMMANDS: tuple[str, ...] = (
    "demo",
    "run",
    "info",
    "simulate",
    "eval",
    "stereo",
    "calibrate",
    "convert",
    "vibration",
    "import_borealtc",
)

EXIT_DATA_ERROR = 1
EXIT_INTERRUPTED = 130

app = typer.Typer(
    name="groundmap",
    help="Multi-sensor ground maps beyond the visible spectrum: stereo, thermal, VIS-NIR and vibration layers,\n"
    "per-patch ground features and change detection, from a ground vehicle's recording.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version_callback(value: bool) -> None:
    if value:
        from groundmap import native

        core = f"native core ABI {native.abi_version()}" if native.available() else "native core NOT built"
        typer.echo(f"groundmap {__version__} ({core}, Python {sys.version.split()[0]})")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False,
        "--version",
        callback=_version_callback,
        is_eager=True,
        help="Print the version (and whether the native core loads) and exit.",
    ),
) -> None:
    """groundmap command line."""


for _name in COMMANDS:
    importlib.import_module(f"groundmap.cli.{_name}").register(app)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (GroundmapError -> one line and 1; Ctrl-C -> 130)."""
    try:
        # With standalone_mode=False click returns a command's Exit code instead of raising it.
        rc = app(args=argv, standalone_mode=False)
    except GroundmapError as err:
        typer.secho(f"groundmap: error: {err}", fg=typer.colors.RED, err=True)
        return EXIT_DATA_ERROR
    except KeyboardInterrupt:
        typer.secho("groundmap: interrupted", err=True)
        return EXIT_INTERRUPTED
    except typer.Exit as ex:
        return int(ex.exit_code)
    except typer.Abort:
        typer.secho("groundmap: aborted", err=True)
        return EXIT_INTERRUPTED
    except Exception as err:  # click usage errors and the like
        import click

        if isinstance(err, click.ClickException):
            err.show()
            return int(err.exit_code)
        if os.environ.get("GROUNDMAP_DEBUG"):
            raise
        typer.secho(
            f"groundmap: internal error: {type(err).__name__}: {err} "
            "(set GROUNDMAP_DEBUG=1 for the traceback and please report it)",
            fg=typer.colors.RED,
            err=True,
        )
        return 3
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":
    sys.exit(main())
