"""One test per row of docs/paper-claims.md: every quantitative claim of the paper, against heapflow.

Each test computes the claim's quantity with heapflow (the steady closed form, ``steady_profile``,
the automaton, the transient model's energy laws, ``run``) and, beside it, a reference computed
independently of the code under test where the claim is about the model: ``solve_ivp`` of the
paper's ODEs (corrected, docs/model.md), ``numpy.linalg.eigvals`` of its matrix, hand-derived
closed forms, Eq. (2) iterated by hand, and the rolling-ball argument simulated jump by jump.  A
claim about the experiment is checked against what the model gives, and where the two differ the
test asserts the difference that the table reports (so the table cannot silently go stale).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr
from scipy.integrate import solve_ivp

from heapflow import SteadyModel, fit_profile, load_scene, run, steady_profile
from heapflow.engines.automaton import Automaton
from heapflow.model.processes import EnergyJumpRelaxation, EnergyRelaxation

LEAD = dict(r=0.5, u=1.08e-3, delta=2e-3, gam=0.1)  # the lead-beads scene's material
Z0_LEAD = np.arange(1.0, 15.0) / 100
Z0_GLASS = np.array([0.5, 1.0, 2.0, 3.0, 4.0, 5.0]) / 100


def ode(r: float, u: float, delta: float, gam: float, z0: float, x: np.ndarray) -> dict[str, np.ndarray]:
    """The corrected steady ODEs integrated numerically: delta e' = (r-1) e + r gamma,
    delta gamma' = Gamma (u - e), h' = -gamma / delta, e(0) = Z0, gamma(0) = h(0) = 0."""

    def rhs(_x, y):
        e, g, _h = y
        return [((r - 1) * e + r * g) / delta, gam * (u - e) / delta, -g / delta]

    sol = solve_ivp(rhs, (0, x[-1]), [z0, 0, 0], method="DOP853", rtol=1e-12, atol=1e-16, t_eval=x)
    assert sol.success
    return {"energy": sol.y[0], "gamma": sol.y[1], "height": sol.y[2], "slope": sol.y[1] / delta}


def lead_model(z0: float = 0.05) -> SteadyModel:
    """heapflow's closed form for the lead material at drop height ``z0``."""
    return SteadyModel(LEAD["r"], LEAD["u"], LEAD["delta"], LEAD["gam"], z0)


def sweep(scene: str, z0s: np.ndarray, nx: int, overrides: dict | None = None) -> xr.DataArray:
    """Steady profiles against Z0, tails superimposed at the far wall (as in experiments/_figures.py)."""
    shapes = []
    for z0 in z0s:
        ds = steady_profile(
            load_scene(scene, {**(overrides or {}), "source.drop_height": float(z0), "numerics.nx": nx})
        )
        shapes.append(ds["height"] - float(ds["height"].isel(x=-1)))
    return xr.concat(shapes, dim=xr.DataArray(z0s, dims="drop_height"))


@pytest.fixture(scope="module")
def lead_sweep() -> xr.DataArray:
    return sweep("lead-beads", Z0_LEAD, 400)


@pytest.fixture(scope="module")
def glass_sweep() -> xr.DataArray:
    return sweep("glass-beads", Z0_GLASS, 800)


@pytest.fixture(scope="module")
def lead_fits(lead_sweep: xr.DataArray) -> xr.Dataset:
    return fit_profile(lead_sweep)


@pytest.fixture(scope="module")
def glass_fits(glass_sweep: xr.DataArray) -> xr.Dataset:
    return fit_profile(glass_sweep, exclude=0.005)


# -- section 2: the experiments ---------------------------------------------------------------


def test_translation_at_constant_speed_proportional_to_flux() -> None:
    """Sec. 2: 'the profile translates at constant velocity, proportional to the input flux'.
    Two short runs (nx = 40) at W and 2 W: c = W / width to 1e-6 (the steady tolerance of the
    tracker; measured to round-off in docs/model.md), so the ratio is 2 to 2e-6."""
    speeds = []
    for flux in (1e-5, 2e-5):
        ds = run(load_scene("lead-beads", {"numerics.nx": 40, "source.flux": flux}))
        assert ds.attrs["steady_state_reached"] == "yes"
        speeds.append(float(ds["translation_speed"]))
        assert speeds[-1] == pytest.approx(flux / 0.2, rel=1e-6)
        assert float(ds["translation_residual"]) < 1e-4  # rigid: the shape does not change while it rises
    assert speeds[1] / speeds[0] == pytest.approx(2.0, rel=2e-6)


