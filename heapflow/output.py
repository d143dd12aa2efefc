"""Datasets and netCDF files: the CF-clean output layer.

Every output is an :class:`xarray.Dataset` whose variables are declared in
:mod:`heapflow.variables`; :func:`annotate` gives each one ``units``,
``long_name`` and ``comment``, and :func:`global_attributes` records the
conventions, the history, the heapflow version and the complete scene (as
TOML), so that a file alone reproduces its run.  ``docs/output.md`` documents
the schema.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import signal
import tempfile
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import xarray as xr

from .variables import VARIABLES

if TYPE_CHECKING:
    from .grid import CellGrid
    from .scene import Scene
    from .steady import SteadyModel

__all__ = [
    "OutputFileError",
    "annotate",
    "global_attributes",
    "open_output",
    "scene_of",
    "steady_dataset",
    "write_netcdf",
]

CONVENTIONS = "CF-1.11"
REFERENCE = (
    'Y. Grasselli, H. J. Herrmann, G. Oron, S. Zapperi, "Effect of impact energy on the shape of granular heaps"'
)


class OutputFileError(ValueError):
    """A file that is missing, unreadable, corrupt or not written by heapflow."""


def _version() -> str:
    from . import __version__

    return __version__


def history_line(command: str) -> str:
    """One CF history entry: UTC time stamp and the command that made the data."""
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    return f"{now} {command}"


def global_attributes(scene: Scene, title: str, product: str) -> dict[str, str]:
    """CF global attributes for a file made from ``scene`` (history names the Python call;
    the command line replaces it with the command as typed)."""
    return {
        "Conventions": CONVENTIONS,
        "title": title,
        "institution": "heapflow",
        "source": f"heapflow {_version()}",
        "history": history_line(f"heapflow.{product}(load_scene({scene.name!r}))"),
        "references": REFERENCE,
        "product": product,
        "scene_name": scene.name,
        "scene": scene.to_toml(),
    }


def declared_attributes(name: str) -> dict[str, str]:
    """units, long_name and comment of a variable from the registry; KeyError if it is not declared."""
    try:
        decl = VARIABLES[name]
    except KeyError:
        raise KeyError(f"variable {name!r} is not declared in heapflow.variables.VARIABLES") from None
    return {"units": decl.units, "long_name": decl.long_name, "comment": decl.comment}


def annotate(ds: xr.Dataset) -> xr.Dataset:
    """Copy units, long_name and comment of every variable from the registry.

    Raises ``KeyError`` for a variable that :mod:`heapflow.variables` does not declare.
    """
    for name in list(ds.variables):
        ds[name].attrs.update(declared_attributes(str(name)))
    return ds


def _select_fields(scene: Scene, fields: dict[str, Any]) -> dict[str, Any]:
    return {name: fields[name] for name in scene.output.variables if name in fields}


def steady_dataset(scene: Scene, grid: CellGrid, model: SteadyModel, fields: dict[str, np.ndarray]) -> xr.Dataset:
    """Dataset of the analytic steady profile (see :func:`heapflow.steady_profile`)."""
    coords = {"x": ("x", grid.x), "distance": ("x", grid.distance)}
    data: dict[str, Any] = {name: ("x", values) for name, values in _select_fields(scene, fields).items()}
    lam_plus, lam_minus = model.eigenvalues
    data.update(
        theta_c=model.theta_c,
        xi_plus=model.xi_plus,
        xi_minus=model.xi_minus,
        eigenvalue_plus_real=lam_plus.real,
        eigenvalue_plus_imag=lam_plus.imag,
        eigenvalue_minus_real=lam_minus.real,
        eigenvalue_minus_imag=lam_minus.imag,
    )
    if model.wavelength is not None:
        data["wavelength"] = model.wavelength
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update(global_attributes(scene, f"heapflow analytic steady profile: {scene.name}", "steady_profile"))
    ds.attrs["regime"] = model.regime
    if scene.material.jump_law == "energy":
        ds.attrs["steady_solution"] = (
            "numerical: solve_ivp DOP853 of the ODEs with delta(e) = jump_length + jump_growth * e; "
            "theta_c, eigenvalues and decay lengths are the far field's, with delta(u)"
        )
    else:
        ds.attrs["steady_solution"] = "closed form"
    return annotate(ds)


def _encoding(ds: xr.Dataset) -> dict[str, dict[str, Any]]:
    enc: dict[str, dict[str, Any]] = {}
    for name in ds.variables:
        enc[str(name)] = {"_FillValue": None}
    return enc


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_netcdf(ds: xr.Dataset, path: str | os.PathLike[str]) -> Path:
    """Write ``ds`` to a netCDF4 file; the file appears complete or not at all.

    The data go to a temporary file in the same folder that is renamed into
    place, so an interrupted write never leaves a truncated file at ``path``.
    """
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise OutputFileError(f"output {str(target)!r}: folder {str(folder)!r} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".part", dir=folder)
    os.close(fd)
    try:
        ds.to_netcdf(tmp, format="NETCDF4", engine="netcdf4", encoding=_encoding(ds))
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp made it 0600; give it a normal file's mode
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def open_output(path: str | os.PathLike[str]) -> xr.Dataset:
    """Open a heapflow netCDF file, with a one-line error for anything else."""
    p = Path(path)
    if not p.is_file():
        raise OutputFileError(f"file {str(p)!r}: not found")
    try:
        ds = xr.open_dataset(p, engine="netcdf4")
    except Exception as exc:  # netCDF4 raises OSError, ValueError, RuntimeError...
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise OutputFileError(f"file {str(p)!r}: not a readable netCDF file ({first})") from None
    if "scene" not in ds.attrs or not str(ds.attrs.get("source", "")).startswith("heapflow"):
        ds.close()
        raise OutputFileError(f"file {str(p)!r}: not a heapflow file (no 'scene' and 'source' attributes)")
    if "t" in ds.dims:  # a partial file of a killed run may end in a record cut short
        complete = complete_records(ds["t"].values)
        if complete < ds.sizes["t"]:
            ds = ds.isel(t=slice(0, complete))
    return ds


def scene_of(ds: xr.Dataset) -> Scene:
    """The scene recorded in a heapflow Dataset's ``scene`` attribute."""
    from .scene import scene_from_toml

    return scene_from_toml(str(ds.attrs["scene"]), name=str(ds.attrs.get("scene_name", "<file>")))


