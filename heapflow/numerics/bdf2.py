r"""Variable-step BDF2 with a damped Newton method on the banded Jacobian, compiled: heapflow's stiff stepper.

The heap model is stiff (the energy relaxes at ``v / delta``, 10^2 to 10^4 per
second; the surface at ``D / dx^2``) while the heap rises at 10^-4 m/s, and its
right-hand side switches: cells freeze and flow as the front moves, and the
flow law's excess slope passes a C1 ramp.  :class:`heapflow.engines.pde.bdf2.BDF2Solver` (registered
with py-pde as ``"bdf2"``) runs it; it integrates, with ``w = h_n / h_{n-1}``,

.. math::  z - \frac{(1+w)^2}{1+2w} y_n + \frac{w^2}{1+2w} y_{n-1}
           = \frac{1+w}{1+2w} h_n f(t_n + h_n, z), \qquad y_{n+1} = z,

(backward Euler, ``z - y_n = h f(z)``, for the first two steps), all in one compiled
loop (:func:`integrate`), derived in docs/model.md ("Time stepping"):

* Newton's method on ``I - step_factor J`` (``step_factor`` the factor of ``f`` above), ``J`` the
  model's banded Jacobian by coloured finite differences (:mod:`heapflow.numerics.jacobian`),
  factorised by a banded LU with partial pivoting (:func:`band_lu`, LAPACK's
  ``dgbtf2``) on the band the rates actually reach (:func:`band_limits`: 7 below and 3
  above the diagonal in the interleaved ordering ``(h_c, e_c, g_c)``); every step attempt takes
  the height rows anew at its predictor, analytically
  (:func:`heapflow.model.compiled.height_jacobian`, one pass: the flow law's switches live
  there) and factorises, while the energy and closure rows (smooth) are kept while Newton contracts,
  and for the whole run where their rates are affine in the state
  (:attr:`heapflow.model.HeapModel.affine_energy_and_closure`: the constant jump law);
* an Armijo line search on the scaled residual, so that Newton survives the switches,
  and when it contracts slowly the height rows at the iterate, then a whole new Jacobian
  there; where the search finds no
  descent, a correction is taken only from a Jacobian at the iterate itself (a stale one can
  hold a face flowing that is frozen at the iterate, whose stiffness makes the correction
  tiny while the residual is not);
* the local error from the predictor's miss: Newton starts from the parabola through
  the last three states, and ``C (z - z_pred)`` with
  ``C = h (h + h_1) / ((2h + h_1)(h + h_1 + h_2))`` estimates BDF2's ``h^3 y'''`` term
  (``2/9`` at constant steps), in the error norm ``numerics.error_norm`` of the cells' tolerances
  ``atol + rtol max(|y_n|, |z|)`` (:mod:`heapflow.numerics.norms`: the volume norm by default, in which
  the thin layer's tip does not set the step cell by cell, or the weighted RMS norm), and Newton's
  corrections in the same norm, with every cell's leftover below the larger of its tolerance and a tenth
  of its own local error (:func:`correction_norm`);
  the step follows ``h_new = h min(2, 0.9 err^(-1/3))`` (BDF2 is zero-stable for step
  ratios below ``1 + sqrt 2``);
* mass: in a closed cell every Newton update solves with a matrix whose height rows'
  column sums are those of ``I`` (the Jacobian's mass fix) and is then made to carry
  the residual's volume exactly (:func:`keep_mass`, against the solve's rounding); the
  formula's weights sum to one and the predictor is exact on linear functions, so the
  heap's volume grows by exactly ``h W`` a step, to round-off;
* no restart at tracker interrupts: the loop steps past the interrupt and hands py-pde
  the interpolant of its last three states (quadratic, mass-exact), then continues
  from where it was, so snapshots do not change the trajectory.

A profile translating rigidly, ``h = H(x) + v t`` with steady ``e`` and ``g``, has
``f = const``: it is an exact solution of the scheme whatever the steps, so the
steady shape carries no time-discretisation error, and the steps grow to the output
interval and beyond once the profile translates.

The loop is an ordinary compiled function: numba compiles it (with the model's
right-hand side and Jacobian inside) for the parameter types of
:class:`heapflow.model.compiled.ModelParams`, the same for every composition of
processes, and caches it on disk (:mod:`heapflow.model.jit`).  Between calls it keeps its arrays in a
:class:`Workspace`, its scalars in a record of :data:`LOOP_STATE` and its counts in a
record of :data:`COUNTS` (:func:`new_loop_state`, :func:`new_counts`); Newton's method
is :func:`newton`.  With ``NUMBA_DISABLE_JIT=1`` it all runs as plain Python, with the
same numbers (tests/test_implicit.py checks it).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..model.compiled import evolution_rate, height_jacobian
from ..model.jit import jit
from .banded import band_solve, factor_shifted
from .jacobian import band
from .norms import VOLUME, scaled_max_beside, scaled_norm, scaled_rms, scaled_volume

__all__ = [
    "COUNTERS",
    "COUNTS",
    "LOOP_STATE",
    "STATUS",
    "Workspace",
    "integrate",
    "new_counts",
    "new_loop_state",
    "newton",
    "workspace",
]

#: Newton iterations before a step is given up (and retried at a quarter of the step).
NEWTON_ITERATIONS = 25
#: Halvings of the Newton step in the line search.
LINE_SEARCH_HALVINGS = 12
#: Newton stops when its (estimated) remaining correction is below this, in the error norm.
NEWTON_TOL = 0.03
#: Newton's leftover in a cell may be this share of the cell's local error (:func:`correction_norm`).
LEFTOVER_SHARE = 0.1

#: Exit codes of the compiled loop.
OK, STEP_TOO_SMALL, NOT_FINITE, MAX_STEPS = 0, 1, 2, 3
#: What the exit codes mean.
STATUS = {
    OK: "ok",
    STEP_TOO_SMALL: "the step size fell below 1e-14 max(1 s, t): no step size passes the error test and Newton",
    NOT_FINITE: (
        "the rates or their Jacobian are not finite (NaN or Inf) at the state reached, at every step size tried"
    ),
    MAX_STEPS: "numerics.max_steps reached",
}

#: The loop's scalars, kept between calls (one record, :func:`new_loop_state`).
LOOP_STATE = np.dtype(
    [
        ("t", np.float64),  # time of the last accepted state
        ("tau", np.float64),  # the next step to try
        ("h_prev", np.float64),  # the last accepted step
        ("h_prev2", np.float64),  # the one before
        ("history", np.int64),  # accepted steps behind the state, at most 2 (BDF2 from 2 on)
        ("fresh", np.bool_),  # the Jacobian was taken at the present step's start
        ("started", np.bool_),  # False: start afresh from the state handed in, at t, trying tau first
        # open cells: the outflow integrated by the formula itself (m2), at t, t - h_prev, the one before,
        # and at the t_end of the last call (the interpolant's)
        ("drained", np.float64),
        ("drained1", np.float64),
        ("drained2", np.float64),
        ("drained_out", np.float64),
    ]
)

#: The loop's counters (stalled: the line search failed after a fresh Jacobian).
COUNTERS = (
    "steps",
    "newton_failures",
    "rhs_evaluations",
    "jacobians",
    "factorisations",
    "error_rejections",
    "newton_not_finite",
    "newton_stalled",
    "newton_iterations",
    "height_jacobians",
)
#: The counters as a record (:func:`new_counts`).
COUNTS = np.dtype([(name, np.int64) for name in COUNTERS])


def new_loop_state(t: float, tau: float, drained: float = 0.0) -> np.ndarray:
    """A loop state that starts afresh at ``t`` with the first step ``tau`` (an array of one record),
    the outflow integrated so far ``drained`` (m2, open cells).

    A record array, so that its record has attributes in Python too (``NUMBA_DISABLE_JIT=1``).
    """
    loop = np.zeros(1, dtype=LOOP_STATE).view(np.recarray)
    loop["t"] = t
    loop["tau"] = tau
    loop["drained"] = drained
    loop["drained_out"] = drained
    return loop


def new_counts() -> np.ndarray:
    """Counters at zero (an array of one record of :data:`COUNTS`, a record array like :func:`new_loop_state`)."""
    return np.zeros(1, dtype=COUNTS).view(np.recarray)


class Workspace(NamedTuple):
    """The loop's arrays, kept between calls; states are interleaved, ``y[nf c + k] = state[k, c]``."""

    y: np.ndarray  # the last accepted state
    y1: np.ndarray  # the one before (at t - h_prev)
    y2: np.ndarray  # and the one before that (at t - h_prev - h_prev2)
    fy: np.ndarray  # the rates at y
    jac: np.ndarray  # the banded Jacobian, jac[b + i - j, j] (numerics.jacobian.band)
    ab: np.ndarray  # the banded LU factors of I - step_factor J, for the step attempt under way (numerics.banded)
    ipiv: np.ndarray  # their pivots
    work: np.ndarray  # a state in the model's layout (nf, n)
    base: np.ndarray  # the formula's known part: z - base = step_factor f(t + h, z)
    zp: np.ndarray  # the predictor
    z: np.ndarray  # Newton's iterate
    fz: np.ndarray  # the rates at z
    res: np.ndarray  # the residual at z
    zt: np.ndarray  # the line search's trial iterate
    ft: np.ndarray  # the rates there
    rest: np.ndarray  # the residual there
    d: np.ndarray  # a Newton update, then the local error