def test_angle_of_repose_independent_of_z0(lead_fits: xr.Dataset) -> None:
    """Sec. 2: theta_c 'essentially independent of Z0'.  The far-field slope of the integrated ODEs
    is the same for Z0 = 1, 5, 14 cm (to 1e-6: after 60 cm, 40 xi_+, the slow mode is e^-40
    smaller); heapflow's closed form gives the integration's far slope at each Z0 to 1.3e-13 (the
    integration's rtol 1e-12 at 0.54; 5e-13 asked); the fitted theta_c (Fig. 1) spans 0.535 .. 0.545,
    under 2 % of 0.54."""
    x = np.linspace(0, 0.6, 601)
    far = [ode(**LEAD, z0=z0, x=x)["slope"][-1] for z0 in (0.01, 0.05, 0.14)]
    np.testing.assert_allclose(far, 0.54, rtol=1e-6)
    ours = [lead_model(z0).solve(x)["slope"][-1] for z0 in (0.01, 0.05, 0.14)]
    np.testing.assert_allclose(ours, far, rtol=5e-13)
    assert float(lead_fits["theta_c"].max() - lead_fits["theta_c"].min()) < 0.02


def unit_response(x: np.ndarray) -> np.ndarray:
    """dh/dZ0 of the lead material, by hand: Z0 enters the linear ODEs only through E(0) = Z0 - u, so
    dh/dZ0 solves them with (E, G)(0) = (1, 0).  Modes E_+- e^{lambda_+- s} with G_+- = -Gamma
    E_+- / lambda_+- (dG/ds = -Gamma E): E_+ + E_- = 1 and G_+ + G_- = 0 give E_+- = +-lambda_+-
    / (lambda_+ - lambda_-), G_+- = -+Gamma / (lambda_+ - lambda_-), and dh/ds = -G integrates to
    Gamma / (lambda_+ - lambda_-) [(e^{lambda_+ s} - 1) / lambda_+ - (e^{lambda_- s} - 1) / lambda_-],
    which tends to Gamma / (lambda_+ lambda_-) = 1 / r far from the source."""
    r, delta, gam = LEAD["r"], LEAD["delta"], LEAD["gam"]
    q = math.sqrt((1 - r) ** 2 / 4 - r * gam)
    lp, lm = (r - 1) / 2 + q, (r - 1) / 2 - q
    s = x / delta
    return gam / (lp - lm) * (np.expm1(lp * s) / lp - np.expm1(lm * s) / lm)


def level_start_height(x: np.ndarray) -> np.ndarray:
    """h at Z0 = u (E(0) = 0, G(0) = -gamma_inf), by hand in the modal form: E_+ = -E_- =
    (1 - r) u / (lambda_- - lambda_+) (from G_+ + G_- = -gamma_inf and lambda_+ lambda_- = r Gamma),
    h = -theta_c x - sum G_+- / lambda_+- (e^{lambda_+- s} - 1)."""
    r, u, delta, gam = LEAD["r"], LEAD["u"], LEAD["delta"], LEAD["gam"]
    q = math.sqrt((1 - r) ** 2 / 4 - r * gam)
    lp, lm = (r - 1) / 2 + q, (r - 1) / 2 - q
    ep = (1 - r) * u / (lm - lp)
    gp, gm = -gam * ep / lp, gam * ep / lm
    s = x / delta
    return -(1 - r) * u / r * s - (gp / lp * np.expm1(lp * s) + gm / lm * np.expm1(lm * s))


def test_h0_decreases_linearly_with_z0(lead_sweep: xr.DataArray) -> None:
    """Sec. 2 and Fig. 1 inset: with the tails superimposed, h(0) decreases linearly with Z0.
    The ODEs are linear with Z0 only in e(0), so h(0) - h(L) = H(u) + (Z0 - u) [R(0) - R(L)] with
    the unit response R = dh/dZ0 (by hand, above): exactly affine, slope R(0) - R(L), which tends to
    -1 / r = -2 as L / xi_+ grows (lead: -1.996 at L = 7 xi_+).  heapflow's sweep (nx = 400: h(0) is
    the cell nearest the source, dx / 2 from it; h(L) the cell at the wall) against that line: its
    least-squares slope and intercept equal the hand values to 4e-16 and 3e-15 relative (rounding;
    1e-14 asked), its residual from the line 5e-16 of the spread (1e-14 asked).  The hand values
    themselves agree with the ODEs integrated at Z0 = u and u + 1 cm to 1e-14 (1e-11 asked, the
    integration's rtol 1e-12 over a relief 100 times the height's scale)."""
    ours = lead_sweep
    distance = ours["distance"].values
    near = int(np.argmin(distance))
    x0, xl = float(distance[near]), float(distance[-1])
    h0 = ours.isel(x=near).values
    slope, intercept = np.polyfit(Z0_LEAD, h0, 1)
    u = LEAD["u"]
    ref_slope = float(unit_response(np.array(x0)) - unit_response(np.array(xl)))
    ref_at_u = float(level_start_height(np.array(x0)) - level_start_height(np.array(xl)))
    ref_intercept = ref_at_u - u * ref_slope
    assert slope == pytest.approx(ref_slope, rel=1e-14)
    assert intercept == pytest.approx(ref_intercept, rel=1e-14)
    assert np.max(np.abs(h0 - (slope * Z0_LEAD + intercept))) < 1e-14 * np.ptp(h0)
    assert -2.0 < ref_slope < -1.99  # decreasing, near -1 / r
    # the hand line against the ODEs integrated directly
    x = np.array([0.0, x0, xl])
    at_u, above = (ode(**LEAD, z0=z0, x=x)["height"] for z0 in (u, u + 0.01))
    assert at_u[1] - at_u[2] == pytest.approx(ref_at_u, rel=1e-11)
    assert ((above[1] - above[2]) - (at_u[1] - at_u[2])) / 0.01 == pytest.approx(ref_slope, rel=1e-11)


