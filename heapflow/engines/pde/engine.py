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

import dataclasses
import math
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pde.solvers import Controller

from ...model import HeapModel, steady_model
from ...model.heap import STATE_FIELDS
from ...model.validity import LAB_SCALE, extreme_key
from ...scene import OutputSize, SceneError
from ..base import Emit, EngineError, Outcome, Progress, ResumeError, Snapshot, SteadyWindow
from .pde import HeapPDE
from .solvers import ATOL_SOLVERS, auto_solver_note, check_explicit_step, chosen_solver, make_solver
from .trackers import FunnelTracker, SnapshotTracker, SteadyTranslationTracker, cell_outflow

if TYPE_CHECKING:
    from collections.abc import Mapping

    from numpy.typing import NDArray

    from ...model import CellGrid
    from ...scene import Scene

__all__ = ["PDEEngine", "implausible_state", "plausible_bounds", "steady_fill_time"]

#: py-pde's stop reason when a KeyboardInterrupt reached its controller's loop.
PY_PDE_INTERRUPTED = "User interrupted simulation"

#: py-pde's stop reason at ``t_end``.
PY_PDE_FINAL_TIME = "Reached final time"

#: ``solver`` attribute of ``numerics.solver = "auto"``.
AUTO_SOLVER = "auto (bdf2: compiled variable-step BDF2, Newton on the banded Jacobian)"
#: ... and of ``"auto"`` in the quasi-static limit, ``dynamics.mobility = inf``.
AUTO_QUASI_STATIC = "auto (quasi-static: the critical-state projection, isotonic regression, step doubling)"


def auto_solver(scene: Scene) -> str:
    """The ``solver`` attribute of ``numerics.solver = "auto"``: what :func:`chosen_solver` picks, and why where
    it solves a finite mobility as the quasi-static limit (:func:`~.solvers.auto_solver_note`)."""
    if chosen_solver(scene) != "quasi-static":
        return AUTO_SOLVER
    note = auto_solver_note(scene)
    return f"{AUTO_QUASI_STATIC}; {note}" if note else AUTO_QUASI_STATIC


#: Factor on the height that the poured area allows, and on the energy and slope scales of a state
#: (:func:`plausible_bounds`).
PLAUSIBLE_MARGIN = 10.0


def plausible_bounds(scene: Scene, model: HeapModel, t: float) -> tuple[float, float, float, float]:
    """``(h_min, h_max, e_max, g_max)``: what a state of ``scene`` at time ``t`` can hold, generously.

    Heights stay above the floor (to within one floor layer, ``jump_length``: the flow stops on a bare
    floor, which keeps h >= 0 to the solver's tolerance; measured -2e-11 m at Z0 = 0), and the cell holds at
    most the area poured, ``W t``: no cell of width dx can stand higher than ``W t / dx`` (the
    whole pour in one cell), walls or open edges alike; :data:`PLAUSIBLE_MARGIN` times that, plus
    the drop height and a floor layer, bounds a height.  A grain's energy is its impact energy plus
    what it gained falling down the heap, ``e <= Z0 + relief`` (docs/model.md, Eq. 2), so
    ``|e| <= margin (Z0 + u + h_max)``.  The slope variable integrates the closure,
    ``delta dg/dx = Gamma (u - e)``, over at most ``L / delta`` jumps from the source, so
    ``|g| <= margin (gamma_inf + (1 + Gamma L / delta) (Z0 + u + h_max))``.
    Measured over the built-in scenes and their variants (side, open, fixed funnel, funnel radius,
    energy jump law, Gamma 1e-3 to 1, Z0 0 to 1 m, 600 to 3000 s): heights reach 0.05 of their bound,
    energies and slope variables up to 0.9 of their scales before the margin (the slope variable at Z0 = 0).
    """
    m, src = scene.material, scene.source
    floor = m.jump_length
    h_max = PLAUSIBLE_MARGIN * src.flux * max(t, 0.0) / model.domain.dx + src.drop_height + floor
    energy = src.drop_height + m.trap_energy + h_max
    e_max = PLAUSIBLE_MARGIN * energy
    gamma_inf = (1.0 - m.restitution) * m.trap_energy / m.restitution
    g_max = PLAUSIBLE_MARGIN * (gamma_inf + (1.0 + m.gamma * model.domain.length / m.jump_length) * energy)
    return -floor, h_max, e_max, g_max


