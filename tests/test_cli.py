"""The heapflow command line: in-process through heapflow.cli.main (the `cli` fixture, tests/conftest.py),
with the installed console script run as a user would, in a subprocess, by two smoke tests."""

from __future__ import annotations

import math
import pickle
import shutil
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from heapflow import builtin_scenes


def test_console_script_is_declared() -> None:
    scripts = {ep.name: ep.value for ep in entry_points(group="console_scripts")}
    assert scripts.get("heapflow") == "heapflow.cli:main"


def test_console_script_runs_and_refuses_in_one_line(tmp_path: Path) -> None:
    """Smoke test of the installed `heapflow` script in a subprocess: it lists the scenes, and bad
    input is refused with one line and exit status 2 (the in-process tests check every refusal)."""
    beside = Path(sys.executable).parent / "heapflow"
    script = str(beside) if beside.is_file() else shutil.which("heapflow")
    assert script, "the console script is installed"
    listed = subprocess.run([script, "scenes"], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert listed.returncode == 0 and listed.stderr == "", listed.stderr
    assert len(listed.stdout.strip().splitlines()) == len(builtin_scenes())
    refused = subprocess.run(
        [script, "steady", "lead-beads", "--set", "material.restitution=1.2"],
        capture_output=True, text=True, cwd=tmp_path, timeout=120,
    )  # fmt: skip
    assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr
    lines = refused.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("heapflow: error: material.restitution: got 1.2"), lines
    assert not list(tmp_path.iterdir())


def test_python_dash_m_heapflow_runs() -> None:
    """`python -m heapflow` is the same program (heapflow/__main__.py)."""
    proc = subprocess.run([sys.executable, "-m", "heapflow", "--version"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.startswith("heapflow "), proc.stderr


def test_scenes_lists_one_line_each(cli) -> None:
    proc = cli("scenes")
    assert proc.returncode == 0
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == len(builtin_scenes())
    assert any(line.startswith("lead-beads ") for line in lines)
    assert any(line.startswith("glass-beads ") for line in lines)


def test_steady_then_show(cli, tmp_path: Path) -> None:
    out = tmp_path / "s.nc"
    proc = cli("steady", "lead-beads", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    with xr.open_dataset(out) as ds:
        assert float(ds["theta_c"]) == pytest.approx(0.54)
        assert "heapflow steady lead-beads" in ds.attrs["history"]
    shown = cli("show", str(out))
    assert shown.returncode == 0, shown.stderr
    for fragment in ("lead-beads", "theta_c = 0.54", "height(x)", "xi_plus", "regime     real"):
        assert fragment in shown.stdout


def test_set_overrides_reach_the_file(cli, tmp_path: Path) -> None:
    out = tmp_path / "s.nc"
    proc = cli(
        "steady",
        "lead-beads",
        "--set",
        "material.gamma=1.0",
        "--set",
        "numerics.nx=50",
        "--set",
        "source.position=side",
        "-o",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    with xr.open_dataset(out) as ds:
        assert ds.sizes["x"] == 50 and ds.attrs["regime"] == "complex" and "wavelength" in ds
        assert 'position = "side"' in ds.attrs["scene"]


def test_run_quiet_writes_default_file(cli, tmp_path: Path) -> None:
    proc = cli("run", "lead-beads", "--quiet", "--set", "numerics.nx=20", "--set", "numerics.t_end=50", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "" and proc.stderr == ""
    with xr.open_dataset(tmp_path / "lead-beads.nc") as ds:
        assert ds.sizes["t"] == 6 and ds.attrs["stop_reason"] == "Reached final time"
        assert "heapflow run lead-beads --quiet" in ds.attrs["history"]


def test_scene_file_path(cli, tmp_path: Path) -> None:
    """A scene file's own values reach the output: the glass scene with r = 0.6 instead of the built-in's 0.7 gives
    the file's 400 cells, theta_c = (1-r) u / (r delta) = 0.7 and xi_+ = -delta / lambda_+ by hand, and the profile
    of that scene from the Python API."""
    from heapflow import load_scene, scene_of, steady_profile

    text = (Path(__file__).parents[1] / "heapflow" / "scene" / "builtin" / "glass-beads.toml").read_text()
    assert text.count("restitution = 0.7\n") == 1
    scene = tmp_path / "mine.toml"
    scene.write_text(text.replace("restitution = 0.7\n", "restitution = 0.6\n"))
    proc = cli("steady", str(scene), "-o", str(tmp_path / "m.nc"))
    assert proc.returncode == 0, proc.stderr
    r, u, delta, gamma = 0.6, 2.625e-4, 2.5e-4, 0.01  # the file's material
    m = (r - 1) / 2
    theta_c, xi_plus = (1 - r) * u / (r * delta), -delta / (m + math.sqrt(m * m - r * gamma))
    with xr.open_dataset(tmp_path / "m.nc") as ds:
        assert ds.sizes["x"] == 400 and scene_of(ds).material.restitution == 0.6
        assert float(ds["theta_c"]) == pytest.approx(theta_c, rel=1e-15)  # measured: equal
        assert float(ds["xi_plus"]) == pytest.approx(xi_plus, rel=4e-15)  # measured 8.9e-16
        # at the far wall, 12.5 xi_+ from the side pour, the slope is theta_c but for the slow mode's e^{-12.5}
        # (measured 4.1e-5 below it; bound 1.5e-4, 3.7 x)
        assert float(ds["slope"][-1]) == pytest.approx(theta_c, rel=1.5e-4)
        np.testing.assert_array_equal(ds["height"].values, steady_profile(load_scene(scene))["height"].values)


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (("steady", "copper-beads"), "no built-in scene of that name"),
        (("steady", "missing.toml"), "not found"),
        (("steady", "lead-beads", "--set", "material.restitution=1.2"), "material.restitution: got 1.2"),
        (("steady", "lead-beads", "--set", "material.restitution=abc"), "material.restitution: got 'abc'"),
        (("steady", "lead-beads", "--set", "material.restitutoin=0.6"), "unknown key"),
        (("steady", "lead-beads", "--set", "numerics.nx=2"), "numerics.nx: got 2"),
        (("steady", "lead-beads", "--set", "numerics.nx"), "KEY=VALUE"),
        (("steady", "lead-beads", "--set", "source.drop_height=nan"), "source.drop_height: got nan"),
        (("steady", "lead-beads", "-o", "no/such/folder/s.nc"), "does not exist"),
        (("run", "lead-beads", "--set", "cell.boundary=leaky"), 'one of "walls", "open"'),
        (("show", "missing.nc"), "not found"),
        (("frobnicate",), "invalid choice"),
        (("steady",), "required"),
    ],
)
def test_bad_input_one_line_exit_2(cli, tmp_path: Path, args: tuple[str, ...], fragment: str) -> None:
    cli(*args, cwd=tmp_path).assert_refused(fragment)


def test_malformed_scene_file(cli, tmp_path: Path) -> None:
    (tmp_path / "bad.toml").write_text("[material\n")
    cli("steady", "bad.toml", cwd=tmp_path).assert_refused("malformed TOML")


def test_show_refuses_non_netcdf(cli, tmp_path: Path) -> None:
    (tmp_path / "x.nc").write_text("hello")
    cli("show", "x.nc", cwd=tmp_path).assert_refused("not a readable netCDF file")


# --------------------------------------------------------------------------
# scenes --show, scene files with a base, list values in the comma form
# --------------------------------------------------------------------------


def test_scenes_show_prints_a_builtin_as_written_and_resolved(cli, tmp_path: Path) -> None:
    from heapflow import load_scene, scene_of
    from heapflow.scene import scene_from_toml

    builtin = Path(__file__).parents[1] / "heapflow" / "scene" / "builtin"
    shown = cli("scenes", "--show", "lead-beads")
    assert shown.returncode == 0 and shown.stderr == "", shown.stderr
    assert shown.stdout == (builtin / "lead-beads.toml").read_text()
    # it is a scene to start from: saved and loaded it is the built-in
    (tmp_path / "copy.toml").write_text(shown.stdout)
    assert load_scene(tmp_path / "copy.toml").to_toml() == load_scene("lead-beads").to_toml()
    # a file that starts from it, and the complete scene it resolves to (as an output file stores it)
    (tmp_path / "mine.toml").write_text('base = "lead-beads"\n[material]\nrestitution = 0.6\n')
    resolved = cli("scenes", "--show", "mine.toml", "--resolved", cwd=tmp_path)
    assert resolved.returncode == 0, resolved.stderr
    assert "base" not in resolved.stdout and "restitution = 0.6\n" in resolved.stdout and "max_steps" in resolved.stdout
    assert scene_from_toml(resolved.stdout).material == load_scene("lead-beads", {"material.restitution": 0.6}).material
    steady = cli("steady", "mine.toml", "-o", "m.nc", cwd=tmp_path)
    assert steady.returncode == 0, steady.stderr
    with xr.open_dataset(tmp_path / "m.nc") as ds:
        assert ds.attrs["scene"] == resolved.stdout and "base" not in ds.attrs["scene"]
        assert scene_of(ds).material.restitution == 0.6


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (("scenes", "--show", "copper-beads"), "no built-in scene of that name; built-in scenes: glass-beads"),
        (("scenes", "--resolved"), "--resolved: goes with --show SCENE"),
        (("steady", "cycle.toml"), "closes a cycle (cycle.toml -> cycle.toml)"),
    ],
)
def test_scenes_show_and_base_refusals(cli, tmp_path: Path, args: tuple[str, ...], fragment: str) -> None:
    (tmp_path / "cycle.toml").write_text('base = "cycle.toml"\n')
    cli(*args, cwd=tmp_path).assert_refused(fragment)


def test_set_takes_a_list_in_the_comma_form(cli, tmp_path: Path) -> None:
    for value, expected in (("height,energy", '["height", "energy"]'), ("height", '["height"]')):
        proc = cli(
            "steady", "lead-beads", "--set", f"output.variables={value}", "-o", "s.nc", "--overwrite", cwd=tmp_path
        )
        assert proc.returncode == 0, proc.stderr
        with xr.open_dataset(tmp_path / "s.nc") as ds:
            assert f"variables = {expected}\n" in ds.attrs["scene"]
    refused = cli("steady", "lead-beads", "--set", "output.variables=height,heat", cwd=tmp_path)
    refused.assert_refused("output.variables: got ['height', 'heat']; allowed: a non-empty list")
    assert '["height", "energy"] (or height,energy in --set)' in refused.stderr


# --------------------------------------------------------------------------
# an output error names what to do in the caller's terms: flags here, arguments from Python
# --------------------------------------------------------------------------


def test_output_errors_name_flags_on_the_command_line_and_arguments_from_python(cli, tmp_path: Path) -> None:
    from heapflow import OutputFileError, load_scene, run, sweep

    scene = load_scene("lead-beads", {"numerics.nx": 20, "numerics.t_end": 30.0})
    small = ("--set", "numerics.nx=20", "--set", "numerics.t_end=30", "--quiet")
    (tmp_path / "done.nc").write_text("a finished run")
    (tmp_path / "cut.nc.part").write_text("an interrupted run")
    assert cli("steady", "lead-beads", "-o", "s.nc", cwd=tmp_path).returncode == 0
    cases = [  # (command line, Python call, the flag's message, the argument's message)
        (
            ("run", "lead-beads", "-o", "done.nc", *small),
            lambda: run(scene, tmp_path / "done.nc"),
            "exists; pass --overwrite to replace it, or give -o NEW.nc to keep it",
            "exists; pass overwrite=True to replace it, or give another path to keep it",
        ),
        (
            ("run", "lead-beads", "-o", "cut.nc", *small),
            lambda: run(scene, tmp_path / "cut.nc"),
            "pass --resume to continue it or --overwrite to start again",
            "pass resume=True to continue it or overwrite=True to start again",
        ),
        (
            ("run", "lead-beads", "-o", "cut.nc", "--resume", *small),
            lambda: run(scene, tmp_path / "cut.nc", resume=True),
            "--resume: 'cut.nc.part' is not a readable netCDF file",
            "is not a readable netCDF file",
        ),
        (
            ("run", "lead-beads", "-o", "new.nc", "--resume", "--set", "engine=automaton", "--quiet"),
            lambda: run(load_scene("lead-beads", {"engine": "automaton"}), tmp_path / "new.nc", resume=True),
            "--resume: automaton runs are not resumable",
            "resume=True: automaton runs are not resumable",
        ),
        (
            ("steady", "lead-beads", "-o", "s.nc"),
            None,
            "exists; pass --overwrite to replace it, or give -o NEW.nc to keep it",
            None,
        ),
        (
            ("sweep", "lead-beads", "--vary", "source.drop_height=0.01,0.02", "-o", "s.nc", *small),
            lambda: sweep(scene, {"source.drop_height": [0.01, 0.02]}, tmp_path / "s.nc", progress=False),
            "holds another sweep or file; pass --overwrite to replace it, or give -o NEW.nc",
            "holds another sweep or file; pass overwrite=True to replace it, or give another path",
        ),
    ]
    for args, call, flag_text, argument_text in cases:
        cli(*args, cwd=tmp_path).assert_refused(flag_text)
        if call is None:
            continue
        with pytest.raises(OutputFileError) as info:
            call()
        assert argument_text in str(info.value), str(info.value)
        assert "--" not in str(info.value) and info.value.cli_message().count("--") >= 1
        again = pickle.loads(pickle.dumps(info.value))  # as dask carries it from a worker: both renderings
        assert (str(again), again.cli_message()) == (str(info.value), info.value.cli_message())
    assert (tmp_path / "done.nc").read_text() == "a finished run"  # nothing was replaced
