"""What runs on a dask worker: one member's run, reduced to its steady results (or its failure)."""

from __future__ import annotations

import math
import time
import warnings
from typing import Any

from ..driver import INTERRUPTED, run
from ..scene import (
    scene_from_toml,
)
from .plan import RESULTS

# --------------------------------------------------------------------------
# what runs on a worker
# --------------------------------------------------------------------------


def run_member(scene_toml: str, name: str, path: str | None) -> dict[str, Any]:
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
            return {"status": "failed", "message": message, "wall": time.perf_counter() - started}
    if str(ds.attrs["stop_reason"]).startswith(INTERRUPTED):  # Ctrl-C (or SIGTERM) reached the worker: not a result
        return {"status": "interrupted", "message": "", "wall": time.perf_counter() - started}
    out: dict[str, Any] = {
        "status": "done",
        "message": _warned(caught, ""),
        "stop_reason": str(ds.attrs["stop_reason"]),
        "wall": time.perf_counter() - started,
        "x": ds["x"].values,
        "distance": ds["distance"].values,
        "steady_shape": ds["steady_shape"].values if "steady_shape" in ds else None,
    }
    for result in RESULTS:
        out[result] = float(ds[result]) if result in ds else math.nan
    return out


def _warned(caught: list[warnings.WarningMessage], lead: str) -> str:
    """The first warning a member's run raised, and how many followed, as text ('' if none)."""
    if not caught:
        return ""
    first = caught[0]
    more = f" (and {len(caught) - 1} more warnings)" if len(caught) > 1 else ""
    return f"{lead}{first.category.__name__}: {str(first.message).splitlines()[0]}{more}"