def workspace(nf: int, n: int, b: int, kl: int, ku: int) -> Workspace:
    """The arrays of :class:`Workspace` for ``nf`` fields on ``n`` cells, a Jacobian of half band ``b``
    and factors of the band ``(kl, ku)``."""
    m = nf * n

    def vector() -> np.ndarray:
        return np.zeros(m)

    return Workspace(
        y=vector(),
        y1=vector(),
        y2=vector(),
        fy=vector(),
        jac=np.zeros((2 * b + 1, m)),
        ab=np.zeros((m, 2 * kl + ku + 1)),
        ipiv=np.zeros(m, dtype=np.int64),
        work=np.zeros((nf, n)),
        base=vector(),
        zp=vector(),
        z=vector(),
        fz=vector(),
        res=vector(),
        zt=vector(),
        ft=vector(),
        rest=vector(),
        d=vector(),
    )


@jit
def copy(source, target):  # pragma: no cover - compiled
    """``target[:] = source`` for vectors of one size, by a loop (numba compiles a slice assignment's
    shape check and its error message anew in every function: seconds of a cold start)."""
    for i in range(source.size):
        target[i] = source[i]


@jit
def keep_mass(d, res, nf):  # pragma: no cover - compiled
    """Make the Newton update's height components sum to ``-sum(res)`` over the height rows.

    In a closed cell ``sum_h f = W`` exactly, so an update ``d`` with ``sum_h d = -sum_h R(z)``
    keeps ``sum_h R = 0``: the volume grows by exactly ``h W`` a step.  The mass-exact Jacobian
    gives that in exact arithmetic; the banded solve's rounding (``cond(I - h J) eps``, 1e-11 of
    the volume at steps of a minute) does not, so the difference is spread over the height
    components in proportion to their size.
    """
    target = 0.0
    total = 0.0
    size = 0.0
    for i in range(0, d.size, nf):
        target -= res[i]
        total += d[i]
        size += abs(d[i])
    if size > 0.0:
        excess = (target - total) / size
        for i in range(0, d.size, nf):
            d[i] += excess * abs(d[i])


