r"""The transient model's translating state of a scene, solved directly (no time stepping): :func:`translating_state`.

After its transient a run's heap rises rigidly, ``h(x, t) = H(x) + c t`` with the energy and
the critical slope stationary (walls: ``c = W / L``), or stands still with the outflow equal
to the inflow (an open edge: ``c = 0``).  That state is a fixed point of the model's own
discrete equations in the co-moving frame, found by
:func:`heapflow.numerics.fixed_point.solve_translating` (pseudo-transient continuation, Newton
in the end) from a start within its reach, tried in this order:

1. the discrete march (:func:`_start`): the face fluxes of the translating state are known
   before its shape (:func:`face_fluxes`), so the flow law inverted gives the slopes from the
   critical slope, and the energy and critical slope march downstream in balance with them;
2. a given start (a sweep's neighbouring member's state);
3. the scene's steady profile (closed form, energy law or funnel model);
4. continuation in the mobility, from ``D / 10^8`` up by factors of 10 (:func:`_continued`);
5. continuation in time: the transient integrated by the run's own BDF2 loop to 1, 2, 4, ...
   s, and Newton tried from each (:func:`_settled`; how an open cell's thin film near the
   source, a complementarity problem, is reached).

In the quasi-static limit (``dynamics.mobility = inf``) there is no flow law to invert and no Jacobian: the
state is the critical-state solver's own translating state, every face at its critical slope, marched in O(n)
(:func:`heapflow.numerics.critical_state.discrete_steady_state`, :func:`_quasi_static`); an open edge is
refused there as by the solver.

Between walls the heights are lifted clear of the flow law's floor layer first (``H`` and
``H + const`` are one translating state only where no cell is near the bare floor).  The
linear stability of the fixed point (the co-moving Jacobian's leading eigenvalues,
translation's zero left out) says whether the transient settles on it; a state with an
eigenvalue of positive real part is reported as unstable, with that eigenvalue.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import xarray as xr

from ..io.netcdf import annotate, global_attributes
from ..model import HeapModel, steady_model
from ..model.finite_mobility import inverse_smooth_ramp
from ..numerics.bdf2 import OK, integrate, new_counts, new_loop_state, workspace
from ..numerics.critical_state import discrete_steady_state, unsupported
from ..numerics.fixed_point import FixedPoint, co_moving_jacobian, leading_eigenvalues, solve_translating
from ..numerics.jacobian import HALF_BAND, band_limits
from ..numerics.norms import norm_code
from ..scene import OutputSize, SceneError, check_resources

if TYPE_CHECKING:
    from ..scene import Scene

__all__ = ["TranslatingState", "face_fluxes", "refuse", "solve_scene", "stability_text", "translating_state"]

#: Leading eigenvalues reported.
MODES = 4
#: Continuation steps in the mobility (a factor 10 each) before giving up.
CONTINUATION = 8
#: Growth rates within this fraction of the Jacobian's largest entry of 0 count as 0 (its rounding and the
#: differences' error put the eigenvalues no closer than that).
NEUTRAL = 1e-9
#: The continuation in time goes no further than this (s): an open edge's film is stationary after
#: about 100 s; a transient that has not come close by then (an unstable state) will not.
SETTLE_UNTIL = 256.0
#: Pseudo steps an attempt may take before the next globalisation is tried.
ATTEMPT = 60


@dataclass(frozen=True)
class TranslatingState:
    """The fixed point of a scene's transient model and how it was found (:func:`solve_scene`)."""

    model: HeapModel
    state: np.ndarray  #: ``(h, e, g)`` on the computed cells; ``h`` the lifted absolute height
    speed: float  #: ``c`` (m/s): ``W / L`` with walls, 0 with an open edge
    fixed_point: FixedPoint
    how: tuple[str, ...]  #: the globalisation used, if any (continuation in the mobility, or in time)
    eigenvalues: np.ndarray | None  #: the leading eigenvalues (1/s), None if not asked for
    #: growth rates within this of 0 (1/s) are not told from 0: the Jacobian's size times 1e-9
    margin: float = 0.0

    @property
    def stable(self) -> bool | None:
        """Whether every mode decays (None without the check): the leading growth rate below ``-margin``."""
        if self.eigenvalues is None:
            return None
        return bool(self.eigenvalues.size == 0 or self.eigenvalues[0].real < -self.margin)

    @property
    def neutral(self) -> bool:
        """The leading growth rate is 0 within ``margin``: the linearisation does not decide."""
        return (
            self.eigenvalues is not None and self.eigenvalues.size > 0 and abs(self.eigenvalues[0].real) <= self.margin
        )


