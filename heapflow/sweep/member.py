"""What runs on a dask worker: one member's run, reduced to its steady results (or its failure)."""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from ..driver import INTERRUPTED, run
from ..scene import scene_from_toml
from .plan import RESULTS

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

__all__ = ["MemberResult", "MemberStatus", "run_member"]

#: What became of a member's run ("interrupted" is never stored: the member stays pending).
MemberStatus = Literal["done", "failed", "interrupted"]


@dataclass(frozen=True)
class MemberResult:
    """One member's outcome: its status and message, and for a finished run its steady results.

    ``values`` holds the scalar results of :data:`heapflow.sweep.RESULTS` the run had (the
    others are NaN, :meth:`value`); ``x``, ``distance`` and ``steady_shape`` are the member's
    grid and co-moving shape, None when the run had none.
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
        """The scalar result ``name`` (one of RESULTS), NaN where the run has none."""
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


def _warned(caught: list[warnings.WarningMessage], lead: str) -> str:
    """The first warning a member's run raised, and how many followed, as text ('' if none)."""
    if not caught:
        return ""
    first = caught[0]
    more = f" (and {len(caught) - 1} more warnings)" if len(caught) > 1 else ""
    return f"{lead}{first.category.__name__}: {str(first.message).splitlines()[0]}{more}"
