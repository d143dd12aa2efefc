"""The quasi-static limit ``dynamics.mobility = "inf"``: the critical-state solver (heapflow.numerics.critical_state,
heapflow.engines.pde.quasi_static).

Its steady shape is the paper's closed form up to the grid's second-order error, its mass is ``W t`` to
round-off, it rises at ``W / width``, the compiled step is the numpy reference's, and its transient is the
limit of the finite-mobility runs; the key and the solver choice refuse what they do not take, in one line.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from heapflow import load_scene, run
from heapflow.analysis import translating_state
from heapflow.cli import main
from heapflow.engines.pde import HeapPDE
from heapflow.engines.pde.quasi_static import QuasiStaticSolver
from heapflow.engines.pde.solvers import AUTO_LIMIT_SHARE, auto_choice, check_solver, chosen_solver, make_solver
from heapflow.model import HeapModel, steady_model
from heapflow.numerics import critical_state as cs
from heapflow.scene import SceneError, scene_from_toml

INF = {"dynamics.mobility": "inf"}


def lead(**overrides: object) -> object:
    return load_scene("lead-beads").with_overrides({**INF, **{k.replace("__", "."): v for k, v in overrides.items()}})


def to_steady(scene, interval: float = 10.0, t_max: float = 4000.0):  # type: ignore[no-untyped-def]
    """Run the compiled loop as the engine does (snapshots every ``interval``) until dh/dt is uniform to
    numerics.steady_tol of W/width three intervals in a row; (model, state, t, the last interval's rate)."""
    model = HeapModel.from_scene(scene)
    p = cs.CriticalStateParams.from_model(model)
    state = model.initial_state()
    loop, counts = cs.new_loop(0.0, 1e-3, model.domain.n), cs.new_counts()
    speed = model.source_flux / model.domain.length
    streak, t = 0, 0.0
    while t < t_max:
        before = state[0].copy()
        t += interval
        n = scene.numerics
        assert cs.advance(state, t, p, n.rtol, n.atol, interval, 10**7, loop, counts, 1) == cs.OK
        rate = (state[0] - before) / interval
        streak = streak + 1 if np.max(np.abs(rate - rate.mean())) < n.steady_tol * speed else 0
        if streak >= 3:
            return model, state, t, rate
    raise AssertionError(f"not steady by t = {t_max} s")


def shape_deviation(scene, model, h) -> float:  # type: ignore[no-untyped-def]
    """max |H - H_closed| / relief of the computed half, each taken about its mean (the steady shape)."""
    closed = steady_model(scene).solve(model.domain.centres)["height"]
    return float(np.max(np.abs((h - h.mean()) - (closed - closed.mean()))) / np.ptp(closed))


# --------------------------------------------------------------------------
# the key
# --------------------------------------------------------------------------


def test_mobility_takes_inf_as_string_and_toml_float() -> None:
    base = load_scene("lead-beads")
    assert base.with_overrides({"dynamics.mobility": "inf"}).dynamics.mobility == math.inf
    assert base.with_overrides({"dynamics.mobility": math.inf}).dynamics.mobility == math.inf  # --set ...=inf
    text = base.with_overrides(INF).to_toml()
    assert "mobility = inf" in text
    assert scene_from_toml(text).dynamics.mobility == math.inf
    quoted = text.replace("mobility = inf", 'mobility = "inf"')
    assert scene_from_toml(quoted).dynamics.mobility == math.inf


@pytest.mark.parametrize("bad", ["Inf", "infinity", "fast", -1.0, 0, -math.inf, math.nan, True])
def test_mobility_refuses_anything_else_in_one_line(bad: object) -> None:
    with pytest.raises(SceneError) as info:
        load_scene("lead-beads").with_overrides({"dynamics.mobility": bad})
    message = str(info.value)
    assert message.startswith("dynamics.mobility: got ") and "\n" not in message
    assert 'a number > 0 (m2 s-1), or "inf"' in message


# --------------------------------------------------------------------------
# the compiled step against the numpy reference
# --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"source.position": "side"},
        {"source.funnel": "fixed", "source.drop_height": 0.05},
        {"material.jump_law": "energy", "material.jump_growth": 0.05},
        {"source.radius": 0.005, "source.position": "side"},
    ],
    ids=["centre", "side", "fixed-funnel", "energy-jumps", "funnel-radius"],
)
def test_compiled_step_is_the_numpy_reference(overrides: dict[str, object]) -> None:
    """The compiled march and step against :class:`ReferenceCriticalState`, which uses the model's own
    processes (steady_march, critical_slope, the active faces' critical slope by iterating the whole march)
    and a linear scan for the bare prefix.  Same arithmetic up to the order of the sums: three passes agree to
    1e-12 of the height (rounding, amplified by the mixing's gamma); converged, to the Picard tolerance."""
    scene = load_scene("lead-beads").with_overrides({**INF, "numerics.nx": 60, **overrides})
    model = HeapModel.from_scene(scene)
    p, ref = cs.CriticalStateParams.from_model(model), cs.ReferenceCriticalState(model)
    n = model.domain.n
    h = np.zeros(n)
    out = np.empty(n)
    s, e, g, crit = np.empty(n + 1), np.empty(n), np.empty(n), np.empty(n)
    for _ in range(8):
        cs.march_faces(p, h, np.zeros(n - 1, dtype=np.uint8), s, e, g, crit)
        e_ref, g_ref, crit_ref = ref.faces(h)
        np.testing.assert_allclose(e, e_ref, rtol=1e-13, atol=1e-16)
        np.testing.assert_allclose(g, g_ref, rtol=1e-13, atol=1e-16)
        np.testing.assert_allclose(crit, crit_ref, rtol=1e-13, atol=1e-14)
        # three passes of the same Anderson-mixed iteration (a tolerance never met)
        _, _, passes = cs.quasi_static_step(p, h, 25.0, 0, 1e-300, 1e-300, 3, out)
        assert passes == 3
        expected = ref.step(h, 25.0, 3)
        np.testing.assert_allclose(out, expected, rtol=0, atol=1e-12 * expected.max())
        # converged to rtol = 1e-10: both within 0.1 (1e-10 |h|) of the fixed point in RMS
        _, converged, _ = cs.quasi_static_step(p, h, 25.0, 0, 1e-10, 1e-14, 60, out)
        expected = ref.step(h, 25.0, 60, 1e-10, 1e-14)
        assert converged
        assert np.sqrt(np.mean((out - expected) ** 2)) < 2e-11 * expected.max()
        assert out.min() >= 0.0
        h = out.copy()
    assert h.max() > 0


