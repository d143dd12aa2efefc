"""The py-pde face of heapflow's compiled BDF2 loop (:mod:`heapflow.numerics.bdf2`): ``numerics.solver = "bdf2"``."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
from pde.solvers.base import SolverBase

from ...numerics.bdf2 import COUNTERS, MAX_STEPS, OK, STATUS, integrate, new_counts, new_loop_state, workspace
from ...numerics.errors import StepperError, step_budget_exceeded
from ...numerics.jacobian import HALF_BAND, band_limits
from ...numerics.norms import norm_code

__all__ = ["CHUNK_STEPS", "BDF2Solver"]

#: Steps of one call of the compiled loop: the loop state persists between calls (the trajectory is
#: the same), and a signal is honoured between them, within about a second even where a step takes
#: milliseconds (nx = 3200: 2 ms) and the next snapshot is far away in simulated time.
CHUNK_STEPS = 200


class BDF2Solver(SolverBase):
    """heapflow's stiff stepper (``"bdf2"``); see the module docstring.

    Args:
        pde: a heapflow :class:`~heapflow.engines.pde.HeapPDE` (the loop needs the model's compiled
            parameters, :meth:`heapflow.model.HeapModel.compiled_params`, and its banded Jacobian).
        rtol, atol: tolerances of the local error, relative and absolute (m for the height).
        error_norm: the norm of the local error over the cells, ``"volume"`` or ``"rms"``
            (:mod:`heapflow.numerics.norms`).
        first_step: the first step (s).
        max_steps: steps allowed in the whole run (None: no limit); more raise :class:`StepperError`.

    In an open cell the loop also integrates the outflow over the edges by the BDF2 formula of the
    heights (:func:`heapflow.numerics.bdf2.drained_next`): :attr:`drained` is that integral (m2, the
    computed domain's edge) at the end of the last call, from :attr:`drained` as set before the
    first (a resumed run sets it to what it had).
    """

    name = "bdf2"

    def __init__(
        self,
        pde: Any,
        *,
        rtol: float = 1e-6,
        atol: float = 1e-9,
        error_norm: str = "volume",
        first_step: float = 1e-6,
        max_steps: int | None = None,
        backend: str = "numba",
    ) -> None:
        super().__init__(pde, backend=backend)
        if not hasattr(pde, "model"):
            raise TypeError("bdf2 integrates heapflow's HeapPDE only (it needs the model's kernels)")
        self.rtol, self.atol = float(rtol), float(atol)
        self.error_norm = error_norm
        self._norm = norm_code(error_norm)
        self.first_step = float(first_step)
        self.max_steps = max_steps
        #: The outflow over the computed domain's open edge integrated from the start (m2).
        self.drained = 0.0
        self._live: dict[str, np.ndarray] | None = None  # the stepper's arrays (make_stepper)
        self._resume: Mapping[str, np.ndarray] | None = None

    def checkpoint(self) -> dict[str, np.ndarray] | None:
        """The stepper's whole state (copies): its workspace, loop record, counters and the state and time
        it handed back last (NaN before the first step: the stepper then starts afresh, as the run
        did), from which :meth:`resume_from` continues bit for bit; None before :meth:`make_stepper`.
        Taken at a snapshot, it continues the run from that snapshot exactly as the run would have
        gone on (the loop's steps do not depend on where py-pde interrupts it)."""
        if self._live is None:
            return None
        return {name: np.array(value, copy=True) for name, value in self._live.items()}

    def resume_from(self, checkpoint: Mapping[str, np.ndarray]) -> None:
        """Continue from :meth:`checkpoint`'s arrays at the next :meth:`make_stepper` (a resumed run).

        The stepper then goes on from the loop's own last states, not afresh from the snapshot it is
        handed (which is the checkpoint's ``handed_y``, at ``handed_t``)."""
        self._resume = checkpoint

    def make_stepper(self, state: Any, dt: float | None = None) -> Any:
        model = self.pde.model  # type: ignore[attr-defined]
        params = model.compiled_params()
        nf, n = state.data.shape
        kl, ku = band_limits(model)
        ws = workspace(nf, n, min(HALF_BAND, nf * n - 1), kl, ku)
        loop = new_loop_state(0.0, 0.0)
        counters = new_counts()
        max_steps = self.max_steps if self.max_steps is not None else np.iinfo(np.int64).max
        closed = bool(model.edge.conserves_mass)
        inflow, dx = float(model.source_flux), float(model.domain.grid.dx)
        constant_rows = model.affine_energy_and_closure  # Newton takes only the height rows anew
        handed_t, handed_y = np.full(1, np.nan), np.full((nf, n), np.nan)
        live = {**ws._asdict(), "loop": loop, "counters": counters, "handed_t": handed_t, "handed_y": handed_y}
        if self._resume is not None and _fits(live, self._resume):
            for name, target in live.items():
                target[...] = self._resume[name]
            self.drained = float(loop["drained_out"][0])
        elif self._resume is not None:  # another heapflow's: started afresh from the snapshot handed in
            warnings.warn(
                "the solver checkpoint beside the partial file is not this heapflow's: the run goes on from its "
                "last snapshot afresh (the same solution to the tolerances, not bit for bit)",
                stacklevel=2,
            )
        self._live = live
        info = self.info
        info.update(dt=dt, steps=0, restarts=0, dt_adaptive=True, stochastic=False, method=self.name)

        def stepper(state_obj: Any, t_start: float, t_end: float) -> float:
            data = state_obj.data
            if handed_t[0] != t_start or not np.array_equal(handed_y, data):
                # first call, or the state was changed from outside: start afresh from it
                loop[:] = new_loop_state(t_start, dt if dt else self.first_step, self.drained)
                info["restarts"] += 1
            # the loop works on a C-contiguous copy (py-pde's data is a view beside the ghost cells): the
            # loop is compiled for that one layout, which heapflow's other callers hand it too
            work = np.ascontiguousarray(data)
            while True:  # in chunks of CHUNK_STEPS: between them Python runs, and a Ctrl-C or SIGTERM is raised
                budget = min(max_steps, int(counters["steps"][0]) + CHUNK_STEPS)
                status = integrate(
                    work,
                    float(t_end),
                    params,
                    self.rtol,
                    self.atol,
                    budget,
                    closed,
                    kl,
                    ku,
                    ws,
                    loop,
                    counters,
                    inflow,
                    dx,
                    self._norm,
                    constant_rows,
                )
                data[...] = work  # before Python runs: the state and the loop's checkpoint agree
                if not (status == MAX_STEPS and budget < max_steps):
                    break
            self.drained = float(loop["drained_out"][0])
            info.update({name: int(counters[name][0]) for name in COUNTERS})
            info["dt"] = float(loop["h_prev"][0])
            t_now, tau = float(loop["t"][0]), float(loop["tau"][0])
            if status == MAX_STEPS:
                raise step_budget_exceeded(self.max_steps, t_now, tau)
            if status != OK:
                raise StepperError(
                    f"bdf2 failed at t = {t_now:g} s: {STATUS[status]} ({info['error_rejections']} error "
                    f"rejections, {info['newton_failures']} Newton failures so far); the scene is outside what "
                    'the model can integrate, or try numerics.solver = "persistent-bdf"'
                )
            if not np.all(np.isfinite(data)):
                raise StepperError(f"the state became non-finite (NaN or Inf) by t = {t_end:g} s")
            handed_t[0] = t_end
            handed_y[...] = data
            return t_end

        return stepper


def _fits(live: dict[str, np.ndarray], stored: Mapping[str, np.ndarray]) -> bool:
    """Whether a checkpoint has the stepper's arrays, each of the same name, shape and type."""
    return set(stored) == set(live) and all(
        stored[name].shape == target.shape and stored[name].dtype == target.dtype for name, target in live.items()
    )
