r"""The quasi-static limit ``dynamics.mobility = "inf"``: the heap's growth as a critical-state problem, compiled.

As ``D -> infinity`` the flow law ``q = D max(0, s - g/delta) phi(h)`` (docs/model.md, "The quasi-static
limit") lets no face be steeper than critical: the height lies in
``K(g) = {h : h_{f-1} - h_f <= c_f = dx g_f / delta(e_f) on every face f with h_{f-1} > 0}``
and grows as Prigozhin's evolutionary variational inequality ``(dh/dt - S, k - h) >= 0`` for all
``k in K(g)``.  One step ``t -> t + tau`` (implicit Euler, :func:`quasi_static_step`):

1. ``w = h_n + tau S`` (a point source: ``tau W_side / dx`` into cell 0; a funnel's radius R: the share of
   ``tau W_side / R`` that lands on each cell);
2. ``e, g`` on the faces: the transient scheme's discrete steady state for the slopes of the iterate
   (:func:`march_faces`; the energy relaxes at ``v / delta``, 10^2 per second, the heap over 10^3 s),
   the forward march of :meth:`heapflow.model.processes.EnergyJumpRelaxation.steady_march` and
   :meth:`~heapflow.model.processes.EnergyJumpClosure.steady_march` (with ``beta = 0`` those of the
   constant jump law): ``e_f - k e_f / delta(e_f) = e_{f-1} + (dx/2)[(r-1) e_{f-1}/delta(e_{f-1}) +
   r (s_{f-1} + s_f)]``, ``k = dx (r-1)/2``, and ``g_f = g_{f-1} + (dx/2) Gamma [(u - e_f)/delta(e_f) +
   (u - e_{f-1})/delta(e_{f-1})]``, from ``e_0 = e_in``, ``g_0 = 0``; with a funnel's radius the energy
   march is :meth:`~heapflow.model.processes.LandingZoneRelaxation.steady_march`'s (grains land with
   ``e_in`` over ``0 <= xi < R``);
3. ``h_{n+1} = argmin_{h in K(g)} ||h - w||^2``, the L2 projection (:func:`critical_projection`): with
   ``C_i = sum_{f <= i} c_f`` and ``y = h + C`` the constraint says ``y`` is nondecreasing, so the
   projection is the isotonic regression of ``w + C`` (:func:`isotonic_fit`, pool-adjacent-violators,
   O(n), and exact in mass: a pooled block keeps its sum).  A bare prefix ``[0, b)`` (a crater whose
   floor has no grains: there ``c_f < 0``) gives its grains to cell ``b``; ``b`` is the smallest start
   for which ``h_b >= 0``, found by galloping and bisection from the last step's;
4. 2 and 3 again (Picard on the quasi-variational inequality: ``K`` depends on ``h`` through ``e``)
   until the iterate changes by less than :data:`PICARD_SHARE` of the step's tolerance.  Two things make
   this converge in a few passes at every nx (measured 5 to 6 passes a step, lead-beads, nx 100 to 3200):
   on the faces inside a pooled block the march takes the slope to be the critical slope itself, solved
   face by face (the active set of the last projection); and the iterate is mixed by Anderson's method of
   depth one.  Without them the plain iteration contracts by only 0.45 to 0.8 a pass, its slowest mode
   the crater's wall at the bare prefix, ``s_b = -h_b / dx``, and on the side pour's long block not at all.

:func:`advance` steps to a time with the step controlled by step doubling: one step of ``tau`` against
two of ``tau / 2``, their difference (the local error of the first-order step, in bdf2's error norm
``numerics.error_norm`` of ``atol + rtol max(|h_n|, |h_{n+1}|)``, :mod:`heapflow.numerics.norms`) at most 1,
the next step ``tau min(2, max(0.2, 0.9 err^(-1/2)))``; the two half steps are kept.  Once the heap translates, the
step is exact (``y`` is constant: ``h_{f-1} - h_f = c_f`` on every face), the error vanishes and the step
grows to ``max_step``.

:class:`ReferenceCriticalState` is the same step in plain numpy from the model's own processes (the
prefix by a linear scan), against which a test checks the compiled one.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from ..model.jit import jit
from ..model.processes import footprint_share, jump_length_at, solve_jump_balance
from .norms import scaled_norm

if TYPE_CHECKING:
    from numpy.typing import NDArray

    from ..model import HeapModel

__all__ = [
    "COUNTERS",
    "MAX_PICARD",
    "MAX_STEPS",
    "OK",
    "PICARD_SHARE",
    "STATUS",
    "STEP_TOO_SMALL",
    "CriticalStateParams",
    "ReferenceCriticalState",
    "advance",
    "critical_projection",
    "discrete_steady_state",
    "isotonic_fit",
    "march_faces",
    "new_counts",
    "new_loop",
    "quasi_static_step",
]

OK, STEP_TOO_SMALL, MAX_STEPS = 0, 1, 3
STATUS = {OK: "ok", STEP_TOO_SMALL: "step size too small", MAX_STEPS: "numerics.max_steps reached"}

#: Picard passes of one step at most; a step that has not settled by then is rejected (its next try a quarter).
#: The slowest mode is a funnel's crater wall (the bare prefix's edge b), which a pass moves by only 1 to 3
#: cells: glass-beads needs 10 to 15 passes a step at nx = 200 to 6400, a few steps more.  With 30 the few
#: steps that need more failed (1 at nx = 200, 8 at 3200), each failure costing its 90 passes, a quarter step
#: and the steps after it, so a doubling cost 2.7 to 4.3 times the previous; with 100 none fails there and the
#: steps stay 38 to 42 (measured, experiments/quasi_static_limit.py).  A step that does not converge (a state
#: that keeps jumping between active sets) is still refused after a bounded effort.
MAX_PICARD = 100
#: The Picard iteration stops when the iterate changes by less than this share of the step's tolerance,
#: in the step control's norm (weighted RMS of ``atol + rtol |h|``): converging superlinearly (Anderson),
#: its error is then well below a tenth of what the step allows.
PICARD_SHARE = 0.1

#: The counters of :func:`advance`, in the order of its ``counts`` array.
COUNTERS = ("steps", "error_rejections", "picard_failures", "projections", "isotonic_fits")


def new_loop(t: float, first_step: float, n: int) -> NDArray[np.float64]:
    """The loop record of :func:`advance`: ``[t, step, bare prefix, dh/dt on the n cells (0)]``."""
    return np.concatenate(([t, first_step, 0.0], np.zeros(n)))


def new_counts() -> NDArray[np.int64]:
    """A zeroed counts array for :func:`advance` (:data:`COUNTERS`)."""
    return np.zeros(len(COUNTERS), dtype=np.int64)


class CriticalStateParams(NamedTuple):
    """The quasi-static model's numbers: the grid, the energy and closure laws, the inflow and the source."""

    dx: float
    restitution: float
    trap_energy: float
    jump_length: float  # delta_0
    jump_growth: float  # beta: delta(e) = delta_0 + beta max(e, 0); 0 for the constant jump law
    gamma: float
    drop_height: float
    fixed_funnel: bool  # e_in = max(Z0 - h_0, 0), else Z0
    side_flux: float  # W_side (m2/s)
    radius: float  # the funnel's footprint 0 <= xi < R, where grains land with e_in (0: a point source)
    weights: Any  # the source's share of each cell per unit length (1/m): W_side weights = dh/dt's source

    @classmethod
    def from_model(cls, model: HeapModel) -> CriticalStateParams:
        """The numbers of a heapflow model (walls; see :func:`unsupported`)."""
        en, cl = model.energy, model.closure
        n, dx = model.domain.n, model.domain.dx
        if model.source.name == "point_source":  # the flux through face 0 lands in cell 0
            weights = np.zeros(n)
            weights[0] = 1.0 / dx
        else:
            weights = np.asarray(model.source.weights(n, dx), dtype=float)
        return cls(
            dx=float(model.domain.dx),
            restitution=float(en.restitution),
            trap_energy=float(cl.trap_energy),
            jump_length=float(en.jump_length),
            jump_growth=float(getattr(en, "jump_growth", 0.0)),
            gamma=float(cl.gamma),
            drop_height=float(model.inflow.drop_height),
            fixed_funnel=model.inflow.name == "fixed_funnel",
            side_flux=float(model.source.flux),
            radius=float(getattr(en, "radius", 0.0)),
            weights=weights,
        )


