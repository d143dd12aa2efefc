"""The heapflow command line: in-process through heapflow.cli.main (the `cli` fixture, tests/conftest.py),
with the installed console script run as a user would, in a subprocess, by two smoke tests."""

from __future__ import annotations

import shutil
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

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
    text = (Path(__file__).parents[1] / "heapflow" / "scene" / "builtin" / "glass-beads.toml").read_text()
    scene = tmp_path / "mine.toml"
    scene.write_text(text)
    proc = cli("steady", str(scene), "-o", str(tmp_path / "m.nc"))
    assert proc.returncode == 0, proc.stderr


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
