"""The architecture is enforced: the import contracts hold, and they fail on the changes they exist to stop.

The contracts live in pyproject.toml ([tool.importlinter]) and run in ``tox -e lint``;
these tests check that they are kept by the package as it is, and that a deliberate
upward import and a function-level cycle, made in a copy of the package, break them
(a misspelt container or layer would otherwise let everything pass).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]

pytest.importorskip("importlinter")


def _lint(tree: Path) -> subprocess.CompletedProcess[str]:
    """lint-imports on the package in ``tree`` (its own copy first on the path)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    code = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports(no_cache=True, no_logo=True))"
    return subprocess.run(
        [sys.executable, "-c", code], cwd=tree, env=env, capture_output=True, text=True, timeout=120, check=False
    )


def _copy(tmp_path: Path) -> Path:
    tree = tmp_path / "tree"
    shutil.copytree(ROOT / "heapflow", tree / "heapflow", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tree / "pyproject.toml")
    return tree


def test_the_package_keeps_every_contract(tmp_path: Path) -> None:
    done = _lint(_copy(tmp_path))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "9 kept, 0 broken" in done.stdout


def test_an_upward_import_breaks_the_layers(tmp_path: Path) -> None:
    tree = _copy(tmp_path)
    grid = tree / "heapflow" / "model" / "grid.py"
    text = grid.read_text()
    anchor = "from dataclasses import dataclass\n"
    assert anchor in text
    grid.write_text(text.replace(anchor, anchor + "\nfrom ..io import write_netcdf  # upward: model -> io\n", 1))
    done = _lint(tree)
    assert done.returncode == 1
    assert "heapflow.model is not allowed to import heapflow.io" in done.stdout
    assert "heapflow.model.grid -> heapflow.io" in done.stdout


def test_a_function_level_cycle_breaks_the_contract(tmp_path: Path) -> None:
    tree = _copy(tmp_path)
    netcdf = tree / "heapflow" / "io" / "netcdf.py"
    netcdf.write_text(
        netcdf.read_text() + "\n\ndef _late() -> None:\n    from .sink import SnapshotFile  # sink imports netcdf\n\n"
        "    del SnapshotFile\n"
    )
    done = _lint(tree)
    assert done.returncode == 1
    assert "No cycles are allowed in heapflow.io" in done.stdout


def test_a_heavy_library_outside_its_layer_breaks_the_contract(tmp_path: Path) -> None:
    tree = _copy(tmp_path)
    fitting = tree / "heapflow" / "analysis" / "fitting.py"
    text = fitting.read_text()
    anchor = "import numpy as np\n"
    assert anchor in text
    fitting.write_text(text.replace(anchor, anchor + "import matplotlib  # only plotting may\n", 1))
    done = _lint(tree)
    assert done.returncode == 1
    assert "heapflow.analysis.fitting is not allowed to import matplotlib" in done.stdout


def test_importing_heapflow_loads_neither_matplotlib_nor_dask() -> None:
    code = "import sys, heapflow; print(' '.join(m for m in ('matplotlib', 'distributed') if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip() == ""


def test_a_figure_leaves_the_callers_matplotlib_backend_alone(tmp_path: Path) -> None:
    matplotlib = pytest.importorskip("matplotlib")
    import heapflow
    from heapflow.analysis.plotting import plot_file

    path = heapflow.write_netcdf(heapflow.steady_profile(heapflow.load_scene("lead-beads")), tmp_path / "s.nc")
    before = matplotlib.get_backend()
    matplotlib.use("svg")
    try:
        out = plot_file(path, tmp_path / "s.png")
        assert matplotlib.get_backend() == "svg"
    finally:
        matplotlib.use(before)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
