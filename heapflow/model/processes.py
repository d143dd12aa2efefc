r"""The transient heap model's processes, each small and testable on its own.

The model runs on a line ``0 <= xi <= L`` downhill from the source (``xi`` is
the distance from it; a centre pour computes one mirrored half).  ``N`` cells of
width ``dx = L / N`` carry the heap height ``h_c`` at their centres; the energy
``e`` and the critical slope variable ``g`` (a length, like the paper's gamma)
live on the cell faces ``xi_f = f dx``: array entry ``j`` holds face ``f = j + 1``,
and face 0 is the inflow, where ``e = e_in`` and ``g = 0``.  The surface slope
on face ``f`` is ``s_f = (h_{f-1} - h_f) / dx``, with ``s_0 = 0`` (level top).

Processes (docs/model.md derives them and their steady limit):

* :class:`EnergyRelaxation`, the paper's dissipation law relaxed at the grains' rate ``v / delta``:
  ``de/dt = (v/delta) [ -delta de/dxi + (r - 1) e + r delta s ]``;
* :class:`SlopeClosure`, the paper's closure for the critical slope:
  ``dg/dt = (v/delta) [ -delta dg/dxi + Gamma (u - e) ]``;
* with ``material.jump_law = "energy"`` their variants :class:`EnergyJumpRelaxation` and
  :class:`EnergyJumpClosure`, in which the jump length grows with the energy,
  ``delta(e) = delta_0 + beta max(e, 0)``, and the critical slope is ``g / delta(e)``;
* :class:`CriticalStateFlow`, the surface flux ``q = D F(s - g/delta) phi(h)``
  where ``F`` is a C1 ``max(0, .)`` and ``phi`` stops a bare floor from flowing;
  ``dh/dt = -dq/dxi``;
* a source: :class:`PointSource` (a flux ``W_side`` through face 0) or
  :class:`DistributedSource` (``W_side`` spread evenly over the funnel radius);
* an inflow: :class:`TrackingFunnel` (``e_in = Z0``) or :class:`FixedFunnel`
  (``e_in = Z0 - h(source, t)``: the funnel stays put while the heap rises);
* a far edge: :class:`Wall` (``q = 0``) or :class:`OpenEdge` (the surface meets
  the floor, ``h = 0``, and grains leave).

Each process has a readable numpy method and a numba kernel with the same
arithmetic; :mod:`heapflow.model` assembles them.  The advection-relaxation
terms are discretised upwind with their sources averaged over the face
interval (trapezoidal rule), so the steady state is the trapezoidal rule
applied to the paper's ODEs: second order in ``dx``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numba as nb
import numpy as np

__all__ = [
    "CriticalStateFlow",
    "DistributedSource",
    "EnergyJumpClosure",
    "EnergyJumpRelaxation",
    "EnergyRelaxation",
    "FixedFunnel",
    "OpenEdge",
    "PointSource",
    "SlopeClosure",
    "TrackingFunnel",
    "Wall",
    "smooth_ramp",
    "smooth_step",
]


# --------------------------------------------------------------------------
# smoothed switches shared by the numpy and numba paths
# --------------------------------------------------------------------------


@nb.njit(cache=True)
def _ramp(z: float, eps: float) -> float:
    if z <= 0.0:
        return 0.0
    if z >= eps:
        return z
    return z * z * (2.0 * eps - z) / (eps * eps)


@nb.njit(cache=True)
def _step(h: float, eps: float) -> float:
    if h <= 0.0:
        return 0.0
    if h >= eps:
        return 1.0
    y = h / eps
    return y * y * (3.0 - 2.0 * y)


def smooth_ramp(z: np.ndarray, eps: float) -> np.ndarray:
    """C1 ``max(0, z)``: 0 for z <= 0, exactly z for z >= eps, ``z^2 (2 eps - z) / eps^2`` between.

    Unlike softplus it is exact wherever the surface flows faster than the
    threshold ``eps``, so it shifts no slope there; ``eps = 0`` is the plain max.
    """
    z = np.asarray(z, dtype=float)
    if eps <= 0:
        return np.maximum(z, 0.0)
    mid = z * z * (2 * eps - z) / (eps * eps)
    return np.where(z <= 0, 0.0, np.where(z >= eps, z, mid))


def smooth_step(h: np.ndarray, eps: float) -> np.ndarray:
    """C1 step: 0 for h <= 0, 1 for h >= eps, ``3y^2 - 2y^3`` (y = h/eps) between."""
    h = np.asarray(h, dtype=float)
    y = np.clip(h / eps, 0.0, 1.0)
    return y * y * (3.0 - 2.0 * y)


# --------------------------------------------------------------------------
# energy and closure: upwind advection with trapezoidal sources
# --------------------------------------------------------------------------


@nb.njit(cache=True)
def _energy_kernel(e, s, e_in, dx, p, out):  # pragma: no cover - compiled
    r, delta, v = p[0], p[1], p[2]
    rate = v / delta
    prev = e_in
    for j in range(e.size):
        cur = e[j]
        out[j] = rate * (-delta * (cur - prev) / dx + 0.5 * ((r - 1.0) * (cur + prev) + r * delta * (s[j + 1] + s[j])))
        prev = cur


@nb.njit(cache=True)
def _closure_kernel(e, g, e_in, dx, p, out):  # pragma: no cover - compiled
    gam, u, delta, v = p[0], p[1], p[2], p[3]
    rate = v / delta
    e_prev = e_in
    g_prev = 0.0
    for j in range(g.size):
        out[j] = rate * (-delta * (g[j] - g_prev) / dx + 0.5 * gam * (2.0 * u - e[j] - e_prev))
        e_prev = e[j]
        g_prev = g[j]


@nb.njit(cache=True)
def _referred_identity(e, g, p):  # pragma: no cover - compiled
    return g


def _upstream(values: np.ndarray, inflow: float) -> np.ndarray:
    """Face values shifted one face upstream, with the inflow value at face 0."""
    return np.concatenate(([inflow], values[:-1]))


@dataclass(frozen=True)
class EnergyRelaxation:
    r"""Kinetic energy of the flowing grains relaxing to the paper's dissipation law.

    ``de/dt = (v/delta) [ -delta de/dxi + (r - 1) e + r delta s ]``, ``e = e_in`` at
    the source; steady: ``delta de/dxi = (r - 1) e + r gamma`` with ``gamma = delta s``.
    """

    restitution: float
    jump_length: float
    grain_speed: float
    name: ClassVar[str] = "energy_relaxation"
    kernel: ClassVar[Any] = _energy_kernel

    @property
    def params(self) -> np.ndarray:
        return np.array([self.restitution, self.jump_length, self.grain_speed])

    def rate(self, e: np.ndarray, s: np.ndarray, e_in: float, dx: float) -> np.ndarray:
        r, delta = self.restitution, self.jump_length
        prev = _upstream(e, e_in)
        advection = -delta * (e - prev) / dx
        dissipation = 0.5 * ((r - 1) * (e + prev) + r * delta * (s[1:] + s[:-1]))
        return (self.grain_speed / delta) * (advection + dissipation)

    def steady_march(self, s: np.ndarray, e_in: float, dx: float) -> np.ndarray:
        """Energy on faces 1..N solving the discrete steady equation for face slopes s on faces 0..N.

        Marched downstream from the source:
        ``a (e - e_prev) = ((r - 1)(e + e_prev) + r delta (s_{j+1} + s_j)) / 2``, ``a = delta / dx``.
        """
        r, delta = self.restitution, self.jump_length
        a = delta / dx
        out = np.empty(s.size - 1)
        prev = e_in
        for j in range(out.size):
            prev = ((a + 0.5 * (r - 1)) * prev + 0.5 * r * delta * (s[j + 1] + s[j])) / (a - 0.5 * (r - 1))
            out[j] = prev
        return out


@dataclass(frozen=True)
class SlopeClosure:
    r"""The paper's closure for the critical slope variable g (m).

    ``dg/dt = (v/delta) [ -delta dg/dxi + Gamma (u - e) ]``, ``g = 0`` at the source;
    steady: ``delta dg/dxi = Gamma (u - e)``.  ``g / delta`` is the slope at
    which the surface stops flowing.
    """

    gamma: float
    trap_energy: float
    jump_length: float
    grain_speed: float
    name: ClassVar[str] = "slope_closure"
    kernel: ClassVar[Any] = _closure_kernel
    referred_kernel: ClassVar[Any] = _referred_identity

    @property
    def params(self) -> np.ndarray:
        return np.array([self.gamma, self.trap_energy, self.jump_length, self.grain_speed])

    def rate(self, e: np.ndarray, g: np.ndarray, e_in: float, dx: float) -> np.ndarray:
        delta = self.jump_length
        e_prev = _upstream(e, e_in)
        g_prev = _upstream(g, 0.0)
        advection = -delta * (g - g_prev) / dx
        relaxation = 0.5 * self.gamma * (2 * self.trap_energy - e - e_prev)
        return (self.grain_speed / delta) * (advection + relaxation)

    def steady_march(self, e: np.ndarray, e_in: float, dx: float) -> np.ndarray:
        """g on faces 1..N in steady balance with the energies e on faces 1..N."""
        a = self.jump_length / dx
        e_prev = _upstream(e, e_in)
        return np.cumsum(self.gamma * (2 * self.trap_energy - e - e_prev) / (2 * a))

    def critical_slope(self, e: np.ndarray, g: np.ndarray) -> np.ndarray:
        """``g / delta`` on the faces."""
        return g / self.jump_length

    def referred(self, e: np.ndarray, g: np.ndarray) -> np.ndarray:
        """g as the flow sees it (it divides by delta): g itself."""
        return g


# --------------------------------------------------------------------------
# energy-dependent jumps: delta(e) = delta_0 + beta max(e, 0)
# --------------------------------------------------------------------------


@nb.njit(cache=True)
def _jump(e: float, delta0: float, beta: float) -> float:
    return delta0 + beta * max(e, 0.0)


@nb.njit(cache=True)
def _energy_jump_kernel(e, s, e_in, dx, p, out):  # pragma: no cover - compiled
    r, delta0, v, beta = p[0], p[1], p[2], p[3]
    prev = e_in
    src_prev = (r - 1.0) * prev / _jump(prev, delta0, beta) + r * s[0]
    for j in range(e.size):
        cur = e[j]
        src = (r - 1.0) * cur / _jump(cur, delta0, beta) + r * s[j + 1]
        out[j] = v * (-(cur - prev) / dx + 0.5 * (src + src_prev))
        prev = cur
        src_prev = src


@nb.njit(cache=True)
def _closure_jump_kernel(e, g, e_in, dx, p, out):  # pragma: no cover - compiled
    gam, u, delta0, v, beta = p[0], p[1], p[2], p[3], p[4]
    g_prev = 0.0
    src_prev = gam * (u - e_in) / _jump(e_in, delta0, beta)
    for j in range(g.size):
        src = gam * (u - e[j]) / _jump(e[j], delta0, beta)
        out[j] = v * (-(g[j] - g_prev) / dx + 0.5 * (src + src_prev))
        g_prev = g[j]
        src_prev = src


@nb.njit(cache=True)
def _referred_jump_kernel(e, g, p):  # pragma: no cover - compiled
    delta0, beta = p[2], p[4]
    out = np.empty_like(g)
    for j in range(g.size):
        out[j] = g[j] * delta0 / _jump(e[j], delta0, beta)
    return out


def jump_length(e: np.ndarray | float, delta0: float, beta: float) -> np.ndarray:
    """``delta(e) = delta_0 + beta max(e, 0)`` (m): the jump never shrinks below delta_0,
    even where the paper's linear model lets the energy undershoot below zero."""
    return delta0 + beta * np.maximum(np.asarray(e, dtype=float), 0.0)


