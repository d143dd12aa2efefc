"""The paper's profile form: fits recover known parameters, standard errors are calibrated, dips are found.

The data fitted here are never made by heapflow's own form (``paper_form``): they are the paper's Eq. (1),
written out by hand below, or the model's steady profile, whose parameters (theta_c, the decay lengths and
the wavelength) and rim are computed here from the scene's material numbers by the hand formulas of
docs/model.md."""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from scipy.optimize import brentq

from heapflow import SteadyModel, detect_dip, fit_profile, load_scene, steady_profile
from heapflow.analysis.fitting import MAX_MISFIT, FitWarning, oscillating_form

X = np.linspace(0.0005, 0.1995, 200)


def profile(values: np.ndarray, x: np.ndarray = X) -> xr.DataArray:
    return xr.DataArray(values, dims="x", coords={"x": x, "distance": ("x", x)})


def hand_form(x: np.ndarray, amplitude: float, theta_c: float, xi: float) -> np.ndarray:
    """The paper's Eq. (1), h(x) = A - theta_c x - theta_c xi e^{-x/xi}, written out from the paper."""
    return amplitude - theta_c * x - theta_c * xi * np.exp(-x / xi)


def hand_constants(scene) -> dict[str, float]:
    """theta_c = (1-r) u / (r delta); the roots of lambda^2 - (r-1) lambda + r Gamma = 0, m +- q with
    m = (r-1)/2, q^2 = m^2 - r Gamma; xi_+- = -delta / Re(lambda_+-); in the complex regime (q = i w)
    the wavelength 2 pi delta / w (docs/model.md), from the scene's numbers."""
    r, u, delta, gam = (scene.material.restitution, scene.material.trap_energy, scene.material.jump_length,
                        scene.material.gamma)  # fmt: skip
    m, disc = (r - 1) / 2, ((r - 1) / 2) ** 2 - r * gam
    out = {"theta_c": (1 - r) * u / (r * delta), "gamma_inf": (1 - r) * u / r, "m": m}
    if disc > 0:
        q = math.sqrt(disc)
        return {**out, "lambda_plus": m + q, "lambda_minus": m - q, "xi_plus": -delta / (m + q),
                "xi_minus": -delta / (m - q)}  # fmt: skip
    w = math.sqrt(-disc)
    return {**out, "w": w, "xi_plus": -delta / m, "xi_minus": -delta / m, "wavelength": 2 * math.pi * delta / w}


def hand_real_profile(scene):
    """The real regime's modal form (docs/model.md): gamma(x) = gamma_inf + G_+ e^{lambda_+ s} + G_- e^{lambda_- s}
    and h(x) = -theta_c x - [G_+/lambda_+ (e^{lambda_+ s} - 1) + G_-/lambda_- (e^{lambda_- s} - 1)], s = x / delta,
    with E_+-, G_+- = -Gamma E_+- / lambda_+- from e(0) = Z0, gamma(0) = 0."""
    c = hand_constants(scene)
    r, u, delta, gam = (scene.material.restitution, scene.material.trap_energy, scene.material.jump_length,
                        scene.material.gamma)  # fmt: skip
    lp, lm, e0 = c["lambda_plus"], c["lambda_minus"], scene.source.drop_height - u
    e_plus, e_minus = ((1 - r) * u - lp * e0) / (lm - lp), (lm * e0 - (1 - r) * u) / (lm - lp)
    g_plus, g_minus = -gam * e_plus / lp, -gam * e_minus / lm

    def height(x):
        s = np.asarray(x) / delta
        return -c["theta_c"] * np.asarray(x) - (g_plus / lp * np.expm1(lp * s) + g_minus / lm * np.expm1(lm * s))

    def slope_variable(x):
        s = np.asarray(x) / delta
        return c["gamma_inf"] + g_plus * np.exp(lp * s) + g_minus * np.exp(lm * s)

    return height, slope_variable


def hand_rim(scene) -> tuple[float, float, float]:
    """The rim of the hand closed form: where gamma = 0 (brentq to 1e-15 m), its height, and h'' there (by a
    central difference of the hand form, step 1e-6 m: good to 1e-5 of it)."""
    height, slope_variable = hand_real_profile(scene)
    x_rim = brentq(slope_variable, 1e-4, 0.1, xtol=1e-15)
    k = 1e-6
    curvature = float((height(x_rim + k) - 2 * height(x_rim) + height(x_rim - k)) / k**2)
    return x_rim, float(height(x_rim)), curvature


