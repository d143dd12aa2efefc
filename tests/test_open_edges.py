"""Open edges: the stationary state, the outflow time series, its integral, and the mass balance that counts it."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from heapflow import load_scene, run
from heapflow.analysis.translation import cumulative_outflow, mass_balance_error
from heapflow.engines.pde.engine import PDEEngine
from heapflow.engines.pde.trackers import cell_outflow
from heapflow.io.variables import VARIABLES
from heapflow.model import HeapModel
from heapflow.model.compiled import evolution_rate
from heapflow.numerics.bdf2 import edge_outflow, interleave

OPEN = {"cell.boundary": "open", "numerics.nx": 40}


@pytest.fixture(scope="module")
def open_run() -> xr.Dataset:
    """`heapflow run lead-beads --set cell.boundary=open --set numerics.nx=40`, in memory."""
    return run(load_scene("lead-beads", overrides=OPEN))


def test_open_run_stops_as_stationary(open_run: xr.Dataset) -> None:
    ds = open_run
    scene = load_scene("lead-beads", overrides=OPEN)
    w, width = scene.source.flux, scene.cell.width
    assert ds.attrs["stop_reason"].startswith("stationary: outflow equals inflow"), ds.attrs["stop_reason"]
    assert ds.attrs["stationary_state_reached"] == "yes" and ds.attrs["steady_state_reached"] == "yes"
    assert abs(float(ds["translation_speed"])) < 1e-10 * w / width
    assert ds["steady_shape"].dims == ("x",) and float(ds["steady_shape"].max() - ds["steady_shape"].min()) > 0
    # neither steady model describes a stationary open heap: both deviations are there, as NaN
    assert np.isnan(float(ds["deviation_from_analytic"])) and np.isnan(float(ds["deviation_from_finite_mobility"]))


def test_outflow_series(open_run: xr.Dataset) -> None:
    ds = open_run
    w = load_scene("lead-beads", overrides=OPEN).source.flux
    q = ds["outflow"]
    assert q.dims == ("t",) and q.attrs["units"] == VARIABLES["outflow"].units == "m2 s-1"
    assert float(q[0]) == 0.0  # the empty cell loses nothing
    # the outflow overshoots W as the layer's front reaches the edges (by 4.7e-5 of W at t = 0.4 s,
    # measured with snapshots every 0.05 s) and relaxes to W
    assert np.all(q.values >= 0.0) and np.all(q.values <= w * (1 + 1e-4))
    # stationary: both edges together give back exactly what the source pours (W, not W / 2)
    assert abs(float(q[-1]) - w) < 1e-10 * w
    drained = ds["cumulative_outflow"]
    assert drained.dims == ("t",) and drained.attrs["units"] == "m2"
    assert float(drained[0]) == 0.0 and np.all(np.diff(drained.values) >= -1e-18)


@pytest.mark.parametrize("position", ["center", "side"])
def test_whole_run_mass_balance_closes_to_round_off(position: str) -> None:
    """inflow = outflow + storage over the whole run, the filling transient included, to 1e-10.

    bdf2 integrates the outflow by the formula of the heights, and takes the volume of Newton's
    residual off the interior cells (numerics.bdf2.keep_volume), so the balance is as exact as the
    sums: measured 2e-16 (centre) and 3e-15 (side), against 1e-8 to 1.5e-7 without keep_volume and
    0.12 with the outflow integrated over the snapshots."""
    scene = load_scene("lead-beads", overrides={**OPEN, "source.position": position})
    ds = run(scene)
    assert ds.attrs["stop_reason"].startswith("stationary"), ds.attrs["stop_reason"]
    assert ds.attrs["outflow_integration"] == "by the stepper's formula (bdf2)"
    assert float(ds["mass_balance_error"]) < 1e-10
    # the same balance from the file's own series, every snapshot (the filling transient has outflow 0
    # and then turns on: most of the outflow's change is in the run, not in the stationary window)
    w, dx = scene.source.flux, float(ds["x"][1] - ds["x"][0])
    t = ds["t"].values
    area = ds["height"].sum("x").values * dx
    gap = w * t - ds["cumulative_outflow"].values - (area - area[0])
    assert np.max(np.abs(gap)) < 1e-10 * w * t[-1]
    assert float(ds["cumulative_outflow"][-1]) > 0.1 * w * t[-1]  # a good part of the poured mass left


@pytest.mark.parametrize("error_norm", [pytest.param("rms", marks=pytest.mark.slow), "volume"])  # volume: the default
def test_cumulative_outflow_is_the_integral_of_the_edge_flux(error_norm: str) -> None:
    """The stepper's integral is that of the model's edge flux (cell_outflow, from face_slopes): the
    trapezoidal integral of the outflow series converges to it as the snapshots get finer (measured to
    t = 120 s: 4.1e-3 and 4.2e-3 of the poured mass at 1 s, 1.7e-6 and 1.6e-6 at 0.01 s, rms and volume:
    the outflow's onset is a kink, so the rule is first order there and second order elsewhere; a wrong
    integral stays apart at every interval).  Bound 1e-5, 6 times the measured."""
    gaps = []
    for interval in (1.0, 0.01):
        scene = load_scene(
            "lead-beads",
            overrides={
                **OPEN,
                "output.interval": interval,
                "numerics.steady_tol": 1e-15,  # not steady before t_end: the same span in every case
                "numerics.t_end": 120.0,
                "numerics.error_norm": error_norm,
            },
        )
        ds = run(scene)
        trapezoid = cumulative_outflow(ds["t"].values, ds["outflow"].values)
        gap = np.abs(trapezoid - ds["cumulative_outflow"].values).max()
        gaps.append(gap / (scene.source.flux * float(ds["t"][-1])))
    assert gaps[1] < gaps[0] / 100
    assert gaps[1] < 1e-5


@pytest.mark.parametrize("position", ["center", "side"])
def test_edge_outflow_is_the_models_edge_flux(position: str) -> None:
    """What the loop integrates, inflow - dx sum dh/dt, is the model's own edge flux to round-off
    (flux form: the fluxes between cells cancel), on a state with the edge flowing."""
    scene = load_scene("lead-beads", overrides={**OPEN, "source.position": position})
    model = HeapModel.from_scene(scene)
    state = model.initial_state()
    x = np.linspace(0.0, 1.0, state.shape[1])
    state[0] = 0.05 * np.exp(-3.0 * x) + 1e-3 * np.random.default_rng(1).random(x.size)
    rates = evolution_rate(state, 0.0, model.compiled_params())
    fz = np.zeros(rates.size)
    interleave(rates, fz)
    edges = 2.0 if model.domain.mirrored else 1.0
    loop = edge_outflow(fz, state.shape[0], model.source_flux, model.domain.grid.dx) * edges
    reference = cell_outflow(model, state)
    assert reference > 10 * model.source_flux  # the edge flows: a steep start
    assert loop == pytest.approx(reference, rel=1e-12)


def test_a_resumed_open_run_keeps_its_outflow(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Interrupted and resumed, the outflow's integral continues from the file's: the whole file's
    balance still closes to 1e-10, and the resumed run ends where the uninterrupted one does."""
    scene = load_scene("lead-beads", overrides={**OPEN, "source.position": "side", "output.interval": 1.0})
    whole = run(scene)
    assert float(whole["t"][-1]) > 100.0  # stationary after a few hundred seconds
    original = PDEEngine.snapshot

    def interrupting(self, t, fields, data, drained=None):  # Ctrl-C once the edge has flowed a while
        if t >= 60.0 and not self.resumed:
            raise KeyboardInterrupt
        return original(self, t, fields, data, drained)

    monkeypatch.setattr(PDEEngine, "snapshot", interrupting)
    cut = run(scene, tmp_path / "open.nc")
    assert cut.attrs["stop_reason"].startswith("interrupted")
    assert float(cut["cumulative_outflow"][-1]) > 0.0
    monkeypatch.setattr(PDEEngine, "snapshot", original)
    done = run(scene, tmp_path / "open.nc", resume=True)
    assert done.attrs["resumed_at"] and done.attrs["stop_reason"].startswith("stationary")
    assert float(done["mass_balance_error"]) < 1e-10
    # the restarted stepper takes other steps (and confirms the stationary state at another time):
    # at a time both have, the two agree to the integration's tolerance
    t = min(float(done["t"][-1]), float(whole["t"][-1]))
    gap = float(done["cumulative_outflow"].sel(t=t) - whole["cumulative_outflow"].sel(t=t))
    # (measured 6.7e-10 of the poured mass; the bound is rtol = 1e-6 times the 100 s's steps, ~10)
    assert abs(gap) < 1e-5 * scene.source.flux * t


