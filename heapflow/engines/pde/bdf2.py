"""The py-pde face of heapflow's compiled BDF2 loop (:mod:`heapflow.numerics.bdf2`): ``numerics.solver = "bdf2"``."""

from __future__ import annotations

from typing import Any

import numpy as np
from pde.solvers.base import SolverBase

from ...numerics.bdf2 import COUNTERS, H_PREV, N_COUNTERS, N_SCALARS, STATUS, TAU, T
from ...numerics.compiled import composition
from ...numerics.errors import StepperError, step_budget_exceeded
from ...numerics.jacobian import HALF_BAND, band_limits

__all__ = ["BDF2Solver"]


class BDF2Solver(SolverBase):
    """heapflow's stiff stepper (``"bdf2"``); see the module docstring.

    Args:
        pde: a heapflow :class:`~heapflow.model.HeapPDE` (the loop needs the model's compiled
            composition and its banded Jacobian).
        rtol, atol: tolerances of the local error, relative and absolute (m for the height).
        first_step: the first step (s).
        max_steps: steps allowed in the whole run (None: no limit); more raise :class:`StepperError`.
    """

    name = "bdf2"

    def __init__(
        self,
        pde: Any,
        *,
        rtol: float = 1e-6,
        atol: float = 1e-9,
        first_step: float = 1e-6,
        max_steps: int | None = None,
        backend: str = "numba",
    ) -> None:
        super().__init__(pde, backend=backend)
        if not hasattr(pde, "model"):
            raise TypeError("bdf2 integrates heapflow's HeapPDE only (it needs the model's kernels)")
        self.rtol, self.atol = float(rtol), float(atol)
        self.first_step = float(first_step)
        self.max_steps = max_steps

    def make_stepper(self, state: Any, dt: float | None = None) -> Any:
        model = self.pde.model  # type: ignore[attr-defined]
        args = model.compiled_args()
        integrate = composition(*model.kernels).integrate
        nf, n = state.data.shape
        m = nf * n
        b = min(HALF_BAND, m - 1)
        mem = np.zeros((4, m))
        jac = np.zeros((2 * b + 1, m))
        kl, ku = band_limits(model)
        ab = np.zeros((m, 2 * kl + ku + 1))
        ipiv = np.zeros(m, dtype=np.int64)
        scal = np.zeros(N_SCALARS)
        counters = np.zeros(N_COUNTERS, dtype=np.int64)
        max_steps = self.max_steps if self.max_steps is not None else np.iinfo(np.int64).max
        closed = bool(model.edge.conserves_mass)
        handed: dict[str, Any] = {"t": None, "y": None}
        info = self.info
        info.update(dt=dt, steps=0, restarts=0, dt_adaptive=True, stochastic=False, method=self.name)

        def stepper(state_obj: Any, t_start: float, t_end: float) -> float:
            data = state_obj.data
            if handed["t"] != t_start or not np.array_equal(handed["y"], data):
                # first call, or the state was changed from outside: start afresh from it
                scal[:] = 0.0
                scal[T] = t_start
                scal[TAU] = dt if dt else self.first_step
                info["restarts"] += 1
            status = integrate(
                data,
                float(t_end),
                args,
                self.rtol,
                self.atol,
                max_steps,
                closed,
                mem,
                jac,
                ab,
                kl,
                ku,
                ipiv,
                scal,
                counters,
            )
            info.update({name: int(counters[k]) for k, name in enumerate(COUNTERS)})
            info["dt"] = float(scal[H_PREV])
            if status == 3:
                raise step_budget_exceeded(self.max_steps, scal[T], scal[TAU])
            if status != 0:
                raise StepperError(
                    f"bdf2 failed at t = {scal[T]:g} s: {STATUS[status]} ({info['error_rejections']} error "
                    f"rejections, {info['newton_failures']} Newton failures so far); the scene is outside what "
                    'the model can integrate, or try numerics.solver = "persistent-bdf"'
                )
            if not np.all(np.isfinite(data)):
                raise StepperError(f"the state became non-finite (NaN or Inf) by t = {t_end:g} s")
            handed["t"], handed["y"] = t_end, data.copy()
            return t_end

        return stepper
