"""Output layer: variable declarations, netCDF round trip, file errors, CF compliance."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import xarray as xr

from heapflow import OutputFileError, load_scene, open_output, scene_of, steady_profile, write_netcdf
from heapflow.io import annotate
from heapflow.io.variables import VARIABLES

#: Units by physical meaning, written here from the model (docs/model.md), not copied from
#: heapflow.io.variables: base-unit exponents, {} for a pure number.  Heights, lengths and the energy per
#: unit weight e / (m g) are m; times s; the rise speed m s-1; slopes, relative errors and the eigenvalues
#: (per jump length) 1; area fluxes m2 s-1; areas m2; rates s-1.
LENGTH: dict[str, int] = {"m": 1}
TIME: dict[str, int] = {"s": 1}
NUMBER: dict[str, int] = {}
EXPECTED_UNITS: dict[str, dict[str, int]] = {
    "x": LENGTH,
    "distance": LENGTH,
    "t": TIME,
    "height": LENGTH,
    "energy": LENGTH,
    "slope": NUMBER,
    "critical_slope": NUMBER,
    "drop_height": LENGTH,
    "outflow": {"m": 2, "s": -1},
    "cumulative_outflow": {"m": 2},
    "translation_speed": {"m": 1, "s": -1},
    "steady_shape": LENGTH,
    "steady_time": TIME,
    "translation_residual": NUMBER,
    "mass_balance_error": NUMBER,
    "analytic_theta_c": NUMBER,
    "analytic_xi_plus": LENGTH,
    "deviation_from_analytic": NUMBER,
    "deviation_from_finite_mobility": NUMBER,
    "theta_c": NUMBER,
    "xi_plus": LENGTH,
    "xi_minus": LENGTH,
    "wavelength": LENGTH,
    **{f"eigenvalue_{sign}_{part}": NUMBER for sign in ("plus", "minus") for part in ("real", "imag")},
}
#: Canonical units of the CF standard names a heapflow variable could carry (CF standard name table).  heapflow
#: writes none today; the check below holds any it adds to them.
CANONICAL_UNITS: dict[str, dict[str, int]] = {
    "time": TIME,
    "projection_x_coordinate": LENGTH,
    "height": LENGTH,
    "surface_altitude": LENGTH,
}


def dimensions(units: str) -> dict[str, int]:
    """Base-unit exponents of a UDUNITS product such as ``m2 s-1`` (``1`` and ``rad`` are pure numbers)."""
    import re

    out: dict[str, int] = {}
    for token in units.split():
        if token in ("1", "rad"):
            continue
        match = re.fullmatch(r"(m|s)(-?[0-9]+)?", token)
        assert match, f"unexpected unit {token!r} in {units!r}"
        out[match[1]] = out.get(match[1], 0) + int(match[2] or 1)
    return {k: v for k, v in out.items() if v}


def assert_units_by_meaning(ds: xr.Dataset) -> None:
    """Every variable of ``ds`` is in the hand list and has the units of its meaning; one with a CF
    standard_name has units convertible to that name's canonical units."""
    for var in ds.variables:
        name = str(var)
        assert name in EXPECTED_UNITS, f"{name}: add its expected units to tests/test_output.py"
        units = ds[var].attrs["units"]
        assert dimensions(units) == EXPECTED_UNITS[name], (name, units)
        if "standard_name" in ds[var].attrs:
            standard = ds[var].attrs["standard_name"]
            assert standard in CANONICAL_UNITS, f"{name}: add the canonical units of {standard!r}"
            assert dimensions(units) == CANONICAL_UNITS[standard], (name, units, standard)


def test_the_unit_parser() -> None:
    assert dimensions("m2 s-1") == {"m": 2, "s": -1} and dimensions("1") == {} and dimensions("m s-1 s") == {"m": 1}
    with pytest.raises(AssertionError, match="unexpected unit"):
        dimensions("meters")


SCENE_CASES = {
    "lead": ("lead-beads", {}),
    "glass": ("glass-beads", {}),
    "complex": ("lead-beads", {"material.gamma": 1.0}),
    "height-only": ("lead-beads", {"output.variables": ["height"]}),
}


def test_every_declared_variable_has_units_long_name_and_comment() -> None:
    for name, decl in VARIABLES.items():
        assert decl.units, name
        assert decl.long_name, name
        assert decl.comment, name


def test_undeclared_variable_is_refused() -> None:
    ds = xr.Dataset({"mystery": ("x", np.zeros(3))}, coords={"x": ("x", np.arange(3.0))})
    with pytest.raises(KeyError, match="mystery"):
        annotate(ds)