def test_other_solvers_integrate_the_outflow_over_the_snapshots() -> None:
    """A solver that does not integrate the outflow itself gets the trapezoidal rule over the
    snapshots, and says so (its balance is then as good as the sampling: 0.12 at the default 10 s)."""
    scene = load_scene("lead-beads", overrides={**OPEN, "numerics.solver": "persistent-bdf"})
    ds = run(scene)
    assert ds.attrs["outflow_integration"] == "trapezoidal over the snapshots"
    np.testing.assert_allclose(
        ds["cumulative_outflow"].values, cumulative_outflow(ds["t"].values, ds["outflow"].values), rtol=1e-12, atol=0
    )


def test_mass_balance_error_formula() -> None:
    """A linear outflow is integrated exactly by the trapezoidal rule: the balance closes to round-off;
    a missing outflow shows as its share of the inflow."""
    w = 2.0
    t = np.linspace(0.0, 10.0, 11)
    q = 0.1 * t  # the outflow grows linearly
    stored = w * t - 0.05 * t**2  # W t - int q dt
    assert mass_balance_error(t, stored, w, outflow=q) < 1e-14
    assert mass_balance_error(t, stored, w, outflow=np.zeros_like(t)) == pytest.approx(5.0 / 20.0)
    # a closed cell's balance is unchanged
    assert mass_balance_error(t, w * t, w) == 0.0
    # an integral given directly is counted from its first value
    drained = 0.05 * t**2 + 7.0
    assert mass_balance_error(t, stored, w, drained=drained) < 1e-14


