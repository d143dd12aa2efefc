"""The transient model's processes and their assembly, without running a solver."""

from __future__ import annotations

import numpy as np
import pytest

from heapflow import load_scene
from heapflow.engines.pde import HeapPDE
from heapflow.model import HeapModel
from heapflow.model.processes import DistributedSource, smooth_ramp, smooth_step
from heapflow.numerics.compiled import make_evolution_rate

VARIANTS = {
    "lead": ("lead-beads", {}),
    "lead-open": ("lead-beads", {"cell.boundary": "open"}),
    "lead-fixed": ("lead-beads", {"source.funnel": "fixed"}),
    "lead-radius": ("lead-beads", {"source.radius": 0.01}),
    "glass": ("glass-beads", {"numerics.nx": 64}),
    "glass-open-fixed": ("glass-beads", {"numerics.nx": 64, "cell.boundary": "open", "source.funnel": "fixed"}),
    "glass-point": ("glass-beads", {"numerics.nx": 64, "source.radius": 0.0}),
    "lead-energy-jumps": ("lead-beads", {"material.jump_law": "energy", "material.jump_growth": 0.3}),
    "glass-energy-jumps-open-fixed": (
        "glass-beads",
        {
            "numerics.nx": 64,
            "material.jump_law": "energy",
            "material.jump_growth": 0.5,
            "cell.boundary": "open",
            "source.funnel": "fixed",
        },
    ),
}


def model_of(case: str) -> HeapModel:
    name, overrides = VARIANTS[case]
    return HeapModel.from_scene(load_scene(name, overrides))


def random_state(model: HeapModel, seed: int = 0) -> np.ndarray:
    """A rough state that switches every branch: bare floor, sub- and supercritical faces."""
    rng = np.random.default_rng(seed)
    state = model.initial_state()
    n = model.domain.n
    h = np.abs(rng.normal(0.02, 0.02, n))
    h[rng.random(n) < 0.2] = 0.0
    state[0] = h
    state[1] += rng.normal(0, 1e-3, n)
    state[2] += rng.normal(0, 1e-3, n)
    return state


@pytest.mark.parametrize("case", list(VARIANTS))
def test_numba_and_numpy_right_hand_sides_agree(case: str) -> None:
    """Same arithmetic in both: agreement to a few ulps of each rate's scale."""
    model = model_of(case)
    rhs = make_evolution_rate(model)
    for seed in range(3):
        state = random_state(model, seed)
        for t in (0.0, 17.0):
            a, b = rhs(state, t), model.evolution_rate(state, t)
            scale = np.max(np.abs(b), axis=1, keepdims=True)
            assert np.all(np.abs(a - b) <= 1e-13 * scale)


def test_pde_backends_agree() -> None:
    """py-pde's own check: the numpy evolution_rate against the compiled one through HeapPDE."""
    model = model_of("lead-fixed")
    pde = HeapPDE(model)
    state = pde.make_state(random_state(model))
    from pde.backends import get_backend

    numba_rhs = pde.make_evolution_rate(state, backend=get_backend("numba"))
    np.testing.assert_allclose(numba_rhs(state.data, 3.0), pde.evolution_rate(state, 3.0).data, rtol=1e-13, atol=0)


@pytest.mark.parametrize("case", list(VARIANTS))
def test_discrete_conservation(case: str) -> None:
    """sum(dh) dx = W_side - q_edge exactly: the flux form loses nothing inside the domain."""
    model = model_of(case)
    state = random_state(model, 1)
    rate = model.evolution_rate(state, 0.0)
    _, q_edge = model.face_slopes(state[0], model.closure.referred(state[1], state[2]))
    total = rate[0].sum() * model.domain.dx
    assert total == pytest.approx(model.source_flux - q_edge, rel=1e-12)
    if model.edge.name == "wall":
        assert q_edge == 0.0


@pytest.mark.parametrize("case", list(VARIANTS))
def test_bare_floor_does_not_lose_grains(case: str) -> None:
    """Where h = 0 the outflow vanishes, so dh/dt >= 0 and the heap never digs into the floor."""
    model = model_of(case)
    state = random_state(model, 2)
    rate = model.evolution_rate(state, 0.0)
    bare = state[0] == 0.0
    assert bare.any()
    assert np.all(rate[0][bare] >= 0.0)


