"""Numerical stability: guards, the compiled Jacobian, and the fast subset of the stability matrix.

The matrix itself is experiments/stability_matrix.py (docs/stability.md has its table);
here every case flagged fast runs and must end as a finished run with its
invariants, or as a clear refusal, never a NaN or a hang.
"""

from __future__ import annotations

import importlib.util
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
    assert row["outcome"] in {"steady", "finished", "stopped", "refused", "failed"}, row
    assert row["message"], "every outcome says why"
    if "refused" in name:
        assert row["outcome"] == "refused"
        section, _, key = row["message"].split(":")[0].partition(".")
        assert key in SCHEMA[section], "the refusal starts with the key it is about"
    else:
        assert row["outcome"] in {"steady", "finished"}, row
        # a closed cell keeps its mass to round-off accumulated over the run (1e-12 measured; 1e-9 is the
        # transient issue's requirement), and the rigid translation runs at W / width (the 1e-6)
        assert abs(row["mass"]) < 1e-9
        if row["outcome"] == "steady":
            assert abs(row["speed"]) < 1e-6
            assert np.isfinite(row["shape"])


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
    counts) instead of hanging or writing NaN; the partial file is kept and says why."""
    path = tmp_path / "overflow.nc"
    scene = load_scene("lead-beads", {"numerics.nx": 20, "source.drop_height": 1e200})
    with pytest.raises(RunError, match=r"bdf2 failed at t = 0 s: the step size fell below 1e-14 .* error rejections"):
        run(scene, path)
    assert not path.exists()
    import xarray as xr

    with xr.open_dataset(tmp_path / "overflow.nc.part") as back:
        assert back.attrs["stop_reason"].startswith("failed at t = 0 s: bdf2 failed")
