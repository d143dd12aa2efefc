"""Parameter sweeps: the cartesian product of scene values, one run each, on dask.distributed.

:func:`sweep` takes a scene and the values of the keys to vary, validates every
member's scene before anything starts, runs the members on a dask.distributed
cluster (a ``LocalCluster`` by default, or an existing scheduler by address)
and combines their results into one Dataset with a dimension per varied key
(named after the key, dots turned into underscores: ``source_drop_height``).

Each member keeps its steady results only (the scalar results of
:func:`heapflow.run` and its ``steady_shape``), unless ``snapshots`` asks for
every member's full run file.  A member that fails is recorded with its message
and the sweep goes on.  With a path, every finished member is written at once
(atomically) to ``PATH.members/``, so an interrupted or partly failed sweep
rerun with the same output skips the members already done; the combined file
is written when the sweep ends.  docs/output.md describes the file.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import xarray as xr

from ..driver import run
from ..io import OutputFileError, declared_attributes, global_attributes, history_line, write_netcdf
from ..scene import (
    SCHEMA,
    TOP_LEVEL,
    KeySpec,
    Scene,
    SceneError,
    check_resources,
    load_scene,
    parse_override,
    scene_from_toml,
)
from ..scene.scene import _coerce

if TYPE_CHECKING:
    from distributed import Client

__all__ = ["RESULTS", "STATUS", "Member", "SweepError", "dimension_name", "parse_vary", "plan", "sweep"]

#: Scalar results of a run that a sweep keeps per member (NaN where a member has none).
RESULTS = (
    "translation_speed",
    "steady_time",
    "translation_residual",
    "mass_balance_error",
    "deviation_from_analytic",
)

#: The ``status`` flag of a member: its values and their meanings.
STATUS = {"pending": 0, "done": 1, "failed": 2}

#: Keys a sweep cannot vary (free text, or a list).
_NOT_VARIED = ("title", "description", "output.variables")

_MANIFEST = "sweep.json"


class SweepError(ValueError):
    """A sweep that cannot start: bad workers or scheduler, or an unreachable cluster."""


def dimension_name(key: str) -> str:
    """The sweep dimension of a scene key: dots turned into underscores."""
    return key.replace(".", "_")


def _spec(key: str) -> KeySpec:
    section, _, name = key.partition(".")
    if key in _NOT_VARIED:
        raise SceneError(key, "cannot be varied in a sweep; vary a number or a choice of the scene instead")
    if not name:
        if section in TOP_LEVEL:
            return TOP_LEVEL[section]
        raise SceneError(key, "a key to vary must be dotted, e.g. source.drop_height (or engine)")
    if section not in SCHEMA:
        raise SceneError(key, "unknown section; allowed: " + ", ".join(SCHEMA))
    if name not in SCHEMA[section]:
        raise SceneError(key, f"unknown key; allowed keys in [{section}]: " + ", ".join(SCHEMA[section]))
    return SCHEMA[section][name]


def _range(key: str, spec: KeySpec, text: str) -> list[Any]:
    """``start:stop:count``: count values from start to stop, both included."""
    parts = text.split(":")
    form = f"got {text!r}; a range is start:stop:count (count values, both ends included)"
    if len(parts) != 3:
        raise SceneError(key, form)
    bounds = [parse_override(f"v={p}")[1] for p in parts]
    start, stop, count = bounds
    numeric = all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in (start, stop))
    if not numeric or isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 10**6:
        raise SceneError(key, form + " with numbers start, stop and an integer count >= 1")
    values = [float(v) for v in np.linspace(float(start), float(stop), count)] if count > 1 else [float(start)]
    if spec.kind == "int":
        if not all(v.is_integer() for v in values):
            shown = ", ".join(f"{v:g}" for v in values[:4]) + (", ..." if count > 4 else "")
            raise SceneError(key, f"range {text} gives {shown}, not all integers; allowed: {spec.allowed}")
        return [int(v) for v in values]
    return values


def parse_vary(text: str) -> tuple[str, list[Any]]:
    """Parse a command-line ``KEY=v1,v2,...`` or ``KEY=start:stop:count`` into the key and its values.

    Each value is read like ``--set`` reads one (as TOML, else a bare string) and
    checked against the key's declaration; the range form is for numeric keys.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or not raw.strip():
        raise SceneError(
            text, "--vary must look like KEY=v1,v2,... or KEY=start:stop:count, e.g. source.drop_height=0.01:0.14:14"
        )
    spec = _spec(key)
    raw = raw.strip()
    if spec.kind in ("float", "int") and ":" in raw and "," not in raw:
        return key, _range(key, spec, raw)
    return key, [parse_override(f"{key}={item}")[1] for item in raw.split(",")]


