r"""The paper's steady model, solved in closed form.

After dividing by the grains' weight ``m g`` every energy is a height.  With
the distance from the source ``x`` and the jump length ``delta``, the paper's
continuous model reads

.. math::

    \delta\,\frac{de}{dx} = (r-1)\,e + r\,\gamma, \qquad
    \delta\,\frac{d\gamma}{dx} = \Gamma\,(u - e), \qquad
    \gamma = -\delta\,\frac{dh}{dx},

with ``e(0) = Z0`` and ``gamma(0) = 0``.  Its fixed point is ``e = u``,
``gamma = gamma_inf = (1-r) u / r`` (the paper prints the opposite sign), so the
angle of repose is ``theta_c = (1-r) u / (r delta)``.  In ``s = x / delta`` the
deviations ``E = e - u``, ``G = gamma - gamma_inf`` obey ``dY/ds = L Y`` with

.. math::

    L = \begin{pmatrix} r-1 & r \\ -\Gamma & 0 \end{pmatrix}, \qquad
    \lambda_\pm = m \pm q, \quad m = \frac{r-1}{2}, \quad q^2 = m^2 - r\Gamma .

Since ``(L - m I)^2 = q^2 I``, any analytic function of ``L`` is
``F(L) = a_F I + b_F (L - m I)`` with ``a_F = (F(lambda_+) + F(lambda_-))/2`` and
``b_F = (F(lambda_+) - F(lambda_-)) / (2 q)``.  With ``F = exp(lambda s)`` this
gives ``Y(s)``; with ``F = (exp(lambda s) - 1)/lambda`` it gives ``int_0^s Y``,
hence the height ``h(s) = -gamma_inf s - int_0^s G`` (``h = 0`` at the source).
Both coefficients are entire functions of ``q^2``, so one formula covers real
eigenvalues, complex ones and the degenerate case; near ``q = 0`` the one
difference quotient that would cancel is summed as its Taylor series.
``docs/model.md`` has the derivation in full.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import special

from .processes import jump_length, jump_length_at

if TYPE_CHECKING:
    from numpy.typing import ArrayLike, NDArray

    from ..scene import Scene

__all__ = ["EnergyJumpModel", "FunnelModel", "SteadyModel", "steady_model"]

#: Decay lengths of the slower mode after which an integrated profile that has reached its fixed point
#: to the tolerances is continued as its far field (:meth:`EnergyJumpModel._integrate`): e^-60 = 9e-27.
FAR_FIELD_DECAYS = 60.0

#: Below this |q| s the difference quotient b of the integrated exponential is
#: summed as a series; there the direct quotient would lose up to
#: log10(1/(|q| s)) digits, and the series' first omitted term is below 1e-40.
_SERIES_BELOW = 1e-2
_SERIES_TERMS = 6


@dataclass(frozen=True)
class SteadyModel:
    """Closed-form solution of the paper's steady model.

    Parameters are the scene's names: ``restitution`` r, ``trap_energy`` u (m),
    ``jump_length`` delta (m), ``gamma`` Gamma, ``drop_height`` Z0 (m).
    """

    restitution: float
    trap_energy: float
    jump_length: float
    gamma: float
    drop_height: float

    @classmethod
    def from_scene(cls, scene: Scene) -> SteadyModel:
        m = scene.material
        return cls(m.restitution, m.trap_energy, m.jump_length, m.gamma, scene.source.drop_height)

    # -- constants of the solution -------------------------------------------------

    @property
    def gamma_inf(self) -> float:
        """Asymptotic slope variable ``gamma_inf = (1 - r) u / r`` (m)."""
        r = self.restitution
        return (1.0 - r) * self.trap_energy / r

    @property
    def far_jump_length(self) -> float:
        """Jump length where the grains are at the trap energy (m): delta, constant here."""
        return self.jump_length

    @property
    def theta_c(self) -> float:
        """Angle of repose (asymptotic slope) ``theta_c = (1 - r) u / (r delta)``."""
        return self.gamma_inf / self.far_jump_length

    @property
    def _m(self) -> float:
        return 0.5 * (self.restitution - 1.0)

    @property
    def discriminant(self) -> float:
        """``q^2 = ((1 - r)^2 - 4 r Gamma) / 4``: > 0 real, < 0 complex eigenvalues."""
        r = self.restitution
        return 0.25 * ((1.0 - r) ** 2 - 4.0 * r * self.gamma)

    @property
    def regime(self) -> str:
        """``"real"``, ``"complex"`` or ``"degenerate"`` (``q^2`` zero to rounding)."""
        q2 = self.discriminant
        if abs(q2) <= 8 * np.finfo(float).eps * self._m**2:
            return "degenerate"
        return "real" if q2 > 0 else "complex"

    @property
    def eigenvalues(self) -> tuple[complex, complex]:
        """``(lambda_+, lambda_-)``, eigenvalues of L (per jump length, dimensionless).

        In the real regime ``lambda_+`` is computed as ``r Gamma / lambda_-`` so that
        it keeps its digits when Gamma is tiny.
        """
        m, q2 = self._m, self.discriminant
        if q2 >= 0:
            lam_minus = m - math.sqrt(q2)
            lam_plus = self.restitution * self.gamma / lam_minus
            return complex(lam_plus), complex(lam_minus)
        w = math.sqrt(-q2)
        return complex(m, w), complex(m, -w)

    @property
    def xi_plus(self) -> float:
        """Decay length ``xi_+ = -delta / Re(lambda_+)`` (m), the slower mode."""
        return -self.far_jump_length / self.eigenvalues[0].real

    @property
    def xi_minus(self) -> float:
        """Decay length ``xi_- = -delta / Re(lambda_-)`` (m), the faster mode."""
        return -self.far_jump_length / self.eigenvalues[1].real

    @property
    def wavelength(self) -> float | None:
        """``2 pi delta / Im(lambda)`` (m) in the complex regime, else ``None``."""
        if self.discriminant >= 0:
            return None
        return 2 * math.pi * self.far_jump_length / self.eigenvalues[0].imag

    # -- the solution -----------------------------------------------------------------

    def _coefficients(self, s: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """a0, b0 (for exp(L s)) and a1, b1 (for its integral) at jump counts s >= 0."""
        m, q2 = self._m, self.discriminant
        lam_plus, lam_minus = self.eigenvalues
        if q2 > 0:
            q = math.sqrt(q2)
            lp, lm = lam_plus.real, lam_minus.real
            ep, em = np.exp(lp * s), np.exp(lm * s)
            a0 = 0.5 * (ep + em)
            b0 = ep * (-np.expm1(-2 * q * s)) / (2 * q)
            fp, fm = np.expm1(lp * s) / lp, np.expm1(lm * s) / lm
            a1 = 0.5 * (fp + fm)
            with np.errstate(invalid="ignore", divide="ignore"):
                b1 = (fp - fm) / (2 * q)
            qs = q * s
        elif q2 < 0:
            w = math.sqrt(-q2)
            em = np.exp(m * s)
            cos, sin = np.cos(w * s), np.sin(w * s)
            a0 = em * cos
            b0 = em * sin / w
            norm = m * m + w * w
            a1 = (em * (m * cos + w * sin) - m) / norm
            b1 = (em * (m * sin - w * cos) + w) / (w * norm)
            qs = w * s
        else:
            em = np.exp(m * s)
            a0, b0 = em, em * s
            a1 = np.expm1(m * s) / m
            b1 = np.zeros_like(s)
            qs = np.zeros_like(s)
        near = qs < _SERIES_BELOW
        if np.any(near):
            b1 = np.array(b1, copy=True)
            b1[near] = self._b1_series(s[near], q2)
        return a0, b0, a1, b1

    def _b1_series(self, s: NDArray[np.float64], q2: float) -> NDArray[np.float64]:
        """``b1 = sum_k q2^k I_{2k+1} / (2k+1)!`` with ``I_n = int_0^s t^n e^{m t} dt``.

        ``I_n = n! (-m)^{-(n+1)} P(n+1, -m s)`` with the regularized lower
        incomplete gamma function P, so each term is accurate; the terms fall
        by a factor (q s)^2 / ((2k+2)(2k+3)) at least.
        """
        k_m = -self._m
        total = np.zeros_like(s)
        for k in range(_SERIES_TERMS):
            n = 2 * k + 1
            # q2^k I_n / n! = q2^k P(n+1, k_m s) / k_m^(n+1)
            total += q2**k * special.gammainc(n + 1, k_m * s) / k_m ** (n + 1)
        return total

    def solve(self, distance: ArrayLike) -> dict[str, NDArray[np.float64]]:
        """Energy e (m), slope variable gamma (m), slope -dh/dx and height h (m).

        ``distance`` is the distance from the source (m, >= 0); the height is
        measured from its value at the source, ``h(0) = 0``.
        """
        x = np.asarray(distance, dtype=float)
        if np.any(x < 0) or not np.all(np.isfinite(x)):
            raise ValueError("distance must be finite and >= 0")
        r, gam, delta = self.restitution, self.gamma, self.jump_length
        s = x.reshape(-1) / delta
        e0 = self.drop_height - self.trap_energy  # E(0)
        g0 = -self.gamma_inf  # G(0), from gamma(0) = 0
        m = self._m
        a0, b0, a1, b1 = self._coefficients(s)
        e_dev = a0 * e0 + b0 * (m * e0 + r * g0)
        g_dev = a0 * g0 + b0 * (-gam * e0 - m * g0)
        g_int = a1 * g0 + b1 * (-gam * e0 - m * g0)
        gamma = self.gamma_inf + g_dev
        out = {
            "energy": self.trap_energy + e_dev,
            "gamma": gamma,
            "slope": gamma / delta,
            "height": -self.gamma_inf * s - g_int,
        }
        return {name: values.reshape(x.shape) for name, values in out.items()}


@dataclass(frozen=True)
class EnergyJumpModel(SteadyModel):
    r"""The steady model with a jump length that grows with the energy, solved numerically.

    With ``delta(e) = delta_0 + beta e`` (``jump_length`` delta_0, ``jump_growth``
    beta) the automaton's rule over one jump, ``e(x + delta) = r (e + h(x) - h(x + delta))``,
    gives to first order ``delta(e) e' = (r - 1) e + r gamma`` with the height drop over
    one jump ``gamma = -delta(e) h'``; the closure changes gamma by ``Gamma (u - e)`` per
    jump, ``delta(e) gamma' = Gamma (u - e)``.  So, in x,

    .. math::

        e' = \frac{(r-1) e + r \gamma}{\delta(e)}, \qquad
        \gamma' = \frac{\Gamma (u - e)}{\delta(e)}, \qquad
        h' = -\frac{\gamma}{\delta(e)},

    nonlinear unless beta = 0.  The paper's model lets e undershoot below 0 near
    the source (the lead scene's reaches -0.52 cm), which no energy can; there
    ``delta(e) = delta_0 + beta max(e, 0)`` stays at delta_0 instead of shrinking
    to zero (docs/model.md).  The fixed point is unchanged (``e = u``,
    ``gamma = (1 - r) u / r``); linearised about it the system is the paper's with
    delta replaced by ``delta(u)``, which gives theta_c, the eigenvalues and xi_+-
    (the far field).  :meth:`solve` integrates the ODEs with scipy's DOP853.
    """

    jump_growth: float = 0.0
    #: relative tolerance of the integration (absolute: this times the field scales)
    rtol: float = 1e-12

    @classmethod
    def from_scene(cls, scene: Scene) -> EnergyJumpModel:
        m = scene.material
        return cls(
            m.restitution, m.trap_energy, m.jump_length, m.gamma, scene.source.drop_height, jump_growth=m.jump_growth
        )

    def jump(self, energy: ArrayLike) -> NDArray[np.float64]:
        """``delta(e) = delta_0 + beta max(e, 0)`` (m), the transient model's law."""
        return jump_length(energy, self.jump_length, self.jump_growth)

    @property
    def far_jump_length(self) -> float:
        """``delta(u)``: the jump length of grains at the trap energy, which sets the far field (m)."""
        return jump_length_at(self.trap_energy, self.jump_length, self.jump_growth)

    def rhs(self, x: float, y: NDArray[np.float64]) -> list[float]:
        """``d(e, gamma, h)/dx``."""
        e, gam, _ = y
        r = self.restitution
        delta = jump_length_at(e, self.jump_length, self.jump_growth)
        return [((r - 1) * e + r * gam) / delta, self.gamma * (self.trap_energy - e) / delta, -gam / delta]

    def _integrate(
        self,
        rhs: Any,
        a: float,
        b: float,
        y: list[float],
        flat: NDArray[np.float64],
        values: NDArray[np.float64],
        atol: NDArray[np.float64],
    ) -> list[float]:
        """Integrate ``rhs`` (DOP853) from ``a`` to ``b`` starting at ``y``, filling ``values`` at the
        points of ``flat`` in ``(a, b]``; return the state at ``b``.

        Past :data:`FAR_FIELD_DECAYS` decay lengths of the slower mode (``xi_+``) beyond ``a``, once
        ``e`` and ``gamma`` are at their fixed point ``(u, gamma_inf)`` to the tolerances, the rest
        is the far field itself: ``e`` and ``gamma`` constant, ``h`` falling at ``gamma / delta(e)``.
        An explicit method steps about one decay length at a time, so a cell of 1e6 m took minutes;
        the far field is exact to what the integration had left (``e^-60`` of the start's distance
        from the fixed point, below the tolerances)."""
        from scipy.integrate import solve_ivp

        far = a + FAR_FIELD_DECAYS * max(self.xi_plus, self.xi_minus)
        fixed = np.array([self.trap_energy, self.gamma_inf])
        start = a
        while True:
            end = min(b, far)
            sol = solve_ivp(rhs, (start, end), y, method="DOP853", rtol=self.rtol, atol=atol, dense_output=True)
            if not sol.success:  # pragma: no cover - the system is smooth for delta > 0
                raise RuntimeError(f"steady profile: integration failed ({sol.message})")
            inside = (flat > start) & (flat <= end)
            if inside.any():
                values[:, inside] = sol.sol(flat[inside])
            y = list(sol.y[:, -1])
            if end >= b:
                return y
            settled = np.all(np.abs(np.array(y[:2]) - fixed) <= self.rtol * (np.abs(fixed) + atol[:2] / self.rtol))
            if settled:
                break
            start, far = end, end + FAR_FIELD_DECAYS * max(self.xi_plus, self.xi_minus)
        e_far, gamma_far, h_far = y
        beyond = flat > end
        values[0, beyond] = e_far
        values[1, beyond] = gamma_far
        values[2, beyond] = h_far - gamma_far / float(self.jump(e_far)) * (flat[beyond] - end)
        return [e_far, gamma_far, h_far - gamma_far / float(self.jump(e_far)) * (b - end)]

    def solve(self, distance: ArrayLike) -> dict[str, NDArray[np.float64]]:
        """Energy e (m), slope variable gamma (m), slope ``gamma / delta(e)`` and height h (m, 0 at the source)."""
        x = np.asarray(distance, dtype=float)
        if np.any(x < 0) or not np.all(np.isfinite(x)):
            raise ValueError("distance must be finite and >= 0")
        flat = x.reshape(-1)
        x_max = float(flat.max()) if flat.size else 0.0
        scale = max(self.drop_height, self.trap_energy)
        y0 = [self.drop_height, 0.0, 0.0]
        if x_max > 0:
            values = np.empty((3, flat.size))
            self._integrate(self.rhs, 0.0, x_max, y0, flat, values, self.rtol * scale * np.ones(3))
            values[:, flat == 0] = np.array(y0)[:, None]
        else:
            values = np.repeat(np.array(y0)[:, None], flat.size, axis=1)
        e, gam, h = values
        out = {"energy": e, "gamma": gam, "slope": gam / self.jump(e), "height": h}
        return {name: v.reshape(x.shape) for name, v in out.items()}


@dataclass(frozen=True)
class FunnelModel(EnergyJumpModel):
    r"""The steady model with a funnel of radius R: grains land over ``0 <= x < R`` and bring their energy there.

    Grains land evenly, at ``w = W_side / R`` per unit length with the energy ``Z0``; the
    supply flux is ``Q(x) = W_side min(x / R, 1)`` and the flux-weighted energy of the flowing
    grains obeys (docs/model.md, "The landing zone") ``d(Q e)/dx = w Z0 + Q [(r - 1) e + r gamma]
    / delta(e)``, i.e.

    .. math::

        e' = \frac{Z_0 - e}{x}\,[x < R] + \frac{(r-1) e + r \gamma}{\delta(e)}, \qquad
        \gamma' = \frac{\Gamma (u - e)}{\delta(e)}, \qquad
        h' = -\frac{\gamma}{\delta(e)},

    with ``gamma(0) = 0``, ``h(0) = 0``, and e regular at the source, ``e(0) = Z0`` with
    ``e'(0) = (r - 1) Z0 / (2 delta(Z0))``: half the point source's slope.  Beyond R it is the
    point source's system.  No closed form: :meth:`solve` integrates with scipy's DOP853 from a
    series start at ``x_0 = 1e-6 R`` to R and on from R.  As R -> 0 it tends to the point
    source (closed form for beta = 0) with an error O(R); the far field is unchanged.
    """

    radius: float = 0.0

    @classmethod
    def from_scene(cls, scene: Scene) -> FunnelModel:
        m = scene.material
        growth = m.jump_growth if m.jump_law == "energy" else 0.0
        return cls(
            m.restitution,
            m.trap_energy,
            m.jump_length,
            m.gamma,
            scene.source.drop_height,
            jump_growth=growth,
            radius=scene.source.radius,
        )

    def rhs_landing(self, x: float, y: NDArray[np.float64]) -> list[float]:
        """``d(e, gamma, h)/dx`` inside the footprint (``0 < x < R``)."""
        out = self.rhs(x, y)
        out[0] += (self.drop_height - y[0]) / x
        return out

    def start(self, x: float) -> list[float]:
        """The regular solution's Taylor start at small x: ``(e, gamma, h)`` to O(x^2)."""
        z0, d0 = self.drop_height, jump_length_at(self.drop_height, self.jump_length, self.jump_growth)
        slope_e = 0.5 * (self.restitution - 1) * z0 / d0
        slope_g = self.gamma * (self.trap_energy - z0) / d0
        return [z0 + slope_e * x, slope_g * x, -0.5 * slope_g * x * x / d0]

    def solve(self, distance: ArrayLike) -> dict[str, NDArray[np.float64]]:
        """Energy e (m), slope variable gamma (m), slope ``gamma / delta(e)`` and height h (m, 0 at the source)."""

        x = np.asarray(distance, dtype=float)
        if np.any(x < 0) or not np.all(np.isfinite(x)):
            raise ValueError("distance must be finite and >= 0")
        if self.radius <= 0:  # the point source: its closed form, or the energy law's ODEs
            return super().solve(x) if self.jump_growth else SteadyModel.solve(self, x)
        flat = x.reshape(-1)
        x_max = max(float(flat.max()) if flat.size else 0.0, self.radius)
        x0 = 1e-6 * self.radius
        atol = self.rtol * max(self.drop_height, self.trap_energy) * np.ones(3)
        values = np.empty((3, flat.size))
        near = flat <= x0
        values[:, near] = np.array([self.start(float(xi)) for xi in flat[near]]).T.reshape(3, -1)
        y = self.start(x0)
        for rhs, (a, b) in ((self.rhs_landing, (x0, self.radius)), (self.rhs, (self.radius, x_max))):
            if b > a:
                y = self._integrate(rhs, a, b, y, flat, values, atol)
        e, gam, h = values
        out = {"energy": e, "gamma": gam, "slope": gam / self.jump(e), "height": h}
        return {name: v.reshape(x.shape) for name, v in out.items()}


def steady_model(scene: Scene) -> SteadyModel:
    """The scene's steady model: the closed form for a point source and a constant jump length,
    :class:`FunnelModel` for a funnel (``source.radius > 0``), else :class:`EnergyJumpModel`."""
    if scene.source.radius > 0:
        return FunnelModel.from_scene(scene)
    if scene.material.jump_law == "energy":
        return EnergyJumpModel.from_scene(scene)
    return SteadyModel.from_scene(scene)
