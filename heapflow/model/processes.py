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
* with a funnel (``source.radius > 0``) :class:`LandingZoneRelaxation` in place of either: grains
  landing at ``xi < R`` bring their energy ``e_in`` where they land, an extra relaxation toward
  ``e_in`` at the rate ``v w / Q = v / xi`` (``w`` the landing rate, ``Q`` the supply flux);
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
arithmetic.  Its parameters (:attr:`params`) are the NamedTuple of its role
(:class:`EnergyParams`, :class:`ClosureParams`, :class:`CriticalStateFlowParams`,
:class:`InflowParams`, :class:`SourceParams`, :class:`EdgeParams`), the same type
for every process of the role, with the process's ``kind`` (e.g. :data:`LANDING_ZONE`)
in it.  The compiled code calls a process through the generic function of its
role (:func:`energy_rate`, :func:`closure_rate`, :func:`referred_g`,
:func:`flow_fluxes`, :func:`inflow_energy`, :func:`edge_flux`, :func:`cell_source`),
which picks the kernel by that kind at run time (a branch a right-hand side, against
the cells' loops): every composition of processes is the same signature of parameter
types, so the functions that call these, ordinary cached functions
(:mod:`heapflow.model.jit`), are compiled once for all of them.
:mod:`heapflow.model` assembles them.  The advection-relaxation
terms are discretised upwind with their sources averaged over the face
interval (trapezoidal rule), so the steady state is the trapezoidal rule
applied to the paper's ODEs: second order in ``dx``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, NamedTuple

import numpy as np

from .jit import jit

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = [
    "ACTIVE_SLOPE",
    "DISTRIBUTED_SOURCE",
    "ENERGY_JUMPS",
    "ENERGY_RELAXATION",
    "FIXED_FUNNEL",
    "JUMP_CLOSURE",
    "LANDING_ZONE",
    "OPEN_EDGE",
    "POINT_SOURCE",
    "SLOPE_CLOSURE",
    "TRACKING_FUNNEL",
    "WALL",
    "ClosureParams",
    "CriticalStateFlow",
    "CriticalStateFlowParams",
    "DistributedSource",
    "EdgeParams",
    "EnergyJumpClosure",
    "EnergyJumpRelaxation",
    "EnergyParams",
    "EnergyRelaxation",
    "FixedFunnel",
    "InflowParams",
    "LandingZoneRelaxation",
    "OpenEdge",
    "PointSource",
    "SlopeClosure",
    "SourceParams",
    "TrackingFunnel",
    "Wall",
    "cell_source",
    "closure_rate",
    "closure_rate_at",
    "edge_flux",
    "edge_flux_slopes",
    "edge_slope_and_flux_at",
    "energy_rate",
    "energy_rate_at",
    "flow_flux_at",
    "flow_flux_slopes",
    "flow_fluxes",
    "footprint_share",
    "inflow_energy",
    "referred_g",
    "referred_g_at",
    "referred_g_slopes",
    "smooth_ramp",
    "smooth_step",
    "solve_jump_balance",
]


# --------------------------------------------------------------------------
# the parameters of the compiled kernels: one NamedTuple type per role, the
# same for every process of that role, with the process's ``kind`` in it, by
# which the generic functions at the end of this module dispatch at run time
# (so every composition of processes is one signature, compiled once)
# --------------------------------------------------------------------------

#: ``EnergyParams.kind``: :class:`EnergyRelaxation`, :class:`EnergyJumpRelaxation`, :class:`LandingZoneRelaxation`
ENERGY_RELAXATION, ENERGY_JUMPS, LANDING_ZONE = 0, 1, 2
#: ``ClosureParams.kind``: :class:`SlopeClosure`, :class:`EnergyJumpClosure`
SLOPE_CLOSURE, JUMP_CLOSURE = 0, 1
#: ``InflowParams.kind``: :class:`TrackingFunnel`, :class:`FixedFunnel`
TRACKING_FUNNEL, FIXED_FUNNEL = 0, 1
#: ``SourceParams.kind``: :class:`PointSource`, :class:`DistributedSource`
POINT_SOURCE, DISTRIBUTED_SOURCE = 0, 1
#: ``EdgeParams.kind``: :class:`Wall`, :class:`OpenEdge`
WALL, OPEN_EDGE = 0, 1


class EnergyParams(NamedTuple):
    """An energy law's parameters (a field the law does not use is 0)."""

    kind: int  # ENERGY_RELAXATION, ENERGY_JUMPS or LANDING_ZONE
    restitution: float
    jump_length: float  # delta_0
    grain_speed: float
    jump_growth: float  # beta (0 for the constant jump law)
    radius: float  # the funnel's footprint, 0 <= xi < radius (the landing zone's)


class ClosureParams(NamedTuple):
    """A closure's parameters (a field the closure does not use is 0)."""

    kind: int  # SLOPE_CLOSURE or JUMP_CLOSURE
    gamma: float
    trap_energy: float
    jump_length: float  # delta_0
    grain_speed: float
    jump_growth: float  # beta (0 for the constant jump law)


class CriticalStateFlowParams(NamedTuple):
    mobility: float
    jump_length: float
    smoothing: float
    floor_layer: float


class EdgeParams(NamedTuple):
    """A far edge's parameters: the flow law's, for the outflow over an open edge (0 for a wall)."""

    kind: int  # WALL or OPEN_EDGE
    mobility: float
    jump_length: float
    smoothing: float
    floor_layer: float


class SourceParams(NamedTuple):
    kind: int  # POINT_SOURCE or DISTRIBUTED_SOURCE
    flux: float


class InflowParams(NamedTuple):
    kind: int  # TRACKING_FUNNEL or FIXED_FUNNEL
    drop_height: float


# --------------------------------------------------------------------------
# smoothed switches shared by the numpy and numba paths
# --------------------------------------------------------------------------


@jit
def _ramp(z: float, eps: float) -> float:
    if z <= 0.0:
        return 0.0
    if z >= eps:
        return z
    return z * z * (2.0 * eps - z) / (eps * eps)


@jit
def _step(h: float, eps: float) -> float:
    if h <= 0.0:
        return 0.0
    if h >= eps:
        return 1.0
    y = h / eps
    return y * y * (3.0 - 2.0 * y)


#: The flow law's active-set tolerance (in slope): in the Jacobian a face whose excess slope is
#: at least ``-ACTIVE_SLOPE`` counts as flowing.  Rounding must not decide the active set: on a
#: critical heap the excess slope of a flowing face is ``~1e-16`` either side of 0, and a face taken as
#: frozen there gives Newton a matrix without its flux (the surface's stiffness ``D c / dx^2``),
#: which it then finds one face per iteration (helper H4, ``ssn_trace.py``: 200 iterations at
#: nx = 800 with 0, 1 to 2 with this).
ACTIVE_SLOPE = 1e-9


@jit
def _ramp_slope(z: float, eps: float) -> float:
    """``dF/dz`` of :func:`_ramp`; for the plain max (``eps = 0``) its generalised derivative, 1 on
    ``z >= -ACTIVE_SLOPE`` (a critical face counts as flowing) and 0 below."""
    if eps <= 0.0:
        return 1.0 if z >= -ACTIVE_SLOPE else 0.0
    if z <= 0.0:
        return 0.0
    if z >= eps:
        return 1.0
    return z * (4.0 * eps - 3.0 * z) / (eps * eps)


@jit
def _step_slope(h: float, eps: float) -> float:
    """``dphi/dh`` of :func:`_step`: ``6 y (1 - y) / eps`` on ``0 < h < eps``, else 0."""
    if h <= 0.0 or h >= eps:
        return 0.0
    y = h / eps
    return 6.0 * y * (1.0 - y) / eps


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


@jit
def _energy_kernel(p, e, s, e_in, dx, out):  # pragma: no cover - compiled
    r, delta, v = p.restitution, p.jump_length, p.grain_speed
    rate = v / delta
    prev = e_in
    for j in range(e.size):
        cur = e[j]
        out[j] = rate * (-delta * (cur - prev) / dx + 0.5 * ((r - 1.0) * (cur + prev) + r * delta * (s[j + 1] + s[j])))
        prev = cur


@jit
def _closure_kernel(p, e, g, e_in, dx, out):  # pragma: no cover - compiled
    gam, u, delta, v = p.gamma, p.trap_energy, p.jump_length, p.grain_speed
    rate = v / delta
    e_prev = e_in
    g_prev = 0.0
    for j in range(g.size):
        out[j] = rate * (-delta * (g[j] - g_prev) / dx + 0.5 * gam * (2.0 * u - e[j] - e_prev))
        e_prev = e[j]
        g_prev = g[j]


@jit
def _referred_identity(p, e, g):  # pragma: no cover - compiled
    return g


@jit
def _referred_identity_slopes(p, e, g, by_g, by_e):  # pragma: no cover - compiled
    for j in range(g.size):
        by_g[j] = 1.0
        by_e[j] = 0.0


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
    #: its rate is affine in the state (h through the face slopes, e, g): its Jacobian rows are the same at
    #: every state (:attr:`heapflow.model.HeapModel.affine_energy_and_closure`)
    affine_in_state: ClassVar[bool] = True

    @property
    def params(self) -> EnergyParams:
        return EnergyParams(
            ENERGY_RELAXATION, float(self.restitution), float(self.jump_length), float(self.grain_speed), 0.0, 0.0
        )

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
    #: its rate is affine in the state (h through the face slopes, e, g): its Jacobian rows are the same at
    #: every state (:attr:`heapflow.model.HeapModel.affine_energy_and_closure`)
    affine_in_state: ClassVar[bool] = True

    @property
    def params(self) -> ClosureParams:
        return ClosureParams(
            SLOPE_CLOSURE,
            float(self.gamma),
            float(self.trap_energy),
            float(self.jump_length),
            float(self.grain_speed),
            0.0,
        )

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


def jump_length_at(e: float, delta0: float, beta: float) -> float:
    """``delta(e) = delta_0 + beta max(e, 0)`` (m) of one energy: the energy law's jump length, written
    once (compiled as the kernels' ``_jump``; :func:`jump_length` is its twin on arrays)."""
    return delta0 + beta * max(e, 0.0)


_jump = jit(jump_length_at)


@jit
def _energy_jump_kernel(p, e, s, e_in, dx, out):  # pragma: no cover - compiled
    r, delta0, v, beta = p.restitution, p.jump_length, p.grain_speed, p.jump_growth
    prev = e_in
    src_prev = (r - 1.0) * prev / _jump(prev, delta0, beta) + r * s[0]
    for j in range(e.size):
        cur = e[j]
        src = (r - 1.0) * cur / _jump(cur, delta0, beta) + r * s[j + 1]
        out[j] = v * (-(cur - prev) / dx + 0.5 * (src + src_prev))
        prev = cur
        src_prev = src


@jit
def _closure_jump_kernel(p, e, g, e_in, dx, out):  # pragma: no cover - compiled
    gam, u, delta0, v, beta = p.gamma, p.trap_energy, p.jump_length, p.grain_speed, p.jump_growth
    g_prev = 0.0
    src_prev = gam * (u - e_in) / _jump(e_in, delta0, beta)
    for j in range(g.size):
        src = gam * (u - e[j]) / _jump(e[j], delta0, beta)
        out[j] = v * (-(g[j] - g_prev) / dx + 0.5 * (src + src_prev))
        g_prev = g[j]
        src_prev = src


@jit
def _referred_jump_at(p, e, g, j):  # pragma: no cover - compiled
    return g[j] * p.jump_length / _jump(e[j], p.jump_length, p.jump_growth)


@jit
def _referred_jump_kernel(p, e, g):  # pragma: no cover - compiled
    out = np.empty_like(g)
    for j in range(g.size):
        out[j] = _referred_jump_at(p, e, g, j)
    return out


@jit
def _referred_jump_slopes(p, e, g, by_g, by_e):  # pragma: no cover - compiled
    delta0, beta = p.jump_length, p.jump_growth
    for j in range(g.size):
        d = _jump(e[j], delta0, beta)
        by_g[j] = delta0 / d
        by_e[j] = -g[j] * delta0 * beta / (d * d) if e[j] > 0.0 else 0.0


def jump_length(e: ArrayLike, delta0: float, beta: float) -> np.ndarray:
    """:func:`jump_length_at` on an array of energies (m): the jump never shrinks below delta_0,
    even where the paper's linear model lets the energy undershoot below zero."""
    return delta0 + beta * np.maximum(np.asarray(e, dtype=float), 0.0)


class _JumpLengthOfEnergy:
    """The processes whose jump length ``delta(e) = delta_0 + beta max(e, 0)`` grows with the energy."""

    jump_growth: float

    @property
    def affine_in_state(self) -> bool:
        """Whether its rate is affine in the state: only with a constant jump length (``jump_growth = 0``);
        ``delta(e)`` makes it nonlinear in e."""
        return self.jump_growth == 0.0


@dataclass(frozen=True)
class EnergyJumpRelaxation(_JumpLengthOfEnergy):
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

    @property
    def params(self) -> EnergyParams:
        return EnergyParams(
            ENERGY_JUMPS,
            float(self.restitution),
            float(self.jump_length),
            float(self.grain_speed),
            float(self.jump_growth),
            0.0,
        )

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
            c = prev + 0.5 * dx * ((r - 1) * prev / jump_length_at(prev, d0, beta) + r * (s[j] + s[j + 1]))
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
class EnergyJumpClosure(_JumpLengthOfEnergy):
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

    @property
    def params(self) -> ClosureParams:
        return ClosureParams(
            JUMP_CLOSURE,
            float(self.gamma),
            float(self.trap_energy),
            float(self.jump_length),
            float(self.grain_speed),
            float(self.jump_growth),
        )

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
# the landing zone: grains landing over the funnel's footprint bring their energy
# --------------------------------------------------------------------------


def footprint_share(j: int, dx: float, radius: float) -> float:
    """The fraction of the face interval ``[j dx, (j + 1) dx]`` that lies in the footprint ``[0, radius)``."""
    return min(max(min((j + 1) * dx, radius) - j * dx, 0.0), dx) / dx


_share = jit(footprint_share)


def solve_jump_balance(c: float, k: float, d0: float, beta: float) -> float:
    """The e solving ``e - k e / (d0 + beta max(e, 0)) = c`` for ``k <= 0`` (one face of a steady march).

    The left side increases with e and is 0 at e = 0, so e has the sign of c; for c >= 0 it is
    the non-negative root of ``beta e^2 + (d0 - k - beta c) e - c d0 = 0``, in a form that never
    cancels; with beta = 0, ``c d0 / (d0 - k)``.
    """
    if c < 0 or beta == 0.0:
        return c * d0 / (d0 - k)
    b = d0 - k - beta * c
    root = math.sqrt(b * b + 4 * beta * c * d0)
    return 2 * c * d0 / (b + root) if b > 0 else (root - b) / (2 * beta)


@jit
def _landing_kernel(p, e, s, e_in, dx, out):  # pragma: no cover - compiled
    r, delta0, v, beta, radius = p.restitution, p.jump_length, p.grain_speed, p.jump_growth, p.radius
    prev = e_in
    src_prev = (r - 1.0) * prev / _jump(prev, delta0, beta) + r * s[0]
    mix_prev = -0.5 * src_prev  # the limit of (e_in - e) / xi at the source, for the regular solution
    for j in range(e.size):
        cur = e[j]
        src = (r - 1.0) * cur / _jump(cur, delta0, beta) + r * s[j + 1]
        mix = (e_in - cur) / ((j + 1) * dx)
        out[j] = v * (-(cur - prev) / dx + 0.5 * (src + src_prev) + 0.5 * _share(j, dx, radius) * (mix + mix_prev))
        prev = cur
        src_prev = src
        mix_prev = mix


@dataclass(frozen=True)
class LandingZoneRelaxation(_JumpLengthOfEnergy):
    r"""The dissipation law with grains landing over the funnel's footprint ``0 <= xi < R``.

    The energy e is the flux-weighted energy of the flowing grains.  Grains land at the rate
    ``w = W_side / R`` per unit length with the energy ``e_in``, so the supply flux is
    ``Q = W_side min(xi / R, 1)`` and (docs/model.md, "The landing zone")

    ``de/dt = v [ -de/dxi + (w / Q) (e_in - e) + (r - 1) e / delta(e) + r s ]``,

    ``w / Q = 1 / xi`` in the footprint and 0 beyond; steady: ``Q de/dxi = w (e_in - e) +
    Q [(r - 1) e + r gamma] / delta(e)``.  ``delta(e) = delta_0 + beta max(e, 0)`` (beta = 0: the
    constant jump law).  Discretised as the other energy laws, upwind with the sources averaged
    over the face interval; the mixing term is weighted by the interval's share of the footprint,
    and at the source it is its limit for a regular e, ``-(source at xi = 0) / 2``.
    """

    restitution: float
    jump_length: float
    grain_speed: float
    jump_growth: float
    radius: float
    name: ClassVar[str] = "energy_relaxation_landing_zone"

    @property
    def params(self) -> EnergyParams:
        return EnergyParams(
            LANDING_ZONE,
            float(self.restitution),
            float(self.jump_length),
            float(self.grain_speed),
            float(self.jump_growth),
            float(self.radius),
        )

    def source(self, e: np.ndarray, s: np.ndarray) -> np.ndarray:
        r = self.restitution
        return (r - 1) * e / jump_length(e, self.jump_length, self.jump_growth) + r * s

    def shares(self, n: int, dx: float) -> np.ndarray:
        """Each face interval's share of the footprint (:func:`footprint_share`, on all intervals at once)."""
        j = np.arange(n, dtype=float)
        return np.clip(np.minimum((j + 1) * dx, self.radius) - j * dx, 0.0, dx) / dx

    def mixing(self, faces: np.ndarray, src0: float, e_in: float, dx: float) -> np.ndarray:
        """``(e_in - e) / xi`` on faces 0..N, its limit ``-src0 / 2`` on face 0."""
        xi = np.arange(faces.size) * dx
        mix = np.empty(faces.size)
        mix[0] = -0.5 * src0
        mix[1:] = (e_in - faces[1:]) / xi[1:]
        return mix

    def rate(self, e: np.ndarray, s: np.ndarray, e_in: float, dx: float) -> np.ndarray:
        faces = np.concatenate(([e_in], e))
        src = self.source(faces, s)
        mix = self.mixing(faces, float(src[0]), e_in, dx)
        phi = self.shares(e.size, dx)
        return self.grain_speed * (
            -(faces[1:] - faces[:-1]) / dx + 0.5 * (src[1:] + src[:-1]) + 0.5 * phi * (mix[1:] + mix[:-1])
        )

    def steady_march(self, s: np.ndarray, e_in: float, dx: float) -> np.ndarray:
        """Energy on faces 1..N solving the discrete steady equation for face slopes s on faces 0..N.

        Face by face: ``(1 + a) e_f - k e_f / delta(e_f) = C`` with ``a = dx phi / (2 xi_f)``,
        ``k = dx (r - 1) / 2`` (:func:`solve_jump_balance` after dividing by ``1 + a``).
        """
        r, d0, beta = self.restitution, self.jump_length, self.jump_growth
        k = 0.5 * dx * (r - 1)
        out = np.empty(s.size - 1)
        prev = e_in
        src_prev = (r - 1) * prev / jump_length_at(prev, d0, beta) + r * s[0]
        mix_prev = -0.5 * src_prev
        for j in range(out.size):
            xi = (j + 1) * dx
            phi = footprint_share(j, dx, self.radius)
            a = 0.5 * dx * phi / xi
            c = prev + 0.5 * dx * (src_prev + r * s[j + 1] + phi * (mix_prev + e_in / xi))
            prev = solve_jump_balance(c / (1 + a), k / (1 + a), d0, beta)
            out[j] = prev
            src_prev = (r - 1) * prev / jump_length_at(prev, d0, beta) + r * s[j + 1]
            mix_prev = (e_in - prev) / xi
        return out


# --------------------------------------------------------------------------
# the surface flow
# --------------------------------------------------------------------------


@jit
def flow_flux_at(p, h_up, g_flow, s):  # pragma: no cover - compiled
    """The flux of one interior face of slope ``s``, upstream height ``h_up`` and ``g_flow`` (g on the face
    as the flow sees it): ``D F(s - g_flow/delta) phi(h_up)``."""
    return p.mobility * _ramp(s - g_flow / p.jump_length, p.smoothing) * _step(h_up, p.floor_layer)


@jit
def _flow_kernel(p, h, g, s, q):  # pragma: no cover - compiled
    for f in range(1, h.size):
        q[f] = flow_flux_at(p, h[f - 1], g[f - 1], s[f])


@jit
def _flow_slopes_kernel(p, h, g, s, dx, by_up, by_down, by_g):  # pragma: no cover - compiled
    """``dq_f/dh_{f-1}``, ``dq_f/dh_f`` and ``dq_f/dg_f`` (g as the flow sees it) on faces 1..N-1 of
    ``q_f = D F(s_f - g_f/delta) phi(h_{f-1})``, ``s_f = (h_{f-1} - h_f)/dx``: ``by_up[f]``, ``by_down[f]``,
    ``by_g[f]``; F' is :func:`_ramp_slope` (the generalised derivative for the plain max)."""
    mobility, delta, eps, floor = p.mobility, p.jump_length, p.smoothing, p.floor_layer
    for f in range(1, h.size):
        z = s[f] - g[f - 1] / delta
        slope = _ramp_slope(z, eps)
        phi = _step(h[f - 1], floor)
        by_up[f] = mobility * (slope * phi / dx + _ramp(z, eps) * _step_slope(h[f - 1], floor))
        by_down[f] = -mobility * slope * phi / dx
        by_g[f] = -mobility * slope * phi / delta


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

    @property
    def params(self) -> CriticalStateFlowParams:
        return CriticalStateFlowParams(
            float(self.mobility), float(self.jump_length), float(self.smoothing), float(self.floor_layer)
        )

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


@jit
def _no_cell_source(p, rate, weights):  # pragma: no cover - compiled
    return


@jit
def _distributed_kernel(p, rate, weights):  # pragma: no cover - compiled
    for c in range(rate.size):
        rate[c] += p.flux * weights[c]


@dataclass(frozen=True)
class PointSource:
    """Grains enter through the source face: ``q_0 = W_side``, no term in the cells."""

    flux: float
    name: ClassVar[str] = "point_source"

    @property
    def face_flux(self) -> float:
        return self.flux

    @property
    def params(self) -> SourceParams:
        return SourceParams(POINT_SOURCE, float(self.flux))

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

    face_flux: ClassVar[float] = 0.0

    @property
    def params(self) -> SourceParams:
        return SourceParams(DISTRIBUTED_SOURCE, float(self.flux))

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


@jit
def _tracking_kernel(p, h, t):  # pragma: no cover - compiled
    return p.drop_height


@jit
def _fixed_kernel(p, h, t):  # pragma: no cover - compiled
    return max(p.drop_height - h[0], 0.0)


@dataclass(frozen=True)
class TrackingFunnel:
    """The funnel follows the heap top: grains arrive with ``e_in = Z0`` at all times."""

    drop_height: float
    name: ClassVar[str] = "tracking_funnel"
    #: ``e_in = Z0`` is a constant: affine in the state
    affine_in_state: ClassVar[bool] = True

    @property
    def params(self) -> InflowParams:
        return InflowParams(TRACKING_FUNNEL, float(self.drop_height))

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
    #: ``e_in = Z0 - h_0`` is affine while the heap is below the funnel, which is the whole run (the run stops
    #: where the heap reaches it, docs/stability.md "Other properties"; and a Newton failure takes a whole
    #: new Jacobian anyway)
    affine_in_state: ClassVar[bool] = True

    @property
    def params(self) -> InflowParams:
        return InflowParams(FIXED_FUNNEL, float(self.drop_height))

    def inflow(self, h: np.ndarray, t: float) -> float:
        return max(self.drop_height - float(h[0]), 0.0)


# --------------------------------------------------------------------------
# far edge
# --------------------------------------------------------------------------


@jit
def _wall_at(p, h, g_flow, s_last, s_before, dx):  # pragma: no cover - compiled
    """``(s_N, q_N)`` at a wall: the slope extrapolated from ``s_{N-1}``, ``s_{N-2}`` (from 3 cells), no flux."""
    if h.size >= 3:
        return 2.0 * s_last - s_before, 0.0
    return s_last, 0.0


@jit
def _open_at(p, h, g_flow, s_last, s_before, dx):  # pragma: no cover - compiled
    """``(s_N, q_N)`` over an open edge, ``g_flow`` g on face N as the flow sees it: the flow law's face flux
    (``p`` holds its parameters under the same names) at the slope down to the floor beyond the edge."""
    n = h.size
    s = 2.0 * h[n - 1] / dx
    return s, flow_flux_at(p, h[n - 1], g_flow, s)


@jit
def _wall_kernel(p, h, g, s, dx):  # pragma: no cover - compiled
    n = h.size
    s[n], q = _wall_at(p, h, g[n - 1], s[n - 1], s[n - 2] if n >= 2 else 0.0, dx)
    return q


@jit
def _open_kernel(p, h, g, s, dx):  # pragma: no cover - compiled
    n = h.size
    s[n], q = _open_at(p, h, g[n - 1], s[n - 1], s[n - 2] if n >= 2 else 0.0, dx)
    return q


@jit
def _wall_slopes_kernel(p, h, g, s, dx):  # pragma: no cover - compiled
    return 0.0, 0.0


@jit
def _open_slopes_kernel(p, h, g, s, dx):  # pragma: no cover - compiled
    """``(dq_N/dh_{N-1}, dq_N/dg_{N-1})`` of the outflow ``D F(2 h_{N-1}/dx - g_{N-1}/delta) phi(h_{N-1})``."""
    n = h.size
    z = 2.0 * h[n - 1] / dx - g[n - 1] / p.jump_length
    slope = _ramp_slope(z, p.smoothing)
    phi = _step(h[n - 1], p.floor_layer)
    by_h = p.mobility * (2.0 * slope * phi / dx + _ramp(z, p.smoothing) * _step_slope(h[n - 1], p.floor_layer))
    return by_h, -p.mobility * slope * phi / p.jump_length


@dataclass(frozen=True)
class Wall:
    """A closed wall: no flux, ``q_N = 0``; the face slope there is extrapolated linearly
    (it only feeds the diagnostic energy and critical slope on the wall face)."""

    name: ClassVar[str] = "wall"
    #: no grain leaves: the heap's volume grows exactly as the source feeds it
    conserves_mass: ClassVar[bool] = True

    @property
    def params(self) -> EdgeParams:
        return EdgeParams(WALL, 0.0, 0.0, 0.0, 0.0)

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
    conserves_mass: ClassVar[bool] = False

    @property
    def params(self) -> EdgeParams:
        return EdgeParams(OPEN_EDGE, *self.flow.params)

    def edge(self, h: np.ndarray, g: np.ndarray, s_inner: np.ndarray, dx: float) -> tuple[float, float]:
        slope = 2 * float(h[-1]) / dx
        flux = float(self.flow.flux(np.array([slope]), np.array([g[-1]]), np.array([h[-1]]))[0])
        return slope, flux


# --------------------------------------------------------------------------
# the roles, dispatched by the kind in the parameters (at run time, so that
# every composition of processes is the same signature for numba)
# --------------------------------------------------------------------------


@jit
def energy_rate(p, e, s, e_in, dx, out):  # pragma: no cover - compiled
    """``out <- de/dt`` on the faces, for face slopes ``s`` (faces 0..N) and the inflow energy ``e_in``."""
    if p.kind == ENERGY_JUMPS:
        _energy_jump_kernel(p, e, s, e_in, dx, out)
    elif p.kind == LANDING_ZONE:
        _landing_kernel(p, e, s, e_in, dx, out)
    else:
        _energy_kernel(p, e, s, e_in, dx, out)


@jit
def closure_rate(p, e, g, e_in, dx, out):  # pragma: no cover - compiled
    """``out <- dg/dt`` on the faces."""
    if p.kind == JUMP_CLOSURE:
        _closure_jump_kernel(p, e, g, e_in, dx, out)
    else:
        _closure_kernel(p, e, g, e_in, dx, out)


@jit
def referred_g(p, e, g):  # pragma: no cover - compiled
    """g as the flow sees it (its critical slope is ``g / delta_0``), by the closure's parameters."""
    if p.kind == JUMP_CLOSURE:
        return _referred_jump_kernel(p, e, g)
    return _referred_identity(p, e, g)


@jit
def referred_g_slopes(p, e, g, by_g, by_e):  # pragma: no cover - compiled
    """``by_g, by_e <-`` the derivatives of :func:`referred_g` by g and by e, face by face."""
    if p.kind == JUMP_CLOSURE:
        _referred_jump_slopes(p, e, g, by_g, by_e)
    else:
        _referred_identity_slopes(p, e, g, by_g, by_e)


@jit
def flow_fluxes(p, h, g, s, q):  # pragma: no cover - compiled
    """``q[1:N] <-`` the fluxes on the interior faces."""
    _flow_kernel(p, h, g, s, q)


@jit
def flow_flux_slopes(p, h, g, s, dx, by_up, by_down, by_g):  # pragma: no cover - compiled
    """The derivatives of :func:`flow_fluxes` on faces 1..N-1, by the upstream and downstream height and by g
    (as the flow sees it)."""
    _flow_slopes_kernel(p, h, g, s, dx, by_up, by_down, by_g)


@jit
def inflow_energy(p, h, t):  # pragma: no cover - compiled
    """The energy ``e_in`` of the grains arriving at face 0."""
    if p.kind == FIXED_FUNNEL:
        return _fixed_kernel(p, h, t)
    return _tracking_kernel(p, h, t)


@jit
def edge_flux(p, h, g, s, dx):  # pragma: no cover - compiled
    """The flux through the far edge face N; sets the slope ``s[N]`` there."""
    if p.kind == OPEN_EDGE:
        return _open_kernel(p, h, g, s, dx)
    return _wall_kernel(p, h, g, s, dx)


@jit
def edge_flux_slopes(p, h, g, s, dx):  # pragma: no cover - compiled
    """``(dq_N/dh_{N-1}, dq_N/dg_{N-1})``: the derivatives of :func:`edge_flux`."""
    if p.kind == OPEN_EDGE:
        return _open_slopes_kernel(p, h, g, s, dx)
    return _wall_slopes_kernel(p, h, g, s, dx)


@jit
def cell_source(p, rate, weights):  # pragma: no cover - compiled
    """``rate += `` the source's term in the cells' height rate."""
    if p.kind == DISTRIBUTED_SOURCE:
        _distributed_kernel(p, rate, weights)


# --------------------------------------------------------------------------
# the roles at one face (heapflow.model.compiled.cell_rate, the rates of one cell): the flow, the
# referred g and the edge call the face functions their array kernels loop over; the energy and
# closure laws repeat their kernels' arithmetic entry by entry (the kernels carry each face's source
# on to the next instead of computing it twice); tests/test_model.py checks them all equal to the
# whole right-hand side, bit for bit
# --------------------------------------------------------------------------


@jit
def energy_rate_at(p, e, s_lo, s_hi, e_in, dx, j):  # pragma: no cover - compiled
    """``de/dt`` on face ``j + 1`` (entry ``j`` of :func:`energy_rate`), for the slopes ``s_lo = s_j`` and
    ``s_hi = s_{j+1}`` on the faces either side of its interval."""
    prev = e_in if j == 0 else e[j - 1]
    cur = e[j]
    if p.kind == ENERGY_RELAXATION:
        r, delta, v = p.restitution, p.jump_length, p.grain_speed
        rate = v / delta
        return rate * (-delta * (cur - prev) / dx + 0.5 * ((r - 1.0) * (cur + prev) + r * delta * (s_hi + s_lo)))
    r, delta0, v, beta = p.restitution, p.jump_length, p.grain_speed, p.jump_growth
    src_prev = (r - 1.0) * prev / _jump(prev, delta0, beta) + r * s_lo
    src = (r - 1.0) * cur / _jump(cur, delta0, beta) + r * s_hi
    if p.kind == ENERGY_JUMPS:
        return v * (-(cur - prev) / dx + 0.5 * (src + src_prev))
    mix_prev = -0.5 * src_prev if j == 0 else (e_in - prev) / (j * dx)
    mix = (e_in - cur) / ((j + 1) * dx)
    return v * (-(cur - prev) / dx + 0.5 * (src + src_prev) + 0.5 * _share(j, dx, p.radius) * (mix + mix_prev))


@jit
def closure_rate_at(p, e, g, e_in, dx, j):  # pragma: no cover - compiled
    """``dg/dt`` on face ``j + 1`` (entry ``j`` of :func:`closure_rate`)."""
    e_prev = e_in if j == 0 else e[j - 1]
    g_prev = 0.0 if j == 0 else g[j - 1]
    if p.kind == JUMP_CLOSURE:
        gam, u, delta0, v, beta = p.gamma, p.trap_energy, p.jump_length, p.grain_speed, p.jump_growth
        src_prev = gam * (u - e_prev) / _jump(e_prev, delta0, beta)
        src = gam * (u - e[j]) / _jump(e[j], delta0, beta)
        return v * (-(g[j] - g_prev) / dx + 0.5 * (src + src_prev))
    gam, u, delta, v = p.gamma, p.trap_energy, p.jump_length, p.grain_speed
    rate = v / delta
    return rate * (-delta * (g[j] - g_prev) / dx + 0.5 * gam * (2.0 * u - e[j] - e_prev))


@jit
def referred_g_at(p, e, g, j):  # pragma: no cover - compiled
    """Entry ``j`` of :func:`referred_g`: g on face ``j + 1`` as the flow sees it."""
    if p.kind == JUMP_CLOSURE:
        return _referred_jump_at(p, e, g, j)
    return g[j]


@jit
def edge_slope_and_flux_at(p, h, g_flow, s_last, s_before, dx):  # pragma: no cover - compiled
    """``(s_N, q_N)`` of :func:`edge_flux`, from the slopes ``s_last = s_{N-1}`` and ``s_before = s_{N-2}``
    and ``g_flow`` on face N (entry N - 1)."""
    if p.kind == OPEN_EDGE:
        return _open_at(p, h, g_flow, s_last, s_before, dx)
    return _wall_at(p, h, g_flow, s_last, s_before, dx)