def implausible_state(scene: Scene, model: HeapModel, t: float, state: NDArray[np.float64]) -> str:
    """Why ``state`` (height, energy, slope variable) at ``t`` cannot be one of ``scene``'s run, or "".

    The bounds are :func:`plausible_bounds`; the message names the first value outside them, where
    it is (from the source) and the bound."""
    if not 0.0 <= t:
        return f"a time before the start, t = {t:g} s"
    if state.shape != (3, model.domain.n):
        return f"a state of shape {state.shape}, this scene's has {(3, model.domain.n)}"
    h_min, h_max, e_max, g_max = plausible_bounds(scene, model, t)
    dx = model.domain.dx
    h, e, g = state
    checks = (
        ("height", h, h_min, h_max, 0.5),  # h on the cell centres, e and g on the faces downstream
        ("energy", e, -e_max, e_max, 1.0),
        ("slope variable", g, -g_max, g_max, 1.0),
    )
    for what, values, low, high, offset in checks:
        bad = np.flatnonzero(~((values >= low) & (values <= high)))
        if bad.size:
            k = int(bad[0])
            where = f"{(k + offset) * dx:.3g} m from the source"
            limit = f"at least {low:.3g} m" if values[k] < low else f"at most {high:.3g} m"
            return f"{what} {values[k]:.3g} m at {where}; {limit}"
    return ""


def steady_fill_time(scene: Scene, model: HeapModel) -> float:
    """``A / W``: the least time (s) to the steady state of a closed cell poured from an empty floor.

    The translating state is the closed form ``h_cf`` (docs/model.md) raised by a constant, every cell
    covered, so its area is at least ``A = integral (h_cf - min h_cf) dx`` over the computed cells, and
    the source pours ``W`` (the computed half's): it cannot come before ``A / W``.  Lead-beads: 1000 s
    (steady at 1290 s); Z0 = 10 m: 3.2e5 s.  0 where the closed form is no reference (open edges) or
    cannot be evaluated."""
    if scene.cell.boundary != "walls":
        return 0.0
    distance = (np.arange(model.domain.n) + 0.5) * model.domain.dx
    try:
        with np.errstate(all="ignore"):
            height = np.asarray(steady_model(scene).solve(distance)["height"], dtype=float)
    except (ValueError, ArithmeticError):
        return 0.0
    if not np.all(np.isfinite(height)):
        return 0.0
    return float(np.sum(height - height.min()) * model.domain.dx / model.source_flux)


def _check_start(scene: Scene, model: HeapModel, initial: NDArray[np.float64]) -> None:
    """Refuse (SceneError, one line, before any file is touched) a scene whose initial state or rates
    overflow float64, naming the key farthest from a laboratory heap's scale
    (:func:`heapflow.model.validity.extreme_key`): the stepper would fail at t = 0 on them."""
    with np.errstate(all="ignore"):
        if math.isinf(scene.dynamics.mobility):  # the quasi-static limit has no rate: its faces are a march
            rates = initial
        else:
            rates = model.evolution_rate(initial, 0.0) if np.all(np.isfinite(initial)) else initial
    bad = np.argwhere(~np.isfinite(rates))
    if not bad.size:
        return
    field, k = (int(i) for i in bad[0])
    what = ("the initial " if rates is initial else "the rate of the initial ") + STATE_FIELDS[field].replace("_", " ")
    key, decades = extreme_key(scene)
    raise SceneError(
        key,
        f"got {float(scene.get(key)):g}: {what} is beyond float64 ({rates[field, k]:g} at "
        f"{(k + 0.5) * model.domain.dx:.3g} m from the source; {key} is the key farthest from a laboratory heap's "
        f"scale, {decades:.0f} decades from {LAB_SCALE[key]:g}); allowed: a value whose model stays finite",
    )


#: A failed run names the key farthest from a laboratory heap's scale when it is more than this many
#: decades from it (the stability matrix's scenes a million times off, such as dynamics.mobility x 1e6,
#: integrate; a failure there is the solver's, not the scene's).
FAR_DECADES = 6.0