def test_exact_form_is_recovered() -> None:
    """The paper's form by hand is fitted exactly: the optimiser converges to round-off (measured: theta_c,
    xi and A within 4.5e-16 relative; bound 2e-15, 4.5 x)."""
    fit = fit_profile(profile(hand_form(X, 0.05, 0.54, 0.012)))
    assert float(fit["theta_c"]) == pytest.approx(0.54, rel=2e-15)
    assert float(fit["xi"]) == pytest.approx(0.012, rel=2e-15)
    assert float(fit["amplitude"]) == pytest.approx(0.05, rel=2e-15)
    assert float(fit["dip_depth"]) == 0.0 and float(fit["fit_origin"]) == 0.0


def test_standard_errors_are_calibrated() -> None:
    """With Gaussian noise, the truth lies within 2 standard errors in about 95 % of fits (at least 85 %
    of 60 here: the binomial spread of 60 draws at p = 0.95 is 0.03), and the standard errors are the spread of
    the fits: the sample standard deviation over the median standard error, measured 1.06 (theta_c) and 1.03 (xi),
    within 0.8 to 1.25 (a standard deviation of 60 draws scatters by 1/sqrt(118) = 9 %: 2.3 to 2.7 of that).
    A form that does not fit the data (the sign of its exponential flipped) inflates xi's errors tenfold."""
    rng = np.random.default_rng(0)
    truth = hand_form(X, 0.05, 0.54, 0.012)
    inside = {"theta_c": 0, "xi": 0}
    values: dict[str, list[float]] = {"theta_c": [], "xi": []}
    errors: dict[str, list[float]] = {"theta_c": [], "xi": []}
    for _ in range(60):
        fit = fit_profile(profile(truth + rng.normal(0, 2e-4, X.size)))
        inside["theta_c"] += abs(float(fit["theta_c"]) - 0.54) < 2 * float(fit["theta_c_stderr"])
        inside["xi"] += abs(float(fit["xi"]) - 0.012) < 2 * float(fit["xi_stderr"])
        for key in values:
            values[key].append(float(fit[key]))
            errors[key].append(float(fit[f"{key}_stderr"]))
    assert inside["theta_c"] >= 51 and inside["xi"] >= 51
    for key in values:
        assert 0.8 < np.std(values[key], ddof=1) / np.median(errors[key]) < 1.25, key


def test_sweeps_keep_their_dimensions() -> None:
    """Each member fitted to round-off (measured 3.3e-16 relative in xi; bound 1.5e-15, 4.5 x)."""
    z0 = xr.DataArray([0.01, 0.02, 0.03], dims="drop_height", name="drop_height")
    sweep = xr.concat([profile(hand_form(X, 0.05, 0.54, xi)) for xi in (0.01, 0.02, 0.03)], dim=z0)
    fit = fit_profile(sweep)
    assert fit["xi"].dims == ("drop_height",)
    np.testing.assert_allclose(fit["xi"].values, [0.01, 0.02, 0.03], rtol=1.5e-15, atol=0)
    np.testing.assert_array_equal(fit["drop_height"].values, z0.values)


def test_exclusion_zone() -> None:
    """Measured 5.6e-16 relative in xi; bound 2.5e-15 (4.5 x)."""
    fit = fit_profile(profile(hand_form(X, 0.05, 0.54, 0.012)), exclude=0.005)
    assert float(fit["fit_start"]) == 0.005 and int(fit["fit_points"]) == int(np.sum(X >= 0.005))
    assert float(fit["xi"]) == pytest.approx(0.012, rel=2.5e-15)  # x still counted from the source