@jit
def interleave(state, y):  # pragma: no cover - compiled
    """``y[nf c + k] = state[k, c]``: fields side by side cell by cell (the banded ordering)."""
    nf, n = state.shape
    for c in range(n):
        for k in range(nf):
            y[nf * c + k] = state[k, c]


@jit
def deinterleave(y, state):  # pragma: no cover - compiled
    """The inverse of :func:`interleave`."""
    nf, n = state.shape
    for c in range(n):
        for k in range(nf):
            state[k, c] = y[nf * c + k]


@jit
def parabola_weights(s, h1, h2):  # pragma: no cover - compiled
    """Weights of the states at ``t``, ``t - h1``, ``t - h1 - h2`` for the parabola through them at ``t + s``."""
    return (
        (s + h1) * (s + h1 + h2) / (h1 * (h1 + h2)),
        -s * (s + h1 + h2) / (h1 * h2),
        s * (s + h1) / ((h1 + h2) * h2),
    )


@jit
def correction_norm(d, y, z, zp, lte_factor, rtol, atol, norm):  # pragma: no cover - compiled
    """A Newton correction's size against :data:`NEWTON_TOL`, in the step's error norm.

    RMS: ``scaled_rms(d)``.  Volume: ``max(scaled_volume(d), NEWTON_TOL max_i |d_i| / w_i)`` with
    ``w_i = max(sc_i, lte_factor |z_i - zp_i|)``, so Newton stops when its remaining correction is below
    ``NEWTON_TOL`` of the tolerance in volume and, in every cell, below the larger of that cell's tolerance
    and ``LEFTOVER_SHARE`` of its local error (``lte_factor = LEFTOVER_SHARE C``, ``C (z - zp)`` the error
    estimate of :func:`local_error`; 0 for the first step).  The volume norm alone would let one cell's
    leftover grow as ``n``; a bound at the tolerance alone makes Newton resolve the tip of the thin layer,
    whose local error the volume norm lets be ``n`` tolerances, to a fraction of its own error.
    """
    if norm == VOLUME:
        volume = scaled_volume(d, y, z, rtol, atol)
        big = NEWTON_TOL * scaled_max_beside(d, y, z, z, zp, lte_factor, rtol, atol)
        if math.isnan(volume) or math.isnan(big):  # max() would drop a NaN
            return math.nan
        return max(volume, big)
    return scaled_rms(d, y, z, rtol, atol)