def _check_vary(vary: Mapping[str, Sequence[Any]]) -> dict[str, list[Any]]:
    """Each key declared and variable, each value valid for its key, no value twice."""
    if not vary:
        raise SceneError("--vary", "nothing to vary; give at least one KEY=v1,v2,...")
    out: dict[str, list[Any]] = {}
    for key, values in vary.items():
        spec = _spec(str(key))
        if isinstance(values, (str, bytes)) or not isinstance(values, Sequence | np.ndarray) or len(values) == 0:
            raise SceneError(str(key), f"got {values!r}; give a non-empty list of values, each {spec.allowed}")
        checked = [_coerce(str(key), spec, v.item() if isinstance(v, np.generic) else v) for v in values]
        if len(set(checked)) != len(checked):
            repeated = sorted({v for v in checked if checked.count(v) > 1}, key=str)
            raise SceneError(str(key), f"value {repeated[0]!r} given twice; each value of a varied key once")
        out[str(key)] = checked
    return out


@dataclass(frozen=True)
class Member:
    """One member of a sweep: its position along the sweep dimensions and its scene."""

    index: tuple[int, ...]
    flat: int
    overrides: dict[str, Any]
    scene: Scene

    def label(self) -> str:
        return ", ".join(f"{dimension_name(k)}={v!r}" for k, v in self.overrides.items())


def plan(scene: Scene, vary: Mapping[str, Sequence[Any]]) -> tuple[dict[str, list[Any]], list[Member]]:
    """The checked values and every member of the sweep, each member's scene validated and its
    resources checked (as :func:`heapflow.run` will), so that a bad member is refused before any run."""
    values = _check_vary(vary)
    keys = list(values)
    shape = tuple(len(values[k]) for k in keys)
    members = []
    for flat, index in enumerate(np.ndindex(*shape)):
        overrides = {k: values[k][i] for k, i in zip(keys, index, strict=True)}
        member = scene.with_overrides(overrides)
        check_resources(member, "run")
        members.append(Member(tuple(int(i) for i in index), flat, overrides, member))
    return values, members


# --------------------------------------------------------------------------
# what runs on a worker
# --------------------------------------------------------------------------


def run_member(scene_toml: str, name: str, path: str | None) -> dict[str, Any]:
    """Run one member's scene (on a dask worker) and return its steady results, or its failure.

    The scene travels as TOML text; ``path``, when given, receives the member's full run file.
    """
    started = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:  # kept with the member, not printed by its worker
        warnings.simplefilter("always")
        try:
            ds = run(scene_from_toml(scene_toml, name), path, progress=False, overwrite=True)
        except Exception as exc:
            message = f"{type(exc).__name__}: {exc}" + _warned(caught, "; ")
            return {"status": "failed", "message": message, "wall": time.perf_counter() - started}
    if str(ds.attrs["stop_reason"]).startswith("interrupted"):  # Ctrl-C reached the worker too: not a result
        return {"status": "interrupted", "message": "", "wall": time.perf_counter() - started}
    out: dict[str, Any] = {
        "status": "done",
        "message": _warned(caught, ""),
        "stop_reason": str(ds.attrs["stop_reason"]),
        "wall": time.perf_counter() - started,
        "x": ds["x"].values,
        "distance": ds["distance"].values,
        "steady_shape": ds["steady_shape"].values if "steady_shape" in ds else None,
    }
    for result in RESULTS:
        out[result] = float(ds[result]) if result in ds else math.nan
    return out


