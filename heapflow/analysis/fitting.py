r"""Fits of the paper's profile form, and detection of the central dip.

The paper describes its measured heaps by

.. math::  h(x) = A - \theta_c x - \theta_c \xi e^{-x/\xi},

with x the distance from the source: slope ``theta_c (1 - e^{-x/xi})``, level at
the source and relaxing to the angle of repose over ``xi``.  Its own model,
for an impact energy above the trap energy (``Z0 > u``), has a slope that
starts negative: a central dip, with a rim where the surface is highest.
:func:`detect_dip` finds it and :func:`fit_profile` fits beyond it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import xarray as xr
from scipy.optimize import curve_fit

from ..io.variables import VARIABLES

__all__ = ["detect_dip", "fit_profile", "paper_form"]

#: The parameters of the paper's form; their units and meaning, and those of every other result of a
#: fit, are declared in the one variable registry, :data:`heapflow.io.variables.VARIABLES`.
PARAMETERS = ("theta_c", "xi", "amplitude")


def paper_form(distance: np.ndarray, amplitude: float, theta_c: float, xi: float) -> np.ndarray:
    """``A - theta_c x - theta_c xi exp(-x/xi)``."""
    return amplitude - theta_c * distance - theta_c * xi * np.exp(-distance / xi)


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


def _fit_one(d: np.ndarray, h: np.ndarray, exclude: float) -> dict[str, float]:
    dip = _dip(d, h)
    origin = dip["dip_extent"]  # beyond a dip the profile is level at the rim: count x from there
    start = max(exclude, origin)
    keep = d >= start
    x, y = d[keep] - origin, h[keep]
    if x.size < 4:
        raise ValueError(f"fit_profile: only {x.size} points beyond distance {start:g} m; need at least 4")
    # start values: the outer half's straight line gives theta_c; xi a tenth of the range
    outer = x >= (x.min() + x.max()) / 2
    theta0 = max(-np.polyfit(x[outer], y[outer], 1)[0], 1e-6)
    xi0 = max((x.max() - x.min()) / 10, 1e-6)
    amp0 = float(np.polyfit(x[outer], y[outer], 1)[1])  # the tail's straight line meets x = 0 at A
    try:
        popt, pcov = curve_fit(paper_form, x, y, p0=(amp0, theta0, xi0), maxfev=20000)
    except (RuntimeError, ValueError) as exc:
        raise ValueError(f"fit_profile: the fit did not converge ({exc})") from None
    residual = y - paper_form(x, *popt)
    err = np.sqrt(np.diag(pcov)) if np.all(np.isfinite(pcov)) else np.full(3, np.nan)
    amplitude, theta_c, xi = popt
    return {
        "theta_c": theta_c,
        "theta_c_stderr": err[1],
        "xi": xi,
        "xi_stderr": err[2],
        "amplitude": amplitude,
        "amplitude_stderr": err[0],
        "fit_rms": float(np.sqrt(np.mean(residual**2))),
        "fit_start": start,
        "fit_origin": origin,
        "fit_points": float(x.size),
        **dip,
    }


def fit_profile(height: xr.DataArray, exclude: float = 0.0) -> xr.Dataset:
    """Fit ``h = A - theta_c x - theta_c xi exp(-x/xi)`` on the distance x from the source.

    ``height`` is one profile on ``x`` with a ``distance`` coordinate, or a DataArray
    with extra dimensions (a sweep, or times), fitted profile by profile (the two
    sides of a centre pour are averaged).  Points closer to the source than
    ``exclude`` (m; the paper leaves out the funnel radius) or than the rim of a
    central dip are left out; beyond a dip, x is counted from the rim, where the
    surface is level as the form assumes at its origin.  Returns theta_c, xi, amplitude with their standard
    errors (square roots of the covariance's diagonal), the fit's rms residual and
    start, and the dip's depth and extent.
    """
    if "x" not in height.dims:
        raise ValueError("fit_profile needs a profile along the dimension 'x'")
    others = [d for d in height.dims if d != "x"]
    stacked = height.stack(profile=others) if others else height.expand_dims(profile=[0])
    results: dict[str, list[float]] = {}
    for k in range(stacked.sizes["profile"]):
        d, h = _one_side(stacked.isel(profile=k))
        for name, value in _fit_one(d, h, exclude).items():
            results.setdefault(name, []).append(value)
    data: dict[str, Any] = {}
    for name, values in results.items():
        base = name.removesuffix("_stderr")
        units, long_name = VARIABLES[base].units, VARIABLES[base].long_name
        if base in PARAMETERS:
            long_name = f"fitted {long_name}"
        if name.endswith("_stderr"):
            long_name = f"standard error of the {long_name}"
        data[name] = xr.DataArray(np.array(values), dims="profile", attrs={"units": units, "long_name": long_name})
    ds = xr.Dataset(data, coords={"profile": stacked["profile"]} if others else None)
    if others:
        ds = ds.unstack("profile")
    else:
        ds = ds.isel(profile=0, drop=True) if "profile" in ds.dims else ds
    ds.attrs["form"] = "h = A - theta_c x - theta_c xi exp(-x/xi), x from fit_origin"
    ds.attrs["exclude_m"] = exclude
    return ds