@dataclass(frozen=True)
class EnergyJumpRelaxation:
    r"""The dissipation law with a jump length that grows with the energy.

    Over one jump ``delta(e)`` the grain loses ``(1 - r) e`` and gains ``r`` times the
    height drop ``delta(e) s``; carried at speed v:
    ``de/dt = v [ -de/dxi + (r - 1) e / delta(e) + r s ]``, ``e = e_in`` at the source.
    Steady: ``delta(e) de/dxi = (r - 1) e + r gamma`` with ``gamma = delta(e) s``.  With
    beta = 0 it is :class:`EnergyRelaxation` (``v/delta`` factored out).
    """

    restitution: float
    jump_length: float
    grain_speed: float
    jump_growth: float
    name: ClassVar[str] = "energy_relaxation_energy_jumps"
    kernel: ClassVar[Any] = _energy_jump_kernel

    @property
    def params(self) -> np.ndarray:
        return np.array([self.restitution, self.jump_length, self.grain_speed, self.jump_growth])

    def source(self, e: np.ndarray, s: np.ndarray) -> np.ndarray:
        r = self.restitution
        return (r - 1) * e / jump_length(e, self.jump_length, self.jump_growth) + r * s

    def rate(self, e: np.ndarray, s: np.ndarray, e_in: float, dx: float) -> np.ndarray:
        faces = np.concatenate(([e_in], e))
        src = self.source(faces, s)
        return self.grain_speed * (-(faces[1:] - faces[:-1]) / dx + 0.5 * (src[1:] + src[:-1]))

    def steady_march(self, s: np.ndarray, e_in: float, dx: float) -> np.ndarray:
        """Energy on faces 1..N solving the discrete steady equation (the trapezoidal rule)
        for face slopes s on faces 0..N: face by face a quadratic in e_f, where
        ``e_f - k e_f / (delta_0 + beta e_f) = C`` with ``k = dx (r - 1) / 2``."""
        r, d0, beta = self.restitution, self.jump_length, self.jump_growth
        k = 0.5 * dx * (r - 1)
        out = np.empty(s.size - 1)
        prev = e_in
        for j in range(out.size):
            c = prev + 0.5 * dx * ((r - 1) * prev / (d0 + beta * max(prev, 0.0)) + r * (s[j] + s[j + 1]))
            # e - k e / delta(e) increases with e and is 0 at e = 0: e_f has the sign of c
            if c < 0:
                prev = c * d0 / (d0 - k)
            else:  # beta e^2 + b e - c d0 = 0, the non-negative root in a form that never cancels
                b = d0 - k - beta * c
                root = math.sqrt(b * b + 4 * beta * c * d0)
                prev = 2 * c * d0 / (b + root) if b > 0 else (root - b) / (2 * beta)
            out[j] = prev
        return out


