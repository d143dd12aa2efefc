"""The README's Python block runs as written: copied verbatim into a file and run in an empty folder,
exit status 0 (the fast run); run twice in a row there, the second run finding the first one's files
(marked slow: 16 s on 2 cores)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).parents[1] / "README.md"


def python_blocks() -> list[str]:
    """Every ```python block of the README, verbatim."""
    return re.findall(r"^```python\n(.*?)^```$", README.read_text(encoding="utf-8"), flags=re.S | re.M)


def test_the_readme_has_one_python_block_with_the_guard() -> None:
    blocks = python_blocks()
    assert len(blocks) == 1, "the README's Python example is one block, the one this file runs"
    assert 'if __name__ == "__main__":' in blocks[0]  # the sweep's spawned workers import the script


def run_the_block(tmp_path: Path, attempts: tuple[int, ...]) -> None:
    (block,) = python_blocks()
    script = tmp_path / "example.py"
    script.write_text(block, encoding="utf-8")
    for attempt in attempts:
        proc = subprocess.run([sys.executable, "example.py"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"run {attempt}:\n{proc.stderr[-3000:]}"
        assert "Traceback" not in proc.stderr, f"run {attempt}:\n{proc.stderr[-3000:]}"
        for name in ("run.nc", "s.nc", "sweep.nc", "sweep.png"):
            assert (tmp_path / name).is_file(), f"run {attempt}: {name} not written"
        # nothing left behind: no partial run, no member store of a finished sweep
        assert not (tmp_path / "run.nc.part").exists() and not (tmp_path / "sweep.nc.members").exists()


def test_the_readme_python_block_runs_as_written(tmp_path: Path) -> None:
    run_the_block(tmp_path, (1,))


@pytest.mark.slow
def test_the_readme_python_block_runs_twice_as_written(tmp_path: Path) -> None:
    run_the_block(tmp_path, (1, 2))


def test_the_readme_base_example_is_a_scene(tmp_path: Path) -> None:
    from heapflow import load_scene

    (block,) = re.findall(r"^```toml\n(.*?)^```$", README.read_text(encoding="utf-8"), flags=re.S | re.M)
    (tmp_path / "mine.toml").write_text(block, encoding="utf-8")
    scene = load_scene(tmp_path / "mine.toml")
    assert scene.material.restitution == 0.6 and scene.title == "Lead beads, more elastic"
    assert scene.to_toml() == load_scene("lead-beads", {"material.restitution": 0.6, "title": scene.title}).to_toml()
