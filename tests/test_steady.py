"""The closed-form steady model against independent solutions of the same ODEs.

References:
* ``solve_ivp`` (DOP853, rtol 1e-13) of the paper's ODEs in x, with dh/dx = -gamma/delta;
* ``scipy.linalg.expm`` of the 3x3 augmented matrix (E, G, h + gamma_inf s), a
  numerical matrix exponential that knows nothing of eigenvalue regimes;
* fourth-order finite differences of the closed form, substituted into the ODEs.

Errors are measured relative to the field's scale (max |value| over the
profile), the natural yardstick for a profile that passes through zero.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from heapflow import EnergyJumpModel, SteadyModel, load_scene, steady_profile


def degenerate_gamma(r: float) -> float:
    return (1 - r) ** 2 / (4 * r)


# (restitution, Gamma) covering the three regimes and the edges of each
CASES = {
    "real-lead": (0.5, 0.1),
    "real-elastic": (0.9, 1e-3),
    "real-inelastic": (0.05, 0.5),
    "real-tiny-gamma": (0.5, 1e-7),
    "complex-lead": (0.5, 1.0),
    "complex-elastic": (0.95, 0.2),
    "complex-strong": (0.2, 20.0),
    "degenerate-0.5": (0.5, degenerate_gamma(0.5)),
    "degenerate-0.3": (0.3, degenerate_gamma(0.3)),
    "near-degenerate-above": (0.5, degenerate_gamma(0.5) * (1 + 1e-9)),
    "near-degenerate-below": (0.5, degenerate_gamma(0.5) * (1 - 1e-9)),
    "near-degenerate-1e-5": (0.7, degenerate_gamma(0.7) * (1 + 1e-5)),
    "near-degenerate-m1e-5": (0.7, degenerate_gamma(0.7) * (1 - 1e-5)),
}
DELTA, U = 2e-3, 1.08e-3


def model(r: float, gamma: float, z0: float = 0.05, u: float = U, delta: float = DELTA) -> SteadyModel:
    return SteadyModel(restitution=r, trap_energy=u, jump_length=delta, gamma=gamma, drop_height=z0)


def span(m: SteadyModel) -> float:
    """Distance that covers the relaxation: eight slow decay lengths (at most 2000 jumps)."""
    return min(8 * m.xi_plus, 2000 * m.jump_length)


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def state_err(m: SteadyModel, a: np.ndarray, b: np.ndarray) -> float:
    """Error relative to the state's own size: expm's error is eps * |A s| * |Y0|, so a
    field that is a small difference of large parts (gamma for tiny Gamma) is judged
    against the parts (Z0, u, gamma_inf) and not against its own small size."""
    scale = max(np.max(np.abs(b)), m.drop_height, m.trap_energy, m.gamma_inf)
    return float(np.max(np.abs(a - b)) / scale)


def ode_reference(m: SteadyModel, x: np.ndarray) -> dict[str, np.ndarray]:
    r, g, u, d = m.restitution, m.gamma, m.trap_energy, m.jump_length

    def rhs(_x, y):
        e, gam, _h = y
        return [((r - 1) * e + r * gam) / d, g * (u - e) / d, -gam / d]

    scale = max(m.drop_height, u, m.gamma_inf)
    sol = solve_ivp(
        rhs, (0, x[-1]), [m.drop_height, 0.0, 0.0], method="DOP853", rtol=1e-13, atol=1e-16 * scale, t_eval=x
    )
    assert sol.success
    return {"energy": sol.y[0], "gamma": sol.y[1], "height": sol.y[2]}


def expm_reference(m: SteadyModel, s: np.ndarray) -> dict[str, np.ndarray]:
    r, g, u = m.restitution, m.gamma, m.trap_energy
    a = np.array([[r - 1, r, 0.0], [-g, 0.0, 0.0], [0.0, -1.0, 0.0]])
    y0 = np.array([m.drop_height - u, -m.gamma_inf, 0.0])
    ys = np.array([expm(a * si) @ y0 for si in s])
    return {
        "energy": u + ys[:, 0],
        "gamma": m.gamma_inf + ys[:, 1],
        "height": ys[:, 2] - m.gamma_inf * s,
    }


@pytest.mark.parametrize("z0", [0.0, U, 0.05])
@pytest.mark.parametrize("case", list(CASES))
def test_against_numerical_integration(case: str, z0: float) -> None:
    """Issue 2: analytic and numerically integrated profiles agree to 1e-8 relative.

    DOP853 at rtol 1e-13 accumulates its local errors over these spans (up to 2000 jumps): measured 2.1e-9 of
    the field's scale at worst over the 39 cases, so 1e-8 is 4.8 x that.
    """
    r, g = CASES[case]
    m = model(r, g, z0)
    x = np.linspace(0, span(m), 801)
    got = m.solve(x)
    ref = ode_reference(m, x)
    for name in ("energy", "gamma", "height"):
        assert rel_err(got[name], ref[name]) < 1e-8, name


@pytest.mark.parametrize("case", list(CASES))
def test_against_matrix_exponential(case: str) -> None:
    """Tighter: expm is accurate to a few ulps times the matrix norm: measured 4e-13 of the state's scale at
    worst over the 13 cases, so 1e-12 (2.5 x) holds."""
    r, g = CASES[case]
    m = model(r, g)
    s = np.linspace(0, span(m) / m.jump_length, 201)
    got = m.solve(s * m.jump_length)
    ref = expm_reference(m, s)
    for name in ("energy", "gamma", "height"):
        assert state_err(m, got[name], ref[name]) < 1e-12, name


@settings(max_examples=300, deadline=None)
@given(
    r=st.floats(0.01, 0.99),
    log_gamma=st.floats(-6, 2),
    z0=st.floats(0.0, 0.2),
    s_max=st.floats(1e-3, 60.0),
)
def test_property_against_matrix_exponential(r: float, log_gamma: float, z0: float, s_max: float) -> None:
    m = model(r, 10.0**log_gamma, z0)
    s = np.linspace(0, s_max, 7)
    got = m.solve(s * m.jump_length)
    ref = expm_reference(m, s)
    for name in ("energy", "gamma", "height"):
        scale = max(np.max(np.abs(ref[name])), z0, U, m.gamma_inf * s_max)
        assert np.max(np.abs(got[name] - ref[name])) <= 1e-11 * scale, name


@settings(max_examples=200, deadline=None)
@given(r=st.floats(0.02, 0.98), rel=st.floats(-1e-3, 1e-3), s_max=st.floats(0.1, 80.0))
def test_property_near_degenerate(r: float, rel: float, s_max: float) -> None:
    """No loss of precision as the eigenvalues merge: 1e-12 against expm right at the switch."""
    m = model(r, degenerate_gamma(r) * (1 + rel))
    s = np.linspace(0, s_max, 9)
    got = m.solve(s * m.jump_length)
    ref = expm_reference(m, s)
    for name in ("energy", "gamma", "height"):
        assert state_err(m, got[name], ref[name]) < 1e-12, name


@pytest.mark.parametrize("sign", [1, -1])
def test_series_switch_is_seamless(sign: int) -> None:
    """At |q| s = 1e-2 the series and the difference quotient for b1 agree.

    The quotient loses log10(1/(q s)) = 2 digits there, so they agree to ~1e-14.
    Real (sign 1) and complex (sign -1) sides of the degenerate point.
    """
    from heapflow.model import steady

    r = 0.5
    m = model(r, degenerate_gamma(r) * (1 - sign * 1e-6))  # |q| ~ 3.5e-4
    q = math.sqrt(abs(m.discriminant))
    s = np.array([steady._SERIES_BELOW / q])
    lam_p, lam_m = m.eigenvalues
    if sign > 0:
        fp, fm = np.expm1(lam_p.real * s) / lam_p.real, np.expm1(lam_m.real * s) / lam_m.real
        direct = (fp - fm) / (2 * q)
    else:
        mm, w = lam_p.real, lam_p.imag
        direct = (np.exp(mm * s) * (mm * np.sin(w * s) - w * np.cos(w * s)) + w) / (w * (mm * mm + w * w))
    series = m._b1_series(s, m.discriminant)
    assert series[0] == pytest.approx(direct[0], rel=1e-12)


@pytest.mark.parametrize("case", list(CASES))
def test_substitution_into_odes(case: str) -> None:
    """Fourth-order central differences of the formula satisfy the ODEs.

    With step k (in jumps) the truncation error is k^4/30 |Y^(5)| <= k^4 rho^5 |Y|
    and rounding adds eps |Y| / k; k = 1e-2 keeps both below 1e-9 |Y| for rho <= 5:
    measured 6.0e-10 of the scale at worst over the 13 cases, bound 2e-9 (3.3 x).
    """
    r, g = CASES[case]
    m = model(r, g)
    d = m.jump_length
    k = 1e-2 * d / max(1.0, math.sqrt(r * g))  # keep k * rho small for strong Gamma
    x = np.linspace(2 * k, span(m), 301)

    def deriv(name: str) -> np.ndarray:
        f = {o: m.solve(x + o * k)[name] for o in (-2, -1, 1, 2)}
        return (f[-2] - 8 * f[-1] + 8 * f[1] - f[2]) / (12 * k)

    sol = m.solve(x)
    res_e = d * deriv("energy") - ((r - 1) * sol["energy"] + r * sol["gamma"])
    res_g = d * deriv("gamma") - g * (m.trap_energy - sol["energy"])
    res_h = d * deriv("height") + sol["gamma"]
    scale = max(np.max(np.abs(sol["energy"])), np.max(np.abs(sol["gamma"])))
    for res in (res_e, res_g, res_h):
        assert np.max(np.abs(res)) < 2e-9 * scale


@pytest.mark.parametrize("case", list(CASES))
def test_boundary_values_and_far_field(case: str) -> None:
    r, g = CASES[case]
    m = model(r, g)
    out = m.solve(np.array([0.0, 40 * m.xi_plus]))
    assert out["energy"][0] == pytest.approx(m.drop_height, rel=1e-15)
    assert out["gamma"][0] == pytest.approx(0.0, abs=1e-18)
    assert out["height"][0] == 0.0
    # forty decay lengths: deviations have fallen by e^-40 of their start
    assert out["slope"][1] == pytest.approx(m.theta_c, rel=1e-12, abs=1e-12 * m.drop_height / m.jump_length)
    assert out["energy"][1] == pytest.approx(m.trap_energy, rel=1e-12, abs=1e-14)


def test_constants_of_the_lead_scene() -> None:
    """theta_c = (1-r)u/(r delta) = 0.54, and the eigenvalues solve lambda^2 - (r-1) lambda + r Gamma = 0."""
    m = SteadyModel.from_scene(load_scene("lead-beads"))
    assert m.theta_c == pytest.approx(0.54, rel=1e-12)
    assert m.regime == "real"
    for lam in m.eigenvalues:
        assert abs(lam**2 - (m.restitution - 1) * lam + m.restitution * m.gamma) < 1e-15
    assert m.xi_plus > m.xi_minus > 0
    assert m.xi_plus == pytest.approx(-m.jump_length / m.eigenvalues[0].real)


def test_lead_scene_rim() -> None:
    """Z0 > u makes the slope start negative: the lead heap's rim, where gamma = 0 again, found by an event of an
    independent solve_ivp (DOP853, rtol 1e-13) of the ODEs with the scene's numbers, 4.456 cm out and 7.673 cm above
    the centre.  The highest of the cells (dx = 50 um at nx = 4000) is the one nearest the rim, at most dx/2 from it
    (measured 1.8e-5 m), and stands below the rim by at most |h''| / 2 (dx/2)^2 = 1.2e-8 m, with
    h'' = -gamma' / delta = -Gamma (u - e) / delta^2 there (measured 6.3e-9 m)."""
    scene = load_scene("lead-beads", {"numerics.nx": 4000})
    mat = scene.material
    r, u, d, g = mat.restitution, mat.trap_energy, mat.jump_length, mat.gamma

    def rhs(_x, y):
        e, gam, _h = y
        return [((r - 1) * e + r * gam) / d, g * (u - e) / d, -gam / d]

    def rim(_x, y):
        return y[1]

    rim.direction = 1  # type: ignore[attr-defined]  # gamma from negative to positive: the surface's maximum
    y0 = [scene.source.drop_height, 0.0, 0.0]
    sol = solve_ivp(rhs, (0.0, 0.1), y0, method="DOP853", rtol=1e-13, atol=1e-16, events=rim)
    assert sol.success and sol.t_events[0].size == 1
    x_rim, (e_rim, _, h_rim) = sol.t_events[0][0], sol.y_events[0][0]
    curvature = -g * (u - e_rim) / d**2
    ds = steady_profile(scene)
    dx = scene.cell.width / scene.numerics.nx
    top = int(np.argmax(ds["height"].values))
    assert abs(float(ds["distance"][top]) - x_rim) <= dx / 2
    # the integration's own error: measured 6e-17 m in h and 7e-16 m in x_rim against the modal closed form written
    # by hand (tests/test_fitting.py), far inside the 1e-11 m margin, which is 1e-3 of the grid's bound
    assert h_rim - abs(curvature) / 2 * (dx / 2) ** 2 - 1e-11 <= float(ds["height"][top]) <= h_rim + 1e-11
    assert float(ds["slope"].isel(x=ds.sizes["x"] // 2)) < 0


def test_regimes_and_reported_lengths() -> None:
    complex_model = model(0.5, 1.0)
    assert complex_model.regime == "complex"
    lp, lm = complex_model.eigenvalues
    assert lp == pytest.approx(lm.conjugate())
    assert complex_model.xi_plus == pytest.approx(complex_model.xi_minus)
    assert complex_model.wavelength == pytest.approx(2 * math.pi * DELTA / lp.imag)
    assert model(0.5, degenerate_gamma(0.5)).regime == "degenerate"
    assert model(0.5, 0.1).wavelength is None


def test_tiny_gamma_keeps_slow_eigenvalue() -> None:
    """lambda_+ ~ -r Gamma / (1 - r) for tiny Gamma, computed without cancellation."""
    r, g = 0.5, 1e-12
    lam_plus = model(r, g).eigenvalues[0].real
    assert lam_plus == pytest.approx(-r * g / (1 - r), rel=1e-9)


def test_negative_distance_refused() -> None:
    with pytest.raises(ValueError, match="distance"):
        model(0.5, 0.1).solve([-1.0])


def test_profile_on_cell_is_symmetric_for_centre_pour() -> None:
    ds = steady_profile(load_scene("lead-beads"))
    h = ds["height"].values
    np.testing.assert_allclose(h, h[::-1], rtol=0, atol=1e-15)
    side = steady_profile(load_scene("glass-beads"))
    np.testing.assert_allclose(side["distance"].values, side["x"].values)


@pytest.mark.parametrize("case", ["real-lead", "real-elastic", "real-inelastic"])
def test_modal_form_matches(case: str) -> None:
    """The modal sum of docs/model.md (the paper's form, corrected) equals the code's a/b form."""
    r, g = CASES[case]
    m = model(r, g)
    lp, lm = (lam.real for lam in m.eigenvalues)
    e0 = m.drop_height - m.trap_energy
    e_plus = ((1 - r) * m.trap_energy - lp * e0) / (lm - lp)
    e_minus = (lm * e0 - (1 - r) * m.trap_energy) / (lm - lp)
    g_plus, g_minus = -g * e_plus / lp, -g * e_minus / lm
    x = np.linspace(0, span(m), 101)
    s = x / m.jump_length
    h = -m.theta_c * x - (g_plus / lp * np.expm1(lp * s) + g_minus / lm * np.expm1(lm * s))
    energy = m.trap_energy + e_plus * np.exp(lp * s) + e_minus * np.exp(lm * s)
    got = m.solve(x)
    assert rel_err(got["height"], h) < 1e-12
    assert rel_err(got["energy"], energy) < 1e-12


@pytest.mark.parametrize(
    ("r", "g"),
    [(1e-6, 0.1), (1 - 1e-9, 0.1), (0.5, 1e-12), (0.5, 1e6), (1e-6, 1e6), (1 - 1e-9, 1e-12)],
)
def test_extreme_parameters_stay_finite(r: float, g: float) -> None:
    """No overflow, underflow to NaN or division by zero at the edges of the parameter space,
    out to a million jumps; far away the slope is theta_c and the energy u."""
    m = model(r, g)
    x = m.jump_length * np.array([0.0, 1e-6, 1.0, 1e3, 1e6])
    out = m.solve(x)
    for name, values in out.items():
        assert np.all(np.isfinite(values)), name
    if m.xi_plus < 1e3 * m.jump_length:  # relaxed by a million jumps
        assert out["slope"][-1] == pytest.approx(m.theta_c, rel=1e-9)
        assert out["energy"][-1] == pytest.approx(m.trap_energy, rel=1e-9)


def test_scalar_and_shaped_distances() -> None:
    m = model(0.5, degenerate_gamma(0.5))  # the series branch runs at every point
    grid = np.array([[0.0, 1e-3], [2e-3, 5e-2]])
    out = m.solve(grid)
    assert out["height"].shape == (2, 2)
    scalar = m.solve(5e-2)
    assert scalar["height"].shape == ()
    assert float(scalar["height"]) == out["height"][1, 1]


# -- energy-dependent jumps: delta(e) = delta_0 + beta max(e, 0), solved numerically ------------


def energy_jump_model(beta: float, z0: float = 0.05, r: float = 0.5, gamma: float = 0.1) -> EnergyJumpModel:
    return EnergyJumpModel(
        restitution=r, trap_energy=U, jump_length=DELTA, gamma=gamma, drop_height=z0, jump_growth=beta
    )


def jump_count_reference(m: EnergyJumpModel, x_end: float) -> dict[str, np.ndarray]:
    """The same model integrated in the jump count n instead of x, by another method (Radau):
    de/dn = (r-1) e + r gamma, dgamma/dn = Gamma (u - e), dx/dn = delta(e), dh/dn = -gamma.
    Linear in (e, gamma) but for dx/dn: nothing here shares code with EnergyJumpModel.solve."""
    r, g, u = m.restitution, m.gamma, m.trap_energy

    def rhs(_n, y):
        e, gam, _x, _h = y
        return [(r - 1) * e + r * gam, g * (u - e), m.jump_length + m.jump_growth * max(e, 0.0), -gam]

    def reach(_n, y):
        return y[2] - x_end

    reach.terminal = True  # type: ignore[attr-defined]
    scale = max(m.drop_height, u)
    sol = solve_ivp(
        rhs, (0, 1e6), [m.drop_height, 0.0, 0.0, 0.0], method="Radau", rtol=1e-12, atol=1e-15 * scale, events=reach
    )
    assert sol.success
    return {"distance": sol.y[2], "energy": sol.y[0], "gamma": sol.y[1], "height": sol.y[3]}


def test_energy_jumps_with_zero_growth_are_the_closed_form() -> None:
    """beta = 0 is the paper's model: the numerical path must give the closed form (to its
    tolerance, 1e-12 relative per step over ~100 steps: measured 9.8e-12 at worst over the three
    regimes and four fields; bound 4e-11, 4 x)."""
    x = np.linspace(0, 0.1, 201)
    for case in ("real-lead", "complex-lead", "degenerate-0.5"):
        r, g = CASES[case]
        exact = model(r, g).solve(x)
        numerical = energy_jump_model(0.0, r=r, gamma=g).solve(x)
        for name in ("energy", "gamma", "height", "slope"):
            assert rel_err(numerical[name], exact[name]) < 4e-11, (case, name)


@pytest.mark.parametrize("beta", [0.05, 0.3, 1.0])
@pytest.mark.parametrize("z0", [U, 0.01, 0.05])
def test_energy_jumps_against_jump_count_integration(beta: float, z0: float) -> None:
    """Integrated in x (DOP853) and in the jump count (Radau) the same profile, to 2e-10 of each
    field's scale (both run at rtol 1e-12; the kink of max(e, 0) where e crosses 0 costs each
    solver local accuracy: measured 4.3e-11 at worst over the nine cases, 4.6 x below)."""
    m = energy_jump_model(beta, z0)
    ref = jump_count_reference(m, 0.1)
    got = m.solve(ref["distance"])
    for name in ("energy", "gamma", "height"):
        assert rel_err(got[name], ref[name]) < 2e-10, name


def test_energy_jumps_substituted_into_their_odes() -> None:
    """Fourth-order central differences of the solution satisfy delta(e) e' = (r-1) e + r gamma and
    delta(e) gamma' = Gamma (u - e), with slope = gamma / delta(e), away from the kink at e = 0
    (the difference error there is first order).  Step 2e-5 m: truncation (h^4 f^(5) ~ 1e-9 of
    the scale) and round-off (1e-16 / h ~ 1e-11); measured 2.2e-11 (e) and 8.5e-12 (gamma) of Z0,
    1.4e-9 in the slope: bounds 1e-10, 4e-11 and 5e-9 (3.5 to 4.7 x)."""
    m = energy_jump_model(0.3)
    r, g, u = m.restitution, m.gamma, m.trap_energy
    h = 2e-5
    x = np.linspace(4 * h, 0.08, 400)
    shifts = [m.solve(x + k * h) for k in (-2, -1, 0, 1, 2)]

    def deriv(name: str) -> np.ndarray:
        a, b, _, c, d = (s[name] for s in shifts)
        return (a - 8 * b + 8 * c - d) / (12 * h)

    mid = shifts[2]
    e, gam = mid["energy"], mid["gamma"]
    delta = m.jump(e)
    away = np.all([np.abs(s["energy"]) > 1e-4 for s in shifts], axis=0)
    res_e = delta * deriv("energy") - ((r - 1) * e + r * gam)
    res_g = delta * deriv("gamma") - g * (u - e)
    scale = m.drop_height
    assert np.max(np.abs(res_e[away])) < 1e-10 * scale and np.max(np.abs(res_g[away])) < 4e-11 * scale
    np.testing.assert_allclose(deriv("height")[away], -mid["slope"][away], rtol=0, atol=5e-9)
    np.testing.assert_allclose(mid["slope"], gam / delta, rtol=1e-14)


def test_energy_jumps_far_field_and_linear_response_in_beta() -> None:
    """Far away e -> u and the slope -> theta_c = (1-r) u / (r delta(u)); for small beta the
    profile leaves the closed form linearly in beta.  The expansion parameter is beta Z0 / delta_0
    (the relative change of the jump at the source): at beta = 1e-4 it is 2.5e-3, so the
    quadratic remainder d(2 beta) - 2 d(beta) is about that fraction of d(beta) (measured 1.5e-3;
    1.5e-2 at beta = 1e-3): bound 5e-3, 3.2 x.  Far away (0.6 m, 40 xi_+): e and the slope at the
    fixed point to the integration's error, measured 1.8e-13 and 3.2e-14 relative (bounds 8e-13, 1.5e-13)."""
    m = energy_jump_model(0.3)
    far = m.solve(np.array([0.6]))
    assert far["energy"][0] == pytest.approx(U, rel=8e-13)
    assert far["slope"][0] == pytest.approx(m.theta_c, rel=1.5e-13)
    assert m.theta_c == pytest.approx((1 - 0.5) * U / (0.5 * (DELTA + 0.3 * U)))
    assert m.xi_plus == pytest.approx(-(DELTA + 0.3 * U) / m.eigenvalues[0].real)
    x = np.linspace(0, 0.1, 101)
    base = model(0.5, 0.1).solve(x)["height"]
    d1 = energy_jump_model(1e-4).solve(x)["height"] - base
    d2 = energy_jump_model(2e-4).solve(x)["height"] - base
    assert np.max(np.abs(d2 - 2 * d1)) < 5e-3 * np.max(np.abs(d1))


def test_steady_profile_picks_the_solution_of_its_jump_law() -> None:
    const = steady_profile(load_scene("lead-beads"))
    energy = steady_profile(load_scene("lead-beads", {"material.jump_law": "energy", "material.jump_growth": 0.3}))
    assert const.attrs["steady_solution"] == "closed form"
    assert energy.attrs["steady_solution"].startswith("numerical")
    assert float(energy["theta_c"]) < float(const["theta_c"])  # delta(u) > delta_0
    assert float(np.abs(energy["height"] - const["height"]).max()) > 0.01 * float(np.ptp(const["height"].values))


@pytest.mark.parametrize(
    "overrides",
    [
        {"material.jump_law": "energy", "material.jump_growth": 0.1},
        {"material.jump_law": "energy", "material.jump_growth": 0.1, "material.gamma": 1.0},  # complex regime
        {"material.jump_law": "energy", "material.jump_growth": 0.1, "source.radius": 0.01},  # a funnel
    ],
    ids=["energy law", "complex regime", "funnel"],
)
def test_the_far_field_continues_the_integrated_profile(monkeypatch: pytest.MonkeyPatch, overrides) -> None:
    """Past 60 decay lengths, at its fixed point, a numerical profile is its far field (e, gamma constant, h
    linear): the same as integrating on, to the integration's own error (rtol 1e-12 over some 200 decay
    lengths: measured 2.4e-12 of the relief, bound 1e-11; the energy 3.5e-11 of Z0, bound 1e-10; the far slope
    2.2e-12 relative, bound 1e-11: 2.8 to 4.6 x), and a cell of 1e6 m needs a bounded number of
    right-hand-side evaluations (it integrated for minutes, about one step per decay length)."""
    from heapflow.model import steady as steady_module
    from heapflow.model import steady_model

    model = steady_model(load_scene("lead-beads", overrides))
    x = np.linspace(0.0, 3.0, 3001)  # 3 m: some 200 xi_+, the far field from about 0.9 m on
    continued = model.solve(x)
    monkeypatch.setattr(steady_module, "FAR_FIELD_DECAYS", 1e9)
    integrated = model.solve(x)
    monkeypatch.undo()
    relief = float(np.abs(integrated["height"]).max())
    assert float(np.abs(continued["height"] - integrated["height"]).max()) < 1e-11 * relief
    assert float(np.abs(continued["energy"] - integrated["energy"]).max()) < 1e-10 * model.drop_height
    calls = []
    rhs = type(model).rhs
    monkeypatch.setattr(type(model), "rhs", lambda self, s, y: calls.append(s) or rhs(self, s, y))
    far = model.solve(np.array([0.0, 1e6]))
    assert len(calls) < 20_000
    # the far field's slope is the fixed point's, gamma_inf / delta(u)
    slope = (far["height"][1] - continued["height"][-1]) / (1e6 - 3.0)
    assert slope == pytest.approx(-model.gamma_inf / model.far_jump_length, rel=1e-11)
