"""The Engine protocol: what every engine (pde, automaton, any later one) gives the driver.

An engine turns a scene into snapshots and a stop reason, and nothing else: it hands
each :class:`Snapshot` to the ``emit`` callback the driver gives :meth:`Engine.run` and
returns an :class:`Outcome`.  The driver (:mod:`heapflow.driver`) owns the rest, the same
for every engine: the output sink, resume, signals (SIGTERM as Ctrl-C), the progress
bar, the history and the steady window, the derived results and the finish.  Engines sit
below ``io`` and ``analysis`` and import neither.

An engine stopped by Ctrl-C (a ``KeyboardInterrupt`` in its loop, or SIGTERM, which the
driver turns into one) returns ``Outcome(interrupted=True)``; a failure raises
:class:`EngineError` with the reason, its cause chained.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Literal, Protocol

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from ..model import CellGrid
    from ..scene import OutputSize, Scene

__all__ = [
    "Emit",
    "Engine",
    "EngineClass",
    "EngineError",
    "Outcome",
    "Progress",
    "ResumeError",
    "Snapshot",
    "SteadyWindow",
]


class EngineError(RuntimeError):
    """The engine failed; the message is the run's ``stop_reason`` ("failed at t = ...: ...")."""


class ResumeError(ValueError):
    """A resumable engine cannot continue from the stored snapshots (the message follows "--resume: ")."""


@dataclass(frozen=True)
class Snapshot:
    """One snapshot, as an engine emits it.

    ``fields``: the output variables (:attr:`Engine.names`) on the whole cell grid;
    ``height``: the height on the whole cell grid, for the driver's history (whatever
    ``output.variables`` holds); ``state``: the full state a resumable engine continues
    from (``model_state`` in the partial file), else None; ``progress``: how far the run
    is, in :attr:`Progress.unit` (the bar never moves back); ``status``: a short text the
    progress bar shows beside it (the pde engine's translation residual), or "";
    ``checkpoint``: takes the solver's own state at this snapshot (a copy of its arrays by name),
    from which :meth:`Engine.restore` continues the run exactly as it would have gone on; called by
    a sink that keeps it, while the snapshot is handed over (a run in memory never copies it); None
    where the solver has none (a resumed run then starts its solver afresh from ``state``).
    """

    t: float
    fields: dict[str, NDArray[np.float64]]
    height: NDArray[np.float64]
    state: NDArray[np.float64] | None = None
    progress: float = 0.0
    status: str = ""
    checkpoint: Callable[[], Mapping[str, NDArray[np.float64]] | None] | None = None


#: The driver's callback: takes one snapshot (to the sink, the history, the progress bar).
Emit = Callable[[Snapshot], None]


@dataclass(frozen=True)
class Outcome:
    """How an engine's run ended.

    ``reason``: the stop reason (the run's ``stop_reason``; for an interrupted run what the
    engine adds to the driver's "interrupted (Ctrl-C or SIGTERM)", or ""); ``steady_time``:
    the start of a detected steady state (:attr:`Engine.steady_window` ``"detected"``), None
    when none was reached; ``attrs``: the engine's own attributes of the run (counters, solver).
    """

    reason: str
    interrupted: bool = False
    steady_time: float | None = None
    attrs: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Progress:
    """The progress bar's scale: ``total`` in ``unit``, titled ``desc``.

    ``unit = "%"`` (the pde engine: the way to the steady state, see
    :meth:`heapflow.engines.pde.trackers.SteadyTranslationTracker.fraction`) draws a bar of
    percentages with no rate; a run that ends as planned (steady, or its ceiling) ends at ``total``.
    """

    total: float
    unit: str
    desc: str


#: How the snapshots of the translation fit are chosen: ``"detected"`` from the outcome's
#: ``steady_time`` on (the results then include ``steady_time`` and the deviation from the
#: analytic profile, and none when no steady state was reached); ``"last"`` the last
#: :attr:`Engine.window` snapshots, whatever the outcome.
SteadyWindow = Literal["detected", "last"]


class Engine(Protocol):
    """An engine of one scene, ready to run (built by ``heapflow.engines.make_engine``)."""

    #: The scene's ``engine`` value.
    name: ClassVar[str]
    #: The output's title: ``f"{title}: {scene.name}"``.
    title: ClassVar[str]
    #: Whether :meth:`restore` can continue an interrupted run.
    resumable: ClassVar[bool]
    steady_window: ClassVar[SteadyWindow]

    #: The grid of the snapshots' fields.
    grid: CellGrid
    #: The output variables it produces (those of ``output.variables`` it can, and any it adds).
    names: tuple[str, ...]
    #: Shape of :attr:`Snapshot.state` (resumable engines), else None.
    state_shape: tuple[int, int] | None
    #: Width a height value stands for: the area under the height is ``sum(height) * dx``.
    dx: float
    #: How many of the last snapshots the driver keeps for the steady window.
    window: int
    progress: Progress

    def restore(
        self,
        times: NDArray[np.float64],
        states: NDArray[np.float64],
        series: Mapping[str, NDArray[np.float64]],
        checkpoint: Mapping[str, NDArray[np.float64]] | None = None,
    ) -> list[Snapshot]:
        """Take the snapshots of an interrupted run (times, states and the stored time series of
        :data:`heapflow.io.TIME_SERIES` it has, and the solver's :attr:`Snapshot.checkpoint` at the
        last of them if one was kept); return them for the history.

        :meth:`run` then continues after the last one.  Raises :class:`ResumeError` when
        there is nothing left to compute.
        """
        ...

    def run(self, emit: Emit) -> Outcome:
        """Compute, handing every snapshot to ``emit``, until the run stops."""
        ...


class EngineClass(Protocol):
    """What the registry holds: an engine's class, which sizes a scene's run before building the engine."""

    def __call__(self, scene: Scene) -> Engine: ...

    def output_size(self, scene: Scene) -> OutputSize:
        """The run's output, estimated before anything is computed (for the resource guard)."""
        ...
