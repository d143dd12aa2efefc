r"""The error norms of heapflow's adaptive steppers (``numerics.error_norm``), compiled.

A step's local error ``d`` (or a Newton correction) is measured cell by cell against the tolerance
``sc_i = atol + rtol max(|y_i|, |z_i|)`` of that cell (``y`` the state before the step, ``z`` after), and
the cells are then summed in one of two norms:

* ``"volume"`` (:data:`VOLUME`, the default): ``mean_i |d_i| / sc_i``, the error's volume over the
  tolerance's.  An error confined to one cell counts by its share of the heap, ``1/n``: the tip of the
  thin layer running ahead of the toe (one cell filling at a time, ``nx/2`` fillings on the way to the
  wall) is not resolved in time cell by cell, so the steps of a run grow as ``n^(1/3)`` with the
  number of cells instead of ``n^(1/2)`` (docs/performance.md, "Where the steps go").  It is the norm
  in which the flow law is a contraction (a degenerate diffusion: two heaps' difference in ``L1``
  does not grow), so local errors in it add up to the global error without amplification.
* ``"rms"`` (:data:`RMS`): ``sqrt(mean_i (d_i / sc_i)^2)``, the weighted RMS norm of scipy's and
  Hairer and Wanner's codes; one cell's error counts by ``1/sqrt(n)``.

On an error spread over the heap (``|d_i| / sc_i`` the same everywhere) the two are equal; the volume
norm is at most the RMS one (Cauchy-Schwarz) and lets one cell's error be ``sqrt(n)`` times larger.
:func:`scaled_max` is ``max_i |d_i| / sc_i``; :func:`scaled_max_beside` measures each cell against the larger
of its tolerance and a share of a difference there (a Newton correction cell by cell against the step's
own local error, :func:`heapflow.numerics.bdf2.correction_norm`).
"""

from __future__ import annotations

import math

from ..model.jit import jit

__all__ = [
    "NORMS",
    "RMS",
    "VOLUME",
    "norm_code",
    "scaled_max",
    "scaled_max_beside",
    "scaled_norm",
    "scaled_rms",
    "scaled_volume",
]

#: The codes of the norms in the compiled loops.
RMS, VOLUME = 0, 1
#: ``numerics.error_norm``'s values and their codes.
NORMS = {"rms": RMS, "volume": VOLUME}


def norm_code(error_norm: str) -> int:
    """The compiled loops' code of the norm named ``error_norm``; a ValueError naming the choices else."""
    if error_norm not in NORMS:
        raise ValueError(f"error_norm: got {error_norm!r}; allowed: one of {', '.join(map(repr, NORMS))}")
    return NORMS[error_norm]


@jit
def scaled_rms(v, y, z, rtol, atol):  # pragma: no cover - compiled
    """``sqrt(mean((v / (atol + rtol max(|y|, |z|)))^2))``."""
    total = 0.0
    for i in range(v.size):
        sc = atol + rtol * max(abs(y[i]), abs(z[i]))
        total += (v[i] / sc) ** 2
    return math.sqrt(total / v.size)


@jit
def scaled_volume(v, y, z, rtol, atol):  # pragma: no cover - compiled
    """``mean(|v| / (atol + rtol max(|y|, |z|)))``."""
    total = 0.0
    for i in range(v.size):
        sc = atol + rtol * max(abs(y[i]), abs(z[i]))
        total += abs(v[i]) / sc
    return total / v.size


@jit
def scaled_max(v, y, z, rtol, atol):  # pragma: no cover - compiled
    """``max(|v| / (atol + rtol max(|y|, |z|)))``; NaN if any term is NaN (as the sums are):
    :func:`scaled_max_beside` with no share."""
    return scaled_max_beside(v, y, z, y, y, 0.0, rtol, atol)


@jit
def scaled_max_beside(v, y, z, a, b, share, rtol, atol):  # pragma: no cover - compiled
    """``max(|v| / max(atol + rtol max(|y|, |z|), share |a - b|))``; NaN if any term is NaN."""
    big = 0.0
    for i in range(v.size):
        sc = max(atol + rtol * max(abs(y[i]), abs(z[i])), share * abs(a[i] - b[i]))
        term = abs(v[i]) / sc
        if not term <= big:  # a larger term, or NaN
            big = term
            if math.isnan(term):
                break
    return big


@jit
def scaled_norm(v, y, z, rtol, atol, norm):  # pragma: no cover - compiled
    """``v`` in the norm ``norm`` (:data:`RMS` or :data:`VOLUME`)."""
    if norm == VOLUME:
        return scaled_volume(v, y, z, rtol, atol)
    return scaled_rms(v, y, z, rtol, atol)