@pytest.mark.parametrize("case", list(VARIANTS))
def test_initial_state_is_in_balance(case: str) -> None:
    """The initial energy and critical slope solve the discrete steady equations: zero rate."""
    model = model_of(case)
    state = model.initial_state()
    rate = model.evolution_rate(state, 0.0)
    v_over_delta = model.energy.grain_speed / model.energy.jump_length
    assert np.max(np.abs(rate[1])) < 1e-12 * v_over_delta * model.inflow.drop_height
    assert np.max(np.abs(rate[2])) < 1e-12 * v_over_delta * model.inflow.drop_height


def test_steady_faces_are_the_trapezoidal_rule_of_the_papers_odes() -> None:
    """With s = g/delta the discrete steady state converges to the closed form at second order."""
    from heapflow import SteadyModel

    errors = []
    for nx in (100, 200, 400):
        scene = load_scene("lead-beads", {"numerics.nx": nx})
        model = HeapModel.from_scene(scene)
        exact = SteadyModel.from_scene(scene)
        n, dx, delta = model.domain.n, model.domain.dx, model.energy.jump_length
        # fixed-point iteration of the coupled march: gamma on faces = g on faces
        s = np.zeros(n + 1)
        for _ in range(200):
            e, g = model.steady_faces(s, exact.drop_height)
            s = np.concatenate(([0.0], g / delta))
        faces = np.arange(1, n + 1) * dx
        errors.append(np.max(np.abs(e - exact.solve(faces)["energy"])) / exact.drop_height)
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.abs(orders - 2) < 0.1), orders


def test_smooth_ramp_is_exact_above_eps_and_c1() -> None:
    eps = 1e-3
    z = np.array([-1.0, 0.0, eps, 2 * eps, 1.0])
    np.testing.assert_array_equal(smooth_ramp(z, eps), [0.0, 0.0, eps, 2 * eps, 1.0])
    h = 1e-9
    for z0 in (0.0, eps):  # derivative continuous at both joints
        left = (smooth_ramp(z0, eps) - smooth_ramp(z0 - h, eps)) / h
        right = (smooth_ramp(z0 + h, eps) - smooth_ramp(z0, eps)) / h
        assert left == pytest.approx(right, abs=1e-5)
    grid = np.linspace(-eps, 2 * eps, 1001)
    assert np.all(np.diff(smooth_ramp(grid, eps)) >= 0)
    np.testing.assert_array_equal(smooth_ramp(grid, 0.0), np.maximum(grid, 0))


def test_smooth_step() -> None:
    np.testing.assert_array_equal(smooth_step(np.array([-1.0, 0.0, 1.0, 2.0]), 1.0), [0.0, 0.0, 1.0, 1.0])
    assert smooth_step(np.array([0.5]), 1.0)[0] == pytest.approx(0.5)


def test_distributed_source_delivers_exactly_w() -> None:
    src = DistributedSource(flux=3e-5, radius=0.0123)
    for n, dx in ((10, 0.01), (1000, 1e-4), (7, 0.002)):
        rate = src.cell_rate(n, dx)
        assert rate.sum() * dx == pytest.approx(3e-5 * min(1.0, n * dx / 0.0123), rel=1e-12)
        assert np.all(rate[np.arange(n) * dx >= 0.0123] == 0)


def test_models_hold_only_what_their_scene_needs() -> None:
    """Two scenes, two different assemblies: what one does not need is absent from it."""
    lead = model_of("lead")
    glass_open_fixed = model_of("glass-open-fixed")
    assert lead.process_names == (
        "energy_relaxation",
        "slope_closure",
        "critical_state_flow",
        "point_source",
        "tracking_funnel",
        "wall",
    )
    assert glass_open_fixed.process_names == (
        "energy_relaxation",
        "slope_closure",
        "critical_state_flow",
        "distributed_source",
        "fixed_funnel",
        "open_edge",
    )
    assert lead.domain.mirrored and lead.domain.n == 100
    assert not glass_open_fixed.domain.mirrored and glass_open_fixed.domain.n == 64
    assert lead.source.weights(lead.domain.n, lead.domain.dx).size == 0  # a point source carries no cell weights