def test_isotonic_fit_is_the_least_squares_monotone_fit() -> None:
    """PAVA against the definition: nondecreasing, mean kept, and no monotone perturbation lowers the sum of
    squares (the fit's optimality: for every level set, the mean of the data there)."""
    rng = np.random.default_rng(3)
    y = np.cumsum(rng.normal(size=200)) * 0.1 + rng.normal(size=200)
    out, val, cnt = np.empty(200), np.empty(200), np.empty(200, dtype=np.int64)
    cs.isotonic_fit(y, 0, out, val, cnt)
    assert np.all(np.diff(out) >= 0)
    assert abs(out.sum() - y.sum()) < 1e-10
    for level in np.unique(out):
        block = out == level
        assert abs(y[block].mean() - level) < 1e-12


# --------------------------------------------------------------------------
# the steady state and the transient
# --------------------------------------------------------------------------


def test_steady_shape_is_the_closed_form_at_second_order() -> None:
    """At nx = 50 and 100 the steady shape differs from ``steady_model(scene).solve(x)`` by the grid's error
    alone (the translating state is exact in time: y = h + C is constant, h_{f-1} - h_f = dx g_f / delta),
    the trapezoid march's O(dx^2): measured 2.792e-2 and 7.431e-3 of the relief (order 1.91, 2.00 from
    nx = 400 on).  The next term of the error is O(dx / xi) of the leading one, a few per cent at 25 cells:
    the order within 1.8 to 2.2."""
    deviations = []
    for nx in (50, 100):
        scene = lead(numerics__nx=nx)
        model, state, _, _ = to_steady(scene)
        deviations.append(shape_deviation(scene, model, state[0]))
    order = math.log2(deviations[0] / deviations[1])
    assert 1.8 < order < 2.2, deviations
    assert deviations[1] < 1e-2, deviations


def test_mass_and_speed_of_the_translating_heap() -> None:
    """Each step puts ``tau W_side / dx`` into cell 0 and the isotonic fit keeps every pooled block's sum: the
    heap holds W_side t to round-off (measured 5e-15; 1e-12 allows 1e-16 per step over the ~300 steps and
    the sums over 100 cells); once steady it rises at W/width everywhere (to the tracker's 1e-6 of it, and
    in the mean to round-off: measured 6e-14)."""
    scene = lead(numerics__nx=200, source__position="side")
    model, state, t, rate = to_steady(scene)
    mass = state[0].sum() * model.domain.dx
    assert abs(mass / (model.source_flux * t) - 1) < 1e-12
    speed = scene.source.flux / scene.cell.width
    assert abs(rate.mean() / speed - 1) < 1e-10
    assert np.max(np.abs(rate / speed - 1)) < scene.numerics.steady_tol


