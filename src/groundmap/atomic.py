"""Atomic outputs: single files and whole output folders (docs/reliability.md, "What is atomic").

Files: :func:`atomic_path` writes a temporary name in the same folder, then ``os.replace``: an interrupted write
never leaves a truncated file under the final name.

Folders (and single-file outputs with sidecars): :class:`StagedOutput` is the one transaction every command that
writes an output uses (``run``, ``vibration``, ``stereo``, ``convert``, ``simulate``, ``import-borealtc``). The
output is built inside a hidden staging folder beside it, ``.NAME.groundmap-staging-PID`` (same file system, so the
final step is a rename), after a pre-flight (:meth:`StagedOutput.begin`) that refuses what would fail or destroy
data later: a file in the way, the output inside (or holding) the input, an earlier output without ``overwrite``, a
folder that cannot be written, too little free space. On success the staging folder's content is renamed into place
(an existing output is swapped out whole with ``renameat2(RENAME_EXCHANGE)`` where the kernel has it, and removed);
on any exception, including an interrupt, the staging folder is removed. Staging folders of processes that are no
longer alive (killed with SIGKILL, power loss) are removed by the next output written beside them.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import FrameType
from typing import IO, Any

from groundmap.errors import GroundmapError, OutputError


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed to ``path``, on error removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates 0600; outputs get the permissions a plain open() would give (0666 minus the umask).
    tmp_path.chmod(0o666 & ~_UMASK)
    try:
        yield tmp_path
        tmp_path.replace(path)
    except OSError as err:
        tmp_path.unlink(missing_ok=True)
        if isinstance(err, GroundmapError) or err.filename not in (None, str(tmp_path), tmp_path):
            raise
        raise _named(err, path) from err
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def _named(err: OSError, path: Path) -> OSError:
    """``err`` for the file ``path`` (a write() error names no file; a writer's names the temporary one). Errors
    without an errno (GDAL's "Write failed") on a file system with almost no room left are taken as ENOSPC."""
    code = err.errno
    if code is None:
        with contextlib.suppress(OSError):
            if shutil.disk_usage(path.parent).free < 1_000_000:
                code = errno.ENOSPC
    if code is None:
        return OSError(errno.EIO, f"write failed ({err})", str(path))
    return OSError(code, err.strerror or os.strerror(code), str(path))


@contextlib.contextmanager
def atomic_open(path: Path, mode: str = "w", encoding: str | None = "utf-8") -> Iterator[IO[str]]:
    with atomic_path(path) as tmp, tmp.open(mode, encoding=encoding if "b" not in mode else None) as fh:
        yield fh


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_open(path) as fh:
        fh.write(text)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


# ---------------------------------------------------------------------------------------------- staged outputs
STAGING_TAG = ".groundmap-staging-"
# .NAME.groundmap-staging-PID, or .NAME.groundmap-staging-PID-TAG for a command's scratch folder (simulate -> bag).
_PART_RE = re.compile(r"^\.(.+)\.[^.]+\.part$")
_STAGING_RE = re.compile(r"^\..+\.groundmap-staging-(?P<pid>\d+)(?:-[a-z]+)?$")

# What marks a folder as an earlier groundmap output of each kind: ``overwrite`` replaces only such a folder (or an
# empty one), never a folder of someone else's files (``--out ~ --overwrite`` must not delete a home folder).
RUN_MARKERS = ("run.json", "config.yaml")
RECORDING_MARKERS = ("rig.yaml", "cam0", "imu0", "thermal0", "visnir0", "odom0", "metadata.yaml", "truth")
STEREO_MARKERS = ("stereo_config.yaml", "disparity.tif")
CALIBRATION_MARKERS = ("board.yaml", "rig.yaml")

# Outputs this process renamed into place (a late interrupt must not claim that nothing was written).
COMMITTED: list[Path] = []


def staging_path(out: Path, tag: str = "") -> Path:
    """The hidden staging (or, with ``tag``, scratch) folder of this process for ``out``, beside it."""
    return out.with_name(f".{out.name}{STAGING_TAG}{os.getpid()}" + (f"-{tag}" if tag else ""))


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def clean_stale_staging(folder: Path) -> list[Path]:
    """Remove the staging folders in ``folder`` whose process is no longer alive. Returns what was removed. Only
    names of the staging pattern are touched; a live process's (another user's too) are left alone."""
    removed: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = _STAGING_RE.match(entry.name)
        if m is None:
            continue
        path = Path(entry.path)
        pid = int(m["pid"])
        if not _pid_alive(pid):
            shutil.rmtree(path, ignore_errors=True)
            with contextlib.suppress(OSError):
                path.unlink()  # a staged single file left at the top
            removed.append(path)
    return removed


def tree_size_bytes(path: Path) -> int:
    """Bytes of a file, or of every file under a folder (symlinks not followed)."""
    p = Path(path)
    if p.is_file():
        return p.stat().st_size
    total = 0
    for root, _dirs, files in os.walk(p):
        for f in files:
            with contextlib.suppress(OSError):
                total += (Path(root) / f).lstat().st_size
    return total


def _is_within(inner: Path, outer: Path) -> bool:
    return inner == outer or outer in inner.parents


def _first_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _strerror(err: OSError) -> str:
    return err.strerror or (os.strerror(err.errno) if err.errno else str(err))


def _why_not_writable(folder: Path) -> str:
    with contextlib.suppress(OSError, AttributeError):
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return "read-only file system"
    return "permission denied"


def _mb(n: float) -> str:
    return f"{n / 1e6:.0f} MB" if n >= 1e6 else f"{n / 1e6:.1f} MB"


class StagedOutput:
    """One output (a folder, or a file with optional sidecar files beside it) written as a transaction.

    ``kind``: "folder" or "file". ``inputs``: paths the command reads; the output may not be inside one (or equal
    to it), nor hold one. ``markers``: names (any one suffices) that identify an earlier output of this kind, which
    ``overwrite`` may replace whole. ``need_bytes``: the estimated output size, checked against the free space.
    ``sidecars``: final paths of extra files (a bag's ``OUT.bag.rig.yaml``) committed with the output. ``what``
    names the output in messages ("run", "recording"). ``make_folder=False``: the writer creates :attr:`path`
    itself (a ROS 2 bag writer wants a new folder).

    Write the output at :attr:`path` (a folder for kind "folder", created; a file path for kind "file"), each
    sidecar at :meth:`sidecar`; then :meth:`commit`, or :meth:`abort`. As a context manager: begin on enter,
    commit on a normal exit, abort on an exception (OS errors become one :class:`OutputError` naming the output).
    """

    def __init__(
        self,
        out: str | Path,
        *,
        kind: str = "folder",
        overwrite: bool = False,
        inputs: Iterable[str | Path] = (),
        markers: Iterable[str] = (),
        need_bytes: int = 0,
        sidecars: Iterable[str | Path] = (),
        what: str = "output",
        make_folder: bool = True,
    ) -> None:
        if kind not in ("folder", "file"):
            raise ValueError(f"kind must be 'folder' or 'file', not {kind!r}")
        self.out = Path(out)
        if self.out.name in ("", ".", ".."):  # "." or "..": name the folder, so the staging folder has a name
            self.out = self.out.resolve()
        self.kind = kind
        self.overwrite = overwrite
        self.inputs = [Path(p) for p in inputs]
        self.markers = tuple(markers)
        self.need_bytes = int(need_bytes)
        self.sidecars = [Path(p) for p in sidecars]
        self.what = what
        self.make_folder = make_folder
        self.root = staging_path(self.out)
        self.path = self.root / self.out.name
        self._created_parents: list[Path] = []
        self._state = "new"

    # ------------------------------------------------------------------ pre-flight
    def check(self) -> None:
        """The pre-flight without creating anything (see the class docs). Raises :class:`OutputError`."""
        out = self.out
        resolved = out.resolve()
        for anc in (*out.parents, *resolved.parents):
            if anc.exists():
                if not anc.is_dir():
                    raise OutputError(f"{out}: {anc} is a file, not a folder")
                if not os.access(anc, os.W_OK | os.X_OK):
                    raise OutputError(f"{out}: cannot write in {anc} ({_why_not_writable(anc)})")
                break
        for inp in self.inputs:
            if not inp.exists():
                continue
            r_in = inp.resolve()
            if resolved == r_in:
                raise OutputError(f"{out}: is the input {inp}; write the output elsewhere")
            if r_in.is_dir() and _is_within(resolved, r_in):
                raise OutputError(f"{out}: is inside the input {inp}; write the output elsewhere")
            if out.exists() and _is_within(r_in, resolved):
                raise OutputError(f"{out}: holds the input {inp}; write the output elsewhere")
        for target in (out, *self.sidecars):
            self._check_target(target, main=target is out)

    def _check_target(self, target: Path, *, main: bool) -> None:
        if not (target.exists() or target.is_symlink()):
            return
        wants_folder = main and self.kind == "folder"
        if wants_folder and not target.is_dir():
            raise OutputError(f"{target}: is a file, not a folder")
        if not wants_folder and target.is_dir():
            raise OutputError(f"{target}: is a folder, not a file")
        if wants_folder:
            try:
                names = {e.name for e in os.scandir(target)}
            except OSError as err:
                raise OutputError(f"{target}: cannot read the folder ({_strerror(err)})") from err
            if not names:
                return  # an empty folder (made by the user) is taken as it is
            if not self.overwrite:
                raise OutputError(f"{target}: holds an earlier {self.what}; pass --overwrite to replace it")
            if self.markers and not names & set(self.markers):
                raise OutputError(
                    f"{target}: is not empty and holds no earlier groundmap output; not replaced "
                    "(choose a new or empty folder)"
                )
            cwd = Path.cwd().resolve()
            if _is_within(cwd, target.resolve()):
                raise OutputError(f"{target}: holds the current folder; not replaced")
        elif not self.overwrite:
            raise OutputError(f"{target}: already exists; pass --overwrite to replace it")

    def _check_space(self) -> None:
        if self.need_bytes <= 0:
            return
        where = _first_existing(self.out.parent.resolve())
        try:
            free = shutil.disk_usage(where).free
        except OSError:
            return  # no figure: the writes themselves will say it
        if free < self.need_bytes:
            raise OutputError(
                f"{self.out}: needs about {_mb(self.need_bytes)} free (estimated output size), {where} has {_mb(free)}"
            )

    def preflight(self) -> None:
        """:meth:`check` and the free-space check, creating nothing: for a command to run before its heavy work
        when the writer begins the transaction only later."""
        self.check()
        self._check_space()

    def begin(self) -> Path:
        """Pre-flight, remove stale staging folders beside the output, create the staging folder. Returns
        :attr:`path`."""
        if self._state != "new":
            raise RuntimeError("a StagedOutput begins once")
        self.check()
        parent = self.out.parent
        missing = [p for p in (parent, *parent.parents) if not p.exists()]
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self._created_parents = missing
            clean_stale_staging(parent)
            self.root.mkdir()
            if self.kind == "folder" and self.make_folder:
                self.path.mkdir()
        except OSError as err:
            self._remove_staging()
            failed = Path(err.filename) if isinstance(err.filename, str | os.PathLike) else None
            where = parent if failed is None or _is_within(failed, self.root) else failed
            raise OutputError(f"{self.out}: cannot write in {where} ({_strerror(err)})") from err
        try:
            self._check_space()
        except OutputError:
            self.abort()
            raise
        self._state = "open"
        return self.path

    def sidecar(self, final: Path) -> Path:
        """Where to write the staged copy of the sidecar whose final path is ``final``."""
        if Path(final) not in self.sidecars:
            raise ValueError(f"{final} is not a sidecar of {self.out}")
        return self.root / f"sidecar-{self.sidecars.index(Path(final))}"

    # ------------------------------------------------------------------ commit / abort
    def commit(self) -> Path:
        """Move the staged output (and sidecars) into place; the earlier output, if any, is replaced whole.
        SIGINT/SIGTERM are deferred meanwhile. Returns the final path."""
        if self._state != "open":
            raise RuntimeError(f"commit of a staged output that is {self._state}")
        with deferred_interrupts():
            try:
                self._move_into_place()
            except OSError as err:
                self._remove_staging()
                self._state = "aborted"
                raise self.error_for(err) from err
            self._remove_staging()
            self._state = "committed"
            COMMITTED.append(self.out)
        return self.out

    def _move_into_place(self) -> None:
        out = self.out
        if self.kind == "folder" and out.is_dir() and any(out.iterdir()):
            if not self.overwrite:  # appeared since the pre-flight: not ours to replace
                raise OutputError(f"{out}: holds an earlier {self.what}; pass --overwrite to replace it")
            if not _exchange(self.path, out):
                old = self.root / ".replaced"
                out.rename(old)
                try:
                    self.path.rename(out)
                except OSError:
                    old.rename(out)  # the earlier output back where it was, before the staging folder goes
                    raise
        elif self.kind == "folder" and out.is_dir():
            # An empty folder the user made (maybe the current one, or with permissions of its own) is kept: the
            # entries move into it, the markers (run.json) last, so it looks complete only when it is.
            entries = sorted(self.path.iterdir(), key=lambda p: (p.name in self.markers, p.name))
            for entry in entries:
                entry.rename(out / entry.name)
        else:
            # rename(2) replaces a file atomically
            self.path.replace(out)
        for i, side in enumerate(self.sidecars):
            staged = self.root / f"sidecar-{i}"
            if staged.exists():
                staged.replace(side)
            elif side.is_file():
                side.unlink()  # the output is replaced whole: an earlier output's sidecar would describe it wrongly

    def abort(self) -> None:
        """Remove the staging folder (and parent folders the transaction created); the output is untouched."""
        if self._state in ("committed", "aborted"):
            return
        with deferred_interrupts():
            self._remove_staging()
            for p in self._created_parents:  # innermost first; only if still empty
                try:
                    p.rmdir()
                except OSError:
                    break
            self._state = "aborted"

    def _remove_staging(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)

    def error_for(self, err: OSError) -> OutputError:
        """One line naming the output (and the file inside it, as the user will find it) for an OS error."""
        if isinstance(err, OutputError):
            return err
        name = err.filename if isinstance(err.filename, str | os.PathLike) else None
        where = ""
        if name is not None:
            p = Path(name)
            with contextlib.suppress(ValueError):
                rel = p.relative_to(self.path)
                if (m := _PART_RE.match(rel.name)) is not None:  # atomic_path's temporary name -> the file's
                    rel = rel.with_name(m[1])
                where = f" {rel}" if str(rel) != "." else ""
                name = None
            if name is not None and _is_within(p, self.root):
                name = None
        if name is not None:
            return OutputError(f"{name}: {_strerror(err)}")
        return OutputError(f"{self.out}: cannot write{where} ({_strerror(err)})")

    def __enter__(self) -> StagedOutput:
        self.begin()
        return self

    def __exit__(self, exc_type: object, exc: BaseException | None, tb: object) -> None:
        if exc is None:
            self.commit()
            return
        self.abort()
        if isinstance(exc, OSError) and not isinstance(exc, GroundmapError):
            raise self.error_for(exc) from exc


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where not supported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    if rc == 0:
        return True
    e = ctypes.get_errno()
    if e in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(e, os.strerror(e), str(b))


# ---------------------------------------------------------------------------------------------- interrupts
_DEFERRED = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """SIGINT and SIGTERM that arrive inside are acted on (their previous handler, or the default action) only
    when the block is left: the renames of a commit and the removal of a staging folder are not cut in half.
    Outside the main thread (where handlers cannot be changed) the block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []

    def hold(signum: int, frame: FrameType | None) -> None:
        pending.append(signum)

    previous = {s: signal.signal(s, hold) for s in _DEFERRED}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        for signum in dict.fromkeys(pending):
            handler: Any = previous[signal.Signals(signum)]
            if callable(handler):
                handler(signum, None)
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), signum)


def pause_for_test(point: str) -> None:
    """Tests only: with GROUNDMAP_TEST_PAUSE_AT=POINT, say so on stderr and wait (GROUNDMAP_TEST_PAUSE_S, default
    120 s) for a signal here,
    so a test can interrupt a run at a known point (tests/test_outputs_transaction.py; docs/reliability.md)."""
    if os.environ.get("GROUNDMAP_TEST_PAUSE_AT") != point:
        return
    print(f"groundmap: test pause at {point}", file=sys.stderr, flush=True)
    deadline = time.monotonic() + float(os.environ.get("GROUNDMAP_TEST_PAUSE_S", "120"))
    while time.monotonic() < deadline:
        time.sleep(0.05)


def paused_midway(messages: Iterable[Any], total: int) -> Iterator[Any]:
    """``messages`` unchanged; with GROUNDMAP_TEST_PAUSE_AT=loop, :func:`pause_for_test` after half of ``total``."""
    for i, m in enumerate(messages):
        if i == total // 2:
            pause_for_test("loop")
        yield m


def pause_requested() -> bool:
    return bool(os.environ.get("GROUNDMAP_TEST_PAUSE_AT"))
