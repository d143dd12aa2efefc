"""The landing zone (issue 16): grains landing over the funnel's footprint bring their energy where they land.

docs/model.md, "The landing zone", derives the equations; here they are checked against
integrations written out by hand (not heapflow's code), against the grain-by-grain picture
they come from, and in the limit R -> 0 against the point source.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from heapflow import load_scene, steady_profile
from heapflow.model import HeapModel, SteadyModel
from heapflow.model.steady import FunnelModel, steady_model


def glass(radius: float, **overrides: object):
    return load_scene("glass-beads", {"source.radius": radius, **overrides})


def rk4_profile(scene, xs: np.ndarray, steps_per_unit: int = 200_000) -> np.ndarray:
    """h at xs (ascending, from 0) by classical RK4 of the landing-zone ODEs, written out by hand.

    Inside the footprint the flux-weighted form is integrated, P = (Q / w) e = xi e:
    ``dP/dxi = Z0 + xi [(r - 1) e + r gamma] / delta`` with ``e = P / xi`` (Z0 at xi = 0);
    beyond R the point source's ``delta e' = (r - 1) e + r gamma``.  Always
    ``delta gamma' = Gamma (u - e)``, ``h' = -gamma / delta``.
    """
    m, radius, z0 = scene.material, scene.source.radius, scene.source.drop_height
    r, gam, u, delta = m.restitution, m.gamma, m.trap_energy, m.jump_length

    def inside(xi, y):
        p, g, _ = y
        e = z0 if xi == 0 else p / xi
        return np.array([z0 + xi * ((r - 1) * e + r * g) / delta, gam * (u - e) / delta, -g / delta])

    def outside(xi, y):
        e, g, _ = y
        return np.array([((r - 1) * e + r * g) / delta, gam * (u - e) / delta, -g / delta])

    def march(f, y, a, b):
        n = max(1, math.ceil((b - a) * steps_per_unit))
        hstep = (b - a) / n
        xi = a
        for _ in range(n):
            k1 = f(xi, y)
            k2 = f(xi + hstep / 2, y + hstep / 2 * k1)
            k3 = f(xi + hstep / 2, y + hstep / 2 * k2)
            k4 = f(xi + hstep, y + hstep * k3)
            y = y + hstep / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            xi += hstep
        return y

    out = np.empty(xs.size)
    y, at = np.array([0.0, 0.0, 0.0]), 0.0
    for i, x in enumerate(xs):
        if at < radius:  # inside the footprint: the flux-weighted variable, switched at R
            y = march(inside, y, at, min(x, radius))
            at = min(x, radius)
            if at == radius:
                y = np.array([y[0] / radius, y[1], y[2]])
        if x > at:
            y = march(outside, y, at, x)
            at = x
        out[i] = y[2]
    return out


@pytest.mark.parametrize("radius", [0.005, 0.02])
def test_steady_shape_with_a_funnel_is_the_derived_equations(radius: float) -> None:
    """steady_profile with R = 0.5 cm and 2 cm against the hand-written RK4 to 1e-9 of the relief,
    out to 3 R (the shape near the source, where the funnel acts, and beyond).  Measured: 2.7e-10
    and 2.3e-10 with 400 000 RK4 steps per metre, 8e-12 and 5e-11 with four times as many (the
    RK4 converges, at reduced order from the 1/xi coefficient at the source)."""
    scene = glass(radius)
    xs = np.linspace(0.0, 3 * radius, 13)
    mine = FunnelModel.from_scene(scene).solve(xs)["height"]
    ref = rk4_profile(scene, xs, steps_per_unit=400_000)
    relief = np.ptp(ref)
    assert np.max(np.abs(mine - ref)) < 1e-9 * relief
    ds = steady_profile(scene)
    assert "landing zone" in ds.attrs["steady_solution"]


def test_flux_weighted_energy_is_the_grain_by_grain_mean() -> None:
    """The derivation's premise: e is the mean over landing points of grains that each land at xi'
    with Z0 and relax by the paper's law, ``delta de/dxi = (r - 1) e + r gamma``, in the same surface.

    With constant delta a grain's energy is ``exp(k xi) [Z0 exp(-k xi') + A(xi) - A(xi')]``,
    ``k = (r - 1)/delta``, ``A(x) = int_0^x exp(-k t) r gamma(t) / delta dt``; averaged evenly
    over ``xi' in [0, min(xi, R)]``.  Quadrature on the model's gamma, against the model's e:
    3e-11 of Z0 at most (the quadrature's error)."""
    scene = glass(0.005)
    model = FunnelModel.from_scene(scene)
    m = scene.material
    r, delta, z0, radius = m.restitution, m.jump_length, scene.source.drop_height, scene.source.radius
    k = (r - 1) / delta
    t = np.linspace(0.0, 0.02, 400_001)
    gamma = model.solve(t)["gamma"]
    integrand = np.exp(-k * t) * r * gamma / delta
    big_a = np.concatenate(([0.0], np.cumsum(0.5 * (integrand[1:] + integrand[:-1]) * np.diff(t))))
    for xi in (0.001, 0.0025, 0.005, 0.008, 0.015):
        inside = t <= min(xi, radius)
        span = t[inside][-1]
        mean_a = np.trapezoid(big_a[inside], t[inside]) / span
        grains = math.exp(k * xi) * (z0 * (-math.expm1(-k * span)) / (k * span) + np.interp(xi, t, big_a) - mean_a)
        assert abs(grains - float(model.solve(np.array([xi]))["energy"][0])) < 1e-10 * z0  # measured 3e-11


def test_zero_radius_is_the_point_source() -> None:
    """R -> 0 recovers today's point source: radius 0 is the closed form itself, R = 1e-15 is it to
    the integrator's tolerance (1.4e-11 of the relief), and the difference is linear in R (a regular
    limit: 2.2e-7 of the relief at R = 1e-9)."""
    point = glass(0.0)
    assert type(steady_model(point)) is SteadyModel
    xs = np.linspace(0.0, 0.2, 801)
    exact = SteadyModel.from_scene(point).solve(xs)["height"]
    relief = np.ptp(exact)
    model = FunnelModel.from_scene(glass(0.005))
    np.testing.assert_array_equal(dataclasses.replace(model, radius=0.0).solve(xs)["height"], exact)
    diffs = [np.max(np.abs(dataclasses.replace(model, radius=rad).solve(xs)["height"] - exact)) for rad in (1e-9, 1e-8)]
    assert 8 < diffs[1] / diffs[0] < 12  # O(R)
    tiny = dataclasses.replace(model, radius=1e-15).solve(xs)["height"]
    assert np.max(np.abs(tiny - exact)) < 5e-11 * relief  # the integration's rtol 1e-12 over 800 jumps


def test_transient_model_with_a_vanishing_funnel_is_the_point_source() -> None:
    """The transient model's rate with R = 1e-16 (far inside the first cell) is the point source's
    to round-off, and so is its initial state (the difference is O(R / dx): 3.5e-14 m at R = 1e-14)."""
    point = HeapModel.from_scene(glass(0.0, **{"numerics.nx": 64}))
    tiny = HeapModel.from_scene(glass(1e-16, **{"numerics.nx": 64}))
    assert tiny.energy.name == "energy_relaxation_landing_zone"
    np.testing.assert_allclose(tiny.initial_state(), point.initial_state(), rtol=0, atol=1e-13 * 0.02)
    state = point.initial_state()
    state[0] = np.linspace(0.01, 0.0, point.domain.n) ** 2
    a, b = tiny.evolution_rate(state, 0.0), point.evolution_rate(state, 0.0)
    # the energy rate is a difference of terms of size (v / delta) Z0 = 40 m/s: round-off is relative to that
    scale = np.maximum(np.max(np.abs(b), axis=1), [0.0, 40.0, 40.0])[:, None]
    assert np.all(np.abs(a - b) <= 1e-13 * scale)
    np.testing.assert_allclose(tiny.make_evolution_rate()(state, 0.0), a, rtol=0, atol=1e-13 * scale.max())


def discrete_steady_heights(radius: float, nx: int) -> tuple[np.ndarray, np.ndarray]:
    """The transient model's quasi-static steady state (s = g / delta on every face), by iterating
    the processes' steady march; heights on the faces 0..N from summing the face slopes."""
    model = HeapModel.from_scene(glass(radius, **{"numerics.nx": nx}))
    n, dx, delta = model.domain.n, model.domain.dx, model.closure.jump_length
    z0 = model.inflow.drop_height
    s = np.zeros(n + 1)
    for _ in range(300):
        _, g = model.steady_faces(s, z0)
        s_new = np.concatenate(([0.0], g / delta))
        if np.max(np.abs(s_new - s)) < 1e-15:
            break
        s = s_new
    faces = np.arange(n + 1) * dx
    h = -np.concatenate(([0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * dx)))
    return faces, h


@pytest.mark.parametrize("radius", [0.005, 0.02])
def test_transient_steady_state_converges_to_the_funnel_profile_at_second_order(radius: float) -> None:
    """The discrete steady equations of the transient model (what a quasi-static run settles to)
    converge to FunnelModel's profile at order 2 in dx (the footprint's edge falls inside a face
    interval at every resolution: the share of the interval in the footprint keeps it second order)."""
    errors = []
    for nx in (200, 400, 800):
        faces, h = discrete_steady_heights(radius, nx)
        exact = FunnelModel.from_scene(glass(radius)).solve(faces)["height"]
        errors.append(np.max(np.abs(h - exact)) / np.ptp(exact))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders > 1.8) & (orders < 2.3)), (errors, orders)
    assert errors[-1] < 2e-3