def unsupported(model: HeapModel) -> tuple[str, str]:
    """The scene key of what of ``model`` the quasi-static solver does not build, and why (one line), or
    ``("", "")``: an open edge."""
    if model.edge.name != "wall":
        return "cell.boundary", (
            'got "open": the outflow over an open edge is not built in the quasi-static solver '
            '(dynamics.mobility = inf); allowed with it: "walls" (or a finite dynamics.mobility)'
        )
    return "", ""


_share = jit(footprint_share)
_jump = jit(jump_length_at)
_balance = jit(solve_jump_balance)


@jit
def inflow_energy(p, h):  # pragma: no cover - compiled
    """``e_in``: ``Z0`` for a tracking funnel, ``max(Z0 - h_0, 0)`` for a fixed one."""
    if p.fixed_funnel:
        return max(p.drop_height - h[0], 0.0)
    return p.drop_height


@jit
def march_faces(p, h, active, s, e, g, crit):  # pragma: no cover - compiled
    """Face slopes ``s`` (faces 0..N), and on faces 1..N the energy ``e``, the slope variable ``g`` and the
    critical slope ``crit = g / delta(e)`` of the discrete steady (T1), (T2) (the module's step 2).

    ``s_0 = 0``; ``s_f = (h_{f-1} - h_f) / dx`` on a face that is not ``active`` (``active[f-1] == 0``);
    on an active face (one inside a pooled block of the projection, where the surface is critical) ``s_f``
    is the critical slope itself, ``s_f = crit_f(s_f)``, solved face by face in the march (a fixed point
    that contracts by ``O(dx^2 Gamma r / delta^2)``: a few iterations to round-off); the wall face is
    extrapolated, ``s_N = 2 s_{N-1} - s_{N-2}``."""
    n = h.size
    dx = p.dx
    r, u, d0, beta, gam = p.restitution, p.trap_energy, p.jump_length, p.jump_growth, p.gamma
    s[0] = 0.0
    for f in range(1, n):
        s[f] = (h[f - 1] - h[f]) / dx
    e_in = inflow_energy(p, h)
    prev = e_in
    k = 0.5 * dx * (r - 1.0)
    d_prev = _jump(prev, d0, beta)
    src_prev = gam * (u - prev) / d_prev
    energy_prev = (r - 1.0) * prev / d_prev  # + r s_0 = 0
    mix_prev = -0.5 * energy_prev  # the landing zone's (e_in - e) / xi at the source, its regular limit
    g_run = 0.0
    for j in range(n):
        if j == n - 1:
            s[n] = 2.0 * s[n - 1] - s[n - 2] if n >= 3 else s[n - 1]
        xi = (j + 1) * dx
        share = _share(j, dx, p.radius) if p.radius > 0.0 else 0.0
        a = 0.5 * dx * share / xi
        base = prev + 0.5 * dx * (energy_prev + share * (mix_prev + e_in / xi))
        critical = j < n - 1 and active[j] != 0
        for _ in range(50 if critical else 1):
            cur = _balance((base + 0.5 * dx * r * s[j + 1]) / (1.0 + a), k / (1.0 + a), d0, beta)
            d_cur = _jump(cur, d0, beta)
            src = gam * (u - cur) / d_cur
            g_new = g_run + 0.5 * dx * (src + src_prev)
            if not critical:
                break
            slope = g_new / d_cur
            done = abs(slope - s[j + 1]) <= 1e-15 * (abs(slope) + 1e-300)
            s[j + 1] = slope
            if done:
                break
        g_run = g_new
        e[j] = cur
        g[j] = g_run
        crit[j] = g_run / d_cur
        energy_prev = (r - 1.0) * cur / d_cur + r * s[j + 1]
        mix_prev = (e_in - cur) / xi
        prev, d_prev, src_prev = cur, d_cur, src


