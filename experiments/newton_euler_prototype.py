r"""PROTOTYPE, not part of heapflow: a compiled backward Euler with damped Newton for the heap model.

Kept for the solver issue (docs/performance.md, "What was tried"): banded LU with
partial pivoting (as LAPACK dgbtf2), a coloured finite-difference Jacobian in the
interleaved ordering (h_c, e_c, g_c), mass-exact columns, Newton with an Armijo line
search and Jacobian refresh when the contraction is slow, a linear-extrapolation
predictor, rate-based convergence, the error estimate h (f(z) - f(y)) / 2 filtered by
(I - hJ)^-1.  Measured (two other jobs on the 2 cores), lead-beads nx = 200, rtol 1e-6:
t = 0 .. 1400 s in 1.9 s, 7 100 steps, mass to 1e-14; the persistent BDF default
takes 2.6 s alone.  Not yet a py-pde solver; counters: steps, Newton failures, rhs
calls, Jacobians, factorisations, error rejections, and three failure reasons.

    python experiments/newton_euler_prototype.py [rtol] [atol]
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numba as nb
import numpy as np

__all__ = ["band_lu", "band_solve", "make_integrator"]

SQRT_EPS = math.sqrt(np.finfo(np.float64).eps)
NEWTON_ITERATIONS = 25
LINE_SEARCH_HALVINGS = 12

#: Exit codes of the compiled loop.
OK, TOO_SMALL, NOT_FINITE, TOO_MANY = 0, 1, 2, 3


# --------------------------------------------------------------------------
# banded LU with partial pivoting (LAPACK dgbtf2 / dgbtrs layout)
# --------------------------------------------------------------------------


@nb.njit(cache=True)
def band_lu(ab, kl, ku, ipiv):  # pragma: no cover - compiled
    """Factorise in place a band matrix stored as ``ab[kl + ku + i - j, j] = A[i, j]``.

    ``ab`` has ``2 kl + ku + 1`` rows; the top ``kl`` hold the fill-in of the
    row exchanges.  Returns 0, or ``j + 1`` when the pivot of column ``j`` is zero.
    """
    n = ab.shape[1]
    kv = kl + ku
    ju = 0
    info = 0
    for j in range(n):
        km = min(kl, n - 1 - j)
        jp = 0
        big = abs(ab[kv, j])
        for r in range(1, km + 1):
            v = abs(ab[kv + r, j])
            if v > big:
                big = v
                jp = r
        ipiv[j] = j + jp
        if ab[kv + jp, j] == 0.0:
            if info == 0:
                info = j + 1
            continue
        ju = max(ju, min(j + ku + jp, n - 1))
        if jp != 0:
            for c in range(j, ju + 1):
                a = ab[kv + j - c, c]
                ab[kv + j - c, c] = ab[kv + j + jp - c, c]
                ab[kv + j + jp - c, c] = a
        piv = ab[kv, j]
        for r in range(1, km + 1):
            ab[kv + r, j] /= piv
        for c in range(j + 1, ju + 1):
            u = ab[kv + j - c, c]
            if u != 0.0:
                for r in range(1, km + 1):
                    ab[kv + j + r - c, c] -= ab[kv + r, j] * u
    return info


@nb.njit(cache=True)
def band_solve(ab, kl, ku, ipiv, b):  # pragma: no cover - compiled
    """Solve ``A x = b`` in place with the factors from :func:`band_lu`."""
    n = ab.shape[1]
    kv = kl + ku
    for j in range(n):
        km = min(kl, n - 1 - j)
        p = ipiv[j]
        if p != j:
            t = b[p]
            b[p] = b[j]
            b[j] = t
        bj = b[j]
        for r in range(1, km + 1):
            b[j + r] -= ab[kv + r, j] * bj
    for j in range(n - 1, -1, -1):
        b[j] /= ab[kv, j]
        bj = b[j]
        for i in range(max(0, j - kv), j):
            b[i] -= ab[kv + i - j, j] * bj


# --------------------------------------------------------------------------
# the integrator, compiled once per right-hand side composition
# --------------------------------------------------------------------------


@nb.njit(cache=True)
def _interleave(state, y):  # pragma: no cover - compiled
    nf, n = state.shape
    for c in range(n):
        for k in range(nf):
            y[nf * c + k] = state[k, c]


@nb.njit(cache=True)
def _deinterleave(y, state):  # pragma: no cover - compiled
    nf, n = state.shape
    for c in range(n):
        for k in range(nf):
            state[k, c] = y[nf * c + k]


@nb.njit(cache=True)
def _scaled_rms(v, y, z, rtol, atol):  # pragma: no cover - compiled
    total = 0.0
    for i in range(v.size):
        sc = atol + rtol * max(abs(y[i]), abs(z[i]))
        total += (v[i] / sc) ** 2
    return math.sqrt(total / v.size)


@nb.njit(cache=True)
def _factor(jac, b, h, ab, kl, ku, ipiv):  # pragma: no cover - compiled
    """``ab <- LU(I - h J)`` with ``J`` in ``jac[b + i - j, j]``."""
    m = jac.shape[1]
    for r in range(ab.shape[0]):
        for j in range(m):
            ab[r, j] = 0.0
    for j in range(m):
        for i in range(max(0, j - b), min(m - 1, j + b) + 1):
            ab[kl + ku + i - j, j] = -h * jac[b + i - j, j]
        ab[kl + ku, j] += 1.0
    return band_lu(ab, kl, ku, ipiv)


def make_integrator(impl: Any) -> Any:
    """The compiled backward-Euler loop for one right-hand side ``impl(state, t, *args)`` (memoised)."""
    return compiled_parts(impl)[2]


@functools.cache
def compiled_parts(impl: Any) -> tuple[Any, Any, Any]:
    """``(evaluate, jacobian, integrate)`` compiled for one right-hand side (memoised)."""

    @nb.njit
    def evaluate(y, t, work, args, out):  # pragma: no cover - compiled
        _deinterleave(y, work)
        rate = impl(work, t, *args)
        _interleave(rate, out)

    @nb.njit
    def jacobian(y, t, f0, work, args, jac, b, scale, yp, f1, counters):  # pragma: no cover - compiled
        """Banded finite-difference Jacobian with column colouring; height rows made to conserve mass."""
        nf = work.shape[0]
        m = y.size
        for k in range(nf):
            big = 0.0
            for c in range(k, m, nf):
                big = max(big, abs(y[c]))
            scale[k] = big
        colours = min(2 * b + 1, m)
        for col in range(colours):
            for j in range(col, m, colours):
                yp[j] = y[j]
                y[j] = y[j] + 1e-3 * SQRT_EPS * max(abs(y[j]), scale[j % nf], 1e-30)
            evaluate(y, t, work, args, f1)
            counters[2] += 1
            for j in range(col, m, colours):
                step = y[j] - yp[j]
                y[j] = yp[j]
                for i in range(max(0, j - b), min(m - 1, j + b) + 1):
                    jac[b + i - j, j] = (f1[i] - f0[i]) / step
        # Columns of the height rows sum to zero where the mass is invariant (a wall);
        # the finite differences leave round-off there, which would leak mass through
        # the Newton updates.  Sums that are not round-off (an outflow) are kept.
        for j in range(m):
            total = 0.0
            size = 0.0
            for i in range(max(0, j - b), min(m - 1, j + b) + 1):
                if i % nf == 0:
                    total += jac[b + i - j, j]
                    size += abs(jac[b + i - j, j])
            if abs(total) <= 1e-3 * size:
                own = nf * (j // nf)
                jac[b + own - j, j] -= total
        counters[3] += 1

    @nb.njit
    def integrate(
        state, t, t_end, tau, args, rtol, atol, max_steps, half_band, counters, newton_tol
    ):  # pragma: no cover
        nf, n = state.shape
        m = nf * n
        b = min(half_band, m - 1)
        kl = b
        ku = b
        work = np.empty((nf, n))
        y = np.empty(m)
        _interleave(state, y)
        fy = np.empty(m)
        z = np.empty(m)
        fz = np.empty(m)
        zt = np.empty(m)
        ft = np.empty(m)
        res = np.empty(m)
        rest = np.empty(m)
        d = np.empty(m)
        yp = np.empty(m)
        f1 = np.empty(m)
        jac = np.zeros((2 * b + 1, m))
        ab = np.zeros((2 * kl + ku + 1, m))
        ipiv = np.empty(m, dtype=np.int64)
        scale = np.empty(nf)
        y_prev = np.empty(m)
        h_prev = 0.0
        have_prev = False
        status = 0
        steps = 0
        evaluate(y, t, work, args, fy)
        counters[2] += 1
        jacobian(y, t, fy, work, args, jac, b, scale, yp, f1, counters)
        fresh = True  # the Jacobian was taken at the current step's start
        h_lu = -1.0
        while t < t_end:
            if steps >= max_steps:
                status = 3
                break
            h = tau
            last = False
            if t + h >= t_end - 1e-12 * abs(t_end):
                h = t_end - t
                last = True
            if h < 1e-14 * max(1.0, abs(t)):
                status = 1
                break
            if h != h_lu:
                _factor(jac, b, h, ab, kl, ku, ipiv)
                counters[4] += 1
                h_lu = h
            # -- Newton on  R(z) = z - y - h f(z) = 0, from the linear extrapolation of the last
            #    two states (explicit Euler on the first step); both keep the mass exactly
            if have_prev:
                ratio = h / h_prev
                for i in range(m):
                    z[i] = y[i] + ratio * (y[i] - y_prev[i])
            else:
                for i in range(m):
                    z[i] = y[i] + h * fy[i]
            evaluate(z, t + h, work, args, fz)
            counters[2] += 1
            for i in range(m):
                res[i] = z[i] - y[i] - h * fz[i]
            rnorm = _scaled_rms(res, y, z, rtol, atol)
            converged = False
            refreshed = False
            dprev = -1.0
            for it in range(NEWTON_ITERATIONS):  # noqa: B007 - read after the loop
                for i in range(m):
                    d[i] = -res[i]
                band_solve(ab, kl, ku, ipiv, d)
                dnorm = _scaled_rms(d, y, z, rtol, atol)
                if not math.isfinite(dnorm):
                    counters[6] += 1
                    break
                if dnorm <= newton_tol:
                    # the correction is far below the error tolerance: take it and stop
                    for i in range(m):
                        z[i] += d[i]
                    evaluate(z, t + h, work, args, fz)
                    counters[2] += 1
                    converged = True
                    break
                # backtracking on the scaled residual (Armijo)
                alpha = 1.0
                accepted = False
                for _ls in range(LINE_SEARCH_HALVINGS):
                    for i in range(m):
                        zt[i] = z[i] + alpha * d[i]
                    evaluate(zt, t + h, work, args, ft)
                    counters[2] += 1
                    for i in range(m):
                        rest[i] = zt[i] - y[i] - h * ft[i]
                    rtn = _scaled_rms(rest, y, zt, rtol, atol)
                    if math.isfinite(rtn) and rtn <= (1.0 - 1e-4 * alpha) * rnorm:
                        accepted = True
                        break
                    alpha *= 0.5
                if accepted:
                    for i in range(m):
                        z[i] = zt[i]
                        fz[i] = ft[i]
                        res[i] = rest[i]
                    rnorm = rtn
                    if alpha * dnorm <= newton_tol:
                        converged = True
                        break
                    if alpha == 1.0 and dprev > 0.0 and dnorm < dprev:
                        theta = dnorm / dprev
                        if dnorm * theta / (1.0 - theta) <= newton_tol:
                            converged = True
                            break
                elif dnorm <= 1.0:
                    # the residual cannot be reduced further, and the correction is within the
                    # error tolerance: take it; the error test below decides on the step
                    for i in range(m):
                        z[i] += d[i]
                    evaluate(z, t + h, work, args, fz)
                    counters[2] += 1
                    converged = True
                    break
                slow = (not accepted) or alpha < 1.0 or (dprev > 0.0 and dnorm > 0.5 * dprev)
                dprev = dnorm * alpha
                if slow:
                    if refreshed and not accepted:
                        counters[7] += 1
                        break
                    if accepted or not refreshed:
                        # a new Jacobian at the current iterate
                        jacobian(z, t + h, fz, work, args, jac, b, scale, yp, f1, counters)
                        _factor(jac, b, h, ab, kl, ku, ipiv)
                        counters[4] += 1
                        h_lu = h
                        refreshed = True
                        fresh = False
                        dprev = -1.0
            if not converged:
                counters[1] += 1
                if it == NEWTON_ITERATIONS - 1:
                    counters[8] += 1
                tau = 0.25 * h
                if not fresh:
                    jacobian(y, t, fy, work, args, jac, b, scale, yp, f1, counters)
                    fresh = True
                    h_lu = -1.0
                continue
            # -- local error of backward Euler, h^2 y''/2 ~ h (f(z) - f(y)) / 2, filtered by (I - hJ)^-1
            for i in range(m):
                d[i] = 0.5 * h * (fz[i] - fy[i])
            band_solve(ab, kl, ku, ipiv, d)
            err = _scaled_rms(d, y, z, rtol, atol)
            if not math.isfinite(err):
                status = 2
                break
            if err > 1.0:
                counters[5] += 1
                tau = h * max(0.2, 0.9 / math.sqrt(err))
                continue
            # -- accept
            t = t_end if last else t + h
            for i in range(m):
                y_prev[i] = y[i]
                y[i] = z[i]
                fy[i] = fz[i]
            h_prev = h
            have_prev = True
            steps += 1
            counters[0] += 1
            fresh = False
            factor = 4.0 if err < 0.0025 else min(4.0, 0.9 / math.sqrt(err))
            if 1.0 <= factor < 1.25:
                factor = 1.0  # keep the factorisation
            proposal = h * max(0.2, factor)
            tau = max(tau, proposal) if last else proposal
        _deinterleave(y, state)
        return t, tau, status

    return evaluate, jacobian, integrate


# --------------------------------------------------------------------------
# trial on lead-beads
# --------------------------------------------------------------------------


def main() -> None:
    import sys
    import time

    from heapflow import load_scene
    from heapflow.model import HeapModel

    rtol = float(sys.argv[1]) if len(sys.argv) > 1 else 1e-6
    atol = float(sys.argv[2]) if len(sys.argv) > 2 else 1e-9
    model = HeapModel.from_scene(load_scene("lead-beads"))
    impl, args = model.compiled_parts()
    integrate = make_integrator(impl)
    state = model.initial_state().copy()
    counters = np.zeros(9, dtype=np.int64)
    integrate(state, 0.0, 1.0, 1e-6, args, rtol, atol, 10**7, 11, counters, 0.03)  # compile
    state = model.initial_state().copy()
    counters[:] = 0
    t, tau, started = 0.0, 1e-6, time.perf_counter()
    for t_end in (1.0, 10.0, 100.0, 400.0, 800.0, 1300.0, 1400.0):
        t, tau, status = integrate(state, t, t_end, tau, args, rtol, atol, 10**7, 11, counters, 0.03)
        mass = state[0].sum() * model.domain.dx / (model.source_flux * t_end) - 1
        print(
            f"t {t_end:6g} status {status} counters {counters} mass {mass:.1e} wall {time.perf_counter() - started:.2f}"
        )


if __name__ == "__main__":
    main()
