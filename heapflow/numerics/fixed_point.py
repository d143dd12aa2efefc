r"""The translating state solved directly: pseudo-transient continuation on the banded Jacobian, and its stability.

After its transient the heap rises rigidly, ``h = H(x) + c t`` with ``e`` and ``g``
stationary: in the co-moving frame a fixed point of the model's own discrete equations,

.. math::  R(y) = f(y) - c\,u = 0, \qquad u = (1, 0, 0) \text{ in every cell (the height rows)},

with ``c = W / L`` in a closed cell (the height rows of ``f`` sum to ``W / dx``: no other
``c`` has a solution) and ``c = 0`` with an open edge (a stationary heap).  With walls the
equations are invariant under ``H -> H + const``: ``J u = 0`` and ``l^T J = 0`` (``l`` the sum
over the height rows, the mass), so ``J`` is singular and Newton's matrix is not.

:func:`solve_translating` finds the fixed point by **pseudo-transient continuation**
(Kelley and Keyes, SIAM J. Numer. Anal. 35, 1998; Coffey, Kelley and Keyes 2003): backward
Euler steps of ``dy/dtau = R(y)`` in the co-moving frame,

.. math::  (I - \tau_k J(y_k))\, d_k = \tau_k R(y_k), \qquad y_{k+1} = y_k + d_k,

with the pseudo step grown by switched evolution relaxation, ``tau_{k+1} = tau_k
||R(y_k)|| / ||R(y_{k+1})||``, or, where that is less, to the step that changes the state by
a tenth of its scale (a filling transient: the residual stays of one size while the heap
builds up, and SER alone would keep the pseudo step at its start); by at most 10 a step,
and a step that makes the residual grow more than tenfold, or not finite, is retried at a
quarter of the pseudo step.  As ``tau``
grows it is Newton's method, and ``I - tau J`` stays regular where ``J`` is not: its height
rows' column sums are those of ``I``, so every update keeps the mass of the start (the
free constant of the translating state is fixed by it).  The matrix is factorised by the
same banded LU as the time stepper's (:mod:`heapflow.numerics.banded`), on the Jacobian by
coloured differences (:mod:`heapflow.numerics.jacobian`).

:func:`leading_eigenvalues` is the linear stability check: the eigenvalues of the
co-moving Jacobian with the largest real parts, the translation's zero eigenvalue (right
eigenvector ``u``, left ``l``) moved out of the way by Brauer's rank-one shift
``J - s u l^T / (l^T u)``, which leaves every other eigenvalue where it is.  A fixed point
with an eigenvalue of positive real part is one the transient never settles on: with an
imaginary part it leaves it oscillating (a Hopf pair).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.linalg

from ..model.compiled import evolution_rate
from .banded import band_solve, factor_shifted
from .bdf2 import deinterleave, interleave
from .jacobian import HALF_BAND, band

__all__ = ["FixedPoint", "co_moving_jacobian", "leading_eigenvalues", "solve_translating"]

#: The pseudo step grows by at most this factor a step.
GROWTH = 10.0
#: While the residual does not fall, the pseudo step grows to change the state by this much of its scales.
TARGET = 0.1
#: A step whose residual grows by more than this factor is retried at a quarter of the pseudo step.
REJECT = 10.0
#: The largest pseudo step, over the Jacobian's largest entry: ``I - tau J`` keeps the identity's
#: part (the translation's direction, where ``J u = 0``) to 1e-6 of the rest, and the slowest mode
#: still contracts by ``1 / (1 + tau |lambda|)`` a step (Newton's method to all purposes).
STIFFNESS_MAX = 1e6
#: Converged when the last update is below this in the scaled max-norm (of the fields' scales).
UPDATE_TOL = 1e-11
#: ... or when it has stopped falling at this level (the round-off of the rates).
ROUND_OFF = 1e-9
#: And only at full (Newton) steps with the co-moving rates below this, over the fields' scales (1/s).
RESIDUAL_TOL = 1e-8


class FixedPoint(NamedTuple):
    """What :func:`solve_translating` found."""

    state: np.ndarray  #: the state ``(nf, n)`` at the last iterate
    converged: bool
    iterations: int  #: pseudo steps accepted
    residual: float  #: ``max |R_k| / scale_k`` at the last iterate (1/s)
    update: float  #: the last update, ``max |d_k| / scale_k``
    message: str


def co_moving_residual(params: object, state: np.ndarray, speed: float) -> np.ndarray:
    """``f(state) - speed u``: the co-moving frame's rate, zero at the translating state (``state`` is only
    read, as in the time stepper's loop)."""
    rate = np.asarray(evolution_rate(state, 0.0, params))
    rate[0] -= speed
    return rate


def _norm(v: np.ndarray, weights: np.ndarray) -> float:
    return float(np.max(np.abs(v) * weights)) if v.size else 0.0


