r"""Variable-step BDF2 with a damped Newton method on the banded Jacobian, compiled: heapflow's stiff stepper.

The heap model is stiff (the energy relaxes at ``v / delta``, 10^2 to 10^4 per
second; the surface at ``D / dx^2``) while the heap rises at 10^-4 m/s, and its
right-hand side switches: cells freeze and flow as the front moves, and the
flow law's excess slope passes a C1 ramp.  :class:`heapflow.engines.pde.bdf2.BDF2Solver` (registered
with py-pde as ``"bdf2"``) runs it; it integrates, with ``w = h_n / h_{n-1}``,

.. math::  z - \frac{(1+w)^2}{1+2w} y_n + \frac{w^2}{1+2w} y_{n-1}
           = \frac{1+w}{1+2w} h_n f(t_n + h_n, z), \qquad y_{n+1} = z,

(backward Euler, ``z - y_n = h f(z)``, for the first two steps), all in one compiled
loop (:func:`integrate_template`), derived in docs/model.md ("Time stepping"):

* Newton's method on ``I - gamma J`` (``gamma`` the factor of ``f`` above), ``J`` the
  model's banded Jacobian by coloured finite differences (:mod:`heapflow.jacobian`),
  factorised by a banded LU with partial pivoting (:func:`band_lu`, LAPACK's
  ``dgbtf2``) on the band the rates actually reach (:func:`band_limits`: 7 below and 3
  above the diagonal in the interleaved ordering ``(h_c, e_c, g_c)``); the factors are
  kept while ``gamma`` changes by less than a factor 1.3, ``J`` while Newton contracts;
* an Armijo line search on the scaled residual, so that Newton survives the switches,
  and a new Jacobian at the iterate when it contracts slowly;
* the local error from the predictor's miss: Newton starts from the parabola through
  the last three states, and ``C (z - z_pred)`` with
  ``C = h (h + h_1) / ((2h + h_1)(h + h_1 + h_2))`` estimates BDF2's ``h^3 y'''`` term
  (``2/9`` at constant steps), in the weighted RMS norm of ``atol + rtol max(|y_n|, |z|)``;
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
"""

from __future__ import annotations

import inspect
import math
from typing import Any

import numba as nb
import numpy as np

from .banded import band_solve, factor_shifted

__all__ = ["COUNTERS", "STATUS", "integrate_template", "template_source"]

#: Newton iterations before a step is given up (and retried at a quarter of the step).
NEWTON_ITERATIONS = 25
#: Halvings of the Newton step in the line search.
LINE_SEARCH_HALVINGS = 12
#: The factors of I - h J are kept while the step stays within this ratio of theirs.
REFACTOR_RATIO = 1.3
#: Newton stops when its (estimated) remaining correction is below this, in the error norm.
NEWTON_TOL = 0.03

#: Exit codes of the compiled loop, and what they mean.
STATUS = {
    0: "ok",
    1: "the step size fell below 1e-14 max(1 s, t): no step size passes the error test and Newton",
    2: "the rates or their Jacobian are not finite (NaN or Inf) at the state reached, at every step size tried",
    3: "numerics.max_steps reached",
}

# slots of the loop's scalar memory
T, TAU, H_PREV, H_PREV2, GAMMA_LU, HISTORY, FRESH, STARTED = range(8)
N_SCALARS = 8
#: counters of the loop (stalled: the line search failed after a fresh Jacobian)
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
)
N_COUNTERS = len(COUNTERS)


@nb.njit(cache=True)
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


@nb.njit(cache=True)
def interleave(state, y):  # pragma: no cover - compiled
    """``y[nf c + k] = state[k, c]``: fields side by side cell by cell (the banded ordering)."""
    nf, n = state.shape
    for c in range(n):
        for k in range(nf):
            y[nf * c + k] = state[k, c]


@nb.njit(cache=True)
def deinterleave(y, state):  # pragma: no cover - compiled
    """The inverse of :func:`interleave`."""
    nf, n = state.shape
    for c in range(n):
        for k in range(nf):
            state[k, c] = y[nf * c + k]


