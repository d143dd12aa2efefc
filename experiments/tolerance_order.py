"""Error of the transient height against the solver tolerance: the observed order in rtol.

The steady shape does not depend on the time integration (a rigidly translating
profile is a fixed point), so work_precision.py cannot show an order in the
tolerance.  Here the height at a time in the middle of the transient (t = 600 s,
while the crater's floor is still bare) is compared with a reference run of
scipy's variable-order BDF (``persistent-bdf``) at rtol = 1e-11, for the default
solver (``auto`` = ``bdf2``) and for ``persistent-bdf``, at nx = 100.

    python experiments/tolerance_order.py [--nx 100] [--t 600] [--solvers auto,persistent-bdf]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from heapflow import load_scene, run


def height_at(nx: int, t: float, rtol: float, solver: str = "auto") -> tuple[np.ndarray, float]:
    scene = load_scene(
        "lead-beads",
        {"numerics.nx": nx, "numerics.t_end": t, "numerics.rtol": rtol, "numerics.atol": 1e-3 * rtol,
         "output.interval": t / 10, "numerics.max_steps": 10**8, "numerics.solver": solver},
    )  # fmt: skip
    started = time.perf_counter()
    ds = run(scene, progress=False)
    return ds["height"].isel(t=-1).values, time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nx", type=int, default=100)
    parser.add_argument("--t", type=float, default=600.0)
    parser.add_argument("--solvers", default="auto,persistent-bdf")
    args = parser.parse_args()
    solvers = args.solvers.split(",")
    for solver in solvers:
        height_at(args.nx, 1.0, 1e-6, solver)  # compile
    reference, _ = height_at(args.nx, args.t, 1e-11, "persistent-bdf")
    relief = reference.max() - reference.min()
    tols = [1e-4, 1e-5, 1e-6, 1e-7, 1e-8]
    print("| solver | rtol | error of h(t) / relief | wall (s) |\n| --- | --- | --- | --- |")
    for solver in solvers:
        errors = []
        for rtol in tols:
            h, wall = height_at(args.nx, args.t, rtol, solver)
            errors.append(np.abs(h - reference).max() / relief)
            print(f"| {solver} | {rtol:.0e} | {errors[-1]:.2e} | {wall:.2f} |")
        slope = np.polyfit(np.log(tols), np.log(errors), 1)[0]
        print(f"{solver}: observed order in rtol (least squares over the table): {slope:.2f}")


if __name__ == "__main__":
    main()
