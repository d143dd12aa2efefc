"""The transient model's processes and their assembly, without running a solver."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from heapflow import load_scene
from heapflow.engines.pde import HeapPDE
from heapflow.model import HeapModel
from heapflow.model.processes import DistributedSource, smooth_ramp, smooth_step

VARIANTS = {
    "lead": ("lead-beads", {}),
    "lead-open": ("lead-beads", {"cell.boundary": "open"}),
    "lead-fixed": ("lead-beads", {"source.funnel": "fixed"}),
    "lead-radius": ("lead-beads", {"source.radius": 0.01}),
    "glass": ("glass-beads", {"numerics.nx": 64}),
    "glass-open-fixed": ("glass-beads", {"numerics.nx": 64, "cell.boundary": "open", "source.funnel": "fixed"}),
    "glass-point": ("glass-beads", {"numerics.nx": 64, "source.radius": 0.0}),
    "lead-energy-jumps": ("lead-beads", {"material.jump_law": "energy", "material.jump_growth": 0.3}),
    "lead-radius-energy-jumps": (
        "lead-beads",
        {"source.radius": 0.0125, "material.jump_law": "energy", "material.jump_growth": 0.3},
    ),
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
    rhs = model.make_evolution_rate()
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


def hand_edge_flux(case: str, state: np.ndarray) -> float:
    """The flux out over the far edge face, from the scene by hand: 0 at a wall; at an open edge the flow
    law D F(s - g / delta(e)) phi(h) on the last face, with the surface meeting the floor half a cell beyond
    the last centre (s = h_{N-1} / (dx/2)), F the C1 ramp of width numerics.flux_smoothing, phi the C1 step
    over one jump length (docs/model.md), delta(e) = delta_0 + beta max(e, 0) for energy-dependent jumps."""
    name, overrides = VARIANTS[case]
    scene = load_scene(name, overrides)
    if scene.cell.boundary == "walls":
        return 0.0
    m = scene.material
    n = scene.numerics.nx // 2 if scene.source.position == "center" else scene.numerics.nx
    dx = (scene.cell.width / 2 if scene.source.position == "center" else scene.cell.width) / n
    h, e, g = state[0][-1], state[1][-1], state[2][-1]
    beta = m.jump_growth if m.jump_law == "energy" else 0.0
    excess = 2 * h / dx - g / (m.jump_length + beta * max(e, 0.0))
    eps = scene.numerics.flux_smoothing
    ramp = 0.0 if excess <= 0 else excess if excess >= eps else excess**2 * (2 * eps - excess) / eps**2
    y = min(max(h / m.jump_length, 0.0), 1.0)
    return scene.dynamics.mobility * ramp * y * y * (3 - 2 * y)


@pytest.mark.parametrize("case", list(VARIANTS))
def test_discrete_conservation(case: str) -> None:
    """sum(dh) dx = W_side - q_edge: the flux form loses nothing inside the domain.  W_side (the poured
    flux of the computed half or cell) and the edge flux are taken from the scene by hand, not from the
    model; the last cell is raised to a full floor layer with a supercritical edge face, so an open edge
    really drains (9e2 to 1e5 W_side for these rough states).  Round-off: the interior fluxes cancel in the
    sum, so its error is eps times the sum of |dh/dt| dx (the fluxes the sum cancels; up to 1e5 W_side
    here, hence 1e-11 of W_side); measured 0.02 to 0.19 of that, bound 1 times.  (The former
    approx(rel=1e-12) kept pytest's default abs=1e-12, 2e-7 of W_side.)"""
    name, overrides = VARIANTS[case]
    scene = load_scene(name, overrides)
    model = model_of(case)
    state = random_state(model, 1)
    state[0][-1] = max(state[0][-1], 2 * scene.material.jump_length)
    w_side = scene.source.flux / (2 if scene.source.position == "center" else 1)
    q_edge = hand_edge_flux(case, state)
    rate = model.evolution_rate(state, 0.0)[0]
    total = rate.sum() * model.domain.dx
    roundoff = np.finfo(float).eps * np.abs(rate).sum() * model.domain.dx
    assert abs(total - (w_side - q_edge)) <= roundoff
    if scene.cell.boundary == "open":
        assert q_edge > 1e-3 * w_side  # the edge drains: the balance is tested with an outflow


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
        "energy_relaxation_landing_zone",  # a funnel: grains bring their energy where they land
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


def test_every_composition_is_one_compiled_signature() -> None:
    """The processes of a role share one parameter type and differ by its kind, so numba compiles the
    right-hand side and the loops that have it inside once for every composition of processes."""
    import numba

    from heapflow.model import processes

    signatures = {str(numba.typeof(model_of(case).compiled_params())) for case in VARIANTS}
    assert len(signatures) == 1, signatures
    roles = {
        processes.EnergyParams: (
            processes.EnergyRelaxation(0.6, 1e-3, 0.1),
            processes.EnergyJumpRelaxation(0.6, 1e-3, 0.1, 0.3),
            processes.LandingZoneRelaxation(0.6, 1e-3, 0.1, 0.3, 0.01),
        ),
        processes.ClosureParams: (
            processes.SlopeClosure(5.0, 1e-3, 1e-3, 0.1),
            processes.EnergyJumpClosure(5.0, 1e-3, 1e-3, 0.1, 0.3),
        ),
        processes.InflowParams: (processes.TrackingFunnel(0.02), processes.FixedFunnel(0.02)),
        processes.SourceParams: (processes.PointSource(1e-4), processes.DistributedSource(1e-4, 0.01)),
        processes.EdgeParams: (
            processes.Wall(),
            processes.OpenEdge(processes.CriticalStateFlow(1.0, 1e-3, 1e-4, 2e-3)),
        ),
    }
    for role, members in roles.items():
        params = [member.params for member in members]
        assert all(type(p) is role for p in params)
        assert sorted(p.kind for p in params) == list(range(len(members)))  # each its own kind


@pytest.mark.parametrize("case", ["lead", "lead-radius-energy-jumps", "glass-energy-jumps-open-fixed"])
def test_compiled_roles_dispatch_by_the_kind_in_their_parameters(case: str) -> None:
    """Each role's generic function runs the kernel of the process's kind, in Python as in numba: its
    values are the numpy method's (the whole right-hand side is checked for every variant above)."""
    from heapflow.model import processes

    model = model_of(case)
    params = model.compiled_params()
    state = random_state(model)
    h, e, g = state
    n, dx = model.domain.n, model.domain.dx
    assert processes.inflow_energy(params.inflow, h, 0.0) == model.inflow.inflow(h, 0.0)
    np.testing.assert_array_equal(processes.referred_g(params.closure, e, g), model.closure.referred(e, g))
    s, q_edge = model.face_slopes(h, model.closure.referred(e, g))
    e_in = model.inflow.inflow(h, 0.0)
    out = np.empty(n)
    processes.energy_rate(params.energy, e, s, e_in, dx, out)
    np.testing.assert_allclose(out, model.energy.rate(e, s, e_in, dx), rtol=1e-13, atol=1e-13 * np.abs(out).max())
    processes.closure_rate(params.closure, e, g, e_in, dx, out)
    np.testing.assert_allclose(out, model.closure.rate(e, g, e_in, dx), rtol=1e-13, atol=1e-13 * np.abs(out).max())
    slopes = s.copy()
    assert processes.edge_flux(params.edge, h, model.closure.referred(e, g), slopes, dx) == pytest.approx(
        q_edge, rel=1e-13, abs=0.0
    )
    rate = np.zeros(n)
    processes.cell_source(params.source, rate, params.weights)
    np.testing.assert_allclose(rate, model.source.cell_rate(n, dx), rtol=1e-13, atol=0.0)


def _compiled_module(path, name: str, monkeypatch):  # type: ignore[no-untyped-def]
    """Import ``path`` as the module ``name`` afresh (new dispatchers: what a new process sees)."""
    import importlib.util
    import sys

    # no bytecode: a file rewritten within the same second at the same size would load its old .pyc
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, name, module)  # numba rebuilds a cached function's module by name
    spec.loader.exec_module(module)
    return module