# --------------------------------------------------------------------------
# one step: the formula and its predictor, Newton, the local error
# --------------------------------------------------------------------------


@jit
def predict(h, h1, h2, history, ws):  # pragma: no cover - compiled
    """Set ``ws.base`` and the predictor ``ws.zp`` of the step ``h``; return ``step_factor``.

    The formula is ``z - base = step_factor f(t + h, z)``: BDF2 once two steps are behind (``zp`` the
    parabola through the last three states), backward Euler before (``zp`` the line through the
    last two, or explicit Euler).
    """
    y, y1, y2, fy, base, zp = ws.y, ws.y1, ws.y2, ws.fy, ws.base, ws.zp
    m = y.size
    if history >= 2:
        w = h / h1
        a1 = (1.0 + w) ** 2 / (1.0 + 2.0 * w)
        a2 = w * w / (1.0 + 2.0 * w)
        step_factor = h * (1.0 + w) / (1.0 + 2.0 * w)
        l0, l1, l2 = parabola_weights(h, h1, h2)
        for i in range(m):
            base[i] = a1 * y[i] - a2 * y1[i]
            zp[i] = l0 * y[i] + l1 * y1[i] + l2 * y2[i]
    else:
        step_factor = h
        for i in range(m):
            base[i] = y[i]
        if history == 1:
            for i in range(m):
                zp[i] = y[i] + (h / h1) * (y[i] - y1[i])
        else:
            for i in range(m):
                zp[i] = y[i] + h * fy[i]
    return step_factor


