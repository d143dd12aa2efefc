"""Benchmark: the cost cliffs of issue 13, side by side: resolution (nx) and mobility (D), bdf2 and persistent-bdf.

In one process, warm (a short run of each solver first, so numba compilation is not counted), each
case is ``heapflow.run`` of a scene to its steady state (or its stop), with a wall-clock limit per
case (``--wall-limit``, s: a case over it is a row "over the limit", and the series goes on):

* the nx series: ``numerics.nx`` = 200, 400, ... up to ``--max-nx`` for lead-beads and glass-beads;
  per row the wall time, its ratio to the previous row's (issue 13 asks for at most 2.5 a doubling),
  bdf2's steps, error rejections, Newton iterations and Jacobians per step, the steady shape's
  deviation from the closed form, the grid's error (from the finite-mobility closed form) and its
  observed order in dx;
* the D series: ``dynamics.mobility`` = 1e-4 ... 1e4 m2/s at nx = 200 on lead-beads, with the ratio
  of each wall time to the default scene's run just before it (issue 13 asks for at most 5; the default
  runs again before each row, so that a drift of the machine's speed does not drift the ratios).

* the atol series: ``numerics.atol`` = 1e-9 (the scenes'), 1e-8, ... 1e-5 m on lead-beads at nx = 200 up
  to ``--max-nx`` (at most 1600), bdf2 (its counters): does loosening the absolute tolerance, as a user
  who needs no nanometres would, make a run cheaper at every nx?  (It does not: 2026-12-25.)
* the smoothing series: ``numerics.flux_smoothing`` (the width of the flow law's C1 ramp in slope) =
  1e-5, 1e-4 (the scenes'), 1e-3, 1e-2 on lead-beads and glass-beads at nx = 200 up to ``--max-nx`` (at
  most 800), with the steps' and the Newton iterations' growth a doubling: can a regularisation tied to
  the grid (issue 13's list) take the growth out?

``--repeat K`` runs each case of the nx series K times in a row and reports the least wall (the
counters are the same each time: the run is deterministic), so that a passing slowdown of a shared
machine does not make one doubling's ratio; a case over the limit is not repeated.
``--solvers`` picks the solvers (default ``bdf2,persistent-bdf``).  ``--write`` puts the tables into
docs/performance.md between the bench_cliffs markers (the nx series and the D series each between
its own, so that either can be rewritten alone).  Timings on a shared machine are indicative; the
counters do not depend on the load.

    python experiments/bench_cliffs.py [--max-nx 12800] [--wall-limit 120] [--solvers bdf2,persistent-bdf]
        [--series nx,D] [--repeat 1] [--write]
    python experiments/bench_cliffs.py --series atol --solvers bdf2 --max-nx 1600 [--write]
    python experiments/bench_cliffs.py --series smoothing --solvers bdf2 --max-nx 800 [--write]
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

from heapflow import load_scene, run

sys.path.insert(0, str(Path(__file__).parent))
from _bdf2_watch import watch_bdf2
from _docs import write_between_markers

DOC = Path(__file__).parent.parent / "docs" / "performance.md"
BEGIN = "<!-- bench_cliffs: begin (written by experiments/bench_cliffs.py --write) -->"
END = "<!-- bench_cliffs: end -->"
#: The nx series has its own block, so that it and the D series can be rewritten apart.
NX_BEGIN = "<!-- bench_cliffs nx: begin (written by experiments/bench_cliffs.py --series nx --write) -->"
NX_END = "<!-- bench_cliffs nx: end -->"
MOBILITIES = (1e-4, 1e-2, 1.0, 50.0, 1e4)
#: The atol series has its own block too.
ATOL_BEGIN = "<!-- bench_cliffs atol: begin (written by experiments/bench_cliffs.py --series atol --write) -->"
ATOL_END = "<!-- bench_cliffs atol: end -->"
ATOLS = (1e-9, 1e-8, 1e-7, 1e-6, 1e-5)
#: And the flow law's ramp (``numerics.flux_smoothing``, the scenes' 1e-4 in slope) over three decades.
SMOOTHING_BEGIN = (
    "<!-- bench_cliffs smoothing: begin (written by experiments/bench_cliffs.py --series smoothing --write) -->"
)
SMOOTHING_END = "<!-- bench_cliffs smoothing: end -->"
SMOOTHINGS = (1e-5, 1e-4, 1e-3, 1e-2)

#: bdf2's counters at the end of the last run (read from its solver by a wrapped make_stepper).
_COUNTERS: dict[str, Any] = {}


class _OverLimit(KeyboardInterrupt):
    """The case ran longer than --wall-limit (an interrupt: the driver stops the run as for Ctrl-C)."""


def _alarm(signum: int, frame: Any) -> None:
    raise _OverLimit


def one_case(scene_name: str, overrides: dict[str, Any], limit: float) -> dict[str, Any]:
    """Run a scene to its stop within ``limit`` seconds: wall, stop, deviation and bdf2's counters."""
    _COUNTERS.clear()
    scene = load_scene(scene_name, overrides)
    signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, limit)
    started = time.perf_counter()
    try:
        ds = run(scene, progress=False)
        stop = str(ds.attrs.get("stop_reason", ""))
        if stop.startswith("interrupted"):
            stop = f"over the limit of {limit:g} s"
        deviation = float(ds["deviation_from_analytic"]) if "deviation_from_analytic" in ds else math.nan
        # the grid's error alone: the steady shape against the finite-mobility closed form
        grid = float(ds["deviation_from_finite_mobility"]) if "deviation_from_finite_mobility" in ds else math.nan
        t_reached = float(ds.t[-1])
    except _OverLimit:
        stop, deviation, grid, t_reached = f"over the limit of {limit:g} s", math.nan, math.nan, math.nan
    except Exception as exc:  # a failing case is a row with its reason
        reason = f"failed: {type(exc).__name__}: {(str(exc).splitlines() or [''])[0]}"
        stop, deviation, grid, t_reached = reason, math.nan, math.nan, 0
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
    wall = time.perf_counter() - started
    counters = dict(_COUNTERS) if overrides.get("numerics.solver") == "bdf2" else {}
    return {"wall": wall, "stop": stop, "deviation": deviation, "grid": grid, "t": t_reached, **counters}