KERNEL = """
from heapflow.model.jit import jit


@jit
def kernel(x):
    return {value} * x
"""

CALLER = """
from heapflow.model.jit import jit
from heapflow_test_kernel import kernel


@jit
def caller(x):
    return kernel(x) + 1.0
"""


def _fresh_caller(tmp_path, monkeypatch):  # type: ignore[no-untyped-def]
    _compiled_module(tmp_path / "heapflow_test_kernel.py", "heapflow_test_kernel", monkeypatch)
    return _compiled_module(tmp_path / "heapflow_test_caller.py", "heapflow_test_caller", monkeypatch).caller


def test_compiled_functions_are_cached_in_heapflow_cache_dir_and_an_edited_callee_invalidates(tmp_path, monkeypatch):
    """A jitted function is cached under $HEAPFLOW_CACHE_DIR and loaded by the next process; an edit of a
    function it calls from another file (as the BDF2 loop calls the kernels) is a cache miss, never the
    stale code: the cache is keyed to the fingerprint of all the sources, not to the caller's file."""
    from heapflow.model import jit

    cache = tmp_path / "cache"
    monkeypatch.setenv("HEAPFLOW_CACHE_DIR", str(cache))
    kernel_file = tmp_path / "heapflow_test_kernel.py"
    kernel_file.write_text(KERNEL.format(value=2.0))
    (tmp_path / "heapflow_test_caller.py").write_text(CALLER)
    monkeypatch.setattr(jit, "SOURCES", (*jit.SOURCES, kernel_file))  # the kernel's file is a source
    caller = _fresh_caller(tmp_path, monkeypatch)
    assert caller(3.0) == 7.0
    assert not caller.stats.cache_hits and caller.stats.cache_misses
    directory = Path(caller.stats.cache_path)
    assert directory.parent == cache and directory.name.startswith("numba-") and any(directory.iterdir())

    again = _fresh_caller(tmp_path, monkeypatch)
    assert again(3.0) == 7.0
    assert again.stats.cache_hits and not again.stats.cache_misses, "the next process loads it"

    before = jit.fingerprint(jit.SOURCES)
    kernel_file.write_text(KERNEL.format(value=5.0))
    assert jit.fingerprint(jit.SOURCES) != before
    edited = _fresh_caller(tmp_path, monkeypatch)
    assert edited(3.0) == 16.0, "the edited kernel, not the cached one"
    assert not edited.stats.cache_hits and edited.stats.cache_misses
    assert Path(edited.stats.cache_path) != directory


