"""The quasi-static limit (dynamics.mobility = "inf"): cost and error against the number of cells.

For lead-beads and glass-beads at nx = 200, 400, ..., 12800 with dynamics.mobility = inf: the critical-state
solver (heapflow.numerics.critical_state.advance, the loop the "quasi-static" solver runs) from the empty
cell, a snapshot every output.interval, until dh/dt is uniform to numerics.steady_tol of W/width three
intervals in a row (the run's steady tracker), its step doubling in the scene's numerics.error_norm
(the volume norm by default since 2026-12-15, the RMS norm before); the wall time of that loop (warm:
compiled first), its cost ratio per doubling, the steps and projections, and the steady shape's deviation
from the closed form (heapflow.model.steady_model(scene), the paper's profile; with the glass scene's
funnel the landing zone's) with the observed order in dx.

    python experiments/quasi_static_limit.py            # print the table
    python experiments/quasi_static_limit.py --write    # and write it into docs/model.md
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from heapflow import load_scene
from heapflow.model import HeapModel, steady_model
from heapflow.numerics import critical_state as cs
from heapflow.numerics.norms import NORMS

DOC = Path(__file__).resolve().parent.parent / "docs" / "model.md"
BEGIN = "<!-- quasi_static_limit: begin (written by experiments/quasi_static_limit.py --write) -->"
END = "<!-- quasi_static_limit: end -->"


def to_steady(scene, t_max: float = 1e5):  # type: ignore[no-untyped-def]
    """Run the loop to the steady state as the engine does; (model, state, t, counts)."""
    model = HeapModel.from_scene(scene)
    p = cs.CriticalStateParams.from_model(model)
    n = scene.numerics
    interval = scene.output.interval
    state = model.initial_state()
    loop, counts = cs.new_loop(0.0, 1e-3, model.domain.n), cs.new_counts()
    speed = model.source_flux / model.domain.length
    norm = NORMS[n.error_norm]  # the step doubling's norm, numerics.error_norm (default "volume")
    streak, t = 0, 0.0
    while t < t_max:
        before = state[0].copy()
        t += interval
        status = cs.advance(state, t, p, n.rtol, n.atol, interval, n.max_steps, loop, counts, norm)
        if status != cs.OK:
            raise RuntimeError(f"{cs.STATUS[status]} at t = {loop[0]:g} s")
        rate = (state[0] - before) / interval
        streak = streak + 1 if np.max(np.abs(rate - rate.mean())) < n.steady_tol * speed else 0
        if streak >= 3:
            return model, state, t, counts
    raise RuntimeError(f"not steady by t = {t_max:g} s")


def deviation(scene, model, h) -> float:  # type: ignore[no-untyped-def]
    closed = steady_model(scene).solve(model.domain.centres)["height"]
    return float(np.max(np.abs((h - h.mean()) - (closed - closed.mean()))) / np.ptp(closed))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nx", type=int, nargs="+", default=[200 * 2**k for k in range(7)])
    parser.add_argument("--write", action="store_true", help="write the table into docs/model.md")
    args = parser.parse_args()
    lines = [
        "| scene | nx | steady at | steps | projections / step | wall (s) | cost ratio | deviation / relief | order |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name in ("lead-beads", "glass-beads"):
        base = load_scene(name).with_overrides({"dynamics.mobility": "inf"})
        to_steady(base.with_overrides({"numerics.nx": 20}))  # compiled (and cached) first: warm timings
        prev_wall = prev_dev = math.nan
        for nx in args.nx:
            scene = base.with_overrides({"numerics.nx": nx})
            start = time.perf_counter()
            model, state, t, counts = to_steady(scene)
            wall = time.perf_counter() - start
            dev = deviation(scene, model, state[0])
            steps, projections = int(counts[0]), int(counts[3])
            ratio = f"{wall / prev_wall:.2f}" if math.isfinite(prev_wall) else ""
            order = f"{math.log2(prev_dev / dev):.2f}" if math.isfinite(prev_dev) else ""
            line = (
                f"| {name} | {nx} | {t:g} s | {steps} | {projections / steps:.1f} | {wall:.3f} | {ratio} "
                f"| {dev:.3e} | {order} |"
            )
            print(line, flush=True)
            lines.append(line)
            prev_wall, prev_dev = wall, dev
    table = "\n".join(lines)
    if args.write:
        from _docs import write_between_markers

        write_between_markers(DOC, BEGIN, END, table)
        print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
