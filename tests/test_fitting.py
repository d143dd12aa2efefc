"""The paper's profile form: fits recover known parameters, standard errors are calibrated, dips are found."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from heapflow import SteadyModel, detect_dip, fit_profile, load_scene, steady_profile
from heapflow.analysis.fitting import paper_form

X = np.linspace(0.0005, 0.1995, 200)


def profile(values: np.ndarray, x: np.ndarray = X) -> xr.DataArray:
    return xr.DataArray(values, dims="x", coords={"x": x, "distance": ("x", x)})


def test_exact_form_is_recovered() -> None:
    fit = fit_profile(profile(paper_form(X, 0.05, 0.54, 0.012)))
    assert float(fit["theta_c"]) == pytest.approx(0.54, rel=1e-9)
    assert float(fit["xi"]) == pytest.approx(0.012, rel=1e-9)
    assert float(fit["amplitude"]) == pytest.approx(0.05, rel=1e-9)
    assert float(fit["dip_depth"]) == 0.0 and float(fit["fit_origin"]) == 0.0


def test_standard_errors_are_calibrated() -> None:
    """With Gaussian noise, the truth lies within 2 standard errors in about 95 % of fits (at least 85 %
    of 60 here: the binomial spread of 60 draws at p = 0.95 is 0.03)."""
    rng = np.random.default_rng(0)
    truth = paper_form(X, 0.05, 0.54, 0.012)
    inside = {"theta_c": 0, "xi": 0}
    for _ in range(60):
        fit = fit_profile(profile(truth + rng.normal(0, 2e-4, X.size)))
        inside["theta_c"] += abs(float(fit["theta_c"]) - 0.54) < 2 * float(fit["theta_c_stderr"])
        inside["xi"] += abs(float(fit["xi"]) - 0.012) < 2 * float(fit["xi_stderr"])
    assert inside["theta_c"] >= 51 and inside["xi"] >= 51


def test_sweeps_keep_their_dimensions() -> None:
    z0 = xr.DataArray([0.01, 0.02, 0.03], dims="drop_height", name="drop_height")
    sweep = xr.concat([profile(paper_form(X, 0.05, 0.54, xi)) for xi in (0.01, 0.02, 0.03)], dim=z0)
    fit = fit_profile(sweep)
    assert fit["xi"].dims == ("drop_height",)
    np.testing.assert_allclose(fit["xi"].values, [0.01, 0.02, 0.03], rtol=1e-8)
    np.testing.assert_array_equal(fit["drop_height"].values, z0.values)


def test_exclusion_zone() -> None:
    fit = fit_profile(profile(paper_form(X, 0.05, 0.54, 0.012)), exclude=0.005)
    assert float(fit["fit_start"]) == 0.005 and int(fit["fit_points"]) == int(np.sum(X >= 0.005))
    assert float(fit["xi"]) == pytest.approx(0.012, rel=1e-8)  # x still counted from the source


def test_dip_of_the_lead_profile() -> None:
    """The analytic lead profile (Z0 = 5 cm): rim 7.67 cm high at 4.46 cm; beyond it the form fits with
    theta_c and xi_+ of the model (to 0.5 % and 2 %: the fast mode xi_- still contributes near the rim)."""
    scene = load_scene("lead-beads", {"numerics.nx": 2000})
    ds = steady_profile(scene)
    dip = detect_dip(ds["height"])
    assert dip["dip_depth"] == pytest.approx(0.0767, abs=2e-4)
    assert dip["dip_extent"] == pytest.approx(0.04456, abs=scene.cell.width / 2000)
    fit = fit_profile(ds["height"])
    model = SteadyModel.from_scene(scene)
    assert float(fit["theta_c"]) == pytest.approx(model.theta_c, rel=5e-3)
    assert float(fit["xi"]) == pytest.approx(model.xi_plus, rel=2e-2)
    assert float(fit["fit_origin"]) == pytest.approx(dip["dip_extent"])


def test_no_dip_when_z0_is_u() -> None:
    ds = steady_profile(load_scene("lead-beads", {"source.drop_height": 1.08e-3}))
    assert detect_dip(ds["height"]) == {"dip_depth": 0.0, "dip_extent": 0.0}


def test_bad_profiles_are_refused() -> None:
    with pytest.raises(ValueError, match="distance"):
        fit_profile(xr.DataArray(np.zeros(5), dims="x"))
    with pytest.raises(ValueError, match="only 2 points"):
        fit_profile(profile(paper_form(X[:2], 0.05, 0.54, 0.012), X[:2]))
    with pytest.raises(ValueError, match="dimension 'x'"):
        fit_profile(xr.DataArray(np.zeros(5), dims="y"))


def test_cli_fit(cli, tmp_path: Path) -> None:
    """In-process through heapflow.cli.main (the `cli` fixture, tests/conftest.py)."""
    out = tmp_path / "s.nc"
    assert cli("steady", "lead-beads", "-o", str(out)).returncode == 0
    proc = cli("fit", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "theta_c    0.54" in proc.stdout and "dip        depth 0.076" in proc.stdout
    (tmp_path / "bad.nc").write_bytes(b"not netCDF")
    bad = cli("fit", str(tmp_path / "bad.nc"))
    assert bad.returncode == 2 and "not a readable netCDF file" in bad.stderr and "Traceback" not in bad.stderr
    neg = cli("fit", str(out), "--exclude", "-1")
    assert neg.returncode == 2 and "--exclude" in neg.stderr


def test_cli_plot(cli, tmp_path: Path) -> None:
    run_file = tmp_path / "r.nc"
    made = cli(
        "run", "lead-beads", "-o", str(run_file), "--quiet", "--set", "numerics.nx=20", "--set", "numerics.t_end=200"
    )
    assert made.returncode == 0, made.stderr
    proc = cli("plot", str(run_file), "-o", str(tmp_path / "r.png"))
    assert proc.returncode == 0, proc.stderr
    png = (tmp_path / "r.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    wrong = cli("plot", str(run_file), "-o", str(tmp_path / "r.pdf"))
    assert wrong.returncode == 2 and "give a .png file" in wrong.stderr
    (tmp_path / "bad.nc").write_bytes(b"\x89HDF\r\n\x1a\n truncated")
    bad = cli("plot", str(tmp_path / "bad.nc"))
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