def test_a_source_edited_after_import_never_files_stale_code_under_its_new_fingerprint(tmp_path, monkeypatch):
    """A process compiles what it imported; if the file is edited before it saves, the entry must be filed
    under the fingerprint of the imported source, so that the next process, importing the edited file,
    compiles it afresh instead of loading the first process's code (the race of editing while running)."""
    from heapflow.model import jit

    monkeypatch.setenv("HEAPFLOW_CACHE_DIR", str(tmp_path / "cache"))
    kernel_file = tmp_path / "heapflow_test_kernel.py"
    kernel_file.write_text(KERNEL.format(value=2.0))
    (tmp_path / "heapflow_test_caller.py").write_text(CALLER)
    monkeypatch.setattr(jit, "SOURCES", (*jit.SOURCES, kernel_file))
    first = _fresh_caller(tmp_path, monkeypatch)  # imported with value 2
    kernel_file.write_text(KERNEL.format(value=5.0))  # edited before it compiles and saves
    assert first(3.0) == 7.0  # it runs what it imported
    later = _fresh_caller(tmp_path, monkeypatch)  # imports value 5
    assert later(3.0) == 16.0, "the edited kernel, not the code compiled from the old one"
    assert not later.stats.cache_hits


def test_the_fingerprint_covers_every_compiled_source(tmp_path) -> None:
    """Every module of heapflow.model and heapflow.numerics (the kernels, the right-hand side, the Jacobian,
    the banded LU, the loop) is a source of the fingerprint, and an edit of any changes it."""
    import heapflow.model.compiled
    import heapflow.model.processes
    import heapflow.numerics.banded
    import heapflow.numerics.bdf2
    import heapflow.numerics.jacobian
    from heapflow.model import jit

    sources = {path.resolve() for path in jit.SOURCES}
    compiled = (heapflow.model.processes, heapflow.model.compiled, heapflow.numerics.bdf2, heapflow.numerics.jacobian)
    for module in (*compiled, heapflow.numerics.banded):
        assert Path(str(module.__file__)).resolve() in sources
    copies = []
    for path in sorted(sources):
        copy = tmp_path / path.parent.name / path.name
        copy.parent.mkdir(exist_ok=True)
        copy.write_bytes(path.read_bytes())
        copies.append(copy)
    reference = jit.fingerprint(copies)
    assert reference == jit.fingerprint(sorted(sources)), "names and contents count, not where the tree is"

    kernel = next(c for c in copies if c.name == "processes.py")
    kernel.write_text(kernel.read_text().replace("2.0 * eps - z", "2.0 * eps - z + 0.0", 1))
    assert jit.fingerprint(copies) != reference


