r"""Fits of the profile's tail, by the paper's form or by the complex regime's, and detection of the central dip.

The paper describes its measured heaps by

.. math::  h(x) = A - \theta_c x - \theta_c \xi e^{-x/\xi},

with x the distance from the source: slope ``theta_c (1 - e^{-x/xi})``, level at
the source and relaxing to the angle of repose over ``xi``.  Its own model,
for an impact energy above the trap energy (``Z0 > u``), has a slope that
starts negative: a central dip, with a rim where the surface is highest.
:func:`detect_dip` finds it and :func:`fit_profile` fits beyond it.

In the model's complex regime (``(1 - r)^2 < 4 r Gamma``) the closed form is exactly

.. math::  h(x) = A - \theta_c x + B e^{-x/\xi} \cos(2\pi x/\lambda + \phi),

with ``xi = xi_+ = xi_-`` and ``lambda`` the model's wavelength (docs/model.md, "Fitting the
profile"): the tail is a damped oscillation, which the paper's form cannot follow.
:func:`oscillating_form` is that form; ``fit_profile(..., form="auto")`` uses it when the regime
is complex, or when the data say so.  Every fit reports its misfit (rms residual over the relief
of the fitted points) and warns when it is poor.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import xarray as xr
from scipy.optimize import OptimizeWarning, curve_fit

from ..io.variables import VARIABLES

__all__ = ["FitWarning", "detect_dip", "fit_profile", "fitted_curve", "oscillating_form", "paper_form"]

#: The fitted parameters; their units and meaning, and those of every other result of a fit, are
#: declared in the one variable registry, :data:`heapflow.io.variables.VARIABLES`.
PARAMETERS = ("theta_c", "xi", "amplitude", "wavelength", "oscillation_amplitude", "oscillation_phase")

FORMS = ("auto", "exponential", "oscillating")
REGIMES = (None, "real", "degenerate", "complex")

#: A fit whose rms residual exceeds this fraction of the relief of the fitted points is poor, and
#: fit_profile warns.  The exponential fits of the real-regime scenes beyond their rim leave 4e-5 to
#: 1e-4 of the relief (the fast mode xi_- the form has not), the level-topped lead heap (Z0 = u) 4e-3,
#: and a transient run's steady shape departs from the closed form by 2e-3 of its relief at nx = 200;
#: the exponential form on complex-regime profiles leaves 4e-2 to 1.4e-1, with xi off by orders of
#: magnitude.  At 1e-2 the fitted curve visibly leaves the data on a plot of the profile.
MAX_MISFIT = 1e-2

#: form="auto" reads an oscillation from the data only with at least this many points, three per parameter of
#: the oscillating form: six parameters on a few more points fit anything (a coarse sweep's 7 points beyond the
#: rim, nx = 20, would take it for a real-regime profile).
AUTO_MIN_POINTS = 18

_STRAIGHT_LINE = "h = A - theta_c x - theta_c xi exp(-x/xi), x from fit_origin"
_OSCILLATION = "h = A - theta_c x + B exp(-x/xi) cos(2 pi x / wavelength + phi), x from fit_origin"


class FitWarning(UserWarning):
    """A fit that was made but should not be trusted as it stands (poor misfit, unresolved length)."""


def _decay(distance: np.ndarray, xi: float) -> np.ndarray:
    """``exp(-x/xi)`` that never overflows: the exponent is capped at 200 (a value no fit accepts),
    so that an optimiser trying ``xi <= 0`` gets a huge but finite misfit instead of inf and a
    RuntimeWarning.  Identical to ``np.exp(-x/xi)`` wherever that is below e^200."""
    with np.errstate(divide="ignore", invalid="ignore"):
        arg = -distance / xi
    return np.exp(np.clip(np.nan_to_num(arg, nan=0.0, posinf=200.0, neginf=-800.0), -800.0, 200.0))


def paper_form(distance: np.ndarray, amplitude: float, theta_c: float, xi: float) -> np.ndarray:
    """``A - theta_c x - theta_c xi exp(-x/xi)``."""
    return amplitude - theta_c * distance - theta_c * xi * _decay(distance, xi)


def oscillating_form(
    distance: np.ndarray,
    amplitude: float,
    theta_c: float,
    xi: float,
    wavelength: float,
    oscillation_amplitude: float,
    oscillation_phase: float,
) -> np.ndarray:
    """``A - theta_c x + B exp(-x/xi) cos(2 pi x / wavelength + phi)``: the complex regime's exact profile."""
    phase = 2 * np.pi * np.asarray(distance) / wavelength + oscillation_phase
    return amplitude - theta_c * distance + oscillation_amplitude * _decay(distance, xi) * np.cos(phase)