@jit
def isotonic_fit(y, start, out, val, cnt):  # pragma: no cover - compiled
    """``out[start:]`` <- the nondecreasing least-squares fit of ``y[start:]`` (pool-adjacent-violators, O(n));
    ``val``, ``cnt`` are work arrays of ``y``'s size.  Returns ``out[start]``."""
    k = -1
    for i in range(start, y.size):
        k += 1
        val[k] = y[i]
        cnt[k] = 1
        while k > 0 and val[k - 1] > val[k]:
            total = val[k - 1] * cnt[k - 1] + val[k] * cnt[k]
            cnt[k - 1] += cnt[k]
            val[k - 1] = total / cnt[k - 1]
            k -= 1
    i = start
    for j in range(k + 1):
        for _ in range(cnt[j]):
            out[i] = val[j]
            i += 1
    return out[start]


@jit
def _trial(w, cum, prefix, b, y, out, val, cnt):  # pragma: no cover - compiled
    """The projection with the bare prefix ``[0, b)``: its grains to cell b; returns ``h_b``."""
    for i in range(b, w.size):
        y[i] = w[i] + cum[i]
    y[b] += prefix[b]
    return isotonic_fit(y, b, out, val, cnt) - cum[b]


@jit
def critical_projection(w, c, b0, h, active, cum, prefix, y, val, cnt):  # pragma: no cover - compiled
    """``h`` <- the L2 projection of ``w`` (cells 0..N-1) onto ``K``, face limits ``c`` on faces 1..N-1;
    ``active[f-1]`` <- 1 on the faces where the limit holds with equality (inside a pooled block), else 0.

    The bare prefix ``[0, b)`` is the smallest for which ``h_b >= 0`` (searched from ``b0``, the last
    step's: galloping, then bisection); ``cum``, ``prefix``, ``y``, ``val``, ``cnt`` are work arrays.
    Returns ``(b, isotonic fits)``."""
    n = w.size
    cum[0] = 0.0
    for i in range(1, n):
        cum[i] = cum[i - 1] + c[i - 1]
    prefix[0] = 0.0
    for i in range(n):
        prefix[i + 1] = prefix[i] + w[i]
    b = min(max(b0, 0), n - 1)
    fits = 1
    if _trial(w, cum, prefix, b, y, h, val, cnt) < 0.0:  # the bare prefix grew: search up
        lo, step = b, 1
        hi = min(b + step, n - 1)
        fits += 1
        while hi < n - 1 and _trial(w, cum, prefix, hi, y, h, val, cnt) < 0.0:
            lo = hi
            step *= 2
            hi = min(b + step, n - 1)
            fits += 1
    else:  # it may have shrunk: search down
        hi, step, lo = b, 1, -1
        while hi > 0:
            cand = max(hi - step, 0)
            fits += 1
            if _trial(w, cum, prefix, cand, y, h, val, cnt) < 0.0:
                lo = cand
                break
            hi = cand
            step *= 2
    while hi - lo > 1:  # _trial(lo) < 0 (or lo = -1), _trial(hi) >= 0
        mid = (lo + hi) // 2
        fits += 1
        if _trial(w, cum, prefix, mid, y, h, val, cnt) < 0.0:
            lo = mid
        else:
            hi = mid
    b = hi
    fits += 1
    _trial(w, cum, prefix, b, y, h, val, cnt)
    for f in range(1, n):
        active[f - 1] = 1 if f - 1 >= b and h[f - 1] == h[f] else 0
    for i in range(b):
        h[i] = 0.0
    for i in range(b, n):
        h[i] = h[i] - cum[i]
    return b, fits