def test_cell_fields_compute_only_what_is_asked() -> None:
    model = model_of("lead")
    state = random_state(model)
    fields = model.cell_fields(state, 0.0, ("height",))
    assert set(fields) == {"height"}
    full = model.cell_fields(state, 0.0, ("height", "energy", "slope", "critical_slope"))
    assert all(v.shape == (200,) for v in full.values())
    np.testing.assert_array_equal(full["height"][:100], state[0][::-1])  # mirrored half
    np.testing.assert_array_equal(full["height"][100:], state[0])


def test_energy_jump_processes_with_zero_growth_are_the_constant_ones() -> None:
    """beta = 0: the variant's rate equals the paper's processes' to rounding (the same arithmetic
    with v / delta factored differently: a few ulps of each rate's scale)."""
    const = model_of("lead")
    variant = HeapModel.from_scene(load_scene("lead-beads", {"material.jump_law": "energy"}))
    assert variant.energy.name == "energy_relaxation_energy_jumps"
    for seed in range(3):
        state = random_state(const, seed)
        a, b = variant.evolution_rate(state, 0.0), const.evolution_rate(state, 0.0)
        scale = np.max(np.abs(b), axis=1, keepdims=True)
        assert np.all(np.abs(a - b) <= 1e-12 * scale)
    np.testing.assert_allclose(variant.initial_state(), const.initial_state(), rtol=1e-12, atol=1e-15)


def test_energy_jump_steady_faces_converge_to_the_numerical_profile() -> None:
    """With s = g / delta(e) the discrete steady state of the variant converges to EnergyJumpModel
    at second order (the trapezoidal rule for its ODEs): measured 1.997, 1.992 at Z0 = 1 cm.  At
    Z0 = 5 cm the observed order is irregular (1.1, 1.5, 4.8 from 100 to 800 cells) with errors
    below the constant-jump ones (1.8e-3 against 6.3e-3 at 100 cells); not traced further (the
    kink of max(e, 0), where e undershoots 0, is a suspect), so that case is left to the run test."""
    from heapflow import EnergyJumpModel

    errors = []
    for nx in (100, 200, 400):
        scene = load_scene(
            "lead-beads",
            {
                "numerics.nx": nx,
                "material.jump_law": "energy",
                "material.jump_growth": 0.3,
                "source.drop_height": 0.01,
            },
        )
        model = HeapModel.from_scene(scene)
        exact = EnergyJumpModel.from_scene(scene)
        n, dx = model.domain.n, model.domain.dx
        s = np.zeros(n + 1)
        for _ in range(200):
            e, g = model.steady_faces(s, exact.drop_height)
            s = np.concatenate(([0.0], model.closure.critical_slope(e, g)))
        faces = np.arange(1, n + 1) * dx
        errors.append(np.max(np.abs(e - exact.solve(faces)["energy"])) / exact.drop_height)
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.abs(orders - 2) < 0.05), orders  # measured 1.997, 1.992


def test_compositions_are_generated_modules_cached_on_disk(tmp_path, monkeypatch):
    """A composition is written once into the cache directory and gives the numpy rate (numba caches it there)."""
    from heapflow.numerics import compiled

    model = HeapModel.from_scene(load_scene("lead-beads", {"numerics.nx": 20}))
    monkeypatch.setenv("HEAPFLOW_CACHE_DIR", str(tmp_path))
    made = compiled.composition.__wrapped__(*model.kernels)  # bypass the in-process memo
    assert made.path is not None and made.path.parent == tmp_path and made.path.exists()
    args = model.compiled_args()
    state = model.initial_state()
    np.testing.assert_allclose(made.impl(state, 0.0, *args), model.evolution_rate(state), rtol=1e-13, atol=1e-18)
    again = compiled.composition.__wrapped__(*model.kernels)
    assert again.path == made.path, "the same composition maps to the same file"


def test_an_unwritable_cache_falls_back_to_compiling_in_memory(tmp_path, monkeypatch):
    from heapflow.numerics import compiled

    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("HEAPFLOW_CACHE_DIR", str(blocker / "cache"))
    model = HeapModel.from_scene(load_scene("lead-beads", {"numerics.nx": 20}))
    made = compiled.composition.__wrapped__(*model.kernels)
    assert made.path is None
    args = model.compiled_args()
    state = model.initial_state()
    np.testing.assert_allclose(made.impl(state, 0.0, *args), model.evolution_rate(state), rtol=1e-13, atol=1e-18)