def solve_translating(
    params: object,
    state: np.ndarray,
    speed: float,
    kl: int,
    ku: int,
    scales: np.ndarray,
    *,
    tau: float = 1e6,
    max_iterations: int = 200,
) -> FixedPoint:
    """The fixed point of ``R(y) = f(y) - speed u`` near ``state`` (``(nf, n)``, interleaved inside).

    ``params`` are the model's compiled parameters (:class:`heapflow.model.compiled.ModelParams`),
    ``(kl, ku)`` the Jacobian's band (:func:`heapflow.numerics.jacobian.band_limits`), ``scales``
    one positive scale per field (the norms are relative to them), ``tau`` the first pseudo step
    (s; large: Newton from the start).  Pseudo-transient continuation (module docstring).
    """
    nf, n = state.shape
    m = nf * n
    b = min(HALF_BAND, m - 1)
    weights = np.tile(1.0 / np.asarray(scales, dtype=float), n)
    y = np.zeros(m)
    interleave(np.ascontiguousarray(state, dtype=float), y)
    work = np.array(state, dtype=float)
    jac = np.zeros((2 * b + 1, m))
    ab = np.zeros((m, 2 * kl + ku + 1))
    ipiv = np.zeros(m, dtype=np.int64)
    r = np.zeros(m)
    trial = np.zeros(m)
    r_trial = np.zeros(m)

    def residual(v: np.ndarray, out: np.ndarray) -> float:
        deinterleave(v, work)
        interleave(co_moving_residual(params, work, speed), out)
        return _norm(out, weights)

    rn = residual(y, r)
    if not math.isfinite(rn):
        return FixedPoint(state.copy(), False, 0, rn, math.inf, "the rates are not finite at the start")
    accepted = 0
    update = math.inf
    stalled = 0
    fresh = False  # the Jacobian is that of the present iterate
    tau_max = math.inf
    for _ in range(4 * max_iterations):
        if accepted >= max_iterations:
            break
        if not fresh:
            deinterleave(y, work)
            band(work, 0.0, params, b, jac, kl, ku)
            fresh = True
            tau_max = STIFFNESS_MAX / max(float(np.max(np.abs(jac))), 1e-300)
            tau = min(tau, tau_max)
        factor_shifted(jac, b, tau, ab, kl, ku, ipiv)
        d = tau * r
        band_solve(ab, kl, ku, ipiv, d)
        trial[:] = y + d
        rt = residual(trial, r_trial)
        if not math.isfinite(rt) or rt > REJECT * rn:
            tau *= 0.25
            if tau < 1e-12:
                break
            continue
        previous = update
        update = _norm(d, weights)
        y, trial = trial, y
        r, r_trial = r_trial, r
        # switched evolution relaxation, or (while the state still changes a lot: a filling transient,
        # whose residual does not fall) the step that changes it by TARGET of its scale
        ser = rn / rt if rt > 0.0 else GROWTH
        tau = min(tau * min(GROWTH, max(ser, TARGET / update if update > 0.0 else GROWTH)), tau_max)
        rn = rt
        accepted += 1
        fresh = False
        newton = tau >= 1e-3 * tau_max  # a Newton step to all purposes: not a short pseudo step's small update
        if update <= UPDATE_TOL and newton and rn <= RESIDUAL_TOL:
            deinterleave(y, work)
            return FixedPoint(work.copy(), True, accepted, rn, update, f"converged: update {update:.1e}")
        stalled = stalled + 1 if update > 0.5 * previous else 0
        if update <= ROUND_OFF and stalled >= 3 and newton and rn <= RESIDUAL_TOL:
            deinterleave(y, work)
            return FixedPoint(
                work.copy(), True, accepted, rn, update, f"converged to the rates' round-off: update {update:.1e}"
            )
    deinterleave(y, work)
    why = (
        f"not converged after {accepted} pseudo steps: update {update:.1e}, residual {rn:.1e}, pseudo step {tau:.1e} s"
    )
    return FixedPoint(work.copy(), False, accepted, rn, update, why)


def co_moving_jacobian(params: object, state: np.ndarray, kl: int, ku: int) -> np.ndarray:
    """The Jacobian ``df/dy`` at ``state`` as a dense matrix, in the interleaved ordering ``y[nf c + k]``."""
    nf, n = state.shape
    m = nf * n
    b = min(HALF_BAND, m - 1)
    jac = np.zeros((2 * b + 1, m))
    band(np.array(state, dtype=float), 0.0, params, b, jac, kl, ku)
    dense = np.zeros((m, m))
    for offset in range(-ku, kl + 1):  # dense[i, j] = jac[b + i - j, j] on the diagonal i - j = offset
        j = np.arange(max(0, -offset), min(m, m - offset))
        dense[j + offset, j] = jac[b + offset, j]
    return dense


def leading_eigenvalues(jacobian: np.ndarray, nf: int, *, translation: bool, count: int = 4) -> np.ndarray:
    """The ``count`` eigenvalues of ``jacobian`` with the largest real parts, largest first.

    ``translation``: the state is a translating one (walls), whose zero eigenvalue (right
    eigenvector ``u``, the height rows; left ``l``, the same) is not a mode of the shape; it is
    moved to ``-s`` (``s`` beyond the spectrum) by Brauer's shift ``J - s u l^T / (l^T u)``
    and left out.
    """
    a = np.array(jacobian, dtype=float)
    m = a.shape[0]
    if translation:
        u = np.zeros(m)
        u[0::nf] = 1.0
        shift = 10.0 * max(float(np.max(np.abs(a).sum(axis=1))), 1.0)  # beyond Gershgorin's discs
        a -= shift * np.outer(u, u) / float(u @ u)
    values = scipy.linalg.eigvals(a, overwrite_a=True, check_finite=False)
    if translation:
        values = values[np.argsort(np.abs(values + shift))[1:]]  # the shifted one is -shift
    order = np.argsort(-values.real, kind="stable")
    return np.asarray(values[order[:count]])
