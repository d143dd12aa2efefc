"""A transient run: scene -> assembled model -> py-pde solver and trackers -> Dataset / netCDF.

:func:`run` streams snapshots every ``output.interval`` of simulated time (to
the netCDF file when a path is given), stops when the profile translates
rigidly (or at ``numerics.t_end``, or when a fixed funnel is buried), and then
adds the derived results: ``translation_speed``, ``steady_shape``,
``steady_time``, the fit residual, the mass balance (closed cells) and the
deviation from the analytic profile, with ``stop_reason`` as an attribute.
"""

from __future__ import annotations

import collections
import contextlib
import os
import signal
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np
import xarray as xr
from pde.solvers import Controller
from pde.trackers.base import TrackerBase

from .analysis import fit_translation, mass_balance_error, shape_deviation, steady_profile
from .engines.automaton import Automaton, downhill_slope
from .engines.pde import (
    FunnelTracker,
    HeapPDE,
    ProgressTracker,
    SnapshotTracker,
    SteadyTranslationTracker,
    check_explicit_step,
    make_solver,
)
from .io import OutputFileError, SnapshotFile, SnapshotMemory, finish_run, global_attributes
from .model import CellGrid, HeapModel
from .scene import check_resources

if TYPE_CHECKING:
    from .scene import Scene

__all__ = ["RunError", "run"]


class RunError(RuntimeError):
    """A run that failed; the snapshots computed before the failure are kept."""


class _History:
    """What the derived results need, whatever output.variables says: the area under the
    height at every snapshot, and the last few full heights (the steady window)."""

    def __init__(self, model: HeapModel, keep: int) -> None:
        self.model = model
        self.times: list[float] = []
        self.area: list[float] = []
        self.window: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=keep)

    def add(self, t: float, data: np.ndarray) -> None:
        if self.times and t <= self.times[-1]:
            return  # already recorded (the first interrupt of a resumed run)
        h = self.model.domain.to_cell(data[0])
        self.times.append(float(t))
        self.area.append(float(h.sum() * self.model.domain.grid.dx))
        self.window.append((float(t), h.copy()))

    def heights(self) -> xr.DataArray:
        grid = self.model.domain.grid
        t = np.array([w[0] for w in self.window])
        return xr.DataArray(np.array([w[1] for w in self.window]), dims=("t", "x"), coords={"t": t, "x": grid.x})


def _output_names(scene: Scene) -> tuple[str, ...]:
    names = tuple(scene.output.variables)
    if scene.source.funnel == "fixed":
        names += ("drop_height",)
    return names


