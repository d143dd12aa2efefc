"""What runs on a dask worker: one member's run, reduced to its steady results (or its failure), or a
steady sweep's chunk of members, their translating states solved one after another (:func:`solve_chain`)."""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from ..analysis.translating import solve_scene, stability_text
from ..driver import INTERRUPTED, run
from ..scene import Scene, scene_from_toml
from .plan import RESULTS

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from ..analysis.translating import TranslatingState

__all__ = ["MemberResult", "MemberStatus", "run_member", "solve_chain"]

#: What became of a member's run ("interrupted" is never stored: the member stays pending).
MemberStatus = Literal["done", "failed", "interrupted"]


@dataclass(frozen=True)
class MemberResult:
    """One member's outcome: its status and message, and for a finished run its steady results.

    ``values`` holds the scalar results of :data:`heapflow.sweep.RESULTS` (and for a steady
    sweep's member :data:`~heapflow.sweep.plan.STEADY_RESULTS`) the member had (the others are
    NaN, :meth:`value`); ``x``, ``distance`` and ``steady_shape`` are the member's grid and
    co-moving shape, None when the run had none.
    """

    status: MemberStatus
    message: str = ""
    wall: float = math.nan
    stop_reason: str = ""
    values: dict[str, float] = field(default_factory=dict)
    x: NDArray[np.float64] | None = None
    distance: NDArray[np.float64] | None = None
    steady_shape: NDArray[np.float64] | None = None

    def value(self, name: str) -> float:
        """The scalar result ``name`` (one of RESULTS or STEADY_RESULTS), NaN where the member has none."""
        return self.values.get(name, math.nan)


# --------------------------------------------------------------------------
# what runs on a worker
# --------------------------------------------------------------------------


def run_member(scene_toml: str, name: str, path: str | None) -> MemberResult:
    """Run one member's scene (on a dask worker) and return its steady results, or its failure.

    The scene travels as TOML text; ``path``, when given, receives the member's full run file.
    """
    started = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:  # kept with the member, not printed by its worker
        warnings.simplefilter("always")
        try:
            ds = run(scene_from_toml(scene_toml, name), path, progress=False, overwrite=True)
        except Exception as exc:
            message = f"{type(exc).__name__}: {exc}" + _warned(caught, "; ")
            return MemberResult("failed", message, time.perf_counter() - started)
    if str(ds.attrs["stop_reason"]).startswith(INTERRUPTED):  # Ctrl-C (or SIGTERM) reached the worker: not a result
        return MemberResult("interrupted", "", time.perf_counter() - started)
    return MemberResult(
        "done",
        _warned(caught, ""),
        time.perf_counter() - started,
        str(ds.attrs["stop_reason"]),
        {result: float(ds[result]) for result in RESULTS if result in ds},
        ds["x"].values,
        ds["distance"].values,
        ds["steady_shape"].values if "steady_shape" in ds else None,
    )


def solve_chain(members: list[tuple[str, str]]) -> list[MemberResult]:
    """Solve a chunk of a steady sweep's members (on a dask worker) in order, each member's translating
    state (:func:`heapflow.analysis.translating.solve_scene`) started from the one before it (its
    neighbour along the last varied key) where their grids agree; :func:`solve_scene` starts afresh
    by itself when that start fails.  Each member's scene travels as TOML text with its name.

    A member that raises (nothing converged, a scene with no translating state) is failed with its
    message, and the next one starts afresh; an unstable state is done, ``message`` and
    ``stop_reason`` saying "unstable: ...".  Ctrl-C reaching the worker ends the chunk early: the
    members not returned stay pending.
    """
    out: list[MemberResult] = []
    before: tuple[tuple[object, ...], np.ndarray] | None = None
    try:
        for scene_toml, name in members:
            started = time.perf_counter()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    scene = scene_from_toml(scene_toml, name)
                    grid = _grid(scene)
                    start = before[1] if before is not None and before[0] == grid else None
                    found = solve_scene(scene, start=start)
                except Exception as exc:
                    message = f"{type(exc).__name__}: {exc}" + _warned(caught, "; ")
                    result = MemberResult("failed", message, time.perf_counter() - started)
                    before = None
                else:
                    before = (grid, found.state)
                    wall = time.perf_counter() - started
                    result = _steady_result(found, _warned(caught, ""), wall)
            out.append(result)
    except KeyboardInterrupt:  # Ctrl-C (or SIGTERM) reached the worker: what is solved is kept
        pass
    return out


def _grid(scene: Scene) -> tuple[object, ...]:
    """What fixes the shape and meaning of a member's state (``HeapModel``'s domain, its edges): a neighbour's
    state is a start only with the same."""
    return (scene.cell.width, scene.cell.boundary, scene.numerics.nx, scene.source.position)


def _steady_result(found: TranslatingState, warned: str, wall: float) -> MemberResult:
    """A solved member's results: those of :func:`heapflow.translating_state` (the shape ``H - mean(H)``
    on the cell's grid, the speed, the fixed point's iterations and residual) and the leading eigenvalue."""
    model = found.model
    height = model.cell_fields(found.state, 0.0, ("height",))["height"]
    grid = model.domain.grid
    lead = found.eigenvalues[0] if found.eigenvalues is not None and found.eigenvalues.size else None
    values = {
        "translation_speed": float(found.speed),
        "fixed_point_iterations": float(found.fixed_point.iterations),
        "fixed_point_residual": float(found.fixed_point.residual),
    }
    if lead is not None:
        values.update(leading_eigenvalue_real=float(lead.real), leading_eigenvalue_imag=float(lead.imag))
    stability = stability_text(found)
    given = "started from the given state"  # the solver's words for the previous member's state
    steps = tuple("started from the previous member's state" if step == given else step for step in found.how)
    how = f"; {', then '.join(steps)}" if steps else ""
    message = stability if found.stable is False else ""
    if warned:
        message = f"{message}; {warned}" if message else warned
    return MemberResult(
        "done",
        message,
        wall,
        stability + how,
        values,
        grid.x,
        grid.distance,
        height - height.mean(),
    )


def _warned(caught: list[warnings.WarningMessage], lead: str) -> str:
    """The first warning a member's run raised, and how many followed, as text ('' if none)."""
    if not caught:
        return ""
    first = caught[0]
    more = f" (and {len(caught) - 1} more warnings)" if len(caught) > 1 else ""
    return f"{lead}{first.category.__name__}: {str(first.message).splitlines()[0]}{more}"
