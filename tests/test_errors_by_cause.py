"""Errors by cause (issue 16, item 3): the grid's error apart from the finite-mobility offset.

``deviation_from_analytic`` compares the run's steady shape with the quasi-static closed form,
so it holds the grid's error and the finite-mobility offset together, and the two can cancel.
``deviation_from_finite_mobility`` compares it with :class:`FiniteMobilitySteady`, the translating
state of the same scene at its own mobility D (docs/model.md, "The finite-mobility steady
profile"): the grid's error alone.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from heapflow import load_scene, run
from heapflow.model import FiniteMobilitySteady, SteadyModel, finite_mobility_height, steady_model
from heapflow.model.finite_mobility import inverse_smooth_ramp
from heapflow.model.grid import CellGrid
from heapflow.model.processes import smooth_ramp

#: The issue's case: the lead scene on a 4 cm cell (half cell 2 cm, 4 mm of it in F's rounding).
CELL_4CM = {"cell.width": 0.04}


def deviation(a: np.ndarray, b: np.ndarray) -> float:
    """``shape_deviation`` on plain arrays: max |a - b| with both means removed, over b's relief."""
    a, b = a - a.mean(), b - b.mean()
    return float(np.abs(a - b).max() / (b.max() - b.min()))


def orders(values: list[float]) -> list[float]:
    """Observed orders of a sequence on grids halved each time."""
    return [math.log2(c / f) for c, f in itertools.pairwise(values)]


def test_inverse_ramp_inverts_the_flow_law() -> None:
    eps = 1e-4
    ys = np.concatenate([np.logspace(-30, -4, 400), [0.5 * eps, 0.999999 * eps, eps, 2 * eps, 1.0]])
    back = np.array([float(smooth_ramp(np.array(inverse_smooth_ramp(float(y), eps)), eps)) for y in ys])
    np.testing.assert_allclose(back, ys, rtol=2e-15, atol=0)
    assert inverse_smooth_ramp(0.0, eps) == 0.0 and inverse_smooth_ramp(-1.0, eps) == 0.0
    assert inverse_smooth_ramp(3e-7, 0.0) == 3e-7  # eps = 0: the plain max


@pytest.mark.parametrize("jump_law", ["constant", "energy"])
def test_tends_to_the_quasi_static_profile_as_one_over_mobility(jump_law: str) -> None:
    """With F the plain max (eps = 0), s = g/delta + q/D: the profile is the quasi-static one plus
    a first-order perturbation h_1 / D, so deviation * D tends to a constant (the two deviations
    at D = 1 and 100 m2/s agree to 1e-4 relative; measured 7e-6)."""
    over = {**CELL_4CM, "numerics.flux_smoothing": 0.0}
    if jump_law == "energy":
        over |= {"material.jump_law": "energy", "material.jump_growth": 0.3}
    scene = load_scene("lead-beads", over)
    d = CellGrid.from_scene(scene).distance
    quasi_static = steady_model(scene).solve(d)["height"]
    base = FiniteMobilitySteady.from_scene(scene)
    scaled = [
        deviation(dataclasses.replace(base, mobility=mob).solve(d)["height"], quasi_static) * mob
        for mob in (1.0, 100.0)
    ]
    assert scaled[1] == pytest.approx(scaled[0], rel=1e-4)
    assert scaled[0] > 1e-7  # a real offset, not round-off


def test_rounded_flow_law_gives_half_order_in_mobility() -> None:
    """Where q / D < eps all along the line (D > W_side / eps = 0.05 m2/s here), F^{-1}(y) ->
    sqrt(eps y / 2): the offset falls as D^(-1/2), not D^(-1) (measured 0.502 from D = 10 to 1000)."""
    scene = load_scene("lead-beads", CELL_4CM)
    d = CellGrid.from_scene(scene).distance
    quasi_static = SteadyModel.from_scene(scene).solve(d)["height"]
    base = FiniteMobilitySteady.from_scene(scene)
    dev = [
        deviation(dataclasses.replace(base, mobility=mob).solve(d)["height"], quasi_static) for mob in (10.0, 1000.0)
    ]
    assert math.log(dev[0] / dev[1]) / math.log(100.0) == pytest.approx(0.5, abs=0.01)


def test_open_cells_and_funnels_are_refused() -> None:
    for over in ({"cell.boundary": "open"}, {"source.radius": 0.005}):
        scene = load_scene("lead-beads", over)
        with pytest.raises(ValueError, match=r"open cell|funnel"):
            FiniteMobilitySteady.from_scene(scene)
        assert np.all(np.isnan(finite_mobility_height(scene, [0.0, 0.01])))


def test_grid_deviation_is_second_order_on_the_4cm_cell(tmp_path: Path) -> None:
    """The issue's case.  Measured: grid deviation 1.300e-3, 3.291e-4, 8.273e-5 at nx = 50, 100,
    200 (orders 1.98, 1.99); the analytic deviation 1.256e-3, 2.836e-4, 3.655e-5 (false orders
    2.15, 2.96: the finite-mobility offset, of the other sign, cancels the grid error)."""
    analytic, grid = [], []
    for nx in (50, 100, 200):
        ds = run(load_scene("lead-beads", {**CELL_4CM, "numerics.nx": nx}), tmp_path / f"nx{nx}.nc")
        with xr.open_dataset(tmp_path / f"nx{nx}.nc") as stored:  # both are in the run file, declared
            assert {"deviation_from_analytic", "deviation_from_finite_mobility"} <= set(stored.data_vars)
            assert stored["deviation_from_finite_mobility"].attrs["long_name"].startswith("deviation from the finite")
        analytic.append(float(ds["deviation_from_analytic"]))
        grid.append(float(ds["deviation_from_finite_mobility"]))
    np.testing.assert_allclose(grid, [1.300e-3, 3.291e-4, 8.273e-5], rtol=5e-3)
    assert all(1.9 <= p <= 2.1 for p in orders(grid))
    spread = orders(analytic)
    assert spread[1] > 2.5 and spread[1] - spread[0] > 0.5  # no clean order


@pytest.mark.filterwarnings("ignore:energy jump law outside its validity")  # physics, not the grid
def test_energy_law_grid_deviation_is_second_order() -> None:
    """The same with delta(e) = delta_0 + 0.3 e: here the finite-mobility offset (6.5e-4 of the
    relief) exceeds the grid error at nx = 100, so the analytic deviation stalls near 6.6e-4 while
    the grid deviation falls as dx^2 (measured 1.98e-4, 5.01e-5, 1.24e-5)."""
    grid, analytic = [], []
    for nx in (50, 100, 200):
        over = {**CELL_4CM, "numerics.nx": nx, "material.jump_law": "energy", "material.jump_growth": 0.3}
        ds = run(load_scene("lead-beads", over))
        grid.append(float(ds["deviation_from_finite_mobility"]))
        analytic.append(float(ds["deviation_from_analytic"]))
    assert all(1.9 <= p <= 2.1 for p in orders(grid))
    assert all(p < 0.5 for p in orders(analytic))