def fitted_curve(fit: xr.Dataset, distance: np.ndarray) -> np.ndarray:
    """The form ``fit`` holds (its ``fit_form``: the paper's exponential, or the complex regime's
    damped oscillation) at ``distance``, counted from its ``fit_origin`` (m)."""
    if fit.attrs.get("fit_form") == "oscillating":
        names = ("amplitude", "theta_c", "xi", "wavelength", "oscillation_amplitude", "oscillation_phase")
        a, theta_c, xi, wavelength, b, phase = (float(fit[n]) for n in names)
        return oscillating_form(distance, a, theta_c, xi, wavelength, b, phase)
    return paper_form(distance, float(fit["amplitude"]), float(fit["theta_c"]), float(fit["xi"]))


def _oscillating_cs(
    x: np.ndarray, amplitude: float, theta_c: float, xi: float, wavelength: float, c: float, s: float
) -> np.ndarray:
    """The oscillating form with ``B cos(k x + phi) = c cos(k x) + s sin(k x)``: no phase to wrap, linear in c, s."""
    k = 2 * np.pi / wavelength
    return amplitude - theta_c * x + _decay(x, xi) * (c * np.cos(k * x) + s * np.sin(k * x))


def _one_side(height: xr.DataArray) -> tuple[np.ndarray, np.ndarray]:
    """Profile against distance from the source, both sides of a centre pour averaged."""
    if "distance" not in height.coords:
        raise ValueError("fit_profile needs a profile with a 'distance' coordinate (distance from the source)")
    distance = np.asarray(height["distance"].values, dtype=float)
    values = np.asarray(height.values, dtype=float)
    order = np.argsort(distance, kind="stable")
    d, v = distance[order], values[order]
    unique, inverse = np.unique(np.round(d, 12), return_inverse=True)
    sums = np.bincount(inverse, weights=v)
    counts = np.bincount(inverse)
    return unique, sums / counts


#: A rim less than this fraction of the profile's relief above the surface next to the source is
#: not a dip: noise on a level top must not move the fit's origin.
MIN_DIP = 0.01


def _dip(d: np.ndarray, h: np.ndarray) -> dict[str, float]:
    rim = int(np.argmax(h))
    depth = float(h[rim] - h[0])
    if rim == 0 or depth <= MIN_DIP * float(np.ptp(h)):
        return {"dip_depth": 0.0, "dip_extent": 0.0}
    return {"dip_depth": depth, "dip_extent": float(d[rim])}


def detect_dip(height: xr.DataArray) -> dict[str, float]:
    """Depth and extent of a central dip: how far the rim (the highest point) stands above the
    surface next to the source, and its distance from the source.  Zero for a heap whose top is
    at the source, or whose rim stands less than ``MIN_DIP`` (1 %) of the relief above it."""
    return _dip(*_one_side(height))


def _curve_fit(
    f: Any, x: np.ndarray, y: np.ndarray, p0: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OptimizeWarning)  # an infinite covariance gives NaN errors below
        try:
            popt, pcov = curve_fit(f, x, y, p0=p0, maxfev=20000)
        except (RuntimeError, ValueError) as exc:
            raise ValueError(f"fit_profile: the fit did not converge ({exc})") from None
    err = np.sqrt(np.diag(pcov)) if np.all(np.isfinite(pcov)) else np.full(len(p0), np.nan)
    return popt, (pcov if np.all(np.isfinite(pcov)) else np.full((len(p0), len(p0)), np.nan)), err


def _goodness(x: np.ndarray, y: np.ndarray, model: np.ndarray) -> dict[str, float]:
    rms = float(np.sqrt(np.mean((y - model) ** 2)))
    relief = float(np.ptp(y))
    misfit = rms / relief if relief > 0 else (0.0 if rms == 0 else math.inf)
    return {"fit_rms": rms, "fit_misfit": misfit}