def test_stale_cache_entries_are_pruned(tmp_path, monkeypatch):
    """Saving into a new fingerprint directory keeps it and the KEEP - 1 most recently used others, and
    removes the rest and the generated modules of the earlier cache."""
    import os

    from heapflow.model import jit

    cache = tmp_path / "cache"
    cache.mkdir()
    for age in range(6):  # stale fingerprint directories, the oldest last
        stale = cache / f"numba-stale{age}"
        stale.mkdir()
        (stale / "entry.nbi").write_text("")
        os.utime(stale, (1e9 - age, 1e9 - age))
    (cache / "heapflow_composition_0123.py").write_text("# generated by heapflow.compiled")
    (cache / "__pycache__").mkdir()
    (cache / "__pycache__" / "heapflow_composition_0123.impl-1.py311.nbi").write_text("")
    monkeypatch.setenv("HEAPFLOW_CACHE_DIR", str(cache))
    kernel_file = tmp_path / "heapflow_test_kernel.py"
    kernel_file.write_text(KERNEL.format(value=2.0))
    (tmp_path / "heapflow_test_caller.py").write_text(CALLER)
    monkeypatch.setattr(jit, "SOURCES", (*jit.SOURCES, kernel_file, tmp_path / "heapflow_test_caller.py"))
    caller = _fresh_caller(tmp_path, monkeypatch)  # both functions in one fingerprint directory
    assert caller(1.0) == 3.0
    kept = sorted(p.name for p in cache.glob("numba-*"))
    assert kept == sorted([Path(caller.stats.cache_path).name, *(f"numba-stale{age}" for age in range(jit.KEEP - 1))])
    assert not list(cache.glob("heapflow_composition_*")) and not list(cache.glob("__pycache__/heapflow_composition_*"))


