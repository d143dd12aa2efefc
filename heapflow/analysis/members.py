"""The members of a sweep file: what varies, each member's scene, and the paper's form fitted to every member.

A sweep file (``heapflow sweep``, product ``"sweep"``) has one dimension per varied scene key
(``source.drop_height`` becomes ``source_drop_height``; the coordinate's ``comment`` and the
global ``sweep_vary`` attribute name the key) and, when the members share a grid,
``steady_shape(<sweep dims>, x)``.  :func:`fit_members` fits every member's steady shape with
:func:`heapflow.analysis.fitting.fit_profile`, one profile at a time, so one member whose fit
fails gives NaN there instead of failing the sweep's fit.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import xarray as xr

from .fitting import fit_profile

if TYPE_CHECKING:
    from ..scene import Scene

__all__ = ["Varied", "fit_members", "is_sweep", "member_scene", "members", "varied"]

#: status flag of a member that is done (heapflow.sweep.plan.STATUS; analysis may not import the sweep)
DONE = 1


@dataclass(frozen=True)
class Varied:
    """One varied scene key of a sweep file."""

    key: str  #: the scene key, e.g. source.drop_height
    dim: str  #: its dimension in the file, e.g. source_drop_height
    values: list[Any]  #: the members' values, in the file's order
    units: str  #: the key's units ("" for a choice such as source.position)
    long_name: str  #: the key's description


def is_sweep(ds: xr.Dataset) -> bool:
    """Whether ``ds`` is a sweep file of heapflow's."""
    return ds.attrs.get("product") == "sweep" and "status" in ds


def varied(ds: xr.Dataset) -> list[Varied]:
    """The varied keys of a sweep file, in the order of its dimensions."""
    if not is_sweep(ds):
        raise ValueError("not a sweep file (no product = sweep and status)")
    keys = [k for k, _ in json.loads(str(ds.attrs["sweep_vary"]))] if "sweep_vary" in ds.attrs else []
    out = []
    for i, dim in enumerate(ds["status"].dims):
        dim = str(dim)
        key = keys[i] if i < len(keys) else dim
        attrs = ds[dim].attrs
        out.append(
            Varied(key, dim, ds[dim].values.tolist(), str(attrs.get("units", "")), str(attrs.get("long_name", key)))
        )
    return out


def members(ds: xr.Dataset) -> Iterator[dict[str, Any]]:
    """Every member's index: {dimension: position}, in the file's order (the last dimension fastest)."""
    dims = [str(d) for d in ds["status"].dims]
    for index in np.ndindex(*(ds.sizes[d] for d in dims)):
        yield dict(zip(dims, (int(i) for i in index), strict=True))


def member_scene(ds: xr.Dataset, base: Scene, index: dict[str, int]) -> Scene:
    """The scene a member ran: the file's base scene with the member's values of the varied keys."""
    return base.with_overrides({v.key: v.values[index[v.dim]] for v in varied(ds)})


def _fit_or_none(profile: xr.DataArray, exclude: float) -> xr.Dataset | None:
    if not np.all(np.isfinite(profile.values)):
        return None
    try:
        return fit_profile(profile, exclude=exclude)
    except ValueError:
        return None


def _member_radius(ds: xr.Dataset, index: dict[str, int]) -> float:
    """A member's funnel radius (its scene's ``source.radius``), 0 when the file has no readable scene."""
    from ..io.netcdf import scene_of

    try:
        return float(member_scene(ds, scene_of(ds), index).source.radius)
    except Exception:
        return 0.0


def fit_members(ds: xr.Dataset, exclude: float | None = None) -> xr.Dataset:
    """``fit_profile`` of every member's steady shape, along the sweep's dimensions.

    ``exclude`` (m): the points closer to the source that are left out; by default each member's
    funnel radius, where its grains land (``source.radius``, which a sweep may vary).

    Returns the fit's variables (theta_c, xi, amplitude and their standard errors, the fit's
    rms residual, start and the dip, and whatever else ``fit_profile`` gives) with the sweep's
    coordinates; NaN (or an empty string) where a member is not done, has no steady shape or
    its fit fails, counted in the attribute ``members_not_fitted``.  ValueError when the sweep
    holds no steady shapes (its members do not share one grid).
    """
    if "steady_shape" not in ds:
        raise ValueError(f"the sweep holds no steady_shape to fit ({ds.attrs.get('steady_shape', 'none written')})")
    dims = [str(d) for d in ds["status"].dims]
    shape = tuple(ds.sizes[d] for d in dims)
    fits: dict[tuple[int, ...], xr.Dataset] = {}
    for index in members(ds):
        if int(ds["status"].isel(index)) != DONE:
            continue
        skip = _member_radius(ds, index) if exclude is None else exclude
        fit = _fit_or_none(ds["steady_shape"].isel(index).load(), skip)
        if fit is not None:
            fits[tuple(index[d] for d in dims)] = fit
    if not fits:
        raise ValueError("no member's steady shape could be fitted")
    first = next(iter(fits.values()))
    data: dict[str, xr.DataArray] = {}
    for name, var in first.data_vars.items():
        if var.ndim != 0:
            continue  # only per-profile scalars go along the sweep's dimensions
        text = var.dtype.kind in "OUS"
        values = np.full(shape, "" if text else math.nan, dtype=object if text else float)
        for where, fit in fits.items():
            if name in fit:
                values[where] = fit[name].item() if text else float(fit[name])
        data[str(name)] = xr.DataArray(values, dims=dims, attrs=dict(var.attrs))
    out = xr.Dataset(data, coords={d: ds[d] for d in dims})
    out.attrs.update(first.attrs)
    out.attrs["members_fitted"] = str(len(fits))
    out.attrs["members_not_fitted"] = str(int(np.prod(shape)) - len(fits))
    return out
