"""Benchmark: a default run with heapflow's default solver beside scipy BDF through py-pde, with and without sparsity.

All run the same scene to its steady state in one process, after one warm-up
run each (numba compilation is not counted); prints wall times, right-hand-side
evaluations, the steady shape's deviation from the analytic profile, and the
ratio.

    python experiments/bench_run.py [--scene lead-beads] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import time

from heapflow import load_scene, run
from heapflow.scene import parse_override


def timed(scene):
    started = time.perf_counter()
    ds = run(scene)
    return time.perf_counter() - started, ds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="lead-beads")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    overrides = dict(parse_override(t) for t in args.overrides)
    results = {}
    for solver in ("auto", "scipy-sparse", "scipy"):
        scene = load_scene(args.scene, {**overrides, "numerics.solver": solver})
        timed(load_scene(args.scene, {**overrides, "numerics.solver": solver, "numerics.t_end": 1.0}))  # warm-up
        results[solver] = timed(scene)
    print(f"{'solver':<13} {'wall':>8} {'rhs evals':>10} {'deviation':>10} {'steady at':>10}")
    for solver, (wall, ds) in results.items():
        print(
            f"{solver:<13} {wall:>7.2f}s {ds.attrs['rhs_evaluations']:>10} "
            f"{float(ds['deviation_from_analytic']):>10.3e} {float(ds['steady_time']):>9.0f}s"
        )
    for other in ("scipy-sparse", "scipy"):
        print(f"{other} / auto wall-time ratio: {results[other][0] / results['auto'][0]:.2f}")


if __name__ == "__main__":
    main()