def refuse(scene: Scene) -> None:
    """Raise :class:`SceneError` for a scene that has no translating state (the automaton, a fixed funnel)."""
    if scene.engine != "pde":
        raise SceneError(
            "engine", f'got "{scene.engine}"; the translating state is the transient PDE model\'s: allowed "pde"'
        )
    if scene.source.funnel == "fixed":
        raise SceneError(
            "source.funnel",
            'got "fixed": the drop height falls as the heap rises, so there is no translating state; allowed '
            '"tracking" (a run with a fixed funnel ends when the heap reaches it)',
        )


def face_fluxes(model: HeapModel, speed: float) -> np.ndarray:
    """The flux through faces 0..N of the translating (``speed`` c) or stationary (``c = 0``) state,
    known before the shape: ``q_0`` the source's, ``q_f = q_{f-1} + (S_{f-1} - c) dx`` (``S`` the
    source's cell rate; walls: ``q_N = 0``, open: ``q_N = W`` the outflow)."""
    n, dx = model.domain.n, model.domain.dx
    gain = (np.asarray(model.source.cell_rate(n, dx), dtype=float) - speed) * dx
    return np.concatenate(([model.source.face_flux], model.source.face_flux + np.cumsum(gain)))


def _start(scene: Scene, model: HeapModel, speed: float, sweeps: int = 60) -> np.ndarray:
    """The first iterate: the discrete translating state marched with its fluxes known.

    Sweeps of ``s_f = g_f / delta + F^-1(q_f / D)`` (the flow law inverted on the inner faces,
    for the fluxes of :func:`face_fluxes`) and of the energy and critical slope marched
    downstream from the source in balance with those slopes (:meth:`HeapModel.steady_faces`,
    the processes' own discrete steady equations), from the far field's slope ``theta_c``
    everywhere, until the slopes change by less than 1e-12 of themselves (or ``sweeps``); the
    heights follow from the slopes (from the open edge's, where ``D F(2 h / dx - g / delta) =
    W``; lifted clear of the floor layer between walls).  Where the flow law's floor-layer step
    is 1 (the heap covers the floor) this is the discrete fixed point itself, to round-off
    (lead-beads: 7e-16 of the relief after 25 sweeps), and Newton only confirms it; where a thin
    film near the bare floor carries the flux (an open edge far from the source) it is not.
    """
    n, dx = model.domain.n, model.domain.dx
    flow = model.flow
    h = -steady_model(scene).theta_c * model.domain.centres  # the far field's slope everywhere
    q = face_fluxes(model, speed)
    e_in = model.inflow.inflow(h, 0.0)
    inverse = np.array([inverse_smooth_ramp(v / flow.mobility, flow.smoothing) for v in q[1:n]])
    s, _ = model.face_slopes(h, np.zeros(n))
    open_edge = scene.cell.boundary == "open"
    for _ in range(sweeps):
        previous = s
        e, g = model.steady_faces(s, e_in)
        g_flow = model.closure.referred(e, g)
        inner = g_flow[: n - 1] / flow.jump_length + inverse  # faces 1..N-1
        if open_edge:  # from the edge inward: 2 h_{N-1} / dx - g_{N-1} / delta = F^-1(W / D)
            last = (
                0.5
                * dx
                * (g_flow[n - 1] / flow.jump_length + inverse_smooth_ramp(q[n] / flow.mobility, flow.smoothing))
            )
            h = np.concatenate((last + dx * np.cumsum(inner[::-1])[::-1], [last]))
            h = np.maximum(h, 0.5 * flow.floor_layer)
        else:
            h = np.concatenate(([0.0], -dx * np.cumsum(inner)))
        s, _ = model.face_slopes(h, g_flow)
        if np.max(np.abs(s - previous)) <= 1e-12 * max(float(np.max(np.abs(s))), 1e-300):
            break
    e, g = model.steady_faces(s, e_in)
    return np.stack((h, e, g)) if open_edge else _lifted(model, np.stack((h, e, g)))