def test_profile_form_has_a_flat_top_the_model_a_dip() -> None:
    """Sec. 2, Eq. (1): h = A - theta_c x - theta_c xi e^{-x/xi}, slope theta_c (1 - e^{-x/xi}) >= 0
    everywhere.  The model: delta gamma'(0) = Gamma (u - Z0) < 0 for Z0 > u, so its slope starts
    negative (a dip: lead, Z0 = 5 cm, slope down to -3.6); beyond the rim the form fits to an rms
    under 1 % of the relief; at Z0 = u the model has no dip.  heapflow's closed form has the
    integration's slope to 5e-13 of its range (2e-12 asked) and no negative slope at Z0 = u."""
    x = np.linspace(0, 0.1, 2001)
    sol = ode(**LEAD, z0=0.05, x=x)
    assert sol["slope"].min() < -3.5
    ours = lead_model(0.05).solve(x)["slope"]
    assert np.max(np.abs(ours - sol["slope"])) < 2e-12 * np.ptp(sol["slope"])
    assert lead_model(1.08e-3).solve(x)["slope"].min() >= -1e-12
    profile = steady_profile(load_scene("lead-beads", {"numerics.nx": 400}))
    fit = fit_profile(profile["height"])
    assert float(fit["dip_depth"]) > 0.07 and float(fit["fit_rms"]) < 0.01 * float(np.ptp(profile["height"].values))
    at_u = ode(**LEAD, z0=1.08e-3, x=x)
    assert at_u["slope"].min() >= -1e-12


def test_xi_does_not_grow_with_z0_in_the_model(lead_fits: xr.Dataset) -> None:
    """Sec. 2 and Fig. 2: xi proportional to Z0 (so xi(14 cm) / xi(1 cm) = 14).  The model's fitted
    xi stays at 1.40 .. 1.53 cm (slope d xi / d Z0 = -0.003, against the 14-fold rise asked); the
    paper itself says its model cannot account for it (next test)."""
    xi = lead_fits["xi"].values
    assert xi.max() / xi.min() < 1.2
    assert abs(np.polyfit(Z0_LEAD, xi, 1)[0]) < 0.02


def test_h0_does_not_imply_xi_in_the_model(lead_fits: xr.Dataset) -> None:
    """Sec. 2: 'h(0) = A - theta_c xi, which implies that xi is proportional to Z0'.  In the model
    h(0) falls by 2 cm per cm of Z0 while theta_c xi of the tail's fit stays within 0.01 cm per cm:
    h(0) records the dip, not xi, so the inference does not carry over."""
    theta_xi = (lead_fits["theta_c"] * lead_fits["xi"]).values
    assert abs(np.polyfit(Z0_LEAD, theta_xi, 1)[0]) < 0.01


def test_lead_angle_of_repose_is_the_calibrated_054(lead_fits: xr.Dataset) -> None:
    """Fig. 1 caption: theta_c ~ 0.54.  Calibrated, not predicted: the scene's u is chosen so that
    (1 - r) u / (r delta) = 0.54; the fits beyond the dip return it within 0.006."""
    m = SteadyModel.from_scene(load_scene("lead-beads"))
    assert m.theta_c == pytest.approx(0.54, rel=1e-12)
    np.testing.assert_allclose(lead_fits["theta_c"].values, 0.54, atol=0.006)


def funnel_height(scene: str, z0: float, x: np.ndarray) -> np.ndarray:
    """h at x of the landing zone's ODEs (docs/model.md, "The landing zone"), integrated here:
    e' = (Z0 - e) / x [x < R] + ((r - 1) e + r gamma) / delta, delta gamma' = Gamma (u - e),
    h' = -gamma / delta, from the regular start e = Z0 + (r - 1) Z0 x / (2 delta), gamma = Gamma (u -
    Z0) x / delta at x = 1e-9 m (its O(x^2) error is below 1e-15 of the fields)."""
    sc = load_scene(scene)
    r, u, delta, gam, radius = (
        sc.material.restitution,
        sc.material.trap_energy,
        sc.material.jump_length,
        sc.material.gamma,
        sc.source.radius,
    )

    def rhs(xx, y):
        e, g, _h = y
        landing = (z0 - e) / xx if xx < radius else 0.0
        return [landing + ((r - 1) * e + r * g) / delta, gam * (u - e) / delta, -g / delta]

    x0, slope_g = 1e-9, gam * (u - z0) / delta
    y = [z0 + (r - 1) * z0 * x0 / (2 * delta), slope_g * x0, -slope_g * x0**2 / (2 * delta)]
    out = np.empty_like(x)
    for a, b, inside in ((x0, radius, x < radius), (radius, float(x.max()), x >= radius)):
        sol = solve_ivp(rhs, (a, b), y, method="DOP853", rtol=1e-12, atol=1e-16, dense_output=True)
        assert sol.success
        out[inside] = sol.sol(x[inside])[2]
        y = sol.y[:, -1]
    return out


