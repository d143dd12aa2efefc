"""Numerical methods on the model: the Jacobian by coloured differences, banded LU, the compiled BDF2 loop.

Knows the model and scene layers; imports neither py-pde nor any output library.
"""

from .errors import StepperError, step_budget_exceeded

__all__ = ["StepperError", "step_budget_exceeded"]