def _far_key(scene: Scene) -> str:
    """``"; KEY = VALUE is N decades from a laboratory heap's SCALE"`` for the key of
    :func:`heapflow.model.validity.extreme_key` when it is more than :data:`FAR_DECADES` off, else ``""``."""
    key, decades = extreme_key(scene)
    if decades <= FAR_DECADES:
        return ""
    return f"; {key} = {float(scene.get(key)):g} is {decades:.0f} decades from a laboratory heap's {LAB_SCALE[key]:g}"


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
        self.steady = SteadyTranslationTracker(
            model,
            self.interval,
            scene.numerics.steady_tol,
            t_end=self.t_end,
            t_fill=steady_fill_time(scene, model),
            atol=scene.numerics.atol if scene.numerics.solver in ATOL_SOLVERS else 0.0,
        )
        self.window: int = self.steady.confirm + 1
        # the way to the steady state, with t_end as the ceiling (see snapshot())
        self.progress = Progress(100.0, "%", "heapflow run")
        self.t_start = 0.0
        with np.errstate(all="ignore"):  # an overflow is refused in one line, not warned about by numpy
            self.initial: NDArray[np.float64] = model.initial_state()
        _check_start(scene, model, self.initial)
        self.state_shape: tuple[int, int] | None = (int(self.initial.shape[0]), int(self.initial.shape[1]))
        self.resumed = False
        #: The solver's checkpoint at the last restored snapshot (:meth:`restore`), else None.
        self.checkpoint: Mapping[str, NDArray[np.float64]] | None = None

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
            if steady.status():
                status += f"; {steady.status()}"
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
        self,
        times: NDArray[np.float64],
        states: NDArray[np.float64],
        series: Mapping[str, NDArray[np.float64]],
        checkpoint: Mapping[str, NDArray[np.float64]] | None = None,
    ) -> list[Snapshot]:
        for t, data in zip(times, states, strict=True):  # before anything else: a foreign state would
            why = implausible_state(self.scene, self.model, float(t), data)  # run for minutes, then fail
            if why:
                raise ResumeError(
                    f"the partial file's snapshot at t = {float(t):g} s is not a state of this scene ({why})"
                )
        done = []
        stored = series.get("cumulative_outflow")
        for k, (t, data) in enumerate(zip(times, states, strict=True)):
            drained = float(stored[k]) if stored is not None and self.open else None
            done.append(self.snapshot(float(t), {}, data, drained))  # observed by the steady tracker
        self.t_start, self.initial = float(times[-1]), states[-1]
        self.resumed = True
        self.checkpoint = checkpoint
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
        # bdf2 keeps its whole state at each snapshot: a resumed run goes on from it bit for bit
        checkpoints = hasattr(solver, "checkpoint")
        if checkpoints and self.checkpoint is not None:
            solver.resume_from(self.checkpoint)

        def take(t: float, fields: dict[str, Any], data: NDArray[np.float64]) -> None:
            snap = self.snapshot(t, fields, data, solver.drained * self.edges if exact else None)
            if checkpoints:
                snap = dataclasses.replace(snap, checkpoint=solver.checkpoint)  # copied if a sink keeps it
            emit(snap)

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
            raise EngineError(f"failed at t = {t:g} s: {exc}{_far_key(scene)}") from exc
        reason = str(controller.info.get("stop_reason", "unknown"))
        regime = self.steady.regime
        if reason == PY_PDE_FINAL_TIME and regime is not None and not self.steady.reached:
            reason = f"{reason}; {regime.detail}"  # the state the run is in at t_end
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
            "solver": scene.numerics.solver if scene.numerics.solver != "auto" else auto_solver(scene),
            "rhs_evaluations": str(solver.info.get("rhs_evaluations", solver.info.get("steps", ""))),
            "model_processes": ", ".join(model.process_names),
            **attrs_open,
        }
        if self.resumed:
            attrs["resumed_at"] = f"{self.t_start:g} s"
        if reason == PY_PDE_INTERRUPTED:
            return Outcome("", interrupted=True, attrs=attrs)
        return Outcome(reason, steady_time=steady_time, attrs=attrs)
