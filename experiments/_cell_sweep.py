r"""A nonlinear Gauss-Seidel sweep over the cells, as Newton's start in an implicit step (issue 13; an experiment).

Compiled, for ``experiments/newton_start_replay.py --compiled``; built into bdf2's loop on the branch
``experiment/gauss-seidel-start`` and measured there, not kept (docs/performance.md, "A nonlinear
Gauss-Seidel sweep as Newton's start").

An implicit step solves ``R(z) = z - base - step_factor f(t, z) = 0`` for the interleaved state
``z`` (``(h, e, g)`` side by side cell by cell, :mod:`heapflow.numerics.bdf2`).  Where an avalanche
runs ahead of the predictor, Newton opens the faces it crosses one an iteration: the flow law's
derivative is 0 below the critical slope, so a face the iterate has not yet made flow is not in the
matrix, and its flux enters only once an iterate makes it flow (docs/performance.md, "A nonlinear
Gauss-Seidel sweep as Newton's start").  A sweep in the flow's direction carries the front across
the whole grid in one pass: each cell's three residuals

``R_c(z) = z_c - base_c - step_factor f_c(z)``

are solved for its own ``(h_c, e_c, g_c)`` with the other cells held (:func:`solve_cell`: a 3 x 3
Newton with differenced columns of the cell's own rates,
:func:`heapflow.model.compiled.cell_rate`, and a backtracking line search), the cells taken from
the source to the edge, so that the flux a cell passes on is already the updated one when the
next is solved.  A cell whose residual is already below :data:`CELL_TOL` tolerance units is
left as it is (one evaluation of its rates); the sweeps stop once none moves a cell by more
than :data:`SWEEP_MOVE` tolerance units, or after the number asked for.

The sweep does not keep the heap's volume (its cells are solved one at a time, and where the front
stops, the last cell it reached holds what the next has not yet taken).  Newton's first full update
restores it (:func:`heapflow.numerics.bdf2.keep_mass`), but a damped one leaves part of the defect;
on the branch, Newton's damped updates after a sweep are made to take ``sum_h R`` to 0 too.  Giving
the heights the predictor's volume back before Newton instead (spread over the cells that moved, or
over all) takes from the front what opens its faces for Newton: glass-beads' six replayed steps at nx
400 took 98 and 82 Newton iterations from those starts, against 87 from the predictor and 12 from
the sweeps with the damped updates fixed.
"""

from __future__ import annotations

import math

from heapflow.model.compiled import cell_rate
from heapflow.model.jit import jit

__all__ = ["CELL_ITERATIONS", "CELL_TOL", "SWEEP_MOVE", "solve_cell", "sweep"]

#: A cell's residual is solved to this many tolerance units (its largest of the three, each scaled by
#: ``atol + rtol |z|``).
CELL_TOL = 0.1
#: Newton iterations on one cell's three residuals.
CELL_ITERATIONS = 6
#: Halvings of one cell's Newton step in its line search.
CELL_HALVINGS = 8
#: The sweeps stop once a sweep moves no cell by more than this many tolerance units.
SWEEP_MOVE = 1.0
#: The columns of a cell's Jacobian are differenced with steps of this share of its values
#: (or of ``atol / rtol``, a value's typical size, where the value is smaller).
DIFFERENCE_STEP = 1.5e-8


@jit
def _units(d0, d1, d2, x0, x1, x2, rtol, atol):  # pragma: no cover - compiled
    """The largest of ``|d_k|`` in tolerance units ``atol + rtol |x_k|``."""
    return max(abs(d0) / (atol + rtol * abs(x0)), abs(d1) / (atol + rtol * abs(x1)), abs(d2) / (atol + rtol * abs(x2)))


@jit
def _scaled_residual(z, base, i, step_factor, f0, f1, f2, rtol, atol):  # pragma: no cover - compiled
    """``(r0, r1, r2, largest)``: cell ``i // 3``'s three residuals and the largest in tolerance units."""
    r0 = z[i] - base[i] - step_factor * f0
    r1 = z[i + 1] - base[i + 1] - step_factor * f1
    r2 = z[i + 2] - base[i + 2] - step_factor * f2
    return r0, r1, r2, _units(r0, r1, r2, z[i], z[i + 1], z[i + 2], rtol, atol)


