"""Prototype (issue 13): does a nonlinear Gauss-Seidel sweep, as Newton's start, cut glass-beads' Newton iterations?

glass-beads' Newton iterations a step grow with the cells (7, 9, 12, 18 from nx 200 to 1600,
docs/performance.md): the corrections move one cell an iteration, a face that the iterate opens
entering the matrix only then.  A sweep over the cells in the flow's direction, each cell's
``(h, e, g)`` solved with the others held (a 3 x 3 Newton with differenced columns and a
backtracking line search, the cell's residual to a tenth of its tolerance), carries an avalanche
front across the whole grid in one pass.  Is that a better start?

For each time given, the scene runs to it (``heapflow.run``, the default solver), and the next step
is replayed from bdf2's own arrays: its predictor, the height rows at the start, then bdf2's compiled
``newton`` from the predictor (as the loop does) and from the predictor after ``--sweeps`` sweeps
(downstream, or alternating with ``--symmetric``).  Printed a step: the residuals of the two starts
(in tolerance units, the largest and the mean), Newton's iterations and height-row refreshes from
each, how far the two solutions lie apart, the cells the step's solve moves by more than a
tolerance unit from the predictor (the most a sweep needs to visit), and the faces that flow (a flux above 1e-3 of the
source's) at each start that do not at the solution reached from it, or the other way round.  The
sweep here is Python calling the whole rate function per cell (quadratic in the cells; only the
iterations are the measure, not the walls).

``--compiled``: the sweep compiled (``experiments/_cell_sweep.py``, each cell's rates from its own stencil by
:func:`heapflow.model.compiled.cell_rate`; the same cell solves, to a tenth of a tolerance unit, stopping once a
sweep moves no cell by more than a tolerance unit), its rate evaluations counted in whole right-hand sides.

``--oracle``: the second start is the predictor itself, with the first matrix's height rows taken at the
solution Newton reaches from the predictor (an oracle, not a method: the faces that flow there are in the
matrix from the first update; the best any guess of them could do).

    python experiments/newton_start_replay.py [--nx 400] [--times 20,40,60,80,100,120] [--sweeps 1] [--symmetric]
    python experiments/newton_start_replay.py --compiled --sweeps 8 [--nx 400]
    python experiments/newton_start_replay.py --oracle [--nx 400] [--times ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from heapflow import load_scene, run
from heapflow.model import HeapModel
from heapflow.model.compiled import evolution_rate
from heapflow.numerics import bdf2
from heapflow.numerics.jacobian import band_limits
from heapflow.numerics.norms import norm_code

sys.path.insert(0, str(Path(__file__).parent))
import _cell_sweep
from _bdf2_watch import watch_bdf2


def rates(z: np.ndarray, t: float, params: Any, nf: int, n: int) -> np.ndarray:
    """The interleaved rates at the interleaved state ``z``."""
    return evolution_rate(np.ascontiguousarray(z.reshape(n, nf).T), t, params).T.reshape(-1)


def flowing(model: HeapModel, z: np.ndarray) -> np.ndarray:
    """The interior faces whose flux exceeds 1e-3 of the source's at the interleaved state ``z``."""
    h, e, g = z.reshape(-1, 3).T
    g_flow = model.closure.referred(e, g)
    s, _ = model.face_slopes(h, g_flow)
    return np.asarray(model.flow.interior_fluxes(h, g_flow, s) > 1e-3 * float(model.source_flux))