class _Work(NamedTuple):
    w: Any
    c: Any
    active: Any
    s: Any
    e: Any
    g: Any
    crit: Any
    cum: Any
    prefix: Any
    y: Any
    val: Any
    cnt: Any
    it: Any
    r_prev: Any
    g_prev: Any


@jit
def _work(n):  # pragma: no cover - compiled
    return _Work(
        np.empty(n),
        np.empty(max(n - 1, 1)),
        np.zeros(max(n - 1, 1), dtype=np.uint8),
        np.empty(n + 1),
        np.empty(n),
        np.empty(n),
        np.empty(n),
        np.empty(n),
        np.empty(n + 1),
        np.empty(n),
        np.empty(n),
        np.empty(n, dtype=np.int64),
        np.empty(n),
        np.empty(n),
        np.empty(n),
    )


@jit
def _step(p, h0, guess, tau, b0, rtol, atol, passes, out, ws, counts):  # pragma: no cover - compiled
    """One step from ``h0`` into ``out``, the faces of the first pass from ``guess`` (see
    :func:`quasi_static_step`); returns ``(b, converged)``.

    The fixed point ``x = G(x)``, ``G`` the march and the projection, by Anderson's mixing of depth one:
    ``x_{k+1} = G(x_k) - gamma_k (G(x_k) - G(x_{k-1}))``, ``gamma_k = r_k.(r_k - r_{k-1}) / |r_k - r_{k-1}|^2``,
    ``r_k = G(x_k) - x_k``.  The mixed iterate only feeds the faces: what a step returns is always a
    projection ``G(x_k)``, inside ``K`` and exact in mass."""
    n = h0.size
    for i in range(n):
        ws.w[i] = h0[i]
        ws.it[i] = guess[i]
    for i in range(n):
        ws.w[i] += tau * p.side_flux * p.weights[i]
    b = b0
    converged = False
    ws.active[:] = 0  # the first pass: the slopes of the guess
    for k in range(passes):
        march_faces(p, ws.it, ws.active, ws.s, ws.e, ws.g, ws.crit)
        for f in range(n - 1):
            ws.c[f] = p.dx * ws.crit[f]  # the limit on face f + 1
        b, fits = critical_projection(ws.w, ws.c, b, out, ws.active, ws.cum, ws.prefix, ws.y, ws.val, ws.cnt)
        counts[3] += 1
        counts[4] += fits
        change = _rms(out, ws.it, ws.it, rtol, atol)
        if k > 0 and change <= PICARD_SHARE:
            converged = True
            break
        num, den = 0.0, 0.0
        for i in range(n):
            r = out[i] - ws.it[i]
            if k > 0:
                dr = r - ws.r_prev[i]
                num += r * dr
                den += dr * dr
            ws.r_prev[i] = r
        gam = num / den if den > 0.0 else 0.0
        for i in range(n):
            mixed = out[i] - gam * (out[i] - ws.g_prev[i]) if k > 0 else out[i]
            ws.g_prev[i] = out[i]
            ws.it[i] = mixed
    return b, converged