def test_glass_h0_linear_and_theta_c_fixed(glass_sweep: xr.DataArray, glass_fits: xr.Dataset) -> None:
    """Sec. 2 (glass, Fig. 3): h(0) linear in Z0 (yes, exactly affine as for lead), and theta_c
    varies with Z0 by about 0.05 (no: the model's is Z0-free; fitted spread below 1e-3).  With the
    funnel (R = 0.5 cm) the landing zone's ODEs are still linear, with Z0 in e(0) and in the landing
    term, so h(0) - h(L) is affine in Z0: its line from two integrations here (Z0 = u and 5 cm)
    against heapflow's sweep (nx = 800, h(0) dx / 2 from the source): slope to 3.6e-12 (heapflow and
    these integrations both at rtol 1e-12, the slope a difference of two reliefs; 1e-11 asked), intercept to
    3e-15 (1e-11 asked), residual from the line 1.2e-14 of the spread (heapflow integrates the funnel
    at rtol 1e-12 too, and its errors are nearly affine in Z0; 5e-14 asked)."""
    distance = glass_sweep["distance"].values
    h0 = glass_sweep.isel(x=0).values
    slope, intercept = np.polyfit(Z0_GLASS, h0, 1)  # the Z0 steps are uneven
    assert np.max(np.abs(h0 - (slope * Z0_GLASS + intercept))) < 5e-14 * np.ptp(h0)
    ends = np.array([distance[0], distance[-1]])
    u = load_scene("glass-beads").material.trap_energy
    low, high = (np.subtract(*funnel_height("glass-beads", z0, ends)) for z0 in (u, 0.05))
    ref_slope = (high - low) / (0.05 - u)
    assert slope == pytest.approx(ref_slope, rel=1e-11)
    assert intercept == pytest.approx(low - u * ref_slope, rel=1e-11)
    assert float(glass_fits["theta_c"].max() - glass_fits["theta_c"].min()) < 1e-3


def test_glass_xi_slope_not_twice_lead(lead_fits: xr.Dataset, glass_fits: xr.Dataset) -> None:
    """Sec. 2: d xi / d Z0 about twice as steep for glass as for lead.  Both slopes are zero within
    the fits' scatter (|slope| < 0.02) in the model: no ratio to compare."""
    for fits, z0 in ((lead_fits, Z0_LEAD), (glass_fits, Z0_GLASS)):
        assert abs(np.polyfit(z0, fits["xi"].values, 1)[0]) < 0.02


# -- section 3: the model ---------------------------------------------------------------------


