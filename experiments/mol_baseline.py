"""The issue's hand-written method of lines, as a baseline for heapflow's solver.

This is the formulation the solver issue measured (10.6 s at 200 cells, 1.2 % shape
error on its machine), written as a user would: numpy right-hand side on the
whole cell, first-order upwind, ``q = D max(0, s - g/delta)`` smoothed, ``W/2``
each way through the source face, walls; scipy's ``solve_ivp`` BDF with the
Jacobian's sparsity pattern, from the empty cell to ``t_end``.

    from mol_baseline import baseline_run
    result = baseline_run(scene, t_end)   # wall time, final height, steady-shape error

``python experiments/mol_baseline.py [--nx 200] [--t-end 1300]`` prints one run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.sparse as sp
from scipy.integrate import solve_ivp

from heapflow import load_scene
from heapflow.analysis import shape_deviation, steady_profile


def _softplus_max(z: np.ndarray, eps: float) -> np.ndarray:
    """The smoothed max(0, z) of the issue's formulation: eps * log(1 + exp(z / eps))."""
    return eps * np.logaddexp(0.0, z / eps)


def make_rhs(scene, nx: int):
    """Right-hand side of the issue's formulation on the whole cell (centre pour)."""
    m, src, dyn = scene.material, scene.source, scene.dynamics
    width = scene.cell.width
    dx = width / nx
    r, u, delta, gam = m.restitution, m.trap_energy, m.jump_length, m.gamma
    v, mob, eps = dyn.grain_speed, dyn.mobility, scene.numerics.flux_smoothing
    rate = v / delta
    half = nx // 2  # cells 0..half-1 left of the source, half.. right
    w_side = src.flux / 2

    def rhs(t, y):
        h, e, g = y[:nx], y[nx : 2 * nx], y[2 * nx :]
        # downhill slope away from the source, on cell centres (one-sided, first order)
        s = np.empty(nx)
        s[half:] = np.concatenate(([0.0], (h[half:-1] - h[half + 1 :]) / dx))
        s[:half] = np.concatenate(((h[1:half] - h[: half - 1]) / dx, [0.0]))
        # upwind advection away from the source for e and g (inflow e = Z0, g = 0)
        e_up = np.empty(nx)
        g_up = np.empty(nx)
        e_up[half:] = np.concatenate(([src.drop_height], e[half:-1]))
        e_up[:half] = np.concatenate((e[1:half], [src.drop_height]))
        g_up[half:] = np.concatenate(([0.0], g[half:-1]))
        g_up[:half] = np.concatenate((g[1:half], [0.0]))
        de = rate * (-delta * (e - e_up) / dx + (r - 1) * e + r * delta * s)
        dg = rate * (-delta * (g - g_up) / dx + gam * (u - e))
        # flux on faces between cells, pointing away from the source
        q = np.zeros(nx + 1)
        right = np.arange(half + 1, nx)  # faces right of the source
        q[right] = mob * _softplus_max((h[right - 1] - h[right]) / dx - g[right - 1] / delta, eps)
        left = np.arange(1, half)  # faces left of the source: flux to the left
        q[left] = -mob * _softplus_max((h[left] - h[left - 1]) / dx - g[left] / delta, eps)
        q[half] = 0.0
        dh = -(q[1:] - q[:-1]) / dx
        dh[half] += w_side / dx
        dh[half - 1] += w_side / dx
        return np.concatenate((dh, de, dg))

    band = sp.diags([np.ones(nx - abs(k)) for k in (-1, 0, 1)], (-1, 0, 1))
    sparsity = sp.bmat([[band] * 3] * 3).tocsr()
    return rhs, sparsity


def baseline_run(scene, t_end: float, nx: int = 200) -> dict:
    """Run the baseline from an empty cell to ``t_end``; wall time and the steady-shape error."""
    rhs, sparsity = make_rhs(scene, nx)
    y0 = np.zeros(3 * nx)
    y0[nx : 2 * nx] = scene.source.drop_height
    started = time.perf_counter()
    sol = solve_ivp(
        rhs, (0.0, t_end), y0, method="BDF", rtol=scene.numerics.rtol, atol=scene.numerics.atol, jac_sparsity=sparsity
    )
    wall = time.perf_counter() - started
    analytic = steady_profile(scene.with_overrides({"numerics.nx": nx}))["height"].drop_vars("distance")
    h = analytic.copy(data=sol.y[:nx, -1])
    return {"wall": wall, "height": h, "error": shape_deviation(h, analytic), "nfev": sol.nfev, "t": sol.t[-1]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="lead-beads")
    parser.add_argument("--nx", type=int, default=200)
    parser.add_argument("--t-end", type=float, default=1300.0)
    args = parser.parse_args()
    result = baseline_run(load_scene(args.scene), args.t_end, args.nx)
    print(f"baseline nx={args.nx}: {result['wall']:.2f} s, {result['nfev']} rhs calls, error {result['error']:.3e}")


if __name__ == "__main__":
    main()
