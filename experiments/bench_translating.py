"""The translating state solved directly beside the time-stepped run that reaches it, in one process.

For each scene (nx = 200 unless given): the warm wall time of ``heapflow.run`` (default
tolerances, stopped by its steady tracker), of ``heapflow.translating_state`` with and without
the stability check (its dense eigenvalues), their ratios, and the two shapes' difference
relative to the relief (the run at its default steady_tol 1e-6, so that difference is the
run's, not the solver's: tests/test_translating.py compares with tight runs, 1e-13 to 2e-11).
Medians of repeated calls after one warm-up call each (numba compiled and cached).

    python experiments/bench_translating.py            # print the table
    python experiments/bench_translating.py --write    # and write it into docs/performance.md
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from heapflow import load_scene, run, translating_state

CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "lead-beads": ("lead-beads", {}),
    "glass-beads": ("glass-beads", {}),
    "lead-beads, side pour": ("lead-beads", {"source.position": "side"}),
    "lead-beads, funnel 5 mm": ("lead-beads", {"source.radius": 0.005}),
    "lead-beads, D = 1e-4": ("lead-beads", {"dynamics.mobility": 1e-4}),
    "lead-beads, D = 1": ("lead-beads", {"dynamics.mobility": 1.0}),
    "lead-beads, energy law beta 0.1": ("lead-beads", {"material.jump_law": "energy", "material.jump_growth": 0.1}),
    "lead-beads, open edge": ("lead-beads", {"cell.boundary": "open"}),
}

DOC = Path(__file__).resolve().parent.parent / "docs" / "performance.md"
BEGIN = "<!-- bench_translating: begin (written by experiments/bench_translating.py --write) -->"
END = "<!-- bench_translating: end -->"


def median_time(call: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    result = call()  # warm: compiled, cached, imported
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        result = call()
        times.append(time.perf_counter() - started)
    return statistics.median(times), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nx", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5, help="timed calls of the direct solve (the run: 3)")
    parser.add_argument("--write", action="store_true", help="write the table into docs/performance.md")
    args = parser.parse_args()
    rows = [
        f"| scene (nx = {args.nx}) | run (s) | direct (ms) | ratio | direct + stability (ms) | ratio "
        "| shape difference |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, (base, over) in CASES.items():
        scene = load_scene(base, overrides={"numerics.nx": args.nx, **over})
        t_run, ds = median_time(lambda scene=scene: run(scene), 3)
        t_direct, direct = median_time(lambda scene=scene: translating_state(scene, stability=False), args.repeats)
        t_full, _ = median_time(lambda scene=scene: translating_state(scene), args.repeats)
        shape, reference = direct["steady_shape"].values, ds["steady_shape"].values
        difference = float(np.max(np.abs(shape - reference)) / np.ptp(reference))
        row = (
            f"| {label} | {t_run:.3f} | {1e3 * t_direct:.2f} | {t_run / t_direct:.0f} | {1e3 * t_full:.1f} | "
            f"{t_run / t_full:.0f} | {difference:.1e} |"
        )
        rows.append(row)
        print(row, flush=True)
    table = "\n".join(rows)
    if args.write:
        from _docs import write_between_markers

        write_between_markers(DOC, BEGIN, END, table)
        print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