def _lifted(model: HeapModel, state: np.ndarray) -> np.ndarray:
    """``state`` with its heights moved up, clear of the flow law's floor layer: between walls ``H`` and
    ``H + const`` are one translating state only where no cell is near the bare floor."""
    h = state[0]
    relief = float(h.max() - h.min())
    out = np.array(state, dtype=float)
    out[0] = h - h.min() + max(relief, 100.0 * model.flow.floor_layer, 1e-3)
    return out


def _closed_form_start(scene: Scene, model: HeapModel) -> np.ndarray:
    """The scene's steady profile (closed form, energy law or funnel) lifted, ``e`` and ``g`` in balance."""
    h = np.asarray(steady_model(scene).solve(model.domain.centres)["height"], dtype=float)
    s, _ = model.face_slopes(h, np.zeros(model.domain.n))
    e, g = model.steady_faces(s, model.inflow.inflow(h, 0.0))
    return _lifted(model, np.stack((h, e, g)))


def _scales(scene: Scene, state: np.ndarray) -> np.ndarray:
    """One scale per field for the norms: the relief the heap can have (``theta_c L``), and the energy's
    and critical slope variable's size."""
    length = scene.cell.width
    height = max(float(np.ptp(state[0])), abs(steady_model(scene).theta_c) * length, 1e-3 * length)
    return np.array([height, max(float(np.max(np.abs(state[1]))), 1e-6), max(float(np.max(np.abs(state[2]))), 1e-6)])


def _plausible(scene: Scene, model: HeapModel, found: FixedPoint) -> FixedPoint:
    """``found`` unless it is a fixed point no heap has: not finite, or a slope steeper than ten times
    the steepest a heap of the model can have (``2 + |theta_c|``, the critical slope's range, plus the
    excess ``q / D <= W / D`` that carries the flux): a start that diverged can land on a frozen state
    of enormous heights whose rates are those of the translating state."""
    if not found.converged:
        return found
    h = found.state[0]
    steepest = float(np.max(np.abs(np.diff(h)))) / model.domain.dx if h.size > 1 else 0.0
    bound = 10.0 * (2.0 + abs(steady_model(scene).theta_c) + model.source_flux / model.flow.mobility)
    if np.all(np.isfinite(found.state)) and steepest <= bound:
        return found
    why = f"converged to a state no heap has (slope {steepest:.3g}, above {bound:.3g}): discarded"
    return found._replace(converged=False, message=why)


#: The Jacobian's band ``(kl, ku)`` (:func:`~heapflow.numerics.jacobian.band_limits`, probed once a solve: it is
#: the processes' and the same for every mobility of the continuation).
Band = tuple[int, int]


def _solve(
    scene: Scene, model: HeapModel, band: Band, start: np.ndarray, speed: float, scales: np.ndarray, tau: float
) -> FixedPoint:
    kl, ku = band
    found = solve_translating(model.compiled_params(), start, speed, kl, ku, scales, tau=tau, max_iterations=ATTEMPT)
    return _plausible(scene, model, found)


