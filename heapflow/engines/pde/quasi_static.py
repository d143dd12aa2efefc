r"""The py-pde face of the critical-state solver (:mod:`heapflow.numerics.critical_state`): ``numerics.solver =
"quasi-static"``, what ``"auto"`` picks for ``dynamics.mobility = "inf"``.

The state keeps the transient model's layout, ``(h, e, g)`` on the cells and faces, so snapshots, trackers,
a resumed run and the derived results are those of any other solver; ``e`` and ``g`` are the discrete
steady faces of ``h`` (the quasi-static energy).  Each step is the L2 projection of ``h_n + tau S`` onto
the surfaces nowhere steeper than critical (docs/model.md, "The quasi-static limit"), the step ``tau``
controlled by step doubling against ``numerics.rtol`` and ``numerics.atol`` in bdf2's error norm
(``numerics.error_norm``), and bounded by ``output.interval``.  Centre and side pours, a point source or a funnel's
radius, a tracking or a fixed funnel, both jump laws; walls only: an open edge is refused
(:func:`heapflow.numerics.critical_state.unsupported`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pde.solvers.base import SolverBase

from ...numerics.critical_state import (
    COUNTERS,
    MAX_STEPS,
    OK,
    STATUS,
    CriticalStateParams,
    advance,
    new_counts,
    new_loop,
    unsupported,
)
from ...numerics.errors import StepperError, step_budget_exceeded
from ...numerics.norms import norm_code

__all__ = ["CHUNK_STEPS", "QuasiStaticSolver"]

#: Steps of one call of the compiled loop (between calls a Ctrl-C or SIGTERM is honoured).
CHUNK_STEPS = 200


class QuasiStaticSolver(SolverBase):
    """heapflow's critical-state stepper (``"quasi-static"``); see the module docstring.

    Args:
        pde: a heapflow :class:`~heapflow.engines.pde.HeapPDE` whose model has walls.
        rtol, atol: tolerances of the local error of h, relative and absolute (m), as for bdf2.
        error_norm: the norm of the local error over the cells, ``"volume"`` or ``"rms"``, as for bdf2.
        max_step: the longest step (s); the run's ``output.interval``.
        first_step: the first step (s).
        max_steps: steps allowed in the whole run (None: no limit); more raise :class:`StepperError`.
    """

    name = "quasi-static"

    def __init__(
        self,
        pde: Any,
        *,
        rtol: float = 1e-6,
        atol: float = 1e-9,
        error_norm: str = "volume",
        max_step: float = 10.0,
        first_step: float = 1e-3,
        max_steps: int | None = None,
        backend: str = "numba",
    ) -> None:
        super().__init__(pde, backend=backend)
        model = getattr(pde, "model", None)
        if model is None:
            raise TypeError("quasi-static integrates heapflow's HeapPDE only (it needs the model's processes)")
        key, why = unsupported(model)
        if key:
            raise ValueError(f"{key}: {why}")
        self.rtol, self.atol = float(rtol), float(atol)
        self.error_norm = error_norm
        self._norm = norm_code(error_norm)
        self.max_step, self.first_step = float(max_step), float(first_step)
        self.max_steps = max_steps

    def make_stepper(self, state: Any, dt: float | None = None) -> Any:
        model = self.pde.model  # type: ignore[attr-defined]
        params = CriticalStateParams.from_model(model)
        n = int(state.data.shape[1])
        loop = new_loop(0.0, self.first_step, n)
        counters = new_counts()
        max_steps = self.max_steps if self.max_steps is not None else np.iinfo(np.int64).max
        handed_t, handed_y = np.full(1, np.nan), np.full(state.data.shape, np.nan)
        info = self.info
        info.update(dt=dt, steps=0, restarts=0, dt_adaptive=True, stochastic=False, method=self.name)

        def stepper(state_obj: Any, t_start: float, t_end: float) -> float:
            data = state_obj.data
            if handed_t[0] != t_start or not np.array_equal(handed_y, data):
                # first call, or the state was changed from outside (a resumed run): start afresh from it
                loop[:] = new_loop(t_start, dt if dt else self.first_step, n)
                info["restarts"] += 1
            work = np.ascontiguousarray(data)  # one layout for the compiled loop (py-pde's data is a view)
            while True:
                budget = min(max_steps, int(counters[0]) + CHUNK_STEPS)
                status = advance(
                    work,
                    float(t_end),
                    params,
                    self.rtol,
                    self.atol,
                    self.max_step,
                    budget,
                    loop,
                    counters,
                    self._norm,
                )
                data[...] = work
                if not (status == MAX_STEPS and budget < max_steps):
                    break
            info.update({name: int(counters[k]) for k, name in enumerate(COUNTERS)})
            info["dt"] = float(loop[1])
            if status == MAX_STEPS:
                raise step_budget_exceeded(self.max_steps, float(loop[0]), float(loop[1]))
            if status != OK:
                raise StepperError(
                    f"quasi-static failed at t = {float(loop[0]):g} s: {STATUS[status]} "
                    f"({info['error_rejections']} error rejections, {info['picard_failures']} Picard failures)"
                )
            if not np.all(np.isfinite(data)):
                raise StepperError(f"the state became non-finite (NaN or Inf) by t = {t_end:g} s")
            handed_t[0] = t_end
            handed_y[...] = data
            return t_end

        return stepper
