"""The point map's spilled tiles (map.spill_tiles): tiles the clouds have left go to disk and come back when
touched, and every result is byte for byte the one of the map kept in RAM."""

from __future__ import annotations

import errno
import gc
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from groundmap import native
from groundmap.atomic import STAGING_TAG
from groundmap.cli.main import main
from groundmap.errors import ConfigError, InputError
from groundmap.mapping.config import MapConfig
from groundmap.mapping.pointmap import PointMap, PointMapResult

pytestmark = pytest.mark.skipif(not native.available(), reason="spilling is a native-core feature")


def _clouds(n_clouds: int = 60, seed: int = 0) -> list[tuple[np.ndarray, dict[str, np.ndarray]]]:
    """Clouds of ~1.5 m footprint along two laps of a 3 m circle (the second lap meets the first's tiles again,
    spilled by then), with rgb, a temperature that is NaN on a third of the points, and from cloud 20 on a new
    attribute (the spilled tiles get its NaN column when read back)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_clouds):
        a = 2 * np.pi * 2 * i / n_clouds
        centre = np.array([3 * np.cos(a), 3 * np.sin(a), 0.0])
        n = 3000
        p = centre + np.column_stack(
            [rng.uniform(-0.75, 0.75, n), rng.uniform(-0.75, 0.75, n), rng.normal(0, 0.02, n) + 0.001 * i]
        )
        temp = rng.normal(20, 1, n).astype(np.float32)
        temp[rng.random(n) < 0.33] = np.nan
        attrs = {"rgb": rng.random((n, 3)).astype(np.float32), "temperature_degc": temp}
        if i >= 20:
            attrs["ndvi"] = rng.random(n).astype(np.float32)
        out.append((p, attrs))
    return out


def _fill(pm: PointMap, clouds: list[tuple[np.ndarray, dict[str, np.ndarray]]]) -> PointMap:
    for p, attrs in clouds:
        pm.add(p, attrs)
    return pm


def _same(a: PointMapResult, b: PointMapResult) -> None:
    assert a.points_world.tobytes() == b.points_world.tobytes()
    assert sorted(a.attributes) == sorted(b.attributes)
    for name in a.attributes:
        assert a.attributes[name].shape == b.attributes[name].shape, name
        assert a.attributes[name].tobytes() == b.attributes[name].tobytes(), name  # NaN where NaN


@pytest.mark.parametrize("z_tolerance_m", [0.0, 0.02])
@pytest.mark.parametrize("after", [1, 3])
def test_a_spilled_map_is_byte_identical_to_the_map_in_ram(tmp_path: Path, after: int, z_tolerance_m: float) -> None:
    clouds = _clouds()
    ram = _fill(PointMap(0.02, z_tolerance_m=z_tolerance_m, method="native"), clouds)
    spill = _fill(
        PointMap(0.02, z_tolerance_m=z_tolerance_m, method="native", spill_after_adds=after, spill_dir=tmp_path / "s"),
        clouds,
    )
    stats = spill.spill_stats()
    # tiles went to disk and came back (the second lap), some are on disk now
    assert stats["spills"] > 10 and stats["reloads"] > 5 and stats["tiles_spilled"] > 0, stats
    assert stats["points_spilled"] > 0 and stats["bytes_written"] > 0 and stats["bytes_read"] > 0
    assert len(list((tmp_path / "s").iterdir())) > 0
    assert len(spill) == len(ram)
    _same(spill.result(), ram.result())  # read from the files, left there
    assert spill.spill_stats()["tiles_spilled"] == stats["tiles_spilled"]
    _same(spill.take(), ram.take())  # read back tile by tile, the files removed as read
    assert list((tmp_path / "s").iterdir()) == []
    spill.close()
    assert not (tmp_path / "s").exists()


def test_the_numpy_reference_matches_the_spilled_native_map(tmp_path: Path) -> None:
    clouds = _clouds(30, seed=1)
    ref = _fill(PointMap(0.02, method="numpy"), clouds).result()
    got = _fill(PointMap(0.02, method="native", spill_after_adds=1, spill_dir=tmp_path / "s"), clouds).take()
    assert got.points_world.shape == ref.points_world.shape
    np.testing.assert_allclose(got.points_world, ref.points_world, rtol=0, atol=1e-12)
    for name in ref.attributes:
        np.testing.assert_allclose(got.attributes[name], ref.attributes[name], rtol=1e-6, equal_nan=True)


def test_without_spilling_nothing_is_written_and_a_temporary_folder_is_removed_when_collected() -> None:
    clouds = _clouds(12)
    assert PointMap(0.02, method="native").spill_dir is None
    pm = _fill(PointMap(0.02, method="native", spill_after_adds=1), clouds)
    folder = pm.spill_dir
    assert folder is not None and folder.is_dir() and any(folder.iterdir())
    del pm
    gc.collect()
    assert not folder.exists()


def test_close_removes_a_folder_it_made_and_leaves_the_files_of_no_tile(tmp_path: Path) -> None:
    given = tmp_path / "given"
    given.mkdir()
    pm = _fill(PointMap(0.02, method="native", spill_after_adds=1, spill_dir=given), _clouds(12))
    assert any(given.iterdir())
    pm.close()  # a failed run: the spilled tiles go (the folder was the caller's: it stays, empty)
    assert given.is_dir() and list(given.iterdir()) == []
    assert len(pm) == 0


def test_a_spill_file_error_is_an_os_error_naming_the_file(tmp_path: Path) -> None:
    folder = tmp_path / "s"
    pm = PointMap(0.02, method="native", spill_after_adds=1, spill_dir=folder)
    clouds = _clouds(12)
    _fill(pm, clouds[:6])
    shutil.rmtree(folder)  # the spill folder gone under the run (a cleaner, a full or lost disk)
    with pytest.raises(OSError) as got:
        _fill(pm, clouds[6:])
        pm.take()
    assert got.value.errno == errno.ENOENT
    assert str(got.value.filename).startswith(str(folder / "tile_"))


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_a_full_disk_while_spilling_is_enospc(tmp_path: Path) -> None:
    folder = tmp_path / "s"
    folder.mkdir()
    pm = PointMap(0.02, method="native", spill_after_adds=1, spill_dir=folder)
    clouds = _clouds(12)
    for tx in range(-5, 6):  # every tile's file is a full disk
        for ty in range(-5, 6):
            (folder / f"tile_{tx}_{ty}.bin").symlink_to("/dev/full")
    with pytest.raises(OSError) as got:
        _fill(pm, clouds[1:])
    assert got.value.errno == errno.ENOSPC


def test_bad_spill_settings_are_refused() -> None:
    with pytest.raises(InputError, match="spill_after_adds must be an integer >= 0"):
        PointMap(0.02, spill_after_adds=-1)
    with pytest.raises(ConfigError, match="spill_after_frames must be an integer >= 1"):
        MapConfig(spill_after_frames=0)


# ------------------------------------------------------------------------------------ in a run (the transaction)
NO_FIGURES = ["--set", "run.figures=false"]
SPILL_EVERY_FRAME = ["--set", "map.spill_after_frames=1"]  # a 2 s run spills: tiles left for one frame go


def test_a_run_spilling_every_frame_writes_the_same_outputs(sim_recording: Path, tmp_path: Path) -> None:
    outs = {}
    for name, extra in (("ram", ["--set", "map.spill_tiles=false"]), ("spill", SPILL_EVERY_FRAME)):
        outs[name] = tmp_path / name
        assert main(["run", str(sim_recording), "--out", str(outs[name]), "-q", *NO_FIGURES, *extra]) == 0
    for f in ["cloud.ply", *(f"layers/{p.name}" for p in (outs["ram"] / "layers").glob("*.tif"))]:
        assert (outs["spill"] / f).read_bytes() == (outs["ram"] / f).read_bytes(), f
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ram", "spill"]  # no staging folder, no spill folder


def test_a_full_disk_while_spilling_in_a_run_gives_one_line_and_leaves_nothing(
    sim_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    real_add = PointMap.add

    def add_to_a_full_disk(self: PointMap, *args: object, **kwargs: object) -> object:
        assert self.spill_dir is not None and self.spill_dir.parent.name.startswith(".run.groundmap-staging-")
        if not any(self.spill_dir.iterdir()):  # every tile's file is a full disk
            for tx in range(-10, 11):
                for ty in range(-10, 11):
                    (self.spill_dir / f"tile_{tx}_{ty}.bin").symlink_to("/dev/full")
        return real_add(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(PointMap, "add", add_to_a_full_disk)
    out = tmp_path / "run"
    code = main(["run", str(sim_recording), "--out", str(out), "-q", *NO_FIGURES, *SPILL_EVERY_FRAME])
    err = capsys.readouterr().err
    assert (code, err) == (1, f"groundmap: error: {out}: cannot write (No space left on device)\n")
    assert list(tmp_path.iterdir()) == []


def test_an_interrupted_run_leaves_no_spilled_tile(sim_recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    env = {**os.environ, "GROUNDMAP_TEST_PAUSE_AT": "loop"}
    cmd = [sys.executable, "-m", "groundmap.cli.main", "run", str(sim_recording), "--out", str(out), "-q"]
    proc = subprocess.Popen(
        [*cmd, *NO_FIGURES, *SPILL_EVERY_FRAME], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    assert proc.stderr is not None
    try:
        line = proc.stderr.readline()
        assert line == "groundmap: test pause at loop\n", line + proc.stderr.read()
        tiles = tmp_path / f".run{STAGING_TAG}{proc.pid}" / "map-tiles"
        assert any(tiles.glob("tile_*.bin")), "half the run fed: tiles are spilled"
        proc.send_signal(signal.SIGINT)
        assert (proc.wait(timeout=60), proc.stderr.read()) == (130, "groundmap: interrupted, nothing written\n")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert list(tmp_path.iterdir()) == []