@dataclass(frozen=True)
class EnergyJumpClosure:
    r"""The closure per jump of length ``delta(e)``: ``delta(e) dg/dxi = Gamma (u - e)`` when steady.

    ``dg/dt = v [ -dg/dxi + Gamma (u - e) / delta(e) ]``, ``g = 0`` at the source; g is the
    height drop over one jump at the critical slope, so the critical slope is ``g / delta(e)``.
    The flow and the open edge see it through :attr:`referred_kernel`, which hands them
    ``g delta_0 / delta(e)`` in place of g (their ``g / delta_0`` is then ``g / delta(e)``).
    """

    gamma: float
    trap_energy: float
    jump_length: float
    grain_speed: float
    jump_growth: float
    name: ClassVar[str] = "slope_closure_energy_jumps"
    kernel: ClassVar[Any] = _closure_jump_kernel
    referred_kernel: ClassVar[Any] = _referred_jump_kernel

    @property
    def params(self) -> np.ndarray:
        return np.array([self.gamma, self.trap_energy, self.jump_length, self.grain_speed, self.jump_growth])

    def jump(self, e: np.ndarray | float) -> np.ndarray:
        return jump_length(e, self.jump_length, self.jump_growth)

    def rate(self, e: np.ndarray, g: np.ndarray, e_in: float, dx: float) -> np.ndarray:
        faces_e = np.concatenate(([e_in], e))
        faces_g = np.concatenate(([0.0], g))
        src = self.gamma * (self.trap_energy - faces_e) / self.jump(faces_e)
        return self.grain_speed * (-(faces_g[1:] - faces_g[:-1]) / dx + 0.5 * (src[1:] + src[:-1]))

    def steady_march(self, e: np.ndarray, e_in: float, dx: float) -> np.ndarray:
        """g on faces 1..N in steady balance with the energies e on faces 1..N."""
        faces = np.concatenate(([e_in], e))
        src = self.gamma * (self.trap_energy - faces) / self.jump(faces)
        return np.cumsum(0.5 * dx * (src[1:] + src[:-1]))

    def critical_slope(self, e: np.ndarray, g: np.ndarray) -> np.ndarray:
        """``g / delta(e)`` on the faces."""
        return g / self.jump(e)

    def referred(self, e: np.ndarray, g: np.ndarray) -> np.ndarray:
        """``g delta_0 / delta(e)``: what the flow, which divides by delta_0, must see."""
        return g * self.jump_length / self.jump(e)


