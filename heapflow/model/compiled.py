"""The heap model's right-hand side, compiled: :func:`evolution_rate` beside the numpy one of :class:`HeapModel`.

:func:`evolution_rate` is the same arithmetic as :meth:`heapflow.model.HeapModel.evolution_rate`
(docs/model.md): face slopes, the flow law's fluxes, the energy and closure rates and the flux
divergence, each through the generic function of its role in :mod:`heapflow.model.processes`.
It takes the model's parameters as one :class:`ModelParams`, whose fields are the processes'
own parameter types, so numba compiles one specialisation per composition of processes and
caches each on disk (:mod:`heapflow.model.jit`); the compiled integrators of
:mod:`heapflow.numerics` call it the same way, and are specialised and cached with it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numba as nb
import numpy as np

from .jit import jit
from .processes import cell_source, closure_rate, edge_flux, energy_rate, flow_fluxes, inflow_energy, referred_g

__all__ = ["ModelParams", "evolution_rate", "make_evolution_rate"]


class ModelParams(NamedTuple):
    """A model's parameters for the compiled code: the grid and each process's own parameters.

    The types of ``energy``, ``closure``, ``inflow``, ``source`` and ``edge`` choose the
    processes (:mod:`heapflow.model.processes`).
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


def make_evolution_rate(params: ModelParams) -> Any:
    """A numba-compiled ``rhs(state, t)``: :func:`evolution_rate` with ``params`` bound (py-pde's numba backend).

    A closure, compiled in each process (a fraction of a second: :func:`evolution_rate`
    itself comes from the cache).
    """

    @nb.njit
    def rhs(state, t):  # pragma: no cover - compiled
        return evolution_rate(state, t, params)

    return rhs
