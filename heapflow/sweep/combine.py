"""Combining the members' results into one CF Dataset with a dimension per varied key."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import xarray as xr

from ..io import declared_attributes, global_attributes, history_line
from ..scene import (
    KeySpec,
    Scene,
)
from .member import MemberResult
from .plan import STATUS, SWEEP_MODELS, Member, dimension_name, result_names, vary_spec


def combine(
    scene: Scene,
    values: Mapping[str, list[Any]],
    members: list[Member],
    results: Mapping[int, MemberResult],
    *,
    history: str | None = None,
    steady: bool = False,
) -> xr.Dataset:
    """The sweep's Dataset from its members' results (members without one are pending); ``steady``: the
    members are translating states solved directly, with the results of ``STEADY_RESULTS`` too."""
    names = result_names(steady)
    keys = list(values)
    dims = tuple(dimension_name(k) for k in keys)
    shape = tuple(len(values[k]) for k in keys)
    status = np.full(shape, STATUS["pending"], dtype=np.int8)
    message = np.full(shape, "", dtype=object)
    stop_reason = np.full(shape, "", dtype=object)
    wall = np.full(shape, math.nan)
    scalars = {name: np.full(shape, math.nan) for name in names}
    grids = {_grid_key(m.scene) for m in members}
    x = distance = None
    for found in results.values():
        if found.x is not None:
            x, distance = found.x, found.distance
            break
    shared = len(grids) == 1 and x is not None
    shapes = np.full((*shape, len(x) if shared and x is not None else 0), math.nan)
    for member in members:
        result = results.get(member.flat)
        if result is None:
            continue
        i = member.index
        status[i] = STATUS[result.status]
        message[i] = result.message
        stop_reason[i] = result.stop_reason
        wall[i] = result.wall
        for name in names:
            scalars[name][i] = result.value(name)
        if shared and result.steady_shape is not None:
            shapes[i] = result.steady_shape
    coords: dict[str, Any] = {}
    for key, dim in zip(keys, dims, strict=True):
        spec = vary_spec(key)
        array = np.array(values[key], dtype=object if spec.kind == "str" else None)
        coords[dim] = xr.Variable(dim, array, attrs=_coordinate_attributes(key, spec))
    data: dict[str, Any] = {
        "status": (dims, status),
        "message": (dims, message),
        "stop_reason": (dims, stop_reason),
        "member_wall_time": (dims, wall),
        **{name: (dims, scalars[name]) for name in names},
    }
    if shared:
        coords["x"] = ("x", x)
        coords["distance"] = ("x", distance)
        data["steady_shape"] = ((*dims, "x"), shapes)
    ds = xr.Dataset(data, coords=coords)
    for var in ds.variables:
        if str(var) not in dims:
            ds[var].attrs.update(declared_attributes(str(var)))
    ds["status"].attrs.update(
        flag_values=np.array(list(STATUS.values()), dtype=np.int8), flag_meanings=" ".join(STATUS)
    )
    for var in ("status", "message", "stop_reason"):
        del ds[var].attrs["units"]  # a flag has no units (CF 3.5), nor has text
    if "steady_shape" in ds:
        ds["steady_shape"].attrs["coordinates"] = "distance"
    done = int((status == STATUS["done"]).sum())
    failed = int((status == STATUS["failed"]).sum())
    attrs = global_attributes(scene, f"heapflow sweep: {scene.name} over {', '.join(keys)}", "sweep")
    call = f"heapflow.sweep(load_scene({scene.name!r}), vary={dict(values)!r}{', steady=True' if steady else ''})"
    attrs["history"] = history or history_line(call)
    attrs.update(
        sweep_model=SWEEP_MODELS[steady],
        sweep_keys=", ".join(keys),
        sweep_vary=json.dumps([[k, v] for k, v in values.items()]),
        members_total=str(len(members)),
        members_done=str(done),
        members_failed=str(failed),
        steady_shape=(
            "on the members' common grid x"
            if shared
            else "left out: the members do not share one grid (numerics.nx, cell.width, source.position or engine vary)"
        ),
    )
    ds.attrs.update(attrs)
    return ds


def _grid_key(scene: Scene) -> tuple[Any, ...]:
    if scene.engine == "automaton":
        return ("automaton", scene.cell.width, scene.material.jump_length, scene.source.position)
    return ("pde", scene.cell.width, scene.numerics.nx, scene.source.position)


def _coordinate_attributes(key: str, spec: KeySpec) -> dict[str, str]:
    attrs = {"long_name": spec.description, "comment": f"scene key {key}, varied by the sweep"}
    if spec.kind != "str":
        attrs["units"] = spec.units
    return attrs