def _continued(
    scene: Scene, band: Band, first: np.ndarray, speed: float, scales: np.ndarray
) -> tuple[FixedPoint, list[float]]:
    """Continuation in the mobility: from ``D / 10^8`` (a slow flow, whose excess slope ``q / D`` lies far
    above the flow law's ramp: Newton converges from the march) up by factors of 10 to ``D``, each
    state the start of the next; the path taken, up to where it failed."""
    mobility = float(scene.dynamics.mobility)
    path: list[float] = []
    found: FixedPoint | None = None
    for k in range(CONTINUATION, -1, -1):
        d = mobility / 10.0**k
        softer = scene.with_overrides({"dynamics.mobility": d})
        trial = _solve(
            softer, HeapModel.from_scene(softer), band, first if found is None else found.state, speed, scales, 1e6
        )
        if trial.converged:
            path.append(d)
            found = trial
        elif found is not None:
            break
    if found is None:
        return _solve(scene, HeapModel.from_scene(scene), band, first, speed, scales, 1e6), []
    return found, path


def _settled(scene: Scene, model: HeapModel, band: Band, speed: float) -> tuple[FixedPoint, float]:
    """Continuation in time: the transient integrated from the empty cell (the compiled BDF2 loop of a
    run, at the scene's tolerances) to ``1, 2, 4, ...`` s, up to ``numerics.t_end`` or
    :data:`SETTLE_UNTIL`, and Newton tried from each; the time it took (inf: never)."""
    state = model.initial_state()
    nf, n = state.shape
    kl, ku = band
    ws = workspace(nf, n, min(HALF_BAND, nf * n - 1), kl, ku)
    loop, counts = new_loop_state(0.0, 1e-6), new_counts()
    numerics = scene.numerics
    closed = bool(model.edge.conserves_mass)
    params = model.compiled_params()
    t = 1.0
    found = FixedPoint(state, False, 0, math.inf, math.inf, "the transient was not integrated")
    while t <= min(numerics.t_end, SETTLE_UNTIL):
        status = integrate(
            state,
            t,
            params,
            numerics.rtol,
            numerics.atol,
            numerics.max_steps,
            closed,
            kl,
            ku,
            ws,
            loop,
            counts,
            float(model.source_flux),
            float(model.domain.dx),
            norm_code(numerics.error_norm),
            model.affine_energy_and_closure,
        )
        if status != OK:
            break
        trial = _lifted(model, state) if closed else state
        found = _plausible(
            scene,
            model,
            solve_translating(params, trial, speed, kl, ku, _scales(scene, trial), tau=1e6, max_iterations=15),
        )
        if found.converged:
            return found, t
        t *= 2.0
    return found, math.inf


#: The ``translating_solution`` and ``stability`` of the quasi-static limit's state (:func:`_quasi_static`).
QUASI_STATIC_SOLUTION = (
    "the quasi-static limit (dynamics.mobility = inf): every face at its critical slope, h_{f-1} - h_f = "
    "dx g_f / delta(e_f), e and g marched from the source (heapflow.numerics.critical_state.discrete_steady_state), "
    "the state the critical-state solver's run reaches"
)
QUASI_STATIC_STABILITY = (
    "not linearised: the quasi-static limit has no Jacobian; its run reaches this state from the empty cell "
    "(the projection's step is exact on it)"
)


def _quasi_static(scene: Scene, model: HeapModel, speed: float) -> TranslatingState:
    """The translating state at ``dynamics.mobility = inf``: the critical-state solver's, lifted as the others."""
    key, why = unsupported(model)
    if key:
        raise SceneError(key, why)
    state = _lifted(model, discrete_steady_state(model))
    found = FixedPoint(state, True, 0, 0.0, 0.0, QUASI_STATIC_SOLUTION)
    return TranslatingState(model, state, speed, found, (), None)