def _warned(caught: list[warnings.WarningMessage], lead: str) -> str:
    """The first warning a member's run raised, and how many followed, as text ('' if none)."""
    if not caught:
        return ""
    first = caught[0]
    more = f" (and {len(caught) - 1} more warnings)" if len(caught) > 1 else ""
    return f"{lead}{first.category.__name__}: {str(first.message).splitlines()[0]}{more}"


# --------------------------------------------------------------------------
# the member store: one small file per finished member
# --------------------------------------------------------------------------


def store_path(path: Path) -> Path:
    """Where the members of a sweep written to ``path`` are kept until it is complete."""
    return path.with_name(path.name + ".members")


def _member_file(store: Path, member: Member) -> Path:
    return store / f"member-{member.flat:06d}.nc"


def _run_file(store: Path, member: Member) -> Path:
    return store / f"run-{member.flat:06d}.nc"


def _identity(scene: Scene, values: Mapping[str, list[Any]]) -> dict[str, Any]:
    return {"scene": scene.to_toml(), "vary": [[k, v] for k, v in values.items()]}


def _member_dataset(member: Member, result: dict[str, Any]) -> xr.Dataset:
    data: dict[str, Any] = {name: ((), result.get(name, math.nan)) for name in RESULTS}
    coords: dict[str, Any] = {}
    if result.get("x") is not None:
        coords = {"x": ("x", result["x"]), "distance": ("x", result["distance"])}
        if result.get("steady_shape") is not None:
            data["steady_shape"] = ("x", result["steady_shape"])
    ds = xr.Dataset(data, coords=coords)
    for name in ds.variables:
        ds[name].attrs.update(declared_attributes(str(name)))
    ds.attrs.update(global_attributes(member.scene, f"heapflow sweep member {member.flat}", "sweep_member"))
    ds.attrs.update(
        status=result["status"],
        message=result["message"],
        stop_reason=result.get("stop_reason", ""),
        wall_time_seconds=repr(float(result["wall"])),
    )
    return ds


def _read_member(store: Path, member: Member) -> dict[str, Any] | None:
    """A finished member's result from the store, or None (not there, or made for another scene)."""
    file = _member_file(store, member)
    if not file.is_file():
        return None
    try:
        ds = xr.load_dataset(file, engine="netcdf4")
    except Exception:  # a file that cannot be read is run again
        return None
    if ds.attrs.get("scene") != member.scene.to_toml():
        return None
    out: dict[str, Any] = {
        "status": str(ds.attrs["status"]),
        "message": str(ds.attrs.get("message", "")),
        "stop_reason": str(ds.attrs.get("stop_reason", "")),
        "wall": float(ds.attrs.get("wall_time_seconds", "nan")),
        "x": ds["x"].values if "x" in ds else None,
        "distance": ds["distance"].values if "distance" in ds else None,
        "steady_shape": ds["steady_shape"].values if "steady_shape" in ds else None,
    }
    for result in RESULTS:
        out[result] = float(ds[result])
    return out