def sweep(z: np.ndarray, base: np.ndarray, factor: float, t: float, params: Any, tol: tuple[float, float],
          order: range, evaluations: list[int]) -> None:  # fmt: skip
    """One Gauss-Seidel sweep over the cells in ``order``: each cell's residual ``z - base - factor f(z)`` solved."""
    rtol, atol = tol
    nf = 3
    n = z.size // nf
    for c in order:
        rows = slice(nf * c, nf * c + nf)
        for _ in range(6):
            f = rates(z, t, params, nf, n)
            evaluations[0] += 1
            scale = atol + rtol * np.abs(z[rows])
            r = z[rows] - base[rows] - factor * f[rows]
            r0 = float(np.max(np.abs(r) / scale))
            if r0 < 0.1:
                break
            jac = np.eye(nf)
            for k in range(nf):
                dz = 1e-7 * max(abs(z[nf * c + k]), 1e-6)
                shifted = z.copy()
                shifted[nf * c + k] += dz
                jac[:, k] -= factor * (rates(shifted, t, params, nf, n)[rows] - f[rows]) / dz
                evaluations[0] += 1
            step = np.linalg.solve(jac, -r)
            alpha, trial = 1.0, z.copy()
            for _halving in range(8):
                trial[rows] = z[rows] + alpha * step
                evaluations[0] += 1
                rt = trial[rows] - base[rows] - factor * rates(trial, t, params, nf, n)[rows]
                if float(np.max(np.abs(rt) / scale)) < r0:
                    break
                alpha *= 0.5
            z[rows] = trial[rows]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nx", type=int, default=400)
    parser.add_argument("--times", default="20,40,60,80,100,120", help="comma-separated t (s) of the replayed steps")
    parser.add_argument("--sweeps", type=int, default=1)
    parser.add_argument("--symmetric", action="store_true", help="alternate downstream and upstream sweeps")
    parser.add_argument(
        "--compiled",
        action="store_true",
        help="the compiled sweep (experiments/_cell_sweep.py: one cell's rates from its stencil; stops early)",
    )
    parser.add_argument("--oracle", action="store_true", help="no sweep: the first matrix at the solution")
    args = parser.parse_args()
    scene = load_scene("glass-beads", {"numerics.nx": args.nx})
    model = HeapModel.from_scene(scene)
    params = model.compiled_params()
    kl, ku = band_limits(model)
    closed, constant_rows = bool(model.edge.conserves_mass), model.affine_energy_and_closure
    norm = norm_code(scene.numerics.error_norm)
    rtol, atol = scene.numerics.rtol, scene.numerics.atol
    grabbed: dict[str, dict[str, np.ndarray]] = {}

    def grab(t_end: float, live: dict[str, np.ndarray]) -> None:
        grabbed["live"] = {k: np.array(v, copy=True) for k, v in live.items()}

    watch_bdf2({}, on_call=grab)
    totals = {"predictor": 0, "sweep": 0}
    jac3 = np.empty((3, 3))
    sweeps_done = 0
    for t_stop in (float(t) for t in args.times.split(",")):
        over = {"numerics.nx": args.nx, "numerics.t_end": t_stop, "numerics.steady_tol": 1e-15}
        run(load_scene("glass-beads", over), progress=False)
        results = {}
        for start in ("predictor", "sweep"):
            arrays = {k: v.copy() for k, v in grabbed["live"].items()}
            ws = bdf2.Workspace(**{k: arrays[k] for k in bdf2.Workspace._fields})
            loop, counts = arrays["loop"][0], arrays["counters"][0]
            h, h1, h2 = float(loop["tau"]), float(loop["h_prev"]), float(loop["h_prev2"])
            history, t = int(loop["history"]), float(loop["t"])
            nf, n = ws.work.shape
            factor = bdf2.predict(h, h1, h2, history, ws)
            predicted = ws.zp.copy()
            scale = atol + rtol * np.abs(ws.zp)
            residual = (ws.zp - ws.base - factor * rates(ws.zp, t + h, params, nf, n)) / scale
            evaluations = [0]
            if start == "sweep" and not args.oracle:
                z = ws.zp.copy()
                if args.compiled:  # evaluations of one cell's rates, counted in whole right-hand sides
                    done, used = _cell_sweep.sweep(params, t + h, factor, z, ws.base, rtol, atol, args.sweeps, jac3)
                    evaluations[0] += round(used / n)
                    sweeps_done += done
                else:
                    for k in range(args.sweeps):
                        order = range(n - 1, -1, -1) if (args.symmetric and k % 2) else range(n)
                        sweep(z, ws.base, factor, t + h, params, (rtol, atol), order, evaluations)
                ws.zp[:] = z
                residual = (z - ws.base - factor * rates(z, t + h, params, nf, n)) / (atol + rtol * np.abs(z))
            start_faces = flowing(model, ws.zp)
            b = ws.jac.shape[0] // 2
            bdf2.deinterleave(results["predictor"][4] if start == "sweep" and args.oracle else ws.zp, ws.work)
            bdf2.height_jacobian(ws.work, params, b, ws.jac, kl, ku)
            bdf2.factor_shifted(ws.jac, b, factor, ws.ab, kl, ku, ws.ipiv)
            refreshes = int(counts["height_jacobians"]) + int(counts["jacobians"])
            leftover = bdf2.LEFTOVER_SHARE * bdf2.error_factor(h, h1, h2, history)
            ok, iterations, _ = bdf2.newton(
                params, t + h, factor, ws, kl, ku, rtol, atol, closed, loop, counts, norm, constant_rows, leftover
            )
            refreshes = int(counts["height_jacobians"]) + int(counts["jacobians"]) - refreshes
            totals[start] += iterations
            end_faces = flowing(model, ws.z)
            wrong = (int(np.sum(start_faces & ~end_faces)), int(np.sum(~start_faces & end_faces)), int(end_faces.sum()))
            results[start] = (ok, iterations, refreshes, evaluations[0], ws.z.copy(), residual, wrong, predicted)
        (ok0, it0, rf0, _, z0, r0, w0, _) = results["predictor"]
        (ok1, it1, rf1, ev1, z1, r1, w1, _) = results["sweep"]
        apart = float(np.max(np.abs(z0 - z1) / (atol + rtol * np.abs(z0))))
        # the cells whose (h, e, g) the step's solve moves by more than a tolerance unit from the predictor
        moved = np.abs(z0 - results["predictor"][7]) / (atol + rtol * np.abs(z0)) > 1.0
        moving = int(np.sum(moved.reshape(-1, 3).any(axis=1)))
        print(
            f"t = {t_stop:g} s, h = {h:.3g} s: residual (tolerance units, largest / mean) predictor "
            f"{np.max(np.abs(r0)):.2g} / {np.mean(np.abs(r0)):.2g}, after the sweeps {np.max(np.abs(r1)):.2g} / "
            f"{np.mean(np.abs(r1)):.2g}; Newton from the predictor {it0} iterations ({rf0} refreshes"
            f"{'' if ok0 else ', failed'}), from the sweeps {it1} ({rf1}{'' if ok1 else ', failed'}; "
            f"{ev1} rate evaluations in the sweeps); solutions {apart:.2g} tolerance units apart; faces flowing at "
            f"the solution {w0[2]}, the predictor opens {w0[0]} more and misses {w0[1]}, the sweeps open {w1[0]} "
            f"more and miss {w1[1]}; cells the solve moves by more than a tolerance unit from the predictor "
            f"{moving} of {z0.size // 3}",
            flush=True,
        )
    done = f" ({sweeps_done} done: they stop once none moves a cell by a tolerance unit)" if args.compiled else ""
    print(f"nx {args.nx}, {args.sweeps} sweep(s){' alternating' if args.symmetric else ''}{done}: Newton iterations "
          f"from the predictor {totals['predictor']}, from the sweeps {totals['sweep']}")  # fmt: skip


if __name__ == "__main__":
    main()
