r"""The heap model's Jacobian ``d(rate)/d(state)``, by compiled coloured finite differences.

Every rate depends on cells at most three apart (:func:`jacobian_sparsity`),
so in the interleaved ordering ``(h_c, e_c, g_c)`` the Jacobian is banded with
``b = 11`` sub- and super-diagonals and ``2 b + 1 = 23`` groups of columns that
share no row: 23 right-hand-side calls build it (Curtis, Powell and Reid 1974).
The loop runs in numba, so a Jacobian of the default scene takes about a
millisecond instead of scipy's ``num_jac`` overhead of several.

Column ``j`` is perturbed by ``1e-3 sqrt(eps) max(|y_j|, max|field|)``: the field's
scale keeps the step meaningful where the value itself is zero (a bare floor; a field below
:data:`SCALE_FLOOR` of the largest field everywhere, the empty cell's heights or glass-beads'
energy on the bare floor, takes the largest field's scale), and
the step is far below the usual ``sqrt(eps)`` because a flowing cell's excess slope
lies inside the flow law's C1 ramp, where a larger step misjudged F' by several
per cent (at D = 1 m2/s that made BDF 20 times slower than with scipy's ``num_jac``;
the height rows are now written analytically, below, so the small step only costs the
energy and closure rows some accuracy, about 1e-5 of their entries).

The height rows are then overwritten analytically
(:func:`heapflow.model.compiled.height_jacobian`): there the flow law's ``F`` has its kink,
and a difference samples an arbitrary side of it where a face is critical; the analytic
rows take ``F``'s derivative, for the plain max its generalised derivative with the
active-set tolerance :data:`heapflow.model.processes.ACTIVE_SLOPE`.

Mass: the cell rates of the height are flux differences, so in a closed cell the
columns of the height rows sum to zero exactly.  Finite differences leave a
round-off residue there, which a Newton iteration would turn into a mass leak;
the residue (where it is below ``1e-3`` of the column's size: an outflow is kept)
is removed from the column's own height entry.

:func:`band` computes it, compiled (once for every composition of the model's processes,
like :func:`heapflow.model.compiled.evolution_rate`, which it calls, and cached);
:func:`make_jacobian` returns ``jac(t, y)`` in the layout py-pde's and scipy's
integrators use (the state ``(h, e, g)`` flattened field by field), as a scipy
CSC matrix with the fixed band pattern.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..model.compiled import evolution_rate, height_jacobian
from ..model.jit import jit

__all__ = ["HALF_BAND", "SCALE_FLOOR", "STEP", "band", "band_limits", "jacobian_sparsity", "make_jacobian"]

#: Half bandwidth in the interleaved ordering: three fields, rates reach cells at most three apart.
HALF_BAND = 3 * 3 + 2

#: Relative step of the differences: far below sqrt(eps), because where the surface flows
#: its excess slope z sits inside the flow law's C1 ramp (z ~ W / D can be 1/20 of the
#: ramp's width), where F' changes by 100 % over z; a step of sqrt(eps) max|h| moved z by
#: several % of itself there.  1e-3 sqrt(eps) moves it by ~1e-4 of itself, while the
#: rounding of the rates stays ~1e-5 of the entries (docs/stability.md).
STEP = 1e-3 * math.sqrt(np.finfo(np.float64).eps)

#: A field whose largest value is below this share of the largest field's is differenced at the largest
#: field's scale: a difference's rounding is ``eps`` of the rates, which the largest field sets, so a step of
#: ``STEP x`` the field's own scale ``s`` misjudges the entries by ``eps / STEP x largest / s``
#: (``1.5e-5 largest / s``): at most 1.5e-3 above this floor.
SCALE_FLOOR = 0.01


@jit
def band(state, t, params, b, out, kl, ku):  # pragma: no cover - compiled
    """``out[b + i - j, j] = d rate_i / d y_j`` on the band ``-ku <= i - j <= kl`` (``kl, ku <= b``).

    ``kl + ku + 1`` coloured forward differences of :func:`heapflow.model.compiled.evolution_rate`
    in the interleaved ordering ``y[nf c + k] = state[k, c]``; returns the right-hand-side
    calls spent.
    """
    nf, n = state.shape
    m = nf * n
    work = state.copy()
    f0 = evolution_rate(work, t, params)
    scale = np.empty(nf)
    for k in range(nf):
        big = 0.0
        for c in range(n):
            big = max(big, abs(state[k, c]))
        scale[k] = big
    # a field below SCALE_FLOOR of the largest field's scale takes that scale (all three are lengths, m): the
    # step must stand above the rates' rounding, which the largest field sets.  With its own scale, the empty
    # cell's heights at t = 0 (0) underflowed the step to 1e-30 STEP, and the energy rows' dependence on the
    # heights came out 0 instead of v r / dx; glass-beads' energy at t = 0 (2e-18 m on the bare floor) made
    # it 3e-29 m, and the energy and closure rows' dependence on the energy came out 0 instead of -450 and
    # -10 per second, in rows that Newton keeps for the whole run where they are affine (constant_rows)
    largest = 0.0
    for k in range(nf):
        largest = max(largest, scale[k])
    for k in range(nf):
        if scale[k] < SCALE_FLOOR * largest:
            scale[k] = largest
    colours = min(kl + ku + 1, m)  # columns this far apart share no row
    steps = np.empty(m)
    for col in range(colours):
        for j in range(col, m, colours):
            k, c = j % nf, j // nf
            work[k, c] = state[k, c] + STEP * max(abs(state[k, c]), scale[k], 1e-30)
            steps[j] = work[k, c] - state[k, c]  # the step as represented
        f1 = evolution_rate(work, t, params)
        for j in range(col, m, colours):
            k, c = j % nf, j // nf
            work[k, c] = state[k, c]
            for i in range(max(0, j - ku), min(m - 1, j + kl) + 1):
                out[b + i - j, j] = (f1[i % nf, i // nf] - f0[i % nf, i // nf]) / steps[j]
    # the height rows analytically, with the flow law's generalised derivative (differences sample
    # an arbitrary side of its kink where the surface is critical)
    height_jacobian(state, params, b, out, kl, ku)
    # closed cell: the height rows of a column sum to zero; remove the round-off residue
    # (an outflow's sum is not round-off and is kept)
    for j in range(m):
        total = 0.0
        size = 0.0
        for i in range(max(0, j - ku), min(m - 1, j + kl) + 1):
            if i % nf == 0:
                total += out[b + i - j, j]
                size += abs(out[b + i - j, j])
        if abs(total) <= 1e-3 * size:
            own = nf * (j // nf)
            out[b + own - j, j] -= total
    return colours + 1


def jacobian_sparsity(model: Any) -> sp.csr_matrix:
    """Structural nonzeros of d(rate)/d(state): every block couples cells at most three apart.

    (Face slopes reach one cell each way, the energy and closure one face
    upstream, and the wall's linear extrapolation two cells back.)
    """
    n = model.domain.n
    offsets = [k for k in range(-3, 4) if abs(k) < n]
    block = sp.diags([np.ones(n - abs(k)) for k in offsets], offsets)
    return sp.bmat([[block] * 3] * 3).tocsr()


def make_jacobian(model: Any) -> tuple[Any, dict[str, int]]:
    """``(jac, counts)``: ``jac(t, y)`` the Jacobian at the flat state ``y`` as a CSC matrix.

    ``counts["rhs_evaluations"]`` adds up the right-hand-side calls spent on it.
    """
    params = model.compiled_params()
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
        counts["rhs_evaluations"] += band(state, float(t), params, b, out, b, b)
        counts["jacobians"] += 1
        data = out[slot][order]
        return sp.csc_matrix((data, indices, indptr), shape=(m, m))

    return jac, counts


def band_limits(model: Any, probes: int = 4, seed: int = 0) -> tuple[int, int]:
    """``(kl, ku)``: the sub- and super-diagonals of the model's Jacobian in the interleaved ordering.

    The coloured differences cover ``|i - j| <= 11`` (:data:`HALF_BAND`); the
    rates of the default compositions reach ``-3 <= i - j <= 7``, and a narrower band makes the
    LU with partial pivoting (fill-in ``kl + ku``) about three times cheaper.  Found by
    differencing at random states where every face flows over a deep layer, so that every
    dependence of the kernels is active, and never narrower than one cell each way
    (tests/test_implicit.py checks it against the full band along runs of every variant).
    """
    params = model.compiled_params()
    base = model.initial_state()
    nf, n = base.shape
    b = min(HALF_BAND, nf * n - 1)
    rng = np.random.default_rng(seed)
    # a face's flux couples the heights on both sides: the band is at least one cell each way
    lower, upper = nf, nf
    offsets = np.arange(-b, b + 1)
    for _ in range(probes):
        # slope 1/2 over a deep layer with a critical slope near zero (g ~ 1e-9): every face
        # flows, inside the flow law's linear part, and every dependence of the kernels is active
        state = base.copy()
        relief = 0.5 * model.domain.dx * n
        state[0] = relief * (1.0 - np.linspace(0.0, 1.0, n)) * (1.0 + 0.1 * rng.random(n)) + 0.1 * relief
        state[1] = (np.abs(base[1]) + 1e-3) * (0.5 + rng.random(n))
        state[2] = 1e-9 * (0.5 + rng.random(n))
        jac = np.zeros((2 * b + 1, nf * n))
        band(state, 0.0, params, b, jac, b, b)
        used = offsets[(jac != 0.0).any(axis=1)]
        if used.size:
            lower, upper = max(lower, int(used.max())), max(upper, int(-used.min()))
    return min(lower, b), min(upper, b)
