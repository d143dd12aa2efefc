"""Numerical methods on the model: compiled compositions of its kernels, the Jacobian, banded LU, BDF2.

Knows the model and scene layers; imports neither py-pde nor any output library.
"""

from .errors import StepperError, step_budget_exceeded

__all__ = ["StepperError", "step_budget_exceeded"]