def _prepare(path: Path, identity: dict[str, Any], overwrite: bool) -> tuple[Path, xr.Dataset | None]:
    """Make the member store ready; return it, and the finished output when there is nothing to do."""
    store = store_path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise OutputFileError(f"output {str(path)!r}: folder {str(folder)!r} does not exist")
    if overwrite:
        path.unlink(missing_ok=True)
        _remove_store(store)
    manifest = store / _MANIFEST
    if store.is_dir() and manifest.is_file():
        try:
            stored = json.loads(manifest.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            stored = None
        if stored != identity:
            raise OutputFileError(
                f"output {str(path)!r}: {str(store)!r} holds the members of another sweep (scene or --vary differ); "
                "give that sweep to continue it, or pass --overwrite to start again"
            )
        return store, None
    if path.exists():
        try:
            done = xr.load_dataset(path, engine="netcdf4")
        except Exception as exc:
            raise OutputFileError(f"output {str(path)!r}: exists and is not a readable sweep file ({exc})") from None
        same = done.attrs.get("product") == "sweep" and done.attrs.get("scene") == identity["scene"]
        if not same or json.loads(str(done.attrs.get("sweep_vary", "null"))) != identity["vary"]:
            raise OutputFileError(
                f"output {str(path)!r}: exists and holds another sweep or file; pass --overwrite to replace it"
            )
        if int(done.attrs.get("members_done", -1)) == int(done["status"].size):
            return store, done
        raise OutputFileError(
            f"output {str(path)!r}: some members are not done and their store {str(store)!r} is gone; "
            "pass --overwrite to run the sweep again"
        )
    return store, None


def _create_store(store: Path, identity: dict[str, Any]) -> None:
    """Make the member store with its manifest (what sweep it belongs to), unless it is there."""
    manifest = store / _MANIFEST
    if manifest.is_file():
        return
    store.mkdir(exist_ok=True)
    tmp = manifest.with_suffix(".json.part")
    tmp.write_text(json.dumps(identity), encoding="utf-8")
    os.replace(tmp, manifest)


def _remove_store(store: Path) -> None:
    """Remove a member store: only the files a sweep writes there."""
    if not store.is_dir():
        return
    for pattern in ("member-*.nc", "run-*.nc", "run-*.nc.part", ".member-*.part", ".run-*.part", _MANIFEST):
        for file in store.glob(pattern):
            file.unlink()
    with_others = any(store.iterdir())
    if not with_others:
        store.rmdir()


# --------------------------------------------------------------------------
# the sweep
# --------------------------------------------------------------------------


def sweep(
    scene: Scene | str,
    vary: Mapping[str, Sequence[Any]],
    path: str | os.PathLike[str] | None = None,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    snapshots: bool = False,
    overwrite: bool = False,
    history: str | None = None,
) -> xr.Dataset:
    """Run every combination of the ``vary`` values on ``scene`` and return the combined Dataset.

    ``vary`` maps dotted scene keys to their values, e.g.
    ``{"source.drop_height": [0.01, 0.05], "material.restitution": [0.5, 0.6]}``;
    every value is checked like a scene file's and every member's scene validated
    before any cluster starts (:class:`SceneError` on the first bad one).  The members
    run on a new ``LocalCluster`` of ``workers`` processes (default: one per core, at
    most one per member) or on the dask scheduler at ``scheduler``, which must see the
    same file system when ``snapshots`` or a path is used.  A failed member is recorded
    (``status`` failed, ``message``) and the sweep goes on.

    With ``path`` the combined Dataset is written there; finished members are kept in
    ``path.members/`` until every member is done, and a rerun with the same scene and
    values skips them (an existing output of another sweep is refused unless
    ``overwrite``).  ``snapshots=True`` keeps each member's full run file in
    ``path.members/run-NNNNNN.nc`` (a path is then required).
    """
    if isinstance(scene, str):
        scene = load_scene(scene)
    if workers is not None and scheduler is not None:
        raise SweepError("give either workers (a new local cluster) or scheduler (an existing one), not both")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise SweepError(f"workers: got {workers!r}; allowed: an integer >= 1")
    if snapshots and path is None:
        raise SweepError("snapshots: the members' run files go next to the output; give a path")
    values, members = plan(scene, vary)
    identity = _identity(scene, values)
    target = Path(path) if path is not None else None
    results: dict[int, dict[str, Any]] = {}
    store: Path | None = None
    if target is not None:
        store, finished = _prepare(target, identity, overwrite)
        if finished is not None:
            return finished
        for member in members:
            found = _read_member(store, member)
            if found is not None and found["status"] == "done":
                results[member.flat] = found
    todo = [m for m in members if m.flat not in results]
    if todo:
        _run_members(
            todo,
            results,
            store,
            identity,
            workers=workers,
            scheduler=scheduler,
            progress=progress,
            snapshots=snapshots,
            already=len(results),
            total=len(members),
        )
    ds = combine(scene, values, members, results, history=history)
    if target is not None and store is not None:
        write_netcdf(ds, target)
        if all(r["status"] == "done" for r in results.values()) and len(results) == len(members) and not snapshots:
            _remove_store(store)
        ds = xr.load_dataset(target, engine="netcdf4")
    return ds


def _client(workers: int | None, scheduler: str | None, n_members: int) -> tuple[Client, Any]:
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, ValueError, TypeError) as exc:
            raise SweepError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
    n = workers if workers is not None else max(1, min(os.cpu_count() or 1, n_members))
    cluster = LocalCluster(
        n_workers=n,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.ERROR,
    )
    try:
        return Client(cluster), cluster
    except BaseException:
        cluster.close()
        raise