# --------------------------------------------------------------------------
# time series: snapshots streamed during a run
# --------------------------------------------------------------------------

#: Output variables that are time series of one value (the rest are fields on x).
TIME_SERIES = ("drop_height",)


@contextlib.contextmanager
def _uninterrupted() -> Any:
    """Hold Ctrl-C and SIGTERM while a record or the file's end is written; act on them afterwards.

    A KeyboardInterrupt raised inside the netCDF library could leave a record or
    the header half-written; raised here, after the block, it finds the file whole.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []

    def hold(signum: int, frame: Any) -> None:
        caught.append(signum)

    previous = {sig: signal.signal(sig, hold) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if caught:
        raise KeyboardInterrupt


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
        folder = self.path.parent if str(self.path.parent) else Path(".")
        if not folder.is_dir():
            raise OutputFileError(f"output {str(self.path)!r}: folder {str(folder)!r} does not exist")
        if not overwrite:
            if self.path.exists():
                raise OutputFileError(f"output {str(self.path)!r}: exists; pass --overwrite to replace it")
            if self.part.exists():
                raise OutputFileError(
                    f"output {str(self.path)!r}: an interrupted run left {str(self.part)!r}; "
                    "pass --resume to continue it or --overwrite to start again"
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
                raise OutputFileError(f"--resume: {str(self.path)!r} is a finished run; there is nothing to resume")
            raise OutputFileError(f"--resume: no interrupted run at {str(self.part)!r}")
        try:
            self.nc = netCDF4.Dataset(self.part, "a")
        except OSError as exc:
            raise OutputFileError(f"--resume: {str(self.part)!r} is not a readable netCDF file ({exc})") from None
        nc = self.nc
        if "scene" not in nc.ncattrs() or "model_state" not in nc.variables:
            nc.close()
            raise OutputFileError(f"--resume: {str(self.part)!r} is not a partial heapflow run")
        if nc.getncattr("scene") != scene_toml:
            nc.close()
            raise OutputFileError(f"--resume: {str(self.part)!r} was written for another scene; give that scene")
        self.count = complete_records(nc["t"][:])  # later records were cut short; they get overwritten
        if self.count == 0:
            nc.close()
            raise OutputFileError(f"--resume: {str(self.part)!r} holds no snapshot")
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
        with _uninterrupted():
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
        with _uninterrupted():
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


def complete_records(times: Any) -> int:
    """How many leading records of a partial file are complete: their times finite, below the
    netCDF fill value and increasing."""
    t: np.ndarray = np.ma.filled(np.ma.asarray(times, dtype=float), np.nan)
    ok = np.isfinite(t) & (np.abs(t) < 1e30)
    if t.size > 1:
        ok[1:] &= np.diff(t) > 0
    bad = np.flatnonzero(~ok)
    return int(bad[0]) if bad.size else int(t.size)


def partial_path(path: Path) -> Path:
    """Where a run writes until it ends: ``FILE.nc.part``."""
    return path.with_name(path.name + ".part")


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