def test_continuum_energy_law_and_the_automaton_rule() -> None:
    """Eq. (3) as the continuum version of Eq. (2).  On a uniform slope both have the fixed point
    e* = r gamma / (1 - r); per jump the rule contracts e - e* by r, Eq. (3) by exp(r - 1):
    equal to first order in 1 - r only (r = 0.5: 0.500 against 0.607).

    heapflow's automaton (Eq. 2): one grain poured from the side onto a staircase one grain per
    column (gamma = delta = 2 mm, e* = 2 mm), Z0 = 5 cm, with u = e* + (Z0 - e*) r^(n + 1/2), halfway
    (in the log) between the n-th and (n+1)-th energies of the hand iteration of Eq. (2): it makes
    exactly the n jumps that iteration makes, n = 1 .. 11 (a contraction by exp(r - 1) would make
    2, 3, 4, 6, ...).  heapflow's continuum energy law (the transient model's EnergyRelaxation,
    marched to its discrete steady state on the same slope, 20 faces per jump): the trapezoidal rule
    contracts by ((a + m) / (a - m))^a per jump (a = 20, m = (r - 1) / 2), whose log is
    (r - 1) + (r - 1)^3 / (12 a^2) + O((m/a)^2) relative, so the log contraction's departure from r - 1
    is that leading term to 9.4e-5 relative (the next term, 3/5 (m/a)^2; 3e-4 asked); after 200
    jumps the march is at e* to 8e-15 (4e-14 asked) and the model's rate vanishes there to 2.4e-15
    of v e0 / delta (1e-14 asked)."""
    r, gamma = 0.5, 2e-3
    e = 0.05
    for _ in range(200):
        e = r * (e + gamma)  # Eq. (2), divided by m g, on a uniform slope
    star = r * gamma / (1 - r)
    assert e == pytest.approx(star, rel=1e-12)
    x = np.linspace(0, 0.002, 3)
    sol = solve_ivp(
        lambda _x, y: [((r - 1) * y[0] + r * gamma) / 0.002], (0, 0.002), [0.05], rtol=1e-12, atol=1e-15, t_eval=x
    )
    contraction = (sol.y[0][-1] - star) / (0.05 - star)
    assert contraction == pytest.approx(math.exp(r - 1), rel=1e-9)
    for rr in (0.9, 0.99):  # the two agree as r -> 1, the error (1 - r)^2 / 2
        assert abs(rr - math.exp(rr - 1)) < (1 - rr) ** 2

    # heapflow's automaton on the staircase
    base = {"engine": "automaton", "source.position": "side"}
    scene = load_scene("lead-beads", base)
    z0, delta = scene.source.drop_height, scene.material.jump_length
    assert (scene.material.restitution, z0, delta) == (r, 0.05, gamma)  # one grain per column: gamma = delta
    for n in range(1, 12):
        u = star + (z0 - star) * r ** (n + 0.5)
        e, jumps = z0, 0
        while r * (e + gamma) >= u:  # the hand iteration of Eq. (2)
            e, jumps = r * (e + gamma), jumps + 1
        assert jumps == n and math.floor((n + 0.5) * math.log(r) / (r - 1)) > n  # exp(r - 1) would go further
        auto = Automaton.from_scene(load_scene("lead-beads", {**base, "material.trap_energy": u}))
        auto.heights[:] = np.arange(auto.columns, 0, -1)  # a staircase down from the source
        before = auto.heights.copy()
        auto.pour(1)
        assert auto.jumps == n and np.flatnonzero(auto.heights != before).tolist() == [n]

    # heapflow's continuum energy law on the same slope
    a = 20
    law = EnergyRelaxation(r, delta, scene.dynamics.grain_speed)
    slope = np.full(200 * a + 1, gamma / delta)  # faces 0 .. N
    energy = law.steady_march(slope, z0, delta / a)  # faces 1 .. N
    per_jump = (energy[a - 1] - star) / (z0 - star)
    assert math.log(per_jump) - (r - 1) == pytest.approx((r - 1) ** 3 / (12 * a**2), rel=3e-4)
    assert abs(per_jump - r) > 0.1  # the continuum does not contract by r
    assert energy[-1] == pytest.approx(star, rel=4e-14)
    rate = law.rate(energy, slope, z0, delta / a)
    assert np.max(np.abs(rate)) < 1e-14 * scene.dynamics.grain_speed * z0 / delta


def test_eigenvalues_of_the_paper_matrix() -> None:
    """Sec. 3: lambda_+- = (r - 1 +- sqrt((r - 1)^2 - 4 r Gamma)) / 2 are the eigenvalues of L
    (to 1e-12; numpy's eigvals is backward stable)."""
    for r, gam in ((0.5, 0.1), (0.7, 0.01), (0.5, 1.0), (0.9, 1e-3)):
        m = SteadyModel(r, 1e-3, 2e-3, gam, 0.05)
        ref = np.sort_complex(np.linalg.eigvals(np.array([[r - 1, r], [-gam, 0.0]])))
        printed = (r - 1 + np.sqrt(complex((r - 1) ** 2 - 4 * r * gam)) * np.array([1, -1])) / 2
        np.testing.assert_allclose(np.sort_complex(np.array(m.eigenvalues)), ref, atol=1e-12)
        np.testing.assert_allclose(np.sort_complex(printed), ref, atol=1e-12)


def test_asymptotic_slope_variable_sign() -> None:
    """Sec. 3 prints gamma_inf = (r - 1) u / r (and G = gamma + (1 - r) u / r); the integration
    gives +(1 - r) u / r: the printed sign would have the heap rise away from the source.
    heapflow (the lead scene's closed form): gamma_inf = +(1 - r) u / r, and its gamma(x) over 60 cm
    (40 xi_+) equals the integration to 1.2e-12 of gamma's range (the integration's rtol 1e-12;
    5e-12 asked); the scene's steady profile falls from the rim to the wall."""
    x = np.linspace(0, 0.6, 601)
    sol = ode(**LEAD, z0=0.05, x=x)
    r, u = LEAD["r"], LEAD["u"]
    assert sol["gamma"][-1] == pytest.approx((1 - r) * u / r, rel=1e-6)
    assert sol["gamma"][-1] > 0 > (r - 1) * u / r
    scene = load_scene("lead-beads")
    model = SteadyModel.from_scene(scene)
    assert model == lead_model(0.05)  # the scene's material is LEAD
    assert model.gamma_inf == pytest.approx((1 - r) * u / r, rel=1e-15)
    ours = model.solve(x)["gamma"]
    assert np.max(np.abs(ours - sol["gamma"])) < 5e-12 * np.ptp(sol["gamma"])
    half = steady_profile(load_scene("lead-beads", {"numerics.nx": 40})).isel(x=slice(20, None))
    assert np.all(np.diff(half["height"].values[np.argmax(half["height"].values) :]) < 0)


