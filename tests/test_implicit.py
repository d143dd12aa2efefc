"""heapflow's compiled BDF2 stepper (heapflow.numerics.bdf2): its banded LU, Newton, invariants and answers."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from pde.solvers import Controller
from pde.trackers.base import TrackerBase

from heapflow import load_scene, run
from heapflow.engines.pde import HeapPDE
from heapflow.engines.pde.bdf2 import BDF2Solver
from heapflow.engines.pde.persistent_bdf import PersistentBDF
from heapflow.engines.pde.trackers import SteadyTranslationTracker
from heapflow.model import HeapModel
from heapflow.numerics.banded import band_lu, band_solve
from heapflow.numerics.errors import StepperError


def _band_storage(a: np.ndarray, kl: int, ku: int) -> np.ndarray:
    """``ab[j, kl + ku + i - j] = a[i, j]`` with room for the fill-in."""
    n = a.shape[0]
    ab = np.zeros((n, 2 * kl + ku + 1))
    for j in range(n):
        for i in range(max(0, j - ku), min(n, j + kl + 1)):
            ab[j, kl + ku + i - j] = a[i, j]
    return ab


@pytest.mark.parametrize(("n", "kl", "ku"), [(1, 0, 0), (7, 2, 3), (40, 11, 11), (33, 5, 1), (12, 11, 11)])
def test_band_lu_solves_like_dense_lapack(n: int, kl: int, ku: int) -> None:
    """Random band matrices whose diagonal is small force row exchanges; the answer must match
    LAPACK's dense solve to a few ulps of the condition number."""
    rng = np.random.default_rng(n + 100 * kl + ku)
    kl, ku = min(kl, n - 1), min(ku, n - 1)
    a = rng.normal(size=(n, n))
    a[np.triu_indices(n, ku + 1)] = 0.0
    a[np.tril_indices(n, -kl - 1)] = 0.0
    a[np.diag_indices(n)] *= 1e-3  # pivoting is needed
    rhs = rng.normal(size=n)
    ab = _band_storage(a, kl, ku)
    ipiv = np.zeros(n, dtype=np.int64)
    assert band_lu(ab, kl, ku, ipiv) == 0
    x = rhs.copy()
    band_solve(ab, kl, ku, ipiv, x)
    expected = sla.solve(a, rhs)
    tolerance = 1e3 * np.finfo(float).eps * np.linalg.cond(a) * np.linalg.norm(expected)
    assert np.linalg.norm(x - expected) < tolerance


def test_band_lu_reports_a_singular_matrix() -> None:
    a = np.diag([1.0, 0.0, 2.0])
    ipiv = np.zeros(3, dtype=np.int64)
    assert band_lu(_band_storage(a, 1, 1), 1, 1, ipiv) == 2


def _solve(scene_overrides: dict, solver_cls: type, t_end: float, interval: float | None = None, **kwargs):  # type: ignore[no-untyped-def]
    scene = load_scene("lead-beads", scene_overrides)
    model = HeapModel.from_scene(scene)
    pde = HeapPDE(model)
    solver = solver_cls(pde, **kwargs)
    trackers = [] if interval is None else [SteadyTranslationTracker(model, interval, 1e-30)]
    state = Controller(solver, t_range=t_end, tracker=trackers).run(pde.make_state())
    return model, solver, state


def test_interrupts_do_not_change_the_trajectory() -> None:
    """The loop steps past an interrupt and hands out its linear interpolant: the steps taken,
    and so the end state, are the same with one interrupt or with a hundred."""
    _, coarse_solver, coarse = _solve({"numerics.nx": 20}, BDF2Solver, 100.0)
    _, fine_solver, fine = _solve({"numerics.nx": 20}, BDF2Solver, 100.0, interval=1.0)
    assert coarse_solver.info["restarts"] == fine_solver.info["restarts"] == 1
    assert fine_solver.info["steps"] == coarse_solver.info["steps"]
    np.testing.assert_array_equal(fine.data, coarse.data)


VARIANTS = {
    "centre-wall": {"numerics.nx": 30},
    "side-open": {"numerics.nx": 9, "source.position": "side", "cell.boundary": "open"},
    "radius-fixed": {"numerics.nx": 24, "source.radius": 0.02, "source.funnel": "fixed"},
    "energy-jumps": {"numerics.nx": 24, "material.jump_law": "energy", "material.jump_growth": 0.2},
    "tiny": {"numerics.nx": 6},
}