def test_an_unwritable_cache_falls_back_to_compiling_in_memory(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("HEAPFLOW_CACHE_DIR", str(blocker / "cache"))
    kernel_file = tmp_path / "heapflow_test_kernel.py"
    kernel_file.write_text(KERNEL.format(value=2.0))
    (tmp_path / "heapflow_test_caller.py").write_text(CALLER)
    caller = _fresh_caller(tmp_path, monkeypatch)
    assert caller(3.0) == 7.0
    assert blocker.read_text() == "not a directory"
    again = _fresh_caller(tmp_path, monkeypatch)
    assert again(3.0) == 7.0 and not again.stats.cache_hits, "nothing was cached"


def test_a_damaged_cache_entry_is_a_miss_and_is_written_again(tmp_path, monkeypatch):
    """An entry cut short (a power cut while numba wrote it, found by tests/test_kill_harness.py) made
    every run fail with "pickle data was truncated"; it is compiled again and saved anew."""
    monkeypatch.setenv("HEAPFLOW_CACHE_DIR", str(tmp_path / "cache"))
    kernel_file = tmp_path / "heapflow_test_kernel.py"
    kernel_file.write_text(KERNEL.format(value=2.0))
    (tmp_path / "heapflow_test_caller.py").write_text(CALLER)
    first = _fresh_caller(tmp_path, monkeypatch)
    assert first(3.0) == 7.0
    directory = Path(first.stats.cache_path)
    for which in ("*.nbc", "*.nbi"):  # the data, then the index
        for entry in directory.glob(which):
            entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])
        damaged = _fresh_caller(tmp_path, monkeypatch)
        assert damaged(3.0) == 7.0 and not damaged.stats.cache_hits
        again = _fresh_caller(tmp_path, monkeypatch)
        assert again(3.0) == 7.0 and again.stats.cache_hits, "written again"


def test_the_jump_law_is_one_law_in_every_form() -> None:
    """delta(e) = delta_0 + beta max(e, 0): the scalar, its compiled twin, the array twin and the steady model's."""
    from heapflow import EnergyJumpModel
    from heapflow.model.processes import _jump, jump_length, jump_length_at

    e = np.array([-0.02, 0.0, 1e-4, 0.013, 0.14])
    delta0, beta = 1.1e-3, 0.1
    scalar = np.array([jump_length_at(float(v), delta0, beta) for v in e])
    np.testing.assert_array_equal(
        scalar, [delta0, delta0, delta0 + beta * 1e-4, delta0 + beta * 0.013, delta0 + beta * 0.14]
    )
    np.testing.assert_array_equal(jump_length(e, delta0, beta), scalar)
    np.testing.assert_array_equal([_jump(float(v), delta0, beta) for v in e], scalar)
    model = EnergyJumpModel(0.5, 1e-3, delta0, 0.3, 0.05, jump_growth=beta)
    np.testing.assert_array_equal(model.jump(e), scalar)
    assert model.far_jump_length == jump_length_at(1e-3, delta0, beta)


@pytest.mark.parametrize("case", ["glass", "lead-radius", "lead-radius-energy-jumps"])
def test_landing_zone_march_is_the_zero_of_its_rate(case: str) -> None:
    """The landing zone's steady march solves its rate's discrete equations on a rough slope field
    too (the footprint's edge inside a face interval: lead-radius R = 1 cm, dx = 1 mm; 1.25 cm)."""
    model = model_of(case)
    assert model.energy.name == "energy_relaxation_landing_zone"
    n, dx = model.domain.n, model.domain.dx
    s = np.random.default_rng(3).normal(0.0, 1.0, n + 1)
    s[0] = 0.0
    e_in = model.inflow.drop_height
    e = model.energy.steady_march(s, e_in, dx)
    rate = model.energy.rate(e, s, e_in, dx)
    assert np.max(np.abs(rate)) < 1e-12 * model.energy.grain_speed / model.energy.jump_length * e_in


