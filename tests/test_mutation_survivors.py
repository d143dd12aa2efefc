"""Tests that kill three mutants the rest of the suite let through (issue 19), each against a reference
computed here, independently of the code it checks.

* the open edge's slope at the last face (processes.py, numpy and numba kernels): against the flow law
  applied by hand to a plane surface that meets the floor at the edge;
* the constant of BDF2's local error estimate (numerics/bdf2.py): against the true local error of one
  step of ``y' = lambda y`` from exact past values;
* the fit's standard errors (analysis/fitting.py): two-sided, against the observed spread of the
  estimates over noise draws of a hand-written profile.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr

from heapflow import fit_profile, load_scene
from heapflow.model import HeapModel
from heapflow.numerics import bdf2


def test_open_edge_face_has_the_slope_of_a_surface_meeting_the_floor_at_the_edge() -> None:
    """The open edge puts ``h = 0`` at ``x = L``, half a cell beyond the last centre, so the last face's slope
    is ``h_{N-1} / (dx / 2)``.  On a plane ``h = S (L - x)`` that is S, as on every other face, and the edge flux
    is the flow law's ``D (S - g/delta) phi(h_{N-1})``.  Both right-hand sides (numpy and numba) must give the
    last cell's height rate, the heap's total and the last face's energy rate computed here by hand."""
    scene = load_scene("lead-beads", {"cell.boundary": "open"})
    model = HeapModel.from_scene(scene)
    n, dx, length = model.domain.n, model.domain.dx, model.domain.length
    mobility = scene.dynamics.mobility
    delta, r, u, v = (
        scene.material.jump_length,
        scene.material.restitution,
        scene.material.trap_energy,
        scene.dynamics.grain_speed,
    )
    floor = delta  # the flow's floor layer is one jump length (HeapModel.from_scene)
    slope = 1.0
    h = slope * (length - (np.arange(n) + 0.5) * dx)  # h_{N-1} = S dx / 2 = 0.5 mm: inside the floor layer
    g = np.full(n, 0.25 * slope * delta)  # critical slope S / 4: excess 0.75 S, far beyond the smoothing 1e-4
    e = np.full(n, u)
    state = np.stack((h, e, g))

    def floor_step(height: float) -> float:  # phi: 0 on a bare floor, 1 above one floor layer, C1 between
        y = min(height / floor, 1.0)
        return y * y * (3.0 - 2.0 * y)

    q_edge = mobility * (slope - g[-1] / delta) * floor_step(h[-1])
    q_last_interior = mobility * (slope - g[-2] / delta) * floor_step(h[-2])
    dh_last = -(q_edge - q_last_interior) / dx
    total = model.source_flux - q_edge  # sum_c dh_c/dt dx: the interior fluxes cancel
    # energy on the last face: (v/delta)[-delta de/dxi + ((r-1)(e_N + e_{N-1}) + r delta (s_N + s_{N-1})) / 2],
    # with e uniform and s_N = s_{N-1} = S
    de_last = (v / delta) * ((r - 1.0) * u + r * delta * slope)

    # Error estimate: each reference is a few products and one difference of quantities of similar size,
    # so code and hand arithmetic differ only by round-off.  Measured 1.1e-15 (dh_last), 1.6e-15 (total)
    # and 2.0e-15 (de_last) relative, alike in both kernels; tolerance 5e-15.  The mutant with the edge
    # slope halved makes the edge's excess slope 0.25 S instead of 0.75 S (q_edge a third) and de_last 0.46
    # of the hand value.
    rel = 5e-15
    for rate in (model.evolution_rate(state, 0.0), model.make_evolution_rate()(state, 0.0)):
        assert rate[0][-1] == pytest.approx(dh_last, rel=rel, abs=0)
        assert rate[0].sum() * dx == pytest.approx(total, rel=rel, abs=0)
        assert rate[1][-1] == pytest.approx(de_last, rel=rel, abs=0)