def test_transient_is_the_limit_of_finite_mobility() -> None:
    """bdf2 at D = 10 and at the scene's D = 0.01 against the quasi-static run, nx = 40, to t = 300 s, every
    snapshot.  Measured max |dh| / relief: 1.2e-3 (D = 1e-2), 5.0e-4 (0.1), 2.7e-4 (1), 2.0e-4 (10): the
    finite-D heap converges to the critical-state one as D grows.  What is left at D = 10 is the finite-D
    model's own smoothing (the floor layer phi(h) on the crater's bare floor, F's ramp) and both time errors;
    the bound takes 5 times the measured value at D = 10, and asks D = 10 to be 3 times closer than D = 0.01
    (measured 6)."""
    scene = load_scene("lead-beads").with_overrides({"numerics.nx": 40, "numerics.t_end": 300.0})
    limit = scene.with_overrides(INF)
    model = HeapModel.from_scene(limit)
    p = cs.CriticalStateParams.from_model(model)
    n = limit.numerics
    differences = []
    for mobility in (1e-2, 10.0):
        finite = run(scene.with_overrides({"dynamics.mobility": mobility}), None)
        heights, times = finite["height"].values, finite["t"].values
        state = model.initial_state()
        loop, counts = cs.new_loop(0.0, 1e-3, model.domain.n), cs.new_counts()
        worst = 0.0
        for k, t in enumerate(times):
            if t > 0:
                assert cs.advance(state, float(t), p, n.rtol, n.atol, 10.0, 10**7, loop, counts, 1) == cs.OK
                h = model.domain.to_cell(state[0])
                worst = max(worst, float(np.max(np.abs(h - heights[k])) / np.ptp(h)))
        differences.append(worst)
    assert differences[1] < 1e-3, differences
    assert differences[1] < differences[0] / 3, differences


def test_discrete_steady_state_is_the_runs_and_the_closed_form_to_the_grid() -> None:
    """The O(n) march of the translating state (every face critical) is the state the time-stepped limit
    reaches: its shape, e and g equal the run's to round-off (measured 7e-16, 3e-16, 9e-16; 1e-12 allows the
    run's steady tolerance, 1e-6 of W/width in the rate, whose shape effect is nil once y is constant), and it
    differs from the closed form by the grid's error, 7.431e-3 of the relief at nx = 100 (the run's number of
    test_steady_shape_is_the_closed_form_at_second_order)."""
    scene = lead(numerics__nx=100)
    model, state, _, _ = to_steady(scene)
    march = cs.discrete_steady_state(model)
    h = state[0]
    assert np.max(np.abs((h - h.mean()) - (march[0] - march[0].mean()))) < 1e-12 * np.ptp(h)
    for field in (1, 2):
        assert np.max(np.abs(state[field] - march[field])) < 1e-12 * np.max(np.abs(march[field]))
    assert abs(shape_deviation(scene, model, march[0]) - 7.431e-3) < 5e-6


def test_translating_state_at_infinite_mobility_is_the_quasi_static_one() -> None:
    """``heapflow steady --model transient`` at D = inf: the critical-state solver's translating state, not
    "no start converged".  Its shape equals the quasi-static run's to round-off (1e-12 of the relief, as
    above) and the closed form to the grid's error (7.431e-3 at nx = 100); the speed is W / width exactly."""
    scene = lead(numerics__nx=100)
    ds = translating_state(scene)
    model, state, _, _ = to_steady(scene)
    h = model.domain.to_cell(state[0])
    assert np.max(np.abs(ds["steady_shape"].values - (h - h.mean()))) < 1e-12 * np.ptp(h)
    closed = steady_model(scene).solve(model.domain.grid.distance)["height"]
    deviation = np.max(np.abs(ds["steady_shape"].values - (closed - closed.mean()))) / np.ptp(closed)
    assert abs(deviation - 7.431e-3) < 5e-6
    assert float(ds["translation_speed"]) == scene.source.flux / scene.cell.width
    assert ds.attrs["steady_state_reached"] == "yes" and "quasi-static limit" in ds.attrs["translating_solution"]
    with pytest.raises(SceneError) as info:  # the open edge the solver does not build: one line
        translating_state(lead(numerics__nx=20, cell__boundary="open"))
    assert str(info.value).startswith("cell.boundary: ") and "\n" not in str(info.value)


# --------------------------------------------------------------------------
# the solver's choice and the refusals
# --------------------------------------------------------------------------