def _per_step(row: dict[str, Any], key: str) -> str:
    steps = row.get("steps") or 0
    return f"{row[key] / steps:.2f}" if steps and key in row else "–"


def _stop(row: dict[str, Any]) -> str:
    stop = row["stop"]
    if stop.startswith("steady"):
        return f"steady, t = {row['t']:.0f} s"
    return stop.split(";")[0][:70] + (f" (t = {row['t']:.0f} s)" if math.isfinite(row["t"]) else "")


def best_of(scene_name: str, overrides: dict[str, Any], limit: float, repeat: int) -> dict[str, Any]:
    """:func:`one_case` ``repeat`` times (once if it does not reach its steady state): the least wall."""
    row = one_case(scene_name, overrides, limit)
    for _ in range(repeat - 1):
        if not row["stop"].startswith("steady"):
            break
        again = one_case(scene_name, overrides, limit)
        if again["stop"].startswith("over the limit"):
            break  # a slower moment of the machine: the first run's wall is the least
        if again.get("steps") != row.get("steps") or again["stop"] != row["stop"]:
            raise RuntimeError(f"{scene_name} {overrides}: a repeat took another course ({again} against {row})")
        row["wall"] = min(row["wall"], again["wall"])
    return row


def nx_table(scene_name: str, solver: str, nxs: list[int], limit: float, repeat: int = 1) -> list[str]:
    lines = [
        f"{scene_name}, {solver}:",
        "",
        "| nx | wall (s) | ratio | steps | rejections | Newton it / step | Jacobians / step "
        "| deviation / relief | grid error / relief | order | stop |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    previous: dict[str, Any] | None = None
    for nx in nxs:
        row = best_of(scene_name, {"numerics.nx": nx, "numerics.solver": solver}, limit, repeat)
        ratio = f"{row['wall'] / previous['wall']:.2f}" if previous else ""
        # the observed order in dx of the grid's error (deviation_from_finite_mobility); where the scene has no
        # finite-mobility closed form (a funnel), of the deviation from the paper's (marked *)
        order = ""
        if previous and math.isfinite(row["grid"]) and math.isfinite(previous["grid"]):
            order = f"{math.log2(previous['grid'] / row['grid']):.2f}"
        elif previous and math.isfinite(row["deviation"]) and math.isfinite(previous["deviation"]):
            order = f"{math.log2(previous['deviation'] / row['deviation']):.2f}*"
        lines.append(
            f"| {nx} | {row['wall']:.2f} | {ratio} | {row.get('steps', '–')} | {row.get('error_rejections', '–')} "
            f"| {_per_step(row, 'newton_iterations')} | {_per_step(row, 'jacobians')} | {row['deviation']:.3e} "
            f"| {row['grid']:.3e} | {order} | {_stop(row)} |"
        )
        print(lines[-1], flush=True)
        previous = row
        if not row["stop"].startswith("steady"):
            break  # a finer grid will not do better
    if any(line.split("|")[-3].strip().endswith("*") for line in lines[4:]):
        lines += ["", "\\* of the deviation from the closed form (no finite-mobility closed form with a funnel)."]
    return lines


def d_table(solver: str, limit: float) -> list[str]:
    lines = [
        f"lead-beads, nx = 200, {solver}:",
        "",
        "| D (m2/s) | wall (s) | default scene beside it (s) | / default scene's | steps | rejections "
        "| Newton failures | Jacobians / step | stop |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    defaults = []
    for mobility in MOBILITIES:
        # the default scene just before each row, its ratio's denominator: the machine's speed drifts over
        # the minutes of a series (2026-12-24: by half), and a ratio should not
        default = one_case("lead-beads", {"numerics.solver": solver}, limit)
        defaults.append(default)
        row = one_case("lead-beads", {"numerics.solver": solver, "dynamics.mobility": mobility}, limit)
        over = "> " if row["stop"].startswith("over the limit") else ""  # the limit's ratio: a lower bound
        lines.append(
            f"| {mobility:g} | {row['wall']:.2f} | {default['wall']:.2f} | {over}{row['wall'] / default['wall']:.1f} "
            f"| {row.get('steps', '–')} "
            f"| {row.get('error_rejections', '–')} | {row.get('newton_failures', '–')} "
            f"| {_per_step(row, 'jacobians')} | {_stop(row)} |"
        )
        print(lines[-1], flush=True)
    walls = " ".join(f"{d['wall']:.2f}" for d in defaults)
    return [f"the default scene (D = 1e-2), before each row: {walls} s, {_stop(defaults[-1])}", "", *lines]


def setting_table(
    scene_name: str,
    key: str,
    label: str,
    values: tuple[float, ...],
    solver: str,
    nxs: list[int],
    limit: float,
    growth: bool = False,
) -> list[str]:
    """One scene at each value of ``key`` (its column headed ``label``) and each nx: a row a case, the wall's
    ratio to the previous nx's; ``growth``: also the steps' and the Newton iterations' ratios."""
    lines = [
        f"{scene_name}, {solver}:",
        "",
        f"| {label} | nx | wall (s) | ratio | steps | "
        + ("x steps / x Newton it | " if growth else "")
        + "rejections | Newton failures | Newton it / step | deviation / relief | stop |",
        "| ---: | ---: | ---: | ---: | ---: | " + ("---: | " if growth else "") + "---: | ---: | ---: | ---: | --- |",
    ]
    for value in values:
        previous: dict[str, Any] | None = None
        for nx in nxs:
            row = one_case(scene_name, {"numerics.nx": nx, "numerics.solver": solver, key: value}, limit)
            ratio = f"{row['wall'] / previous['wall']:.2f}" if previous else ""
            grown = ""
            if growth:
                grown = " |"
                if previous and "steps" in row and "steps" in previous:
                    grown = (
                        f" x{row['steps'] / previous['steps']:.2f} / "
                        f"x{row['newton_iterations'] / previous['newton_iterations']:.2f} |"
                    )
            lines.append(
                f"| {value:g} | {nx} | {row['wall']:.2f} | {ratio} | {row.get('steps', '–')} |{grown} "
                f"{row.get('error_rejections', '–')} | {row.get('newton_failures', '–')} "
                f"| {_per_step(row, 'newton_iterations')} | {row['deviation']:.3e} | {_stop(row)} |"
            )
            print(lines[-1], flush=True)
            previous = row
            if row["stop"].startswith("over the limit"):
                break
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-nx", type=int, default=12800)
    parser.add_argument("--wall-limit", type=float, default=120.0)
    parser.add_argument("--solvers", default="bdf2,persistent-bdf")
    parser.add_argument("--series", default="nx,D", help="nx, D, atol, smoothing, comma-separated")
    parser.add_argument("--repeat", type=int, default=1, help="runs of each nx case, the least wall reported")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    watch_bdf2(_COUNTERS)
    solvers = args.solvers.split(",")
    series = args.series.split(",")
    # warm-up: compile every composition of processes a table runs (glass-beads' is not lead-beads': its
    # first run would otherwise count ~5 s of compilation, or loading numba's cache)
    scenes = ("lead-beads", "glass-beads") if {"nx", "smoothing"} & set(series) else ("lead-beads",)
    for solver in solvers:
        for scene_name in scenes:
            one_case(scene_name, {"numerics.solver": solver, "numerics.t_end": 1.0}, 600.0)
    nxs = [200 * 2**k for k in range(8) if 200 * 2**k <= args.max_nx]
    header = [
        f"Warm, one process, wall limit {args.wall_limit:g} s a case (python experiments/bench_cliffs.py "
        f"--max-nx {args.max_nx} --wall-limit {args.wall_limit:g} --solvers {args.solvers} --series {args.series}"
        + (f" --repeat {args.repeat}); each nx wall the least of {args.repeat} runs" if args.repeat > 1 else ")")
        + "; a shared 2-core machine, so the walls are indicative and the counters exact.",
        "",
    ]
    nx_out: list[str] = []
    d_out: list[str] = []
    atol_out: list[str] = []
    smoothing_out: list[str] = []
    for solver in solvers:
        if "atol" in series:
            small = [nx for nx in nxs if nx <= 1600]
            atol_out += [
                *setting_table("lead-beads", "numerics.atol", "atol (m)", ATOLS, solver, small, args.wall_limit),
                "",
            ]
        if "smoothing" in series:
            for scene_name in ("lead-beads", "glass-beads"):
                small = [nx for nx in nxs if nx <= 800]
                smoothing_out += [
                    *setting_table(
                        scene_name,
                        "numerics.flux_smoothing",
                        "flux_smoothing",
                        SMOOTHINGS,
                        solver,
                        small,
                        args.wall_limit,
                        growth=True,
                    ),
                    "",
                ]
        if "nx" in series:
            for scene_name in ("lead-beads", "glass-beads"):
                nx_out += [*nx_table(scene_name, solver, nxs, args.wall_limit, args.repeat), ""]
        if "D" in series:
            d_out += [*d_table(solver, args.wall_limit), ""]
    blocks = (
        (nx_out, NX_BEGIN, NX_END),
        (d_out, BEGIN, END),
        (atol_out, ATOL_BEGIN, ATOL_END),
        (smoothing_out, SMOOTHING_BEGIN, SMOOTHING_END),
    )
    for block, begin, end in blocks:
        if not block:
            continue
        text = "\n".join(header + block).rstrip()
        print(text)
        if args.write:
            write_between_markers(DOC, begin, end, text)


if __name__ == "__main__":
    main()
