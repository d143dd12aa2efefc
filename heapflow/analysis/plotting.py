"""Figures from heapflow files: profiles over time, the steady shape with the paper's form fitted to it.

Matplotlib (a dependency of py-pde) through its object interface: a
:class:`matplotlib.figure.Figure` rendered by the Agg canvas, so figures are made
without a display and the caller's pyplot backend is left as it was.  Axes carry
the variables' units from the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr
from matplotlib.figure import Figure

from ..io import open_output
from .fitting import fit_profile, paper_form

__all__ = ["plot_file", "plot_fit"]


def plot_fit(ax: Any, profile: xr.DataArray, fit: xr.Dataset) -> None:
    """Goodness of fit: the profile against the distance from the source, the fitted form, and the residual."""
    d = profile["distance"].values
    order = np.argsort(d)
    units = profile.attrs.get("units", "m")
    ax.plot(d[order] * 100, profile.values[order] * 100, ".", ms=3, label=profile.name or "profile")
    origin = float(fit["fit_origin"])
    x = np.linspace(float(fit["fit_start"]), d.max(), 200)
    model = paper_form(x - origin, float(fit["amplitude"]), float(fit["theta_c"]), float(fit["xi"]))
    ax.plot(
        x * 100,
        model * 100,
        "-",
        label=f"fit: theta_c = {float(fit['theta_c']):.4g}, xi = {float(fit['xi']) * 100:.3g} cm",
    )
    if float(fit["dip_depth"]) > 0:
        ax.axvline(float(fit["dip_extent"]) * 100, color="0.6", ls=":", label="rim of the dip")
    ax.set_xlabel("distance from the source (cm)")
    ax.set_ylabel(f"{profile.attrs.get('long_name', profile.name)} (c{units})")
    ax.legend(fontsize=8)


def plot_file(path: str | Path, out: str | Path, snapshots: int = 8) -> Path:
    """Write a PNG: the height profiles at ``snapshots`` times, and the steady shape (or the last
    profile) with the paper's form fitted to it."""
    with open_output(path) as ds:
        ds = ds.load()
    has_time = "height" in ds and "t" in ds["height"].dims
    fig = Figure(figsize=(11 if has_time else 6, 4))
    axes = fig.subplots(1, 2 if has_time else 1, squeeze=False)
    axes = axes[0]
    if has_time:
        ax = axes[0]
        times = ds["t"].values
        picks = np.unique(np.linspace(0, times.size - 1, min(snapshots, times.size)).round().astype(int))
        for k in picks:
            ax.plot(ds["x"].values * 100, ds["height"].isel(t=k).values * 100, label=f"t = {times[k]:g} s")
        ax.set_xlabel("x, position in the cell (cm)")
        ax.set_ylabel("height of the heap surface (cm)")
        ax.set_title(ds.attrs.get("title", ""), fontsize=9)
        ax.legend(fontsize=7)
    if "steady_shape" in ds:
        profile = ds["steady_shape"]
    elif has_time:
        profile = ds["height"].isel(t=-1)
    else:
        profile = ds["height"]
    ax = axes[-1]
    try:
        plot_fit(ax, profile, fit_profile(profile))
    except ValueError as exc:
        ax.text(0.5, 0.5, f"no fit: {exc}", transform=ax.transAxes, ha="center", fontsize=8)
    ax.set_title(f"{profile.name}: the paper's form fitted beyond the dip", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=120)
    return out
