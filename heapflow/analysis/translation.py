r"""Analysis of height time series: translation speed, co-moving shape, mass balance.

Engine-independent: these functions take an ``xarray.DataArray`` ``height(t, x)``
(from any engine: the PDE or the automaton) and know nothing of how it was made.

A profile translating rigidly is ``h(x, t) = H(x) + c t``.  Least squares over
a window of snapshots, with a free ``H(x)`` at every point, gives

.. math::

    c = \frac{\sum_k (t_k - \bar t)(\langle h \rangle_k - \overline{\langle h \rangle})}{\sum_k (t_k - \bar t)^2},
    \qquad H(x) = \overline{h(x)} - c\,\bar t,

where ``<h>_k`` is the mean over x of snapshot k: the least-squares speed is
the rate of the mean height.  The co-moving (steady) shape is ``H`` minus its
mean, and the fit residual says how rigid the translation was.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import xarray as xr

__all__ = [
    "Translation",
    "comoving_shape",
    "cumulative_outflow",
    "fit_translation",
    "mass_balance_error",
    "shape_deviation",
]


@dataclass(frozen=True)
class Translation:
    """Result of :func:`fit_translation`."""

    speed: float  #: c (m/s)
    shape: xr.DataArray  #: co-moving shape H(x) - mean(H) (m)
    residual: float  #: max |h - H - c t| over the window, relative to the shape's relief
    t_start: float
    t_end: float
    snapshots: int


def comoving_shape(height: xr.DataArray) -> xr.DataArray:
    """``h - mean_x(h)``: the shape seen from a frame that rises with the heap."""
    return height - height.mean("x")


def fit_translation(height: xr.DataArray, t_from: float | None = None) -> Translation:
    """Least-squares rigid translation ``h = H(x) + c t`` over the snapshots with ``t >= t_from``.

    Needs at least two snapshots in the window.
    """
    window = height if t_from is None else height.sel(t=slice(t_from, None))
    if window.sizes["t"] < 2:
        raise ValueError("fit_translation needs at least two snapshots in the window")
    t = window["t"].values.astype(float)
    mean_h = window.mean("x").values
    tc = t - t.mean()
    speed = float(np.sum(tc * (mean_h - mean_h.mean())) / np.sum(tc * tc))
    base = window.mean("t") - speed * t.mean()
    shape = comoving_shape(base)
    fitted = base + speed * window["t"]
    relief = float(shape.max() - shape.min())
    misfit = float(np.abs(window - fitted).max())
    residual = misfit / relief if relief > 0 else misfit
    return Translation(speed, shape, residual, float(t[0]), float(t[-1]), int(t.size))


def mass_balance_error(
    times: Sequence[float],
    area: Sequence[float],
    flux: float,
    outflow: Sequence[float] | None = None,
    drained: Sequence[float] | None = None,
) -> float:
    """``max_t |A(t) - W t| / (W t_last)`` for the area ``A(t)`` under the height (closed cell).

    An open cell: the balance inflow = outflow + storage,
    ``max_t |W (t - t_0) - O(t) - (A(t) - A(t_0))| / (W (t_last - t_0))``, with ``O`` the outflow
    integrated from ``t_0``: from ``drained`` (the integral from any start, m2, e.g. a run's
    ``cumulative_outflow``) or else the cumulative trapezoidal integral of ``outflow`` (the area
    flux out at each time, m2/s; :func:`cumulative_outflow`).
    """
    if outflow is not None or drained is not None:
        t = np.asarray(times, dtype=float)
        a = np.asarray(area, dtype=float)
        poured = flux * (t - t[0])
        storage = a - a[0]
        if drained is not None:
            out = np.asarray(drained, dtype=float) - float(drained[0])
        else:
            assert outflow is not None
            out = cumulative_outflow(times, outflow)
        error = np.abs(poured - out - storage)
        return float(np.max(error) / poured[-1]) if poured[-1] > 0 else float(np.max(error))
    t = np.asarray(times, dtype=float)
    a = np.asarray(area, dtype=float)
    scale = flux * t[-1]
    return float(np.max(np.abs(a - flux * t)) / scale) if scale > 0 else float(np.max(np.abs(a)))


def cumulative_outflow(times: Sequence[float], outflow: Sequence[float]) -> np.ndarray:
    """``O(t_k) = int_{t_0}^{t_k} q_out dt`` by the trapezoidal rule over the samples (m2), 0 at ``t_0``.

    Second order in the sampling interval: its error is about ``dt^2 / 12`` of the integral of
    ``|q_out''|``, so the balance it closes is as good as the outflow series is fine.
    """
    t = np.asarray(times, dtype=float)
    q = np.asarray(outflow, dtype=float)
    return np.concatenate(([0.0], np.cumsum(0.5 * (q[1:] + q[:-1]) * np.diff(t))))


def shape_deviation(shape: xr.DataArray, reference: xr.DataArray) -> float:
    """``max |shape - reference|`` after removing both means, relative to the reference's relief."""
    a, b = comoving_shape(shape), comoving_shape(reference)
    return float(np.abs(a - b).max() / (b.max() - b.min()))
