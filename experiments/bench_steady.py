"""Benchmark: the closed-form steady profile against integrating its ODEs numerically.

Both evaluate height, energy and slope of a scene's steady profile on its grid;
the integration uses scipy's DOP853 at rtol 1e-10, the loosest setting that
still agrees with the closed form to 1e-8 (checked and printed).  Times are the
best of several repeats, measured in one run, and reported as ratios.

    python experiments/bench_steady.py [--scene lead-beads] [--repeat 7]
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import numpy as np
from scipy.integrate import solve_ivp

from heapflow import SteadyModel, load_scene
from heapflow.model.grid import CellGrid


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def integrate(model: SteadyModel, distance: np.ndarray) -> np.ndarray:
    r, g, u, d = model.restitution, model.gamma, model.trap_energy, model.jump_length

    def rhs(_x, y):
        return [((r - 1) * y[0] + r * y[1]) / d, g * (u - y[0]) / d, -y[1] / d]

    points, inverse = np.unique(distance, return_inverse=True)
    sol = solve_ivp(
        rhs, (0, points[-1]), [model.drop_height, 0.0, 0.0], method="DOP853", rtol=1e-10, atol=1e-14, t_eval=points
    )
    return sol.y[:, inverse]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="lead-beads")
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    print(f"{'nx':>7} {'closed form':>12} {'DOP853':>12} {'ratio':>8} {'max rel diff':>13}")
    for nx in (200, 2_000, 20_000):
        scene = load_scene(args.scene, {"numerics.nx": nx})
        model = SteadyModel.from_scene(scene)
        distance = CellGrid.from_scene(scene).distance
        t_closed = best_of(partial(model.solve, distance), args.repeat)
        t_ode = best_of(partial(integrate, model, distance), args.repeat)
        h = model.solve(distance)["height"]
        diff = np.max(np.abs(integrate(model, distance)[2] - h)) / np.max(np.abs(h))
        print(f"{nx:>7} {t_closed * 1e3:>10.3f}ms {t_ode * 1e3:>10.3f}ms {t_ode / t_closed:>7.0f}x {diff:>13.1e}")


if __name__ == "__main__":
    main()
