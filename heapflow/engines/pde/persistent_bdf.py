r"""A stiff time stepper for py-pde that keeps its state across tracker interrupts.

The heap model is stiff: the energy relaxes within a jump (``v / delta`` of
10^2 to 10^4 per second), the surface diffusively (``D / dx^2``), while the heap
rises at 10^-5 to 10^-4 m/s.  py-pde's explicit steppers must stay below the
fastest of these rates, and its scipy stepper starts ``solve_ivp`` afresh at
every tracker interrupt: a new first step, a new Jacobian, order one again.
With snapshots every 10 s of simulated time that restart dominates a run.

:class:`PersistentBDF` (registered with py-pde as ``"persistent-bdf"``) keeps one
``scipy.integrate.BDF`` integrator for the whole run: variable order (1 to 5),
variable step with error control, Newton iterations on a Jacobian built by
finite differences with column grouping from the model's sparsity pattern.  At
an interrupt it hands py-pde the state interpolated from the integrator's dense
output, which is of the method's order and keeps every linear invariant (the
heap's mass), and goes on from where it is.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pde.solvers.base import SolverBase

from ...model.compiled import evolution_rate
from ...numerics.errors import StepperError, step_budget_exceeded
from ...numerics.jacobian import make_jacobian

__all__ = ["PersistentBDF"]


class PersistentBDF(SolverBase):
    """scipy's BDF kept alive across interrupts; see the module docstring.

    Args:
        pde: the py-pde PDE; ``pde.jacobian_sparsity()`` (or ``sparsity``) gives the Jacobian's pattern.
        rtol, atol: tolerances of the local error.
        sparsity: structural nonzeros of the Jacobian (scipy sparse), or None for a dense one; used
            when the Jacobian is left to scipy's grouped finite differences.
        max_steps: steps allowed in the whole run (None: no limit); more raise :class:`StepperError`.
        compiled_jacobian: for a heapflow PDE, build the Jacobian with the compiled coloured
            finite differences of :mod:`heapflow.numerics.jacobian` (mass-exact) instead of scipy's ``num_jac``.
        backend: py-pde backend for the right-hand side ("numba" by default).
    """

    name = "persistent-bdf"

    def __init__(
        self,
        pde: Any,
        *,
        rtol: float = 1e-6,
        atol: float = 1e-9,
        sparsity: Any = None,
        compiled_jacobian: bool = True,
        max_steps: int | None = None,
        backend: str = "numba",
    ) -> None:
        super().__init__(pde, backend=backend)
        self.rtol, self.atol = rtol, atol
        self.sparsity = sparsity
        self.compiled_jacobian = compiled_jacobian
        self.max_steps = max_steps

    def _jacobian(self) -> tuple[Any, dict[str, int]]:
        """The model's compiled Jacobian (:mod:`heapflow.numerics.jacobian`) when the PDE is heapflow's, else None."""
        if not self.compiled_jacobian or not hasattr(self.pde, "model"):
            return None, {}
        return make_jacobian(self.pde.model)

    def make_stepper(self, state: Any, dt: float | None = None) -> Any:
        from scipy.integrate import BDF

        self._select_backend(state)
        model = getattr(self.pde, "model", None)
        rhs: Any
        if model is not None and self.backend.name == "numba":
            # the cached compiled right-hand side itself: no per-run wrapper to compile (0.2 s a run)
            params = model.compiled_params()

            def rhs(data: np.ndarray, t: float) -> Any:
                # float(t): scipy starts from the t_span handed in, an int at t = 0, which would be a
                # signature of its own (compiled a second time)
                return evolution_rate(data, float(t), params)

        else:
            rhs = self.backend.make_pde_rhs(self.pde, state)
        shape = state.data.shape
        pattern = self.sparsity
        if pattern is None and hasattr(self.pde, "jacobian_sparsity"):
            pattern = self.pde.jacobian_sparsity()
        info = self.info
        info.update(
            dt=dt, steps=0, restarts=0, dt_adaptive=True, stochastic=False, method="scipy BDF, kept across interrupts"
        )

        def fun(t: float, y: np.ndarray) -> np.ndarray:
            return np.asarray(rhs(y.reshape(shape), t)).ravel()

        memory: dict[str, Any] = {"bdf": None, "handed": None}

        jac, jac_counts = self._jacobian()

        def start(t0: float, y0: np.ndarray) -> Any:
            info["restarts"] += 1
            if jac is not None:
                return BDF(fun, t0, y0, t_bound=np.inf, rtol=self.rtol, atol=self.atol, jac=jac, first_step=dt)
            return BDF(fun, t0, y0, t_bound=np.inf, rtol=self.rtol, atol=self.atol, jac_sparsity=pattern, first_step=dt)

        def stepper(state_obj: Any, t_start: float, t_end: float) -> float:
            y_now = state_obj.data.ravel()
            bdf, handed = memory["bdf"], memory["handed"]
            if bdf is None or handed is None or handed[0] != t_start or not np.array_equal(handed[1], y_now):
                bdf = start(t_start, y_now.copy())  # first call, or the state was changed from outside
            while bdf.t < t_end:
                message = bdf.step()
                info["steps"] += 1
                if bdf.status == "failed":
                    raise StepperError(f"BDF failed at t = {bdf.t:g} s: {message}")
                if self.max_steps is not None and info["steps"] >= self.max_steps:
                    raise step_budget_exceeded(self.max_steps, bdf.t, bdf.step_size)
            y = bdf.dense_output()(t_end) if bdf.t > t_end else bdf.y.copy()
            if not np.all(np.isfinite(y)):
                raise StepperError(f"the state became non-finite (NaN or Inf) by t = {t_end:g} s")
            state_obj.data[...] = y.reshape(shape)
            memory["bdf"], memory["handed"] = bdf, (t_end, y.copy())
            info["dt"] = float(bdf.step_size) if bdf.step_size is not None else None
            info["rhs_evaluations"] = int(bdf.nfev) + jac_counts.get("rhs_evaluations", 0)
            info["jacobians"] = int(bdf.njev)
            info["factorisations"] = int(bdf.nlu)
            return t_end

        return stepper
