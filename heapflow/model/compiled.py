"""The heap model's right-hand side, compiled: :func:`evolution_rate` beside the numpy one of :class:`HeapModel`.

:func:`evolution_rate` is the same arithmetic as :meth:`heapflow.model.HeapModel.evolution_rate`
(docs/model.md): face slopes, the flow law's fluxes, the energy and closure rates and the flux
divergence, each through the generic function of its role in :mod:`heapflow.model.processes`.
It takes the model's parameters as one :class:`ModelParams`, whose fields are the parameter
types of the processes' roles (each with the process's kind in it), the same types for every
composition of processes: numba compiles it once and caches it on disk
(:mod:`heapflow.model.jit`); the compiled integrators of :mod:`heapflow.numerics` call it the
same way, and are compiled and cached with it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numba as nb
import numpy as np

from .jit import jit
from .processes import (
    DISTRIBUTED_SOURCE,
    cell_source,
    closure_rate,
    closure_rate_at,
    edge_flux,
    edge_flux_slopes,
    edge_slope_and_flux_at,
    energy_rate,
    energy_rate_at,
    flow_flux_at,
    flow_flux_slopes,
    flow_fluxes,
    inflow_energy,
    referred_g,
    referred_g_at,
    referred_g_slopes,
)

__all__ = ["ModelParams", "cell_rate", "evolution_rate", "height_jacobian", "make_evolution_rate"]


class ModelParams(NamedTuple):
    """A model's parameters for the compiled code: the grid and each process's own parameters.

    The ``kind`` in ``energy``, ``closure``, ``inflow``, ``source`` and ``edge`` chooses the
    processes (:mod:`heapflow.model.processes`), at run time: every composition has the same type.
    """

    dx: float
    energy: Any
    closure: Any
    flow: Any
    inflow: Any
    source: Any
    weights: np.ndarray  # a distributed source's share of each cell (empty for a point source)
    edge: Any
    q0: float  # the flux through the source face


@jit
def evolution_rate(state, t, params):  # pragma: no cover - compiled
    """``d(h, e, g)/dt`` at ``state = (h, e, g)`` (each of N values) and time ``t``."""
    h = state[0]
    e = state[1]
    g = state[2]
    n = h.size
    dx = params.dx
    out = np.empty_like(state)
    s = np.empty(n + 1)
    q = np.empty(n + 1)
    s[0] = 0.0
    for f in range(1, n):
        s[f] = (h[f - 1] - h[f]) / dx
    q[0] = params.q0
    g_flow = referred_g(params.closure, e, g)  # g as the flow sees it: g itself, or g delta_0 / delta(e)
    q[n] = edge_flux(params.edge, h, g_flow, s, dx)  # also sets s[n]
    e_in = inflow_energy(params.inflow, h, t)
    energy_rate(params.energy, e, s, e_in, dx, out[1])
    closure_rate(params.closure, e, g, e_in, dx, out[2])
    flow_fluxes(params.flow, h, g_flow, s, q)
    dh = out[0]
    for c in range(n):
        dh[c] = (q[c] - q[c + 1]) / dx
    cell_source(params.source, dh, params.weights)
    return out


@jit
def cell_rate(h, e, g, t, params, c):  # pragma: no cover - compiled
    """``(dh_c/dt, de_c/dt, dg_c/dt)``: cell ``c``'s entries of :func:`evolution_rate`, from its stencil alone.

    The same arithmetic, bit for bit (the roles at one face, :mod:`heapflow.model.processes`): the
    height rate from the fluxes through faces ``c`` and ``c + 1`` (``q_0`` the source's, ``q_N`` the
    edge's), the energy and closure rates on face ``c + 1`` from faces ``c`` and ``c + 1``.  It reads
    cells ``c - 1 .. c + 1`` (at the wall ``c - 2`` too, for the extrapolated edge slope) and ``h_0`` for a
    fixed funnel's inflow energy; ``h``, ``e``, ``g`` may be strided views (an interleaved state).
    """
    n = h.size
    dx = params.dx
    s_lo = 0.0 if c == 0 else (h[c - 1] - h[c]) / dx
    g_here = referred_g_at(params.closure, e, g, c)
    if c + 1 < n:
        s_hi = (h[c] - h[c + 1]) / dx
        q_hi = flow_flux_at(params.flow, h[c], g_here, s_hi)
    else:
        s_before = (h[c - 2] - h[c - 1]) / dx if c >= 2 else 0.0
        s_hi, q_hi = edge_slope_and_flux_at(params.edge, h, g_here, s_lo, s_before, dx)
    if c == 0:
        q_lo = params.q0
    else:
        q_lo = flow_flux_at(params.flow, h[c - 1], referred_g_at(params.closure, e, g, c - 1), s_lo)
    e_in = inflow_energy(params.inflow, h, t)
    dh = (q_lo - q_hi) / dx
    if params.source.kind == DISTRIBUTED_SOURCE:
        dh += params.source.flux * params.weights[c]
    de = energy_rate_at(params.energy, e, s_lo, s_hi, e_in, dx, c)
    dg = closure_rate_at(params.closure, e, g, e_in, dx, c)
    return dh, de, dg


@jit
def height_jacobian(state, params, b, out, kl, ku):  # pragma: no cover - compiled
    r"""``out[b + i - j, j] <- d(dh_c/dt)/dy_j`` on the height rows ``i = 3 c`` (interleaved ordering), analytically.

    ``dh_c/dt = (q_c - q_{c+1})/dx`` with ``q_f = D F(s_f - g_f^*/delta) phi(h_{f-1})`` (``g^*`` g as the
    flow sees it, :func:`heapflow.model.processes.referred_g`) and the edge's ``q_N``: each face's flux
    depends on the two heights beside it and on ``g^*`` of its face (so on g and e there), and
    ``F'`` is the flow law's derivative, for the plain max its generalised derivative with the
    active-set tolerance :data:`heapflow.model.processes.ACTIVE_SLOPE`.  Finite differences sample
    an arbitrary element of the generalised derivative near ``F``'s kink (a step moves a critical
    face's excess slope by 1e-9, across the kink or not), which stalls Newton where the surface is
    critical; the other rows keep their differences.  Entries of the height rows outside
    ``-ku <= i - j <= kl`` are left out (there are none: :func:`heapflow.numerics.jacobian.band_limits`).
    """
    h = state[0]
    e = state[1]
    g = state[2]
    nf, n = state.shape
    m = nf * n
    dx = params.dx
    s = np.empty(n + 1)
    s[0] = 0.0
    for f in range(1, n):
        s[f] = (h[f - 1] - h[f]) / dx
    g_flow = referred_g(params.closure, e, g)
    by_g = np.empty(n)
    by_e = np.empty(n)
    referred_g_slopes(params.closure, e, g, by_g, by_e)
    up = np.zeros(n + 1)
    down = np.zeros(n + 1)
    face_g = np.zeros(n + 1)
    flow_flux_slopes(params.flow, h, g_flow, s, dx, up, down, face_g)
    up[n], face_g[n] = edge_flux_slopes(params.edge, h, g_flow, s, dx)
    for c in range(n):
        i = nf * c
        for j in range(max(0, i - ku), min(m - 1, i + kl) + 1):
            out[b + i - j, j] = 0.0
    for f in range(1, n + 1):
        # face f's flux leaves cell f - 1 and (an interior face) enters cell f
        cols = (nf * (f - 1), nf * f, nf * (f - 1) + 2, nf * (f - 1) + 1)
        values = (up[f], down[f], face_g[f] * by_g[f - 1], face_g[f] * by_e[f - 1])
        for k in range(4):
            j = cols[k]
            if k == 1 and f == n:
                continue  # the edge face has no downstream cell
            v = values[k] / dx
            i = nf * (f - 1)
            if -ku <= i - j <= kl:
                out[b + i - j, j] -= v
            if f < n:
                i = nf * f
                if -ku <= i - j <= kl:
                    out[b + i - j, j] += v


def make_evolution_rate(params: ModelParams) -> Any:
    """A numba-compiled ``rhs(state, t)``: :func:`evolution_rate` with ``params`` bound (py-pde's numba backend).

    A closure, compiled in each process (a fraction of a second: :func:`evolution_rate`
    itself comes from the cache, compiled for C-contiguous states and float times, which the
    closure hands it whatever py-pde's layout).
    """

    @nb.njit
    def rhs(state, t):  # pragma: no cover - compiled
        return evolution_rate(np.ascontiguousarray(state), float(t), params)

    return rhs