def test_funnel_changes_the_shape_near_the_source() -> None:
    """What the landing zone does: grains arriving at 0 < xi < R with Z0 keep the flowing layer
    energetic over the whole footprint, so the crater is deeper and wider than a point source's
    (the rim rises 3.2 times higher above the source for R = 0.5 cm); R -> 0 removes it."""
    xs = np.linspace(0.0, 0.2, 2001)
    point = SteadyModel.from_scene(glass(0.0)).solve(xs)["height"]
    rims = {}
    for radius in (0.005, 0.02):
        h = FunnelModel.from_scene(glass(radius)).solve(xs)["height"]
        rims[radius] = h.max()
        far = xs > 0.15  # the far field falls at theta_c in both: a parallel shift
        slope = np.diff(h[far]) / np.diff(xs[far])
        assert np.allclose(slope, np.diff(point[far]) / np.diff(xs[far]), rtol=1e-3)
    assert point.max() < rims[0.005] < rims[0.02]


def test_mass_is_conserved_with_a_funnel() -> None:
    """The distributed source still delivers exactly W_side: sum(dh) dx = W_side in a closed cell."""
    model = HeapModel.from_scene(glass(0.02, **{"numerics.nx": 64}))
    state = model.initial_state()
    state[0] = np.abs(np.sin(np.arange(model.domain.n))) * 1e-3
    rate = model.evolution_rate(state, 0.0)
    assert rate[0].sum() * model.domain.dx == pytest.approx(model.source_flux, rel=1e-12)


