"""Time steppers for the heap model, by the name ``numerics.solver`` gives.

``"auto"`` is ``"bdf2"`` (:mod:`heapflow.implicit`): variable-step BDF2
with a damped Newton method on the model's banded Jacobian, in one compiled
loop that is not restarted at tracker interrupts.  ``"persistent-bdf"``
(:mod:`heapflow.stiff`) is scipy's BDF (variable order 1 to 5) kept alive for
the whole run, with the same compiled Jacobian, driven step by step from Python
(about six times slower on the default scene; docs/performance.md).
``"scipy-sparse"`` is BDF through py-pde's ScipySolver (restarted at every
interrupt) with the Jacobian's sparsity pattern, ``"scipy"`` py-pde's stock use
(no pattern).  The other names are py-pde's own solvers; the
explicit ones start from a step inside their stability limit.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pde.solvers import ScipySolver
from pde.solvers.base import SolverBase

from ...numerics.jacobian import jacobian_sparsity
from ...scene import SceneError
from .bdf2 import BDF2Solver
from .persistent_bdf import PersistentBDF

if TYPE_CHECKING:
    from ...model import HeapModel
    from ...scene import Scene
    from .pde import HeapPDE

__all__ = ["EXPLICIT", "check_explicit_step", "explicit_step_limit", "make_solver"]


def explicit_step_limit(model: HeapModel) -> float:
    """Largest stable step of forward Euler, estimated from the stiffest terms (s).

    Surface flow: ``dt <= dx^2 / (2 D)``; upwind advection with relaxation at
    the grains' rate: ``dt <= 1 / (v / dx + v (1 - r + Gamma) / delta)``.
    """
    dx = model.domain.dx
    flow = dx * dx / (2 * model.flow.mobility)
    v, delta = model.energy.grain_speed, model.energy.jump_length
    grains = 1.0 / (v / dx + v * (1 - model.energy.restitution + model.closure.gamma) / delta)
    return min(flow, grains)


#: py-pde's explicit steppers, bound by the stability limit of :func:`explicit_step_limit`.
EXPLICIT = ("euler", "runge-kutta", "adams-bashforth")


def check_explicit_step(model: HeapModel, scene: Scene) -> float:
    """``numerics.dt`` for an explicit stepper, refused (SceneError) above its stability limit; 0 if unset."""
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
    return dt


def make_solver(pde: HeapPDE, model: HeapModel, scene: Scene) -> tuple[Any, float | None]:
    """The py-pde solver for the scene, and the initial step to hand to the controller."""
    name = scene.numerics.solver
    rtol, atol = scene.numerics.rtol, scene.numerics.atol
    if name in ("auto", "bdf2"):
        return BDF2Solver(pde, rtol=rtol, atol=atol, max_steps=scene.numerics.max_steps), None
    if name == "persistent-bdf":
        return PersistentBDF(
            pde, rtol=rtol, atol=atol, sparsity=jacobian_sparsity(model), max_steps=scene.numerics.max_steps
        ), None
    if name == "scipy-sparse":
        return ScipySolver(
            pde, backend="numba", method="BDF", rtol=rtol, atol=atol, jac_sparsity=jacobian_sparsity(model)
        ), None
    if name == "scipy":
        return ScipySolver(pde, backend="numba", method="BDF", rtol=rtol, atol=atol), None
    dt = check_explicit_step(model, scene) or 0.5 * explicit_step_limit(model)
    kwargs: dict[str, Any] = {"backend": "numba"}
    if name == "runge-kutta":
        kwargs.update(adaptive=True, tolerance=rtol)
    return SolverBase.from_name(name, pde, **kwargs), dt
