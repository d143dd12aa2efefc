"""Numerical stability: guards, the compiled Jacobian, and the fast subset of the stability matrix.

The matrix itself is experiments/stability_matrix.py (docs/stability.md has its table);
here every case flagged fast runs and must end as a finished run with its
invariants, or as a clear refusal, never a NaN or a hang.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from heapflow import RunError, SceneError, load_scene, run
from heapflow.engines.pde.solvers import explicit_step_limit
from heapflow.engines.pde.trackers import MASS_TOLERANCE, ConservationError, SnapshotTracker
from heapflow.model import HeapModel
from heapflow.numerics.jacobian import make_jacobian
from heapflow.scene import SCHEMA

ROOT = Path(__file__).resolve().parents[1]


def _matrix():
    spec = importlib.util.spec_from_file_location("stability_matrix", ROOT / "experiments" / "stability_matrix.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


MATRIX = _matrix()
FAST = [(name, over) for name, over, fast in MATRIX.CASES if fast]


@pytest.mark.parametrize(("name", "overrides"), FAST, ids=[name for name, _ in FAST])
def test_fast_stability_cases_finish_or_are_refused(name, overrides, tmp_path):
    row = MATRIX.run_case(overrides, tmp_path)
    assert row["outcome"] in {"steady", "finished", "stopped", "refused", "failed", *MATRIX.REGIMES}, row
    assert row["message"], "every outcome says why"
    if "refused" in name:
        assert row["outcome"] == "refused"
        section, _, key = row["message"].split(":")[0].partition(".")
        assert key in SCHEMA[section], "the refusal starts with the key it is about"
    else:
        assert row["outcome"] in {"steady", "finished"}, row
        # a closed cell keeps its mass to round-off accumulated over the run: about eps per step at random,
        # eps sqrt(N) = 2.7e-14 for these runs' 3e3 to 1.5e4 right-hand sides; measured 2.7e-15 to 1.2e-14,
        # bound 5e-14 (4x the largest)
        assert abs(row["mass"]) < 5e-14
        if row["outcome"] == "steady":
            # the fitted speed is the rise of the mean height, W t / width to that round-off (5e-14 of W t),
            # over a window of 3 output intervals: 5e-14 t / (3 interval), 2e-12 at t = 1300 s, interval 10 s
            # (measured at most 2.6e-14)
            interval = overrides.get("output.interval", 10.0)
            assert abs(row["speed"]) < 5e-14 * row["t"] / (3 * interval)
            # the shape is the closed form's to the grid's second-order error: 7.4e-3 of the relief at
            # nx = 100 (docs/model.md), 7.4e-3 (100 / nx)^2; measured 0.042 at nx = 40 (estimate 0.046),
            # 0.024 for r = 0.01, 1.4e-3 for Z0 = 0 (no crater), 1.05 at nx = 8 (estimate 1.16); bound twice
            nx = overrides.get("numerics.nx", 200)
            assert 0 <= row["shape"] < 2 * 7.4e-3 * (100 / nx) ** 2


def test_explicit_step_above_the_limit_is_refused_and_names_it(tmp_path):
    scene = load_scene("lead-beads", {"numerics.solver": "euler", "numerics.dt": 1e-2, "numerics.nx": 40})
    limit = explicit_step_limit(HeapModel.from_scene(scene))
    with pytest.raises(SceneError) as info:
        run(scene, tmp_path / "run.nc", progress=False)
    message = str(info.value)
    assert message.startswith("numerics.dt:")
    assert f"{limit:.3g}" in message
    assert not list(tmp_path.iterdir()), "nothing is written before the refusal"


def test_explicit_step_refusal_from_the_cli_is_one_line(cli, tmp_path):
    """In-process through heapflow.cli.main (the `cli` fixture, tests/conftest.py)."""
    out = tmp_path / "run.nc"
    proc = cli("run", "lead-beads", "--set", "numerics.solver=euler", "--set", "numerics.dt=1", "-o", str(out))
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "numerics.dt" in proc.stderr and "Traceback" not in proc.stderr


def test_explicit_step_within_the_limit_is_used():
    scene = load_scene("lead-beads", {"numerics.nx": 20, "numerics.solver": "euler", "numerics.t_end": 0.05})
    limit = explicit_step_limit(HeapModel.from_scene(scene))
    ds = run(scene.with_overrides({"numerics.dt": 0.9 * limit, "output.interval": 0.01}), progress=False)
    assert np.all(np.isfinite(ds["height"].values))
    # the run poured W t: the area under the height, summed here, is W t at every snapshot to the round-off
    # of its 11 steps (eps per step, 11 eps = 2.4e-15 of W t_end; measured 2.1e-16), bound 1e-15
    area = ds["height"].sum("x").values * scene.cell.width / ds.sizes["x"]
    poured = scene.source.flux * ds["t"].values
    assert np.max(np.abs(area - poured)) < 1e-15 * poured[-1]
    # and it took the steps it was given: euler evaluates the rate once a step, t_end / dt of them
    assert int(ds.attrs["rhs_evaluations"]) == math.ceil(scene.numerics.t_end / (0.9 * limit))


def test_step_budget_stops_the_run_and_keeps_the_snapshots(tmp_path):
    scene = load_scene("lead-beads", {"numerics.nx": 20, "numerics.max_steps": 300, "output.interval": 1.0})
    path = tmp_path / "run.nc"
    with pytest.raises(RunError, match=r"numerics\.max_steps"):
        run(scene, path, progress=False)
    from heapflow import open_output

    with open_output(Path(str(path) + ".part")) as kept:
        assert kept.sizes["t"] >= 1


def test_a_mass_breach_stops_the_run():
    model = HeapModel.from_scene(load_scene("lead-beads", {"numerics.nx": 20}))
    tracker = SnapshotTracker(model, ("height",), lambda *a: None, 1.0)

    class Field:
        def __init__(self, data):
            self.data = data

    state = model.initial_state()
    tracker.handle(Field(state), 0.0)
    poured = state.copy()
    poured[0] += model.source_flux * 1.0 / model.domain.length  # exactly what the source gave in 1 s
    tracker.handle(Field(poured), 1.0)
    leaked = poured.copy()
    leaked[0] *= 1 - 10 * MASS_TOLERANCE
    with pytest.raises(ConservationError, match=r"mass balance broken at t = 2 s"):
        tracker.handle(Field(leaked), 2.0)


@pytest.mark.parametrize(
    "overrides",
    [
        {"numerics.nx": 30},
        {"numerics.nx": 9, "source.position": "side", "cell.boundary": "open"},
        {"numerics.nx": 24, "source.radius": 0.02, "source.funnel": "fixed"},
        {"numerics.nx": 24, "material.jump_law": "energy", "material.jump_growth": 0.2},
        {"numerics.nx": 6},
    ],
    ids=["centre-wall", "side-open", "radius-fixed", "energy-jumps", "tiny"],
)
def test_compiled_jacobian_matches_dense_differences(overrides):
    """The coloured band Jacobian equals column-by-column central differences of the numpy rate.

    The reference uses central differences with steps of 1e-9 of each value, so its
    own error is round-off, ~1e-5 of the largest entry.  The compiled Jacobian is a
    forward difference with steps 1e-3 sqrt(eps) max|field|: where the excess slope lies
    in the flow law's C1 ramp (curvature up to 4/1e-4) its truncation error is
    F'' dz / 2 <= 2e4 * 1.5e-11 * max|g| / delta ~ 1e-6 of the entry, and its rounding
    ~1e-5 of the largest entry.  Bound: 1e-4 of each entry plus 2e-5 of the largest.
    """
    model = HeapModel.from_scene(load_scene("lead-beads", overrides))
    rng = np.random.default_rng(3)
    n = model.domain.n
    state = model.initial_state().copy()
    state[0] = np.linspace(0.04, 0.0, n) + 1e-3 * rng.random(n)
    state[1] += 2 * model.closure.trap_energy  # clear of e = 0, where delta(e) = delta_0 + beta max(e, 0) has a kink
    y = state.ravel()
    jac, counts = make_jacobian(model)
    got = jac(0.0, y).toarray()

    def f(z):
        return model.evolution_rate(z.reshape(3, n), 0.0).ravel()

    reference = np.empty_like(got)
    for j in range(y.size):
        step = 1e-9 * max(abs(y[j]), 1e-4)
        up, down = y.copy(), y.copy()
        up[j] += step
        down[j] -= step
        reference[:, j] = (f(up) - f(down)) / (2 * step)
    scale = np.abs(reference).max()
    assert np.all(np.abs(got - reference) <= 1e-4 * np.abs(reference) + 2e-5 * scale)
    assert counts["rhs_evaluations"] <= 24, "23 colours and one base evaluation"
    if "cell.boundary" not in overrides:
        # closed cell: the height rows' columns sum to zero (mass), to round-off
        assert np.abs(got[:n].sum(axis=0)).max() <= 1e-12 * np.abs(got).max()


def test_an_overflowing_scene_fails_with_the_cause_and_keeps_its_file(tmp_path):
    """Grains dropped from 1e200 m: energies of 1e199 overflow the rates inside the compiled loop,
    where numpy's warnings do not reach.  No step size passes, and the run says so (with the
    counts) instead of hanging or writing NaN; the partial file is kept and says why.  (Since Newton takes
    the height rows at each predictor it gets to t = 4 s before the energies overflow; in the volume norm
    the last attempts stall in the line search before a NaN is met, so the cause named is the step size.)"""
    path = tmp_path / "overflow.nc"
    scene = load_scene("lead-beads", {"numerics.nx": 20, "source.drop_height": 1e200})
    with pytest.raises(
        RunError,
        match=r"bdf2 failed at t = \d+ s: (the rates or their Jacobian are not finite|the step size fell below).*"
        r" error rejections",
    ):
        run(scene, path)
    assert not path.exists()
    # and it names the key that put the scene out of reach (202 decades above validity.LAB_SCALE's 1 cm)
    with pytest.raises(
        RunError, match=r"; source\.drop_height = 1e\+200 is 202 decades from a laboratory heap's 0\.01"
    ):
        run(scene)
    import xarray as xr

    with xr.open_dataset(tmp_path / "overflow.nc.part") as back:
        assert back.attrs["stop_reason"].startswith("failed at t = 0 s: bdf2 failed")
