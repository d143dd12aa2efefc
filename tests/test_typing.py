"""The scene's sections are typed: mypy refuses a misspelt scene attribute.

mypy runs in-process on a small snippet against the scene layer only (the top package
``heapflow`` itself is skipped, so the check takes about 2 s rather than the half
minute of the whole package).
"""

from __future__ import annotations

from pathlib import Path

import pytest

mypy_api = pytest.importorskip("mypy.api")

ROOT = Path(__file__).resolve().parents[1]


def _mypy(tmp_path: Path, code: str) -> tuple[str, int]:
    config = tmp_path / "mypy.ini"
    config.write_text(
        "[mypy]\n"
        "python_version = 3.11\n"
        f"mypy_path = {ROOT}\n"
        "[mypy-heapflow]\n"  # the package's __init__ imports every layer; the snippet needs the scene only
        "follow_imports = skip\n"
        "[mypy-heapflow.scene.*]\n"
        "follow_imports = normal\n"
    )
    snippet = tmp_path / "snippet.py"
    snippet.write_text(code)
    stdout, stderr, status = mypy_api.run(
        ["--config-file", str(config), "--cache-dir", str(tmp_path / "cache"), "--no-error-summary", str(snippet)]
    )
    return stdout + stderr, status


SNIPPET = """\
from heapflow.scene import Scene, load_scene


def restitution(scene: Scene) -> float:
    return scene.material.{attribute}


def pour(scene: Scene) -> str:
    return scene.source.position


r: float = load_scene("lead-beads").numerics.rtol
"""


def test_mypy_flags_a_misspelt_scene_attribute(tmp_path: Path) -> None:
    out, status = _mypy(tmp_path, SNIPPET.format(attribute="restituion"))
    assert status == 1, out
    assert 'snippet.py:5: error: "Material" has no attribute "restituion"; maybe "restitution"?' in out
    assert out.count("error:") == 1, out


def test_mypy_passes_the_right_spelling(tmp_path: Path) -> None:
    out, status = _mypy(tmp_path, SNIPPET.format(attribute="restitution"))
    assert status == 0, out


def test_mypy_knows_the_types_of_keys_and_choices(tmp_path: Path) -> None:
    code = """\
from heapflow.scene import Scene


def width(scene: Scene) -> str:
    return scene.cell.width


def check(scene: Scene) -> None:
    scene.numerics.nx = 10
"""
    out, status = _mypy(tmp_path, code)
    assert status == 1, out
    assert 'snippet.py:5: error: Incompatible return value type (got "float", expected "str")' in out
    assert 'snippet.py:9: error: Property "nx" defined in "Numerics" is read-only' in out