@jit
def newton(
    params, t, step_factor, ws, kl, ku, rtol, atol, closed, loop, counts, norm, constant_rows, lte_factor
):  # pragma: no cover - compiled
    """Solve ``R(z) = z - base - step_factor f(t, z) = 0`` from the predictor: ``(converged, iterations, not_finite)``.

    Damped Newton on the factors of ``I - step_factor J`` in ``ws``: from ``z = ws.zp`` each update
    solves with them (and, in a closed cell, keeps the mass exactly, :func:`keep_mass`) and is
    backtracked on the scaled residual (Armijo) unless it is already far below the tolerance;
    when Newton contracts slowly the Jacobian's height rows are taken anew at the iterate
    (analytically, :func:`heapflow.model.compiled.height_jacobian`: the flow law's switches are
    there) and, if it is slow again, the whole Jacobian; each is refactorised
    (``loop.fresh`` follows).  ``constant_rows``: the energy and closure rows do not change with the state
    (:attr:`heapflow.model.HeapModel.affine_energy_and_closure`), so the height rows at the iterate make
    the whole Jacobian there, and no differences are taken.  The corrections are measured by
    :func:`correction_norm` in the error norm ``norm``, the residual in the RMS norm.  On convergence
    ``ws.z`` holds the solution and ``ws.fz`` its rates.  ``not_finite``: the last update was NaN or Inf.
    """
    nf, n = ws.work.shape
    m = nf * n
    b = ws.jac.shape[0] // 2
    y, base, work = ws.y, ws.base, ws.work
    z, fz, res, zt, ft, rest, d = ws.z, ws.fz, ws.res, ws.zt, ws.ft, ws.rest, ws.d
    # every start and update keeps the mass exactly
    copy(ws.zp, z)
    deinterleave(z, work)
    interleave(evolution_rate(work, t, params), fz)
    counts.rhs_evaluations += 1
    for i in range(m):
        res[i] = z[i] - base[i] - step_factor * fz[i]
    rnorm = scaled_rms(res, y, z, rtol, atol)
    at_iterate = False  # the Jacobian (and its factors) were taken at the present iterate z
    heights_next = True  # a slow iteration takes the height rows anew first, the whole Jacobian after
    dprev = -1.0
    for iteration in range(1, NEWTON_ITERATIONS + 1):
        for i in range(m):
            d[i] = -res[i]
        band_solve(ws.ab, kl, ku, ws.ipiv, d)
        if closed:
            keep_mass(d, res, nf)
        dnorm = correction_norm(d, y, z, ws.zp, lte_factor, rtol, atol, norm)
        if not math.isfinite(dnorm):
            counts.newton_not_finite += 1
            return False, iteration, True
        # backtracking on the scaled residual (Armijo), unless the correction is already
        # far below the error tolerance
        alpha = 1.0
        accepted = False
        rtn = rnorm
        for _ls in range(LINE_SEARCH_HALVINGS if dnorm > NEWTON_TOL else 0):
            for i in range(m):
                zt[i] = z[i] + alpha * d[i]
            deinterleave(zt, work)
            interleave(evolution_rate(work, t, params), ft)
            counts.rhs_evaluations += 1
            for i in range(m):
                rest[i] = zt[i] - base[i] - step_factor * ft[i]
            rtn = scaled_rms(rest, y, zt, rtol, atol)
            if math.isfinite(rtn) and rtn <= (1.0 - 1e-4 * alpha) * rnorm:
                accepted = True
                break
            alpha *= 0.5
        if accepted:
            copy(zt, z)
            copy(ft, fz)
            copy(rest, res)
            rnorm = rtn
            at_iterate = False
            if alpha * dnorm <= NEWTON_TOL:
                return True, iteration, False
            if alpha == 1.0 and dprev > 0.0 and dnorm < dprev:
                theta = dnorm / dprev
                if dnorm * theta / (1.0 - theta) <= NEWTON_TOL:
                    return True, iteration, False
        elif dnorm <= NEWTON_TOL or (dnorm <= 1.0 and at_iterate):
            # the correction is far below the tolerance (no line search), or the residual cannot
            # be reduced further and the correction, by the Jacobian at z itself, is within the
            # tolerance: take it; the error test decides.  The latter only by the
            # Jacobian at z: a stale one can have a face flowing (a stiffness D c / dx^2 of 1e6)
            # that is frozen at z, and then its correction is tiny while the residual is not (an
            # unconverged step accepted with a residual of 1e5 tolerances made the wall cell of a
            # lead-beads variant a tower, docs/model.md "Time stepping")
            for i in range(m):
                z[i] += d[i]
            deinterleave(z, work)
            interleave(evolution_rate(work, t, params), fz)
            counts.rhs_evaluations += 1
            return True, iteration, False
        slow = (not accepted) or alpha < 1.0 or (dprev > 0.0 and dnorm > 0.5 * dprev)
        dprev = dnorm * alpha
        if slow:
            if at_iterate and not accepted:  # the Jacobian at z itself gives no descent
                counts.newton_stalled += 1
                return False, iteration, False
            deinterleave(z, work)
            if heights_next or constant_rows:
                # the height rows at the present iterate (one pass, no differences): where a face
                # switched between frozen and flowing since the Jacobian was taken, that is what changed;
                # with constant energy and closure rows that is the whole Jacobian at z
                height_jacobian(work, params, b, ws.jac, kl, ku)
                counts.height_jacobians += 1
                heights_next = False
                at_iterate = constant_rows
            else:
                # a new Jacobian at the present iterate
                counts.rhs_evaluations += band(work, t, params, b, ws.jac, kl, ku)
                counts.jacobians += 1
                at_iterate = True
                heights_next = True
            factor_shifted(ws.jac, b, step_factor, ws.ab, kl, ku, ws.ipiv)
            counts.factorisations += 1
            loop.fresh = False
            dprev = -1.0
    return False, NEWTON_ITERATIONS, False