def solve_scene(scene: Scene, *, start: np.ndarray | None = None, stability: bool = True) -> TranslatingState:
    """The translating (or, with an open edge, stationary) state of ``scene``'s transient model.

    Newton from the march (:func:`_start`); where it fails, from ``start`` (a state ``(3, n)``,
    e.g. a neighbouring sweep member's: it reaches the states the march does not, such as an open
    edge's film, without the continuations), then from the closed form, then by continuation in
    the mobility (:func:`_continued`) and in time (:func:`_settled`).  Raises
    :class:`~heapflow.scene.SceneError` for a scene that has none (the automaton, a fixed
    funnel) and :class:`RuntimeError` when nothing converges.
    """
    refuse(scene)
    model = HeapModel.from_scene(scene)
    closed = bool(model.edge.conserves_mass)
    speed = model.source_flux / model.domain.length if closed else 0.0
    if math.isinf(scene.dynamics.mobility):
        return _quasi_static(scene, model, speed)
    given = None if start is None else np.array(start, dtype=float)
    if given is not None and given.shape != (3, model.domain.n):
        raise ValueError(f"start: shape {given.shape}, the model's state is {(3, model.domain.n)}")
    first = _start(scene, model, speed)
    scales = _scales(scene, first)
    how: list[str] = []
    tried: dict[str, str] = {}  # what each start ended with, for the error

    def attempt(name: str, result: FixedPoint) -> FixedPoint:
        tried.setdefault(name, result.message)
        return result

    band = band_limits(model)
    found = attempt("the march", _solve(scene, model, band, first, speed, scales, 1e6))
    if not found.converged and given is not None:  # a neighbour's state: where the march does not reach
        # from pseudo steps of 1 s: a state that is close but not within Newton's reach (an open film) is
        # first relaxed toward it
        found = attempt("the given start", _solve(scene, model, band, given, speed, _scales(scene, given), 1.0))
        if found.converged:
            how.append("started from the given state")
    if not found.converged and closed:
        closed_form = _closed_form_start(scene, model)
        found = attempt("the closed form", _solve(scene, model, band, closed_form, speed, scales, 1e6))
        if found.converged:
            how.append("started from the closed form")
    if not found.converged:
        found, path = _continued(scene, band, first, speed, scales)
        attempt("continuation in the mobility", found)
        if path:
            how.append(f"continued in dynamics.mobility through {', '.join(f'{d:g}' for d in path)} m2/s")
        if found.converged and path and path[-1] != float(scene.dynamics.mobility):
            found = attempt("the mobility's end", _solve(scene, model, band, found.state, speed, scales, 1e6))
    if not found.converged:
        found, settled = _settled(scene, model, band, speed)
        attempt("continuation in time", found)
        if found.converged:
            how.append(f"started from the transient integrated to t = {settled:g} s")
    if not found.converged:
        ended = "; ".join(f"{name}: {message}" for name, message in tried.items())
        raise RuntimeError(f"translating state of {scene.name!r}: no start converged ({ended})")
    eigenvalues = None
    margin = 0.0
    if stability:
        jacobian = co_moving_jacobian(model.compiled_params(), found.state, *band)
        eigenvalues = leading_eigenvalues(jacobian, 3, translation=closed, count=MODES)
        margin = NEUTRAL * float(np.max(np.abs(jacobian)))
    return TranslatingState(model, found.state, speed, found, tuple(how), eigenvalues, margin)


