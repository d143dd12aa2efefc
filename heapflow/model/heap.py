"""The transient heap model, assembled from a scene's processes.

:meth:`HeapModel.from_scene` picks only what the scene needs: a centre pour
computes on the mirrored half cell, a side pour on the whole cell; a point
source is a boundary flux and a funnel radius a distributed source, whose grains bring their
energy where they land (:class:`~heapflow.model.processes.LandingZoneRelaxation`); a tracking
funnel is a constant inflow energy and a fixed funnel one that falls as the
heap rises; a wall is a zero flux and an open edge an outflow.  The state is
three arrays of ``N`` values: the height on the cells, the energy and the
critical slope variable on the faces downstream of them (see
:mod:`heapflow.model.processes`).

Two implementations of the same right-hand side: :meth:`HeapModel.evolution_rate`
in numpy, readable, and :func:`heapflow.model.compiled.evolution_rate`, compiled, which
takes :meth:`HeapModel.compiled_params` (the processes' parameter types choose its
kernels); :meth:`HeapModel.make_evolution_rate` binds it to the model.  A test checks
that they agree.  :class:`heapflow.engines.pde.pde.HeapPDE` hands either to py-pde.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .compiled import ModelParams, make_evolution_rate
from .grid import CellGrid
from .processes import (
    CriticalStateFlow,
    DistributedSource,
    EnergyJumpClosure,
    EnergyJumpRelaxation,
    EnergyRelaxation,
    FixedFunnel,
    LandingZoneRelaxation,
    OpenEdge,
    PointSource,
    SlopeClosure,
    TrackingFunnel,
    Wall,
)

if TYPE_CHECKING:
    from numpy.typing import NDArray

    from ..scene import Scene

__all__ = ["STATE_FIELDS", "Domain", "HeapModel"]

#: The state's fields, as py-pde labels them: the height h on the cells, and on the faces the energy e
#: and the slope variable g, a length (the output's critical_slope is g / delta, not g).
STATE_FIELDS = ("height", "energy", "slope_variable")


@dataclass(frozen=True)
class Domain:
    """The line the model computes on: ``n`` cells over ``[0, length]`` downhill from the source.

    ``mirrored``: a centre pour; the computed half is mirrored onto the left half of the cell.
    """

    length: float
    n: int
    mirrored: bool
    grid: CellGrid

    @classmethod
    def from_scene(cls, scene: Scene) -> Domain:
        grid = CellGrid.from_scene(scene)
        if scene.source.position == "center":
            return cls(length=scene.cell.width / 2, n=scene.numerics.nx // 2, mirrored=True, grid=grid)
        return cls(length=scene.cell.width, n=scene.numerics.nx, mirrored=False, grid=grid)

    @property
    def dx(self) -> float:
        return self.length / self.n

    @property
    def centres(self) -> NDArray[np.float64]:
        """Distance of the cell centres from the source."""
        return (np.arange(self.n, dtype=np.float64) + 0.5) * self.dx

    def to_cell(self, half: NDArray[np.float64]) -> NDArray[np.float64]:
        """Values on the computed cells -> values on the whole cell's grid (left to right)."""
        if self.mirrored:
            return np.concatenate((half[..., ::-1], half), axis=-1)
        return half

    def from_cell(self, full: NDArray[np.float64]) -> NDArray[np.float64]:
        """Values on the whole cell -> values on the computed cells (right half for a centre pour)."""
        return full[..., self.n :] if self.mirrored else full