@pytest.mark.parametrize(
    ("r", "gam", "u", "delta"), [(0.5, 0.1, 1.08e-3, 2e-3), (0.7, 0.01, 2.625e-4, 2.5e-4), (0.3, 2.0, 1e-3, 1e-3)]
)
def test_angle_of_repose_formula(r: float, gam: float, u: float, delta: float) -> None:
    """Sec. 3: theta_c = (1 - r) u / (m g delta r): the integrated far-field slope, to 1e-6 (after
    40 slow decay lengths).  heapflow: its theta_c is the formula (to rounding) and its closed form's
    far slope the integration's, to 1.5e-13 (6e-13 asked)."""
    m = SteadyModel(r, u, delta, gam, 0.05)
    x = np.linspace(0, 40 * m.xi_plus, 401)
    formula = (1 - r) * u / (r * delta)
    far = ode(r, u, delta, gam, 0.05, x)["slope"][-1]
    assert far == pytest.approx(formula, rel=1e-6)
    assert m.theta_c == pytest.approx(formula, rel=1e-15)
    assert m.solve(x)["slope"][-1] == pytest.approx(far, rel=6e-13)


def test_real_parts_negative_for_all_parameters() -> None:
    """Sec. 3: Re(lambda_+-) < 0 for every parameter set: over r in (0, 1) and Gamma from 1e-6 to 1e4
    (trace r - 1 < 0, determinant r Gamma > 0), heapflow's eigenvalues (SteadyModel.eigenvalues, its
    lambda_+ by Vieta) have negative real parts and positive decay lengths, and equal numpy's
    eigenvalues of L to 2.3 eps ||L||_2 (numpy's backward error; 8 eps ||L||_2 asked)."""
    worst = worst_ours = -np.inf
    eps = np.finfo(float).eps
    for r in np.linspace(0.001, 0.999, 60):
        for gam in np.logspace(-6, 4, 60):
            matrix = np.array([[r - 1, r], [-gam, 0.0]])
            ref = np.sort_complex(np.linalg.eigvals(matrix))
            model = SteadyModel(r, 1e-3, 2e-3, gam, 0.05)
            ours = np.sort_complex(np.array(model.eigenvalues))
            assert np.max(np.abs(ours - ref)) < 8 * eps * np.linalg.norm(matrix, 2)
            assert 0 < model.xi_minus <= model.xi_plus < np.inf
            worst, worst_ours = max(worst, ref.real.max()), max(worst_ours, ours.real.max())
    assert worst < 0 and worst_ours < 0


def test_relaxation_dominated_by_xi_plus() -> None:
    """Sec. 3: xi_+- = delta / lambda_+- (printed; negative as written, the length is -delta / Re
    lambda), xi_+ > xi_-, relaxation dominated by xi_+.  Real regime (lead): the integrated slope's
    distance from theta_c decays over xi_+ = 1.447 cm (log-slope fitted over 5 .. 15 xi_+, where the
    fast mode is below e^(5 - 5 xi_+/xi_-) = 3e-4 of it: 1e-3 asked).  Complex regime: xi_+ = xi_-,
    so 'dominated by xi_+' has no content there."""
    m = SteadyModel(LEAD["r"], LEAD["u"], LEAD["delta"], LEAD["gam"], 0.05)
    assert m.xi_plus > m.xi_minus > 0
    assert LEAD["delta"] / m.eigenvalues[0].real < 0  # the printed xi_+
    x = np.linspace(5 * m.xi_plus, 15 * m.xi_plus, 200)
    sol = ode(**LEAD, z0=0.05, x=np.concatenate(([0.0], x)))
    deviation = np.abs(sol["slope"][1:] - m.theta_c)
    decay = -1 / np.polyfit(x, np.log(deviation), 1)[0]
    assert decay == pytest.approx(m.xi_plus, rel=1e-3)
    complex_regime = SteadyModel(0.5, 1e-3, 2e-3, 1.0, 0.05)
    assert complex_regime.regime == "complex" and complex_regime.xi_plus == complex_regime.xi_minus


