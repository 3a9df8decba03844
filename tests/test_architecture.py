"""The layers of docs/architecture.md hold: lint-imports keeps the contracts of pyproject.toml, and no library
module outside the CLI imports inside a function (the CLI alone defers imports, so `groundmap --help` is fast)."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "groundmap"


def test_the_import_layers_hold() -> None:
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.fail("lint-imports is not installed: pip install -e '.[test]'")
    done = subprocess.run(
        [exe, "--config", str(ROOT / "pyproject.toml")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]


def _local_imports(path: Path, root: Path = ROOT) -> list[str]:
    """``file:line module`` of every import inside a function body."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = []
    for fn in ast.walk(tree):
        if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
            for node in ast.walk(fn):
                if isinstance(node, ast.Import):
                    out += [f"{path.relative_to(root)}:{node.lineno} {a.name}" for a in node.names]
                elif isinstance(node, ast.ImportFrom):
                    out.append(f"{path.relative_to(root)}:{node.lineno} {node.module}")
    return out


def test_no_library_module_imports_inside_a_function() -> None:
    found = [
        hit for p in sorted(SRC.rglob("*.py")) if "cli" not in p.relative_to(SRC).parts for hit in _local_imports(p)
    ]
    assert not found, "function-local imports outside groundmap.cli:\n" + "\n".join(found)


def test_the_scan_sees_a_function_local_import(tmp_path: Path) -> None:
    f = tmp_path / "probe.py"
    f.write_text("import sys\n\n\ndef f():\n    import os\n    return os, sys\n", encoding="utf-8")
    assert _local_imports(f, tmp_path) == ["probe.py:5 os"]
