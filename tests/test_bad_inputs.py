"""Bad input of every kind (project issue 17, items 10-12): refused in one line naming the key or file and
what is allowed, exit status 2 from the command line, never a traceback."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from helpers import with_attrs_of

from heapflow import SceneError, load_scene
from heapflow.scene import parse_override, parse_value

HUGE = "1" * 5000  # more digits than Python converts to an int (sys.get_int_max_str_digits)
LONG = "1" * 400  # an int Python reads, beyond any float
DEEP = "[" * 5000 + "]" * 5000
FAST = ("--set", "numerics.nx=20", "--set", "numerics.t_end=1")


def _scene_file(folder: Path, body: str) -> Path:
    path = folder / "bad.toml"
    path.write_text('base = "lead-beads"\n' + body + "\n", encoding="utf-8")
    return path


# ---------------------------------------------------------------- numbers of 400 and 5000 digits


@pytest.mark.parametrize(("key", "digits"), [("numerics.nx", HUGE), ("material.gamma", HUGE), ("material.gamma", LONG)])
def test_huge_integer_in_set_is_refused(cli, tmp_path: Path, key: str, digits: str) -> None:
    cli("steady", "lead-beads", "--set", f"{key}={digits}", cwd=tmp_path).assert_refused(key)


@pytest.mark.parametrize(("section", "key", "digits"), [("numerics", "nx", HUGE), ("numerics", "rtol", LONG)])
def test_huge_integer_in_file_is_refused(cli, tmp_path: Path, section: str, key: str, digits: str) -> None:
    path = _scene_file(tmp_path, f"[{section}]\n{key} = {digits}")
    proc = cli("steady", str(path), cwd=tmp_path)
    proc.assert_refused(key)
    assert len(proc.stderr) < 400


@pytest.mark.parametrize("digits", [HUGE, LONG])
def test_huge_integer_in_vary_is_refused(cli, tmp_path: Path, digits: str) -> None:
    proc = cli("sweep", "lead-beads", "--vary", f"material.gamma={digits},1", cwd=tmp_path)
    proc.assert_refused("material.gamma")
    assert "a number" in proc.stderr


@pytest.mark.parametrize("exponent", [5000, 400, -400])
@pytest.mark.parametrize("key", ["numerics.nx", "material.gamma", "automaton.seed"])
def test_huge_integer_through_the_api_is_refused(key: str, exponent: int) -> None:
    value = 10 ** abs(exponent) * (1 if exponent > 0 else -1)
    with pytest.raises(SceneError, match=re.escape(key)) as caught:
        load_scene("lead-beads", overrides={key: value})
    assert len(str(caught.value)) < 300 and "\n" not in str(caught.value)


# ---------------------------------------------------------------- deeply nested lists


def test_deep_list_in_file_is_refused(cli, tmp_path: Path) -> None:
    path = _scene_file(tmp_path, f"[output]\nvariables = {DEEP}")
    cli("steady", str(path), cwd=tmp_path).assert_refused("bad.toml")


@pytest.mark.parametrize("key", ["output.variables", "material.gamma"])
def test_deep_list_in_set_is_refused(cli, tmp_path: Path, key: str) -> None:
    cli("steady", "lead-beads", "--set", f"{key}={DEEP}", cwd=tmp_path).assert_refused(key)


def test_deep_list_through_the_api_is_refused() -> None:
    deep: list = []
    for _ in range(5000):
        deep = [deep]
    with pytest.raises(SceneError, match=r"output\.variables") as caught:
        load_scene("lead-beads", overrides={"output.variables": deep})
    assert len(str(caught.value)) < 300


# ---------------------------------------------------------------- control characters in --set


@pytest.mark.parametrize("value", ["0.6\nmaterial.gamma=7", "0.6\r7", "0.6\x00", "0.6\x1b[2J"])
def test_control_character_in_set_is_refused(cli, tmp_path: Path, value: str) -> None:
    proc = cli("steady", "lead-beads", "--set", f"material.restitution={value}", cwd=tmp_path)
    proc.assert_refused("material.restitution")
    assert not list(tmp_path.iterdir())


def test_control_character_in_key_stays_one_line(cli, tmp_path: Path) -> None:
    cli("steady", "lead-beads", "--set", "mate\nrial.gamma=7", cwd=tmp_path).assert_refused("mate\\nrial.gamma")


def test_newline_value_is_not_half_read() -> None:
    with pytest.raises(SceneError, match=r"material\.restitution"):
        parse_override("material.restitution=0.6\nmaterial.gamma=7")
    assert not isinstance(parse_value("0.6\nmaterial.gamma=7"), float)


# ---------------------------------------------------------------- the API's arguments


@pytest.mark.parametrize("bad", [None, 3, b"lead-beads", ""])
def test_load_scene_of_no_name_is_a_scene_error(bad: object) -> None:
    with pytest.raises(SceneError, match="built-in scene name"):
        load_scene(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("numerics.nx", np.int64(20), 20),
        ("material.gamma", np.float32(0.5), 0.5),
        ("material.gamma", np.float64(0.25), 0.25),
        ("automaton.seed", np.uint32(7), 7),
    ],
)
def test_numpy_scalars_are_the_numbers_they_are(key: str, value: object, expected: object) -> None:
    got = load_scene("lead-beads", overrides={key: value}).get(key)
    assert got == expected and type(got) is type(expected)


@pytest.mark.parametrize(
    ("key", "value"),
    [("numerics.nx", np.int64(-3)), ("material.gamma", np.float64(np.inf)), ("material.gamma", np.bool_(True))],
)
def test_numpy_scalars_are_checked_like_numbers(key: str, value: object) -> None:
    with pytest.raises(SceneError, match=re.escape(key)):
        load_scene("lead-beads", overrides={key: value})


# ---------------------------------------------------------------- scene files that are not files


@pytest.mark.parametrize("name", ["folder", "folder.toml", "./folder"])
def test_directory_as_scene_is_named_a_directory(cli, tmp_path: Path, name: str) -> None:
    (tmp_path / name).mkdir()
    cli("steady", name, cwd=tmp_path).assert_refused("is a directory")


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
def test_fifo_as_scene_is_not_a_regular_file(cli, tmp_path: Path) -> None:
    os.mkfifo(tmp_path / "pipe.toml")
    cli("steady", "pipe.toml", cwd=tmp_path).assert_refused("is not a regular file")


# ---------------------------------------------------------------- values the model cannot compute with


def test_cell_narrower_than_two_jumps_is_refused(cli, tmp_path: Path) -> None:
    proc = cli("run", "lead-beads", *FAST, "--set", "cell.width=1e-6", cwd=tmp_path)
    proc.assert_refused("cell.width")
    assert "material.jump_length" in proc.stderr


def test_tolerances_double_precision_cannot_meet_are_refused(cli, tmp_path: Path) -> None:
    tight = ("--set", "numerics.rtol=1e-15", "--set", "numerics.atol=1e-300")
    cli("run", "lead-beads", *FAST, *tight, cwd=tmp_path).assert_refused("numerics.rtol")
    cli("run", "lead-beads", *FAST, "--set", "numerics.atol=1e-300", cwd=tmp_path).assert_refused("numerics.atol")


def test_tolerances_at_the_bounds_are_accepted() -> None:
    scene = load_scene("lead-beads", overrides={"numerics.rtol": 1e-12, "numerics.atol": 1e-18})
    assert scene.numerics.rtol == 1e-12


# ---------------------------------------------------------------- heapflow show of odd files


def test_show_of_a_part_without_snapshots(cli, tmp_path: Path, steady_file: Path) -> None:
    empty = xr.Dataset(
        {"height": (("t", "x"), np.zeros((0, 20)))}, coords={"t": np.zeros(0), "x": np.linspace(0, 0.2, 20)}
    )
    path = with_attrs_of(steady_file, empty, tmp_path / "r.nc.part", product="run")
    proc = cli("show", str(path))
    assert proc.returncode == 0, proc.stderr
    assert "no snapshot yet" in proc.stdout


@pytest.mark.parametrize("contents", ["automaton without its counts", "text heights"])
def test_show_of_other_contents_is_one_line(cli, tmp_path: Path, steady_file: Path, contents: str) -> None:
    if contents == "text heights":
        ds = xr.Dataset({"height": (("x",), np.array(["a", "b"], dtype=object))})
        extra = {}
    else:
        ds = xr.Dataset({"height": (("x",), np.zeros(3))})
        extra = {"stop_reason": "done", "engine": "automaton"}
    path = with_attrs_of(steady_file, ds, tmp_path / "odd.nc", **extra)
    cli("show", str(path)).assert_refused("odd.nc")


@pytest.mark.parametrize("interval", ["5e-324", "1e-300"])
def test_snapshot_count_beyond_any_run_is_refused(cli, tmp_path: Path, interval: str) -> None:
    """t_end / interval overflowed to inf in the engine's size estimate (OverflowError, a traceback)."""
    proc = cli("run", "lead-beads", "--set", f"output.interval={interval}", cwd=tmp_path)
    proc.assert_refused("output.interval")
    assert len(proc.stderr) < 300


def test_resource_refusal_shows_counts_in_figures() -> None:
    from heapflow.scene import OutputSize, check_resources

    scene = load_scene("lead-beads")
    with pytest.raises(SceneError, match=r"output\.interval") as caught:
        check_resources(scene, "run", OutputSize(10**320, 200, "output.interval"))
    assert len(str(caught.value)) < 300