def test_dip_of_the_lead_profile() -> None:
    """The analytic lead profile (Z0 = 5 cm) at nx = 2000 (dx = 0.1 mm): the rim of the hand closed form, where
    gamma = 0 (4.456 cm out, 7.673 cm high); beyond it the paper's form fits with the hand theta_c and xi_+ (the
    fast mode xi_- still contributes near the rim)."""
    scene = load_scene("lead-beads", {"numerics.nx": 2000})
    ds = steady_profile(scene)
    dx = scene.cell.width / 2000
    x_rim, h_rim, curvature = hand_rim(scene)
    height, _ = hand_real_profile(scene)
    d0 = float(ds["distance"].min())  # the cell next to the source, dx / 2 out: the depth is measured from it
    assert d0 == pytest.approx(dx / 2, rel=1e-12)
    dip = detect_dip(ds["height"])
    # the highest cell is the one nearest the rim, at most dx/2 from it (measured 6.5e-6 m = 0.065 dx), and stands
    # below the rim by at most |h''| / 2 (dx / 2)^2 = 4.6e-8 m (h'' = -36.9 /m; measured 7.9e-10 m): the grid's own
    # bounds, which the neighbouring cell (0.93 dx out, 1.6e-7 m below) already breaks
    assert abs(dip["dip_extent"] - x_rim) <= dx / 2
    depth = h_rim - float(height(d0))
    assert depth - abs(curvature) / 2 * (dx / 2) ** 2 <= dip["dip_depth"] <= depth + 1e-15
    fit = fit_profile(ds["height"])
    hand = hand_constants(scene)
    # measured: theta_c 1.0e-3 and xi 7.5e-3 above the hand theta_c and xi_+ (the fast mode, e^{-x/xi_-} with
    # xi_- = 0.55 cm, is 3e-4 of its start at the rim and biases the one-mode form); bounds 3e-3 (3 x), 2e-2 (2.7 x)
    assert float(fit["theta_c"]) == pytest.approx(hand["theta_c"], rel=3e-3)
    assert float(fit["xi"]) == pytest.approx(hand["xi_plus"], rel=2e-2)
    assert float(fit["fit_origin"]) == dip["dip_extent"]


def test_no_dip_when_z0_is_u() -> None:
    ds = steady_profile(load_scene("lead-beads", {"source.drop_height": 1.08e-3}))
    assert detect_dip(ds["height"]) == {"dip_depth": 0.0, "dip_extent": 0.0}


def test_bad_profiles_are_refused() -> None:
    with pytest.raises(ValueError, match="distance"):
        fit_profile(xr.DataArray(np.zeros(5), dims="x"))
    with pytest.raises(ValueError, match="only 2 points"):
        fit_profile(profile(hand_form(X[:2], 0.05, 0.54, 0.012), X[:2]))
    with pytest.raises(ValueError, match="dimension 'x'"):
        fit_profile(xr.DataArray(np.zeros(5), dims="y"))


def test_cli_fit(cli, tmp_path: Path) -> None:
    """In-process through heapflow.cli.main (the `cli` fixture, tests/conftest.py): it prints the fit of the
    Python API (the same scene, nx = 200: its regime chooses the form), line for line in the CLI's format, and
    its numbers are the hand theta_c and rim of the closed form."""
    out = tmp_path / "s.nc"
    assert cli("steady", "lead-beads", "-o", str(out)).returncode == 0
    proc = cli("fit", str(out))
    assert proc.returncode == 0, proc.stderr
    scene = load_scene("lead-beads")
    fit = fit_profile(steady_profile(scene)["height"], regime="real")
    lines = proc.stdout.splitlines()
    assert lines[0] == f"fit of height in {out}: h = A - theta_c x - theta_c xi exp(-x/xi), x from fit_origin"
    for key in ("theta_c", "xi", "amplitude"):
        value, error = float(fit[key]), float(fit[key + "_stderr"])
        assert f"  {key:<10} {value:.6g} +- {error:.2g} [{fit[key].attrs['units']}]" in lines, key
    dip_line = next(line for line in lines if line.startswith("  dip "))
    depth, rim = (float(v) for v in re.findall(r"[-+0-9.e]+(?= m)", dip_line))
    assert dip_line == (
        f"  dip        depth {float(fit['dip_depth']):.4g} m, rim at {float(fit['dip_extent']):.4g} m from the source"
    )
    # against the hand closed form: the highest of the cells dx = 1 mm apart stands at most |h''| / 2 (dx/2)^2 =
    # 4.6e-6 m below the rim (measured 5.9e-8), printed to 4 digits (5e-6 m); the rim's cell within dx/2 = 5e-4 m
    # (measured 5.7e-5) and 4 digits (5e-6 m)
    x_rim, h_rim, _ = hand_rim(scene)
    height, _ = hand_real_profile(scene)
    dx = scene.cell.width / scene.numerics.nx
    assert depth == pytest.approx(h_rim - float(height(dx / 2)), abs=1e-5)
    assert rim == pytest.approx(x_rim, abs=dx / 2 + 5e-6)
    theta_line = next(line for line in lines if line.startswith("  theta_c "))
    # nx = 200: measured 2.0e-3 above the hand theta_c (the fast mode near the rim); bound 5e-3 (2.5 x)
    assert float(theta_line.split()[1]) == pytest.approx(hand_constants(scene)["theta_c"], rel=5e-3)
    (tmp_path / "bad.nc").write_bytes(b"not netCDF")
    bad = cli("fit", str(tmp_path / "bad.nc"))
    assert bad.returncode == 2 and "not a readable netCDF file" in bad.stderr and "Traceback" not in bad.stderr
    neg = cli("fit", str(out), "--exclude", "-1")
    assert neg.returncode == 2 and "--exclude" in neg.stderr


