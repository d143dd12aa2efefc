"""py-pde trackers that control a heap run on simulation-time interrupts.

* :class:`SnapshotTracker` hands every snapshot (the fields a scene asks for, on
  the whole cell) to a sink, after checking that the state is finite;
* :class:`SteadyTranslationTracker` stops the run once the profile translates
  rigidly: py-pde's SteadyStateTracker waits for a zero rate, which a closed
  cell never reaches (it rises at c = W / width everywhere); in an open cell a
  rigid translation at c ~ 0 with the outflow equal to the inflow is a stationary
  state, and the stop reason says so ("stationary: outflow equals inflow ...");
* :class:`FunnelTracker` (fixed funnel only) stops the run when the heap reaches the funnel.

The progress bar is the driver's (:mod:`heapflow.driver`), the same for every engine; the
pde engine measures it with :meth:`SteadyTranslationTracker.fraction`, the way to the steady state.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from pde.trackers.base import FinishedSimulation, TrackerBase

if TYPE_CHECKING:
    from ...model import HeapModel

__all__ = [
    "ConservationError",
    "FunnelTracker",
    "NonFiniteStateError",
    "SnapshotTracker",
    "SteadyTranslationTracker",
    "cell_inflow",
    "cell_outflow",
]


class NonFiniteStateError(FloatingPointError):
    """The state holds NaN or Inf."""


class ConservationError(ArithmeticError):
    """The heap's mass no longer matches what the source poured in (closed cell)."""


#: Relative breach of the mass balance that stops a run (runs keep it to 1e-12 or so).
MASS_TOLERANCE = 1e-6


def cell_outflow(model: HeapModel, state: np.ndarray) -> float:
    """The area flux (m2/s) out of the whole cell over its open edges, from the full ``state``.

    The edge flux of the computed domain (:meth:`HeapModel.face_slopes`, with ``g`` as the flow
    sees it); a centre pour computes the mirrored half, so the cell loses twice that (both edges).
    0 for walls.  The cell's inflow on the same scale is ``W``: :func:`cell_inflow`.
    """
    h, e, g = state[0], state[1], state[2]
    _, q_edge = model.face_slopes(h, model.closure.referred(e, g))
    return float(q_edge) * (2.0 if model.domain.mirrored else 1.0)


def cell_inflow(model: HeapModel) -> float:
    """The source's area flux (m2/s) into the whole cell, ``W`` (both halves for a centre pour)."""
    return float(model.source_flux) * (2.0 if model.domain.mirrored else 1.0)


class SnapshotTracker(TrackerBase):
    """Pass ``(t, fields)`` to ``sink`` at every interrupt; refuse a non-finite state or a mass leak.

    In a closed cell the heap's mass ``sum(h) dx`` must grow as ``W_side t``;
    a breach larger than :data:`MASS_TOLERANCE` of the poured mass stops the run.
    """

    def __init__(
        self,
        model: HeapModel,
        names: tuple[str, ...],
        sink: Callable[..., None],
        interrupts: float,
        after: float | None = None,
    ) -> None:
        super().__init__(interrupts=interrupts)
        self.model = model
        self.names = names
        self.sink = sink
        self.last_time: float | None = after  # a resumed run has its snapshots up to here already
        self.closed = bool(model.edge.conserves_mass)
        self._mass_ref: tuple[float, float] | None = None

    def handle(self, field: Any, t: float) -> None:
        if self.last_time is not None and t <= self.last_time:
            return
        data = field.data
        if not np.all(np.isfinite(data)):
            raise NonFiniteStateError(f"the state became non-finite (NaN or Inf) at t = {t:g} s")
        if self.closed:
            self._check_mass(data[0], t)
        fields = self.model.cell_fields(data, t, self.names)
        if "drop_height" in self.names:
            fields["drop_height"] = np.asarray(self.model.inflow.inflow(data[0], t))
        self.sink(t, fields, data)
        self.last_time = t

    def _check_mass(self, h: np.ndarray, t: float) -> None:
        mass = float(h.sum()) * self.model.domain.dx
        if self._mass_ref is None:
            self._mass_ref = (t, mass)
            return
        t0, m0 = self._mass_ref
        poured = self.model.source_flux * (t - t0)
        expected = m0 + poured
        if abs(mass - expected) > MASS_TOLERANCE * max(expected, poured):
            raise ConservationError(
                f"mass balance broken at t = {t:g} s: the heap holds {mass:.6g} m2 where the source poured "
                f"{expected:.6g} m2 (relative error {abs(mass - expected) / expected:.2g} > {MASS_TOLERANCE:g})"
            )


