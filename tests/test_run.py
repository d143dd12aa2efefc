"""Transient runs end to end: translation, mass, the quasi-static limit, variants, streaming, steppers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from test_output import assert_units_by_meaning

from heapflow import RunError, load_scene, run


@pytest.fixture(scope="module")
def lead_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`heapflow run lead-beads -o run.nc` at the default scene, as a user types it."""
    path = tmp_path_factory.mktemp("lead") / "run.nc"
    proc = subprocess.run(
        [sys.executable, "-m", "heapflow", "run", "lead-beads", "-o", str(path), "--quiet"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    return path


def test_default_run_file(lead_run: Path) -> None:
    with xr.open_dataset(lead_run) as ds:
        for name in ("height", "energy", "slope", "translation_speed", "steady_shape", "steady_time"):
            assert name in ds
        assert ds["height"].dims == ("t", "x") and ds["energy"].dims == ("t", "x")
        assert ds.sizes["x"] == 200 and ds["x"].values[0] > 0 and ds["x"].values[-1] < 0.2  # the whole cell
        assert ds.attrs["stop_reason"].startswith("steady")
        assert_units_by_meaning(ds)  # every variable, against units by physical meaning (tests/test_output.py)


def test_translation_speed_and_mass(lead_run: Path) -> None:
    """Issue 3: speed = W / width to 1e-6, and the mass balances to round-off.

    Round-off: each step rounds the heap's volume by about eps of it, at random, so over the run's 5.6e4
    right-hand-side evaluations about eps sqrt(5.6e4) = 5.3e-14 of W t_end; measured 1.3e-14 (in the file's
    mass_balance_error and in the area summed here by hand); bound 5e-14."""
    with xr.open_dataset(lead_run) as ds:
        scene = load_scene("lead-beads")
        c = scene.source.flux / scene.cell.width
        assert abs(float(ds["translation_speed"]) / c - 1) < 1e-6
        assert float(ds["mass_balance_error"]) < 5e-14
        area = ds["height"].sum("x").values * scene.cell.width / ds.sizes["x"]
        poured = scene.source.flux * ds["t"].values
        assert np.max(np.abs(area - poured)) < 5e-14 * poured[-1]
        # and the profile really translates: pointwise rates in the steady window all equal c
        window = ds["height"].sel(t=slice(float(ds["steady_time"]), None))
        rates = window.diff("t") / window["t"].diff("t")
        assert float(np.abs(rates / c - 1).max()) < 1e-6


def test_quasi_static_limit_at_default_resolution(lead_run: Path) -> None:
    """The file's deviation_from_analytic is max |shape - profile| / relief with both means removed
    (docs/output.md), computed here by hand from the file's steady_shape and the closed form; and it is the
    grid's second-order error: 7.4e-3 of the relief at nx = 100 (docs/model.md), so 7.4e-3 / 4 = 1.85e-3 at
    nx = 200 (measured 1.86e-3); bound 4e-3, about twice the estimate.  The hand value and the file's are
    the same arithmetic on the same numbers: equal to a few eps of the O(1) ratio (rel 1e-13)."""
    from heapflow import steady_profile

    with xr.open_dataset(lead_run) as ds:
        shape = ds["steady_shape"].values
        analytic = steady_profile(load_scene("lead-beads"))["height"].values
        a, b = shape - shape.mean(), analytic - analytic.mean()
        deviation = np.max(np.abs(a - b)) / (b.max() - b.min())
        assert deviation < 4e-3
        assert float(ds["deviation_from_analytic"]) == pytest.approx(deviation, rel=1e-13)


def test_show_summarises_a_run(lead_run: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "heapflow", "show", str(lead_run)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    for fragment in (
        "heapflow run: lead-beads",
        "height(t, x)",
        "translation_speed = 5e-05",
        "stopped    steady",
        "snapshots, t = 0 ..",
    ):
        assert fragment in proc.stdout


def test_run_file_is_cf_clean(lead_run: Path) -> None:
    pytest.importorskip("compliance_checker", reason="compliance-checker runs in `tox -e cf`")
    checker = Path(sys.executable).parent / "cchecker.py"
    proc = subprocess.run(
        [str(checker), "-t", "cf:1.11", "-c", "strict", str(lead_run)], capture_output=True, text=True
    )
    assert proc.returncode == 0 and "All tests passed!" in proc.stdout, proc.stdout


def observed_order(coarse: int, fine: int, solver: str = "auto") -> float:
    """Order of the steady shape's deviation from the closed form between two resolutions.

    D = 1 m2/s makes the flux term W L / (4 D) 3e-6 of the relief: the deviation is the grid's.
    """
    over = {"dynamics.mobility": 1.0, "numerics.solver": solver}
    deviations = [
        float(run(load_scene("lead-beads", {"numerics.nx": nx, **over}))["deviation_from_analytic"])
        for nx in (coarse, fine)
    ]
    return float(np.log(deviations[0] / deviations[1]) / np.log(fine / coarse))


def test_quasi_static_convergence_is_second_order() -> None:
    """Measured 1.91 between 50 and 100 cells (docs/model.md)."""
    assert 1.8 < observed_order(50, 100) < 2.2


def test_energy_jump_run_reaches_the_numerical_steady_profile() -> None:
    """jump_law = energy: the run's co-moving shape converges to EnergyJumpModel's profile (what
    deviation_from_analytic then compares with) at second order, as for constant jumps.  Measured
    7.1e-3 at nx = 50 and 2.0e-3 at nx = 100 (order 1.83).  The bound at nx = 100 is the second-order
    estimate from the coarse run, C dx^2 = 7.1e-3 / 4 = 1.8e-3, times 2."""
    base = {"dynamics.mobility": 1.0, "material.jump_law": "energy", "material.jump_growth": 0.3}
    runs = [run(load_scene("lead-beads", {**base, "numerics.nx": nx})) for nx in (50, 100)]
    deviations = [float(ds["deviation_from_analytic"]) for ds in runs]
    assert deviations[1] < 2 * deviations[0] / 4
    assert 1.6 < np.log2(deviations[0] / deviations[1]) < 2.2
    fine = runs[1]
    assert "energy_relaxation_energy_jumps" in fine.attrs["model_processes"]
    scene = load_scene("lead-beads", {**base, "numerics.nx": 100})
    c = scene.source.flux / scene.cell.width
    assert abs(float(fine["translation_speed"]) / c - 1) < 1e-6


def finite_mobility_profile(scene, distance: np.ndarray) -> np.ndarray:
    """Steady translating state at finite D, integrated independently (solve_ivp).

    With h = c t + H, the flux is q = W_side (1 - xi / L) and the slope exceeds the
    critical one by q / D: gamma = g + delta q / D feeds the energy law, and
    dH/dxi = -(g / delta + q / D).
    """
    from scipy.integrate import solve_ivp

    m, d = scene.material, scene.dynamics.mobility
    w_side, length = scene.source.flux / 2, scene.cell.width / 2
    r, gam, u, delta = m.restitution, m.gamma, m.trap_energy, m.jump_length

    def rhs(xi, y):
        e, g, _ = y
        q = w_side * (1 - xi / length)
        return [((r - 1) * e + r * (g + delta * q / d)) / delta, gam * (u - e) / delta, -(g / delta + q / d)]

    sol = solve_ivp(
        rhs,
        (0, length),
        [scene.source.drop_height, 0.0, 0.0],
        rtol=1e-11,
        atol=1e-14,
        dense_output=True,
        method="DOP853",
    )
    return sol.sol(distance)[2]


def test_finite_mobility_shape_is_the_flux_corrected_profile() -> None:
    """At finite D the shape depends on the flux; the run must find exactly that physics.

    At D = 1e-5 m2/s the flux-corrected profile stands 5.6 % of the relief away from the
    quasi-static one; the run matches the corrected profile to the grid error (0.74 % of the
    relief at nx = 100 in the quasi-static case; 0.3 % measured here), so the difference the
    run reports is the physics.
    """
    from heapflow import steady_profile
    from heapflow.analysis import shape_deviation

    scene = load_scene("lead-beads", {"numerics.nx": 100, "dynamics.mobility": 1e-5})
    ds = run(scene)
    predicted = xr.DataArray(finite_mobility_profile(scene, ds["distance"].values), dims="x")
    analytic = steady_profile(scene)["height"].drop_vars("distance")
    physics = shape_deviation(predicted, analytic)
    assert physics > 0.05
    assert shape_deviation(ds["steady_shape"], predicted) < 0.0074
    assert float(ds["deviation_from_analytic"]) == pytest.approx(physics, abs=0.0074)


def test_fixed_funnel_shape_changes_as_z0_falls() -> None:
    """A funnel fixed 10 cm above the floor: once the crater starts to fill, Z0 falls and the dip
    shrinks with it, until the heap reaches the funnel and the run stops, saying so."""
    scene = load_scene(
        "lead-beads",
        {
            "numerics.nx": 40,
            "source.funnel": "fixed",
            "source.drop_height": 0.1,
            "numerics.t_end": 8000.0,
            "output.interval": 10.0,
        },
    )
    ds = run(scene)
    assert ds.attrs["stop_reason"].startswith("funnel: the heap reached the fixed funnel")
    assert "steady_shape" not in ds and ds.attrs["steady_state_reached"] == "no"
    z0 = ds["drop_height"].values
    assert z0[0] == pytest.approx(0.1) and np.all(np.diff(z0) <= 1e-12) and z0[-1] == 0.0
    shape = ds["height"] - ds["height"].mean("x")
    relief = (shape.max("x") - shape.min("x")).values
    falling = z0 < 0.09
    assert falling.sum() >= 5
    assert np.all(np.diff(relief[falling]) < 0)  # the shape changes with Z0, every snapshot
    assert relief[-1] < 0.5 * relief.max()


def test_side_pour_runs_on_the_full_cell() -> None:
    scene = load_scene("glass-beads", {"numerics.nx": 100})
    ds = run(scene)
    assert ds.attrs["stop_reason"].startswith("steady")
    np.testing.assert_allclose(ds["distance"].values, ds["x"].values)
    assert ds["x"].values[-1] == pytest.approx(0.2 - 0.001)
    assert abs(float(ds["translation_speed"]) / (scene.source.flux / scene.cell.width) - 1) < 1e-6
    # round-off, as in test_translation_speed_and_mass: eps sqrt(2.1e5 right-hand sides) = 1e-13 estimated,
    # 7.8e-15 measured; bound 3e-14
    assert float(ds["mass_balance_error"]) < 3e-14
    # 100 cells for a 1 cm decay length, against the 5 mm funnel's landing-zone profile (FunnelModel): the
    # grid error of its steeper crater, 1.55e-2 at nx = 200 (tests/test_funnel.py), so 4 x 1.55e-2 = 6.2e-2
    # at nx = 100 at second order (measured 5.2e-2, order 1.75); it must be that grid error: between half
    # and twice the estimate
    assert 0.031 < float(ds["deviation_from_analytic"]) < 0.124


def test_open_edges_reach_a_standing_steady_state() -> None:
    scene = load_scene("lead-beads", {"numerics.nx": 40, "cell.boundary": "open"})
    ds = run(scene)
    assert ds.attrs["stop_reason"].startswith("stationary: outflow equals inflow")
    assert abs(float(ds["translation_speed"])) < 1e-6 * scene.source.flux / scene.cell.width
    assert "outflow" in ds and "mass_balance_error" in ds  # grains leave: inflow = outflow + storage
    assert float(ds["height"].isel(t=-1).min()) >= 0.0


def test_file_holds_only_requested_variables(tmp_path: Path) -> None:
    """Two scenes: each file has what its scene asks for and nothing else."""
    a = run(
        load_scene("lead-beads", {"numerics.nx": 20, "numerics.t_end": 30.0, "output.variables": ["height"]}),
        tmp_path / "a.nc",
    )
    b = run(
        load_scene(
            "glass-beads",
            {
                "numerics.nx": 20,
                "numerics.t_end": 30.0,
                "source.funnel": "fixed",
                "output.variables": ["height", "critical_slope"],
            },
        ),
        tmp_path / "b.nc",
    )
    assert {"height"} <= set(a.data_vars) and not {"energy", "slope", "critical_slope", "drop_height"} & set(a)
    assert {"height", "critical_slope", "drop_height"} <= set(b.data_vars) and not {"energy", "slope"} & set(b)
    assert "point_source" in a.attrs["model_processes"] and "distributed_source" in b.attrs["model_processes"]
    assert "fixed_funnel" in b.attrs["model_processes"] and "fixed_funnel" not in a.attrs["model_processes"]


def test_interrupted_run_keeps_its_snapshots(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from heapflow.engines.pde import trackers

    original = trackers.SnapshotTracker.handle
    calls = {"n": 0}

    def interrupt_after_four(self, field, t):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] > 4:
            raise KeyboardInterrupt
        original(self, field, t)

    monkeypatch.setattr(trackers.SnapshotTracker, "handle", interrupt_after_four)
    path = tmp_path / "cut.nc"
    ds = run(load_scene("lead-beads", {"numerics.nx": 20}), path)
    assert ds.sizes["t"] == 4
    assert not path.exists()  # never a half-written file under the final name
    with xr.open_dataset(tmp_path / "cut.nc.part") as back:
        assert back.sizes["t"] == 4 and back.attrs["stop_reason"].startswith("interrupted")


def test_failed_run_keeps_its_snapshots_and_says_why(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from heapflow.engines.pde import trackers

    original = trackers.SnapshotTracker.handle
    calls = {"n": 0}

    def poison_third(self, field, t):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 3:
            field.data[0, 0] = np.nan
        original(self, field, t)

    monkeypatch.setattr(trackers.SnapshotTracker, "handle", poison_third)
    path = tmp_path / "bad.nc"
    with pytest.raises(RunError, match=r"non-finite .* at t = 20 s; 2 snapshots kept in .*bad.nc.part"):
        run(load_scene("lead-beads", {"numerics.nx": 20}), path)
    assert not path.exists()
    with xr.open_dataset(tmp_path / "bad.nc.part") as back:
        assert back.sizes["t"] == 2 and back.attrs["stop_reason"].startswith("failed")


STEPPERS = [
    "auto",
    "bdf2",
    "persistent-bdf",
    "scipy-sparse",
    "scipy",
    "euler",
    # py-pde compiles these steppers anew in every process (Runge-Kutta 10 s, implicit 5 s, Crank-Nicolson 4 s;
    # numba's cache does not reach them): `tox -e slow`
    pytest.param("runge-kutta", marks=pytest.mark.slow),
    pytest.param("implicit", marks=pytest.mark.slow),
    pytest.param("crank-nicolson", marks=pytest.mark.slow),
    pytest.param("adams-bashforth", marks=pytest.mark.slow),  # 6 s; euler keeps a fixed-step explicit one fast
]


@pytest.fixture(scope="module")
def stepper_reference() -> xr.Dataset:
    return run(load_scene("lead-beads", {**STEPPER_CASE, "numerics.rtol": 1e-10, "numerics.atol": 1e-13}))


STEPPER_CASE = {"numerics.nx": 20, "numerics.t_end": 10.0, "output.interval": 5.0, "dynamics.mobility": 1e-4}


@pytest.mark.parametrize("solver", STEPPERS)
def test_every_time_stepper(solver: str, stepper_reference: xr.Dataset) -> None:
    """Every stepper conserves mass to round-off (a linear invariant of the flux form) and agrees
    with a BDF reference at rtol 1e-10, measured in the norm its step control uses.  scipy's and py-pde's
    adaptive steppers keep the RMS (or the largest) of each cell's error over atol + rtol |h| below 1, which
    bounds the largest error by about one tolerance at a few cells (nx = 20); the relief here is
    3.6e-3 m and the heights below it, so the error scale is atol / relief + rtol = 2.8e-7 + 1e-6 = 1.3e-6 of
    the relief: measured 4.6e-8 (scipy), 4.2e-7 (persistent-bdf), 2.7e-9 (runge-kutta); bound that scale.
    bdf2 (and auto) control the volume norm, the mean over cells of each cell's error over its tolerance, in
    which one cell may carry n tolerance units: so its error is the mean one over the mean height, against
    atol / mean height + rtol = 3.0e-6 (measured 1.8e-6 on 2026-12-25; its largest error 1.25e-6 of the
    relief, which the earlier bound on the largest error, meant for the RMS norm, passed by 2 %).  The
    fixed-step ones run at half their stability limit, first order in dt for euler and implicit: measured
    6.6e-9 (euler), 5.8e-9 (implicit), 4.9e-10 (adams-bashforth), 4.5e-10 (crank-nicolson); bound 3e-8."""
    scene = load_scene("lead-beads", {**STEPPER_CASE, "numerics.solver": solver})
    ds = run(scene)
    # mass: round-off only.  Each addition into the state rounds each cell by up to eps of the highest
    # cell, so by up to eps nx of the volume (the heap's volume is at least max h dx); a stepper makes up
    # to one such addition a right-hand side evaluation (a Newton correction, an explicit stage) and
    # carries them without cancelling, so the worst case is eps nx R for R evaluations: 1.8e-12 for
    # py-pde's scipy stepper (R = 401 at nx 20).  Measured 1.4e-16 (bdf2) to 7.4e-13 (scipy), whose
    # value depends on the numba cache's specialisation of the rates: 7.7e-14, 1.9e-13 and 7.4e-13 with
    # the same 401 evaluations (2026-12-24; the old bound, eps x 400 steps, failed on the last)
    evaluations = int(ds.attrs["rhs_evaluations"])
    assert float(ds["mass_balance_error"]) < np.finfo(float).eps * scene.numerics.nx * evaluations
    h, ref = ds["height"].isel(t=-1).values, stepper_reference["height"].isel(t=-1).values
    fixed_step = solver in ("euler", "adams-bashforth", "implicit", "crank-nicolson")
    relief = np.ptp(ref)
    if solver in ("bdf2", "auto") and scene.numerics.error_norm == "volume":
        mean = float(np.mean(np.abs(ref)))
        assert np.mean(np.abs(h - ref)) < (scene.numerics.atol / mean + scene.numerics.rtol) * mean
        return
    bound = 3e-8 if fixed_step else scene.numerics.atol / relief + scene.numerics.rtol
    assert np.max(np.abs(h - ref)) < bound * relief


@pytest.mark.slow
def test_quasi_static_convergence_at_fine_grids() -> None:
    """Measured 1.98 between 200 and 400 cells (35 s; `tox -e slow`).  Run with scipy's BDF: at D = 1 m2/s
    and 400 cells the default bdf2's Newton keeps stalling (over 500 s; docs/stability.md), while the
    steady shape does not depend on the stepper."""
    assert 1.9 < observed_order(200, 400, solver="persistent-bdf") < 2.1


def test_a_run_cut_short_while_steadying_claims_no_steady_state() -> None:
    """Stopping at t_end between the first steady check and the confirming ones is not steady."""
    scene = load_scene("lead-beads", {"numerics.nx": 40, "numerics.t_end": 1270.0})
    ds = run(scene)
    assert ds.attrs["stop_reason"] == "Reached final time"
    assert ds.attrs["steady_state_reached"] == "no" and "steady_shape" not in ds


def steadiness(ds: xr.Dataset, scene) -> np.ndarray:
    """The steadiness measure of docs/model.md, from the stored snapshots by hand: between snapshots k and
    k + 1, max over x of |dh/dt - mean_x dh/dt| over W / width (the spread of the rise rate)."""
    h, t = ds["height"].values, ds["t"].values
    rate = np.diff(h, axis=0) / np.diff(t)[:, None]
    return np.max(np.abs(rate - rate.mean(axis=1, keepdims=True)), axis=1) / (scene.source.flux / scene.cell.width)


def test_a_run_honours_steady_tol() -> None:
    """numerics.steady_tol: two runs 100x apart.  Each stops at the third check in a row whose spread, as
    computed here from its snapshots, is below its own tol, and not before; steady_time is the snapshot
    before the first of them; the looser one stops earlier.  (30 cells, 0.2 s each.)  The spreads at the stops
    are far from the tols (measured 3e-3, 6e-4 then 3.8e-5 for 1e-2), so the hand measure, which differs from
    the tracker's only by round-off (eps x 0.06 m / 10 s = 1.3e-18 m/s, 3e-14 of W / width), decides the same."""
    stops = {}
    for tol in (1e-2, 1e-4):
        scene = load_scene("lead-beads", {"numerics.nx": 30, "numerics.steady_tol": tol})
        ds = run(scene)
        spread = steadiness(ds, scene)
        below = spread < tol
        # the first check ending three below the tol in a row: interval k ends at snapshot k + 1
        first = next(k for k in range(2, below.size) if below[k - 2 : k + 1].all())
        assert ds.sizes["t"] == first + 2, "the run stops at the first confirmed steady check"
        assert float(ds["steady_time"]) == ds["t"].values[first - 2]
        reason = ds.attrs["stop_reason"]
        assert f"tolerance {tol:g}" in reason
        # the spread the run reports at its stop (printed to 2 digits: 5 % rounding) is the hand one
        said = float(reason.split("uniform to ")[1].split()[0])
        assert said == pytest.approx(spread[first], rel=0.05)
        stops[tol] = float(ds["t"].values[-1])
    assert stops[1e-2] < stops[1e-4]


def test_persistent_bdf_does_not_restart_at_interrupts() -> None:
    """One integrator for the whole run, however many snapshots py-pde asks for."""
    from pde.solvers import Controller

    from heapflow.engines.pde import HeapPDE
    from heapflow.engines.pde.persistent_bdf import PersistentBDF
    from heapflow.model import HeapModel
    from heapflow.numerics.jacobian import jacobian_sparsity

    scene = load_scene("lead-beads", {"numerics.nx": 20})
    model = HeapModel.from_scene(scene)
    pde = HeapPDE(model)
    solver = PersistentBDF(pde, sparsity=jacobian_sparsity(model))
    state = pde.make_state()
    state = Controller(solver, t_range=100.0, tracker=[]).run(state)
    fine = pde.make_state()
    fine_solver = PersistentBDF(pde, sparsity=jacobian_sparsity(model))
    from heapflow.engines.pde.trackers import SteadyTranslationTracker

    fine = Controller(fine_solver, t_range=100.0, tracker=[SteadyTranslationTracker(model, 1.0, 1e-30)]).run(fine)
    assert solver.info["restarts"] == 1 and fine_solver.info["restarts"] == 1
    # interrupts only read the dense output: the integrator takes the same steps, so the end state is identical
    np.testing.assert_array_equal(fine.data, state.data)
    assert fine_solver.info["steps"] == solver.info["steps"]