def test_auto_picks_quasi_static_for_infinite_mobility() -> None:
    scene = lead(numerics__nx=20)
    assert chosen_solver(scene) == "quasi-static"
    assert chosen_solver(load_scene("lead-beads")) == "bdf2"
    model = HeapModel.from_scene(scene)
    solver, dt = make_solver(HeapPDE(model), model, scene)
    assert isinstance(solver, QuasiStaticSolver) and dt is None
    assert solver.max_step == scene.output.interval


def test_auto_solves_a_finite_mobility_as_the_limit_where_they_agree() -> None:
    """At nx = 200 the grid's error of the steady shape is 1.927e-3 of the relief (the run's, above and in
    docs/model.md); D = 50 moves the shape by 3.4e-7 (FiniteMobilitySteady at 50 against inf), below
    AUTO_LIMIT_SHARE = 1e-3 of it: "auto" is the quasi-static solver, and says why with D and both numbers.
    The default D = 1e-2 moves it by 5.9e-5, 0.03 of the grid's error, far above the share: bdf2.  A named
    solver is kept.  The offset is checked against its own independent evaluation, the grid error against
    the run's number (to the 4 digits printed)."""
    scene = load_scene("lead-beads").with_overrides({"dynamics.mobility": 50.0, "numerics.nx": 200})
    choice = auto_choice(scene)
    assert choice.solver == "quasi-static" == chosen_solver(scene)
    assert "dynamics.mobility = 50 m2 s-1" in choice.reason and "0.0019" in choice.reason
    assert "3.4e-07" in choice.reason and f"below {AUTO_LIMIT_SHARE:g}" in choice.reason
    assert chosen_solver(load_scene("lead-beads").with_overrides({"numerics.nx": 200})) == "bdf2"
    assert chosen_solver(load_scene("lead-beads")) == "bdf2"
    named = scene.with_overrides({"numerics.solver": "bdf2"})
    assert auto_choice(named) == ("bdf2", "")
    assert chosen_solver(scene.with_overrides({"cell.boundary": "open"})) == "bdf2"  # the limit has no open edge


def test_auto_run_at_large_finite_mobility_is_steady_and_says_why(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``heapflow run lead-beads --set dynamics.mobility=50`` (nx = 200, "auto"): bdf2's cliff (docs/performance.md)
    becomes the quasi-static run, steady, with the steady shape at the grid's error (1.927e-3 of the relief,
    the D = inf run's: D's own offset, 3.4e-7, is below the digits compared), and the summary's solver line
    and the ``solver`` attribute name D, the offset and the grid's error."""
    out = tmp_path / "d50.nc"
    assert main(["run", "lead-beads", "--set", "dynamics.mobility=50", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    line = next(text for text in printed.splitlines() if text.strip().startswith("solver"))
    assert "quasi-static" in line and "dynamics.mobility = 50 m2 s-1" in line and "0.0019" in line, line
    with xr.open_dataset(out) as ds:
        assert ds.attrs["stop_reason"].startswith("steady"), ds.attrs["stop_reason"]
        assert "solved as its quasi-static limit" in ds.attrs["solver"]
        assert abs(float(ds["deviation_from_analytic"]) - 1.927e-3) < 5e-5


@pytest.mark.parametrize(
    ("overrides", "key", "fragment"),
    [
        ({**INF, "numerics.solver": "bdf2"}, "numerics.solver", 'solved by "quasi-static" only'),
        ({**INF, "numerics.solver": "euler"}, "numerics.solver", 'solved by "quasi-static" only'),
        ({"numerics.solver": "quasi-static"}, "numerics.solver", "solves the limit dynamics.mobility = inf"),
        ({**INF, "cell.boundary": "open"}, "cell.boundary", "open edge is not built"),
    ],
)
def test_what_the_quasi_static_solver_does_not_solve_is_refused(
    overrides: dict[str, object], key: str, fragment: str
) -> None:
    scene = load_scene("lead-beads").with_overrides(overrides)
    with pytest.raises(SceneError) as info:
        check_solver(HeapModel.from_scene(scene), scene)
    message = str(info.value)
    assert message.startswith(key + ": ") and fragment in message and "\n" not in message


def test_cli_run_with_infinite_mobility_is_steady(tmp_path: Path) -> None:
    """``heapflow run lead-beads --set dynamics.mobility=inf`` in-process: steady, at the closed form to the
    grid's error (nx = 200: 1.927e-3 of the relief, as the D = 1 run of docs/model.md)."""
    out = tmp_path / "inf.nc"
    assert main(["run", "lead-beads", "--set", "dynamics.mobility=inf", "-o", str(out)]) == 0
    with xr.open_dataset(out) as ds:
        assert ds.attrs["stop_reason"].startswith("steady"), ds.attrs["stop_reason"]
        assert abs(float(ds["deviation_from_analytic"]) - 1.927e-3) < 5e-5