class SteadyTranslationTracker(TrackerBase):
    """Stop when the height rises at the same rate everywhere, ``confirm`` checks in a row.

    At each interrupt ``rate(x) = (h - h_prev) / (t - t_prev)`` on the computed
    cells; the state counts as steady when ``max |rate - mean(rate)|`` is below
    ``tol * W_side / L`` (the closed cell's speed, also the scale for an open
    one).  ``steady_time`` is the first check of the run of steady ones.

    Open edges: when the steady checks are confirmed, the state is *stationary* if also the
    mean rate (the translation speed) is below ``tol`` of ``W_side / L`` and the outflow
    (:func:`cell_outflow`) equals the inflow ``W`` to ``tol``; the run then stops with
    "stationary: outflow equals inflow (...)".  Otherwise (and always for walls) the stop
    reason is the rigid translation's.

    :meth:`observe` may be called for a time before the tracker's own interrupt (the pde
    engine does, to put the progress of a snapshot on it): a time seen already changes nothing,
    and :meth:`handle` stops the run once :attr:`reached`.
    """

    #: Share of :meth:`fraction` for the spread falling to the tolerance; the rest is the
    #: ``confirm`` steady checks in a row.
    SPREAD_SHARE = 0.9

    def __init__(self, model: HeapModel, interrupts: float, tol: float, confirm: int = 3) -> None:
        super().__init__(interrupts=interrupts)
        self.scale = model.source_flux / model.domain.length
        self.model = model
        edge = getattr(model, "edge", None)  # (a stand-in model without one: walls)
        self.open = edge is not None and not edge.conserves_mass
        self.speed: float = np.nan  # the mean rate of the last check, over W_side / L
        self.stationary = False
        self.tol = tol
        self.confirm = confirm
        self._prev: tuple[float, np.ndarray] | None = None
        self._streak = 0
        self.steady_time: float | None = None
        self.reached = False
        self.spread: float = np.inf
        self.history: list[tuple[float, float]] = []
        self._largest = 0.0  # the largest spread seen: the start of the log scale of fraction()

    def handle(self, field: Any, t: float) -> None:
        self.observe(t, field.data[0])
        if self.reached and self.open:
            outflow, inflow = cell_outflow(self.model, field.data), cell_inflow(self.model)
            mismatch = abs(outflow - inflow) / inflow
            if abs(self.speed) < self.tol and mismatch < self.tol:
                self.stationary = True
                raise FinishedSimulation(
                    f"stationary: outflow equals inflow (outflow {outflow:.6g} m2/s, inflow W = {inflow:.6g} m2/s, "
                    f"relative difference {mismatch:.1e}; speed {self.speed:.1e} of W/width, dh/dt uniform to "
                    f"{self.spread:.1e}, tolerance {self.tol:g}) for {self.confirm} intervals since "
                    f"t = {self.steady_time:g} s"
                )
        if self.reached:
            raise FinishedSimulation(
                f"steady: the profile translated rigidly (dh/dt uniform to {self.spread:.1e} of W/width, "
                f"tolerance {self.tol:g}) for {self.confirm} intervals since t = {self.steady_time:g} s"
            )

    def observe(self, t: float, height: np.ndarray) -> bool:
        """Take one snapshot of the computed height; True once the state is steady."""
        h = np.array(height, dtype=float)
        if self._prev is not None and t <= self._prev[0]:
            return False  # seen already (the first interrupt of a resumed run)
        if self._prev is not None:
            rate = (h - self._prev[1]) / (t - self._prev[0])
            self.spread = float(np.max(np.abs(rate - rate.mean())) / self.scale)
            self.speed = float(rate.mean() / self.scale)
            self.history.append((t, self.spread))
            if np.isfinite(self.spread):
                self._largest = max(self._largest, self.spread)
            if self.spread < self.tol:
                self._streak += 1
                if self._streak == 1:
                    self.steady_time = self._prev[0]
                if self._streak >= self.confirm:
                    self._prev = (t, h)
                    self.reached = True
                    return True
            else:
                self._streak = 0
                self.steady_time = None
        self._prev = (t, h)
        return False

    def fraction(self) -> float:
        """How far the run is toward the steady state, 0 to 1 (1 exactly once :attr:`reached`).

        The spread on a log scale, from the largest one seen down to ``tol``
        (:data:`SPREAD_SHARE` of the way), then the steady checks in a row (the rest).  Not
        monotone by itself (the spread may rise again); the progress bar keeps its maximum.
        """
        if self.reached:
            return 1.0
        if not self.history or not np.isfinite(self.spread):
            return 0.0
        if self.spread <= self.tol or self._largest <= self.tol:
            down = 1.0
        else:
            down = math.log(self._largest / self.spread) / math.log(self._largest / self.tol)
        down = min(max(down, 0.0), 1.0)
        return self.SPREAD_SHARE * down + (1.0 - self.SPREAD_SHARE) * min(self._streak, self.confirm) / self.confirm


class FunnelTracker(TrackerBase):
    """Fixed funnel: stop once the heap top has reached it (``Z0(t) = 0``)."""

    def __init__(self, model: HeapModel, interrupts: float) -> None:
        super().__init__(interrupts=interrupts)
        self.model = model

    def handle(self, field: Any, t: float) -> None:
        if self.model.inflow.inflow(field.data[0], t) <= 0.0:
            raise FinishedSimulation(f"funnel: the heap reached the fixed funnel at t = {t:g} s")
