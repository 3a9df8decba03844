"""Outputs as a transaction (issue 16): the output location's pre-flight, one line and exit 1 for every output
problem, an earlier run replaced whole or not at all, and SIGINT/SIGTERM at known points of a run leaving the
output folder as it was (docs/reliability.md)."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from groundmap import atomic
from groundmap.atomic import STAGING_TAG, StagedOutput, clean_stale_staging
from groundmap.cli.main import main
from groundmap.errors import OutputError
from groundmap.io import writers

NO_FIGURES = ["--set", "run.figures=false"]  # the report costs ~8 s and is not what is tested here


def listing(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (relative path -> content hash): the folder's complete state."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def staging_left(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if STAGING_TAG in p.name or p.name.endswith(".part"))


def run_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    capsys.readouterr()
    code = main(list(args))
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def earlier_run(sim_recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete run of the shared 2 s demo-profile recording (no figures): the 'earlier state' tests copy."""
    out = tmp_path_factory.mktemp("earlier") / "run"
    assert main(["run", str(sim_recording), "--out", str(out), "-q", *NO_FIGURES]) == 0
    return out


# ------------------------------------------------------------------------------------------ output location
def test_out_that_is_a_file_is_refused_before_any_work(
    sim_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "afile"
    f.write_text("x")
    code, err = run_cli(capsys, "run", str(sim_recording), "--out", str(f), "-q")
    assert code == 1
    assert err == f"groundmap: error: {f}: is a file, not a folder\n"
    assert f.read_text() == "x" and staging_left(tmp_path) == []


def test_out_under_a_file_is_refused(sim_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "afile"
    f.write_text("x")
    out = f / "sub" / "run"
    code, err = run_cli(capsys, "run", str(sim_recording), "--out", str(out), "-q")
    assert (code, err) == (1, f"groundmap: error: {out}: {f} is a file, not a folder\n")


def test_out_in_a_folder_that_cannot_be_written_is_refused(
    sim_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() == 0:
        # root writes anywhere a mode allows nothing: the check asks os.access, so make it say no for this folder
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, **kw: Path(p) != ro and real_access(p, mode, **kw))
    else:
        ro.chmod(0o555)
    try:
        out = ro / "run"
        code, err = run_cli(capsys, "run", str(sim_recording), "--out", str(out), "-q")
    finally:
        ro.chmod(0o755)
    assert (code, err) == (1, f"groundmap: error: {out}: cannot write in {ro} (permission denied)\n")
    assert list(ro.iterdir()) == []


def test_a_folder_that_refuses_the_staging_folder_gives_one_line(
    sim_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """What os.access cannot foresee (an ACL, a quota, a network file system): mkdir's own error, named."""
    real_mkdir = Path.mkdir

    def mkdir(self: Path, *args: Any, **kwargs: Any) -> None:
        if STAGING_TAG in self.name:
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    out = tmp_path / "run"
    code, err = run_cli(capsys, "run", str(sim_recording), "--out", str(out), "-q")
    assert (code, err) == (1, f"groundmap: error: {out}: cannot write in {tmp_path} (Permission denied)\n")
    assert list(tmp_path.iterdir()) == []


def test_too_little_free_space_is_refused_before_any_work(
    sim_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=5_000_000))
    out = tmp_path / "run"
    code, err = run_cli(capsys, "run", str(sim_recording), "--out", str(out), "-q")
    # the estimate: 16 MB + 4 MB per recorded second (runner.estimated_run_output_bytes); the recording spans ~2 s
    assert code == 1
    assert err.startswith(f"groundmap: error: {out}: needs about 2") and err.endswith(
        f" MB free (estimated output size), {tmp_path} has 5 MB\n"
    )
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_during_a_layer_write_gives_one_line_and_leaves_nothing(
    sim_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """ENOSPC half-way through a GeoTIFF (write() names no file): the line names the output and the layer."""
    written: list[Path] = []
    real_open = writers.rasterio.open

    def full_disk(path: Any, mode: str = "r", **kwargs: Any) -> Any:
        if mode != "w":
            return real_open(path, mode, **kwargs)
        Path(path).write_bytes(b"II*\0 half a tiff")
        written.append(Path(path))
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(writers.rasterio, "open", full_disk)
    out = tmp_path / "run"
    code, err = run_cli(capsys, "run", str(sim_recording), "--out", str(out), "-q", *NO_FIGURES)
    layer = written[0].name.split(".")[1]  # atomic_path's temporary name: .NAME.tif.RANDOM.part
    assert code == 1
    assert err == f"groundmap: error: {out}: cannot write layers/{layer}.tif (No space left on device)\n"
    assert list(tmp_path.iterdir()) == []  # no output, no staging folder, no .part file


@pytest.mark.parametrize("where", ["equal", "inside"])
def test_out_inside_the_input_recording_is_refused(
    where: str, sim_recording: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = listing(sim_recording)
    out = sim_recording if where == "equal" else sim_recording / "runs" / "r1"
    code, err = run_cli(capsys, "run", str(sim_recording), "--out", str(out), "-q", "--overwrite")
    problem = f"is the input {sim_recording}" if where == "equal" else f"is inside the input {sim_recording}"
    assert (code, err) == (1, f"groundmap: error: {out}: {problem}; write the output elsewhere\n")
    assert listing(sim_recording) == before


def test_convert_into_its_own_input_is_refused(sim_recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = sim_recording / "copy"
    code, err = run_cli(capsys, "convert", str(sim_recording), str(out))
    expected = f"groundmap: error: {out}: is inside the input {sim_recording}; write the output elsewhere\n"
    assert (code, err) == (1, expected)
    assert not out.exists()


def test_an_earlier_run_is_refused_without_overwrite_and_replaced_whole_with_it(
    earlier_run: Path, sim_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = shutil.copytree(earlier_run, tmp_path / "run")
    # files an earlier run with other settings wrote, which this run does not write
    (out / "figures").mkdir()
    (out / "figures" / "layer-thermal.png").write_bytes(b"old figure")
    (out / "layers" / "old_layer.tif").write_bytes(b"old layer")
    before = listing(out)
    code, err = run_cli(capsys, "run", str(sim_recording), "--out", str(out), "-q", *NO_FIGURES)
    assert (code, err) == (1, f"groundmap: error: {out}: holds an earlier run; pass --overwrite to replace it\n")
    assert listing(out) == before
    code, err = run_cli(capsys, "run", str(sim_recording), "--out", str(out), "-q", "--overwrite", *NO_FIGURES)
    assert code == 0
    after = listing(out)
    assert set(after) == set(listing(earlier_run))  # nothing of the earlier folder is kept
    assert json.loads((out / "run.json").read_text())["complete"] is True
    assert staging_left(tmp_path) == []


def test_overwrite_never_replaces_a_folder_that_holds_no_groundmap_output(
    sim_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "photos"
    out.mkdir()
    (out / "holiday.jpg").write_bytes(b"not ours")
    code, err = run_cli(capsys, "run", str(sim_recording), "--out", str(out), "-q", "--overwrite")
    assert (code, err) == (
        1,
        f"groundmap: error: {out}: is not empty and holds no earlier groundmap output; not replaced "
        "(choose a new or empty folder)\n",
    )
    assert (out / "holiday.jpg").read_bytes() == b"not ours"


def test_convert_over_an_earlier_bag_needs_overwrite_and_replaces_its_sidecar(
    sim_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "r.bag"
    bag.write_bytes(b"an earlier bag")
    code, err = run_cli(capsys, "convert", str(sim_recording), str(bag), "-f", "rosbag1")
    assert (code, err) == (1, f"groundmap: error: {bag}: already exists; pass --overwrite to replace it\n")
    assert bag.read_bytes() == b"an earlier bag"
    code, _ = run_cli(capsys, "convert", str(sim_recording), str(bag), "-f", "rosbag1", "--overwrite")
    assert code == 0 and bag.read_bytes()[:13] == b"#ROSBAG V2.0\n"
    assert (tmp_path / "r.bag.rig.yaml").is_file() and staging_left(tmp_path) == []


# ------------------------------------------------------------------------------------------ staging helper
def test_stale_staging_folders_of_dead_processes_are_removed_on_the_next_start(tmp_path: Path) -> None:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()  # its pid is now free: a process that died mid-write
    stale = tmp_path / f".run{STAGING_TAG}{child.pid}"
    (stale / "run" / "layers").mkdir(parents=True)
    (stale / "run" / "layers" / "rgb.tif").write_bytes(b"half")
    alive = tmp_path / f".other{STAGING_TAG}1"  # pid 1 is alive: another process's transaction in progress
    alive.mkdir()
    user = tmp_path / ".run.partial-backup"  # not ours: never touched
    user.mkdir()
    with StagedOutput(tmp_path / "new") as stage:
        (stage.path / "a.txt").write_text("a")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([alive.name, user.name, "new"])
    assert clean_stale_staging(tmp_path) == []


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "two-renames"])
def test_commit_swaps_an_earlier_output_whole_and_abort_leaves_it(
    exchange: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not exchange:  # a kernel or file system without RENAME_EXCHANGE
        monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    out = tmp_path / "o"
    out.mkdir()
    (out / "run.json").write_text("old")
    (out / "only_old.txt").write_text("old")
    with pytest.raises(RuntimeError), StagedOutput(out, overwrite=True, markers=("run.json",)) as stage:
        (stage.path / "run.json").write_text("new")
        raise RuntimeError("the run failed")
    assert listing(out) == {
        "only_old.txt": hashlib.sha256(b"old").hexdigest(),
        "run.json": hashlib.sha256(b"old").hexdigest(),
    }
    with StagedOutput(out, overwrite=True, markers=("run.json",)) as stage:
        (stage.path / "run.json").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["run.json"] and (out / "run.json").read_text() == "new"
    assert staging_left(tmp_path) == []


def test_an_empty_folder_the_user_made_is_kept_and_filled(tmp_path: Path) -> None:
    """``--out .`` in a new empty folder: the folder itself (the shell's current one) stays, the files move in."""
    out = tmp_path / "o"
    out.mkdir()
    inode = out.stat().st_ino
    with StagedOutput(out, markers=("run.json",)) as stage:
        (stage.path / "layers").mkdir()
        (stage.path / "layers" / "a.tif").write_text("a")
        (stage.path / "run.json").write_text("{}")
    assert out.stat().st_ino == inode
    assert set(listing(out)) == {"layers/a.tif", "run.json"} and staging_left(tmp_path) == []


def test_an_os_error_inside_a_staged_output_names_the_output(tmp_path: Path) -> None:
    out = tmp_path / "o"
    with pytest.raises(OutputError) as info, StagedOutput(out) as stage:
        raise OSError(errno.EROFS, "Read-only file system", str(stage.path / "layers" / "rgb.tif"))
    assert str(info.value) == f"{out}: cannot write layers/rgb.tif (Read-only file system)"
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------ interrupts
def _interrupted_run(recording: Path, out: Path, point: str, sig: signal.Signals, *extra: str) -> tuple[int, str]:
    """``groundmap run`` paused at ``point`` (GROUNDMAP_TEST_PAUSE_AT), checked there through its staging folder,
    then sent ``sig``. Returns (exit code, stderr)."""
    env = {**os.environ, "GROUNDMAP_TEST_PAUSE_AT": point}
    cmd = [sys.executable, "-m", "groundmap.cli.main", "run", str(recording), "--out", str(out), "-q", *extra]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    try:
        line = proc.stderr.readline()
        assert line == f"groundmap: test pause at {point}\n", line + proc.stderr.read()
        # The run is at the point: its work is in the staging folder beside OUT, not in OUT.
        staged = out.parent / f".{out.name}{STAGING_TAG}{proc.pid}" / out.name
        files = {str(p.relative_to(staged)) for p in staged.rglob("*") if p.is_file()}
        assert "config.yaml" in files
        if point == "layers":
            assert any(f.startswith("layers/") and f.endswith(".tif") for f in files), files
            assert "run.json" not in files
        if point == "written":
            assert {"run.json", "cloud.ply", "trajectory.tum"} <= files
        proc.send_signal(sig)
        err = proc.stderr.read()
        return proc.wait(timeout=60), err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# The points (runner.py, GROUNDMAP_TEST_PAUSE_AT): start = config.yaml written, no message fed yet; loop = half of
# the messages fed; layers = after the first layer's GeoTIFF; written = every output and run.json, before the rename.
# Both signals during the layers' writing, alternating elsewhere: each case is a run of its own (seconds).
CASES = [
    ("start", signal.SIGTERM),
    ("loop", signal.SIGINT),
    ("layers", signal.SIGINT),
    ("layers", signal.SIGTERM),
    ("written", signal.SIGINT),
]


@pytest.mark.parametrize(("point", "sig"), CASES, ids=[f"{p}-{s.name}" for p, s in CASES])
def test_an_interrupt_leaves_the_earlier_run_as_it_was(
    point: str, sig: signal.Signals, earlier_run: Path, sim_recording: Path, tmp_path: Path
) -> None:
    out = shutil.copytree(earlier_run, tmp_path / "run")
    before = listing(out)
    code, err = _interrupted_run(sim_recording, out, point, sig, "--overwrite", *NO_FIGURES)
    assert code == 128 + sig
    assert err == "groundmap: interrupted, nothing written\n"
    assert listing(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no staging folder, nothing else


@pytest.mark.parametrize(
    ("point", "sig"), [("loop", signal.SIGTERM), ("layers", signal.SIGINT)], ids=["loop-SIGTERM", "layers-SIGINT"]
)
def test_an_interrupted_first_run_leaves_nothing(
    point: str, sig: signal.Signals, sim_recording: Path, tmp_path: Path
) -> None:
    out = tmp_path / "new" / "run"  # its parent is created by the run, and removed with it
    code, err = _interrupted_run(sim_recording, out, point, sig, *NO_FIGURES)
    assert (code, err) == (128 + sig, "groundmap: interrupted, nothing written\n")
    assert list(tmp_path.iterdir()) == []


def test_simulate_interrupted_while_writing_leaves_nothing(tmp_path: Path) -> None:
    """No pause hook: SIGTERM once the staging folder holds the first images (polled)."""
    out = tmp_path / "rec"
    cmd = [sys.executable, "-m", "groundmap.cli.main", "simulate", str(out), "--duration-s", "3", "-q"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        staged = tmp_path / f".rec{STAGING_TAG}{proc.pid}" / "rec" / "cam0" / "data"
        deadline = time.monotonic() + 60
        while not (staged.is_dir() and len(list(staged.glob("*.png"))) >= 3):
            assert proc.poll() is None and time.monotonic() < deadline, "simulate ended before writing images"
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        assert proc.stderr is not None
        err = proc.stderr.read()
        assert (proc.wait(timeout=60), err) == (143, "groundmap: interrupted, nothing written\n")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert list(tmp_path.iterdir()) == []