def test_printed_height_formula_is_wrong_and_the_corrected_one_right() -> None:
    """Sec. 3, the final h(x): the printed prefactor delta and G_- lambda_- (for G_- / lambda_-)
    miss the integration by far more than its tolerance; corrected they match it to 1e-9.  heapflow's
    closed form (its a/b form, not the modal one) matches it to 1.6e-13 of the relief (6e-13 asked)."""
    r, u, delta, gam, z0 = LEAD["r"], LEAD["u"], LEAD["delta"], LEAD["gam"], 0.05
    m = SteadyModel(r, u, delta, gam, z0)
    lp, lm = (lam.real for lam in m.eigenvalues)
    e0 = z0 - u
    ep = ((1 - r) * u - lp * e0) / (lm - lp)
    em = (lm * e0 - (1 - r) * u) / (lm - lp)
    gp, gm = -gam * ep / lp, -gam * em / lm
    x = np.linspace(0, 0.1, 201)
    s = x / delta
    tail = -m.theta_c * x
    corrected = tail - (gp / lp * np.expm1(lp * s) + gm / lm * np.expm1(lm * s))
    printed = tail - delta * (gp / lp * np.expm1(lp * s) + gm * lm * np.expm1(lm * s))
    ref = ode(r, u, delta, gam, z0, x)["height"]
    scale = np.ptp(ref)
    assert np.max(np.abs(corrected - ref)) < 1e-9 * scale
    assert np.max(np.abs(printed - ref)) > 0.5 * scale
    assert np.max(np.abs(m.solve(x)["height"] - ref)) < 6e-13 * scale


def test_energy_tends_to_trap_energy() -> None:
    """Sec. 3: Eq. (4) implies e(x) -> u for large x (to 1e-6 after 40 xi_+).  heapflow: the steady
    profile of the lead scene in a cell 1.2 m wide (the wall 40 xi_+ from the source, nx = 60): its
    energy equals the integration at every cell to 6e-12 of the energy's range (2e-11 asked), and is
    u at the last cell to 1e-6."""
    x = np.linspace(0, 0.6, 601)
    assert ode(**LEAD, z0=0.05, x=x)["energy"][-1] == pytest.approx(LEAD["u"], rel=1e-6)
    profile = steady_profile(load_scene("lead-beads", {"cell.width": 1.2, "numerics.nx": 60}))
    distance = profile["distance"].values
    points, index = np.unique(np.concatenate(([0.0], distance)), return_inverse=True)
    ref = ode(**LEAD, z0=0.05, x=points)["energy"][index[1:]]
    ours = profile["energy"].values
    assert np.max(np.abs(ours - ref)) < 2e-11 * np.ptp(ref)
    assert ours[np.argmax(distance)] == pytest.approx(LEAD["u"], rel=1e-6)


def test_model_cannot_account_for_z0_dependence_of_xi() -> None:
    """Sec. 3, the paper's own admission: 'the model can not account for the impact energy
    dependence of the relaxation length'.  xi_+- = -delta / Re(lambda_+-) depend on r and Gamma
    only: the integrated slope's decay length is the same at Z0 = 1 and 14 cm (to 1e-3, the
    log-fit's accuracy of the previous test).  heapflow's closed form at the two Z0 gives the same
    fitted decay lengths as the integration, to 2.6e-10 (the integration's error in the small
    deviation from theta_c; 1e-9 asked)."""
    m = SteadyModel(LEAD["r"], LEAD["u"], LEAD["delta"], LEAD["gam"], 0.05)
    x = np.linspace(5 * m.xi_plus, 15 * m.xi_plus, 200)
    decays, ours = [], []
    for z0 in (0.01, 0.14):
        sol = ode(**LEAD, z0=z0, x=np.concatenate(([0.0], x)))
        decays.append(-1 / np.polyfit(x, np.log(np.abs(sol["slope"][1:] - m.theta_c)), 1)[0])
        slope = lead_model(z0).solve(x)["slope"]
        ours.append(-1 / np.polyfit(x, np.log(np.abs(slope - m.theta_c)), 1)[0])
    assert decays[0] == pytest.approx(decays[1], rel=1e-3)
    np.testing.assert_allclose(ours, decays, rtol=1e-9)


# -- the closing argument: a ball bouncing down a plane ------------------------------------------


def bouncing_ball(e0: float, r: float, alpha: float, u: float) -> tuple[float, list[float], list[float]]:
    """Jump by jump, per unit weight (energies are heights): a ball launched at angle alpha with
    energy e flies the projectile range 2 e sin(2 alpha) (v^2 sin 2 alpha / g, v^2 = 2 g e) and
    keeps the fraction r of its energy at each impact (both velocity components scaled by sqrt(r),
    so alpha is kept); it stops once its energy is below u.  Returns the stopping length and the
    positions and energies at the impacts."""
    x, e = 0.0, e0
    xs, es = [0.0], [e0]
    while e >= u:
        x += 2 * e * math.sin(2 * alpha)
        e *= r
        xs.append(x)
        es.append(e)
    return x, xs, es


