"""The pde engine: the transient heap model on py-pde's controller, with heapflow's trackers and solvers.

:class:`PDEEngine` builds the :class:`HeapModel` of a scene (checking an explicit
stepper's ``numerics.dt`` before any file is touched), and :meth:`PDEEngine.run`
integrates it with the solver of ``numerics.solver``: a snapshot every
``output.interval`` (:class:`SnapshotTracker`), until the profile translates rigidly
(:class:`SteadyTranslationTracker`), the heap reaches a fixed funnel
(:class:`FunnelTracker`) or ``numerics.t_end``; with open edges the state may become
stationary instead (the outflow equals the inflow), and every snapshot carries the
``outflow`` of the cell (:func:`cell_outflow`) and its integral from the start,
``cumulative_outflow``: integrated by the stepper with the heights where it can (bdf2,
the default: by the BDF2 formula itself, so inflow = outflow + storage holds to Newton's
tolerance), else by the trapezoidal rule over the snapshots.  Ctrl-C inside py-pde's loop ends the
run cleanly ("User interrupted simulation"): it becomes an interrupted outcome.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pde.solvers import Controller

from ...model import HeapModel
from ...scene import OutputSize
from ..base import Emit, EngineError, Outcome, Progress, ResumeError, Snapshot, SteadyWindow
from .pde import HeapPDE
from .solvers import check_explicit_step, make_solver
from .trackers import FunnelTracker, SnapshotTracker, SteadyTranslationTracker, cell_outflow

if TYPE_CHECKING:
    from collections.abc import Mapping

    from numpy.typing import NDArray

    from ...model import CellGrid
    from ...scene import Scene

__all__ = ["PDEEngine"]

#: py-pde's stop reason when a KeyboardInterrupt reached its controller's loop.
PY_PDE_INTERRUPTED = "User interrupted simulation"

#: ``solver`` attribute of ``numerics.solver = "auto"``.
AUTO_SOLVER = "auto (bdf2: compiled variable-step BDF2, Newton on the banded Jacobian)"


class PDEEngine:
    """The transient PDE model of a scene (``engine = "pde"``, the default)."""

    name: ClassVar[str] = "pde"
    title: ClassVar[str] = "heapflow run"
    resumable: ClassVar[bool] = True
    steady_window: ClassVar[SteadyWindow] = "detected"

    @staticmethod
    def output_size(scene: Scene) -> OutputSize:
        """The run's snapshots: the fields on the cell, and the model state (three fields on the
        computed half or whole cell) with ``t`` and the funnel's drop height, ``t_end / interval + 1`` times."""
        nx = scene.numerics.nx
        snapshots = math.floor(scene.numerics.t_end / scene.output.interval) + 1
        per = nx * len(scene.output.variables) + 3 * (nx // 2 if scene.source.position == "center" else nx) + 2
        return OutputSize(snapshots, per, "output.interval")

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.model = model = HeapModel.from_scene(scene)
        check_explicit_step(model, scene)  # before any file is touched
        self.pde = HeapPDE(model)
        self.grid: CellGrid = model.domain.grid
        names: tuple[str, ...] = tuple(scene.output.variables)
        if scene.source.funnel == "fixed":
            names += ("drop_height",)
        self.open = scene.cell.boundary == "open"
        if self.open:  # the area flux out over the open edges, and its integral: time series
            names += ("outflow", "cumulative_outflow")
        # both edges of a centre pour: the computed half's edge flux counts twice
        self.edges = 2.0 if model.domain.mirrored else 1.0
        self.last_outflow: tuple[float, float, float] | None = None  # (t, outflow, cumulative) of the last snapshot
        self.names = names
        self.dx: float = self.grid.dx
        self.interval = scene.output.interval
        self.t_end = scene.numerics.t_end
        self.steady = SteadyTranslationTracker(model, self.interval, scene.numerics.steady_tol)
        self.window: int = self.steady.confirm + 1
        # the way to the steady state, with t_end as the ceiling (see snapshot())
        self.progress = Progress(100.0, "%", "heapflow run")
        self.t_start = 0.0
        self.initial: NDArray[np.float64] = model.initial_state()
        self.state_shape: tuple[int, int] | None = (int(self.initial.shape[0]), int(self.initial.shape[1]))
        self.resumed = False

    def snapshot(
        self, t: float, fields: dict[str, Any], data: NDArray[np.float64], drained: float | None = None
    ) -> Snapshot:
        """The snapshot at ``t``, with its progress: the steady tracker observes it first (its own
        interrupt at the same time then changes nothing), and the percentage is the larger of the
        way to the steady state (:meth:`SteadyTranslationTracker.fraction`) and of ``t / t_end``.

        Open cells: ``drained`` is the outflow integrated to ``t`` (m2, the whole cell) where the
        stepper or the file has it; else the last snapshot's plus the trapezoid since."""
        steady = self.steady
        steady.observe(float(t), data[0])
        share = max(steady.fraction(), min(max(float(t) / self.t_end, 0.0), 1.0))
        if steady.reached:
            status = f"steady since t = {steady.steady_time:g} s"
        elif steady.history and math.isfinite(steady.spread):
            status = f"t = {t:g} s, residual {steady.spread:.1e} (tol {steady.tol:g})"
        else:
            status = f"t = {t:g} s"
        if self.open:  # also for the restored snapshots: the driver's history integrates it
            outflow = cell_outflow(self.model, data)
            if drained is None:
                if self.last_outflow is None:
                    drained = 0.0
                else:
                    t0, outflow0, drained0 = self.last_outflow
                    drained = drained0 + 0.5 * (outflow0 + outflow) * (float(t) - t0)
            self.last_outflow = (float(t), outflow, drained)
            fields = {**fields, "outflow": np.asarray(outflow), "cumulative_outflow": np.asarray(drained)}
        return Snapshot(float(t), fields, self.model.domain.to_cell(data[0]), data, 100.0 * share, status)

    def restore(
        self, times: NDArray[np.float64], states: NDArray[np.float64], series: Mapping[str, NDArray[np.float64]]
    ) -> list[Snapshot]:
        done = []
        stored = series.get("cumulative_outflow")
        for k, (t, data) in enumerate(zip(times, states, strict=True)):
            drained = float(stored[k]) if stored is not None and self.open else None
            done.append(self.snapshot(float(t), {}, data, drained))  # observed by the steady tracker
        self.t_start, self.initial = float(times[-1]), states[-1]
        self.resumed = True
        if self.t_start >= self.t_end:
            raise ResumeError(f"the run already reached numerics.t_end = {self.t_end:g} s")
        return done

    def run(self, emit: Emit) -> Outcome:
        model, scene = self.model, self.scene

        solver, dt = make_solver(self.pde, model, scene)
        # the stepper integrates the outflow (bdf2), from what a resumed run had
        exact = self.open and hasattr(solver, "drained")
        if exact and self.last_outflow is not None:
            solver.drained = self.last_outflow[2] / self.edges

        def take(t: float, fields: dict[str, Any], data: NDArray[np.float64]) -> None:
            emit(self.snapshot(t, fields, data, solver.drained * self.edges if exact else None))

        snapshots = SnapshotTracker(
            model, self.names, take, self.interval, after=self.t_start if self.resumed else None
        )
        trackers: list[Any] = [snapshots]
        if scene.source.funnel == "fixed":
            trackers.append(FunnelTracker(model, self.interval))
        trackers.append(self.steady)
        state = self.pde.make_state(self.initial)
        controller = Controller(solver, t_range=(self.t_start, self.t_end), tracker=trackers)
        try:
            controller.run(state, dt=dt)
        except Exception as exc:
            t = controller.diagnostics.get("last_tracker_time", float("nan"))
            raise EngineError(f"failed at t = {t:g} s: {exc}") from exc
        reason = str(controller.info.get("stop_reason", "unknown"))
        steady_time = self.steady.steady_time if self.steady.reached else None
        if self.open:
            attrs_open = {
                "stationary_state_reached": "yes" if self.steady.stationary else "no",
                "outflow_integration": "by the stepper's formula (bdf2)" if exact else "trapezoidal over the snapshots",
            }
        else:
            attrs_open = {}
        attrs = {
            "steady_state_reached": "yes" if steady_time is not None else "no",
            "solver": scene.numerics.solver if scene.numerics.solver != "auto" else AUTO_SOLVER,
            "rhs_evaluations": str(solver.info.get("rhs_evaluations", solver.info.get("steps", ""))),
            "model_processes": ", ".join(model.process_names),
            **attrs_open,
        }
        if self.resumed:
            attrs["resumed_at"] = f"{self.t_start:g} s"
        if reason == PY_PDE_INTERRUPTED:
            return Outcome("", interrupted=True, attrs=attrs)
        return Outcome(reason, steady_time=steady_time, attrs=attrs)