def _run_members(
    todo: list[Member],
    results: dict[int, dict[str, Any]],
    store: Path | None,
    identity: dict[str, Any],
    *,
    workers: int | None,
    scheduler: str | None,
    progress: bool,
    snapshots: bool,
    already: int,
    total: int,
) -> None:
    from distributed import as_completed
    from tqdm.auto import tqdm

    client, cluster = _client(workers, scheduler, len(todo))
    if store is not None:  # once the cluster is there: a sweep that cannot start leaves nothing behind
        try:
            _create_store(store, identity)
        except BaseException:
            client.close()
            if cluster is not None:
                cluster.close()
            raise
    bar = tqdm(
        total=total,
        initial=already,
        unit="member",
        desc="heapflow sweep",
        disable=None if progress else True,
        mininterval=0.5,
    )
    try:
        futures = {}
        for member in todo:
            run_path = str(_run_file(store, member)) if snapshots and store is not None else None
            future = client.submit(run_member, member.scene.to_toml(), member.scene.name, run_path, pure=False)
            futures[future] = member
        for future in as_completed(futures):
            member = futures[future]
            try:
                result = future.result()
            except Exception as exc:  # the worker died, or the task could not run
                result = {"status": "failed", "message": f"{type(exc).__name__}: {exc}", "wall": math.nan}
            if result["status"] == "interrupted":
                continue  # still pending: a rerun runs it
            results[member.flat] = result
            if store is not None:
                write_netcdf(_member_dataset(member, result), _member_file(store, member))
            bar.update(1)
            if result["status"] == "failed" and not bar.disable:
                bar.write(f"heapflow sweep: member {member.label()} failed: {result['message']}")
    finally:
        bar.close()
        client.close()
        if cluster is not None:
            cluster.close()


def combine(
    scene: Scene,
    values: Mapping[str, list[Any]],
    members: list[Member],
    results: Mapping[int, dict[str, Any]],
    *,
    history: str | None = None,
) -> xr.Dataset:
    """The sweep's Dataset from its members' results (members without one are pending)."""
    keys = list(values)
    dims = tuple(dimension_name(k) for k in keys)
    shape = tuple(len(values[k]) for k in keys)
    status = np.full(shape, STATUS["pending"], dtype=np.int8)
    message = np.full(shape, "", dtype=object)
    stop_reason = np.full(shape, "", dtype=object)
    wall = np.full(shape, math.nan)
    scalars = {name: np.full(shape, math.nan) for name in RESULTS}
    grids = {_grid_key(m.scene) for m in members}
    x = distance = None
    for found in results.values():
        if found.get("x") is not None:
            x, distance = found["x"], found["distance"]
            break
    shared = len(grids) == 1 and x is not None
    shapes = np.full((*shape, len(x) if shared and x is not None else 0), math.nan)
    for member in members:
        result = results.get(member.flat)
        if result is None:
            continue
        i = member.index
        status[i] = STATUS[result["status"]]
        message[i] = result["message"]
        stop_reason[i] = result.get("stop_reason", "")
        wall[i] = result["wall"]
        for name in RESULTS:
            scalars[name][i] = result.get(name, math.nan)
        if shared and result.get("steady_shape") is not None:
            shapes[i] = result["steady_shape"]
    coords: dict[str, Any] = {}
    for key, dim in zip(keys, dims, strict=True):
        spec = _spec(key)
        array = np.array(values[key], dtype=object if spec.kind == "str" else None)
        coords[dim] = xr.Variable(dim, array, attrs=_coordinate_attributes(key, spec))
    data: dict[str, Any] = {
        "status": (dims, status),
        "message": (dims, message),
        "stop_reason": (dims, stop_reason),
        "member_wall_time": (dims, wall),
        **{name: (dims, scalars[name]) for name in RESULTS},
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
    attrs["history"] = history or history_line(f"heapflow.sweep(load_scene({scene.name!r}), vary={dict(values)!r})")
    attrs.update(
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
