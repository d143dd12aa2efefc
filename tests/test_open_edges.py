"""Open edges: the stationary state, the outflow time series and the mass balance that counts it."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from heapflow import load_scene, run
from heapflow.analysis.translation import cumulative_outflow, mass_balance_error
from heapflow.engines.pde.engine import PDEEngine
from heapflow.io.variables import VARIABLES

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


def test_outflow_series(open_run: xr.Dataset) -> None:
    ds = open_run
    w = load_scene("lead-beads", overrides=OPEN).source.flux
    q = ds["outflow"]
    assert q.dims == ("t",) and q.attrs["units"] == VARIABLES["outflow"].units == "m2 s-1"
    assert float(q[0]) == 0.0  # the empty cell loses nothing
    assert np.all(q.values >= 0.0) and np.all(q.values <= w * (1 + 1e-9))
    # stationary: both edges together give back exactly what the source pours (W, not W / 2)
    assert abs(float(q[-1]) - w) < 1e-10 * w


def test_mass_balance_on_the_stationary_window(open_run: xr.Dataset) -> None:
    """Over the stationary window, inflow = outflow + storage to 1e-10 of the inflow.

    The outflow is constant there, so the trapezoidal rule integrates it with no error of its own:
    what is left is the scheme's conservation (flux form: the cell loses the edge flux exactly).
    """
    ds = open_run
    w = load_scene("lead-beads", overrides=OPEN).source.flux
    window = ds.sel(t=slice(float(ds["steady_time"]), None))
    t = window["t"].values
    assert t.size >= 3
    area = window["height"].sum("x").values * float(ds["x"][1] - ds["x"][0])
    outflow = cumulative_outflow(t, window["outflow"].values)
    poured = w * (t - t[0])
    assert np.max(np.abs(poured - outflow - (area - area[0]))) < 1e-10 * poured[-1]
    assert mass_balance_error(t, area, w, outflow=window["outflow"].values) < 1e-10


def test_whole_run_mass_balance_converges_with_the_sampling() -> None:
    """Over the whole run the balance is as good as the trapezoidal integral of the outflow series:
    its error falls with the output interval (the filling transient, where the outflow turns on, is
    where it is made).  Measured: 1.4e-2 at 1 s, 2.4e-3 at 0.1 s, 2e-5 at 0.01 s; below that the
    time stepper's own error (the snapshots are its interpolant) is the floor, about 1e-5."""
    errors = []
    for interval in (1.0, 0.01):
        scene = load_scene("lead-beads", overrides={**OPEN, "output.interval": interval, "numerics.steady_tol": 1e-12})
        errors.append(float(run(scene)["mass_balance_error"]))
    assert errors[1] < errors[0] / 100
    assert errors[1] < 1e-4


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


def test_walls_have_no_outflow() -> None:
    engine = PDEEngine(load_scene("lead-beads", overrides={"numerics.nx": 40}))
    assert "outflow" not in engine.names
    assert "outflow" in PDEEngine(load_scene("lead-beads", overrides=OPEN)).names