@jit
def _solve3(a, b0, b1, b2):  # pragma: no cover - compiled
    """``a x = b`` for a 3 x 3 ``a`` (Cramer's rule; ``a`` is ``I - step_factor df/dz`` of one cell)."""
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    x0 = (b0 * c00 + a[0, 1] * (b2 * a[1, 2] - b1 * a[2, 2]) + a[0, 2] * (b1 * a[2, 1] - b2 * a[1, 1])) / det
    x1 = (a[0, 0] * (b1 * a[2, 2] - b2 * a[1, 2]) + b0 * c01 + a[0, 2] * (b2 * a[1, 0] - b1 * a[2, 0])) / det
    x2 = (a[0, 0] * (b2 * a[1, 1] - b1 * a[2, 1]) + a[0, 1] * (b1 * a[2, 0] - b2 * a[1, 0]) + b0 * c02) / det
    return x0, x1, x2


@jit
def solve_cell(params, t, step_factor, z, base, c, rtol, atol, jac):  # pragma: no cover - compiled
    """Solve cell ``c``'s three residuals for its own ``(h_c, e_c, g_c)`` in ``z``, the other cells held:
    ``(moved, evaluations)``, how far it moved the cell (tolerance units, at the start's scale) and the
    evaluations of its rates.  ``jac``: a 3 x 3 scratch array."""
    i = 3 * c
    h, e, g = z[0::3], z[1::3], z[2::3]
    f0, f1, f2 = cell_rate(h, e, g, t, params, c)
    evaluations = 1
    r0, r1, r2, rn = _scaled_residual(z, base, i, step_factor, f0, f1, f2, rtol, atol)
    if rn < CELL_TOL:
        return 0.0, evaluations
    x0, x1, x2 = z[i], z[i + 1], z[i + 2]
    typical = atol / rtol
    for _ in range(CELL_ITERATIONS):
        for k in range(3):
            kept = z[i + k]
            dz = DIFFERENCE_STEP * max(abs(kept), typical)
            z[i + k] = kept + dz
            p0, p1, p2 = cell_rate(h, e, g, t, params, c)
            z[i + k] = kept
            jac[0, k] = -step_factor * (p0 - f0) / dz
            jac[1, k] = -step_factor * (p1 - f1) / dz
            jac[2, k] = -step_factor * (p2 - f2) / dz
            jac[k, k] += 1.0
        evaluations += 3
        d0, d1, d2 = _solve3(jac, -r0, -r1, -r2)
        if not (math.isfinite(d0) and math.isfinite(d1) and math.isfinite(d2)):
            break
        y0, y1, y2 = z[i], z[i + 1], z[i + 2]
        alpha = 1.0
        accepted = False
        for _ls in range(CELL_HALVINGS):
            z[i], z[i + 1], z[i + 2] = y0 + alpha * d0, y1 + alpha * d1, y2 + alpha * d2
            t0, t1, t2 = cell_rate(h, e, g, t, params, c)
            evaluations += 1
            s0, s1, s2, sn = _scaled_residual(z, base, i, step_factor, t0, t1, t2, rtol, atol)
            if sn < rn:
                accepted = True
                f0, f1, f2, r0, r1, r2, rn = t0, t1, t2, s0, s1, s2, sn
                break
            alpha *= 0.5
        if not accepted:
            z[i], z[i + 1], z[i + 2] = y0, y1, y2
            break
        if rn < CELL_TOL:
            break
    return _units(z[i] - x0, z[i + 1] - x1, z[i + 2] - x2, x0, x1, x2, rtol, atol), evaluations


@jit
def sweep(params, t, step_factor, z, base, rtol, atol, sweeps, jac):  # pragma: no cover - compiled
    """Up to ``sweeps`` Gauss-Seidel sweeps over the cells of ``z``, source to edge, each cell solved by
    :func:`solve_cell`: ``(sweeps done, evaluations of one cell's rates)``.  Stops after a sweep that
    moved no cell by more than :data:`SWEEP_MOVE` tolerance units."""
    n = z.size // 3
    evaluations = 0
    for k in range(sweeps):
        largest = 0.0
        for c in range(n):
            moved, used = solve_cell(params, t, step_factor, z, base, c, rtol, atol, jac)
            evaluations += used
            largest = max(largest, moved)
        if largest <= SWEEP_MOVE:
            return k + 1, evaluations
    return sweeps, evaluations
