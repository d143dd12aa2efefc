"""Benchmark: the default run beside py-pde's stock solver and the solver issue's hand-written baseline.

In one process, warm (one short run of each first, so numba compilation is not
counted), interleaved, ``--repeat`` times each, median wall times:

* ``default``: ``heapflow.run`` of the scene as it is (heapflow's ``auto`` solver, the
  compiled ``bdf2``);
* ``persistent-bdf``: the same with scipy's BDF kept across interrupts (the same
  compiled Jacobian, stepped from Python; the default before ``bdf2``);
* ``scipy``: the same scene with ``numerics.solver = "scipy"``, py-pde's stock
  ScipySolver (BDF, dense finite-difference Jacobian, restarted at every interrupt);
* ``scipy-sparse``: the same with the Jacobian's sparsity pattern;
* ``mol-baseline``: the solver issue's hand-written method of lines at
  ``--baseline-nx`` cells (experiments/mol_baseline.py: numpy, first-order upwind,
  ``solve_ivp`` BDF with a sparsity pattern) to t = 2000 s, as the issue measured it.

Prints wall times, right-hand-side evaluations, each steady shape's deviation
from the analytic profile, each case's stop reason, and the ratios to the default.  A case
that fails, or stops without reaching the steady state (t_end, the step budget, a
machine under load), is reported with its stop reason (deviation NaN) and the others go on.

    python experiments/bench_run.py [--scene lead-beads] [--repeat 3] [--baseline-nx 200] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

from heapflow import load_scene, run
from heapflow.scene import parse_override

sys.path.insert(0, str(Path(__file__).parent))
from mol_baseline import baseline_run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="lead-beads")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--baseline-nx", type=int, default=200)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    overrides = dict(parse_override(t) for t in args.overrides)
    scene = load_scene(args.scene, overrides)
    solvers = {
        "default": {},
        "persistent-bdf": {"numerics.solver": "persistent-bdf"},
        "scipy-sparse": {"numerics.solver": "scipy-sparse"},
        "scipy": {"numerics.solver": "scipy"},
    }

    def heapflow_case(extra):
        def go():
            started = time.perf_counter()
            ds = run(scene.with_overrides(extra), progress=False)
            wall = time.perf_counter() - started
            reason = str(ds.attrs.get("stop_reason", ""))
            # no steady state reached (t_end, a funnel, ...): no steady shape, nothing to compare
            deviation = float(ds["deviation_from_analytic"]) if "deviation_from_analytic" in ds else math.nan
            return wall, int(ds.attrs["rhs_evaluations"]), deviation, reason

        return go

    def baseline_case():
        result = baseline_run(scene, 2000.0, args.baseline_nx)
        return result["wall"], result["nfev"], result["error"], "t = 2000 s (the issue's baseline)"

    def guarded(case):
        """One sample of a case; a failure is a row with its reason, not the end of the benchmark."""
        started = time.perf_counter()
        try:
            return case()
        except Exception as exc:  # every failure is reported, whatever its type
            first = (str(exc).splitlines() or [""])[0]
            return time.perf_counter() - started, 0, math.nan, f"failed: {type(exc).__name__}: {first}"

    cases = {name: heapflow_case(extra) for name, extra in solvers.items()}
    cases[f"mol-baseline (nx {args.baseline_nx})"] = baseline_case
    for extra in solvers.values():  # warm-up: compile
        guarded(lambda extra=extra: run(scene.with_overrides({**extra, "numerics.t_end": 1.0}), progress=False))
    guarded(lambda: baseline_run(scene, 1.0, args.baseline_nx))
    samples: dict[str, list] = {name: [] for name in cases}
    for _ in range(args.repeat):
        for name, case in cases.items():
            samples[name].append(guarded(case))
    print(f"scene {args.scene}, nx = {scene.numerics.nx}, solver {scene.numerics.solver}; median of {args.repeat}")
    print(f"{'case':<24} {'wall (median)':>13} {'all walls':>26} {'rhs evals':>10} {'deviation':>10}  stop")
    medians = {}
    for name, rows in samples.items():
        walls = [r[0] for r in rows]
        medians[name] = statistics.median(walls)
        shown = " ".join(f"{w:.2f}" for w in walls)
        reasons = sorted({r[3] for r in rows})  # every distinct stop reason of its samples
        stop = " | ".join(reasons)
        print(f"{name:<24} {medians[name]:>12.2f}s {shown:>26} {rows[-1][1]:>10} {rows[-1][2]:>10.3e}  {stop}")
    not_steady = [
        name
        for name, rows in samples.items()
        if not name.startswith("mol-baseline") and any(not r[3].startswith("steady") for r in rows)
    ]
    if not_steady:
        print(f"not steady in every sample (their walls are not the time to the steady state): {', '.join(not_steady)}")
    for name in cases:
        if name != "default":
            print(f"{name} / default wall-time ratio: {medians[name] / medians['default']:.2f}")


if __name__ == "__main__":
    main()