def test_rolling_ball_stopping_length_linear_in_e0() -> None:
    """Sec. 3 (closing): delta_n = 2 e0 r^n sin(2 alpha) / (m g) and e(x) = e0 [1 - m g x (1 - r) /
    (2 e0 sin 2 alpha)] at the impacts, so the stopping length is xi = 2 e0 sin(2 alpha) / (m g (1 - r)),
    linear in e0.  The simulated ball: e(x_n) on that line to rounding; the stopping length is
    xi (1 - e_N / e0) with the last energy e_N in [r u, u), i.e. within c u (1 - r) .. c u of
    c e0 (c = 2 sin 2 alpha / (1 - r)), and its least-squares slope over e0 = 1 .. 14 cm is c to
    that offset's scatter over the range (u / 13 cm, 1 %).

    heapflow: the closing argument is material.jump_law = "energy", delta(e) = delta_0 + beta e with
    beta = 2 sin 2 alpha.  The transient model's energy law (EnergyJumpRelaxation) marched to its
    steady state on a level surface (s = 0, delta_0 = 1 um, dx = 0.2 mm), against the hand solution
    of delta(e) e' = (r - 1) e: x(e) = [delta_0 ln(e0 / e) + beta (e0 - e)] / (1 - r), the ball's line
    but for the delta_0 log term (below 9 um in x, 2.8 um in e).  Down to e = u the marched energies
    sit at x(e) to 4.8e-10 m (the trapezoidal rule's error, e'' being O(delta_0); 2e-9 asked), so off
    the ball's line by the log term only; the stopping length (where e crosses u, interpolated between
    faces) is x(u) to 1.2e-9 m (5e-9 asked), short of the ball's by 0.11 .. 0.98 of c u (1 - r) (the
    ball's last energy lies in [r u, u)), and its slope over e0 is c to 1.0e-5 (the log term's
    curvature; 4e-5 asked)."""
    r, alpha, u = 0.5, math.radians(30), 1.08e-3
    c = 2 * math.sin(2 * alpha) / (1 - r)
    e0s = np.arange(1.0, 15.0) / 100
    lengths = []
    for e0 in e0s:
        length, xs, es = bouncing_ball(e0, r, alpha, u)
        np.testing.assert_allclose(es, e0 * (1 - np.array(xs) / (c * e0)), rtol=0, atol=1e-15)
        assert c * (e0 - u) < length <= c * (e0 - r * u) + 1e-15
        lengths.append(length)
    assert np.polyfit(e0s, lengths, 1)[0] == pytest.approx(c, rel=0.01)

    beta, delta0, dx = 2 * math.sin(2 * alpha), 1e-6, 2e-4
    law = EnergyJumpRelaxation(r, delta0, 0.5, beta)
    stops = []
    for e0, ball in zip(e0s, lengths, strict=True):
        faces = int(1.02 * c * e0 / dx) + 2
        energy = law.steady_march(np.zeros(faces + 1), e0, dx)
        x = dx * np.arange(1, faces + 1)
        kept = energy >= u
        exact = (delta0 * np.log(e0 / energy[kept]) + beta * (e0 - energy[kept])) / (1 - r)
        assert np.max(np.abs(exact - x[kept])) < 2e-9
        log_term = delta0 * math.log(e0 / u) / beta  # the largest departure from the ball's line, in e
        assert np.max(np.abs(energy[kept] - e0 * (1 - x[kept] / (c * e0)))) < log_term + 2e-9
        last = int(np.count_nonzero(kept))  # the first face below u
        assert 0 < last < faces and not kept[last:].any()
        stop = x[last - 1] + dx * (energy[last - 1] - u) / (energy[last - 1] - energy[last])
        assert stop == pytest.approx((delta0 * math.log(e0 / u) + beta * (e0 - u)) / (1 - r), abs=5e-9)
        assert -c * u * (1 - r) <= stop - ball <= 1e-5
        stops.append(stop)
    assert np.polyfit(e0s, stops, 1)[0] == pytest.approx(c, rel=4e-5)


# -- beyond the paper: energy-dependent jumps ------------------------------------------------


def test_energy_dependent_jumps_do_not_make_xi_grow_with_z0() -> None:
    """The closing argument's delta proportional to e, as material.jump_law = "energy" with
    delta(u) held at the scene's delta (experiments/jump_law_xi.py): the fitted xi still does not
    grow with Z0 (beta = 0.1: 1.21 .. 1.37 cm, slope -0.009), while the rim moves out with Z0."""
    beta, u = 0.1, 1.08e-3
    overrides = {"material.jump_law": "energy", "material.jump_growth": beta, "material.jump_length": 2e-3 - beta * u}
    z0s = np.array([0.01, 0.05, 0.1, 0.14])
    fits = fit_profile(sweep("lead-beads", z0s, 400, overrides))
    xi = fits["xi"].values
    assert xi.max() / xi.min() < 1.2 and np.polyfit(z0s, xi, 1)[0] < 0.02
    rim = fits["dip_extent"].values
    assert np.all(np.diff(rim) > 0)