@nb.njit(cache=True)
def parabola_weights(s, h1, h2):  # pragma: no cover - compiled
    """Weights of the states at ``t``, ``t - h1``, ``t - h1 - h2`` for the parabola through them at ``t + s``."""
    return (
        (s + h1) * (s + h1 + h2) / (h1 * (h1 + h2)),
        -s * (s + h1 + h2) / (h1 * h2),
        s * (s + h1) / ((h1 + h2) * h2),
    )


@nb.njit(cache=True)
def scaled_rms(v, y, z, rtol, atol):  # pragma: no cover - compiled
    """``sqrt(mean((v / (atol + rtol max(|y|, |z|)))^2))``: the error norm."""
    total = 0.0
    for i in range(v.size):
        sc = atol + rtol * max(abs(y[i]), abs(z[i]))
        total += (v[i] / sc) ** 2
    return math.sqrt(total / v.size)


# --------------------------------------------------------------------------
# the loop; its source is compiled inside each composition's generated module
# (heapflow.compiled), where ``impl`` and ``band`` are that composition's
# --------------------------------------------------------------------------

impl: Any = None  # bound in the generated module: the composition's right-hand side
band: Any = None  # bound in the generated module: its coloured banded Jacobian


def integrate_template(state, t_end, args, rtol, atol, max_steps, closed, mem, jac, ab, kl, ku, ipiv, scal, counters):
    """Step until ``t >= t_end``; write the state at ``t_end`` into ``state``; a code of :data:`STATUS`.

    ``mem`` holds (rows) the last three accepted states, at ``scal[T]``, ``scal[T] - scal[H_PREV]``
    and that ``- scal[H_PREV2]``, and ``f`` of the last, in the interleaved ordering; ``jac`` the
    banded Jacobian, ``ab``/``ipiv`` the factors of ``I - scal[GAMMA_LU] J``; ``scal`` the loop's
    scalars: ``scal[STARTED] = 0`` starts afresh from ``state`` at ``scal[T]`` with the first step
    ``scal[TAU]``.  The method is backward Euler for the first two steps and BDF2 after.
    """
    nf, n = state.shape
    m = nf * n
    b = jac.shape[0] // 2
    y = mem[0]
    y1 = mem[1]
    y2 = mem[2]
    fy = mem[3]
    work = np.empty((nf, n))
    z = np.empty(m)
    zp = np.empty(m)
    base = np.empty(m)
    fz = np.empty(m)
    zt = np.empty(m)
    ft = np.empty(m)
    res = np.empty(m)
    rest = np.empty(m)
    d = np.empty(m)
    t = scal[T]
    tau = scal[TAU]
    if scal[STARTED] == 0.0:
        interleave(state, y)
        deinterleave(y, work)
        interleave(impl(work, t, *args), fy)
        counters[2] += 1
        counters[2] += band(work, t, args, b, jac, kl, ku)
        counters[3] += 1
        y1[:] = y
        y2[:] = y
        scal[H_PREV] = 0.0
        scal[H_PREV2] = 0.0
        scal[GAMMA_LU] = -1.0
        scal[HISTORY] = 0.0
        scal[FRESH] = 1.0
        scal[STARTED] = 1.0
    gamma_lu = scal[GAMMA_LU]
    fresh = scal[FRESH] != 0.0  # the Jacobian was taken at the present step's start
    status = 0
    not_finite = False  # the last Newton failure met NaN or Inf
    while t < t_end:
        if counters[0] >= max_steps:
            status = 3
            break
        h = tau
        if h < 1e-14 * max(1.0, abs(t)):
            status = 2 if not_finite else 1
            break
        history = int(scal[HISTORY])
        h1 = scal[H_PREV]
        h2 = scal[H_PREV2]
        # the formula  z - base = gamma f(t + h, z)  and the predictor zp (also Newton's start):
        # BDF2 once two steps are behind (zp: the parabola through the last three states),
        # backward Euler before (zp: the line through the last two, or explicit Euler)
        if history >= 2:
            w = h / h1
            a1 = (1.0 + w) ** 2 / (1.0 + 2.0 * w)
            a2 = w * w / (1.0 + 2.0 * w)
            gamma = h * (1.0 + w) / (1.0 + 2.0 * w)
            l0, l1, l2 = parabola_weights(h, h1, h2)
            for i in range(m):
                base[i] = a1 * y[i] - a2 * y1[i]
                zp[i] = l0 * y[i] + l1 * y1[i] + l2 * y2[i]
        else:
            gamma = h
            for i in range(m):
                base[i] = y[i]
            if history == 1:
                for i in range(m):
                    zp[i] = y[i] + (h / h1) * (y[i] - y1[i])
            else:
                for i in range(m):
                    zp[i] = y[i] + h * fy[i]
        if gamma_lu <= 0.0 or gamma > REFACTOR_RATIO * gamma_lu or gamma * REFACTOR_RATIO < gamma_lu:
            factor_shifted(jac, b, gamma, ab, kl, ku, ipiv)
            counters[4] += 1
            gamma_lu = gamma
        # Newton on R(z) = z - base - gamma f(z); every start and update keeps the mass exactly
        z[:] = zp
        deinterleave(z, work)
        interleave(impl(work, t + h, *args), fz)
        counters[2] += 1
        for i in range(m):
            res[i] = z[i] - base[i] - gamma * fz[i]
        rnorm = scaled_rms(res, y, z, rtol, atol)
        converged = False
        refreshed = False
        dprev = -1.0
        for _it in range(NEWTON_ITERATIONS):
            counters[8] += 1
            for i in range(m):
                d[i] = -res[i]
            band_solve(ab, kl, ku, ipiv, d)
            if closed:
                keep_mass(d, res, nf)
            dnorm = scaled_rms(d, y, z, rtol, atol)
            if not math.isfinite(dnorm):
                counters[6] += 1
                not_finite = True
                break
            # backtracking on the scaled residual (Armijo), unless the correction is already
            # far below the error tolerance
            alpha = 1.0
            accepted = False
            rtn = rnorm
            for _ls in range(LINE_SEARCH_HALVINGS if dnorm > NEWTON_TOL else 0):
                for i in range(m):
                    zt[i] = z[i] + alpha * d[i]
                deinterleave(zt, work)
                interleave(impl(work, t + h, *args), ft)
                counters[2] += 1
                for i in range(m):
                    rest[i] = zt[i] - base[i] - gamma * ft[i]
                rtn = scaled_rms(rest, y, zt, rtol, atol)
                if math.isfinite(rtn) and rtn <= (1.0 - 1e-4 * alpha) * rnorm:
                    accepted = True
                    break
                alpha *= 0.5
            if accepted:
                z[:] = zt
                fz[:] = ft
                res[:] = rest
                rnorm = rtn
                if alpha * dnorm <= NEWTON_TOL:
                    converged = True
                    break
                if alpha == 1.0 and dprev > 0.0 and dnorm < dprev:
                    theta = dnorm / dprev
                    if dnorm * theta / (1.0 - theta) <= NEWTON_TOL:
                        converged = True
                        break
            elif dnorm <= 1.0:
                # the correction is far below the tolerance, or the residual cannot be reduced
                # further and the correction is within it: take it; the error test decides
                for i in range(m):
                    z[i] += d[i]
                deinterleave(z, work)
                interleave(impl(work, t + h, *args), fz)
                counters[2] += 1
                converged = True
                break
            slow = (not accepted) or alpha < 1.0 or (dprev > 0.0 and dnorm > 0.5 * dprev)
            dprev = dnorm * alpha
            if slow:
                if refreshed and not accepted:
                    counters[7] += 1
                    break
                # a new Jacobian at the present iterate
                deinterleave(z, work)
                counters[2] += band(work, t + h, args, b, jac, kl, ku)
                counters[3] += 1
                factor_shifted(jac, b, gamma, ab, kl, ku, ipiv)
                counters[4] += 1
                gamma_lu = gamma
                refreshed = True
                fresh = False
                dprev = -1.0
        if converged:
            not_finite = False
        else:
            counters[1] += 1
            tau = 0.25 * h
            if not fresh:
                deinterleave(y, work)
                counters[2] += band(work, t, args, b, jac, kl, ku)
                counters[3] += 1
                fresh = True
                gamma_lu = -1.0
            continue
        # local error from the predictor's miss (docs/model.md, "Time stepping"):
        # BDF2: -h (h + h1) / ((2 h + h1)(h + h1 + h2)) (z - zp);  backward Euler: h / (h + h1) (z - zp)
        if history >= 1:
            if history >= 2:
                c = h * (h + h1) / ((2.0 * h + h1) * (h + h1 + h2))
                order = 2
            else:
                c = h / (h + h1)
                order = 1
            for i in range(m):
                d[i] = c * (z[i] - zp[i])
        else:
            # first step: h (f(z) - f(y)) / 2, filtered by (I - h J)^-1 against the stiff components
            for i in range(m):
                d[i] = 0.5 * h * (fz[i] - fy[i])
            band_solve(ab, kl, ku, ipiv, d)
            order = 1
        err = scaled_rms(d, y, z, rtol, atol)
        if not math.isfinite(err):
            status = 2
            break
        if err > 1.0:
            counters[5] += 1
            tau = h * max(0.2, 0.9 * err ** (-1.0 / (order + 1)))
            continue
        # accept
        t = t + h
        y2[:] = y1
        y1[:] = y
        y[:] = z
        fy[:] = fz
        scal[H_PREV2] = h1
        scal[H_PREV] = h
        scal[HISTORY] = min(history + 1, 2)
        counters[0] += 1
        fresh = False
        # BDF2 is zero-stable for step ratios below 1 + sqrt(2): grow by at most 2 once it runs
        cap = 2.0 if history + 1 >= 2 else 4.0
        grow = cap if err < 1e-6 else min(cap, 0.9 * err ** (-1.0 / (order + 1)))
        tau = h * max(0.2, grow)
    scal[T] = t
    scal[TAU] = tau
    scal[GAMMA_LU] = gamma_lu
    scal[FRESH] = 1.0 if fresh else 0.0
    # the state at t_end: the interpolant of the last steps (quadratic once three states are
    # behind, else linear), which keeps the mass; the nodes are t, t - h1, t - h1 - h2
    h1 = scal[H_PREV]
    h2 = scal[H_PREV2]
    history = int(scal[HISTORY])
    if status == 0 and t > t_end and history >= 1:
        s = t_end - t  # in (-h1, 0)
        if history >= 2 and h2 > 0.0:
            l0, l1, l2 = parabola_weights(s, h1, h2)
            for i in range(m):
                z[i] = l0 * y[i] + l1 * y1[i] + l2 * y2[i]
        else:
            theta = (s + h1) / h1
            for i in range(m):
                z[i] = y1[i] + theta * (y[i] - y1[i])
        deinterleave(z, state)
    else:
        deinterleave(y, state)
    return status


def template_source() -> str:
    """The loop's source, renamed ``integrate``, for the generated module of each composition."""
    return inspect.getsource(integrate_template).replace("def integrate_template(", "def integrate(", 1)


#: What the generated module imports from here for :func:`template_source`'s loop (numba
#: freezes the constants; the module's fingerprint covers this file).
TEMPLATE_IMPORTS = (
    "band_solve deinterleave factor_shifted interleave keep_mass parabola_weights scaled_rms "
    "NEWTON_ITERATIONS LINE_SEARCH_HALVINGS REFACTOR_RATIO NEWTON_TOL "
    "T TAU H_PREV H_PREV2 GAMMA_LU HISTORY FRESH STARTED"
).split()