@jit
def error_factor(h, h1, h2, history):  # pragma: no cover - compiled
    """``C`` of the local error ``C (z - zp)`` (:func:`local_error`); 0 for the first step, whose estimate is not
    the predictor's miss."""
    if history >= 2:
        return h * (h + h1) / ((2.0 * h + h1) * (h + h1 + h2))
    if history == 1:
        return h / (h + h1)
    return 0.0


@jit
def local_error(h, h1, h2, history, ws, kl, ku, rtol, atol, norm):  # pragma: no cover - compiled
    """``(err, order)``: the step's local error in the error norm ``norm`` (:mod:`heapflow.numerics.norms`),
    from the predictor's miss.

    docs/model.md, "Time stepping": BDF2: ``-h (h + h1) / ((2 h + h1)(h + h1 + h2)) (z - zp)``;
    backward Euler: ``h / (h + h1) (z - zp)``; the first step: ``h (f(z) - f(y)) / 2``, filtered by
    ``(I - h J)^-1`` against the stiff components.
    """
    y, z, zp, d = ws.y, ws.z, ws.zp, ws.d
    m = y.size
    if history >= 1:
        c = error_factor(h, h1, h2, history)
        order = 2 if history >= 2 else 1
        for i in range(m):
            d[i] = c * (z[i] - zp[i])
    else:
        for i in range(m):
            d[i] = 0.5 * h * (ws.fz[i] - ws.fy[i])
        band_solve(ws.ab, kl, ku, ws.ipiv, d)
        order = 1
    return scaled_norm(d, y, z, rtol, atol, norm), order


@jit
def interpolate(s, h1, h2, history, ws, out):  # pragma: no cover - compiled
    """``out <-`` the state at ``t + s`` (``-h1 < s < 0``) by the interpolant of the last steps.

    Quadratic once three states are behind, else linear; either keeps the mass.  The nodes are
    ``t``, ``t - h1``, ``t - h1 - h2``.
    """
    y, y1, y2 = ws.y, ws.y1, ws.y2
    if history >= 2 and h2 > 0.0:
        l0, l1, l2 = parabola_weights(s, h1, h2)
        for i in range(y.size):
            out[i] = l0 * y[i] + l1 * y1[i] + l2 * y2[i]
    else:
        theta = (s + h1) / h1
        for i in range(y.size):
            out[i] = y1[i] + theta * (y[i] - y1[i])


@jit
def edge_outflow(fz, nf, inflow, dx):  # pragma: no cover - compiled
    """The area flux (m2/s) out over the open edges at the rates ``fz``: ``inflow - dx sum_c dh_c/dt``.

    The scheme is in flux form, so the fluxes between cells cancel in the sum and what is left is
    the source's ``inflow`` less the edge flux, to round-off (tests/test_open_edges.py compares it
    with the model's own edge flux).
    """
    total = 0.0
    for i in range(0, fz.size, nf):
        total += fz[i]
    return inflow - dx * total