@jit
def quasi_static_step(p, h0, tau, b0, rtol, atol, passes, out):  # pragma: no cover - compiled
    """``out`` <- ``h`` at ``t + tau`` from ``h0``: the module's steps 1 to 4, at most ``passes`` projections.

    Returns ``(b, converged, projections)``: the bare prefix, whether Picard settled, and the passes."""
    counts = np.zeros(5, dtype=np.int64)
    b, converged = _step(p, h0, h0, tau, b0, rtol, atol, passes, out, _work(h0.size), counts)
    return b, converged, counts[3]


@jit
def _rms(a, b, h0, rtol, atol):  # pragma: no cover - compiled
    total = 0.0
    for i in range(a.size):
        sc = atol + rtol * max(abs(h0[i]), abs(b[i]))
        total += ((a[i] - b[i]) / sc) ** 2
    return math.sqrt(total / a.size)


@jit
def _difference(a, b, h0, rtol, atol, norm, out):  # pragma: no cover - compiled
    """``a - b`` (written into ``out``) in the error norm ``norm`` (:mod:`heapflow.numerics.norms`) of
    ``atol + rtol max(|h0|, |b|)``."""
    for i in range(a.size):
        out[i] = a[i] - b[i]
    return scaled_norm(out, h0, b, rtol, atol, norm)


