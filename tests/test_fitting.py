"""The paper's profile form: fits recover known parameters, standard errors are calibrated, dips are found."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from heapflow import SteadyModel, detect_dip, fit_profile, load_scene, steady_profile
from heapflow.analysis.fitting import MAX_MISFIT, FitWarning, oscillating_form, paper_form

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


# -- the complex regime: a damped oscillation, not the paper's form ---------------------------------

COMPLEX_SCENES = [
    ("lead-beads", {"material.gamma": 1.0}),  # xi = 8 mm, wavelength 19 mm, dx = 1 mm
    ("lead-beads", {"material.gamma": 5.0}),  # wavelength 8.0 mm = 8 dx, xi = 8 mm
    ("lead-beads", {"material.gamma": 0.3, "numerics.nx": 50}),  # wavelength 42 mm, dx = 4 mm = xi / 2
    ("lead-beads", {"material.gamma": 1.0, "material.restitution": 0.8}),  # xi = 20 mm, wavelength 14 mm
    # side pour, wavelength 1.3 mm = 2.7 dx; a point source: the closed form's constants (a funnel's landing
    # zone changes them, docs/model.md)
    ("glass-beads", {"material.gamma": 2.0, "source.radius": 0.0}),
]


def complex_constants(model: SteadyModel) -> tuple[float, float, float]:
    """A0, C0, S0 of h = A0 - theta_c x + exp(-x/xi) (C0 cos(2 pi x/lambda) + S0 sin(2 pi x/lambda)), x from the
    source: the constant and oscillating parts of h(s) = -gamma_inf s - a1 G0 + b1 K (docs/model.md)."""
    r, u, gam = model.restitution, model.trap_energy, model.gamma
    m, w = model.eigenvalues[0].real, model.eigenvalues[0].imag
    e0, g0 = model.drop_height - u, -model.gamma_inf
    k = gam * e0 + m * g0
    norm = m * m + w * w  # = r Gamma
    assert norm == pytest.approx(r * gam, rel=1e-12)
    a0 = (m * g0 + k) / norm
    return a0, -a0, (m * k / w - w * g0) / norm


@pytest.mark.parametrize(("name", "overrides"), COMPLEX_SCENES)
def test_complex_profile_is_the_oscillating_form(name: str, overrides: dict) -> None:
    """The complex regime's closed form is A0 - theta_c x + B e^{-x/xi} cos(2 pi x/lambda + phi) from the source on,
    with xi = xi_+ and lambda the model's wavelength: to round-off (1e-12 of the relief)."""
    model = SteadyModel.from_scene(load_scene(name, overrides))
    assert model.regime == "complex" and model.xi_plus == model.xi_minus
    x = np.linspace(0.0, 0.3, 3001)
    a0, c0, s0 = complex_constants(model)
    b, phi = np.hypot(c0, s0), np.arctan2(-s0, c0)
    h = model.solve(x)["height"]
    form = oscillating_form(x, a0, model.theta_c, model.xi_plus, model.wavelength, b, phi)
    assert np.max(np.abs(form - h)) < 1e-12 * np.ptp(h)


@pytest.mark.parametrize(("name", "overrides"), COMPLEX_SCENES)
def test_complex_fit_recovers_the_eigenvalues(name: str, overrides: dict) -> None:
    """The issue's case (lead, Gamma = 1: the exponential form gave xi = 4.35e-10 m) and four more.  The form is
    exact, so sampling adds no error at any spacing that resolves the wavelength (the coarsest here: glass at
    Gamma = 2, 2.7 points per wavelength; lead at Gamma = 0.3, nx = 50, xi = 2 dx); what is left is the optimiser's
    (xtol 1.5e-8; measured 5e-16): xi and wavelength to 1e-6 of xi_+ and the model's wavelength, far inside the 2 %
    asked for, and A, B, phi to the constants of the closed form shifted to the rim.  The same whether the regime is
    given or read from the data."""
    scene = load_scene(name, overrides)
    model = SteadyModel.from_scene(scene)
    h = steady_profile(scene)["height"]
    for regime in (None, "complex"):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no FitWarning, no RuntimeWarning
            fit = fit_profile(h, regime=regime)
        assert fit.attrs["fit_form"] == "oscillating" and "cos(2 pi x / wavelength + phi)" in fit.attrs["form"]
        assert float(fit["xi"]) == pytest.approx(model.xi_plus, rel=1e-6)
        assert float(fit["wavelength"]) == pytest.approx(model.wavelength, rel=1e-6)
        assert float(fit["theta_c"]) == pytest.approx(model.theta_c, rel=1e-6)
        assert float(fit["fit_misfit"]) < 1e-9
        # x counted from the rim x0: A = A0 - theta_c x0, B e^{-x/xi} cos(k x + phi) with B = B0 e^{-x0/xi},
        # phi = phi0 + k x0
        x0 = float(fit["fit_origin"])
        a0, c0, s0 = complex_constants(model)
        k = 2 * np.pi / model.wavelength
        assert float(fit["amplitude"]) == pytest.approx(a0 - model.theta_c * x0, abs=1e-9)
        assert float(fit["oscillation_amplitude"]) == pytest.approx(
            np.hypot(c0, s0) * np.exp(-x0 / model.xi_plus), rel=1e-6
        )
        dphi = float(fit["oscillation_phase"]) - (np.arctan2(-s0, c0) + k * x0)
        assert np.cos(dphi) == pytest.approx(1.0, abs=1e-10)


