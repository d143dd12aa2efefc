"""Snapshots streamed during a run: to a growing netCDF file that survives a kill, or to memory."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import xarray as xr

from .netcdf import (
    OutputFileError,
    annotate,
    complete_records,
    declared_attributes,
    output_exists,
    output_folder,
    partial_path,
    write_netcdf,
)
from .signals import deferred_interrupts

if TYPE_CHECKING:
    from ..model.grid import CellGrid

__all__ = ["TIME_SERIES", "SnapshotFile", "SnapshotMemory", "finish_run"]

# --------------------------------------------------------------------------
# time series: snapshots streamed during a run
# --------------------------------------------------------------------------

#: Output variables that are time series of one value (the rest are fields on x).
TIME_SERIES = ("drop_height", "outflow", "cumulative_outflow")


def _resume_error(message: str) -> OutputFileError:
    """A refused resume: "resume=True: ..." from Python, "--resume: ..." on the command line."""
    return OutputFileError.naming(lambda option: f"{option('resume')}: {message}")


class SnapshotFile:
    """A netCDF file that grows along ``t`` as snapshots arrive, under ``FILE.part`` until the run ends.

    The partial file is netCDF-3 (64-bit offset): appending a record and syncing
    updates the record count last, so a run killed at any moment, even by
    SIGKILL, leaves a readable ``FILE.part`` holding every snapshot synced so far.
    Each snapshot also stores the full model state (``model_state``), from which
    ``heapflow run --resume`` continues.  :meth:`finish` adds the derived results,
    writes the final netCDF4 file under ``FILE`` (atomically, by rename) and removes
    the partial one; :meth:`abandon` records why the run stopped early and keeps it.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        attrs: dict[str, str],
        grid: CellGrid,
        names: tuple[str, ...],
        state_shape: tuple[int, int] | None = None,
        *,
        overwrite: bool = False,
    ) -> None:
        import netCDF4

        self.path = Path(path)
        self.part = partial_path(self.path)
        output_folder(self.path)
        if not overwrite:
            if self.path.exists():
                raise output_exists(self.path)
            if self.part.exists():
                raise OutputFileError.naming(
                    lambda option: (
                        f"output {str(self.path)!r}: an interrupted run left {str(self.part)!r}; "
                        f"pass {option('resume')} to continue it or {option('overwrite')} to start again"
                    )
                )
        try:
            self.nc = netCDF4.Dataset(self.part, "w", format="NETCDF3_64BIT_OFFSET")
        except OSError as exc:
            raise OutputFileError(f"output {str(self.path)!r}: cannot be written ({exc})") from None
        nc = self.nc
        nc.createDimension("t", None)
        nc.createDimension("x", grid.nx)
        self._var("x", ("x",))[:] = grid.x
        self._var("distance", ("x",))[:] = grid.distance
        # the time is filled by default (no _FillValue attribute, so the final file stays CF-clean): a record
        # whose time is still the fill value was cut short and does not count
        var_t = self.nc.createVariable("t", "f8", ("t",))
        var_t.setncatts(declared_attributes("t"))
        for name in names:
            dims = ("t",) if name in TIME_SERIES else ("t", "x")
            var = self._var(name, dims)
            if "x" in dims:
                var.coordinates = "distance"
        if state_shape is not None:
            nc.createDimension("state_field", state_shape[0])
            nc.createDimension("state_cell", state_shape[1])
            self._var("model_state", ("t", "state_field", "state_cell"))
        nc.setncatts({**attrs, "stop_reason": "running"})
        nc.sync()
        self.names = names
        self.with_state = state_shape is not None
        self.count = 0

    @classmethod
    def reopen(cls, path: str | os.PathLike[str], scene_toml: str) -> SnapshotFile:
        """Reopen the partial file of an interrupted run for appending (``--resume``)."""
        import netCDF4

        self = cls.__new__(cls)
        self.path = Path(path)
        self.part = partial_path(self.path)
        if not self.part.is_file():
            if self.path.is_file():
                raise _resume_error(f"{str(self.path)!r} is a finished run; there is nothing to resume")
            raise _resume_error(f"no interrupted run at {str(self.part)!r}")
        try:
            self.nc = netCDF4.Dataset(self.part, "a")
        except OSError as exc:
            raise _resume_error(f"{str(self.part)!r} is not a readable netCDF file ({exc})") from None
        nc = self.nc
        if "scene" not in nc.ncattrs() or "model_state" not in nc.variables:
            nc.close()
            raise _resume_error(f"{str(self.part)!r} is not a partial heapflow run")
        if nc.getncattr("scene") != scene_toml:
            nc.close()
            raise _resume_error(f"{str(self.part)!r} was written for another scene; give that scene")
        self.count = complete_records(nc["t"][:])  # later records were cut short; they get overwritten
        if self.count == 0:
            nc.close()
            raise _resume_error(f"{str(self.part)!r} holds no snapshot")
        self.names = tuple(
            name
            for name, var in nc.variables.items()
            if var.dimensions and var.dimensions[0] == "t" and name not in ("t", "model_state")
        )
        self.with_state = True
        return self

    def _var(self, name: str, dims: tuple[str, ...]) -> Any:
        var = self.nc.createVariable(name, "f8", dims, fill_value=False)
        var.setncatts(declared_attributes(name))
        return var

    def append(self, t: float, fields: dict[str, np.ndarray], state: np.ndarray | None = None) -> None:
        k = self.count
        with deferred_interrupts():
            for name in self.names:
                self.nc[name][k, ...] = fields[name]
            if self.with_state and state is not None:
                self.nc["model_state"][k, ...] = state
            self.nc.sync()  # the fields are on disk before their time is written...
            self.nc["t"][k] = t
            self.nc.sync()  # ...so a record whose time is there is complete, whenever the process dies
            self.count += 1

    def finish(self, derived: dict[str, tuple[tuple[str, ...], Any]], attrs: dict[str, str]) -> Path:
        """Add derived variables ``name -> (dims, values)`` and attributes; write the final file."""
        for name, (dims, values) in derived.items():
            var = self._var(name, dims)
            var[...] = values
            if "x" in dims:
                var.coordinates = "distance"
        self.nc.setncatts(attrs)
        self.close()
        ds = xr.load_dataset(self.part, engine="netcdf4")
        ds = ds.drop_vars("model_state", errors="ignore")
        write_netcdf(ds, self.path)
        self.part.unlink()
        return self.path

    def abandon(self, reason: str) -> Path:
        """Record why the run stopped early; keep the partial file for --resume."""
        with deferred_interrupts():
            if self.nc.isopen():
                self.nc.setncatts({"stop_reason": reason})
                self.close()
        return self.part

    def close(self) -> None:
        if self.nc.isopen():
            self.nc.close()