def test_cli_plot(cli, tmp_path: Path) -> None:
    """The PNG is the figure's size at 150 dpi and not blank; the figure (heapflow.analysis.plotting.figure_of, as
    `plot` draws it) shows the file's profiles, and the analytic profile is the hand closed form."""
    import matplotlib.image as mpimg

    from heapflow.analysis.plotting import figure_of

    run_file = tmp_path / "r.nc"
    made = cli(
        "run", "lead-beads", "-o", str(run_file), "--quiet", "--set", "numerics.nx=20", "--set", "numerics.t_end=200"
    )
    assert made.returncode == 0, made.stderr
    proc = cli("plot", str(run_file), "-o", str(tmp_path / "r.png"))
    assert proc.returncode == 0, proc.stderr
    image = mpimg.imread(tmp_path / "r.png")
    assert image.shape == (780, 1950, 4)  # 13 x 5.2 inches (two panels) at 150 dpi, RGBA
    # not blank: measured pixel spread 0.14 (a blank image's is 0), 667 pixels of the data markers' colour C0 (#1f77b4)
    assert float(image[..., :3].std()) > 0.05
    markers = np.all(np.abs(image[..., :3] - np.array([0x1F, 0x77, 0xB4]) / 255) < 0.02, axis=-1)
    assert int(markers.sum()) > 200
    with xr.open_dataset(run_file) as ds:
        ds = ds.load()
    over_time, shape = figure_of(ds).axes[:2]
    heights = ds["height"].values * 100  # cm
    drawn = [line.get_ydata() for line in over_time.lines]
    picks = np.unique(np.linspace(0, ds.sizes["t"] - 1, 10).round().astype(int))  # 10 snapshots, first and last
    assert len(drawn) == picks.size == 10
    for k, y in zip(picks, drawn, strict=True):
        np.testing.assert_array_equal(y, heights[k])
    points, analytic = shape.lines[:2]
    d = ds["distance"].values
    order = np.argsort(d, kind="stable")
    np.testing.assert_array_equal(points.get_xdata(), d[order] * 100)
    np.testing.assert_array_equal(points.get_ydata(), heights[-1][order])
    # the analytic profile placed on the last profile's mean: the hand closed form and heapflow's differ by
    # round-off (measured 3.7e-15 cm on a relief of 6.7 cm; bound 1.5e-14 cm, 4 x)
    height, _ = hand_real_profile(load_scene("lead-beads", {"numerics.nx": 20}))
    hand = height(d[order])
    placed = (hand - hand.mean() + heights[-1].mean() / 100) * 100
    np.testing.assert_allclose(analytic.get_ydata(), placed, rtol=0, atol=1.5e-14)
    assert any(text.get_text().startswith("no fit: ") for text in shape.texts)  # no rim inside the cell yet
    # a profile with a rim: the dashed line is the paper's form by hand with the fitted parameters, from fit_start on
    steady = steady_profile(load_scene("lead-beads", {"numerics.nx": 50}))
    fit = fit_profile(steady["height"])
    line = next(line for line in figure_of(steady).axes[0].lines if line.get_linestyle() == "--")
    x = np.linspace(float(fit["fit_start"]), float(steady["distance"].max()), 200)
    np.testing.assert_allclose(line.get_xdata(), x * 100, rtol=1e-15)  # measured: equal
    curve = hand_form(x - float(fit["fit_origin"]), float(fit["amplitude"]), float(fit["theta_c"]), float(fit["xi"]))
    # measured: equal to the last bit; bound 1e-14 cm (a few ulps of the 2 cm values)
    np.testing.assert_allclose(line.get_ydata(), curve * 100, rtol=0, atol=1e-14)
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