@pytest.mark.parametrize("case", list(SCENE_CASES))
def test_written_variables_are_declared_and_annotated(case: str) -> None:
    name, overrides = SCENE_CASES[case]
    ds = steady_profile(load_scene(name, overrides))
    assert_units_by_meaning(ds)
    for var in ds.variables:
        assert var in VARIABLES
        assert ds[var].attrs["long_name"]
    for key in ("Conventions", "title", "history", "source", "scene"):
        assert ds.attrs[key]
    assert ds.attrs["source"].startswith("heapflow ")


def test_output_variables_select_fields() -> None:
    ds = steady_profile(load_scene("lead-beads", {"output.variables": ["height"]}))
    assert "height" in ds and "energy" not in ds and "slope" not in ds


@pytest.mark.parametrize("case", list(SCENE_CASES))
def test_netcdf_round_trip_keeps_values_and_attributes(tmp_path: Path, case: str) -> None:
    name, overrides = SCENE_CASES[case]
    scene = load_scene(name, overrides)
    ds = steady_profile(scene)
    path = write_netcdf(ds, tmp_path / "out.nc")
    with open_output(path) as back:
        xr.testing.assert_identical(back.load(), ds)
        assert scene_of(back) == scene
    assert not list(tmp_path.glob("*.part"))


def test_coordinates_have_no_fill_value(tmp_path: Path) -> None:
    import netCDF4

    path = write_netcdf(steady_profile(load_scene("lead-beads")), tmp_path / "s.nc")
    with netCDF4.Dataset(path) as nc:
        for name in ("x", "distance"):
            assert "_FillValue" not in nc.variables[name].ncattrs()


def test_failed_write_leaves_no_file(tmp_path: Path) -> None:
    ds = steady_profile(load_scene("lead-beads"))
    ds["height"].attrs["bad"] = object()  # netCDF cannot store this attribute
    with pytest.raises(TypeError):
        write_netcdf(ds, tmp_path / "s.nc")
    assert list(tmp_path.iterdir()) == []


def test_write_into_missing_folder_is_refused(tmp_path: Path) -> None:
    with pytest.raises(OutputFileError, match="does not exist"):
        write_netcdf(steady_profile(load_scene("lead-beads")), tmp_path / "no" / "s.nc")


def test_a_target_that_is_not_a_regular_file_is_left_alone(tmp_path: Path, cli: Any) -> None:
    """Outputs are renamed into place, which would replace a folder's entry or a device (as root, /dev/null)."""
    import os
    import stat

    fifo = tmp_path / "pipe.nc"
    os.mkfifo(fifo)
    folder = tmp_path / "folder.nc"
    folder.mkdir()
    for target in (fifo, folder):
        with pytest.raises(OutputFileError, match="not a regular file"):
            write_netcdf(steady_profile(load_scene("lead-beads")), target)
    assert stat.S_ISFIFO(fifo.stat().st_mode) and folder.is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.nc", "pipe.nc"]  # no temporary left
    cli("steady", "lead-beads", "-o", "/dev/null").assert_refused("not a regular file")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_open_refuses_missing_corrupt_and_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(OutputFileError, match="not found"):
        open_output(tmp_path / "missing.nc")
    junk = tmp_path / "junk.nc"
    junk.write_bytes(b"this is not netCDF")
    with pytest.raises(OutputFileError, match="not a readable netCDF file"):
        open_output(junk)
    good = write_netcdf(steady_profile(load_scene("lead-beads")), tmp_path / "good.nc")
    truncated = tmp_path / "truncated.nc"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(OutputFileError):
        open_output(truncated)
    foreign = tmp_path / "foreign.nc"
    xr.Dataset({"a": ("x", [1.0, 2.0])}).to_netcdf(foreign)
    with pytest.raises(OutputFileError, match="not a heapflow file"):
        open_output(foreign)


@pytest.mark.parametrize("case", list(SCENE_CASES))
def test_cf_compliance(tmp_path: Path, case: str) -> None:
    """cf:1.11 at strict criteria: every check passes, warnings included (exit status 0)."""
    pytest.importorskip("compliance_checker", reason="compliance-checker runs in `tox -e cf`")
    beside = Path(sys.executable).parent / "cchecker.py"
    checker = str(beside) if beside.is_file() else shutil.which("cchecker.py")
    assert checker, "compliance-checker is installed but cchecker.py is not on PATH"
    name, overrides = SCENE_CASES[case]
    path = write_netcdf(steady_profile(load_scene(name, overrides)), tmp_path / "s.nc")
    proc = subprocess.run([checker, "-t", "cf:1.11", "-c", "strict", str(path)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout
    assert "All tests passed!" in proc.stdout


def test_written_file_has_ordinary_permissions(tmp_path: Path) -> None:
    import os

    path = write_netcdf(steady_profile(load_scene("lead-beads")), tmp_path / "s.nc")
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask
