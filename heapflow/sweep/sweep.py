"""Parameter sweeps: the cartesian product of scene values, one run each, on dask.distributed.

:func:`sweep` takes a scene and the values of the keys to vary, validates every
member's scene before anything starts, runs the members on a dask.distributed
cluster (a ``LocalCluster`` by default, or an existing scheduler by address)
and combines their results into one Dataset with a dimension per varied key
(named after the key, dots turned into underscores: ``source_drop_height``).

Each member keeps its steady results only (the scalar results of
:func:`heapflow.run` and its ``steady_shape``), unless ``snapshots`` asks for
every member's full run file.  With ``steady`` the members are not run: each
one's translating state is solved directly (:func:`heapflow.translating_state`),
in chunks of neighbours along the last varied key, one dask task a chunk, each
member started from the state of the one before it.  A member that fails is
recorded with its message and the sweep goes on.  With a path, every finished
member is written at once (atomically) to ``PATH.members/`` (a steady sweep's when
its chunk returns), so an interrupted or partly failed sweep rerun with the same
output skips the members already done; the combined file is written when the
sweep ends.  docs/output.md describes the file.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import xarray as xr

from ..io import write_netcdf
from ..io.signals import held_interrupts
from ..scene import (
    Scene,
    load_scene,
)
from .cluster import run_members
from .combine import combine
from .member import MemberResult
from .plan import SweepError, plan
from .store import (
    prepare_store,
    read_member,
    remove_store,
    store_identity,
)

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
    steady: bool = False,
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

    ``steady=True`` solves every member's translating state directly instead of running it
    (milliseconds a member; the PDE engine with a tracking funnel only, checked before the
    cluster starts): the results of :func:`heapflow.translating_state` (``translation_speed``,
    ``steady_shape``, the fixed point's iterations and residual, the leading eigenvalue), the
    run's other results NaN.  The members go to the workers in chunks along the last varied key,
    each member started from its neighbour's state (a fresh start where that fails).  An unstable
    state is done, its ``message`` saying "unstable: ...".  A steady sweep and a run sweep of the
    same scene and values are different sweeps (their stores are not mixed).
    """
    if isinstance(scene, str):
        scene = load_scene(scene)
    if workers is not None and scheduler is not None:
        raise SweepError("give either workers (a new local cluster) or scheduler (an existing one), not both")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise SweepError(f"workers: got {workers!r}; allowed: an integer >= 1")
    if snapshots and steady:
        raise SweepError("snapshots: a steady sweep solves its members' translating states, it has no run files")
    if snapshots and path is None:
        raise SweepError("snapshots: the members' run files go next to the output; give a path")
    values, members = plan(scene, vary, steady=steady)
    identity = store_identity(scene, values, steady)
    target = Path(path) if path is not None else None
    results: dict[int, MemberResult] = {}
    store: Path | None = None
    if target is not None:
        store, finished = prepare_store(target, identity, overwrite)
        if finished is not None:
            return finished
        for member in members:
            found = read_member(store, member, steady)
            if found is not None and found.status == "done":
                results[member.flat] = found
    todo = [m for m in members if m.flat not in results]
    if todo:
        run_members(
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
            steady=steady,
        )
    # Every member has its result: a Ctrl-C from here on is held until the file is complete and then
    # dropped, as a run's finish does (a KeyboardInterrupt inside the netCDF write or xarray's file
    # cache printed "Exception ignored" tracebacks; the sweep's result is there, so it is a success)
    with held_interrupts():
        ds = combine(scene, values, members, results, history=history, steady=steady)
        if target is not None and store is not None:
            write_netcdf(ds, target)
            if all(r.status == "done" for r in results.values()) and len(results) == len(members) and not snapshots:
                remove_store(store)
            ds = xr.load_dataset(target, engine="netcdf4")
    return ds