@jit
def advance(state, t_end, p, rtol, atol, max_step, max_steps, loop, counts, norm):  # pragma: no cover - compiled
    """Step ``state = (h, e, g)`` from ``loop[0]`` (t) to ``t_end``, the step ``loop[1]`` controlled by step
    doubling (module text), the prefix ``loop[2]`` carried on, and ``loop[3:]`` the last step's ``dh/dt``
    (:func:`new_loop`), from which the first Picard pass of a step predicts ``h``; e and g end as
    :func:`march_faces` of h.

    ``counts`` (:data:`COUNTERS`) accumulates; at ``counts[0] >= max_steps`` returns :data:`MAX_STEPS`.
    ``norm``: the code of the step error's norm (:data:`heapflow.numerics.norms.NORMS`)."""
    h = state[0]
    n = h.size
    ws = _work(n)
    big = np.empty(n)
    half = np.empty(n)
    full = np.empty(n)
    guess = np.empty(n)
    rate = loop[3:]  # dh/dt of the last step: the predictor of the first Picard pass
    t, tau, b = loop[0], loop[1], int(loop[2])
    status = OK
    while t < t_end:
        if counts[0] >= max_steps:
            status = MAX_STEPS
            break
        tau = min(tau, max_step)
        last = t_end - t <= tau * (1.0 + 1e-9)
        step = t_end - t if last else tau
        if step <= 1e-12 * max(1.0, abs(t)):
            status = STEP_TOO_SMALL
            break
        for i in range(n):
            guess[i] = h[i] + step * rate[i]
        _, ok1 = _step(p, h, guess, step, b, rtol, atol, MAX_PICARD, big, ws, counts)
        for i in range(n):
            guess[i] = h[i] + 0.5 * step * rate[i]
        bh, ok2 = _step(p, h, guess, 0.5 * step, b, rtol, atol, MAX_PICARD, half, ws, counts)
        for i in range(n):
            guess[i] = half[i] + 0.5 * step * rate[i]
        b2, ok3 = _step(p, half, guess, 0.5 * step, bh, rtol, atol, MAX_PICARD, full, ws, counts)
        if not (ok1 and ok2 and ok3):
            counts[2] += 1
            tau = 0.25 * step
            continue
        err = _difference(big, full, h, rtol, atol, norm, guess)  # guess is set anew before the next step
        if err <= 1.0:
            for i in range(n):
                rate[i] = (full[i] - h[i]) / step
                h[i] = full[i]
            t = t_end if last else t + step
            b = b2
            counts[0] += 1
            grow = 2.0 if err < (0.9 / 2.0) ** 2 else 0.9 / math.sqrt(err)
            if not (last and step < tau):  # a last step cut short to land on t_end leaves tau as it was
                tau = step * grow
        else:
            counts[1] += 1
            tau = step * max(0.2, 0.9 / math.sqrt(err))
    ws.active[:] = 0
    march_faces(p, h, ws.active, ws.s, ws.e, ws.g, ws.crit)
    for j in range(n):
        state[1, j] = ws.e[j]
        state[2, j] = ws.g[j]
    loop[0], loop[1], loop[2] = t, tau, float(b)
    return status


def discrete_steady_state(model: HeapModel) -> NDArray[np.float64]:
    """The quasi-static solver's translating state ``(h, e, g)`` of ``model`` (walls), ``h_0 = 0``, in O(n).

    Once every face flows, ``y = h + C`` is constant (module text): ``h_{f-1} - h_f = c_f = dx g_f / delta(e_f)``
    on faces 1..N-1, with ``e``, ``g`` the march of the slopes that are the critical slopes themselves
    (:func:`march_faces` with every face active, solved face by face).  So ``h_i = -dx sum_{f <= i} crit_f``;
    ``e`` and ``g`` are then the march of these heights, as :func:`advance` leaves them.  This is the state the
    time-stepped limit reaches (the step is exact there), without the transient: what
    ``heapflow steady --model transient`` returns at ``dynamics.mobility = inf``."""
    p = CriticalStateParams.from_model(model)
    n = model.domain.n
    ws = _work(n)
    h = np.zeros(n)
    ws.active[:] = 1
    march_faces(p, h, ws.active, ws.s, ws.e, ws.g, ws.crit)
    h[1:] = -p.dx * np.cumsum(ws.crit[: n - 1])
    ws.active[:] = 0
    march_faces(p, h, ws.active, ws.s, ws.e, ws.g, ws.crit)
    return np.stack((h, np.array(ws.e), np.array(ws.g)))


# --------------------------------------------------------------------------
# the readable numpy reference
# --------------------------------------------------------------------------


def _isotonic(y: NDArray[np.float64]) -> NDArray[np.float64]:
    """The nondecreasing least-squares fit of ``y`` (pool-adjacent-violators on lists)."""
    blocks: list[list[float]] = []  # [mean, count]
    for v in y:
        blocks.append([float(v), 1.0])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            m2, c2 = blocks.pop()
            m1, c1 = blocks[-1]
            blocks[-1] = [(m1 * c1 + m2 * c2) / (c1 + c2), c1 + c2]
    return np.concatenate([np.full(int(c), m) for m, c in blocks])