@jit
def keep_volume(params, t, step_factor, ws):  # pragma: no cover - compiled
    """Make the converged step's residual carry no volume in an open cell: ``sum_c R_h(z) = 0``.

    Newton stops within its tolerance, and in an open cell no update keeps the volume (the
    outflow's derivative enters it, :func:`keep_mass` is for walls), so the heap's area would drift
    from ``inflow t - Q`` by the residual's volume, 1e-9 to 1e-7 of the inflow over a run.  The
    volume ``V = sum_c R_h`` is taken off the height components away from both edges (three cells
    in from each, beyond the edge flux's stencil, so the outflow does not change), in proportion to
    the residual there (where Newton left it; of the weightings tried, this, the step's change and
    uniform, the one that disturbs a stationary state least); the fluxes between cells cancel in
    ``sum_c f_h``, so the new residual's volume is zero to round-off.  The rates ``ws.fz`` are
    evaluated anew at the corrected ``z``.  Returns the rate evaluations made (0 or 1).
    """
    nf, n = ws.work.shape
    z, base, fz, work = ws.z, ws.base, ws.fz, ws.work
    margin = 3
    if n <= 2 * margin:
        return 0
    volume = 0.0
    for c in range(n):
        i = nf * c
        volume += z[i] - base[i] - step_factor * fz[i]
    size = 0.0
    for c in range(margin, n - margin):
        size += abs(z[nf * c] - base[nf * c] - step_factor * fz[nf * c])
    if volume == 0.0:
        return 0
    cells = n - 2 * margin
    for c in range(margin, n - margin):
        i = nf * c
        weight = abs(z[i] - base[i] - step_factor * fz[i]) / size if size > 0.0 else 1.0 / cells
        z[i] -= volume * weight
    deinterleave(z, work)
    interleave(evolution_rate(work, t, params), fz)
    return 1


@jit
def drained_next(h, h1, history, loop, step_factor, rate):  # pragma: no cover - compiled
    """The outflow integrated to ``t + h`` by the step's own formula: ``Q_{n+1} - base_Q = step_factor O(z)``.

    The heights obey the same formula and ``sum_c dh_c/dt dx = inflow - O``, so the heap's area
    ``A`` and ``Q`` keep ``A + Q - inflow t`` constant up to the volume of Newton's residual (BDF2
    and backward Euler integrate ``inflow t`` exactly).
    """
    if history >= 2:
        w = h / h1
        a1 = (1.0 + w) ** 2 / (1.0 + 2.0 * w)
        a2 = w * w / (1.0 + 2.0 * w)
        return a1 * loop.drained - a2 * loop.drained1 + step_factor * rate
    return loop.drained + step_factor * rate


# --------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------