def test_noisy_complex_profile() -> None:
    """With noise of 2e-4 m (1.6e-3 of the relief) on every point, xi and the wavelength stay within 2 % of the
    eigenvalues' (measured: within 1.2 % and 0.6 % over 40 draws, standard errors 0.7 % and 0.35 %), and the truth
    lies within 2 standard errors in at least 34 of 40 fits (about 38 expected)."""
    scene = load_scene("lead-beads", {"material.gamma": 1.0})
    model = SteadyModel.from_scene(scene)
    h = steady_profile(scene)["height"]
    rng = np.random.default_rng(1)
    inside = {"xi": 0, "wavelength": 0}
    truth = {"xi": model.xi_plus, "wavelength": model.wavelength}
    for _ in range(40):
        fit = fit_profile(h + rng.normal(0, 2e-4, h.size))
        assert fit.attrs["fit_form"] == "oscillating"
        for key, value in truth.items():
            assert float(fit[key]) == pytest.approx(value, rel=2e-2)
            inside[key] += abs(float(fit[key]) - value) < 2 * float(fit[f"{key}_stderr"])
    assert inside["xi"] >= 34 and inside["wavelength"] >= 34


def test_exponential_form_is_refused_in_the_complex_regime() -> None:
    h = steady_profile(load_scene("lead-beads", {"material.gamma": 1.0}))["height"]
    with pytest.raises(ValueError, match="damped oscillation") as info:
        fit_profile(h, form="exponential", regime="complex")
    assert "\n" not in str(info.value)


def test_exponential_form_on_a_complex_profile_warns() -> None:
    """Forced on the issue's profile without the regime, the paper's form is fitted, with no overflow (a
    RuntimeWarning is an error under pytest), and a poor misfit (7e-2 of the relief) raises one one-line FitWarning;
    xi below the point spacing another."""
    h = steady_profile(load_scene("lead-beads", {"material.gamma": 1.0}))["height"]
    with pytest.warns(FitWarning) as caught:
        fit = fit_profile(h, form="exponential")
    messages = [str(w.message) for w in caught if issubclass(w.category, FitWarning)]
    assert any("poor fit of the exponential form" in m for m in messages)
    assert all("\n" not in m for m in messages)
    assert fit.attrs["fit_form"] == "exponential" and "wavelength" not in fit
    assert float(fit["fit_misfit"]) > MAX_MISFIT
    fitted = h.where(h["distance"] >= float(fit["fit_start"]), drop=True)  # both sides alike: the mirror image
    assert float(fit["fit_misfit"]) == pytest.approx(float(fit["fit_rms"]) / float(np.ptp(fitted.values)), rel=1e-12)


def test_real_regime_fit_stays_the_papers_form() -> None:
    """The lead scene (real): the exponential form, misfit 1.2e-4 of the relief (the fast mode), no warning."""
    h = steady_profile(load_scene("lead-beads"))["height"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit = fit_profile(h)
        assert fit.identical(fit_profile(h, regime="real")) and fit.identical(fit_profile(h, form="exponential"))
    assert fit.attrs["fit_form"] == "exponential" and "wavelength" not in fit
    assert 1e-5 < float(fit["fit_misfit"]) < 1e-3
    assert fit["fit_misfit"].attrs["units"] == "1"


def test_unresolved_xi_warns() -> None:
    """xi = 0.2 mm on points 1 mm apart: fitted exactly, but the relaxation is not resolved."""
    with pytest.warns(FitWarning, match="below the point spacing"):
        fit = fit_profile(profile(paper_form(X, 0.05, 0.54, 2e-4)))
    assert fit.attrs["fit_form"] == "exponential"


def test_sweep_across_regimes_is_mixed() -> None:
    gammas = [0.1, 1.0]
    profiles = [steady_profile(load_scene("lead-beads", {"material.gamma": g}))["height"] for g in gammas]
    fit = fit_profile(xr.concat(profiles, dim=xr.DataArray(gammas, dims="gamma", name="gamma")))
    assert fit.attrs["fit_form"] == "mixed" and " | " in fit.attrs["form"]
    assert np.isnan(float(fit["wavelength"][0]))
    model = SteadyModel.from_scene(load_scene("lead-beads", {"material.gamma": 1.0}))
    assert float(fit["wavelength"][1]) == pytest.approx(model.wavelength, rel=1e-6)
    assert float(fit["xi"][1]) == pytest.approx(model.xi_plus, rel=1e-6)


def test_bad_form_and_regime_are_refused() -> None:
    h = profile(paper_form(X, 0.05, 0.54, 0.012))
    with pytest.raises(ValueError, match="form 'wavy'"):
        fit_profile(h, form="wavy")
    with pytest.raises(ValueError, match="regime 'imaginary'"):
        fit_profile(h, regime="imaginary")
    with pytest.raises(ValueError, match="need at least 7"):
        fit_profile(profile(paper_form(X[:5], 0.05, 0.54, 0.012), X[:5]), form="oscillating")


def test_cli_fit_complex(cli, tmp_path: Path) -> None:
    out = tmp_path / "c.nc"
    assert cli("steady", "lead-beads", "--set", "material.gamma=1.0", "-o", str(out)).returncode == 0
    proc = cli("fit", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "cos(2 pi x / wavelength + phi)" in proc.stdout and "xi         0.008 +-" in proc.stdout
    assert "Warning" not in proc.stderr
