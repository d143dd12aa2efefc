"""Time steppers for the heap model, by the name ``numerics.solver`` gives.

The names and what each is are the scene layer's (:data:`heapflow.scene.SOLVERS`);
:data:`SOLVER_FACTORIES` maps each name to the factory of its solver.
``"auto"`` is ``"quasi-static"`` (:mod:`.quasi_static`) for ``dynamics.mobility = "inf"``, the
critical-state solver of the quasi-static limit (the only solver of that limit: any other is refused by
:func:`check_solver`), and for a finite D so large that the limit agrees with it to the tolerance
(:func:`auto_choice`: the mobility's offset of the steady shape below :data:`AUTO_LIMIT_SHARE` of the grid's
error of it), and else ``"bdf2"`` (:mod:`.bdf2`): variable-step BDF2
with a damped Newton method on the model's banded Jacobian, in one compiled
loop that is not restarted at tracker interrupts.  ``"persistent-bdf"``
(:mod:`.persistent_bdf`) is scipy's BDF (variable order 1 to 5) kept alive for
the whole run, with the same compiled Jacobian, driven step by step from Python
(about six times slower on the default scene; docs/performance.md).
``"scipy-sparse"`` is BDF through py-pde's ScipySolver (restarted at every
interrupt) with the Jacobian's sparsity pattern, ``"scipy"`` py-pde's stock use
(no pattern).  The other names are py-pde's own solvers; the
explicit ones start from a step inside their stability limit.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from pde.solvers import ScipySolver
from pde.solvers.base import SolverBase

from ...model import HeapModel, steady_model
from ...model.validity import mobility_shape_offset, wall_distance
from ...numerics.critical_state import discrete_steady_state, unsupported
from ...numerics.jacobian import jacobian_sparsity
from ...scene import SOLVERS, SceneError, Solver
from .bdf2 import BDF2Solver
from .persistent_bdf import PersistentBDF
from .quasi_static import QuasiStaticSolver

if TYPE_CHECKING:
    from ...scene import Scene
    from .pde import HeapPDE

__all__ = [
    "AUTO_LIMIT_SHARE",
    "EXPLICIT",
    "SOLVER_FACTORIES",
    "AutoChoice",
    "auto_choice",
    "auto_solver_note",
    "check_explicit_step",
    "check_solver",
    "chosen_solver",
    "explicit_step_limit",
    "make_solver",
]


def explicit_step_limit(model: HeapModel) -> float:
    """Largest stable step of forward Euler, estimated from the stiffest terms (s).

    Surface flow: ``dt <= dx^2 / (2 D)``; upwind advection with relaxation at
    the grains' rate: ``dt <= 1 / (v / dx + v (1 - r + Gamma) / delta)``.  In the quasi-static limit
    (``D = inf``) the flow's limit is 0: no explicit stepper integrates it (:func:`check_solver`).
    """
    dx = model.domain.dx
    flow = dx * dx / (2 * model.flow.mobility)
    v, delta = model.energy.grain_speed, model.energy.jump_length
    grains = 1.0 / (v / dx + v * (1 - model.energy.restitution + model.closure.gamma) / delta)
    return min(flow, grains)


#: py-pde's explicit steppers, bound by the stability limit of :func:`explicit_step_limit`.
EXPLICIT: tuple[Solver, ...] = ("euler", "runge-kutta", "adams-bashforth")


#: ``"auto"`` solves a finite mobility D as its quasi-static limit where D moves the steady shape by less than
#: this share of the grid's own error of the steady shape at the scene's nx (:func:`auto_choice`).  Why 1e-3 and
#: not 0.1: the steady shape is not the worst of it.  Over the filling heap (lead-beads, nx = 200, to t = 300 s,
#: every 10 s) bdf2 at D differs from the quasi-static run by 270 (D = 1e-2) to 700 (D = 50) times D's offset
#: of the steady shape (1.6e-2, 1.5e-3, 2.4e-4 of the relief at D = 1e-2, 1, 50, the largest on the small heap
#: of the first snapshots; the shape offsets 5.9e-5, 2.5e-6, 3.4e-7).  With 1e-3 the transient difference at
#: the switch point, about 1000 times the offset at most, is at most the grid's error of the steady shape: the
#: switch costs no more than the grid already does, in the steady shape and in the transient.  At nx = 200 it
#: switches lead-beads from D = 2 m2/s on (docs/model.md, "The quasi-static limit").
AUTO_LIMIT_SHARE = 1e-3


class AutoChoice(NamedTuple):
    """What ``numerics.solver = "auto"`` picks for a scene, and why (one line; "" for the plain choices)."""

    solver: Solver
    reason: str


#: The exact offset (two ODE solves over the cell) is computed only where the cell spans at most this many jumps
#: from the source to the wall (the built-in scenes: 50 to 100); beyond, the bound alone decides.
EXACT_OFFSET_JUMPS = 1e4
#: ... and only where the bound is at most this many times the share: the bound is measured 5.5 to 5.7 times
#: the exact offset (lead-beads, D = 1e-4 to 1e4), so above 10 times the share the exact one is above it too
#: (and a far-off scene, W = 1e308, never reaches the ODEs, whose excess slope would stall them).
BOUND_OVER_OFFSET = 10.0


def _limit_agreement(scene: Scene) -> tuple[float, float, str] | None:
    """``(offset, grid error, how)``, both over the closed form's relief: D's offset of the steady shape
    (:func:`~heapflow.model.validity.mobility_shape_offset`) and the quasi-static solver's error of it at the
    scene's nx (:func:`~heapflow.numerics.critical_state.discrete_steady_state` against ``steady_model``, O(n));
    None where the limit has no steady shape to compare (a fixed funnel), is not built (an open edge), or the
    numbers are not finite.  The bound (the excess slope integrated, an upper bound of the offset) is tried
    first: where it is below the share already, above :data:`BOUND_OVER_OFFSET` times it, or the cell spans more
    than :data:`EXACT_OFFSET_JUMPS` jumps (a scene far from a laboratory heap, whose ODEs would take long), it
    is the offset."""
    if scene.source.funnel == "fixed" or scene.cell.boundary != "walls":
        return None
    limit = scene.with_overrides({"dynamics.mobility": math.inf})
    try:
        with np.errstate(all="ignore"):
            model = HeapModel.from_scene(limit)
            if unsupported(model)[0]:
                return None
            x = model.domain.centres
            closed = np.asarray(steady_model(limit).solve(x)["height"], dtype=float)
            relief = float(np.ptp(closed))
            if not (math.isfinite(relief) and relief > 0):
                return None
            h = discrete_steady_state(model)[0]
            grid = float(np.max(np.abs((h - h.mean()) - (closed - closed.mean())))) / relief
            if not math.isfinite(grid):
                return None
            offset, how = mobility_shape_offset(scene, x, exact=False)
            jumps = wall_distance(scene) / scene.material.jump_length
            share = AUTO_LIMIT_SHARE * grid * relief
            near = share < offset <= BOUND_OVER_OFFSET * share  # the exact offset may still be below the share
            if near and scene.source.radius <= 0 and jumps <= EXACT_OFFSET_JUMPS:
                offset, how = mobility_shape_offset(scene, x)
    except (ArithmeticError, ValueError, RuntimeError):  # a model beyond float64: bdf2 and its refusals
        return None
    if not math.isfinite(offset):
        return None
    return offset / relief, grid, how


@functools.lru_cache(maxsize=64)
def auto_choice(scene: Scene) -> AutoChoice:
    """``"auto"``'s solver: ``"quasi-static"`` at ``dynamics.mobility = inf``; at a finite D, ``"quasi-static"``
    too where ``offset <= AUTO_LIMIT_SHARE * grid``, ``offset`` the finite mobility's offset of the steady shape
    and ``grid`` the grid's error of it at the scene's nx (both over the relief, :func:`_limit_agreement`), and
    ``D eps >= W_side`` (``eps = numerics.flux_smoothing``: the excess slope ``q / D`` inside the flow law's C1
    ramp on the whole line, where the finite-D law is itself a smoothed critical state and bdf2's Newton
    stalls; without it a coarse grid, whose error is large, would switch a D whose flow has its own dynamics,
    such as the Hopf pair of ``material.gamma = 1`` at the scene's D = 1e-2 and nx = 40), with the reason
    naming D and both numbers; else ``"bdf2"``.  A named solver is kept as it is."""
    name = scene.numerics.solver
    if name != "auto":
        return AutoChoice(name, "")
    mobility = scene.dynamics.mobility
    if math.isinf(mobility):
        return AutoChoice("quasi-static", "")
    side_flux = scene.source.flux / 2 if scene.source.position == "center" else scene.source.flux
    eps = scene.numerics.flux_smoothing
    if eps > 0 and mobility * eps < side_flux:  # the flux leaves F's ramp somewhere: a flow D resolves
        return AutoChoice("bdf2", "")
    found = _limit_agreement(scene)
    if found is None or found[0] > AUTO_LIMIT_SHARE * found[1]:
        return AutoChoice("bdf2", "")
    offset, grid, how = found
    return AutoChoice(
        "quasi-static",
        f"dynamics.mobility = {mobility:g} m2 s-1 solved as its quasi-static limit: D moves the steady shape by "
        f"{offset:.2g} of the relief ({how}), below {AUTO_LIMIT_SHARE:g} of the grid's error of it at "
        f"numerics.nx = {scene.numerics.nx}, {grid:.2g}, and the flux inside the flow law's ramp (D eps >= "
        'W_side); numerics.solver = "bdf2" integrates the finite D',
    )


def chosen_solver(scene: Scene) -> Solver:
    """The solver ``numerics.solver`` means: ``"auto"`` is ``"quasi-static"`` at ``dynamics.mobility = inf`` and
    where a finite D agrees with that limit to the tolerance (:func:`auto_choice`), else ``"bdf2"``."""
    return auto_choice(scene).solver


def auto_solver_note(scene: Scene) -> str:
    """Why ``"auto"`` solves the scene's finite D as the quasi-static limit ("" where it does not): for the
    ``solver`` attribute and ``heapflow run``'s summary."""
    return auto_choice(scene).reason


def check_solver(model: HeapModel, scene: Scene) -> None:
    """Refuse (SceneError, one line) a solver that does not solve the scene's model: the quasi-static limit
    (``dynamics.mobility = inf``) with any solver but ``"quasi-static"`` (or ``"auto"``), ``"quasi-static"``
    at a finite mobility, and the quasi-static limit of a scene whose edge or source it does not build."""
    name, limit = scene.numerics.solver, math.isinf(scene.dynamics.mobility)
    if limit and name not in ("auto", "quasi-static"):
        raise SceneError(
            "numerics.solver",
            f'got "{name}", which integrates a finite mobility; dynamics.mobility = inf (the quasi-static '
            'limit) is solved by "quasi-static" only; allowed with it: "auto" or "quasi-static"',
        )
    if name == "quasi-static" and not limit:
        raise SceneError(
            "numerics.solver",
            f'"quasi-static" solves the limit dynamics.mobility = inf, and the scene has '
            f"dynamics.mobility = {scene.dynamics.mobility:g} m2 s-1; allowed: dynamics.mobility = inf with it, "
            'or another solver ("auto")',
        )
    if limit:
        key, why = unsupported(model)
        if key:
            raise SceneError(key, why)


def check_explicit_step(model: HeapModel, scene: Scene) -> float:
    """``numerics.dt`` for an explicit stepper, refused (SceneError) above its stability limit; 0 if unset.

    Checks first that the solver solves the scene's model (:func:`check_solver`): the engine calls this
    before any file is touched."""
    check_solver(model, scene)
    dt = scene.numerics.dt
    if scene.numerics.solver not in EXPLICIT or dt == 0:
        return 0.0
    limit = explicit_step_limit(model)
    if dt > limit:
        raise SceneError(
            "numerics.dt",
            f"{dt:g} s is above the stability limit of the explicit {scene.numerics.solver} stepper for this scene, "
            f"{limit:.3g} s = min(dx^2/(2 D), 1/(v/dx + v (1 - r + Gamma)/delta)); use numerics.dt <= {limit:.3g}, "
            'or 0 for half of it, or an implicit solver (numerics.solver = "auto")',
        )
    steps = scene.numerics.t_end / dt
    if steps > scene.numerics.max_steps:  # py-pde's compiled loop runs to the next snapshot without a signal check
        raise SceneError(
            "numerics.dt",
            f"{dt:g} s needs {steps:.3g} steps to numerics.t_end = {scene.numerics.t_end:g} s, more than "
            f"numerics.max_steps = {scene.numerics.max_steps}; use numerics.dt >= "
            f"{scene.numerics.t_end / scene.numerics.max_steps:.3g} s (or 0: half the stability limit), a shorter "
            'numerics.t_end, or an implicit solver (numerics.solver = "auto")',
        )
    return dt


#: What a solver factory makes of a scene: the py-pde solver, and the initial step for the controller.
SolverFactory = Callable[["HeapPDE", "HeapModel", "Scene"], tuple[Any, float | None]]


def _bdf2(pde: HeapPDE, model: HeapModel, scene: Scene) -> tuple[Any, float | None]:
    n = scene.numerics
    return BDF2Solver(pde, rtol=n.rtol, atol=n.atol, error_norm=n.error_norm, max_steps=n.max_steps), None


def _quasi_static(pde: HeapPDE, model: HeapModel, scene: Scene) -> tuple[Any, float | None]:
    n = scene.numerics
    solver = QuasiStaticSolver(
        pde,
        rtol=n.rtol,
        atol=n.atol,
        error_norm=n.error_norm,
        max_step=scene.output.interval,
        max_steps=n.max_steps,
    )
    return solver, None


def _auto(pde: HeapPDE, model: HeapModel, scene: Scene) -> tuple[Any, float | None]:
    """``"quasi-static"`` at ``dynamics.mobility = inf`` and where a finite D agrees with it, else ``"bdf2"``
    (:func:`chosen_solver`)."""
    return SOLVER_FACTORIES[chosen_solver(scene)](pde, model, scene)


def _persistent_bdf(pde: HeapPDE, model: HeapModel, scene: Scene) -> tuple[Any, float | None]:
    n = scene.numerics
    return PersistentBDF(pde, rtol=n.rtol, atol=n.atol, sparsity=jacobian_sparsity(model), max_steps=n.max_steps), None


def _scipy_sparse(pde: HeapPDE, model: HeapModel, scene: Scene) -> tuple[Any, float | None]:
    n = scene.numerics
    return ScipySolver(
        pde, backend="numba", method="BDF", rtol=n.rtol, atol=n.atol, jac_sparsity=jacobian_sparsity(model)
    ), None


def _scipy(pde: HeapPDE, model: HeapModel, scene: Scene) -> tuple[Any, float | None]:
    n = scene.numerics
    return ScipySolver(pde, backend="numba", method="BDF", rtol=n.rtol, atol=n.atol), None


def _py_pde(pde: HeapPDE, model: HeapModel, scene: Scene) -> tuple[Any, float | None]:
    """One of py-pde's own steppers by its name, started from numerics.dt or half the explicit stability limit."""
    name = scene.numerics.solver
    dt = check_explicit_step(model, scene) or 0.5 * explicit_step_limit(model)
    kwargs: dict[str, Any] = {"backend": "numba"}
    if name == "runge-kutta":
        kwargs.update(adaptive=True, tolerance=scene.numerics.rtol)
    return SolverBase.from_name(name, pde, **kwargs), dt


#: The factory of every time stepper ``numerics.solver`` may name; the names and their descriptions
#: are the scene layer's (:data:`heapflow.scene.SOLVERS`), and this module refuses to import when the
#: two lists differ.
SOLVER_FACTORIES: dict[Solver, SolverFactory] = {
    "auto": _auto,
    "euler": _py_pde,
    "runge-kutta": _py_pde,
    "adams-bashforth": _py_pde,
    "implicit": _py_pde,
    "crank-nicolson": _py_pde,
    "scipy": _scipy,
    "scipy-sparse": _scipy_sparse,
    "persistent-bdf": _persistent_bdf,
    "bdf2": _bdf2,
    "quasi-static": _quasi_static,
}

if set(SOLVER_FACTORIES) != set(SOLVERS):  # pragma: no cover - a declaration error
    raise ImportError(
        "heapflow.engines.pde.solvers: the solver factories "
        f"{sorted(SOLVER_FACTORIES)} differ from the scene's solver names {sorted(SOLVERS)}"
    )


#: The solvers that control each step's local error against ``numerics.atol`` (and rtol); py-pde's own
#: steppers do not (a fixed step, or runge-kutta's tolerance alone).
ATOL_SOLVERS: frozenset[Solver] = frozenset({"auto", "scipy", "scipy-sparse", "persistent-bdf", "bdf2", "quasi-static"})


def make_solver(pde: HeapPDE, model: HeapModel, scene: Scene) -> tuple[Any, float | None]:
    """The py-pde solver for the scene, and the initial step to hand to the controller."""
    return SOLVER_FACTORIES[scene.numerics.solver](pde, model, scene)