def run(
    scene: Scene,
    path: str | os.PathLike[str] | None = None,
    *,
    progress: bool = False,
    history: str | None = None,
    overwrite: bool = False,
    resume: bool = False,
) -> xr.Dataset:
    """Run ``scene`` and return its Dataset (written to ``path`` if given).

    The engine is the scene's: the transient PDE model (default) or, with
    ``engine = "automaton"``, the lattice automaton (:mod:`heapflow.automaton`).
    With a path, snapshots stream to ``path + ".part"``, which becomes ``path``
    when the run ends; an existing file is refused unless ``overwrite``.  A run
    interrupted (Ctrl-C, SIGTERM) keeps the partial file and returns what it
    holds; ``resume=True`` continues it from its last snapshot.
    ``progress`` draws a progress bar; ``history`` replaces the file's history entry
    (the command line passes the command as typed).
    Raises :class:`RunError` when the solver fails or the state turns
    non-finite; the partial file then holds every snapshot written before, and says why.
    """
    check_resources(scene, "run")
    if scene.engine == "automaton":
        if resume:
            raise OutputFileError("--resume: automaton runs are not resumable (they take seconds); run again")
        return run_automaton(scene, path, progress=progress, history=history, overwrite=overwrite)
    model = HeapModel.from_scene(scene)
    check_explicit_step(model, scene)  # before any file is touched
    pde = HeapPDE(model)
    grid = model.domain.grid
    names = _output_names(scene)
    attrs = global_attributes(scene, f"heapflow run: {scene.name}", "run")
    if history:
        attrs["history"] = history
    interval, t_end = scene.output.interval, scene.numerics.t_end
    steady = SteadyTranslationTracker(model, interval, scene.numerics.steady_tol)
    recorded = _History(model, keep=steady.confirm + 1)
    t_start, initial = 0.0, model.initial_state()
    sink: SnapshotFile | SnapshotMemory
    if path is not None and resume:
        sink = SnapshotFile.reopen(path, scene.to_toml())
        times = np.asarray(sink.nc["t"][: sink.count], dtype=float)  # the complete records only
        states = np.asarray(sink.nc["model_state"][: sink.count], dtype=float)
        for t, state_data in zip(times, states, strict=True):
            recorded.add(float(t), state_data)
            steady.observe(float(t), state_data[0])
        t_start, initial = float(times[-1]), states[-1]
        if t_start >= t_end:
            sink.abandon(str(sink.nc.getncattr("stop_reason")))
            raise OutputFileError(f"--resume: the run already reached numerics.t_end = {t_end:g} s")
    elif path is not None:
        sink = SnapshotFile(path, attrs, grid, names, state_shape=initial.shape, overwrite=overwrite)
    else:
        sink = SnapshotMemory(names)
    state = pde.make_state(initial)
    snapshots = SnapshotTracker(model, names, sink.append, interval, after=t_start if resume else None)
    trackers: list[Any] = [snapshots, _HistoryTracker(recorded, interval)]
    if progress:
        trackers.append(ProgressTracker(t_end, interval))
    if scene.source.funnel == "fixed":
        trackers.append(FunnelTracker(model, interval))
    trackers.append(steady)
    solver, dt = make_solver(pde, model, scene)
    controller = Controller(solver, t_range=(t_start, t_end), tracker=trackers)
    started = time.perf_counter()
    try:
        with _sigterm_as_interrupt():
            controller.run(state, dt=dt)
    except Exception as exc:
        reason = f"failed at t = {controller.diagnostics.get('last_tracker_time', float('nan')):g} s: {exc}"
        kept = ""
        if isinstance(sink, SnapshotFile):
            part = sink.abandon(reason)
            kept = f"; {sink.count} snapshots kept in {part}"
        raise RunError(reason + kept) from exc
    except BaseException:  # interrupted outside py-pde's stepping loop (e.g. while compiling)
        if isinstance(sink, SnapshotFile):
            sink.abandon("interrupted")
        raise
    wall = time.perf_counter() - started
    reason = str(controller.info.get("stop_reason", "unknown"))
    if reason == "User interrupted simulation":
        reason = "interrupted (Ctrl-C or SIGTERM); continue with --resume"
        if isinstance(sink, SnapshotFile):
            return xr.load_dataset(sink.abandon(reason), engine="netcdf4")
    derived = _derived(scene, model, recorded, steady)
    run_attrs = {
        "stop_reason": reason,
        "steady_state_reached": "yes" if "steady_time" in derived else "no",
        "solver": scene.numerics.solver
        if scene.numerics.solver != "auto"
        else "auto (bdf2: compiled variable-step BDF2, Newton on the banded Jacobian)",
        "wall_time_seconds": f"{wall:.3f}",
        "rhs_evaluations": str(solver.info.get("rhs_evaluations", solver.info.get("steps", ""))),
        "model_processes": ", ".join(model.process_names),
    }
    if resume:
        run_attrs["resumed_at"] = f"{t_start:g} s"
    return finish_run(sink, grid, derived, {**attrs, **run_attrs})


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Any:
    """Within the block, SIGTERM stops the run like Ctrl-C (py-pde then ends it cleanly)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _derived(
    scene: Scene, model: HeapModel, history: _History, steady: SteadyTranslationTracker
) -> dict[str, tuple[tuple[str, ...], Any]]:
    out: dict[str, tuple[tuple[str, ...], Any]] = {}
    if scene.cell.boundary == "walls" and history.times:
        out["mass_balance_error"] = ((), mass_balance_error(history.times, history.area, scene.source.flux))
    if steady.reached and steady.steady_time is not None and len(history.window) >= 2:
        fit = fit_translation(history.heights(), t_from=steady.steady_time)
        out["translation_speed"] = ((), fit.speed)
        out["steady_shape"] = (("x",), fit.shape.values)
        out["steady_time"] = ((), steady.steady_time)
        out["translation_residual"] = ((), fit.residual)
        analytic = steady_profile(scene)["height"]
        out["deviation_from_analytic"] = ((), shape_deviation(fit.shape, analytic.drop_vars("distance")))
    return out


class _HistoryTracker(TrackerBase):
    """Feeds :class:`_History` at the snapshot interrupts."""

    def __init__(self, history: _History, interrupts: float) -> None:
        super().__init__(interrupts=interrupts)
        self.history = history

    def handle(self, field: Any, t: float) -> None:
        self.history.add(t, field.data)


def run_automaton(
    scene: Scene,
    path: str | os.PathLike[str] | None = None,
    *,
    progress: bool = False,
    history: str | None = None,
    overwrite: bool = False,
) -> xr.Dataset:
    """Run the automaton of ``scene``: snapshots every ``automaton.snapshot_every`` grains.

    Time is the grain count turned into seconds through the flux,
    ``t = grains * delta^2 / W``.  The derived results come from the same
    analysis as the PDE's, over the last half of the snapshots.
    """
    auto = Automaton.from_scene(scene)
    delta = scene.material.jump_length
    grid = CellGrid(
        width=auto.columns * delta,
        nx=auto.columns,
        source_x=0.5 * auto.columns * delta if scene.source.position == "center" else 0.0,
    )
    names = tuple(n for n in scene.output.variables if n in ("height", "slope"))
    unavailable = [n for n in scene.output.variables if n not in names]
    attrs = global_attributes(scene, f"heapflow automaton run: {scene.name}", "run")
    if history:
        attrs["history"] = history
    sink: Any = SnapshotFile(path, attrs, grid, names, overwrite=overwrite) if path else SnapshotMemory(names)
    grain_time = delta * delta / scene.source.flux
    every = scene.automaton.snapshot_every
    total = scene.automaton.grains
    n_snap = total // every
    window: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=max(2, (n_snap + 2) // 2))
    times, areas = [], []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, unit="grain", desc="heapflow automaton", disable=None, mininterval=0.5)

    def snapshot() -> None:
        t = auto.poured * grain_time
        h = auto.height()
        fields = {"height": h}
        if "slope" in names:
            fields["slope"] = downhill_slope(h, grid)
        sink.append(t, fields)
        times.append(t)
        areas.append(float(h.sum() * delta))
        window.append((t, h.copy()))

    started = time.perf_counter()
    reason = f"poured automaton.grains = {total} grains"
    try:
        snapshot()
        while auto.poured + every <= total:
            auto.pour(every)
            snapshot()
            if bar is not None:
                bar.update(every)
    except KeyboardInterrupt:
        reason = f"User interrupted simulation after {auto.poured} grains"
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - started
    derived: dict[str, tuple[tuple[str, ...], Any]] = {}
    if scene.cell.boundary == "walls":
        derived["mass_balance_error"] = ((), mass_balance_error(times, areas, scene.source.flux))
    if len(window) >= 2:
        heights = xr.DataArray(
            np.array([w[1] for w in window]), dims=("t", "x"), coords={"t": [w[0] for w in window], "x": grid.x}
        )
        fit = fit_translation(heights)
        derived["translation_speed"] = ((), fit.speed)
        derived["steady_shape"] = (("x",), fit.shape.values)
        derived["translation_residual"] = ((), fit.residual)
    run_attrs = {
        "stop_reason": reason,
        "engine": "automaton",
        "steady_window": f"the last half of the snapshots, t >= {window[0][0]:g} s",
        "grains_poured": str(auto.poured),
        "grain_jumps": str(auto.jumps),
        "grains_out": str(auto.outflow),
        "wall_time_seconds": f"{wall:.3f}",
    }
    if unavailable:
        run_attrs["unavailable_variables"] = ", ".join(unavailable)
    return finish_run(sink, grid, derived, {**attrs, **run_attrs})
