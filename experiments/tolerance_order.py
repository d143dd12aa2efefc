"""Error of the transient height against the solver tolerance: the observed order in rtol.

The steady shape does not depend on the time integration (a rigidly translating
profile is a fixed point), so work_precision.py cannot show an order in the
tolerance.  Here the height at a time in the middle of the transient (t = 600 s,
while the crater's floor is still bare) is compared with a reference run at
rtol = 1e-11, for the default solver at nx = 100.

    python experiments/tolerance_order.py [--nx 100] [--t 600]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from heapflow import load_scene, run


def height_at(nx: int, t: float, rtol: float) -> tuple[np.ndarray, float]:
    scene = load_scene(
        "lead-beads",
        {"numerics.nx": nx, "numerics.t_end": t, "numerics.rtol": rtol, "numerics.atol": 1e-3 * rtol,
         "output.interval": t / 10, "numerics.max_steps": 10**8},
    )  # fmt: skip
    started = time.perf_counter()
    ds = run(scene, progress=False)
    return ds["height"].isel(t=-1).values, time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nx", type=int, default=100)
    parser.add_argument("--t", type=float, default=600.0)
    args = parser.parse_args()
    height_at(args.nx, 1.0, 1e-6)  # compile
    reference, _ = height_at(args.nx, args.t, 1e-11)
    relief = reference.max() - reference.min()
    tols = [1e-4, 1e-5, 1e-6, 1e-7, 1e-8]
    errors = []
    print("| rtol | error of h(t) / relief | wall (s) |\n| --- | --- | --- |")
    for rtol in tols:
        h, wall = height_at(args.nx, args.t, rtol)
        errors.append(np.abs(h - reference).max() / relief)
        print(f"| {rtol:.0e} | {errors[-1]:.2e} | {wall:.2f} |")
    slope = np.polyfit(np.log(tols), np.log(errors), 1)[0]
    print(f"observed order in rtol (least squares over the table): {slope:.2f}")


if __name__ == "__main__":
    main()