def stability_text(result: TranslatingState) -> str:
    """The ``stability`` attribute: "stable: ...", "unstable: ..." or "neutral: ...", with the leading mode."""
    values = result.eigenvalues
    if values is None:
        return "not checked"
    lead = values[0]
    if result.neutral:
        return (
            f"neutral: Re lambda = {lead.real:.3g} 1/s is 0 within the Jacobian's rounding ({result.margin:.1g} 1/s): "
            "a mode that neither grows nor decays, which the linearisation does not decide"
        )
    if result.stable:
        return (
            f"stable: every mode decays; the slowest at Re lambda = {lead.real:.4g} 1/s "
            f"(Im {abs(lead.imag):.4g} 1/s), relaxation time {-1.0 / lead.real:.4g} s"
        )
    kind = (
        f"a Hopf pair, Im lambda = +-{abs(lead.imag):.4g} 1/s: perturbations grow while they oscillate, period "
        f"{2.0 * math.pi / abs(lead.imag):.4g} s"
        if abs(lead.imag) > 0.0
        else "a real mode: perturbations grow monotonically"
    )
    return (
        f"unstable: Re lambda = {lead.real:.4g} 1/s > 0 ({kind}); the transient does not settle on this state, "
        "a run of the scene never becomes steady on it"
    )


def translating_state(scene: Scene, *, start: np.ndarray | None = None, stability: bool = True) -> xr.Dataset:
    """The steady co-moving shape of ``scene``'s transient model, solved directly, as a Dataset.

    The same ``steady_shape`` (``H(x) - mean(H)`` on the cell's grid) and ``translation_speed``
    as a run that reaches its steady state, with the ``energy`` and ``critical_slope`` fields on
    the cells, and how it was found: ``fixed_point_iterations``, ``fixed_point_residual`` (the
    largest co-moving rate left, over its field's scale, 1/s) and, with ``stability``, the
    leading eigenvalues of the co-moving Jacobian (``eigenvalue_real``, ``eigenvalue_imag`` over
    ``mode``) and the attribute ``stability`` ("stable: ..." or "unstable: ..." with the
    eigenvalue).  An open edge's state is stationary (speed 0).  The scene's
    ``analytic_theta_c`` and ``analytic_xi_plus`` are stored for fits, as in a run.
    """
    check_resources(scene, "steady", OutputSize(scene.numerics.nx, 6, "numerics.nx", what="cells"))
    result = solve_scene(scene, start=start, stability=stability)
    model, state = result.model, result.state
    grid = model.domain.grid
    fields = model.cell_fields(state, 0.0, ("height", "energy", "critical_slope"))
    height = fields["height"]
    data: dict[str, Any] = {
        "steady_shape": ("x", height - height.mean()),
        "energy": ("x", fields["energy"]),
        "critical_slope": ("x", fields["critical_slope"]),
        "translation_speed": result.speed,
        "fixed_point_iterations": np.int32(result.fixed_point.iterations),
        "fixed_point_residual": result.fixed_point.residual,
    }
    analytic = steady_model(scene)
    data["analytic_theta_c"] = analytic.theta_c
    data["analytic_xi_plus"] = analytic.xi_plus
    if result.eigenvalues is not None:
        data["eigenvalue_real"] = ("mode", result.eigenvalues.real)
        data["eigenvalue_imag"] = ("mode", result.eigenvalues.imag)
    ds = xr.Dataset(data, coords={"x": ("x", grid.x), "distance": ("x", grid.distance)})
    ds.attrs.update(global_attributes(scene, f"heapflow translating state: {scene.name}", "translating_state"))
    how = (
        "pseudo-transient continuation on the banded Jacobian (docs/model.md, 'The translating state solved directly')"
    )
    for step in result.how:
        how += f"; {step}"
    ds.attrs["translating_solution"] = f"{how}: {result.fixed_point.message}"
    ds.attrs["stability"] = stability_text(result)
    ds.attrs["steady_state_reached"] = {True: "yes", False: "no", None: "not checked"}[result.stable]
    if math.isinf(scene.dynamics.mobility):
        ds.attrs["translating_solution"] = QUASI_STATIC_SOLUTION
        ds.attrs["stability"] = QUASI_STATIC_STABILITY
        ds.attrs["steady_state_reached"] = "yes"
    ds.attrs["model_processes"] = ", ".join(model.process_names)
    return annotate(ds)
