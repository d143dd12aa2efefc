"""Where bdf2's steps and Newton iterations go, window by window of simulated time, as the grid is refined.

issue 13 asks each doubling of the cells to cost at most 2.5 times the previous; the work of a Newton
iteration is linear in the cells (docs/performance.md), so that needs the steps times the iterations a
step to grow by at most 1.25 a doubling.  This script runs each scene to its steady state at nx = 200,
400, 800, 1600 (warm, one process) and counts bdf2's accepted steps and Newton iterations in windows of
simulated time, so that one can see whether the growth sits in one phase of the filling (the first
grains on an empty cell, the burial of the walls, the approach to the translating state) or in all.

    python experiments/steps_by_phase.py [--write]   # about 1 minute; --write: the tables into docs/performance.md

The counters are exact (they do not depend on the machine's load).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from heapflow import load_scene, run

sys.path.insert(0, str(Path(__file__).parent))
from _bdf2_watch import watch_bdf2
from _docs import measured_at, write_between_markers

DOC = Path(__file__).parent.parent / "docs" / "performance.md"
BEGIN = "<!-- steps_by_phase: begin (written by experiments/steps_by_phase.py --write) -->"
END = "<!-- steps_by_phase: end -->"
NXS = (200, 400, 800, 1600)
#: The windows' upper ends (s of simulated time); the last is beyond each scene's steady state.
WINDOWS = {
    "lead-beads": (10.0, 100.0, 300.0, 600.0, 900.0, 1100.0, 1e9),
    "glass-beads": (10.0, 50.0, 100.0, 150.0, 1e9),
}

#: (t_end of a stepper call, bdf2's counters by then), filled by watch_bdf2
_LOG: list[tuple[float, dict[str, Any]]] = []


def windows(scene_name: str, nx: int) -> list[tuple[int, int]]:
    """``(steps, Newton iterations)`` in each window of ``WINDOWS[scene_name]`` for a run at ``nx``."""
    _LOG.clear()
    run(load_scene(scene_name, {"numerics.nx": nx}), progress=False)
    out, steps0, its0 = [], 0, 0
    for edge in WINDOWS[scene_name]:
        inside = [info for t, info in _LOG if t <= edge]
        steps, its = (inside[-1]["steps"], inside[-1]["newton_iterations"]) if inside else (0, 0)
        out.append((steps - steps0, its - its0))
        steps0, its0 = steps, its
    return out


def table(scene_name: str) -> list[str]:
    edges = WINDOWS[scene_name]
    names = [
        f"{lo:g} to {hi:g} s" if hi < 1e9 else f"after {lo:g} s"
        for lo, hi in zip((0.0, *edges[:-1]), edges, strict=True)
    ]
    lines = [
        f"{scene_name}, bdf2: accepted steps / Newton iterations a step in each window of simulated time "
        "(the growth a doubling below each row)",
        "",
        "| nx | " + " | ".join(names) + " | all | Newton iterations (steps x it / step) |",
        "| ---: | " + " | ".join("---:" for _ in names) + " | ---: | ---: |",
    ]
    previous: list[tuple[int, int]] | None = None
    for nx in NXS:
        rows = windows(scene_name, nx)
        total = (sum(s for s, _ in rows), sum(i for _, i in rows))
        cells = [f"{s} / {i / s:.2f}" if s else "–" for s, i in (*rows, total)]
        lines.append(f"| {nx} | " + " | ".join(cells) + f" | {total[1]} |")
        if previous is not None:
            grow = [
                f"x{s / ps:.2f} / x{(i / s) / (pi / ps):.2f}" if s and ps else "–"
                for (s, i), (ps, pi) in zip((*rows, total), previous, strict=True)
            ]
            lines.append("| | " + " | ".join(grow) + f" | x{total[1] / previous[-1][1]:.2f} |")
        previous = [*rows, total]
        print(lines[-1], flush=True)
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help="the tables into docs/performance.md")
    args = parser.parse_args()
    watch_bdf2({}, _LOG)
    for name in WINDOWS:  # compile
        run(load_scene(name, {"numerics.nx": 40, "numerics.t_end": 20.0}), progress=False)
    text = "\n".join(
        [
            f"`python experiments/steps_by_phase.py` at {measured_at()} (counters, exact).",
            "",
            *table("lead-beads"),
            "",
            *table("glass-beads"),
        ]
    )
    print(text)
    if args.write:
        write_between_markers(DOC, BEGIN, END, text)


if __name__ == "__main__":
    main()
