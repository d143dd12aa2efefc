"""Banded LU with partial pivoting, compiled: the linear algebra of heapflow's stiff stepper.

Band matrices are stored by columns, ``ab[j, kl + ku + i - j] = A[i, j]`` (LAPACK's
band storage, transposed so that every inner loop runs along contiguous memory);
:func:`band_lu` and :func:`band_solve` are ``dgbtf2`` and ``dgbtrs``, and
:func:`factor_shifted` factorises ``I - h J`` for a Jacobian ``J`` in the
coloured-difference layout of :mod:`heapflow.numerics.jacobian`.
"""

from __future__ import annotations

from ..model.jit import jit

__all__ = ["band_lu", "band_solve", "factor_shifted"]


@jit
def band_lu(ab, kl, ku, ipiv):  # pragma: no cover - compiled
    """Factorise in place the band matrix stored as ``ab[j, kl + ku + i - j] = A[i, j]``.

    LAPACK's ``dgbtf2`` with the band transposed, so every inner loop runs along
    contiguous memory.  ``ab`` has ``2 kl + ku + 1`` columns; the first ``kl`` take
    the fill-in of the row exchanges.  Returns 0, or ``j + 1`` when column ``j`` has
    no nonzero pivot.
    """
    n = ab.shape[0]
    kv = kl + ku
    ju = 0
    info = 0
    for j in range(n):
        km = min(kl, n - 1 - j)
        jp = 0
        big = abs(ab[j, kv])
        for r in range(1, km + 1):
            v = abs(ab[j, kv + r])
            if v > big:
                big = v
                jp = r
        ipiv[j] = j + jp
        if ab[j, kv + jp] == 0.0:
            if info == 0:
                info = j + 1
            continue
        ju = max(ju, min(j + ku + jp, n - 1))
        if jp != 0:
            for c in range(j, ju + 1):
                a = ab[c, kv + j - c]
                ab[c, kv + j - c] = ab[c, kv + j + jp - c]
                ab[c, kv + j + jp - c] = a
        piv = ab[j, kv]
        for r in range(1, km + 1):
            ab[j, kv + r] /= piv
        for c in range(j + 1, ju + 1):
            u = ab[c, kv + j - c]
            if u != 0.0:
                base = kv + j - c
                for r in range(1, km + 1):
                    ab[c, base + r] -= ab[j, kv + r] * u
    return info


@jit
def band_solve(ab, kl, ku, ipiv, b):  # pragma: no cover - compiled
    """Solve ``A x = b`` in place with the factors from :func:`band_lu` (``dgbtrs``)."""
    n = ab.shape[0]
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
            b[j + r] -= ab[j, kv + r] * bj
    for j in range(n - 1, -1, -1):
        b[j] /= ab[j, kv]
        bj = b[j]
        lo = max(0, j - kv)
        for i in range(lo, j):
            b[i] -= ab[j, kv + i - j] * bj


@jit
def factor_shifted(jac, b, h, ab, kl, ku, ipiv):  # pragma: no cover - compiled
    """``ab <- LU(I - h J)``, ``J`` the band ``-ku <= i - j <= kl`` of ``jac[b + i - j, j]``; band_lu's info."""
    m = jac.shape[1]
    kv = kl + ku
    ab[:, :] = 0.0
    for j in range(m):
        for i in range(max(0, j - ku), min(m - 1, j + kl) + 1):
            ab[j, kv + i - j] = -h * jac[b + i - j, j]
        ab[j, kv] += 1.0
    return band_lu(ab, kl, ku, ipiv)
