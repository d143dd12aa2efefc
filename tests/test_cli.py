"""The heapflow command line, run as a user would: in a subprocess."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import pytest
import xarray as xr

from heapflow import builtin_scenes


def heapflow(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "heapflow", *args], capture_output=True, text=True, cwd=cwd, timeout=120
    )


def assert_refused(proc: subprocess.CompletedProcess[str], fragment: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert fragment in lines[0]
    assert lines[0].startswith("heapflow")


def test_console_script_is_declared() -> None:
    scripts = {ep.name: ep.value for ep in entry_points(group="console_scripts")}
    assert scripts.get("heapflow") == "heapflow.cli:main"


def test_scenes_lists_one_line_each() -> None:
    proc = heapflow("scenes")
    assert proc.returncode == 0
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == len(builtin_scenes())
    assert any(line.startswith("lead-beads ") for line in lines)
    assert any(line.startswith("glass-beads ") for line in lines)


def test_steady_then_show(tmp_path: Path) -> None:
    out = tmp_path / "s.nc"
    proc = heapflow("steady", "lead-beads", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    with xr.open_dataset(out) as ds:
        assert float(ds["theta_c"]) == pytest.approx(0.54)
        assert "heapflow steady lead-beads" in ds.attrs["history"]
    shown = heapflow("show", str(out))
    assert shown.returncode == 0, shown.stderr
    for fragment in ("lead-beads", "theta_c = 0.54", "height(x)", "xi_plus", "regime     real"):
        assert fragment in shown.stdout


def test_set_overrides_reach_the_file(tmp_path: Path) -> None:
    out = tmp_path / "s.nc"
    proc = heapflow(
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


def test_run_quiet_writes_default_file(tmp_path: Path) -> None:
    proc = heapflow(
        "run", "lead-beads", "--quiet", "--set", "numerics.nx=20", "--set", "numerics.t_end=50", cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "" and proc.stderr == ""
    with xr.open_dataset(tmp_path / "lead-beads.nc") as ds:
        assert ds.sizes["t"] == 6 and ds.attrs["stop_reason"] == "Reached final time"
        assert "heapflow run lead-beads --quiet" in ds.attrs["history"]


def test_scene_file_path(tmp_path: Path) -> None:
    text = (Path(__file__).parents[1] / "heapflow" / "scene" / "builtin" / "glass-beads.toml").read_text()
    scene = tmp_path / "mine.toml"
    scene.write_text(text)
    proc = heapflow("steady", str(scene), "-o", str(tmp_path / "m.nc"))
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
def test_bad_input_one_line_exit_2(tmp_path: Path, args: tuple[str, ...], fragment: str) -> None:
    assert_refused(heapflow(*args, cwd=tmp_path), fragment)


def test_malformed_scene_file(tmp_path: Path) -> None:
    (tmp_path / "bad.toml").write_text("[material\n")
    assert_refused(heapflow("steady", "bad.toml", cwd=tmp_path), "malformed TOML")


def test_show_refuses_non_netcdf(tmp_path: Path) -> None:
    (tmp_path / "x.nc").write_text("hello")
    assert_refused(heapflow("show", "x.nc", cwd=tmp_path), "not a readable netCDF file")