CLOSED = {name: over for name, over in VARIANTS.items() if over.get("cell.boundary") != "open"}


@pytest.mark.parametrize("overrides", list(CLOSED.values()), ids=list(CLOSED))
def test_mass_balance(overrides: dict) -> None:
    """Every Newton update solves with a matrix whose height rows' column sums are those of I:
    in a closed cell the volume grows by exactly W t, to round-off: a few eps of the volume per
    step (the sum of the update over the cells), bound 4 eps a step.  (At an open edge grains leave.)"""
    model, solver, state = _solve(overrides, BDF2Solver, 600.0)
    volume = state.data[0].sum() * model.domain.dx
    bound = 4 * np.finfo(float).eps * solver.info["steps"]
    assert abs(volume / (model.source_flux * 600.0) - 1) < bound


@pytest.mark.parametrize("overrides", list(VARIANTS.values()), ids=list(VARIANTS))
def test_band_limits_hold_along_a_run(overrides: dict) -> None:
    """The narrow band that band_limits finds (and the LU and the colouring use) holds every
    nonzero of the full 23-colour Jacobian at states along a run, and the narrow colouring
    gives the same entries as the full one."""
    from heapflow.numerics.jacobian import HALF_BAND, band, band_limits

    model = HeapModel.from_scene(load_scene("lead-beads", overrides))
    kl, ku = band_limits(model)
    params = model.compiled_params()
    states = []

    class Keep(TrackerBase):
        def handle(self, field, t):  # type: ignore[no-untyped-def]
            states.append((t, field.data.copy()))

    pde = HeapPDE(model)
    Controller(BDF2Solver(pde), t_range=300.0, tracker=[Keep(interrupts=30.0)]).run(pde.make_state())
    nf, n = states[0][1].shape
    b = min(HALF_BAND, nf * n - 1)
    offsets = np.arange(-b, b + 1)[:, None]
    for t, state in states:
        full, narrow = np.zeros((2 * b + 1, nf * n)), np.zeros((2 * b + 1, nf * n))
        band(state, float(t), params, b, full, b, b)
        band(state, float(t), params, b, narrow, kl, ku)
        inside = (offsets <= kl) & (offsets >= -ku)
        assert not np.any((full != 0) & ~inside), f"an entry outside the band at t = {t}"
        np.testing.assert_array_equal(narrow, np.where(inside, full, 0.0))


