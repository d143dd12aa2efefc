"""Work-precision of the transient: the filling heap's error at each snapshot against wall time.

experiments/work_precision.py measures the steady shape, which carries no time-discretisation error
(a translating profile is an exact solution of BDF2).  This measures the transient, the part of a run
the time step controls: each scene at ``--nx`` from the empty cell to ``t_end`` (before the steady
state), 20 snapshots, against a reference of the same discrete equations by an independent integrator
(``persistent-bdf``, scipy's variable-order BDF, at rtol 1e-10 and atol 1e-13), and reports per solver
and tolerance (``numerics.rtol``, ``atol = 1e-3 rtol`` m, as work_precision.py) the wall time, the
steps, and the error: ``max_x |h - h_ref| / relief`` at each snapshot, its maximum and median over the
snapshots.  The maximum over x is the thin layer's tip on lead-beads (experiments/tip_error.py), so a
step control that stops resolving the tip's fillings shows here first.

    python experiments/transient_precision.py [--nx 200] [--write]   # about 4 minutes (persistent-bdf on glass-beads)

A change to bdf2's error estimate or step control should be measured here as well as in
bench_cliffs.py: a cheaper run at a larger transient error is not "the same accuracy control".
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from heapflow import load_scene, run

sys.path.insert(0, str(Path(__file__).parent))
from _bdf2_watch import watch_bdf2
from _docs import measured_at, write_between_markers

DOC = Path(__file__).parent.parent / "docs" / "performance.md"
BEGIN = "<!-- transient_precision: begin (written by experiments/transient_precision.py --write) -->"
END = "<!-- transient_precision: end -->"
#: scene: the end of the compared transient (s), before its steady state
SCENES = {"lead-beads": 1000.0, "glass-beads": 100.0}
#: solver: the tolerances (rtol) it runs at
PLAN = {"bdf2": (1e-5, 1e-6, 1e-7, 1e-8), "persistent-bdf": (1e-6, 1e-8)}
REFERENCE = {"numerics.solver": "persistent-bdf", "numerics.rtol": 1e-10, "numerics.atol": 1e-13}

_COUNTERS: dict[str, Any] = {}


def heights(scene_name: str, nx: int, t_end: float, overrides: dict[str, Any]) -> tuple[np.ndarray, float]:
    """The height snapshots of one run (20 intervals to ``t_end``) and its wall time."""
    scene = load_scene(
        scene_name, {"numerics.nx": nx, "numerics.t_end": t_end, "output.interval": t_end / 20, **overrides}
    )
    started = time.perf_counter()
    ds = run(scene, progress=False)
    return ds["height"].values, time.perf_counter() - started


def errors(h: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``max_x |h - h_ref| / relief_ref`` at each snapshot after the first (the empty cell)."""
    n = min(len(h), len(reference))
    h, reference = h[1:n], reference[1:n]  # the empty cell has no relief to divide by
    return np.abs(h - reference).max(axis=1) / (reference.max(axis=1) - reference.min(axis=1))


def table(scene_name: str, nx: int) -> list[str]:
    t_end = SCENES[scene_name]
    reference, ref_wall = heights(scene_name, nx, t_end, REFERENCE)
    lines = [
        f"{scene_name}, nx = {nx}, to t = {t_end:g} s (the reference, persistent-bdf at rtol 1e-10: {ref_wall:.1f} s):",
        "",
        "| solver | rtol | wall (s) | steps | max error / relief | median error / relief |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for solver, rtols in PLAN.items():
        heights(scene_name, nx, 1.0, {"numerics.solver": solver})  # compile (or load the cache) first
        for rtol in rtols:
            _COUNTERS.clear()
            h, wall = heights(
                scene_name, nx, t_end, {"numerics.solver": solver, "numerics.rtol": rtol, "numerics.atol": 1e-3 * rtol}
            )
            err = errors(h, reference)
            steps = _COUNTERS.get("steps", "–") if solver == "bdf2" else "–"
            median = statistics.median(err.tolist())
            lines.append(f"| {solver} | {rtol:g} | {wall:.2f} | {steps} | {err.max():.2e} | {median:.2e} |")
            print(lines[-1], flush=True)
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nx", type=int, default=200)
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    watch_bdf2(_COUNTERS)
    lines = [
        f"`python experiments/transient_precision.py --nx {args.nx}` at {measured_at()}: one process, warm; the "
        "walls from a shared 2-core machine (indicative), the errors and steps exact.",
    ]
    for scene_name in SCENES:
        lines += ["", *table(scene_name, args.nx)]
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_between_markers(DOC, BEGIN, END, text)


if __name__ == "__main__":
    main()
