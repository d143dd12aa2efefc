"""The benchmarks' view of bdf2's counters: the solver is made inside ``heapflow.run``, so its counters are
read from it by a wrapped ``make_stepper`` (bench_cliffs.py, bench_run.py)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def watch_bdf2(
    counters: dict[str, Any],
    log: list[tuple[float, dict[str, Any]]] | None = None,
    on_call: Callable[[float, dict[str, Any]], None] | None = None,
) -> None:
    """From now on ``counters`` holds the ``info`` of the last bdf2 solver after each of its stepper calls
    (so after a run, that run's counters), and ``log``, if given, gets ``(t_end, a copy of info)`` appended
    after each call that returns (the counters by each interrupt's time: r99_branches.py,
    steps_by_phase.py), and ``on_call``, if given, is called after each such call with ``t_end`` and the
    solver's live arrays (its workspace, loop record and counters, which the next call overwrites:
    tip_error.py reads the last accepted step's local error there).  Raises ImportError or AttributeError
    in a heapflow without the bdf2 engine."""
    import heapflow.engines.pde.bdf2 as bdf2_engine

    original = bdf2_engine.BDF2Solver.make_stepper

    def make_stepper(self: Any, state: Any, dt: float | None = None) -> Any:
        step = original(self, state, dt)

        def stepper(state_obj: Any, t_start: float, t_end: float) -> float:
            try:
                out = step(state_obj, t_start, t_end)
                if log is not None:
                    log.append((t_end, dict(self.info)))
                if on_call is not None:
                    on_call(t_end, self._live)
                return out
            finally:
                counters.clear()
                counters.update(self.info)

        return stepper

    bdf2_engine.BDF2Solver.make_stepper = make_stepper  # type: ignore[method-assign]