# --------------------------------------------------------------------------
# the surface flow
# --------------------------------------------------------------------------


@nb.njit(cache=True)
def _flow_kernel(h, g, s, p, q):  # pragma: no cover - compiled
    mobility, delta, eps, floor = p[0], p[1], p[2], p[3]
    for f in range(1, h.size):
        q[f] = mobility * _ramp(s[f] - g[f - 1] / delta, eps) * _step(h[f - 1], floor)


@dataclass(frozen=True)
class CriticalStateFlow:
    r"""Surface flow where the slope exceeds the critical one (a critical-state model).

    ``q_f = D F(s_f - g_f / delta) phi(h_{f-1})`` on the interior faces, with ``F``
    the C1 ramp of :func:`smooth_ramp` (width ``smoothing``) and ``phi`` the C1
    step of :func:`smooth_step` over ``floor_layer`` (a bare floor does not flow,
    which keeps ``h >= 0``); ``dh_c/dt = -(q_{c+1} - q_c) / dx``.  The boundary
    fluxes ``q_0`` and ``q_N`` come from the source and the far edge.
    """

    mobility: float
    jump_length: float
    smoothing: float
    floor_layer: float
    name: ClassVar[str] = "critical_state_flow"
    kernel: ClassVar[Any] = _flow_kernel

    @property
    def params(self) -> np.ndarray:
        return np.array([self.mobility, self.jump_length, self.smoothing, self.floor_layer])

    def flux(self, s: np.ndarray, g: np.ndarray, h: np.ndarray) -> np.ndarray:
        """``D F(s_f - g_f/delta) phi(h_upstream)`` at face f for a face slope s_f, g_f and upstream height."""
        excess = smooth_ramp(s - g / self.jump_length, self.smoothing)
        return self.mobility * excess * smooth_step(h, self.floor_layer)

    def interior_fluxes(self, h: np.ndarray, g: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Fluxes on faces 1 .. N-1."""
        return self.flux(s[1:-1], g[:-1], h[:-1])


# --------------------------------------------------------------------------
# sources
# --------------------------------------------------------------------------


@nb.njit(cache=True)
def _no_cell_source(rate, p, weights):  # pragma: no cover - compiled
    return


@nb.njit(cache=True)
def _distributed_kernel(rate, p, weights):  # pragma: no cover - compiled
    for c in range(rate.size):
        rate[c] += p[0] * weights[c]


@dataclass(frozen=True)
class PointSource:
    """Grains enter through the source face: ``q_0 = W_side``, no term in the cells."""

    flux: float
    name: ClassVar[str] = "point_source"
    cell_kernel: ClassVar[Any] = _no_cell_source

    @property
    def face_flux(self) -> float:
        return self.flux

    @property
    def params(self) -> np.ndarray:
        return np.array([self.flux])

    def weights(self, n: int, dx: float) -> np.ndarray:
        return np.zeros(0)

    def cell_rate(self, n: int, dx: float) -> np.ndarray:
        return np.zeros(n)


@dataclass(frozen=True)
class DistributedSource:
    """Grains land evenly over the funnel, ``0 <= xi < radius``: ``dh/dt += W_side / radius`` there.

    Each cell gets the fraction of the funnel it overlaps, so the cells receive
    exactly ``W_side`` in all; ``q_0 = 0``.
    """

    flux: float
    radius: float
    name: ClassVar[str] = "distributed_source"
    cell_kernel: ClassVar[Any] = _distributed_kernel

    face_flux: ClassVar[float] = 0.0

    @property
    def params(self) -> np.ndarray:
        return np.array([self.flux])

    def weights(self, n: int, dx: float) -> np.ndarray:
        """Overlap of cell c with [0, radius], divided by radius * dx (sums to 1/dx)."""
        left = np.arange(n) * dx
        overlap = np.clip(np.minimum(left + dx, self.radius) - left, 0.0, dx)
        return overlap / (self.radius * dx)

    def cell_rate(self, n: int, dx: float) -> np.ndarray:
        return self.flux * self.weights(n, dx)


# --------------------------------------------------------------------------
# inflow energy
# --------------------------------------------------------------------------


@nb.njit(cache=True)
def _tracking_kernel(h, t, p):  # pragma: no cover - compiled
    return p[0]


@nb.njit(cache=True)
def _fixed_kernel(h, t, p):  # pragma: no cover - compiled
    return max(p[0] - h[0], 0.0)


@dataclass(frozen=True)
class TrackingFunnel:
    """The funnel follows the heap top: grains arrive with ``e_in = Z0`` at all times."""

    drop_height: float
    name: ClassVar[str] = "tracking_funnel"
    kernel: ClassVar[Any] = _tracking_kernel

    @property
    def params(self) -> np.ndarray:
        return np.array([self.drop_height])

    def inflow(self, h: np.ndarray, t: float) -> float:
        return self.drop_height


@dataclass(frozen=True)
class FixedFunnel:
    """The funnel stays at ``Z0`` above the initial floor: ``e_in = max(Z0 - h(source, t), 0)``.

    ``h(source)`` is taken from the first cell, exact to O(dx^2) because the
    surface is level at the source.
    """

    drop_height: float
    name: ClassVar[str] = "fixed_funnel"
    kernel: ClassVar[Any] = _fixed_kernel

    @property
    def params(self) -> np.ndarray:
        return np.array([self.drop_height])

    def inflow(self, h: np.ndarray, t: float) -> float:
        return max(self.drop_height - float(h[0]), 0.0)


# --------------------------------------------------------------------------
# far edge
# --------------------------------------------------------------------------


@nb.njit(cache=True)
def _wall_kernel(h, g, s, dx, p):  # pragma: no cover - compiled
    n = h.size
    if n >= 3:
        s[n] = 2.0 * s[n - 1] - s[n - 2]
    else:
        s[n] = s[n - 1]
    return 0.0


@nb.njit(cache=True)
def _open_kernel(h, g, s, dx, p):  # pragma: no cover - compiled
    n = h.size
    s[n] = 2.0 * h[n - 1] / dx
    return p[0] * _ramp(s[n] - g[n - 1] / p[1], p[2]) * _step(h[n - 1], p[3])


@dataclass(frozen=True)
class Wall:
    """A closed wall: no flux, ``q_N = 0``; the face slope there is extrapolated linearly
    (it only feeds the diagnostic energy and critical slope on the wall face)."""

    name: ClassVar[str] = "wall"
    kernel: ClassVar[Any] = _wall_kernel
    #: no grain leaves: the heap's volume grows exactly as the source feeds it
    conserves_mass: ClassVar[bool] = True

    @property
    def params(self) -> np.ndarray:
        return np.zeros(1)

    def edge(self, h: np.ndarray, g: np.ndarray, s_inner: np.ndarray, dx: float) -> tuple[float, float]:
        """(slope, flux) on the edge face, given the slopes on faces 0 .. N-1."""
        if h.size >= 3:
            return 2 * s_inner[-1] - s_inner[-2], 0.0
        return s_inner[-1], 0.0


@dataclass(frozen=True)
class OpenEdge:
    """An open edge: the surface meets the floor (``h = 0`` at the edge) and grains leave.

    Edge slope ``s_N = h_{N-1} / (dx / 2)``; flux ``q_N`` by the same flow law.
    """

    flow: CriticalStateFlow
    name: ClassVar[str] = "open_edge"
    kernel: ClassVar[Any] = _open_kernel
    conserves_mass: ClassVar[bool] = False

    @property
    def params(self) -> np.ndarray:
        return self.flow.params

    def edge(self, h: np.ndarray, g: np.ndarray, s_inner: np.ndarray, dx: float) -> tuple[float, float]:
        slope = 2 * float(h[-1]) / dx
        flux = float(self.flow.flux(np.array([slope]), np.array([g[-1]]), np.array([h[-1]]))[0])
        return slope, flux