def test_walls_have_no_outflow() -> None:
    engine = PDEEngine(load_scene("lead-beads", overrides={"numerics.nx": 40}))
    assert "outflow" not in engine.names and "cumulative_outflow" not in engine.names
    assert {"outflow", "cumulative_outflow"} <= set(PDEEngine(load_scene("lead-beads", overrides=OPEN)).names)


def test_the_run_summary_reports_the_outflow(cli, tmp_path) -> None:
    """`heapflow run` of an open cell prints what left and the balance, and no deviation from the closed form."""
    proc = cli(
        "run", "lead-beads", "-o", "open.nc", "--set", "cell.boundary=open", "--set", "numerics.nx=40", cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    with xr.open_dataset(tmp_path / "open.nc") as ds:
        left = float(ds["cumulative_outflow"][-1])
    line = next(line for line in proc.stdout.splitlines() if line.strip().startswith("outflow"))
    assert f"{left:.6g} m2 left over the open edges" in line and "inflow = outflow + storage to" in line
    assert "deviation " not in proc.stdout


def test_an_open_cell_rising_uniformly_short_of_its_outflow_is_not_stopped() -> None:
    """A uniform rise in an open cell while the outflow is below the inflow is the heap filling to its edges.

    The tracker's steady checks are met (dh/dt uniform), but the state is not stationary: the run goes
    on, and those checks do not count; once the level stands and the outflow is the inflow it stops as
    stationary.  A stand-in model whose edge gives a chosen outflow.
    """
    from pde.trackers.base import FinishedSimulation

    from heapflow.engines.pde.trackers import SteadyTranslationTracker

    class Model:
        source_flux = 1.0
        outflow = 0.5

        class domain:
            length = 1.0
            mirrored = False

        class edge:
            conserves_mass = False

        class closure:
            @staticmethod
            def referred(e: np.ndarray, g: np.ndarray) -> np.ndarray:
                return g

        def face_slopes(self, h: np.ndarray, g: np.ndarray) -> tuple[None, float]:
            return None, self.outflow

    class Field:
        def __init__(self, h: np.ndarray) -> None:
            self.data = np.stack([h, 0 * h, 0 * h])

    model = Model()
    tracker = SteadyTranslationTracker(model, interrupts=1.0, tol=1e-4, confirm=3)  # type: ignore[arg-type]
    h = np.linspace(1.0, 0.0, 6)
    for k in range(6):  # rising at 0.5 W/width everywhere, half the inflow going out
        tracker.handle(Field(h + 0.5 * k), float(k))
    assert not tracker.reached and not tracker.stationary and tracker.speed == pytest.approx(0.5)
    model.outflow = 1.0
    with pytest.raises(FinishedSimulation, match=r"^stationary: outflow equals inflow"):
        for k in range(6, 12):  # the level stands, all the inflow goes out
            tracker.handle(Field(h + 2.5), float(k))
    assert tracker.stationary and tracker.steady_time == 5.0  # the first check with the level standing: 5 to 6 s
