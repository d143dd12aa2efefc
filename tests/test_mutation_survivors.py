"""Tests that kill three mutants the rest of the suite let through (issue 19), each against a reference
computed here, independently of the code it checks.

* the open edge's slope at the last face (processes.py, numpy and numba kernels): against the flow law
  applied by hand to a plane surface that meets the floor at the edge;
* the constant of BDF2's local error estimate (numerics/bdf2.py): against the true local error of one
  step of ``y' = lambda y`` from exact past values;
* the fit's standard errors (analysis/fitting.py): two-sided, against the observed spread of the
  estimates over noise draws of a hand-written profile.

And the survivors of the sampled cosmic-ray runs (docs/mutation.md, which names the test that now
kills each beside its mutation, as the mutation driver found it): the process dataclasses'
immutability and the landing zone's shares; in the BDF2 loop the open cell's volume balance at every
snapshot, Newton's iteration count, Armijo's condition at every accepted update, the counters against
the calls they name, keep_volume with a zero interior residual, the next Newton correction after a
converged solve and the step retried after a rejection; the oscillating fit's linear-prediction guess,
its point counts, a negative fitted wavelength and the exponential fit's start (analysis/fitting.py);
the translation fit on exact series; the automaton's generator, noise amplitude and written grid; the
sink's overwrite default, reopen of a finished run, checkpoint schedule and partial files of another
scene; the steady model's degenerate regime and a funnel whose landing zone settles.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from heapflow import fit_profile, load_scene, run
from heapflow.analysis.fitting import _prony
from heapflow.analysis.translation import fit_translation
from heapflow.engines.automaton import NOISE, AutomatonEngine, _next_random, pour
from heapflow.model import HeapModel, processes
from heapflow.numerics import bdf2, norms
from heapflow.numerics.banded import band_solve
from heapflow.numerics.jacobian import HALF_BAND, band_limits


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
            err, order = bdf2.local_error(h, h1, h2, history, ws, 0, 0, 0.0, 1.0, 0)  # rtol 0, atol 1, RMS: err = |d|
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


# --------------------------------------------------------------------------
# heapflow/model/processes.py
# --------------------------------------------------------------------------


def test_every_process_dataclass_is_immutable() -> None:
    """The processes are values, frozen dataclasses: setting a field raises FrozenInstanceError, for every
    dataclass of the module, and on the processes of a model built from a scene."""
    classes = [
        cls
        for _, cls in inspect.getmembers(processes, inspect.isclass)
        if cls.__module__ == processes.__name__ and dataclasses.is_dataclass(cls)
    ]
    assert len(classes) >= 12  # EnergyRelaxation ... OpenEdge: all twelve that processes.py defines
    for cls in classes:
        blank = object.__new__(cls)  # no __init__ needed: a frozen class refuses every setattr
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(blank, dataclasses.fields(cls)[0].name if dataclasses.fields(cls) else "extra", 1.0)
    model = HeapModel.from_scene(load_scene("lead-beads", {"cell.boundary": "open"}))
    assert isinstance(model.energy, processes.EnergyRelaxation)
    for process in model.processes:
        fields = dataclasses.fields(process)
        if fields:
            with pytest.raises(dataclasses.FrozenInstanceError):
                setattr(process, fields[0].name, getattr(process, fields[0].name))


# --------------------------------------------------------------------------
# heapflow/numerics/bdf2.py: the open cell's outflow and Newton's stop
# --------------------------------------------------------------------------

SNAPSHOTS = np.arange(1, 21) * 0.05  # s: the outflow starts near 0.25 s; by 1 s 0.72 of the inflow has left


@pytest.fixture(scope="module")
def open_loop() -> dict:
    """The compiled BDF2 loop itself on an open lead-beads cell of 20 cells, called once a snapshot
    up to 1 s (as py-pde's tracker calls it): the heights and the drained volume at each t_end, and the
    counters at the end, in the RMS norm (Newton's stop below is derived in it).  0.2 s warm."""
    model = HeapModel.from_scene(load_scene("lead-beads", {"cell.boundary": "open", "numerics.nx": 20}))
    params = model.compiled_params()
    state = model.initial_state()
    nf, n = state.shape
    kl, ku = band_limits(model)
    ws = bdf2.workspace(nf, n, min(HALF_BAND, nf * n - 1), kl, ku)
    loop, counts = bdf2.new_loop_state(0.0, 1e-6), bdf2.new_counts()
    w, dx = float(model.source_flux), float(model.domain.dx)
    constant = model.affine_energy_and_closure  # as the engine passes it
    heights, drained = [state[0].copy()], [0.0]
    for t_end in SNAPSHOTS:
        status = bdf2.integrate(
            state, float(t_end), params, 1e-6, 1e-9, 10**6, False, kl, ku, ws, loop, counts, w, dx, norms.RMS, constant
        )
        assert status == bdf2.OK
        heights.append(state[0].copy())
        drained.append(float(loop["drained_out"][0]))
    return {
        "w": w,
        "dx": dx,
        "heights": np.array(heights),
        "drained": np.array(drained),
        "counts": {name: int(counts[name][0]) for name in bdf2.COUNTERS},
    }


def test_open_cell_drained_volume_closes_the_balance_at_every_snapshot(open_loop: dict) -> None:
    """Inflow = outflow + storage at each t_end the loop is stopped at: ``W t - Q(t) - (A(t) - A(0))`` with
    the heap's area A summed here from the heights handed back and W t the source's known inflow; Q is the
    loop's drained volume at t_end (the parabola through its last three values, as the state's).

    Error estimate: BDF2 integrates W t exactly, the loop takes Newton's residual volume off the interior
    (keep_volume) and both A and Q come from one interpolant, so the gap is round-off: measured at most
    1.4e-15 of W t over the 20 snapshots; tolerance 5e-15.  Mutants: the removed volume with
    ``+ step_factor f`` (keep_volume) gives 2.0 of W t; Q at t_end by the line instead of the parabola
    (``loop.history < 2``) gives up to 5.8e-5 of W t where the outflow turns on (0.3 to 0.5 s): the
    line's miss ``s (s + h) Q'' / 2``, of the size of the local error the tolerance rtol = 1e-6 admits
    over a few steps, far above round-off."""
    w, dx = open_loop["w"], open_loop["dx"]
    t = np.concatenate(([0.0], SNAPSHOTS))
    area = open_loop["heights"].sum(axis=1) * dx
    gap = w * t - open_loop["drained"] - (area - area[0])
    assert np.all(np.abs(gap[1:]) <= 5e-15 * w * t[1:]), np.max(np.abs(gap[1:]) / (w * t[1:]))
    # the balance is not trivially met by an empty edge: a good part of the inflow has left by 1 s (0.72)
    assert open_loop["drained"][-1] > 0.5 * w * t[-1]


def test_newton_stops_by_its_convergence_rate(open_loop: dict) -> None:
    """Newton stops once the remaining correction, estimated from the rate ``theta = |d_k| / |d_{k-1}|`` as
    ``|d_k| theta / (1 - theta)``, is below NEWTON_TOL = 0.03 (in the error norm), not only once an update
    is itself below it.  On this run the first update is the predictor's miss, ``err / C`` with C = 2/9 at
    equal steps: typically 3 to 5.  With the height rows of the Jacobian taken at each predictor Newton
    contracts fast: with d_1 = 4.5 the rate test passes at k = 2 for any theta below 0.078
    (``4.5 theta^2 / (1 - theta) <= 0.03``), while the plain test ``4.5 theta^(k-1) <= 0.03`` needs k = 3
    unless theta is below 0.0067.  So the rate stop makes most solves end at k = 2 and without it most end
    at k = 3: bound 2.4 a solve (solves = accepted steps + rejected ones + Newton failures).  Measured: 246
    over 127 solves, 1.94; the mutant that disables the rate stop (``dprev < 0.0``) 356, 2.80."""
    counts = open_loop["counts"]
    solves = counts["steps"] + counts["error_rejections"] + counts["newton_failures"]
    assert counts["steps"] > 100  # the transient is stepped, not jumped over
    assert counts["newton_iterations"] <= 2.4 * solves, (counts["newton_iterations"], solves)


# --------------------------------------------------------------------------
# heapflow/analysis/fitting.py: the oscillating fit's linear-prediction guess
# --------------------------------------------------------------------------


def damped_cosine(x: np.ndarray, xi: float, wavelength: float, phase: float) -> np.ndarray:
    """``A - theta_c x + B exp(-x/xi) cos(2 pi x / wavelength + phase)``, written out here."""
    return 0.03 - 0.5 * x + 2e-3 * np.exp(-x / xi) * np.cos(2 * np.pi * x / wavelength + phase)


def test_prony_recovers_a_damped_cosine_from_six_points_and_none_below() -> None:
    """On uniform points the second difference of a damped cosine plus a line is exactly ``Re(c z^k)``,
    ``z = exp((-1/xi + 2 pi i / wavelength) dx)``, which obeys ``d_{k+2} = p d_{k+1} + q d_k``: from 6 points
    (4 second differences, 2 equations for p, q) the guess is exact up to round-off.  Error estimate: the
    heights' round-off, eps max|y|, in second differences of rms size |d2| (the line cancels, the decay
    shrinks them): measured errors of 0.3 to 2.1 times eps max|y| / rms|d2| (1.3e-15 at 6 points to 4.8e-13
    at 40, xi and wavelength alike); tolerance 5 times that estimate.
    With 5 points (one equation) there is no guess; nor for a growing oscillation, |z| > 1.

    Mutants: ``d2.size < 5`` gives None at 6 points; ``0 < -q >= 1`` None for every decaying one;
    ``-dx + log`` and ``not dx / log`` a wrong xi (``dx + 2.3`` and False); ``d2.size < 3`` a guess from
    5 points, where the profile below (phase chosen so that the middle second difference is 0) makes the
    one equation's minimum-norm solution p = 0, q = -|z|^2 the exact one."""
    xi, wavelength = 0.02, 0.05
    for n in (6, 7, 12, 40):
        x = np.linspace(0.0, 0.08, n)
        y = damped_cosine(x, xi, wavelength, 0.4)
        rel = 5 * np.finfo(float).eps * np.abs(y).max() / np.sqrt(np.mean(np.diff(y, 2) ** 2))
        guess = _prony(x, y)
        assert guess is not None, n
        assert guess[0] == pytest.approx(xi, rel=rel, abs=0), n
        assert guess[1] == pytest.approx(wavelength, rel=rel, abs=0), n
    # growing (xi < 0: |z| > 1): not a heap's tail, no guess
    x = np.linspace(0.0, 0.08, 12)
    assert _prony(x, damped_cosine(x, -0.05, wavelength, 0.4)) is None
    # 5 points, 3 second differences: too few; the phase makes d2[1] = 0 and the quarter wavelength
    # 4 dx makes d2[2] = -|z|^2 d2[0], so a solver of the single equation would find z exactly
    x = np.linspace(0.0, 0.08, 5)
    dx = x[1] - x[0]
    env = np.exp(-x / xi)
    k = 2 * np.pi / (4 * dx)
    dc, ds = np.diff(env * np.cos(k * x), 2), np.diff(env * np.sin(k * x), 2)
    phase = math.atan2(dc[1], ds[1])  # cos(kx + phase) = cos(phase) cos(kx) - sin(phase) sin(kx)
    y = damped_cosine(x, xi, 4 * dx, phase)
    assert abs(np.diff(y, 2)[1]) < 1e-15  # the construction: the middle second difference vanishes
    assert _prony(x, y) is None


def test_oscillating_fit_on_seven_points_recovers_the_profile() -> None:
    """7 points are enough for the oscillating form's 6 parameters: an exact damped cosine on 7 points is
    fitted (the guess is exact, above) and its parameters come back.  Error estimate: from the exact start
    curve_fit has only round-off to remove: measured 1.1e-16 (A, theta_c) to 4.0e-15 (phase) relative;
    tolerance 2e-14.  The mutant ``x.size < 8`` refuses the 7-point profile (ValueError)."""
    xi, wavelength, phase = 0.02, 0.05, 0.4
    x = np.linspace(0.0, 0.06, 7)
    profile = xr.DataArray(damped_cosine(x, xi, wavelength, phase), dims="x", coords={"x": x, "distance": ("x", x)})
    fit = fit_profile(profile, form="oscillating")
    assert fit.attrs["fit_form"] == "oscillating" and float(fit["fit_points"]) == 7
    expected = {"amplitude": 0.03, "theta_c": 0.5, "xi": xi, "wavelength": wavelength}
    for name, value in expected.items():
        assert float(fit[name]) == pytest.approx(value, rel=2e-14, abs=0), name
    assert float(fit["oscillation_amplitude"]) == pytest.approx(2e-3, rel=2e-14, abs=0)
    assert float(fit["oscillation_phase"]) == pytest.approx(phase, rel=2e-14, abs=0)


# --------------------------------------------------------------------------
# heapflow/analysis/translation.py
# --------------------------------------------------------------------------


def translating(times: np.ndarray, shape: np.ndarray, speed: float) -> xr.DataArray:
    """``h(t, x) = H(x) + c t`` exactly (H a hand-written shape)."""
    x = np.linspace(0.0, 0.2, shape.size)
    return xr.DataArray(shape[None, :] + speed * times[:, None], dims=("t", "x"), coords={"t": times, "x": x})


def test_translation_fit_on_an_exact_translation() -> None:
    """h = H(x) + c t, c known: the fitted speed is c and the residual (max |h - H - c t| over the relief) is
    round-off, for a window of exactly two snapshots too.  Error estimate: heights of 0.05 m carry round-off
    of 7e-18 m, 1.2e-15 of the relief 0.006 m: measured at most 2.3e-15 (residual), 1.2e-15 of the relief
    (shape) and 3.1e-15 (speed, relative); tolerances 1e-14, 5e-15 and 1e-14.
    Mutants: ``window.sizes["t"] < 3`` refuses the two snapshots; ``base + speed + window["t"]`` gives a
    residual of about t / relief = 80 to 4000."""
    speed = 5e-5  # m/s, the closed cell's W / width
    x = np.linspace(0.0, 0.2, 41)
    shape = 0.05 - 0.06 * np.abs(x - 0.1)  # a tent: relief 0.006 m
    relief = float(shape.max() - shape.min())
    for times in (np.array([1.0, 25.0]), np.linspace(10.0, 50.0, 10)):
        fit = fit_translation(translating(times, shape, speed))
        assert fit.snapshots == times.size
        assert fit.speed == pytest.approx(speed, rel=1e-14, abs=0)
        assert fit.residual <= 1e-14, fit.residual
        np.testing.assert_allclose(fit.shape.values, shape - shape.mean(), rtol=0, atol=5e-15 * relief)
    with pytest.raises(ValueError, match="at least two snapshots"):
        fit_translation(translating(np.array([1.0]), shape, speed))


def test_translation_fit_of_a_flat_layer_has_no_relief_to_divide_by() -> None:
    """A level layer rising uniformly, h = c t, has a co-moving shape of relief 0: the residual is then the
    misfit itself (m), round-off (measured 4.3e-19 m, one ulp of the heights of 2.5e-3 m; tolerance 2e-18 m,
    under 5 ulps; speed: measured 2.2e-16 relative, tolerance 1e-15), not a division by zero.
    The mutant ``relief >= 0`` divides by the zero relief (ZeroDivisionError)."""
    speed = 5e-5
    fit = fit_translation(translating(np.linspace(10.0, 50.0, 5), np.zeros(20), speed))
    assert float(fit.shape.max() - fit.shape.min()) == 0.0
    assert fit.speed == pytest.approx(speed, rel=1e-15, abs=0)
    assert 0.0 <= fit.residual <= 2e-18


# --------------------------------------------------------------------------
# heapflow/engines/automaton.py
# --------------------------------------------------------------------------

MASK = 2**64 - 1


def xorshift64star(state: int) -> tuple[int, float]:
    """One draw of xorshift64* as the module documents it (shifts 12, 25, 27; multiplier
    2685821657736338717; the top 53 bits of the product as a float in [0, 1)), in Python ints."""
    x = state
    x ^= x >> 12
    x ^= (x << 25) & MASK
    x ^= x >> 27
    return x, (((x * 2685821657736338717) & MASK) >> 11) / 2.0**53


def splitmix64(seed: int) -> int:
    z = (seed + 0x9E3779B97F4A7C15) & MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
    return z ^ (z >> 31)


def test_generator_is_xorshift64star_from_a_splitmix_seed() -> None:
    """The first draws of a seeded stream, exactly: the state from_scene makes (splitmix64 of
    automaton.seed) and 20 draws of the compiled generator against the hand-written ones (the same
    integer operations; a float of 53 bits is exact).  The mutant ``x - 2685821657736338717`` changes
    every draw."""
    from heapflow.engines.automaton import Automaton

    for seed in (1, 7, 2**40 + 3):
        auto = Automaton.from_scene(load_scene("lead-beads", {"engine": "automaton", "automaton.seed": seed}))
        state = splitmix64(seed)
        assert int(auto.rng[0]) == state
        rng = auto.rng.copy()
        for _ in range(20):
            state, expected = xorshift64star(state)
            assert _next_random(rng) == expected
            assert int(rng[0]) == state


def hand_side_pour(columns: int, grains: int, state: int, amplitude: float) -> list[int]:
    """The side pour with threshold noise, written out from the module's rules: each grain lands on column
    0 with e0 = 4 and moves right; a jump to the next column arrives with ``r (e + h_c - h_next)`` (r = 1/2,
    steps of 1) and is made only if that is at least ``u (1 + amplitude (2 U - 1))``, u = 1, U a fresh draw
    of the generator; a grain against the wall stops."""
    heights = [0] * columns
    for _ in range(grains):
        c, e = 0, 4.0
        while True:
            if c + 1 >= columns:
                heights[c] += 1
                break
            arrival = 0.5 * (e + (heights[c] - heights[c + 1]) * 1.0)
            state, u = xorshift64star(state)
            if arrival < 1.0 * (1.0 + amplitude * (2.0 * u - 1.0)):
                heights[c] += 1
                break
            e, c = arrival, c + 1
    return heights


def test_threshold_noise_amplitude_is_the_eighth_parameter() -> None:
    """``params = (e0, r, u, step, centre, open_edge, noise, amplitude)``: the pour with threshold noise
    against the hand-written one, grain for grain, with the amplitude in params[7].  A ninth entry, set to
    the other amplitude, must not matter: with params[7] = 0.3 and params[8] = 0 the pour is the noisy
    one, with params[7] = 0 and params[8] = 0.3 the noiseless one (which differs: checked).  The mutant
    ``amplitude = params[8]`` swaps them."""
    columns, grains, seed_state = 6, 300, 0x1234_5678_9ABC_DEF1
    noisy = hand_side_pour(columns, grains, seed_state, 0.3)
    quiet = hand_side_pour(columns, grains, seed_state, 0.0)
    assert noisy != quiet and sum(noisy) == sum(quiet) == grains
    for amplitude, other, expected in ((0.3, 0.0, noisy), (0.0, 0.3, quiet)):
        params = np.array([4.0, 0.5, 1.0, 1.0, 0.0, 0.0, float(NOISE["threshold"]), amplitude, other])
        heights = np.zeros(columns, dtype=np.int64)
        counts = np.zeros(3, dtype=np.int64)
        pour(heights, grains, np.array([seed_state], dtype=np.uint64), params, counts)
        assert heights.tolist() == expected, (amplitude, other)


def test_automaton_output_grid_is_the_columns_of_the_jump_length(tmp_path) -> None:
    """The written x: column centres ``(i + 1/2) delta`` over ``columns = width / delta`` columns, so the
    grid spans the cell (measured exact, 0 difference; tolerance 1e-16 m, 4 ulps of 0.2 m, for another
    platform's rounding of (i + 1/2) width / columns).  The mutant
    ``width = columns + delta`` puts the centres 1 m apart."""
    scene = load_scene("lead-beads", {"engine": "automaton", "automaton.grains": 400, "automaton.snapshot_every": 200})
    delta = scene.material.jump_length
    columns = round(scene.cell.width / delta)
    assert AutomatonEngine(scene).grid.width == pytest.approx(columns * delta, rel=1e-15, abs=0)
    run(scene, tmp_path / "auto.nc")
    with xr.open_dataset(tmp_path / "auto.nc") as ds:
        x = ds["x"].values
    assert x.size == columns
    np.testing.assert_allclose(x, (np.arange(columns) + 0.5) * delta, rtol=0, atol=1e-16)
    assert x[-1] + 0.5 * delta == pytest.approx(scene.cell.width, rel=0, abs=1e-16)


@pytest.mark.parametrize("dx", [2.5e-3, 0.7, 3.0])
def test_landing_zone_shares_are_the_overlap_of_each_interval_with_the_footprint(dx: float) -> None:
    """A funnel's footprint [0, radius) split over the face intervals [j dx, (j + 1) dx]: each share is
    the interval's overlap with it over dx, written here by hand interval by interval.  The numpy
    ``shares`` and the scalar ``footprint_share`` (the kernels' twin) both give it.  dx = 0.7 and 3 m
    cover cells wider than a metre, where ``(j + 1) / dx`` and ``(j + 1) * dx`` differ (below 1 m the
    two agree once clipped by the radius).  Overlaps are sums and differences of a few multiples of
    dx: exact to a few ulps of dx, so 1e-12 relative."""
    radius = 4.3 * dx
    zone = processes.LandingZoneRelaxation(
        restitution=0.5, jump_length=1e-3, grain_speed=1.0, jump_growth=0.0, radius=radius
    )
    n = 8
    by_hand = np.array([max(0.0, min((j + 1) * dx, radius) - max(j * dx, 0.0)) / dx for j in range(n)])
    np.testing.assert_allclose(zone.shares(n, dx), by_hand, rtol=0, atol=1e-12)
    np.testing.assert_allclose([processes.footprint_share(j, dx, radius) for j in range(n)], by_hand, atol=1e-12)
    assert by_hand.sum() == pytest.approx(radius / dx, rel=1e-12)  # the whole footprint, once


# --------------------------------------------------------------------------
# heapflow/io/sink.py: the checksummed partial file's refusals, checkpoint schedule and counter
# --------------------------------------------------------------------------

SINK_SCENE = {"numerics.nx": 20, "numerics.t_end": 300.0}


def sink_parts(overrides: dict | None = None) -> tuple:
    """A small scene's sink arguments: ``(scene, attrs, grid, names, state_shape)``."""
    from heapflow.engines import make_engine
    from heapflow.io import global_attributes

    scene = load_scene("lead-beads", {**SINK_SCENE, **(overrides or {})})
    engine = make_engine(scene)
    return scene, global_attributes(scene, "t", "run"), engine.grid, engine.names, engine.state_shape


def test_a_sink_on_an_existing_output_is_refused_unless_overwrite_is_given(tmp_path) -> None:
    """``SnapshotFile``'s ``overwrite`` is False by default (the driver always passes it; nothing else did):
    a sink on an output that exists is refused in one line naming ``overwrite=True``, and neither the file
    nor its folder is touched (no partial file made).  The mutant ``overwrite: bool = True`` makes the sink."""
    from heapflow.io import OutputFileError, SnapshotFile

    _, attrs, grid, names, shape = sink_parts()
    path = tmp_path / "run.nc"
    path.write_bytes(b"someone else's result")
    with pytest.raises(OutputFileError) as refused:
        SnapshotFile(path, attrs, grid, names, shape)
    message = str(refused.value)
    assert len(message.splitlines()) == 1 and "exists; pass overwrite=True to replace it" in message, message
    assert path.read_bytes() == b"someone else's result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.nc"]  # no .part, no lock, no checkpoint


def finished_with_leftover(tmp_path, monkeypatch: pytest.MonkeyPatch):
    """A run killed between the rename of its final file and the removal of its partial file (the
    ``renamed`` fault point, raised here instead of SIGKILL): FILE finished, ``FILE.part`` and the
    checkpoint beside it.  Returns ``(path, scene_toml, state_shape)``."""
    from heapflow.io import sink as sink_module
    from heapflow.io.sink import checkpoint_path

    scene, attrs, _, _, shape = sink_parts()
    path = tmp_path / "run.nc"

    def killed(name: str, index: int | None = None) -> None:
        if name == "renamed":
            raise SystemExit("killed after the rename")

    with monkeypatch.context() as patch:
        patch.setattr(sink_module, "fault_point", killed)
        with pytest.raises(SystemExit):
            run(scene, path)
    assert path.is_file() and (tmp_path / "run.nc.part").is_file() and checkpoint_path(path).is_file()
    with xr.open_dataset(path) as ds:  # the finished file: the run product, no model state
        assert ds.attrs["product"] == "run" and "model_state" not in ds.variables
    return path, attrs["scene"], shape


def test_reopen_of_a_finished_run_with_a_leftover_part_refuses_and_removes_it(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``SnapshotFile.reopen`` (the public reopen; ``resume`` checks the finished file before it) on a finished
    run of this scene whose partial file was left beside it: refused, saying the run is finished, and the
    leftover partial file and checkpoint removed; the finished file is kept as it was.  The mutant
    ``not self.path.is_file() and ...`` reopens the leftover partial file for appending instead."""
    from heapflow.io import OutputFileError, SnapshotFile
    from heapflow.io.sink import checkpoint_path

    path, scene_toml, shape = finished_with_leftover(tmp_path, monkeypatch)
    finished = path.read_bytes()
    with pytest.raises(OutputFileError) as refused:
        SnapshotFile.reopen(path, scene_toml, shape)
    message = str(refused.value)
    assert len(message.splitlines()) == 1, message
    assert "resume=True: " in message and "'run.nc' is a finished run; there is nothing to resume" in message.replace(
        str(tmp_path) + "/", ""
    )
    assert "removed the leftover" in message
    assert not (tmp_path / "run.nc.part").exists() and not checkpoint_path(path).exists()
    assert path.read_bytes() == finished


def recorded_checkpoint_points(monkeypatch: pytest.MonkeyPatch) -> list[int | None]:
    """The indices the sink passes to its ``checkpoint-written`` fault point from now on, in order."""
    from heapflow.io import sink as sink_module

    calls: list[int | None] = []

    def record(name: str, index: int | None = None) -> None:
        if name == "checkpoint-written":
            calls.append(index)

    monkeypatch.setattr(sink_module, "fault_point", record)
    return calls


def recording_sink(tmp_path, monkeypatch: pytest.MonkeyPatch, clock: list[float]):
    """A sink whose clock is ``clock[0]`` and whose ``checkpoint-written`` fault points are recorded."""
    from heapflow.io import SnapshotFile
    from heapflow.io import sink as sink_module

    _, attrs, grid, names, shape = sink_parts()
    calls = recorded_checkpoint_points(monkeypatch)
    monkeypatch.setattr(sink_module, "time", type("Clock", (), {"monotonic": staticmethod(lambda: clock[0])}))
    sink = SnapshotFile(tmp_path / "run.nc", attrs, grid, names, shape)
    fields = {name: (0.0 if name in sink_module.TIME_SERIES else np.zeros(grid.nx)) for name in names}
    return sink, fields, np.zeros(shape), calls


def test_a_checkpoint_is_written_once_checkpoint_seconds_have_passed_not_later(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The documented schedule, "written at once if none was written for CHECKPOINT_SECONDS": with the sink's
    clock set by hand (whole seconds, so the differences are exact), a record exactly CHECKPOINT_SECONDS
    after the last checkpoint writes one, a record half of it later does not (it stays pending), and the
    checkpoint file holds the record it was written at.  The mutant ``> CHECKPOINT_SECONDS`` skips the
    record at exactly 1 s (in a real run a monotonic difference of exactly 1.0 s is all but impossible,
    so only this clock shows the boundary)."""
    from heapflow.io import sink as sink_module
    from heapflow.io.sink import CHECKPOINT_SECONDS, checkpoint_path

    assert CHECKPOINT_SECONDS == 1.0
    clock = [100.0]
    sink, fields, state, calls = recording_sink(tmp_path, monkeypatch, clock)

    def stored_record() -> int:
        with np.load(checkpoint_path(tmp_path / "run.nc")) as stored:
            return int(stored["record"])

    try:
        schedule = [(100.0, [0], 0), (101.0, [0, 1], 1), (101.5, [0, 1], 1), (102.0, [0, 1, 2], 3)]
        for k, (now, written, record) in enumerate(schedule):
            clock[0] = now
            sink.append(float(k), fields, state, lambda k=k: {"step": np.array([float(k)])})
            assert calls == written, (now, calls)
            assert stored_record() == record, now
    finally:
        sink.abandon("test over")
    assert sink_module.CHECKPOINT_SECONDS == 1.0


def test_checkpoint_written_fault_points_count_the_checkpoints_from_zero(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The ``checkpoint-written@k`` fault point is at the process's k-th checkpoint, counted from 0
    (heapflow/io/faults.py): with CHECKPOINT_SECONDS = 0 every snapshot of a run writes one, so the indices
    passed are 0, 1, 2, ... one per checkpoint renamed into place (counted by wrapping ``os.replace``)
    and one per snapshot of the finished file.  The mutant ``_checkpoints_written += 0`` passes 0 each time."""
    import os

    from heapflow.io import sink as sink_module
    from heapflow.io.sink import checkpoint_path

    scene, *_ = sink_parts()
    path = tmp_path / "run.nc"
    calls = recorded_checkpoint_points(monkeypatch)
    renamed: list[str] = []
    replace = os.replace

    def counting(src, dst, **kwargs) -> None:
        if str(dst) == str(checkpoint_path(path)):
            renamed.append(str(src))
        replace(src, dst, **kwargs)

    monkeypatch.setattr(sink_module, "CHECKPOINT_SECONDS", 0.0)
    monkeypatch.setattr(os, "replace", counting)
    ds = run(scene, path)
    assert ds.sizes["t"] >= 3
    assert len(renamed) == ds.sizes["t"]
    assert calls == list(range(len(renamed)))


def test_resume_starts_over_only_a_part_of_this_scene_with_no_snapshot(tmp_path) -> None:
    """``--resume`` on a partial file that holds no snapshot (created, killed before its first record: the
    ``part-created`` phase) starts the run afresh when it is this scene's (a new partial file, renamed into
    place: another inode), and refuses it, untouched, when it was written for another scene, whether that
    scene's TOML sorts before this one's or after it.  The mutant ``getncattr("scene") >= scene_toml``
    takes this scene's for another's (reopened in place, not started afresh) and starts over another
    scene's whose TOML sorts before."""
    from heapflow.io import OutputFileError, SnapshotFile

    _, attrs, grid, names, shape = sink_parts()
    this = attrs["scene"]
    before, after = (sink_parts({"numerics.nx": nx})[1] for nx in (10, 30))
    assert before["scene"] < this < after["scene"]  # "nx = 10" < "nx = 20" < "nx = 30", the rest equal
    path, part = tmp_path / "run.nc", tmp_path / "run.nc.part"
    for other in (before, after):
        SnapshotFile(path, {**attrs, "scene": other["scene"]}, grid, names, shape, overwrite=True).close()
        written = part.read_bytes()
        with pytest.raises(OutputFileError, match="was written for another scene; give that scene"):
            SnapshotFile.resume(path, attrs, grid, names, shape)
        assert part.read_bytes() == written and not path.exists()
    SnapshotFile(path, attrs, grid, names, shape, overwrite=True).close()
    inode = part.stat().st_ino
    sink = SnapshotFile.resume(path, attrs, grid, names, shape)
    assert sink is not None
    try:
        assert sink.count == 0 and part.stat().st_ino != inode  # made anew, not the old file reopened
    finally:
        sink.abandon("test over")


# --------------------------------------------------------------------------
# heapflow/analysis/fitting.py: the exponential fit's start, the oscillating fit's point count and sign
# --------------------------------------------------------------------------


def test_exponential_start_is_the_outer_halfs_straight_line() -> None:
    """On ``y = A - theta x + B exp(-x/xi)`` (the paper's form, B = -theta xi) with xi a twentieth of the range,
    the start of the exponential fit is the least-squares line of the outer half of the points (x beyond
    the middle of the range: the last 20 of 40, written out here by the normal equations), and xi a tenth
    of the range.  On the outer half the exponential is at most eps = |B| exp(-x_mid/xi) (4.5e-5 |B|), so
    that line is the tail's to within (triangle inequality on the normal equations, r_i the exponential at
    x_i, |r_i| <= eps): |d theta| <= eps sum|x_i - xbar| / sum (x_i - xbar)^2 and |dA| <= eps + xbar |d theta|.
    Measured: 1.0e-6 and 8.9e-8 against those bounds 6.7e-6 and 6.2e-7 (a bound, not an estimate: the
    exponential is near eps only at the first outer points).  Against the hand line: 7.8e-16 (slope) and
    2.0e-15 (intercept) relative, the round-off of two different least-squares solutions of 20 points;
    tolerance 5e-15.  The mutant ``(x.min() / x.max()) / 2`` fits the line to every point (x.min() = 0),
    the exponential's 0.0025 at x = 0 included: theta off by 8.2e-3, a thousand times the bound."""
    from heapflow.analysis.fitting import _exponential_start

    amplitude, theta, xi = 0.03, 0.5, 0.005
    x = np.linspace(0.0, 0.1, 40)
    b = -theta * xi
    y = amplitude - theta * x + b * np.exp(-x / xi)
    xo, yo = x[20:], y[20:]  # the outer half: x_19 < 0.05 < x_20
    xbar = xo.mean()
    slope = np.sum((xo - xbar) * (yo - yo.mean())) / np.sum((xo - xbar) ** 2)
    intercept = yo.mean() - slope * xbar
    amp0, theta0, xi0 = _exponential_start(x, y)
    assert theta0 == pytest.approx(-slope, rel=5e-15, abs=0)
    assert amp0 == pytest.approx(intercept, rel=5e-15, abs=0)
    assert xi0 == pytest.approx(0.1 / 10, rel=1e-15, abs=0)
    eps = abs(b) * math.exp(-0.05 / xi)
    d_theta = eps * np.sum(np.abs(xo - xbar)) / np.sum((xo - xbar) ** 2)
    assert abs(theta0 - theta) <= d_theta
    assert abs(amp0 - amplitude) <= eps + xbar * d_theta


def test_oscillating_fit_refuses_six_points() -> None:
    """The oscillating form has 6 parameters: 6 points (an exact damped cosine, decreasing, so no dip moves the
    origin) are refused in one line, as documented; 7 are fitted (above).  The mutant ``x.size < 6`` fits them."""
    x = np.linspace(0.0, 0.05, 6)
    profile = xr.DataArray(damped_cosine(x, 0.02, 0.05, 0.4), dims="x", coords={"x": x, "distance": ("x", x)})
    assert np.all(np.diff(profile.values) < 0)
    with pytest.raises(ValueError) as refused:
        fit_profile(profile, form="oscillating")
    assert str(refused.value) == "fit_profile: only 6 points for the oscillating form's 6 parameters; need at least 7"


def test_oscillating_fit_reports_a_negative_fitted_wavelength_as_the_positive_one(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``c cos(k x) + s sin(k x)`` with ``k = 2 pi / wavelength`` is the same curve for (-wavelength, -s):
    the optimiser may end at a negative wavelength.  Here it is made to (curve_fit started from the mirror
    image of the fit's own start: the same curve, exact on a hand-written damped cosine, so it stays
    there, 9 points over 0.08 m), and the fit must still report the positive wavelength, the hand profile's
    phase and amplitude, and the same curve.  Error estimate: from an exact start only round-off moves:
    measured 0 (A, theta_c) to 6.7e-16 (B) relative, as without the mirror; tolerance 2e-15 (the phase's is
    below).  On the curve:
    the parameters' round-off times their terms (B 2e-3 m x 6.7e-16) plus half an ulp of the 0.03 m heights,
    about 3e-18 m (measured 0 at 8 points, 8.6e-20 m at one); tolerance 1e-17 m.  The mutant
    ``wavelength = ~wavelength`` is a TypeError on a float."""
    from heapflow.analysis import fitting

    real = fitting._curve_fit
    ended: list[float] = []

    def mirrored(f, x, y, p0):
        a, theta_c, xi, wavelength, c, s = p0
        popt, pcov, err = real(f, x, y, (a, theta_c, xi, -wavelength, c, -s))
        ended.append(float(popt[3]))
        return popt, pcov, err

    monkeypatch.setattr(fitting, "_curve_fit", mirrored)
    xi, wavelength, phase = 0.02, 0.05, 0.4
    x = np.linspace(0.0, 0.08, 9)
    y = damped_cosine(x, xi, wavelength, phase)
    fit = fit_profile(xr.DataArray(y, dims="x", coords={"x": x, "distance": ("x", x)}), form="oscillating")
    assert ended and ended[0] == pytest.approx(-wavelength, rel=2e-15, abs=0)  # the optimiser ended negative
    expected = {"amplitude": 0.03, "theta_c": 0.5, "xi": xi, "wavelength": wavelength, "oscillation_amplitude": 2e-3}
    for name, value in expected.items():
        assert float(fit[name]) == pytest.approx(value, rel=2e-15, abs=0), name
    # the phase is atan2(-s, c) of the linear coefficients c, s (size B): their round-off is that of the
    # heights, eps max|y| (0.03 m), over B = 2e-3 m, so the phase's is a few eps max|y| / B = 3.3e-15 each
    # (measured 0 on one machine, 4.2e-15 on another); tolerance 10 eps max|y| / B = 3.3e-14 rad
    phase_tol = 10 * np.finfo(float).eps * float(np.abs(y).max()) / 2e-3
    assert float(fit["oscillation_phase"]) == pytest.approx(phase, rel=0, abs=phase_tol)
    np.testing.assert_allclose(fitting.fitted_curve(fit, x), y, rtol=0, atol=1e-17)


# --------------------------------------------------------------------------
# heapflow/numerics/bdf2.py: the line search, the loop's counters, keep_volume's uniform fallback
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def watched_loop() -> dict:
    """A walled lead-beads run of 10 cells (nx = 20) to 10 s at rtol = 1e-3, atol = 1e-6: steps long enough
    (up to seconds) for full Newton updates across the flow law's ramp to overshoot.  The loop and Newton run
    as their Python functions (``py_func``; every kernel they call stays compiled, so the numbers are the
    compiled loop's), with the functions they call watched: each ``copy(zt, z)`` (an accepted update: the
    scaled residual before and after it, computed here with the numpy model's rates, and its ``alpha``), and
    the calls of ``evolution_rate``, ``band`` (with the evaluations it reports) and ``factor_shifted``.  The
    same run by the compiled loop gives its counters.  0.1 s warm."""
    model = HeapModel.from_scene(load_scene("lead-beads", {"numerics.nx": 20}))
    params = model.compiled_params()
    nf, n = model.initial_state().shape
    kl, ku = band_limits(model)
    w, dx = float(model.source_flux), float(model.domain.dx)
    # the path of a nonlinear jump law (whole Jacobians in Newton's slow iterations), which every counter counts;
    # the constant rows' path: tests/test_implicit.py::test_constant_energy_rows_need_no_differenced_jacobian
    constant = False
    rtol, atol, t_end = 1e-3, 1e-6, 10.0
    ws = bdf2.workspace(nf, n, min(HALF_BAND, nf * n - 1), kl, ku)
    context: dict = {}
    updates = []  # (|R| before, |R| after, alpha) of each accepted update
    calls = {"evolution_rate": 0, "band": 0, "band_evaluations": 0, "factor_shifted": 0, "height_jacobian": 0}
    compiled = {
        name: getattr(bdf2, name)
        for name in ("newton", "copy", "evolution_rate", "band", "factor_shifted", "height_jacobian")
    }

    def scaled_residual(z: np.ndarray) -> float:
        rates = model.evolution_rate(z.reshape(n, nf).T.copy(), context["t"]).T.reshape(-1)
        residual = z - ws.base - context["step_factor"] * rates
        return math.sqrt(np.mean((residual / (atol + rtol * np.maximum(np.abs(ws.y), np.abs(z)))) ** 2))

    def newton(params_, t, step_factor, *args):
        context.update(t=t, step_factor=step_factor)
        return getattr(compiled["newton"], "py_func", compiled["newton"])(params_, t, step_factor, *args)

    def copy(source, target):
        if source is ws.zt and target is ws.z:
            i = int(np.argmax(np.abs(ws.d)))
            updates.append((scaled_residual(ws.z), scaled_residual(ws.zt), (ws.zt[i] - ws.z[i]) / ws.d[i]))
        compiled["copy"](source, target)

    def evolution_rate(*args):
        calls["evolution_rate"] += 1
        return compiled["evolution_rate"](*args)

    def band(*args):
        calls["band"] += 1
        evaluations = compiled["band"](*args)
        calls["band_evaluations"] += evaluations
        return evaluations

    def factor_shifted(*args):
        calls["factor_shifted"] += 1
        return compiled["factor_shifted"](*args)

    def height_jacobian(*args):
        calls["height_jacobian"] += 1
        return compiled["height_jacobian"](*args)

    state = model.initial_state()
    loop, counts = bdf2.new_loop_state(0.0, 1e-6), bdf2.new_counts()
    with pytest.MonkeyPatch.context() as patch:
        for name, spy in (
            ("newton", newton),
            ("copy", copy),
            ("evolution_rate", evolution_rate),
            ("band", band),
            ("factor_shifted", factor_shifted),
            ("height_jacobian", height_jacobian),
        ):
            patch.setattr(bdf2, name, spy)
        integrate = getattr(bdf2.integrate, "py_func", bdf2.integrate)
        assert (
            integrate(state, t_end, params, rtol, atol, 10**6, True, kl, ku, ws, loop, counts, w, dx, 1, constant)
            == bdf2.OK
        )
    watched = {name: int(counts[name][0]) for name in bdf2.COUNTERS}
    state = model.initial_state()
    ws = bdf2.workspace(nf, n, min(HALF_BAND, nf * n - 1), kl, ku)
    loop, counts = bdf2.new_loop_state(0.0, 1e-6), bdf2.new_counts()
    assert (
        bdf2.integrate(state, t_end, params, rtol, atol, 10**6, True, kl, ku, ws, loop, counts, w, dx, 1, constant)
        == bdf2.OK
    )
    return {
        "kl": kl,
        "ku": ku,
        "updates": np.array(updates),
        "calls": calls,
        "watched": watched,
        "counts": {name: int(counts[name][0]) for name in bdf2.COUNTERS},
    }


def test_every_accepted_newton_update_decreases_the_scaled_residual_by_armijos_factor(watched_loop: dict) -> None:
    """The line search's guarantee (Armijo): an update of Newton's iterate is taken, at ``z + alpha d`` with
    ``alpha`` the first of 1, 1/2, 1/4, ... that passes, only if the scaled residual falls by the factor
    ``1 - 1e-4 alpha``: ``|R(z + alpha d)| <= (1 - 1e-4 alpha) |R(z)|``, ``R(z) = z - base - step_factor f(z)``
    and ``|.|`` the error norm (RMS of ``R / (atol + rtol max(|y|, |z|))``), here with the numpy model's rates.

    Measured: 37 accepted updates, 1 of them backtracked (alpha = 1/2, where the full update would raise the
    residual), the largest ratio 0.940, at least 0.06 inside Armijo's bound.  Error
    estimate: these residual norms and the loop's own (``scaled_rms`` of ``ws.res`` and ``ws.rest``) differ by
    at most 2.3e-16 relative (measured), so the ratio is the loop's to 5e-16; tolerance 2e-15.  The mutants
    ``math.isfinite(rtn) or ...`` and ``(1.0 / 1e-4 * alpha) * rnorm`` take every full update, the one that
    raises the residual too (measured before the height rows were taken at every predictor, 2026-12-15: 13 of
    76 accepted updates raised the residual, up to 2.8 times)."""
    before, after, alpha = watched_loop["updates"].T
    bound = (1.0 - 1e-4 * alpha) * before * (1.0 + 2e-15)
    assert np.all(after <= bound), np.max(after / before)
    assert before.size > 20 and np.any(alpha < 0.75)  # the line search was needed: some update backtracked


def test_loop_counters_count_the_calls_they_name(watched_loop: dict) -> None:
    """Each counter against the calls counted from outside the loop: ``jacobians`` the calls of ``band``
    (the start's, Newton's refreshes and those after a Newton failure), ``factorisations`` those of
    ``factor_shifted``, ``rhs_evaluations`` the direct calls of ``evolution_rate`` plus the evaluations ``band``
    reports, each ``kl + ku + 2`` (the coloured differences' ``kl + ku + 1`` perturbed states and the base
    point, numerics/jacobian.py); and the compiled loop's counters on the same run equal these.  Also the
    counters' own bookkeeping: every rate evaluation outside ``band`` is one of Newton's (one at the
    predictor, one a line-search trial or taken update), so in a walled cell (no keep_volume)
    ``rhs_evaluations >= 1 + (kl + ku + 2) jacobians + solves + newton_iterations - newton_not_finite``, the
    excess being the line search's extra trials; ``height_jacobians`` the calls of ``height_jacobian`` (one at
    each predictor, one at each slow iteration).  All exact integers (measured: 28 steps, 2 Jacobians, 33
    height rows, 34 factorisations, 61 iterations, 115 evaluations, an excess of 1: the update backtracked
    once, above).  The mutant that counts the start's Jacobian twice (``counts.jacobians += 2``) gives 3 for 2
    calls."""
    kl, ku, calls, counts = watched_loop["kl"], watched_loop["ku"], watched_loop["calls"], watched_loop["counts"]
    assert watched_loop["watched"] == counts  # the watched Python loop is the compiled one
    assert calls["band"] > 1 and calls["band_evaluations"] == (kl + ku + 2) * calls["band"]
    assert counts["jacobians"] == calls["band"]
    assert counts["factorisations"] == calls["factor_shifted"]
    # the height rows alone: one at every predictor (every solve) and one at each slow Newton iteration
    # (band writes its own height rows inside its compiled code, not through this name)
    assert counts["height_jacobians"] == calls["height_jacobian"] >= counts["steps"]
    assert counts["rhs_evaluations"] == calls["evolution_rate"] + calls["band_evaluations"]
    solves = counts["steps"] + counts["error_rejections"] + counts["newton_failures"]
    excess = counts["rhs_evaluations"] - (
        1 + (kl + ku + 2) * counts["jacobians"] + solves + counts["newton_iterations"] - counts["newton_not_finite"]
    )
    # alpha = 2^-k (k extra trials), measured as (zt - z) / d: to round-off, so k is rounded
    extra_trials = int(np.sum(np.rint(-np.log2(watched_loop["updates"][:, 2]))))
    assert excess >= extra_trials > 0, (excess, extra_trials)


def test_keep_volume_spreads_the_volume_evenly_when_the_interior_residual_is_zero() -> None:
    """keep_volume (called directly: the compiled function, on a workspace built here) takes the residual's
    height volume ``V = sum_c R_h``, ``R = z - base - step_factor f``, off the heights three cells in from
    each edge, in proportion to the residual there; where that residual is exactly zero in every interior
    cell (and not in the edge cells), uniformly: each of the ``n - 6`` interior heights falls by
    ``V / (n - 6)``.  Checked against the definition on an open cell of n = 10 cells (4 interior): the heights'
    sum falls by V (the sum over cells before minus after), each interior height by V / 4, the edge cells and
    the other fields are untouched, and ``fz`` is the numpy model's rates at the new state (the other kernel).

    Error estimate: heights of 1e-3 m have an ulp of 2.2e-19 m, 6e-13 of the shift V / 4 = 3.5e-7 m, and
    their sum (1e-2 m) one of 1.7e-18 m, 1.2e-12 of V = 1.4e-6 m: measured 3.1e-13 (each cell) and 9.3e-13
    (the sum); tolerances 1e-12 and 3e-12.  The rates: both kernels do the same arithmetic, measured
    identical; tolerance 5e-15 of the largest rate (a few ulps).  The mutants ``cells = n - 2 / margin`` and
    ``n - 2 + margin`` divide V by 9.33 and 11 instead of 4: shifts of 0.43 and 0.36 of V / 4, and a sum
    that falls by that fraction of V."""
    model = HeapModel.from_scene(load_scene("lead-beads", {"cell.boundary": "open", "numerics.nx": 20}))
    params = model.compiled_params()
    state = model.initial_state()
    nf, n = state.shape
    margin = 3
    kl, ku = band_limits(model)
    ws = bdf2.workspace(nf, n, min(HALF_BAND, nf * n - 1), kl, ku)
    state[0] = 1e-3 * (1.0 + 0.01 * np.arange(n))  # a gentle heap, far below the critical slope
    y = np.ascontiguousarray(state.T).reshape(-1)  # interleaved: y[nf c + k] = state[k, c]
    edge_residual = np.zeros(n)
    edge_residual[:margin] = [1e-7, 2e-7, 3e-7]
    edge_residual[n - margin :] = [4e-7, 2.5e-7, 1.5e-7]
    step_factor = 0.0125
    ws.z[:] = y
    ws.fz[:] = 0.0
    ws.base[:] = y
    ws.base[0::nf] = y[0::nf] - edge_residual  # R_h = edge_residual up to the subtraction's round-off
    residual = ws.z - ws.base - step_factor * ws.fz
    assert np.all(residual[0::nf][margin : n - margin] == 0.0) and np.all(residual[0::nf][:margin] != 0.0)
    volume = float(np.sum(residual[0::nf]))
    before = ws.z.copy()
    assert bdf2.keep_volume(params, 0.5, step_factor, ws) == 1
    after = ws.z.copy()
    heights_before, heights_after = before[0::nf], after[0::nf]
    assert np.sum(heights_before) - np.sum(heights_after) == pytest.approx(volume, rel=3e-12, abs=0)
    np.testing.assert_allclose(
        heights_before[margin : n - margin] - heights_after[margin : n - margin],
        volume / (n - 2 * margin),
        rtol=1e-12,
        atol=0,
    )
    np.testing.assert_array_equal(heights_after[:margin], heights_before[:margin])
    np.testing.assert_array_equal(heights_after[n - margin :], heights_before[n - margin :])
    for k in range(1, nf):
        np.testing.assert_array_equal(after[k::nf], before[k::nf])
    rates = model.evolution_rate(after.reshape(n, nf).T.copy(), 0.5)
    np.testing.assert_allclose(ws.fz.reshape(n, nf).T, rates, rtol=0, atol=5e-15 * np.max(np.abs(rates)))


def test_a_profile_with_one_nan_is_refused_naming_one_height() -> None:
    """One non-finite height: "1 non-finite height", singular; two: "2 non-finite heights"."""
    x = np.linspace(0.0, 0.1, 21)
    for bad, word in ((1, "height "), (2, "heights ")):
        h = 0.03 - 0.5 * x
        h[3 : 3 + bad] = np.nan
        with pytest.raises(ValueError, match=f"holds {bad} non-finite {word}"):
            fit_profile(xr.DataArray(h, dims="x", coords={"x": x, "distance": ("x", x)}))


def test_auto_keeps_the_papers_form_when_the_oscillating_one_only_fits_the_noise() -> None:
    """The paper's form written by hand plus noise of 2 % of the relief, no regime given: the exponential
    fit's misfit is about 2 % (measured 1.65-2.06 %, above MAX_MISFIT = 1 %), so auto tries the damped
    oscillation; with two more parameters it fits the noise a little better but cannot halve the misfit,
    and auto keeps the paper's form in every draw (8 of 8; a rule that took any better fit switches in 7
    of them)."""
    x = np.linspace(0.0, 0.1, 81)
    clean = 0.03 - 0.5 * x - 0.5 * 0.008 * np.exp(-x / 0.008)
    for seed in range(8):
        noisy = clean + 0.02 * np.ptp(clean) * np.random.default_rng(seed).standard_normal(x.size)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the misfit above 1 %: a FitWarning, expected here
            fit = fit_profile(xr.DataArray(noisy, dims="x", coords={"x": x, "distance": ("x", x)}))
        assert float(fit["fit_misfit"]) > 0.01, seed  # so the oscillating form was tried
        assert fit.attrs["fit_form"] == "exponential", seed


@pytest.mark.parametrize("restitution", [0.2, 0.5, 0.9])
def test_the_degenerate_regime_is_a_discriminant_within_rounding_of_m_squared(restitution: float) -> None:
    """``regime`` is degenerate when ``|q^2| <= 8 eps m^2`` (m = (r - 1) / 2, the eigenvalues' mean):
    the discriminant ``m^2 - r Gamma`` is a difference of numbers of size m^2, so its rounding is a few
    eps m^2.  Gamma is chosen here to put q^2 at 2 eps m^2 (degenerate) and at 32 eps m^2 (real), and
    the same on the complex side; with m^2 = 0.16, 0.0625 and 0.0025 the bound is tied to m^2, not 1 /
    m^2 (which would be 50 to 160 000 times larger)."""
    from heapflow import SteadyModel

    eps = np.finfo(float).eps
    m2 = ((restitution - 1) / 2) ** 2
    for k, expected in ((2, "degenerate"), (-2, "degenerate"), (32, "real"), (-32, "complex")):
        gamma = (m2 - k * eps * m2) / restitution  # q^2 = m^2 - r Gamma = k eps m^2, to rounding
        model = SteadyModel(restitution, 1.08e-3, 2.0e-3, gamma, 0.05)
        q2 = model.discriminant
        assert abs(q2 - k * eps * m2) <= 1.5 * eps * m2, (k, q2 / (eps * m2))  # Gamma's rounding, a few ulp
        assert model.regime == expected, (restitution, k, q2 / (eps * m2))


def test_a_funnel_whose_landing_zone_reaches_the_fixed_point_continues_it_beyond() -> None:
    """A funnel 1 m wide with grains dropped from the trap energy (Z0 = u): they land at the fixed point's
    energy, so the landing zone itself settles at (u, gamma_inf) within its first 60 decay lengths
    (xi_+ = 1.4 cm) and is continued as its far field to the funnel's edge, where the rest of the profile
    starts from the state the continuation hands over.  The whole profile against integrating on without
    the continuation: the integration's own error (rtol 1e-12 over some 70 decay lengths of each part:
    bounded by 1e-10 of the relief, as the point source's far-field test measures 2.4e-12 over 200)."""
    from heapflow.model import steady as steady_module
    from heapflow.model import steady_model

    scene = load_scene(
        "lead-beads", {"cell.width": 2.5, "source.radius": 1.0, "source.drop_height": 1.08e-3, "numerics.nx": 20}
    )
    model = steady_model(scene)
    x = np.linspace(0.0, 1.2, 601)
    continued = model.solve(x)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(steady_module, "FAR_FIELD_DECAYS", 1e9)
        integrated = model.solve(x)
    relief = float(np.ptp(integrated["height"]))
    assert relief > 0.1  # a real heap over the 1.2 m, not a flat layer
    assert float(np.abs(continued["height"] - integrated["height"]).max()) < 1e-10 * relief


# --------------------------------------------------------------------------
# heapflow/numerics/bdf2.py: what Newton returns as converged, the step retried after an error-test rejection
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rejecting_loop() -> dict:
    """The walled lead-beads run of ``watched_loop`` (nx = 20, rtol = 1e-3, atol = 1e-6), to 2 s from a first
    step of 0.3 s, far too large: the error test rejects it twice and one backward-Euler step after (3 of 14
    solves; the run from 1e-6 s has none), and the first Newton solves start from a predictor far off.  The
    Python loop and Newton (``py_func``; the kernels compiled), watched: each step tried (``predict``'s
    ``h``); after each Newton solve that returns converged, one more Newton correction from the returned
    iterate computed here, the residual ``z - base - step_factor f(z)`` with the numpy model's rates solved
    with the loop's factors of ``I - step_factor J`` (``band_solve``), its size in the error norm; and each
    local error, the loop's beside one recomputed here (the predictor's miss times C written out, or the
    first step's ``h (f(z) - f(y)) / 2`` with the numpy rates, filtered by the factors).  In the RMS norm
    (``norms.RMS``), the one written out here.  0.1 s warm."""
    model = HeapModel.from_scene(load_scene("lead-beads", {"numerics.nx": 20}))
    params = model.compiled_params()
    nf, n = model.initial_state().shape
    kl, ku = band_limits(model)
    w, dx = float(model.source_flux), float(model.domain.dx)
    constant = model.affine_energy_and_closure  # as the engine passes it
    rtol, atol, t_end, first_step = 1e-3, 1e-6, 2.0, 0.3
    ws = bdf2.workspace(nf, n, min(HALF_BAND, nf * n - 1), kl, ku)
    compiled = {name: getattr(bdf2, name) for name in ("newton", "predict", "local_error")}
    context: dict = {}
    tried, corrections, errors = [], [], []  # h; scaled size of the next correction; (tried index, err, ...)

    def rates(v: np.ndarray, t: float) -> np.ndarray:
        return model.evolution_rate(v.reshape(n, nf).T.copy(), t).T.reshape(-1)

    def norm(v: np.ndarray) -> float:  # the error norm, written out
        return math.sqrt(np.mean((v / (atol + rtol * np.maximum(np.abs(ws.y), np.abs(ws.z)))) ** 2))

    def predict(h, *args):
        tried.append(h)
        return compiled["predict"](h, *args)

    def newton(params_, t, step_factor, *args):
        context["t"] = t
        converged, iterations, not_finite = getattr(compiled["newton"], "py_func", compiled["newton"])(
            params_, t, step_factor, *args
        )
        if converged:
            d = -(ws.z - ws.base - step_factor * rates(ws.z, t))
            band_solve(ws.ab, kl, ku, ws.ipiv, d)
            corrections.append(norm(d))
        return converged, iterations, not_finite

    def local_error(h, h1, h2, history, *args):
        err, order = compiled["local_error"](h, h1, h2, history, *args)
        if history >= 1:
            c = h * (h + h1) / ((2 * h + h1) * (h + h1 + h2)) if history >= 2 else h / (h + h1)
            d = c * (ws.z - ws.zp)
        else:
            d = 0.5 * h * (rates(ws.z, context["t"]) - rates(ws.y, context["t"] - h))
            band_solve(ws.ab, kl, ku, ws.ipiv, d)
        errors.append((len(tried) - 1, h, err, order, norm(d)))
        return err, order

    state = model.initial_state()
    loop, counts = bdf2.new_loop_state(0.0, first_step), bdf2.new_counts()
    with pytest.MonkeyPatch.context() as patch:
        for name, spy in (("newton", newton), ("predict", predict), ("local_error", local_error)):
            patch.setattr(bdf2, name, spy)
        integrate = getattr(bdf2.integrate, "py_func", bdf2.integrate)
        status = integrate(
            state, t_end, params, rtol, atol, 10**6, True, kl, ku, ws, loop, counts, w, dx, norms.RMS, constant
        )
        assert status == bdf2.OK
    return {
        "tried": np.array(tried),
        "corrections": np.array(corrections),
        "errors": np.array(errors),
        "counts": {name: int(counts[name][0]) for name in bdf2.COUNTERS},
    }


def test_every_converged_newton_solve_leaves_a_next_correction_within_newtons_tolerance(rejecting_loop: dict) -> None:
    """Newton returns converged only when the iterate solves the step's equation to its tolerance: one more
    correction from it, with the loop's own factors and the numpy model's residual, is at most about
    NEWTON_TOL = 0.03 in the error norm.  Derivation: at the rate stop the remaining error is bounded by
    ``|d| theta / (1 - theta) <= NEWTON_TOL`` and the next correction is ``theta |d| <= (1 - theta) NEWTON_TOL``;
    at the plain stop (``alpha |d| <= NEWTON_TOL``, or an update already below it) the next is ``theta'``
    times the last, ``theta' < 1`` while Newton contracts (kept Jacobians that contract by less than 1/2 are
    refreshed).  So the bound is NEWTON_TOL up to a contraction near 1; tolerance 2 NEWTON_TOL = 0.06.
    Measured: 14 converged solves, the next correction at most 0.040.  The mutant ``alpha / dnorm <= NEWTON_TOL``
    returns right after a correction of 33 alpha or more: here the first solves' next corrections are 404 and 2.7."""
    corrections = rejecting_loop["corrections"]
    counts = rejecting_loop["counts"]
    assert corrections.size == counts["steps"] + counts["error_rejections"]  # every solve converged
    assert np.all(corrections <= 2 * bdf2.NEWTON_TOL), np.max(corrections)


def test_a_rejected_step_is_retried_at_the_step_its_error_calls_for(rejecting_loop: dict) -> None:
    """After the error test rejects a step ``h`` of local error ``err > 1`` (order p), the next step tried is
    ``h max(0.2, 0.9 err^(-1/(p+1)))``, with err recomputed here (the estimate's own accuracy is tested above,
    against the true local error; here the rule).  Measured: 3 rejections, err = 3.38, 1.32 and 1.99 (all
    backward-Euler steps: p = 1), the retries 0.490, 0.782 and 0.638 of h; the recomputed err equals
    the loop's to 3.3e-16 relative over all 14 estimates (exactly at these three), which moves the ratio by half
    that (the root): tolerance 2e-15.  The
    mutant with the exponent ``not 1.0 / (order + 1)`` (= 0) retries at 0.9 h whatever the error."""
    tried = rejecting_loop["tried"]
    rejected = [row for row in rejecting_loop["errors"] if row[2] > 1.0]
    assert len(rejected) == rejecting_loop["counts"]["error_rejections"] >= 2
    for index, h, err, order, recomputed in rejected:
        assert recomputed == pytest.approx(err, rel=2e-15, abs=0)  # the loop's err is the one recomputed
        expected = h * max(0.2, 0.9 * recomputed ** (-1.0 / (order + 1)))
        assert tried[int(index) + 1] == pytest.approx(expected, rel=2e-15, abs=0), (h, err, tried[int(index) + 1] / h)


def test_the_relief_a_fit_needs_grows_with_the_profiles_level() -> None:
    """A level surface has no theta_c to fit: the relief needed is the larger of 1e-9 of the extent and
    1e-10 of the level (a million roundings of the level).  A ramp of 5e-9 m over 0.1 m at a level of
    100 m is refused, naming the 1e-08 m it needs (1e-10 of 100 m, above 1e-9 x 0.1 m); at a level of
    1 cm the same ramp is 50 times the 1e-10 m needed, and it is fitted."""
    x = np.linspace(0.0, 0.1, 41)
    ramp = -5e-8 * x  # 5e-9 m of relief over the 0.1 m
    with pytest.raises(ValueError, match=r"at a level of 100 m; at least 1e-08 m needed"):
        fit_profile(xr.DataArray(100.0 + ramp, dims="x", coords={"x": x, "distance": ("x", x)}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a straight ramp: xi below the spacing, a FitWarning, expected
        fit = fit_profile(xr.DataArray(0.01 + ramp, dims="x", coords={"x": x, "distance": ("x", x)}))
    assert float(fit["theta_c"]) == pytest.approx(5e-8, rel=5e-9)  # measured 1.3e-9: the optimiser's tolerance


@pytest.mark.parametrize("distance", [-0.01, float("nan"), float("inf")])
def test_a_funnels_steady_profile_refuses_a_distance_it_has_no_value_for(distance: float) -> None:
    """A funnel's numerical profile (FunnelModel.solve), as the closed form's: distances are finite and
    >= 0 (the profile is a function of the distance from the source); a negative one, NaN or inf is
    refused, not integrated or returned as NaN."""
    from heapflow.model import steady_model

    model = steady_model(load_scene("glass-beads", {"source.radius": 0.01}))
    assert type(model).__name__ == "FunnelModel"
    with pytest.raises(ValueError, match="distance must be finite and >= 0"):
        model.solve(np.array([0.0, distance, 0.05]))


def test_a_new_partial_file_is_made_durable_in_its_own_folder(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Creating ``FILE.part`` fsyncs the folder that holds it (so that the new name survives a power cut),
    not the working directory: an output in ``tmp/out/`` with the working directory elsewhere."""
    from heapflow.io import SnapshotFile
    from heapflow.io import sink as sink_module

    _, attrs, grid, names, shape = sink_parts()
    synced: list[Path] = []
    real = sink_module.fsync_folder
    monkeypatch.setattr(sink_module, "fsync_folder", lambda folder: synced.append(Path(folder)) or real(folder))
    (tmp_path / "out").mkdir()
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    sink = SnapshotFile(tmp_path / "out" / "run.nc", attrs, grid, names, shape)
    try:
        assert synced and all(folder.resolve() == (tmp_path / "out").resolve() for folder in synced), synced
    finally:
        sink.abandon("test")
        sink.release()


def interrupted_with_one_record(path: Path) -> tuple:
    """``path``'s partial file holding one record, as an interrupted run leaves it; returns the sink's
    ``(attrs, grid, names, state_shape)``."""
    from heapflow.io import SnapshotFile

    _, attrs, grid, names, shape = sink_parts()
    sink = SnapshotFile(path, attrs, grid, names, shape)
    sink.append(0.0, {name: np.zeros(grid.nx) for name in names}, np.zeros(shape))
    sink.abandon("interrupted")
    sink.release()
    return attrs, grid, names, shape


def test_resume_with_another_state_shape_names_both_shapes(tmp_path) -> None:
    """A partial file whose model state is of another grid (written with the scene's cells, resumed
    expecting half as many) is refused on --resume naming the file's shape (fields, cells) and the one
    expected."""
    from heapflow.io import OutputFileError, SnapshotFile

    path = tmp_path / "run.nc"
    attrs, _, _, shape = interrupted_with_one_record(path)
    other = (shape[0], shape[1] // 2)
    with pytest.raises(OutputFileError) as refused:
        SnapshotFile.reopen(path, attrs["scene"], other)
    message = str(refused.value)
    assert f"its model state has shape {tuple(shape)}, not {other}" in message, message


def test_resume_beside_a_file_that_is_not_this_scenes_finished_run_keeps_the_partial_file(tmp_path) -> None:
    """``FILE`` is there but is not a finished run of this scene (another scene's result): --resume must
    not take the interrupted run for finished and remove its partial file; the partial file is kept
    whatever it then says."""
    from heapflow.io import SnapshotFile
    from heapflow.io.sink import partial_path

    path = tmp_path / "run.nc"
    attrs, grid, names, shape = interrupted_with_one_record(path)
    run(load_scene("lead-beads", {**SINK_SCENE, "material.restitution": 0.55}), tmp_path / "other.nc")
    (tmp_path / "other.nc").replace(path)  # another scene's finished run where this one's will go
    before = partial_path(path).read_bytes()
    try:
        resumed = SnapshotFile.resume(path, attrs, grid, names, shape)
    except Exception:  # refused: fine, as long as nothing was removed
        resumed = None
    else:
        assert resumed is not None, "another scene's file taken for this run, finished"
        resumed.abandon("interrupted")
        resumed.release()
    assert partial_path(path).is_file() and partial_path(path).read_bytes()[:64] == before[:64]
