"""The member store ``PATH.members/``: one file per finished member, so that a rerun skips them."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import xarray as xr

from ..io import OutputFileError, declared_attributes, global_attributes, output_folder, write_netcdf
from ..scene import (
    Scene,
)
from .member import MemberResult
from .plan import SWEEP_MODELS, Member, result_names

#: The store's record of which sweep it belongs to.
MANIFEST = "sweep.json"


# --------------------------------------------------------------------------
# the member store: one small file per finished member
# --------------------------------------------------------------------------


def store_path(path: Path) -> Path:
    """Where the members of a sweep written to ``path`` are kept until it is complete."""
    return path.with_name(path.name + ".members")


def member_file(store: Path, member: Member) -> Path:
    return store / f"member-{member.flat:06d}.nc"


def run_file(store: Path, member: Member) -> Path:
    return store / f"run-{member.flat:06d}.nc"


def store_identity(scene: Scene, values: Mapping[str, list[Any]], steady: bool = False) -> dict[str, Any]:
    """What a store (and a finished sweep file) belongs to: the scene, the varied values and, for a steady
    sweep, its model (a run sweep's identity is as before steady sweeps existed, so old stores continue)."""
    identity: dict[str, Any] = {"scene": scene.to_toml(), "vary": [[k, v] for k, v in values.items()]}
    if steady:
        identity["model"] = SWEEP_MODELS[True]
    return identity


def identity_model(identity: Mapping[str, Any]) -> str:
    """The sweep model of a store identity: "run" or "translating state"."""
    return str(identity.get("model", SWEEP_MODELS[False]))


def member_dataset(member: Member, result: MemberResult, steady: bool = False) -> xr.Dataset:
    """The file of a finished (or failed) member in the store."""
    data: dict[str, Any] = {name: ((), result.value(name)) for name in result_names(steady)}
    coords: dict[str, Any] = {}
    if result.x is not None:
        coords = {"x": ("x", result.x), "distance": ("x", result.distance)}
        if result.steady_shape is not None:
            data["steady_shape"] = ("x", result.steady_shape)
    ds = xr.Dataset(data, coords=coords)
    for name in ds.variables:
        ds[name].attrs.update(declared_attributes(str(name)))
    ds.attrs.update(global_attributes(member.scene, f"heapflow sweep member {member.flat}", "sweep_member"))
    ds.attrs.update(
        status=result.status,
        message=result.message,
        stop_reason=result.stop_reason,
        wall_time_seconds=repr(float(result.wall)),
        sweep_model=SWEEP_MODELS[steady],
    )
    return ds


def write_member(store: Path, member: Member, result: MemberResult, steady: bool = False) -> None:
    """Write a member's file to the store (atomically), under a lock of this process only: with a dask
    Client active, xarray would take a ``distributed.Lock`` on the scheduler for every netCDF write, a
    round trip through the busy scheduler each time (measured: 60-170 ms a member file on 2 busy cores,
    6 ms without), and no other process writes the file."""
    import dask

    with dask.config.set(scheduler="synchronous"):
        write_netcdf(member_dataset(member, result, steady), member_file(store, member))


def read_member(store: Path, member: Member, steady: bool = False) -> MemberResult | None:
    """A finished member's result from the store, or None (not there, or made for another scene or model)."""
    file = member_file(store, member)
    if not file.is_file():
        return None
    try:
        ds = xr.load_dataset(file, engine="netcdf4")
    except Exception:  # a file that cannot be read is run again
        return None
    if ds.attrs.get("scene") != member.scene.to_toml():
        return None
    if ds.attrs.get("sweep_model", SWEEP_MODELS[False]) != SWEEP_MODELS[steady]:
        return None
    status = str(ds.attrs["status"])
    if status not in ("done", "failed"):
        return None
    return MemberResult(
        "done" if status == "done" else "failed",
        str(ds.attrs.get("message", "")),
        float(ds.attrs.get("wall_time_seconds", "nan")),
        str(ds.attrs.get("stop_reason", "")),
        {name: float(ds[name]) for name in result_names(steady) if name in ds},
        ds["x"].values if "x" in ds else None,
        ds["distance"].values if "distance" in ds else None,
        ds["steady_shape"].values if "steady_shape" in ds else None,
    )


def prepare_store(path: Path, identity: dict[str, Any], overwrite: bool) -> tuple[Path, xr.Dataset | None]:
    """Make the member store ready; return it, and the finished output when there is nothing to do."""
    store = store_path(path)
    output_folder(path)
    if overwrite:  # the old output stays until the new one replaces it (write_netcdf renames into place)
        remove_store(store)
        return store, None
    manifest = store / MANIFEST
    if store.is_dir() and manifest.is_file():
        try:
            stored = json.loads(manifest.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            stored = None
        if stored != identity:
            raise OutputFileError.naming(
                lambda option: (
                    f"output {str(path)!r}: {str(store)!r} holds the members of another sweep "
                    f"(scene, varied values or model, run or --steady, differ); give that sweep to continue it, "
                    f"pass {option('overwrite')} to start again, or give {option('output')}"
                )
            )
        return store, None
    if path.exists():
        try:
            done = xr.load_dataset(path, engine="netcdf4")
        except Exception as exc:
            raise OutputFileError(f"output {str(path)!r}: exists and is not a readable sweep file ({exc})") from None
        same = done.attrs.get("product") == "sweep" and done.attrs.get("scene") == identity["scene"]
        same = same and done.attrs.get("sweep_model", SWEEP_MODELS[False]) == identity_model(identity)
        if not same or json.loads(str(done.attrs.get("sweep_vary", "null"))) != identity["vary"]:
            raise OutputFileError.naming(
                lambda option: (
                    f"output {str(path)!r}: exists and holds another sweep or file; "
                    f"pass {option('overwrite')} to replace it, or give {option('output')}"
                )
            )
        if int(done.attrs.get("members_done", -1)) == int(done["status"].size):
            return store, done
        raise OutputFileError.naming(
            lambda option: (
                f"output {str(path)!r}: some members are not done and their store {str(store)!r} "
                f"is gone; pass {option('overwrite')} to run the sweep again"
            )
        )
    return store, None


def create_store(store: Path, identity: dict[str, Any]) -> None:
    """Make the member store with its manifest (what sweep it belongs to), unless it is there."""
    manifest = store / MANIFEST
    if manifest.is_file():
        return
    store.mkdir(exist_ok=True)
    tmp = manifest.with_suffix(".json.part")
    tmp.write_text(json.dumps(identity), encoding="utf-8")
    os.replace(tmp, manifest)


def remove_store(store: Path) -> None:
    """Remove a member store: only the files a sweep writes there."""
    if not store.is_dir():
        return
    for pattern in ("member-*.nc", "run-*.nc", "run-*.nc.part", ".member-*.part", ".run-*.part", MANIFEST):
        for file in store.glob(pattern):
            file.unlink()
    with_others = any(store.iterdir())
    if not with_others:
        store.rmdir()