@dataclass(frozen=True)
class HeapModel:
    """A transient heap model: a domain and one process of each kind."""

    domain: Domain
    energy: EnergyRelaxation | EnergyJumpRelaxation | LandingZoneRelaxation
    closure: SlopeClosure | EnergyJumpClosure
    flow: CriticalStateFlow
    source: PointSource | DistributedSource
    inflow: TrackingFunnel | FixedFunnel
    edge: Wall | OpenEdge

    @classmethod
    def from_scene(cls, scene: Scene) -> HeapModel:
        m, src, dyn = scene.material, scene.source, scene.dynamics
        domain = Domain.from_scene(scene)
        side_flux = src.flux / 2 if domain.mirrored else src.flux
        flow = CriticalStateFlow(
            mobility=dyn.mobility,
            jump_length=m.jump_length,
            smoothing=scene.numerics.flux_smoothing,
            floor_layer=m.jump_length,
        )
        source: PointSource | DistributedSource
        source = DistributedSource(side_flux, src.radius) if src.radius > 0 else PointSource(side_flux)
        inflow: TrackingFunnel | FixedFunnel
        inflow = TrackingFunnel(src.drop_height) if src.funnel == "tracking" else FixedFunnel(src.drop_height)
        energy: EnergyRelaxation | EnergyJumpRelaxation | LandingZoneRelaxation
        closure: SlopeClosure | EnergyJumpClosure
        if m.jump_law == "energy":  # delta(e) = delta_0 + beta max(e, 0): the two relaxation processes change
            energy = EnergyJumpRelaxation(m.restitution, m.jump_length, dyn.grain_speed, m.jump_growth)
            closure = EnergyJumpClosure(m.gamma, m.trap_energy, m.jump_length, dyn.grain_speed, m.jump_growth)
        else:
            energy = EnergyRelaxation(m.restitution, m.jump_length, dyn.grain_speed)
            closure = SlopeClosure(m.gamma, m.trap_energy, m.jump_length, dyn.grain_speed)
        if src.radius > 0:  # a funnel: grains bring their energy where they land (the closure is unchanged)
            growth = m.jump_growth if m.jump_law == "energy" else 0.0
            energy = LandingZoneRelaxation(m.restitution, m.jump_length, dyn.grain_speed, growth, src.radius)
        return cls(
            domain=domain,
            energy=energy,
            closure=closure,
            flow=flow,
            source=source,
            inflow=inflow,
            edge=Wall() if scene.cell.boundary == "walls" else OpenEdge(flow),
        )

    @property
    def processes(self) -> tuple[Any, ...]:
        return (self.energy, self.closure, self.flow, self.source, self.inflow, self.edge)

    @property
    def process_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.processes)

    @property
    def affine_energy_and_closure(self) -> bool:
        """Whether the energy and closure rates (with the inflow energy they start from) are affine in the
        state ``(h, e, g)``: then their rows of the Jacobian are the same at every state, and an implicit
        solver needs only the height rows anew (the flow law's switches are there).  Each process says
        so of itself (``affine_in_state``); tests/test_model.py checks every composition by the second
        difference of its compiled rates between random states."""
        return bool(self.energy.affine_in_state and self.closure.affine_in_state and self.inflow.affine_in_state)

    @property
    def source_flux(self) -> float:
        """Area flux into the computed domain (m2/s): W, or W/2 for the mirrored half."""
        return self.source.flux

    # -- numpy ---------------------------------------------------------------------

    def face_slopes(self, h: NDArray[np.float64], g: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        """Surface slope on faces 0..N (``s_0 = 0``, the edge value from the edge process) and the edge flux."""
        dx = self.domain.dx
        inner = np.concatenate(([0.0], (h[:-1] - h[1:]) / dx))
        slope_edge, flux_edge = self.edge.edge(h, g, inner, dx)
        return np.concatenate((inner, [slope_edge])), flux_edge

    def evolution_rate(self, state: NDArray[np.float64], t: float = 0.0) -> NDArray[np.float64]:
        """Right-hand side in numpy: ``state = (h, e, g)``, each of N values."""
        h, e, g = state
        n, dx = self.domain.n, self.domain.dx
        g_flow = self.closure.referred(e, g)  # g as the flow (critical slope g_flow / delta_0) sees it
        s, q_edge = self.face_slopes(h, g_flow)
        e_in = self.inflow.inflow(h, t)
        q = np.concatenate(([self.source.face_flux], self.flow.interior_fluxes(h, g_flow, s), [q_edge]))
        dh = -(q[1:] - q[:-1]) / dx + self.source.cell_rate(n, dx)
        de = self.energy.rate(e, s, e_in, dx)
        dg = self.closure.rate(e, g, e_in, dx)
        return np.stack((dh, de, dg))

    # -- numba ---------------------------------------------------------------------

    def compiled_params(self) -> ModelParams:
        """This model's parameters for :func:`heapflow.model.compiled.evolution_rate` ``(state, t, params)``."""
        return ModelParams(
            dx=float(self.domain.dx),
            energy=self.energy.params,
            closure=self.closure.params,
            flow=self.flow.params,
            inflow=self.inflow.params,
            source=self.source.params,
            weights=self.source.weights(self.domain.n, self.domain.dx),
            edge=self.edge.params,
            q0=float(self.source.face_flux),
        )

    def make_evolution_rate(self) -> Any:
        """A numba-compiled ``rhs(state, t)`` equal to :meth:`evolution_rate`."""
        return make_evolution_rate(self.compiled_params())

    # -- state and output ----------------------------------------------------------

    def steady_faces(self, s: NDArray[np.float64], e_in: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Energy and critical slope on faces 1..N in steady balance with face slopes s (faces 0..N).

        Marches the discrete steady equations of the two processes (the
        trapezoidal rule for the paper's ODEs) downstream from the source.
        """
        dx = self.domain.dx
        e = self.energy.steady_march(s, e_in, dx)
        return e, self.closure.steady_march(e, e_in, dx)

    def initial_state(self) -> NDArray[np.float64]:
        """An empty cell (h = 0) with the energy and critical slope in balance with the flat floor."""
        h = np.zeros(self.domain.n)
        s, _ = self.face_slopes(h, np.zeros(self.domain.n))
        e, g = self.steady_faces(s, self.inflow.inflow(h, 0.0))
        return np.stack((h, e, g))

    def cell_fields(
        self, state: NDArray[np.float64], t: float, names: tuple[str, ...]
    ) -> dict[str, NDArray[np.float64]]:
        """Requested output fields on the whole cell's grid: only those named are computed.

        height on the cells; energy, critical_slope (g/delta) and slope
        (downhill, away from the source) averaged from the two faces of each cell.
        """
        h, e, g = state
        out: dict[str, NDArray[np.float64]] = {}
        if "height" in names:
            out["height"] = self.domain.to_cell(h)
        if "energy" in names:
            faces = np.concatenate(([self.inflow.inflow(h, t)], e))
            out["energy"] = self.domain.to_cell(0.5 * (faces[1:] + faces[:-1]))
        if "critical_slope" in names:
            faces = np.concatenate(([0.0], self.closure.critical_slope(e, g)))
            out["critical_slope"] = self.domain.to_cell(0.5 * (faces[1:] + faces[:-1]))
        if "slope" in names:
            s, _ = self.face_slopes(h, self.closure.referred(e, g))
            out["slope"] = self.domain.to_cell(0.5 * (s[1:] + s[:-1]))
        return out
