"""The errors of heapflow's time steppers."""

from __future__ import annotations

__all__ = ["StepperError", "step_budget_exceeded"]


class StepperError(RuntimeError):
    """The integrator failed (step size too small, or the state became non-finite)."""


def step_budget_exceeded(max_steps: int | None, t: float, step: float) -> StepperError:
    """The error of a stepper that has used up ``numerics.max_steps`` by time ``t`` (s)."""
    return StepperError(
        f"numerics.max_steps: {max_steps} steps taken by t = {t:g} s (step {step:.3g} s); the scene is stiffer "
        "than the solver gets through in that budget: raise numerics.max_steps, coarsen numerics.nx or loosen "
        "numerics.rtol"
    )
