r"""The heap model's Jacobian ``d(rate)/d(state)``, by compiled coloured finite differences.

Every rate depends on cells at most three apart (:func:`heapflow.solvers.jacobian_sparsity`),
so in the interleaved ordering ``(h_c, e_c, g_c)`` the Jacobian is banded with
``b = 11`` sub- and super-diagonals and ``2 b + 1 = 23`` groups of columns that
share no row: 23 right-hand-side calls build it (Curtis, Powell and Reid 1974).
The loop runs in numba, so a Jacobian of the default scene takes about a
millisecond instead of scipy's ``num_jac`` overhead of several.

Column ``j`` is perturbed by ``1e-3 sqrt(eps) max(|y_j|, max|field|)``: the field's
scale keeps the step meaningful where the value itself is zero (a bare floor), and
the step is far below the usual ``sqrt(eps)`` because a flowing cell's excess slope
lies inside the flow law's C1 ramp, where a larger step misjudged F' by several
per cent (at D = 1 m2/s that made BDF 20 times slower than with scipy's ``num_jac``).

Mass: the cell rates of the height are flux differences, so in a closed cell the
columns of the height rows sum to zero exactly.  Finite differences leave a
round-off residue there, which a Newton iteration would turn into a mass leak;
the residue (where it is below ``1e-3`` of the column's size: an outflow is kept)
is removed from the column's own height entry.

:func:`make_jacobian` returns ``jac(t, y)`` in the layout py-pde's and scipy's
integrators use (the state ``(h, e, g)`` flattened field by field), as a scipy
CSC matrix with the fixed band pattern.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

__all__ = ["HALF_BAND", "make_jacobian"]

#: Half bandwidth in the interleaved ordering: three fields, rates reach cells at most three apart.
HALF_BAND = 3 * 3 + 2


def make_jacobian(model: Any) -> tuple[Any, dict[str, int]]:
    """``(jac, counts)``: ``jac(t, y)`` the Jacobian at the flat state ``y`` as a CSC matrix.

    ``counts["rhs_evaluations"]`` adds up the right-hand-side calls spent on it.
    """
    from .compiled import composition

    _, args = model.compiled_parts()
    band = composition(*model.kernels).band
    nf, n = 3, model.domain.n
    m = nf * n
    b = min(HALF_BAND, m - 1)
    # the band's entries, interleaved (i, j) -> flat field-by-field indices
    jj, off = np.meshgrid(np.arange(m), np.arange(-b, b + 1))
    ii = jj + off
    keep = (ii >= 0) & (ii < m)
    rows_i, cols_j = ii[keep], jj[keep]
    flat_rows = (rows_i % nf) * n + rows_i // nf
    flat_cols = (cols_j % nf) * n + cols_j // nf
    slot = (off + b)[keep], cols_j
    pattern = sp.csc_matrix((np.arange(1, rows_i.size + 1, dtype=float), (flat_rows, flat_cols)), shape=(m, m))
    order = pattern.data.astype(np.int64) - 1  # CSC position -> entry of the band list
    indices, indptr = pattern.indices.copy(), pattern.indptr.copy()
    out = np.zeros((2 * b + 1, m))
    counts = {"rhs_evaluations": 0, "jacobians": 0}

    def jac(t: float, y: np.ndarray) -> sp.csc_matrix:
        state = np.ascontiguousarray(y, dtype=np.float64).reshape(nf, n)
        counts["rhs_evaluations"] += band(state, float(t), args, b, out, b, b)
        counts["jacobians"] += 1
        data = out[slot][order]
        return sp.csc_matrix((data, indices, indptr), shape=(m, m))

    return jac, counts