@jit
def integrate(
    state,
    t_end,
    params,
    rtol,
    atol,
    max_steps,
    closed,
    kl,
    ku,
    ws,
    loop_state,
    counters,
    inflow,
    dx,
    norm,
    constant_rows,
):
    """Step until ``t >= t_end``; write the state at ``t_end`` into ``state``; a code of :data:`STATUS`.

    ``params`` is the model's :class:`heapflow.model.compiled.ModelParams`, ``ws`` the
    :class:`Workspace` (the last three accepted states, at ``t``, ``t - h_prev`` and that
    ``- h_prev2``, the Jacobian and its factors), ``loop_state`` an array of one
    :data:`LOOP_STATE` record (``started = False``: start afresh from ``state`` at ``t`` with
    the first step ``tau``) and ``counters`` one of :data:`COUNTS`.  ``(kl, ku)``: the band
    of the factors.  The method is backward Euler for the first two steps and BDF2 after.
    An open cell (``closed`` False) also integrates its outflow (:func:`edge_outflow`, with the
    source's area flux ``inflow`` and the cell size ``dx``) by the same formula
    (:func:`drained_next`): ``loop_state.drained_out`` is its value at ``t_end``.  ``norm``: the error
    norm's code (:data:`heapflow.numerics.norms.NORMS`).  ``constant_rows``: the energy and closure rows of
    the Jacobian are the same at every state (:func:`newton`; a failed step then takes no new differences).
    """
    loop = loop_state[0]
    counts = counters[0]
    y, y1, y2, fy, z, fz, work = ws.y, ws.y1, ws.y2, ws.fy, ws.z, ws.fz, ws.work
    b = ws.jac.shape[0] // 2
    t = loop.t
    tau = loop.tau
    if not loop.started:
        interleave(state, y)
        deinterleave(y, work)
        interleave(evolution_rate(work, t, params), fy)
        counts.rhs_evaluations += 1
        counts.rhs_evaluations += band(work, t, params, b, ws.jac, kl, ku)
        counts.jacobians += 1
        copy(y, y1)
        copy(y, y2)
        loop.drained1 = loop.drained
        loop.drained2 = loop.drained
        loop.h_prev = 0.0
        loop.h_prev2 = 0.0
        loop.history = 0
        loop.fresh = True
        loop.started = True
    status = OK
    not_finite = False  # the last Newton failure met NaN or Inf
    while t < t_end:
        if counts.steps >= max_steps:
            status = MAX_STEPS
            break
        h = tau
        if h < 1e-14 * max(1.0, abs(t)):
            status = NOT_FINITE if not_finite else STEP_TOO_SMALL
            break
        history = loop.history
        h1 = loop.h_prev
        h2 = loop.h_prev2
        step_factor = predict(h, h1, h2, history, ws)
        # the height rows at the predictor (analytic, one pass): Newton starts from the flow's state
        # at the predictor, not at the step its Jacobian was taken (a stale height row holds a face
        # frozen that has started to flow; lead-beads at nx = 1600: 13 % fewer Newton iterations)
        deinterleave(ws.zp, work)
        height_jacobian(work, params, b, ws.jac, kl, ku)
        counts.height_jacobians += 1
        factor_shifted(ws.jac, b, step_factor, ws.ab, kl, ku, ws.ipiv)
        counts.factorisations += 1
        lte_factor = LEFTOVER_SHARE * error_factor(h, h1, h2, history)
        converged, iterations, newton_not_finite = newton(
            params, t + h, step_factor, ws, kl, ku, rtol, atol, closed, loop, counts, norm, constant_rows, lte_factor
        )
        counts.newton_iterations += iterations
        if converged:
            not_finite = False
        else:
            if newton_not_finite:
                not_finite = True
            counts.newton_failures += 1
            tau = 0.25 * h
            # a whole Jacobian at the step's start (the next attempt takes the height rows at its predictor,
            # so with constant energy and closure rows there is nothing more to take)
            if not loop.fresh and not constant_rows:
                deinterleave(y, work)
                counts.rhs_evaluations += band(work, t, params, b, ws.jac, kl, ku)
                counts.jacobians += 1
                loop.fresh = True
            continue
        if not closed:
            counts.rhs_evaluations += keep_volume(params, t + h, step_factor, ws)
        err, order = local_error(h, h1, h2, history, ws, kl, ku, rtol, atol, norm)
        if not math.isfinite(err):
            status = NOT_FINITE
            break
        if err > 1.0:
            counts.error_rejections += 1
            tau = h * max(0.2, 0.9 * err ** (-1.0 / (order + 1)))
            continue
        # accept
        if not closed:
            drained = drained_next(h, h1, history, loop, step_factor, edge_outflow(fz, work.shape[0], inflow, dx))
            loop.drained2 = loop.drained1
            loop.drained1 = loop.drained
            loop.drained = drained
        t = t + h
        copy(y1, y2)
        copy(y, y1)
        copy(z, y)
        copy(fz, fy)
        loop.h_prev2 = h1
        loop.h_prev = h
        loop.history = min(history + 1, 2)
        counts.steps += 1
        loop.fresh = False
        # BDF2 is zero-stable for step ratios below 1 + sqrt(2): grow by at most 2 once it runs
        cap = 2.0 if history + 1 >= 2 else 4.0
        grow = cap if err < 1e-6 else min(cap, 0.9 * err ** (-1.0 / (order + 1)))
        tau = h * max(0.2, grow)
    loop.t = t
    loop.tau = tau
    # the state at t_end: the interpolant of the last steps, which keeps the mass
    loop.drained_out = loop.drained
    if status == OK and t > t_end and loop.history >= 1:
        s = t_end - t
        interpolate(s, loop.h_prev, loop.h_prev2, loop.history, ws, z)
        deinterleave(z, state)
        if loop.history >= 2 and loop.h_prev2 > 0.0:  # the same interpolant as the state's
            l0, l1, l2 = parabola_weights(s, loop.h_prev, loop.h_prev2)
            loop.drained_out = l0 * loop.drained + l1 * loop.drained1 + l2 * loop.drained2
        else:
            theta = (s + loop.h_prev) / loop.h_prev
            loop.drained_out = loop.drained1 + theta * (loop.drained - loop.drained1)
    else:
        deinterleave(y, state)
    return status