def complex_constants(scene) -> tuple[float, float, float]:
    """A0, C0, S0 of h = A0 - theta_c x + exp(-x/xi) (C0 cos(2 pi x/lambda) + S0 sin(2 pi x/lambda)), x from the
    source: the constant and oscillating parts of h(s) = -gamma_inf s - a1 G0 + b1 K (docs/model.md), with the hand
    eigenvalues m +- i w of hand_constants."""
    c = hand_constants(scene)
    r, u, gam = scene.material.restitution, scene.material.trap_energy, scene.material.gamma
    m, w = c["m"], c["w"]
    e0, g0 = scene.source.drop_height - u, -c["gamma_inf"]
    k = gam * e0 + m * g0
    norm = m * m + w * w  # = r Gamma
    assert norm == pytest.approx(r * gam, rel=1e-12)
    a0 = (m * g0 + k) / norm
    return a0, -a0, (m * k / w - w * g0) / norm


@pytest.mark.parametrize(("name", "overrides"), COMPLEX_SCENES)
def test_complex_profile_is_the_oscillating_form(name: str, overrides: dict) -> None:
    """The complex regime's closed form is A0 - theta_c x + B e^{-x/xi} cos(2 pi x/lambda + phi) from the source on,
    with xi = -delta / m and lambda = 2 pi delta / w of the hand eigenvalues: to round-off (measured 6.7e-16 of the
    relief at worst; bound 3e-15, 4.5 x)."""
    scene = load_scene(name, overrides)
    model = SteadyModel.from_scene(scene)
    hand = hand_constants(scene)
    assert model.regime == "complex" and "wavelength" in hand
    x = np.linspace(0.0, 0.3, 3001)
    a0, c0, s0 = complex_constants(scene)
    b, phi = np.hypot(c0, s0), np.arctan2(-s0, c0)
    h = model.solve(x)["height"]
    form = oscillating_form(x, a0, hand["theta_c"], hand["xi_plus"], hand["wavelength"], b, phi)
    assert np.max(np.abs(form - h)) < 3e-15 * np.ptp(h)


@pytest.mark.parametrize(("name", "overrides"), COMPLEX_SCENES)
def test_complex_fit_recovers_the_eigenvalues(name: str, overrides: dict) -> None:
    """The issue's case (lead, Gamma = 1: the exponential form gave xi = 4.35e-10 m) and four more.  The form is
    exact, so sampling adds no error at any spacing that resolves the wavelength (the coarsest here: glass at
    Gamma = 2, 2.7 points per wavelength; lead at Gamma = 0.3, nx = 50, xi = 2 dx); what is left is the optimiser's,
    which converges to round-off: measured at worst 4.4e-16 relative in xi, wavelength and theta_c against the hand
    values (bound 2e-15, 4.5 x), misfit 2.4e-16 (bound 1e-15), A within 2.8e-17 m (bound 1.5e-16 m), B 6.7e-16
    relative (bound 3e-15) and 1 - cos(dphi) 0 (bound 1e-15) of the closed form's constants shifted to the rim.
    The same whether the regime is given or read from the data."""
    scene = load_scene(name, overrides)
    hand = hand_constants(scene)
    h = steady_profile(scene)["height"]
    for regime in (None, "complex"):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no FitWarning, no RuntimeWarning
            fit = fit_profile(h, regime=regime)
        assert fit.attrs["fit_form"] == "oscillating" and "cos(2 pi x / wavelength + phi)" in fit.attrs["form"]
        assert float(fit["xi"]) == pytest.approx(hand["xi_plus"], rel=2e-15)
        assert float(fit["wavelength"]) == pytest.approx(hand["wavelength"], rel=2e-15)
        assert float(fit["theta_c"]) == pytest.approx(hand["theta_c"], rel=2e-15)
        assert float(fit["fit_misfit"]) < 1e-15
        # x counted from the rim x0: A = A0 - theta_c x0, B e^{-x/xi} cos(k x + phi) with B = B0 e^{-x0/xi},
        # phi = phi0 + k x0
        x0 = float(fit["fit_origin"])
        a0, c0, s0 = complex_constants(scene)
        k = 2 * np.pi / hand["wavelength"]
        assert float(fit["amplitude"]) == pytest.approx(a0 - hand["theta_c"] * x0, abs=1.5e-16)
        assert float(fit["oscillation_amplitude"]) == pytest.approx(
            np.hypot(c0, s0) * np.exp(-x0 / hand["xi_plus"]), rel=3e-15
        )
        dphi = float(fit["oscillation_phase"]) - (np.arctan2(-s0, c0) + k * x0)
        assert np.cos(dphi) == pytest.approx(1.0, abs=1e-15)


