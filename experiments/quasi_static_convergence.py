"""Convergence of the transient model's steady shape to the analytic profile.

For each nx, runs the scene to its translating steady state and prints the
deviation of the co-moving shape from the analytic quasi-static profile (max
difference over the relief, both means removed), the observed order between
successive resolutions, the measured translation speed against W / width, the
mass balance, and the wall time.  With a large mobility (default here 1 m2/s,
where the flux term W L / (4 D) is 3e-6 of the relief) the deviation is the
discretisation's; at the scene's own mobility it includes the finite-flux
physics.

    python experiments/quasi_static_convergence.py [--scene lead-beads] [--mobility 1.0] [--nx 50 100 200 400]
"""

from __future__ import annotations

import argparse
import math
import time

from heapflow import load_scene, run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="lead-beads")
    parser.add_argument("--mobility", type=float, default=1.0, help="dynamics.mobility (m2/s); 0: the scene's own")
    parser.add_argument("--nx", type=int, nargs="+", default=[50, 100, 200, 400])
    args = parser.parse_args()
    print(
        f"{'nx':>6} {'deviation':>11} {'order':>6} {'speed/c - 1':>12} {'mass error':>11} {'steady at':>10} {'wall':>8}"
    )
    previous = None
    for nx in args.nx:
        overrides = {"numerics.nx": nx}
        if args.mobility > 0:
            overrides["dynamics.mobility"] = args.mobility
        scene = load_scene(args.scene, overrides)
        started = time.perf_counter()
        ds = run(scene)
        wall = time.perf_counter() - started
        dev = float(ds["deviation_from_analytic"])
        order = "" if previous is None else f"{math.log(previous[1] / dev) / math.log(nx / previous[0]):.2f}"
        speed = float(ds["translation_speed"]) / (scene.source.flux / scene.cell.width) - 1
        print(
            f"{nx:>6} {dev:>11.3e} {order:>6} {speed:>12.1e} {float(ds['mass_balance_error']):>11.1e} "
            f"{float(ds['steady_time']):>9.0f}s {wall:>7.1f}s",
            flush=True,
        )
        previous = (nx, dev)


if __name__ == "__main__":
    main()