def test_the_differenced_rows_resolve_a_field_that_is_almost_zero() -> None:
    """glass-beads' energy at t = 0 is 2e-18 m on the bare floor: differenced at that scale, the step (3e-29 m)
    fell below the rates' rounding and the energy and closure rows' dependence on the energy came out 0
    instead of -450 and -10 per second, in rows Newton keeps for the whole run (they are affine; a tight run
    then stopped at a floor of 7e-8 W/width instead of translating).  Against central differences with a
    step of 1e-4 of the largest field (exact for these affine rows up to rounding, 1e-11 of the entries), every
    energy and closure entry on the band; bound 1e-3 of the largest entry: the differences' rounding is
    ``eps / STEP`` = 1.5e-5 of the rates' scale (measured 6.3e-5 of the largest entry), the bug's error was 1."""
    from heapflow.model.compiled import evolution_rate
    from heapflow.numerics.jacobian import HALF_BAND, band, band_limits

    model = HeapModel.from_scene(load_scene("glass-beads", {"numerics.nx": 40}))
    params = model.compiled_params()
    state = model.initial_state()
    assert 0.0 < np.max(np.abs(state[1])) < 1e-15  # the energy field is almost zero here
    nf, n = state.shape
    m = nf * n
    kl, ku = band_limits(model)
    b = min(HALF_BAND, m - 1)
    jac = np.zeros((2 * b + 1, m))
    band(state, 0.0, params, b, jac, kl, ku)
    step = 1e-4 * np.max(np.abs(state))
    worst, largest = 0.0, 0.0
    for j in range(m):
        k, c = j % nf, j // nf
        up, down = state.copy(), state.copy()
        up[k, c] += step
        down[k, c] -= step
        column = (evolution_rate(up, 0.0, params) - evolution_rate(down, 0.0, params)) / (2.0 * step)
        for i in range(max(0, j - ku), min(m - 1, j + kl) + 1):
            if i % nf:  # the energy and closure rows (the height rows are analytic)
                exact = column[i % nf, i // nf]
                worst = max(worst, abs(jac[b + i - j, j] - exact))
                largest = max(largest, abs(exact))
    assert largest == pytest.approx(450.0, rel=1e-9)  # (v / delta)(delta / dx + (1 - r) / 2), the diagonal
    assert worst <= 1e-3 * largest, worst / largest


def test_newton_returns_converged_and_iterations() -> None:
    """Newton on one backward-Euler step from the initial state (the heap starting to grow): it converges
    in a few iterations, leaves the solution of z - y = h f(z) in the workspace and counts what it spent."""
    from heapflow.model.compiled import evolution_rate
    from heapflow.numerics import bdf2
    from heapflow.numerics.banded import factor_shifted
    from heapflow.numerics.jacobian import HALF_BAND, band, band_limits

    model = HeapModel.from_scene(load_scene("lead-beads", {"numerics.nx": 20}))
    params = model.compiled_params()
    state = model.initial_state()
    nf, n = state.shape
    kl, ku = band_limits(model)
    b = min(HALF_BAND, nf * n - 1)
    ws = bdf2.workspace(nf, n, b, kl, ku)
    loop, counts = bdf2.new_loop_state(0.0, 0.0), bdf2.new_counts()
    h = 1e-3
    bdf2.interleave(state, ws.y)
    bdf2.interleave(evolution_rate(state, 0.0, params), ws.fy)
    band(state, 0.0, params, b, ws.jac, kl, ku)
    assert bdf2.predict(h, 0.0, 0.0, 0, ws) == h  # backward Euler: step_factor = h, the predictor explicit Euler
    factor_shifted(ws.jac, b, h, ws.ab, kl, ku, ws.ipiv)
    converged, iterations, not_finite = bdf2.newton(
        params,
        h,
        h,
        ws,
        kl,
        ku,
        1e-6,
        1e-9,
        True,
        loop[0],
        counts[0],
        1,
        model.affine_energy_and_closure,
        bdf2.LEFTOVER_SHARE * bdf2.error_factor(h, 0.0, 0.0, 0),  # 0: the first step's estimate is filtered
    )
    assert converged and not not_finite and 1 <= iterations <= 3
    assert counts["rhs_evaluations"][0] >= iterations
    z = np.empty((nf, n))
    bdf2.deinterleave(ws.z, z)
    residual = z - state - h * evolution_rate(z, h, params)
    scale = 1e-9 + 1e-6 * np.maximum(np.abs(state), np.abs(z))
    assert np.sqrt(np.mean((residual / scale) ** 2)) <= bdf2.NEWTON_TOL  # solved to Newton's tolerance
    assert z[0].sum() * model.domain.dx == pytest.approx(model.source_flux * h, rel=1e-12)  # and mass-exact
    np.testing.assert_array_equal(ws.fz, np.ravel(evolution_rate(z, h, params), order="F"))


LOOP_SCRIPT = """
import sys
import numpy as np
from heapflow import load_scene
from heapflow.model import HeapModel
from heapflow.numerics import bdf2
from heapflow.numerics.jacobian import HALF_BAND, band_limits

model = HeapModel.from_scene(load_scene("lead-beads", {"numerics.nx": 12}))
state = model.initial_state()
nf, n = state.shape
kl, ku = band_limits(model)
ws = bdf2.workspace(nf, n, min(HALF_BAND, nf * n - 1), kl, ku)
loop, counts = bdf2.new_loop_state(0.0, 1e-6), bdf2.new_counts()
params = model.compiled_params()
status = bdf2.integrate(
    state, 5.0, params, 1e-6, 1e-9, 10**9, True, kl, ku, ws, loop, counts, 0.0, 1.0, 1, model.affine_energy_and_closure
)
np.savez(sys.argv[1], state=state, counts=counts.view(np.int64), status=status)
"""


def test_the_loop_runs_as_plain_python_with_the_same_numbers(tmp_path) -> None:
    """The kernels, the Jacobian and the BDF2 loop are ordinary Python: with NUMBA_DISABLE_JIT=1 (as for
    coverage) they run uncompiled and give the compiled loop's states and counts, bit for bit."""
    import os
    import subprocess
    import sys

    results = {}
    for jit in ("0", "1"):
        out = tmp_path / f"loop_{jit}.npz"
        env = {**os.environ, "NUMBA_DISABLE_JIT": jit}
        subprocess.run([sys.executable, "-c", LOOP_SCRIPT, str(out)], env=env, check=True, timeout=600)
        results[jit] = np.load(out)
    assert int(results["0"]["status"]) == 0 and results["0"]["counts"][0] > 10  # steps taken
    for key in ("state", "counts", "status"):
        np.testing.assert_array_equal(results["1"][key], results["0"][key])


@pytest.mark.parametrize("error_norm", ["rms", "volume"])
def test_the_transient_error_follows_the_tolerance(error_norm: str) -> None:
    """Against scipy's BDF at rtol 1e-11 (its own error ~1e-12 of the relief), the height at
    t = 200 s (a growing heap, relief 4.5 cm, the front mid-cell) has a global error that follows
    the tolerance, measured in the norm the local error is controlled in: the largest error over the
    relief for rms, the mean error over the mean height for volume.  Measured (nx 40, rtol 1e-5,
    1e-6, 1e-7): rms 6.4e-7, 8.9e-9, 5.8e-9; volume 2.2e-6, 4.3e-8, 9.0e-9 (its largest error 4.9e-6,
    9.4e-8, 2.0e-8: one cell's error counts by its share of the heap).  Bounds: err < 0.2 rtol (rms) and
    < rtol (volume), a factor 3 to 4 above the largest err/rtol; a decade of rtol from 1e-5 buys at least
    a factor 5 (measured 72 and 52).  Below rtol 1e-6 the error reaches a floor of a few 1e-9 of the
    relief (the steps Newton takes at a switch to within one tolerance unit), so the last decade is
    only required not to lose accuracy."""
    case = {"numerics.nx": 40}
    _, _, reference = _solve(case, PersistentBDF, 200.0, rtol=1e-11, atol=1e-14)
    ref = reference.data[0]
    errors = []
    for rtol in (1e-5, 1e-6, 1e-7):
        _, _, state = _solve(case, BDF2Solver, 200.0, rtol=rtol, atol=rtol * 1e-3, error_norm=error_norm)
        miss = np.abs(state.data[0] - ref)
        if error_norm == "rms":
            errors.append(float(np.max(miss) / np.ptp(ref)))
            assert errors[-1] < 0.2 * rtol
        else:
            errors.append(float(np.mean(miss) / np.mean(np.abs(ref))))
            assert errors[-1] < rtol
    assert errors[0] / errors[1] > 5 and errors[2] <= errors[1]


def test_the_steady_shape_is_the_one_bdf_reaches() -> None:
    """A rigidly translating profile is an exact solution of BDF2 (and of backward Euler), so the steady shape carries
    no time error: it matches persistent BDF's to the steady test's own tolerance, although the steps
    grow to the output interval and beyond."""
    base = {"numerics.nx": 50}
    ours = run(load_scene("lead-beads", {**base, "numerics.solver": "bdf2"}))
    scipys = run(load_scene("lead-beads", {**base, "numerics.solver": "persistent-bdf"}))
    relief = float(np.ptp(scipys["steady_shape"].values))
    assert float(np.max(np.abs(ours["steady_shape"].values - scipys["steady_shape"].values))) < 1e-5 * relief
    assert float(ours["translation_speed"]) == pytest.approx(float(scipys["translation_speed"]), rel=1e-6)


def test_refuses_a_pde_that_is_not_heapflows() -> None:
    from pde import DiffusionPDE

    with pytest.raises(TypeError, match="HeapPDE only"):
        BDF2Solver(DiffusionPDE())


def test_max_steps_names_the_key() -> None:
    with pytest.raises(StepperError, match=r"numerics\.max_steps: 50 steps"):
        _solve({"numerics.nx": 20}, BDF2Solver, 100.0, max_steps=50)


def test_registered_with_py_pde() -> None:
    from pde.solvers.base import registered_solvers

    assert registered_solvers()["bdf2"] is BDF2Solver


def _height_rows(model: HeapModel, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(analytic, central differences): the height rows of d(rate)/d(state) in the interleaved ordering,
    the first from the Jacobian the stepper uses, the second from the numpy right-hand side."""
    from heapflow.numerics import bdf2
    from heapflow.numerics.jacobian import HALF_BAND, band

    nf, n = state.shape
    m = nf * n
    b = min(HALF_BAND, m - 1)
    packed = np.zeros((2 * b + 1, m))
    band(state, 0.0, model.compiled_params(), b, packed, b, b)
    analytic = np.zeros((n, m))
    for c in range(n):
        for j in range(max(0, nf * c - b), min(m - 1, nf * c + b) + 1):
            analytic[c, j] = packed[b + nf * c - j, j]
    y = np.empty(m)
    bdf2.interleave(state, y)
    numeric = np.zeros((n, m))
    for j in range(m):
        step = 1e-7 * max(abs(y[j]), np.abs(state[j % nf]).max())
        rates = []
        for sign in (1.0, -1.0):
            shifted, at = y.copy(), np.empty_like(state)
            shifted[j] += sign * step
            bdf2.deinterleave(shifted, at)
            rates.append(model.evolution_rate(at)[0])
        numeric[:, j] = (rates[0] - rates[1]) / (2 * step)
    return analytic, numeric


@pytest.mark.parametrize("overrides", list(VARIANTS.values()), ids=list(VARIANTS))
def test_the_height_rows_are_the_flow_laws_derivative(overrides: dict) -> None:
    """The Jacobian's height rows are written analytically (the flux's derivative by the heights beside the
    face and by g and e through the critical slope): at a deep flowing surface away from every kink they
    are central differences of the numpy right-hand side.  Central differences with a relative step 1e-7
    err by ~step^2 F'''/F' and round by eps/step ~1e-9 of an entry: measured 7e-9 of the largest, so 1e-6."""
    model = HeapModel.from_scene(load_scene("lead-beads", overrides))
    state = model.initial_state().copy()
    n = state.shape[1]
    rng = np.random.default_rng(3)
    relief = 0.5 * model.domain.dx * n
    state[0] = relief * (1.0 - np.linspace(0.0, 1.0, n)) * (1.0 + 0.05 * rng.random(n)) + 0.2 * relief + 0.01
    state[1] = 1e-3 * (0.5 + rng.random(n))
    state[2] = 1e-4 * (0.5 + rng.random(n))
    analytic, numeric = _height_rows(model, state)
    assert np.max(np.abs(analytic - numeric)) < 1e-6 * np.max(np.abs(numeric))


def test_a_critical_face_counts_as_flowing_for_the_plain_max() -> None:
    """With the plain max (flux_smoothing = 0) a face at its critical slope to rounding is in the active set:
    its flux's derivative by the upstream height is D / dx (F' = 1), not 0 or a difference across the kink.
    Between two cells whose slope is exactly g/delta the entry of the downstream cell's row by the upstream
    height is D phi / dx^2, phi = 1 over a deep layer."""
    model = HeapModel.from_scene(load_scene("lead-beads", {"numerics.nx": 20, "numerics.flux_smoothing": 0.0}))
    state = model.initial_state().copy()
    dx, delta, mobility = model.domain.dx, model.flow.jump_length, model.flow.mobility
    n = state.shape[1]
    state[2] = 1e-3  # critical slope g / delta on every face
    state[0] = 0.05 - (1e-3 / delta) * dx * np.arange(n)  # the surface at exactly that slope, above the floor
    state[0, 1:] -= 1e-12 * dx  # every face 1e-12 steeper than critical: flows, far below the active-set tolerance
    analytic, _ = _height_rows(model, state)
    for c in range(1, n):  # row of cell c, column of h_{c-1}: the flux in through face c
        assert analytic[c, 3 * (c - 1)] == pytest.approx(mobility / dx**2, rel=1e-12)
    state[0, 1:] += 2e-12 * dx  # 1e-12 below critical: still inside the tolerance, still counted as flowing
    analytic, _ = _height_rows(model, state)
    assert analytic[5, 12] == pytest.approx(mobility / dx**2, rel=1e-12)


def test_a_step_newton_has_not_solved_is_not_accepted() -> None:
    """A lead-beads variant (Z0 = 2 cm, r = 0.50034, u = 1.07607e-3) once grew a tower in its wall cell: Newton
    took a correction that a stale Jacobian (the wall face flowing, stiffness D c / dx^2 ~ 1e6) made tiny
    while the residual there was 1e5 tolerances, the step passed the error test (the iterate sat on the
    predictor) and the steps doubled to 500 s; the run ended 'at a floor' at 640 s instead of steady.  Now a
    correction is taken when the line search fails only by a Jacobian taken at the iterate itself, and the run
    is steady with every cell, the wall's too, rising at W/width (to the steady test's 1e-6)."""
    scene = load_scene(
        "lead-beads",
        {
            "numerics.nx": 200,
            "source.drop_height": 0.02,
            "material.restitution": 0.5003394366782616,
            "material.trap_energy": 1.0760745196699182e-3,
        },
    )
    ds = run(scene, progress=False)
    assert str(ds.attrs["stop_reason"]).startswith("steady")
    rise = (ds["height"][-1] - ds["height"][-2]).values / float(ds.t[-1] - ds.t[-2])
    speed = float(ds["translation_speed"])
    assert np.max(np.abs(rise / speed - 1.0)) < 1e-4  # three checks at 1e-6 each between snapshots, with margin


def test_the_jacobian_of_the_empty_cell_has_the_energy_rows_dependence_on_the_heights() -> None:
    """The energy and closure rates of the constant jump law are linear in the state (face slopes of h,
    e and g), so their rows of the Jacobian are the same at the empty cell (h = 0 everywhere) as on any
    heap, to the differences' noise (measured 1.7e-5 relative; bound 1e-3).  With the empty field's own
    scale, 0, the difference step underflowed and those rows' height columns came out 0 (a change of
    0.62 of the rows' largest entry)."""
    from heapflow.numerics.jacobian import HALF_BAND, band, band_limits

    model = HeapModel.from_scene(load_scene("lead-beads", {"numerics.nx": 40}))
    params = model.compiled_params()
    kl, ku = band_limits(model)
    empty = model.initial_state()
    nf, n = empty.shape
    b = min(HALF_BAND, nf * n - 1)
    rng = np.random.default_rng(0)
    heap = empty.copy()
    heap[0] = 0.05 * rng.random(n)
    heap[1] = 0.01 * rng.random(n) + 1e-3
    heap[2] = 1e-3 * rng.random(n)
    jacobians = []
    for state in (empty, heap):
        out = np.zeros((2 * b + 1, nf * n))
        band(np.ascontiguousarray(state), 0.0, params, b, out, kl, ku)
        jacobians.append(out)
    row = (np.arange(2 * b + 1)[:, None] - b) + np.arange(nf * n)[None, :]  # out[b + i - j, j] is row i
    energy_rows = (row % nf != 0) & (row >= 0) & (row < nf * n)
    change = np.abs(jacobians[0] - jacobians[1])[energy_rows].max()
    assert change < 1e-3 * np.abs(jacobians[1][energy_rows]).max()


def test_constant_energy_rows_need_no_differenced_jacobian() -> None:
    """glass-beads (constant jump law, tracking funnel: ``affine_energy_and_closure``) while its heap fills is
    Newton-bound: with the energy and closure rows taken anew by differences, as for a nonlinear jump law,
    Newton's slow iterations and its failures take whole Jacobians; kept constant, the loop takes one, at the
    start, and the height rows (analytic) at the iterate instead.  Both solve the same steps to Newton's
    tolerance, so the heights at t = 60 s agree to the local error control: each run's mean error is below
    rtol of the mean height (test_the_transient_error_follows_the_tolerance), so their difference is below
    2 rtol (measured 0.18 rtol; 1 432 steps either way, 636 Jacobians and 19 072 rate evaluations against 1 and
    11 124)."""
    from heapflow.numerics import bdf2
    from heapflow.numerics.jacobian import HALF_BAND, band_limits

    model = HeapModel.from_scene(load_scene("glass-beads", {"numerics.nx": 64}))
    assert model.affine_energy_and_closure
    params = model.compiled_params()
    kl, ku = band_limits(model)
    w, dx = float(model.source_flux), float(model.domain.dx)
    rtol, atol = 1e-6, 1e-9
    finals, counted = {}, {}
    for constant in (False, True):
        state = model.initial_state()
        nf, n = state.shape
        ws = bdf2.workspace(nf, n, min(HALF_BAND, nf * n - 1), kl, ku)
        loop, counts = bdf2.new_loop_state(0.0, 1e-6), bdf2.new_counts()
        status = bdf2.integrate(
            state, 60.0, params, rtol, atol, 10**6, True, kl, ku, ws, loop, counts, w, dx, 1, constant
        )
        assert status == bdf2.OK
        finals[constant], counted[constant] = state[0].copy(), {k: int(counts[k][0]) for k in bdf2.COUNTERS}
    assert counted[True]["jacobians"] == 1
    assert counted[False]["jacobians"] > 10 * counted[True]["jacobians"]  # the case needed them before
    assert counted[True]["rhs_evaluations"] < counted[False]["rhs_evaluations"]
    difference = np.mean(np.abs(finals[True] - finals[False])) / np.mean(finals[False])
    assert difference < 2 * rtol
