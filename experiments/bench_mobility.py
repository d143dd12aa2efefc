"""Benchmark: cost against the mobility with ``numerics.solver = "auto"`` (issue 13: each within 5x of the default).

lead-beads at nx = 200, ``dynamics.mobility`` = 1e-4, 1e-2, 1, 50, 1e4 m2/s and inf, each with
``numerics.solver = "auto"`` run to its steady state in one process, warm (a short run of each solver first, so
numba compilation is not counted), beside the default scene (D = 1e-2, auto); the solver auto picked (bdf2,
or the quasi-static limit where D agrees with it: heapflow.engines.pde.solvers.auto_choice), the ratio of the
wall time to the default scene's, the steady shape's deviation from the closed form (deviation_from_analytic)
and from the scene's own finite-mobility profile (deviation_from_finite_mobility).  A shared machine: the walls
are indicative; each wall is the median of ``--repeat`` runs (3: one run of ~0.3 s varies by 20 % with the
machine's load, as much as the ratios' distance from 1), and every run's wall is shown.  The default scene runs
interleaved with each row (default, row, default, row, ...), and a row's ratio is its median over the median
of the default's runs beside it, so that a machine whose speed drifts over the minutes of the series (seen
on 2026-12-24: the default 0.21 s at the start, 0.33 s ten minutes later) does not drift the ratios.

    python experiments/bench_mobility.py            # print the table
    python experiments/bench_mobility.py --write    # and write it into docs/performance.md
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from heapflow import load_scene, run

sys.path.insert(0, str(Path(__file__).parent))
from _docs import write_between_markers

DOC = Path(__file__).parent.parent / "docs" / "performance.md"
BEGIN = "<!-- bench_mobility: begin (written by experiments/bench_mobility.py --write) -->"
END = "<!-- bench_mobility: end -->"
MOBILITIES: tuple[Any, ...] = (1e-4, 1e-2, 1.0, 50.0, 1e4, "inf")


def one_case(overrides: dict[str, Any]) -> dict[str, Any]:
    """Run lead-beads with ``overrides`` to its stop: wall, stop, the solver, the deviations."""
    scene = load_scene("lead-beads", {"numerics.solver": "auto", **overrides})
    started = time.perf_counter()
    ds = run(scene, progress=False)
    wall = time.perf_counter() - started

    def value(name: str) -> float:
        return float(ds[name]) if name in ds else math.nan

    solver = str(ds.attrs.get("solver", "?"))
    picked = "quasi-static" if solver.startswith("auto (quasi-static") else solver.split(" ")[1].strip("(:")
    return {
        "wall": wall,
        "stop": str(ds.attrs.get("stop_reason", "")),
        "solver": picked,
        "analytic": value("deviation_from_analytic"),
        "finite": value("deviation_from_finite_mobility"),
        "t": float(ds["t"][-1]) if "t" in ds.coords else math.nan,
    }


def short_stop(row: dict[str, Any]) -> str:
    """``"steady, t = 1300 s"`` for a steady stop, else the stop reason's first 60 characters."""
    stop = str(row["stop"])
    return f"steady, t = {row['t']:.0f} s" if stop.startswith("steady") else stop[:60]


def median_case(overrides: dict[str, Any], repeat: int, beside: dict[str, Any] | None = None) -> dict[str, Any]:
    """``repeat`` runs of :func:`one_case`: the last run's results, the median wall and every wall.

    With ``beside``, a run of that case goes before each run of ``overrides`` (interleaved), and its median
    wall is returned as ``"beside"``: the reference measured under the same load as the row.
    """
    rows, refs = [], []
    for _ in range(repeat):
        if beside is not None:
            refs.append(one_case(beside)["wall"])
        rows.append(one_case(overrides))
    walls = [r["wall"] for r in rows]
    out = {**rows[-1], "wall": statistics.median(walls), "walls": walls}
    if refs:
        out["beside"] = statistics.median(refs)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nx", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=3, help="runs a case (the wall is their median)")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    nx = {"numerics.nx": args.nx}
    for warm in (1e-2, "inf"):  # compile bdf2 and the quasi-static loop first, at the series' nx
        one_case({**nx, "numerics.t_end": 20.0, "dynamics.mobility": warm})
    one_case(nx)  # and the default scene once through: its second run is the one timed
    default = median_case(nx, args.repeat)
    shown = " ".join(f"{w:.2f}" for w in default["walls"])
    lines = [
        f"Warm, one process (python experiments/bench_mobility.py --nx {args.nx} --repeat {args.repeat}); "
        f'lead-beads, nx = {args.nx}, `numerics.solver = "auto"`; each wall the median of {args.repeat} runs, '
        "each row's ratio to the default scene's runs interleaved with it; a shared 2-core machine, so the walls "
        "are indicative.",
        "",
        f"the default scene (D = 1e-2): {default['wall']:.2f} s (runs: {shown}), {default['solver']}, "
        f"{default['stop']}",
        "",
        "| D (m2/s) | auto picked | wall (s) | all walls (s) | default scene beside it (s) | / default scene's "
        "| deviation from closed form | from finite-D profile | stop |",
        "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for mobility in MOBILITIES:
        row = median_case({**nx, "dynamics.mobility": mobility}, args.repeat, beside=nx)
        line = (
            f"| {mobility} | {row['solver']} | {row['wall']:.2f} | {' '.join(f'{w:.2f}' for w in row['walls'])} "
            f"| {row['beside']:.2f} | {row['wall'] / row['beside']:.2f} | {row['analytic']:.3e} "
            f"| {row['finite']:.3e} | {short_stop(row)} |"
        )
        print(line, flush=True)
        lines.append(line)
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_between_markers(DOC, BEGIN, END, text)
        print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