def test_bdf2_local_error_estimate_on_linear_decay_matches_the_true_local_error() -> None:
    """One step of ``y' = lambda y`` from exact values at ``t, t - h1, t - h1 - h2``: the true local error is
    ``z - exp(lambda (t + h))``, ``z`` the step's exact solution (the formula is linear).  To leading order it
    is ``L = h^3 (1+w)^2 / (6 w (1+2w)) y'''`` (2/9 h^3 y''' at equal steps), and the predictor, the parabola
    through the three states, misses ``y(t + h)`` by ``P = h (h+h1)(h+h1+h2) y''' / 6``, so the estimate
    ``C (z - z_p)`` with ``C = L / P = h (h+h1) / ((2h+h1)(h+h1+h2))`` is ``C (L + P) = (1 + C) L``: the true
    error times 1 + C (11/9 at equal steps; a conservative estimate, the predictor's miss counting the
    corrector's own error too).  Backward Euler's (the second step) likewise: ``L = h^2 y''/2``, the line's miss
    ``h (h+h1) y''/2``, ``C = h / (h+h1)``.  The predictor itself is checked against a hand-built parabola."""
    lam = -1.0
    cases = [  # (h, h1, h2): equal steps, a doubled step, a halved one, an uneven history
        (1e-2, 1e-2, 1e-2),
        (2e-2, 1e-2, 1e-2),
        (1e-2, 2e-2, 1e-2),
        (1e-2, 1e-2, 2e-2),
        (5e-3, 1e-2, 5e-3),
    ]
    ws = bdf2.workspace(1, 1, 1, 0, 0)
    for history in (2, 1):
        for h, h1, h2 in cases:
            t = 0.3
            times = np.array([t, t - h1, t - h1 - h2])
            ws.y[0], ws.y1[0], ws.y2[0] = np.exp(lam * times)
            step_factor = bdf2.predict(h, h1, h2, history, ws)
            # the formula z - base = step_factor lambda z, by hand (docs/model.md, "Time stepping")
            if history == 2:
                w = h / h1
                a1, a2, c = (1 + w) ** 2 / (1 + 2 * w), w * w / (1 + 2 * w), h * (1 + w) / (1 + 2 * w)
                nodes = times
                const = h * (h + h1) / ((2 * h + h1) * (h + h1 + h2))
            else:
                a1, a2, c = 1.0, 0.0, h
                nodes = times[:2]
                const = h / (h + h1)
            base = a1 * ws.y[0] - a2 * ws.y1[0]
            # the same few operations: measured equal to the last bit; tolerance about 5 ulps
            assert step_factor == pytest.approx(c, rel=1e-15, abs=0)
            assert ws.base[0] == pytest.approx(base, rel=1e-15, abs=0)
            # the predictor: the Lagrange polynomial through the nodes, at t + h
            values = np.exp(lam * nodes)
            predicted = sum(
                values[i] * math.prod((t + h - nodes[k]) / (nodes[i] - nodes[k]) for k in range(nodes.size) if k != i)
                for i in range(nodes.size)
            )
            z = base / (1.0 - c * lam)
            miss = z - predicted  # 2e-7 to 4e-6 (BDF2), 4e-5 to 4e-4 (Euler)
            # the code's and this predictor differ by round-off in y (up to 1.3e-15 absolute): measured at most
            # 3.5e-10 of the miss; tolerance 1e-9
            assert abs(ws.zp[0] - predicted) < 1e-9 * abs(miss)
            ws.z[0] = z
            err, order = bdf2.local_error(h, h1, h2, history, ws, 0, 0, 0.0, 1.0)  # rtol 0, atol 1: err = |d|
            assert order == history
            true_error = abs(z - math.exp(lam * (t + h)))
            # Error estimate: the ratio is (1 + C) up to the next order's terms, O(|lambda| h) relative.
            # Measured |ratio / (1 + C) - 1| from 0.007 (|lambda| h = 0.005) to 0.017 (BDF2) and 0.018 (Euler) at
            # |lambda| h = 0.02; tolerance 0.05.  The mutant with BDF2's C quartered gives 0.25 (1 + C), off by 0.75.
            ratio = err / true_error
            assert ratio / (1.0 + const) == pytest.approx(1.0, abs=0.05), (history, h, h1, h2, ratio)


def test_fit_standard_errors_match_the_observed_spread_two_sided() -> None:
    """Over N noise draws of a hand-written profile ``A - theta x - theta xi exp(-x/xi)`` (the paper's form,
    not fitting's own), the mean reported standard error of each parameter over the standard deviation of
    its estimates lies between 0.8 and 1.25: an error twice too large (or half) fails, as coverage alone
    could not show.  Also, the estimates centre on the truth."""
    x = np.linspace(0.0005, 0.1995, 200)
    truth = {"amplitude": 0.05, "theta_c": 0.54, "xi": 0.012}
    a, theta, xi = truth["amplitude"], truth["theta_c"], truth["xi"]
    profile = a - theta * x - theta * xi * np.exp(-x / xi)
    # noise 1e-4 m, 1e-3 of the relief: 2e-4 let one draw in 300 look like a 1 % dip (MIN_DIP), which moves
    # the fit's origin; the ratio below does not depend on the noise's size
    draws = 300
    rng = np.random.default_rng(2)
    noisy = profile + rng.normal(0.0, 1e-4, (draws, x.size))
    fit = fit_profile(xr.DataArray(noisy, dims=("draw", "x"), coords={"x": x, "distance": ("x", x)}))
    assert np.all(fit["dip_depth"].values == 0.0) and np.all(fit["fit_points"].values == x.size)
    for name, value in truth.items():
        estimates = fit[name].values
        spread = float(np.std(estimates, ddof=1))
        ratio = float(np.mean(fit[f"{name}_stderr"].values)) / spread
        # Error estimate: the ratio's own sampling error is about 1/sqrt(2 N) = 0.041 for N = 300 (measured:
        # 0.905 to 1.088 over 20 seeds x 3 parameters; 1.004 to 1.023 for this seed), so the band [0.8, 1.25]
        # is 5 sigma either side of 1; doubled errors give about 2.0.
        assert 0.8 < ratio < 1.25, (name, ratio)
        # the mean estimate is within 4 of its standard errors, spread / sqrt(N), of the truth
        # (measured |z| <= 0.84 for this seed, at most 2.84 over those 20 seeds)
        assert abs(float(np.mean(estimates)) - value) < 4 * spread / math.sqrt(draws), name