def _exponential_start(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """The exponential fit's start ``(amplitude, theta_c, xi)``: the straight line of the outer half of the
    points (where ``exp(-x/xi)`` has died out) gives theta_c and A; xi a tenth of the range."""
    # start values: the outer half's straight line gives theta_c; xi a tenth of the range
    outer = x >= (x.min() + x.max()) / 2
    theta0 = max(-np.polyfit(x[outer], y[outer], 1)[0], 1e-6)
    xi0 = max((x.max() - x.min()) / 10, 1e-6)
    amp0 = float(np.polyfit(x[outer], y[outer], 1)[1])  # the tail's straight line meets x = 0 at A
    return amp0, theta0, xi0


def _fit_exponential(x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    popt, _, err = _curve_fit(paper_form, x, y, _exponential_start(x, y))
    amplitude, theta_c, xi = popt
    return {
        "theta_c": theta_c,
        "theta_c_stderr": err[1],
        "xi": xi,
        "xi_stderr": err[2],
        "amplitude": amplitude,
        "amplitude_stderr": err[0],
        **_goodness(x, y, paper_form(x, *popt)),
    }


def _linear_part(x: np.ndarray, y: np.ndarray, xi: float, wavelength: float) -> tuple[np.ndarray, float]:
    """For fixed xi and wavelength the form is linear in (A, theta_c, c, s): least squares, and its rss."""
    k = 2 * np.pi / wavelength
    env = _decay(x, xi)
    basis = np.column_stack([np.ones_like(x), -x, env * np.cos(k * x), env * np.sin(k * x)])
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return coef, float(np.sum((basis @ coef - y) ** 2))


def _prony(x: np.ndarray, y: np.ndarray) -> tuple[float, float] | None:
    """xi and wavelength by linear prediction on the uniformly resampled profile.

    The second difference removes ``A - theta_c x`` exactly and leaves ``Re(c z^k)`` with
    ``z = exp((-1/xi + 2 pi i / wavelength) dx)``, which obeys ``d_{k+2} = p d_{k+1} + q d_k``
    with ``p = 2 Re z``, ``q = -|z|^2``: least squares for p, q, then z.  None unless z is complex and
    decays."""
    n = x.size
    xu = np.linspace(x.min(), x.max(), n)
    dx = xu[1] - xu[0]
    d2 = np.diff(np.interp(xu, x, y), 2)
    if d2.size < 4:
        return None
    (p, q), *_ = np.linalg.lstsq(np.column_stack([d2[1:-1], d2[:-2]]), d2[2:], rcond=None)
    disc = p * p + 4 * q
    if not (disc < 0 and 0 < -q < 1):
        return None
    modulus, angle = math.sqrt(-q), math.atan2(math.sqrt(-disc), p)
    return -dx / math.log(modulus), 2 * math.pi * dx / angle


def _fit_oscillating(x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    if x.size < 7:
        raise ValueError(f"fit_profile: only {x.size} points for the oscillating form's 6 parameters; need at least 7")
    span = float(x.max() - x.min())
    dx = float(np.median(np.diff(x)))
    # start values: the best of a grid over (xi, wavelength), each with its linear parameters solved
    # exactly (variable projection), and the linear-prediction estimate
    candidates = [(xi, lam) for xi in np.geomspace(dx / 2, 2 * span, 30) for lam in np.geomspace(2 * dx, 8 * span, 40)]
    prony = _prony(x, y)
    if prony is not None:
        candidates.append(prony)
    best = min(candidates, key=lambda c: _linear_part(x, y, *c)[1])
    coef, _ = _linear_part(x, y, *best)
    p0 = (coef[0], coef[1], best[0], best[1], coef[2], coef[3])
    popt, pcov, err = _curve_fit(_oscillating_cs, x, y, p0)
    amplitude, theta_c, xi, wavelength, c, s = popt
    if wavelength < 0:  # cos(-k x + phi) = cos(k x - phi): the same curve with a positive wavelength
        wavelength, s = -wavelength, -s
    b = math.hypot(c, s)
    phase = math.atan2(-s, c)  # B cos(k x + phi) = B cos(phi) cos(k x) - B sin(phi) sin(k x)
    # errors of B and phi from those of (c, s), to first order
    cov_cs = pcov[4:, 4:]
    grad_b = np.array([c, s]) / b if b > 0 else np.full(2, np.nan)
    grad_phi = np.array([s, -c]) / b**2 if b > 0 else np.full(2, np.nan)
    return {
        "theta_c": theta_c,
        "theta_c_stderr": err[1],
        "xi": xi,
        "xi_stderr": err[2],
        "amplitude": amplitude,
        "amplitude_stderr": err[0],
        "wavelength": wavelength,
        "wavelength_stderr": err[3],
        "oscillation_amplitude": b,
        "oscillation_amplitude_stderr": float(np.sqrt(grad_b @ cov_cs @ grad_b)),
        "oscillation_phase": phase,
        "oscillation_phase_stderr": float(np.sqrt(grad_phi @ cov_cs @ grad_phi)),
        **_goodness(x, y, _oscillating_cs(x, *popt)),
    }


def _unresolved(result: dict[str, float], spacing: float) -> bool:
    return not (result["xi"] >= spacing)


#: A profile whose range is at most this fraction of its distance extent (a mean slope of 1e-9: a
#: surface level to the solver's default height tolerance, numerics.atol = 1e-9 m, over a metre) ...
MIN_RELIEF_SLOPE = 1e-9
#: ... or at most this fraction of its largest height (a million roundings of a float64 level, whose
#: last digit is 1.1e-16 of it) has no relief to fit: theta_c comes out as the optimiser's noise
#: (-1.3e-49 for an all-zero profile) and xi as its start value.
MIN_RELIEF_LEVEL = 1e-10


def _check_finite(h: np.ndarray) -> None:
    """Refuse (ValueError, one line) a profile with NaN or inf heights (before its dip is looked for)."""
    bad = int(np.count_nonzero(~np.isfinite(h)))
    if bad:
        raise ValueError(
            f"fit_profile: the profile holds {bad} non-finite height{'s' if bad > 1 else ''} (NaN or inf) of "
            f"{h.size}; allowed: finite heights"
        )


def _check_relief(x: np.ndarray, y: np.ndarray, start: float) -> None:
    """Refuse (ValueError, one line) fitted points that have no relief."""
    relief, span = float(np.ptp(y)), float(np.ptp(x))
    level = float(np.max(np.abs(y)))
    floor = max(MIN_RELIEF_SLOPE * span, MIN_RELIEF_LEVEL * level)
    if not relief > floor:
        raise ValueError(
            f"fit_profile: the profile has no relief beyond distance {start:g} m (its heights span {relief:.3g} m "
            f"over {span:.3g} m, at a level of {level:.3g} m; at least {floor:.3g} m needed: "
            f"{MIN_RELIEF_SLOPE:g} of the extent or {MIN_RELIEF_LEVEL:g} of the level): a level surface has no "
            "theta_c or xi to fit"
        )


def _fit_one(d: np.ndarray, h: np.ndarray, exclude: float, form: str, regime: str | None) -> dict[str, Any]:
    _check_finite(h)
    _check_relief(d, h, float(d.min()) if d.size else 0.0)  # before the dip: a rim in rounding noise is none
    dip = _dip(d, h)
    origin = dip["dip_extent"]  # beyond a dip the profile is level at the rim: count x from there
    start = max(exclude, origin)
    keep = d >= start
    x, y = d[keep] - origin, h[keep]
    if x.size < 4:
        raise ValueError(f"fit_profile: only {x.size} points beyond distance {start:g} m; need at least 4")
    _check_relief(x, y, start)
    spacing = float(np.median(np.diff(x)))
    if form == "exponential" and regime == "complex":
        raise ValueError(
            "fit_profile: the exponential form cannot describe a complex-regime profile, whose tail is a damped "
            "oscillation; use form='oscillating' (or 'auto')"
        )
    if form == "oscillating" or (form == "auto" and regime == "complex"):
        result, chosen = _fit_oscillating(x, y), "oscillating"
    else:
        result, chosen = _fit_exponential(x, y), "exponential"
        if form == "auto" and regime is None and (result["fit_misfit"] > MAX_MISFIT or _unresolved(result, spacing)):
            # the paper's form is poor, or its xi is not resolved: does the tail oscillate?
            try:
                other = _fit_oscillating(x, y)
            except ValueError:
                other = None
            if (
                other is not None
                and x.size >= AUTO_MIN_POINTS
                and other["xi"] >= spacing
                and other["wavelength"] >= 2 * spacing
                and other["fit_misfit"] < 0.5 * result["fit_misfit"]
            ):
                result, chosen = other, "oscillating"
    return {
        **result,
        "fit_start": start,
        "fit_origin": origin,
        "fit_points": float(x.size),
        **dip,
        "_form": chosen,
        "_spacing": spacing,
    }


def _warn(result: dict[str, Any], where: str) -> None:
    form, misfit = result["_form"], result["fit_misfit"]
    if not misfit <= MAX_MISFIT:
        warnings.warn(
            f"fit_profile: poor fit of the {form} form{where}: rms residual {misfit:.2g} of the relief of the fitted "
            f"points (above {MAX_MISFIT:g}); its parameters are not to be trusted",
            FitWarning,
            stacklevel=3,
        )
    if _unresolved(result, result["_spacing"]):
        warnings.warn(
            f"fit_profile: the {form} form's fitted xi = {result['xi']:.3g} m{where} is below the point spacing "
            f"{result['_spacing']:.3g} m: the relaxation is not resolved",
            FitWarning,
            stacklevel=3,
        )


def fit_profile(
    height: xr.DataArray, exclude: float = 0.0, form: str = "auto", regime: str | None = None
) -> xr.Dataset:
    """Fit the profile's tail by the paper's form or the complex regime's damped oscillation.

    ``height`` is one profile on ``x`` with a ``distance`` coordinate, or a DataArray
    with extra dimensions (a sweep, or times), fitted profile by profile (the two
    sides of a centre pour are averaged).  Points closer to the source than
    ``exclude`` (m; the paper leaves out the funnel radius) or than the rim of a
    central dip are left out; beyond a dip, x is counted from the rim (``fit_origin``).

    ``form``:

    * ``"exponential"``: the paper's ``h = A - theta_c x - theta_c xi exp(-x/xi)``, level at its origin;
      refused (ValueError) when ``regime`` is ``"complex"``.
    * ``"oscillating"``: ``h = A - theta_c x + B exp(-x/xi) cos(2 pi x / wavelength + phi)``, the complex
      regime's exact profile (:func:`oscillating_form`).
    * ``"auto"`` (default): the oscillating form when ``regime`` (the scene's
      ``SteadyModel.regime``) is ``"complex"``, the exponential one when it is real or degenerate; with no
      regime, the exponential form unless it is poor (misfit above ``MAX_MISFIT``) or its xi is below the
      point spacing and the oscillating form, with a resolved xi and wavelength (xi at least the spacing, the
      wavelength twice it) on at least ``AUTO_MIN_POINTS`` points, halves the misfit.

    Returns theta_c, xi, amplitude (and, for the oscillating form, wavelength,
    oscillation_amplitude, oscillation_phase) with their standard errors (square roots
    of the covariance's diagonal), the rms residual ``fit_rms`` and the misfit ``fit_misfit``
    (rms over the relief of the fitted points), start, origin and points of the fit, and the
    dip's depth and extent.  The attribute ``fit_form`` says which form was fitted
    (``"mixed"`` when the profiles of a sweep got different ones: the exponential ones have NaN
    wavelength).  A poor fit (misfit above ``MAX_MISFIT``) or a xi below the point spacing raises a
    :class:`FitWarning`, one line.
    """
    if form not in FORMS:
        raise ValueError(f"fit_profile: form {form!r}; allowed: {', '.join(FORMS)}")
    if regime not in REGIMES:
        raise ValueError(f"fit_profile: regime {regime!r}; allowed: real, degenerate, complex or None")
    if "x" not in height.dims:
        raise ValueError("fit_profile needs a profile along the dimension 'x'")
    others = [d for d in height.dims if d != "x"]
    stacked = height.stack(profile=others) if others else height.expand_dims(profile=[0])
    fits: list[dict[str, Any]] = []
    for k in range(stacked.sizes["profile"]):
        one = stacked.isel(profile=k)
        fits.append(_fit_one(*_one_side(one), exclude, form, regime))
        where = ""
        if others:
            where = " at " + ", ".join(f"{dim}={one[dim].values.item()}" for dim in others if dim in one.coords)
        _warn(fits[-1], where)
    names: list[str] = []
    for fit in fits:
        names.extend(n for n in fit if not n.startswith("_") and n not in names)
    data: dict[str, Any] = {}
    for name in names:
        base = name.removesuffix("_stderr")
        units, long_name = VARIABLES[base].units, VARIABLES[base].long_name
        if base in PARAMETERS:
            long_name = f"fitted {long_name}"
        if name.endswith("_stderr"):
            long_name = f"standard error of the {long_name}"
        values = np.array([fit.get(name, np.nan) for fit in fits], dtype=float)
        data[name] = xr.DataArray(values, dims="profile", attrs={"units": units, "long_name": long_name})
    ds = xr.Dataset(data, coords={"profile": stacked["profile"]} if others else None)
    if others:
        ds = ds.unstack("profile")
    else:
        ds = ds.isel(profile=0, drop=True) if "profile" in ds.dims else ds
    chosen = sorted({fit["_form"] for fit in fits})
    text = {"exponential": _STRAIGHT_LINE, "oscillating": _OSCILLATION}
    ds.attrs["form"] = " | ".join(text[c] for c in ("exponential", "oscillating") if c in chosen)
    ds.attrs["fit_form"] = chosen[0] if len(chosen) == 1 else "mixed"
    ds.attrs["exclude_m"] = exclude
    return ds