class ReferenceCriticalState:
    """The quasi-static step in numpy, from a :class:`~heapflow.model.HeapModel`'s own processes.

    The faces are :meth:`HeapModel.steady_faces` and :meth:`closure.critical_slope
    <heapflow.model.processes.SlopeClosure.critical_slope>`, the critical slopes on the active faces found by
    iterating the whole march (not face by face); the projection tries the bare prefixes ``b = 0, 1, ...``
    in turn (no galloping) and keeps the first with ``h_b >= 0``.
    """

    def __init__(self, model: HeapModel) -> None:
        self.model = model

    def faces(
        self, h: NDArray[np.float64], active: NDArray[np.bool_] | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """``e``, ``g`` and the critical slope on faces 1..N in steady balance with the slopes of ``h``, where
        on the ``active`` faces (1..N-1) the slope is the critical slope itself."""
        model = self.model
        slopes, _ = model.face_slopes(h, np.zeros_like(h))
        on = np.zeros(h.size + 1, dtype=bool)
        if active is not None:
            on[1:-1] = active
        e_in = model.inflow.inflow(h, 0.0)
        for _ in range(10 * h.size + 50):
            if h.size >= 3:  # the wall face, as the march extrapolates it
                slopes[-1] = 2 * slopes[-2] - slopes[-3]
            e, g = model.steady_faces(slopes, e_in)
            crit = model.closure.critical_slope(e, g)
            change = np.abs(crit[:-1] - slopes[1:-1])[on[1:-1]]
            slopes[1:-1] = np.where(on[1:-1], crit[:-1], slopes[1:-1])
            if not change.size or change.max() <= 1e-15 * np.abs(crit).max():
                break
        return e, g, crit

    def project(
        self, w: NDArray[np.float64], c: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], int, NDArray[np.bool_]]:
        """The L2 projection of ``w`` onto ``K`` for face limits ``c`` (faces 1..N-1), its bare prefix, and the
        faces where the limit holds with equality."""
        cum = np.concatenate(([0.0], np.cumsum(c)))
        for b in range(w.size):
            y = w[b:] + cum[b:]
            y[0] += w[:b].sum()
            fit = _isotonic(y)
            if fit[0] - cum[b] >= 0.0 or b == w.size - 1:
                active = np.concatenate((np.zeros(b, dtype=bool), fit[:-1] == fit[1:]))
                return np.concatenate((np.zeros(b), fit - cum[b:])), b, active
        raise AssertionError("unreachable")  # pragma: no cover

    def step(
        self, h0: NDArray[np.float64], tau: float, passes: int, rtol: float = 0.0, atol: float = 0.0
    ) -> NDArray[np.float64]:
        """``h`` at ``t + tau`` after at most ``passes`` projections, Anderson-mixed as the compiled step; it stops
        when a pass changes ``h`` by at most :data:`PICARD_SHARE` in the RMS norm of ``atol + rtol |h|``
        (never with the default 0, 0)."""
        dx = self.model.domain.dx
        n, source = self.model.domain.n, self.model.source
        w = np.array(h0, dtype=float) + tau * source.cell_rate(n, dx)
        w[0] += tau * source.face_flux / dx
        x = np.array(h0, dtype=float)
        active = None
        r_prev = g_prev = np.zeros_like(x)
        for k in range(passes):
            _, _, crit = self.faces(x, active)
            gx, _, active = self.project(w, dx * crit[:-1])
            r = gx - x
            scale = atol + rtol * np.maximum(np.abs(gx), np.abs(x))
            with np.errstate(divide="ignore", invalid="ignore"):
                if k > 0 and np.sqrt(np.mean((r / scale) ** 2)) <= PICARD_SHARE:
                    return gx
            gam = 0.0
            if k > 0:
                dr = r - r_prev
                den = float(dr @ dr)
                gam = float(r @ dr) / den if den > 0 else 0.0
            x = gx - gam * (gx - g_prev) if k > 0 else gx
            r_prev, g_prev = r, gx
        return gx