@pytest.mark.parametrize("case", list(VARIANTS))
def test_each_process_says_truly_whether_its_rates_are_affine(case: str) -> None:
    """``HeapModel.affine_energy_and_closure`` (each process's ``affine_in_state``) is what lets bdf2 keep the
    energy and closure rows of its Jacobian for the whole run, so it must be true exactly when those rates are
    affine in the state.  Along a segment between two random states (the source cell below the funnel, as in a
    run) the second difference ``f(a) + f(b) - 2 f((a + b)/2)`` of the compiled energy and closure rates is
    then rounding alone: each rate is a sum of a few terms, each below ``S = v / min(delta, dx) (max|e, g| + Z0 +
    delta max|s| + Gamma u)``, so four evaluations round to a few ``eps S`` (measured at most 0.3 eps S); the
    bound is 16 eps S.  The energy jump law (``delta(e)``) is nonlinear: measured 1.6e12 to 1.9e13 eps S, so
    anything above 1e6 eps S says so."""
    from heapflow.model.compiled import evolution_rate

    model = model_of(case)
    params = model.compiled_params()
    a, b = random_state(model, 1), random_state(model, 2)
    a[0, 0] = b[0, 0] = 0.0  # the source cell below a fixed funnel (e_in = Z0 - h_0 has its kink above)
    second = (
        evolution_rate(a, 0.0, params) + evolution_rate(b, 0.0, params) - 2 * evolution_rate(0.5 * (a + b), 0.0, params)
    )
    delta, dx = model.energy.jump_length, model.domain.dx
    slope = np.abs(np.diff(np.stack([a[0], b[0]]), axis=1)).max() / dx
    scale = (model.energy.grain_speed / min(delta, dx)) * (
        np.abs(np.stack([a[1:], b[1:]])).max()
        + model.inflow.drop_height
        + delta * slope
        + model.closure.gamma * model.closure.trap_energy
    )
    ratio = np.abs(second[1:]).max() / (np.finfo(float).eps * scale)
    if model.affine_energy_and_closure:
        assert ratio <= 16
    else:
        assert ratio > 1e6
    # the height rows hold the flow law's switches: never affine, and bdf2 takes them anew at every attempt
    assert np.abs(second[0]).max() > 1e6 * np.finfo(float).eps * np.abs(evolution_rate(a, 0.0, params)[0]).max()


@pytest.mark.parametrize("case", list(VARIANTS))
def test_a_cells_rates_from_its_stencil_are_the_whole_right_hand_sides_bit_for_bit(case: str) -> None:
    """``cell_rate`` (the Gauss-Seidel sweep's rates of one cell) repeats :func:`evolution_rate`'s
    arithmetic face by face, so each cell's three rates are its entries there exactly, on rough
    states that switch every branch, at every cell (the source's and the edge's included), and on
    strided views of an interleaved state as the sweep hands them."""
    from heapflow.model.compiled import cell_rate, evolution_rate

    model = model_of(case)
    params = model.compiled_params()
    for seed in range(3):
        state = random_state(model, seed)
        for t in (0.0, 17.0):
            whole = evolution_rate(state, t, params)
            z = np.ascontiguousarray(state.T).reshape(-1)  # interleaved, as bdf2 holds it
            h, e, g = z[0::3], z[1::3], z[2::3]
            cells = np.array([cell_rate(h, e, g, t, params, c) for c in range(model.domain.n)]).T
            np.testing.assert_array_equal(cells, whole)


@pytest.mark.parametrize("nx", [4, 6])
@pytest.mark.parametrize("case", ["lead", "glass-energy-jumps-open-fixed"])
def test_a_cells_rates_on_the_smallest_grids_are_the_whole_right_hand_sides(case: str, nx: int) -> None:
    """On the smallest grids (a centre pour of 4 or 6 cells computes 2 or 3) every cell is beside the
    source or the edge, and below 3 cells the wall's slope is the last face's, not extrapolated:
    ``cell_rate`` still equals ``evolution_rate`` exactly."""
    from heapflow.model.compiled import cell_rate, evolution_rate

    name, overrides = VARIANTS[case]
    model = HeapModel.from_scene(load_scene(name, {**overrides, "numerics.nx": nx}))
    params = model.compiled_params()
    state = random_state(model, seed=nx)
    whole = evolution_rate(state, 3.0, params)
    z = np.ascontiguousarray(state.T).reshape(-1)
    n = model.domain.n
    assert n <= 6
    cells = np.array([cell_rate(z[0::3], z[1::3], z[2::3], 3.0, params, c) for c in range(n)]).T
    np.testing.assert_array_equal(cells, whole)