def test_a_run_with_a_funnel_lands_its_grains_and_keeps_mass() -> None:
    """The default run's share of the check below (which takes 15 s and runs in tox -e slow): a run
    with a funnel takes the landing zone, translates at W / width and keeps its mass, to round-off."""
    from heapflow import run

    ds = run(glass(0.005, **{"numerics.nx": 40, "dynamics.mobility": 1.0}))
    assert "energy_relaxation_landing_zone" in ds.attrs["model_processes"]
    assert abs(float(ds["mass_balance_error"])) < 1e-12
    assert abs(float(ds["translation_speed"]) / (4.2667e-5 / 0.2) - 1) < 1e-10


@pytest.mark.slow
def test_run_with_a_funnel_reaches_the_funnel_profile() -> None:
    """A quasi-static run (D = 1 m2/s) of the glass scene, R = 0.5 cm: its co-moving shape converges
    to FunnelModel's profile (deviation_from_analytic compares with it now).  Measured 5.22e-2 at
    nx = 100 and 1.55e-2 at nx = 200 (order 1.75 on these coarse grids, dx = 8 and 4 jumps); the
    discrete steady equations converge at order 1.92 -> 1.99 from nx = 200 up (test above).  The
    speed is W / width and the mass balances, to round-off."""
    from heapflow import run

    runs = [run(glass(0.005, **{"numerics.nx": nx, "dynamics.mobility": 1.0})) for nx in (100, 200)]
    deviations = [float(ds["deviation_from_analytic"]) for ds in runs]
    assert deviations[1] < 2e-2
    assert 1.6 < np.log2(deviations[0] / deviations[1]) < 2.2
    for ds in runs:
        assert "energy_relaxation_landing_zone" in ds.attrs["model_processes"]
        assert abs(float(ds["mass_balance_error"])) < 1e-12
        assert abs(float(ds["translation_speed"]) / (4.2667e-5 / 0.2) - 1) < 1e-10


def test_fit_leaves_the_funnel_out_by_default() -> None:
    """`heapflow fit` without --exclude leaves out the file's scene's funnel radius (0 for a point source)."""
    from heapflow.cli import _funnel_radius_of

    assert _funnel_radius_of(steady_profile(glass(0.005))) == 0.005
    assert _funnel_radius_of(steady_profile(load_scene("lead-beads"))) == 0.0
    assert _funnel_radius_of(steady_profile(glass(0.005)).drop_attrs()) == 0.0  # no scene: nothing left out