def test_noisy_complex_profile() -> None:
    """With noise of 2e-4 m (1.6e-3 of the relief) on every point, xi and the wavelength stay within 2 % of the
    eigenvalues' (measured: within 1.2 % and 0.6 % over 40 draws, standard errors 0.7 % and 0.35 %), and the truth
    lies within 2 standard errors in at least 34 of 40 fits (about 38 expected)."""
    scene = load_scene("lead-beads", {"material.gamma": 1.0})
    hand = hand_constants(scene)
    h = steady_profile(scene)["height"]
    rng = np.random.default_rng(1)
    inside = {"xi": 0, "wavelength": 0}
    truth = {"xi": hand["xi_plus"], "wavelength": hand["wavelength"]}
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
    assert 4e-5 < float(fit["fit_misfit"]) < 4e-4  # measured 1.15e-4: 3 x either way
    assert fit["fit_misfit"].attrs["units"] == "1"


def test_unresolved_xi_warns() -> None:
    """xi = 0.2 mm on points 1 mm apart: fitted exactly, but the relaxation is not resolved."""
    with pytest.warns(FitWarning, match="below the point spacing"):
        fit = fit_profile(profile(hand_form(X, 0.05, 0.54, 2e-4)))
    assert fit.attrs["fit_form"] == "exponential"


def test_sweep_across_regimes_is_mixed() -> None:
    gammas = [0.1, 1.0]
    profiles = [steady_profile(load_scene("lead-beads", {"material.gamma": g}))["height"] for g in gammas]
    fit = fit_profile(xr.concat(profiles, dim=xr.DataArray(gammas, dims="gamma", name="gamma")))
    assert fit.attrs["fit_form"] == "mixed" and " | " in fit.attrs["form"]
    assert np.isnan(float(fit["wavelength"][0]))
    hand = hand_constants(load_scene("lead-beads", {"material.gamma": 1.0}))
    # measured 2.2e-16 and 0 relative against the hand values; bound 1e-15 (4.5 x)
    assert float(fit["wavelength"][1]) == pytest.approx(hand["wavelength"], rel=1e-15)
    assert float(fit["xi"][1]) == pytest.approx(hand["xi_plus"], rel=1e-15)


def test_bad_form_and_regime_are_refused() -> None:
    h = profile(hand_form(X, 0.05, 0.54, 0.012))
    with pytest.raises(ValueError, match="form 'wavy'"):
        fit_profile(h, form="wavy")
    with pytest.raises(ValueError, match="regime 'imaginary'"):
        fit_profile(h, regime="imaginary")
    with pytest.raises(ValueError, match="need at least 7"):
        fit_profile(profile(hand_form(X[:5], 0.05, 0.54, 0.012), X[:5]), form="oscillating")


def test_cli_fit_complex(cli, tmp_path: Path) -> None:
    out = tmp_path / "c.nc"
    assert cli("steady", "lead-beads", "--set", "material.gamma=1.0", "-o", str(out)).returncode == 0
    proc = cli("fit", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "cos(2 pi x / wavelength + phi)" in proc.stdout and "xi         0.008 +-" in proc.stdout
    assert "Warning" not in proc.stderr