def finish_run(
    sink: SnapshotFile | SnapshotMemory,
    grid: CellGrid,
    derived: dict[str, tuple[tuple[str, ...], Any]],
    attrs: dict[str, str],
) -> xr.Dataset:
    """End a run's output: the final file (returned loaded) or the in-memory Dataset, with its results."""
    if isinstance(sink, SnapshotFile):
        return xr.load_dataset(sink.finish(derived, attrs), engine="netcdf4")
    ds = sink.to_dataset(grid)
    for name, (dims, values) in derived.items():
        ds[name] = (dims, values)
    ds.attrs.update(attrs)
    return annotate(ds)


class SnapshotMemory:
    """The same sink as :class:`SnapshotFile`, kept in memory."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names
        self.times: list[float] = []
        self.values: dict[str, list[np.ndarray]] = {name: [] for name in names}
        self.count = 0

    def append(self, t: float, fields: dict[str, np.ndarray], state: np.ndarray | None = None) -> None:
        self.times.append(float(t))
        for name in self.names:
            self.values[name].append(np.array(fields[name], dtype=float))
        self.count += 1

    def to_dataset(self, grid: CellGrid) -> xr.Dataset:
        coords = {"x": ("x", grid.x), "distance": ("x", grid.distance), "t": ("t", np.array(self.times, dtype=float))}
        data = {}
        for name in self.names:
            dims = ("t",) if name in TIME_SERIES else ("t", "x")
            stacked = np.array(self.values[name], dtype=float).reshape(
                (len(self.times),) + ((grid.nx,) if "x" in dims else ())
            )
            data[name] = (dims, stacked)
        return xr.Dataset(data, coords=coords)
