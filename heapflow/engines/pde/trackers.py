"""py-pde trackers that control a heap run on simulation-time interrupts.

* :class:`SnapshotTracker` hands every snapshot (the fields a scene asks for, on
  the whole cell) to a sink, after checking that the state is finite;
* :class:`SteadyTranslationTracker` stops the run once the profile translates
  rigidly: py-pde's SteadyStateTracker waits for a zero rate, which a closed
  cell never reaches (it rises at c = W / width everywhere); in an open cell a
  rigid translation at c ~ 0 with the outflow equal to the inflow is a stationary
  state, and the stop reason says so ("stationary: outflow equals inflow ...");
* :class:`FunnelTracker` (fixed funnel only) stops the run when the heap reaches the funnel.

Runs that do not become steady: the steady tracker also names the state a run is in
(:func:`classify_regime`, on the series of the translation residual and of the bare floor) and
stops a run that cannot become steady by ``numerics.t_end``, saying which state it reached:
*filling* (a crater's bare floor, with the closed form's lower bound on the time to cover it),
*periodic* (the residual's autocorrelation, with the period and the mean speed), *intermittent*
(bursts of the residual without a period), *relaxing* (an exponential or power-law fit of the
residual, with the time it needs) or *at a floor* (a residual that neither falls nor repeats).

The progress bar is the driver's (:mod:`heapflow.driver`), the same for every engine; the
pde engine measures it with :meth:`SteadyTranslationTracker.fraction`, the way to the steady state.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pde.trackers.base import FinishedSimulation, TrackerBase

if TYPE_CHECKING:
    from ...model import HeapModel

__all__ = [
    "ConservationError",
    "FunnelTracker",
    "NonFiniteStateError",
    "Regime",
    "SnapshotTracker",
    "SteadyTranslationTracker",
    "Trend",
    "cell_inflow",
    "cell_outflow",
    "classify_regime",
    "residual_period",
    "residual_trend",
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


#: Snapshots a state must last before :func:`classify_regime` names it (and before it may stop a run):
#: 30 output intervals hold three periods of a cycle up to 10 intervals long, and give the residual's
#: fits 30 points, enough for a decay by 2 to stand out of a scatter of a factor 1.5 (log-scatter 0.4).
MIN_WINDOW = 30
#: The longest window the fits look back over (snapshots).
MAX_WINDOW = 300
#: The correlation of the log residual with itself one period later that counts as periodic (design
#: of issue 13): white noise of N = 30 points has a correlation below 2/sqrt(N) = 0.37 at 95 %, a sine
#: sampled 6 times a period with 10 % noise 0.98.
PERIOD_CORRELATION = 0.9
#: A periodic state repeats at least this many times inside the window.
PERIODS = 3
#: A residual that falls by this factor over the window (on its fit) is relaxing; else it is at a floor.
DECAY_FACTOR = 2.0
#: The least coefficient of determination of a decay fit that counts as relaxing.
DECAY_R2 = 0.8
#: Reopenings of a crater (a tenth of the cells falling idle at once) that make a cycle: three give two
#: gaps to compare.
REOPENINGS = 3
#: Share of the cells that fall idle between two checks to count as a reopening, and the fewest cells: on a
#: coarse grid one cell is a tenth of the line, and a filling crater's last cells go idle one by one as the
#: front passes them (lead-beads at nx = 20, Z0 = 5 cm, r = 0.6: three such "reopenings" before t = 1020 s,
#: and the run is steady at 1270 s).
REOPEN_SHARE = 0.1
REOPEN_CELLS = 3
#: A floor within this many times the residual that ``numerics.atol`` allows one step over a check
#: interval (``atol / (interval W_side / L)``, :class:`SteadyTranslationTracker`) is named as one of the time
#: stepping's size.  Measured (docs/stability.md, "Absolute tolerance"): lead-beads at atol = 1e-5 m stops
#: at floors of 1.2 to 8.5 times it, while the heap's own floors at the scenes' 1e-9 m (restitution 0.99,
#: gamma = 1) are 1 100 to 13 500 times it.  At a looser atol the heap's floor can come within the share
#: too (gamma = 1's 0.0063 W/width is 3 times what atol = 1e-6 m allows), so the stop reason names the
#: test (a smaller atol), not a verdict.
ATOL_FLOOR_SHARE = 30.0
#: ``ln`` of the largest float: a time to the tolerance beyond it is infinite.
LOG_FLOAT_MAX = math.log(sys.float_info.max)
#: Two gaps between reopenings that agree to this share make a period.
PERIOD_AGREEMENT = 0.1
#: Peaks of the residual this many times its median are bursts (avalanches): an intermittent state.
BURST_FACTOR = 10.0


@dataclass(frozen=True)
class Trend:
    """A fit of the residual ``r(t)`` over a window: ``kind`` "exponential" (``ln r = a + rate t``),
    "power law" (``ln r = a + rate ln t``) or "none" (fewer than 3 points); ``r2`` its coefficient of
    determination, ``drop`` the fitted ``r`` at the window's start over that at its end, ``eta`` the time
    (s) at which the fit reaches ``tol`` (inf when it does not fall)."""

    kind: str
    rate: float
    r2: float
    drop: float
    eta: float
    #: the earlier of the two fits' times to ``tol``: over a window short against ``t`` an exponential and a
    #: power law fit alike, and a run is stopped only when neither reaches ``tol`` by ``t_end``
    eta_either: float = math.inf

    def describe(self) -> str:
        if self.kind == "exponential":
            return f"falls as exp(-t / {-1.0 / self.rate:.3g} s)" if self.rate < 0 else "does not fall"
        if self.kind == "power law":
            return f"falls as t^{self.rate:.2g}" if self.rate < 0 else "does not fall"
        return "too few checks to fit"


def residual_trend(t: np.ndarray, r: np.ndarray, tol: float) -> Trend:
    """Fit ``ln r`` linearly in ``t`` (exponential relaxation) and in ``ln t`` (a power law, the
    Dorogovtsev-Mendes t^-1/2 approach of a thick flow); the better fit (larger R^2), with the time
    at which it reaches ``tol``: ``t1 + ln(r1/tol)/(-rate)`` and ``t1 (r1/tol)^(1/-rate)``."""
    t = np.asarray(t, dtype=float)
    r = np.asarray(r, dtype=float)
    keep = np.isfinite(r) & (r > 0) & (t > 0)
    t, y = t[keep], np.log(r[keep])
    if t.size < 3 or np.ptp(t) == 0.0:
        return Trend("none", 0.0, 0.0, 1.0, math.inf)
    best: Trend | None = None
    either = math.inf
    # a constant residual is a flat line that explains nothing (a fit's round-off would give it a slope of
    # 1e-19 and R^2 = 1)
    flat = bool(np.ptp(y) == 0.0)
    for kind, x in (("exponential", t), ("power law", np.log(t))):
        slope, icept = (0.0, float(y[0])) if flat else np.polyfit(x, y, 1)
        fitted = icept + slope * x
        total = float(np.sum((y - y.mean()) ** 2))
        r2 = 1.0 - float(np.sum((y - fitted) ** 2)) / total if total > 0 and not flat else 0.0
        drop = math.exp(float(fitted[0] - fitted[-1]))
        log_r1 = float(fitted[-1])
        eta = math.inf
        if slope < 0:
            if kind == "exponential":
                eta = float(t[-1]) + max(log_r1 - math.log(tol), 0.0) / -slope
            else:
                # t1 (r1/tol)^(1/-rate), in logs: a power law that barely falls reaches tol beyond any float
                log_ratio = math.log(float(t[-1])) + max(log_r1 - math.log(tol), 0.0) / -slope
                eta = math.exp(log_ratio) if log_ratio < LOG_FLOAT_MAX else math.inf
        trend = Trend(kind, float(slope), r2, drop, float(eta))
        either = min(either, float(eta))
        if best is None or trend.r2 > best.r2:
            best = trend
    assert best is not None
    return dataclasses.replace(best, eta_either=either)


def residual_period(
    t: np.ndarray, r: np.ndarray, threshold: float = PERIOD_CORRELATION, periods: int = PERIODS
) -> tuple[float, float] | None:
    """``(period in s, correlation)`` of a residual series that repeats, else None.

    The log residual, detrended (a straight line in t removed), is correlated with itself ``k``
    checks later (Pearson, on the overlap) for ``k = 2 .. n / periods``; the period is the first lag
    whose correlation is a local maximum at or above ``threshold`` (the fundamental, not a
    multiple).  A series that barely varies (log-scatter below 0.01) has no period."""
    t = np.asarray(t, dtype=float)
    r = np.asarray(r, dtype=float)
    if t.size < 2 * periods or not np.all(np.isfinite(r)) or np.any(r <= 0):
        return None
    y = np.log(r)
    y = y - np.polyval(np.polyfit(t, y, 1), t)
    if float(np.std(y)) < 1e-2:
        return None
    n = y.size
    # Pearson's correlation of y[:-k] with y[k:] for every lag at once, from running sums
    lags = np.arange(1, n // periods + 2)
    m = (n - lags).astype(float)
    c1, c2 = np.concatenate(([0.0], np.cumsum(y))), np.concatenate(([0.0], np.cumsum(y * y)))
    sa, sb = c1[n - lags], c1[n] - c1[lags]
    saa, sbb = c2[n - lags], c2[n] - c2[lags]
    sab = np.correlate(y, y, mode="full")[n - 1 + lags]
    va, vb = saa - sa * sa / m, sbb - sb * sb / m
    with np.errstate(all="ignore"):
        pearson = (sab - sa * sb / m) / np.sqrt(va * vb)
    corr = np.full(n // periods + 2, -1.0)
    corr[lags] = np.where((m >= 3) & (va > 0) & (vb > 0), pearson, -1.0)
    for k in range(2, n // periods + 1):
        if corr[k] >= threshold and corr[k] >= corr[k - 1] and corr[k] >= corr[k + 1]:
            step = float(np.median(np.diff(t)))
            return k * step, float(corr[k])
    return None


@dataclass(frozen=True)
class Regime:
    """The state a run is in: ``name`` (filling, relaxing, periodic, intermittent, at a floor),
    ``detail`` (one phrase for the progress line and the stop reason), ``eta`` (the estimated time of
    the steady state, s; inf when it never comes) and ``final`` (the run cannot become steady by
    ``t_end``: stop it)."""

    name: str
    detail: str
    eta: float
    final: bool


def classify_regime(
    t: np.ndarray,
    r: np.ndarray,
    speed: np.ndarray,
    bare: np.ndarray,
    tol: float,
    t_end: float,
    t_fill: float = 0.0,
    reopened: Sequence[float] = (),
    atol_floor: float = 0.0,
) -> Regime | None:
    """Name the state of a run from its checks: times ``t``, residuals ``r`` (``max|dh/dt - mean|`` over
    W/width), mean speeds ``speed`` (over W/width) and idle cells ``bare`` (rising at less than a hundredth
    of W/width: bare floor, or a deposit still to be buried), each one entry a check; None while there is
    too little to say.

    * A crater that reopens: ``reopened`` holds the times at which a tenth of the cells or more
      (:data:`REOPEN_CELLS` at least) fell idle between two checks (an avalanche that uncovers floor; a
      filling crater only loses idle cells), of which those past ``t_fill`` count, at least
      :data:`MIN_WINDOW` checks apart and after the first (an avalanche spreads over a few checks; the
      start from an empty floor is no reopening).
      At :data:`REOPENINGS` of them the state is *periodic* when the last two gaps agree to
      :data:`PERIOD_AGREEMENT`, else *intermittent*; both final.
    * filling: some cells are idle (a crater not yet covered, or wall deposits from the crater's time
      above the steady shape, which the rising heap must bury first).  The steady heap is the closed form
      raised until its lowest point stands on the floor, so it holds at least ``t_fill = A / W`` of
      pouring (``A`` the area of the closed form above its lowest point): the steady state comes
      no earlier than ``t_fill``, nor before every cell rises (the idle count extrapolated
      linearly over the last checks).  Never final: a filling crater is progress, and a run with a
      short ``t_end`` is often meant to stop there; the stop reason at ``t_end`` says it.
    * After every cell rises and :data:`MIN_WINDOW` checks more (and past ``t_fill``), on the
      window since: *periodic* (:func:`residual_period`), *relaxing* (:func:`residual_trend` falls by
      :data:`DECAY_FACTOR` with R^2 >= :data:`DECAY_R2`, or its fit reaches ``tol`` before ``t_end``;
      final when its ``eta > t_end``), else *intermittent* (peaks :data:`BURST_FACTOR` times the
      median, at least 3) or *at a floor*, both final: their trend does not reach ``tol`` by ``t_end``.
      ``atol_floor`` (W/width; 0: not known) is the residual one step's absolute tolerance leaves over a
      check interval: a floor within :data:`ATOL_FLOOR_SHARE` times it says so, and how to tell it from
      the heap's (a smaller ``numerics.atol``).
    """
    t = np.asarray(t, dtype=float)
    r = np.asarray(r, dtype=float)
    n = t.size
    if n < MIN_WINDOW:  # too little to say (and a short run's stop reason stays py-pde's)
        return None
    now = float(t[-1])
    covered = np.flatnonzero(np.asarray(bare) > 0)
    # an avalanche before the steady heap could hold its pour (t_fill) is part of the filling, not a cycle
    opened = np.asarray([x for x in reopened if x >= t_fill], dtype=float)
    if opened.size >= REOPENINGS:
        gaps = np.diff(opened)
        mean_speed = float(np.mean(np.asarray(speed, dtype=float)))
        times = ", ".join(f"{x:g}" for x in opened[-REOPENINGS:])
        if abs(gaps[-1] - gaps[-2]) <= PERIOD_AGREEMENT * gaps[-1]:
            detail = (
                f"periodic: the crater reopens every {gaps[-1]:.4g} s (avalanches at t = {times} s: the heap covers "
                f"its floor, slides and uncovers it again), mean speed {mean_speed:.6g} W/width"
            )
            return Regime("periodic", detail, math.inf, final=True)
        detail = (
            f"intermittent: the crater reopened {opened.size} times (avalanches at t = {times} s, "
            f"{float(np.mean(gaps)):.4g} s apart on average, no period yet: the heap covers its floor, slides and "
            f"uncovers it again), mean speed {mean_speed:.6g} W/width"
        )
        return Regime("intermittent", detail, math.inf, final=True)
    if bare[-1] > 0:
        recent = slice(max(0, n - MIN_WINDOW), n)
        eta = max(t_fill, now)
        if n - recent.start >= 3:
            slope = float(np.polyfit(t[recent], np.asarray(bare, dtype=float)[recent], 1)[0])
            eta = max(eta, now + bare[-1] / -slope) if slope < 0 else math.inf
        detail = (
            f"filling: {int(bare[-1])} of the cells do not rise (bare floor of a crater, or a deposit the heap has "
            "still to bury)"
        )
        if t_fill > t_end:
            detail += (
                f"; the steady heap (the closed form on the floor) holds the pour of t >= {t_fill:.3g} s, "
                f"beyond numerics.t_end = {t_end:g} s"
            )
        return Regime("filling", detail, eta, final=False)
    start = int(covered[-1]) + 1 if covered.size else 0
    start = max(start, n - MAX_WINDOW)
    if n - start < MIN_WINDOW or now < t_fill:
        return None
    tw, rw = t[start:], r[start:]
    mean_speed = float(np.mean(np.asarray(speed, dtype=float)[start:]))
    since = f"since t = {tw[0]:g} s"
    period = residual_period(tw, rw)
    if period is not None:
        detail = (
            f"periodic: the residual repeats every {period[0]:g} s (correlation {period[1]:.2f} over "
            f"{(tw[-1] - tw[0]) / period[0]:.0f} periods {since}), mean speed {mean_speed:.6g} W/width, "
            f"dh/dt uneven by {float(np.min(rw)):.2g} to {float(np.max(rw)):.2g} W/width"
        )
        return Regime("periodic", detail, math.inf, final=True)
    trend = residual_trend(tw, rw, tol)
    # relaxing: a clear decay, or any fall that reaches tol before t_end (a run that may still get there
    # goes on: the window grows and the fit sharpens at every check)
    relaxing = (trend.drop >= DECAY_FACTOR and trend.r2 >= DECAY_R2) or trend.eta_either <= t_end
    if relaxing:
        detail = (
            f"relaxing: the residual {trend.describe()} (R^2 {trend.r2:.2f} {since}): steady "
            f"(residual {tol:g}) at t ~ {trend.eta:.3g} s"
        )
        if trend.eta_either > t_end:
            detail += f", beyond numerics.t_end = {t_end:g} s"
        return Regime("relaxing", detail, trend.eta, final=trend.eta_either > t_end)
    median = float(np.median(rw))
    bursts = int(np.sum((rw[1:-1] > BURST_FACTOR * median) & (rw[1:-1] >= rw[:-2]) & (rw[1:-1] >= rw[2:])))
    if bursts >= 3:
        detail = (
            f"intermittent: {bursts} bursts of the residual above {BURST_FACTOR:g} x its median {median:.2g} "
            f"W/width {since} (one every {(tw[-1] - tw[0]) / bursts:.3g} s on average, no period), "
            f"mean speed {mean_speed:.6g} W/width"
        )
        return Regime("intermittent", detail, math.inf, final=True)
    detail = (
        f"at a floor: the residual stays at {median:.2g} W/width (between {float(np.min(rw)):.2g} and "
        f"{float(np.max(rw)):.2g}) {since}, neither falling (x{trend.drop:.2g} on its fit) nor repeating; "
        f"mean speed {mean_speed:.6g} W/width"
    )
    if 0.0 < atol_floor and median <= ATOL_FLOOR_SHARE * atol_floor:
        detail += (
            f"; the floor is {median / atol_floor:.2g} times the residual numerics.atol allows one step over a "
            f"check interval ({atol_floor:.2g} W/width), of the time stepping's size: a run with a smaller "
            "numerics.atol tells whether it is the heap's (a larger numerics.steady_tol accepts it)"
        )
    return Regime("at a floor", detail, math.inf, final=True)


class SteadyTranslationTracker(TrackerBase):
    """Stop when the height rises at the same rate everywhere, ``confirm`` checks in a row.

    At each interrupt ``rate(x) = (h - h_prev) / (t - t_prev)`` on the computed
    cells; the state counts as steady when ``max |rate - mean(rate)|`` is below
    ``tol * W_side / L`` (the closed cell's speed, also the scale for an open
    one).  ``steady_time`` is the first check of the run of steady ones.

    ``atol``: the solver's ``numerics.atol`` (0 for one without it): an error of atol in one cell over a
    check interval is a residual of ``atol / (interval W_side / L)``, and a floor near it is named as the
    time stepping's (:func:`classify_regime`).

    Open edges: a check counts as steady only if also the mean rate (the translation speed) is
    below ``tol`` of ``W_side / L``; when they are confirmed, the state is *stationary* if the outflow
    (:func:`cell_outflow`) equals the inflow ``W`` to ``tol``; the run then stops with
    "stationary: outflow equals inflow (...)".  If not, the checks start again: an open cell
    ends stationary (a uniform rise short of it, the heap still filling to its edges, never counts).
    Walls stop with the rigid translation's reason.

    :meth:`observe` may be called for a time before the tracker's own interrupt (the pde
    engine does, to put the progress of a snapshot on it): a time seen already changes nothing,
    and :meth:`handle` stops the run once :attr:`reached`.
    """

    #: Share of :meth:`fraction` for the spread falling to the tolerance; the rest is the
    #: ``confirm`` steady checks in a row.
    SPREAD_SHARE = 0.9

    #: A cell that rises at less than this share of W/width is idle: bare floor, or a deposit the
    #: rising heap has still to bury (in the steady state every cell rises at 1).
    IDLE_SHARE = 1e-2
    #: Checks between two window analyses of :func:`classify_regime` (a few ms each).
    CLASSIFY_EVERY = 5

    def __init__(
        self,
        model: HeapModel,
        interrupts: float,
        tol: float,
        confirm: int = 3,
        t_end: float = math.inf,
        t_fill: float = 0.0,
        atol: float = 0.0,
    ) -> None:
        super().__init__(interrupts=interrupts)
        self.t_end = t_end
        self.t_fill = t_fill  # the closed form's lower bound on the time to the steady state (engine)
        self.regime: Regime | None = None
        self._series: list[tuple[float, float, float, int]] = []  # (t, spread, speed, idle cells)
        self.reopened: list[float] = []  # times at which a crater reopened (classify_regime)
        self._opened_at = 0  # the check of the last reopening (none counts in the first MIN_WINDOW: the start)
        self.scale = model.source_flux / model.domain.length
        # the residual (W/width) an error of atol in one cell makes over a check interval; 0: a solver without atol
        self.atol_floor = atol / (float(interrupts) * self.scale) if atol > 0 else 0.0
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
            if mismatch < self.tol:  # (the level stands: an open cell's checks count only then, observe)
                self.stationary = True
                raise FinishedSimulation(
                    f"stationary: outflow equals inflow (outflow {outflow:.6g} m2/s, inflow W = {inflow:.6g} m2/s, "
                    f"relative difference {mismatch:.1e}; speed {self.speed:.1e} of W/width, dh/dt uniform to "
                    f"{self.spread:.1e}, tolerance {self.tol:g}) for {self.confirm} intervals since "
                    f"t = {self.steady_time:g} s"
                )
            # An open cell ends stationary: a standing level whose outflow is not yet the inflow is a passing
            # state (the mass balance does not let it last), not the end: count anew.
            self.reached = False
            self._streak = 0
            self.steady_time = None
        if not self.reached and self.regime is not None and self.regime.final:
            raise FinishedSimulation(f"{self.regime.detail}; not steady (tolerance {self.tol:g})")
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
            self._classify(t, rate)
            # an open cell's checks count only with the level standing too (it ends stationary)
            if self.spread < self.tol and (not self.open or abs(self.speed) < self.tol):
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

    def _classify(self, t: float, rate: np.ndarray) -> None:
        """Add this check to the series and name the state (:func:`classify_regime`)."""
        bare = int(np.count_nonzero(rate < self.IDLE_SHARE * self.scale))
        if self._series and bare - self._series[-1][3] >= max(REOPEN_SHARE * rate.size, REOPEN_CELLS):
            # one avalanche spreads over a few checks: it counts once, a cycle is many checks long
            if len(self._series) - self._opened_at >= MIN_WINDOW:
                self.reopened.append(t)
                self._opened_at = len(self._series)
        self._series.append((t, self.spread, self.speed, bare))
        if self.spread < self.tol:
            self.regime = None  # on the way to the steady checks in a row
            return
        # every CLASSIFY_EVERY-th check (a few ms each on a full window), and at once when a crater reopened or
        # the floor was just covered: a run still filling spent 10 times its stepping here (Z0 = 10 m, nx 40)
        changed = bool(self.reopened and self.reopened[-1] == t) or (bare == 0 and self._series[-2:-1] != []
                                                                     and self._series[-2][3] > 0)  # fmt: skip
        if not changed and len(self._series) % self.CLASSIFY_EVERY and self.regime is not None:
            return
        window = np.array(self._series[-MAX_WINDOW:], dtype=float)
        self.regime = classify_regime(
            window[:, 0],
            window[:, 1],
            window[:, 2],
            window[:, 3],
            self.tol,
            self.t_end,
            self.t_fill,
            self.reopened,
            self.atol_floor,
        )

    def status(self) -> str:
        """The state and the estimated time of the steady state, for the progress line ("" when unknown)."""
        regime = self.regime
        if self.reached or regime is None:
            return ""
        if math.isinf(regime.eta):
            return f"{regime.name}, not steady by this trend"
        if regime.name == "filling":  # a lower bound: the closed form's pour, or the idle cells' trend
            return f"{regime.name}, steady not before t ~ {regime.eta:.3g} s"
        return f"{regime.name}, steady at t ~ {regime.eta:.3g} s"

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
