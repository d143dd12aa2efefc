"""Snapshots streamed during a run: to a growing netCDF file that survives a kill, or to memory."""

from __future__ import annotations

import os
import warnings
import zlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import xarray as xr

from .netcdf import (
    OutputFileError,
    annotate,
    complete_records,
    declared_attributes,
    file_mode,
    output_exists,
    output_folder,
    partial_path,
    stray_temporaries,
    temporary_beside,
    write_netcdf,
)
from .signals import deferred_interrupts

if TYPE_CHECKING:
    from ..model.grid import CellGrid

__all__ = ["TIME_SERIES", "PartialFileWarning", "SnapshotFile", "SnapshotMemory", "finish_run"]

# --------------------------------------------------------------------------
# time series: snapshots streamed during a run
# --------------------------------------------------------------------------

#: Output variables that are time series of one value (the rest are fields on x).
TIME_SERIES = ("drop_height", "outflow", "cumulative_outflow")


#: The partial file's bookkeeping, never in the final file: the state to resume from, each record's
#: checksum (crc32 of its time and values, written with them) and the count of committed records
#: (a scalar, written and synced after the record's time: the commit).
MODEL_STATE = "model_state"
CHECKSUM = "record_checksum"
COMMITTED = "committed_records"
BOOKKEEPING = (MODEL_STATE, CHECKSUM, COMMITTED)

#: What netCDF4 raises when a write fails (a full disk, a file size limit, an I/O error).
WRITE_ERRORS = (OSError, RuntimeError)


class PartialFileWarning(UserWarning):
    """A partial file whose last committed snapshots do not read back intact: resumed before them."""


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
        self.path = Path(path)
        self.part = partial_path(self.path)
        output_folder(self.path)
        self.lock: int | None = _acquire(self.path)  # before anything in the folder is touched
        try:
            self._create(attrs, grid, names, state_shape, overwrite)
        except BaseException:
            self.release()
            raise

    def _create(
        self,
        attrs: dict[str, str],
        grid: CellGrid,
        names: tuple[str, ...],
        state_shape: tuple[int, int] | None,
        overwrite: bool,
    ) -> None:
        import netCDF4

        _remove_stray_temporaries(self.path)
        if not overwrite:
            if self.path.exists():
                if _is_leftover(self.path, attrs.get("scene")):
                    self.part.unlink(missing_ok=True)  # the finished run's own partial file
                raise output_exists(self.path)
            if self.part.exists() and not _holds_no_snapshot(self.part):
                raise OutputFileError.naming(
                    lambda option: (
                        f"output {str(self.path)!r}: an interrupted run left {str(self.part)!r}; "
                        f"pass {option('resume')} to continue it or {option('overwrite')} to start again"
                    )
                )
        # made under a temporary name and renamed into place once its header is complete: FILE.part
        # is never a file a reader (or --resume) finds half-defined; a kill leaves a stray temporary
        # that the next run removes
        try:
            tmp = temporary_beside(self.path)
            self.nc = netCDF4.Dataset(tmp, "w", format="NETCDF3_64BIT_OFFSET")
        except WRITE_ERRORS as exc:
            raise OutputFileError(f"output {str(self.path)!r}: cannot be written ({_first_line(exc)})") from None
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
            self._var(MODEL_STATE, ("t", "state_field", "state_cell"))
        covers = ["t", *names, *([MODEL_STATE] if state_shape is not None else [])]
        checksum = nc.createVariable(CHECKSUM, "f8", ("t",), fill_value=False)
        checksum.setncatts({"long_name": "crc32 of the record's values", "covers": " ".join(covers)})
        committed = nc.createVariable(COMMITTED, "i4", (), fill_value=False)
        committed.long_name = "number of leading records completely written"
        committed.assignValue(0)
        nc.setncatts({**attrs, "stop_reason": "running"})
        try:
            nc.sync()
            os.chmod(tmp, file_mode())
            os.replace(tmp, self.part)
        except WRITE_ERRORS as exc:
            nc.close()
            tmp.unlink(missing_ok=True)
            raise OutputFileError(f"output {str(self.path)!r}: cannot be written ({_first_line(exc)})") from None
        self.names = names
        self.with_state = state_shape is not None
        self.checked = True
        self.broken = False
        self.count = 0

    @classmethod
    def reopen(
        cls, path: str | os.PathLike[str], scene_toml: str, state_shape: tuple[int, int] | None = None
    ) -> SnapshotFile:
        """Reopen the partial file of an interrupted run for appending (``--resume``).

        Only the committed records whose checksum matches what is read back count; when the last
        committed ones do not (a truncated or damaged file), the run resumes from the last good one
        with a :class:`PartialFileWarning`; a file with none is refused.
        """
        self = cls.__new__(cls)
        self.path = Path(path)
        self.part = partial_path(self.path)
        self.lock = _acquire(self.path)
        try:
            return self._reopen(scene_toml, state_shape)
        except BaseException:
            self.release()
            raise

    def _reopen(self, scene_toml: str, state_shape: tuple[int, int] | None) -> SnapshotFile:
        import netCDF4

        _remove_stray_temporaries(self.path)
        if self.path.is_file() and self.part.is_file() and _is_leftover(self.path, scene_toml):
            self.part.unlink(missing_ok=True)
            raise _resume_error(
                f"{str(self.path)!r} is a finished run; there is nothing to resume "
                f"(removed the leftover {str(self.part)!r})"
            )
        if not self.part.is_file():
            if self.path.is_file():
                raise _resume_error(f"{str(self.path)!r} is a finished run; there is nothing to resume")
            raise _resume_error(f"no interrupted run at {str(self.part)!r}")
        try:
            self.nc = netCDF4.Dataset(self.part, "a")
        except WRITE_ERRORS as exc:
            raise _resume_error(f"{str(self.part)!r} is not a readable netCDF file ({_first_line(exc)})") from None
        nc = self.nc
        nc.set_auto_mask(False)
        if "scene" not in nc.ncattrs() or MODEL_STATE not in nc.variables or "t" not in nc.variables:
            nc.close()
            raise _resume_error(f"{str(self.part)!r} is not a partial heapflow run")
        if nc.getncattr("scene") != scene_toml:
            nc.close()
            raise _resume_error(f"{str(self.part)!r} was written for another scene; give that scene")
        self.names = tuple(
            name
            for name, var in nc.variables.items()
            if var.dimensions and var.dimensions[0] == "t" and name not in ("t", *BOOKKEEPING)
        )
        self.with_state = True
        self.checked = CHECKSUM in nc.variables and COMMITTED in nc.variables
        self.broken = False
        try:
            good, claimed = _good_records(nc)
            if state_shape is not None and tuple(nc[MODEL_STATE].shape[1:]) != tuple(state_shape):
                raise ValueError(f"its model state has shape {nc[MODEL_STATE].shape[1:]}, not {state_shape}")
            while good and not np.all(np.isfinite(np.asarray(nc[MODEL_STATE][good - 1], dtype=float))):
                good -= 1  # an older heapflow's record cut short (no checksum): not a state to resume from
        except (*WRITE_ERRORS, ValueError, IndexError, KeyError, AttributeError) as exc:
            nc.close()
            raise _resume_error(f"{str(self.part)!r} is corrupt ({_first_line(exc)})") from None
        if good == 0 and claimed > 0:
            nc.close()
            raise _resume_error(
                f"{str(self.part)!r} is corrupt or truncated: none of its {claimed} snapshots reads back intact"
            )
        if good < claimed:
            warnings.warn(
                f"{str(self.part)!r}: only the first {good} of its {claimed} snapshots read back intact "
                "(a truncated or damaged file); resuming from the last of them",
                PartialFileWarning,
                stacklevel=3,
            )
        self.count = good  # later records were cut short or are damaged; they get overwritten
        return self

    @classmethod
    def resume(
        cls,
        path: str | os.PathLike[str],
        attrs: dict[str, str],
        grid: CellGrid,
        names: tuple[str, ...],
        state_shape: tuple[int, int] | None,
    ) -> SnapshotFile:
        """The sink of ``--resume``: the interrupted run's partial file reopened, or a new one when that
        holds no snapshot (nothing is lost by starting over)."""
        part = partial_path(Path(path))
        if part.is_file() and not Path(path).exists() and _holds_no_snapshot(part, attrs.get("scene")):
            return cls(path, attrs, grid, names, state_shape, overwrite=True)
        return cls.reopen(path, attrs["scene"], state_shape)

    def records(self) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """The times, model states and time series of the records resumed from (validated by reopen)."""
        nc, n = self.nc, self.count
        try:
            times = np.asarray(nc["t"][:n], dtype=float)
            states = np.asarray(nc[MODEL_STATE][:n], dtype=float)
            series = {name: np.asarray(nc[name][:n], dtype=float) for name in TIME_SERIES if name in nc.variables}
        except WRITE_ERRORS as exc:
            self.close()
            raise _resume_error(f"{str(self.part)!r} cannot be read ({_first_line(exc)})") from None
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(states))):
            self.close()
            raise _resume_error(f"{str(self.part)!r} is corrupt: its snapshots hold non-finite values")
        return times, states, series

    def _var(self, name: str, dims: tuple[str, ...]) -> Any:
        var = self.nc.createVariable(name, "f8", dims, fill_value=False)
        var.setncatts(declared_attributes(name))
        return var

    def append(self, t: float, fields: dict[str, np.ndarray], state: np.ndarray | None = None) -> None:
        """Write one record: its fields, state and checksum, then its time, then the commit (each synced)."""
        k = self.count
        with deferred_interrupts():
            try:
                values = []
                for name in self.names:
                    self.nc[name][k, ...] = fields[name]
                    values.append(fields[name])
                if self.with_state and state is not None:
                    self.nc[MODEL_STATE][k, ...] = state
                    values.append(state)
                if self.checked:
                    self.nc[CHECKSUM][k] = _checksum(t, values)
                self.nc.sync()  # the fields are on disk before their time is written...
                self.nc["t"][k] = t
                self.nc.sync()  # ...and the time before the commit, whenever the process dies
                if self.checked:
                    self.nc[COMMITTED].assignValue(k + 1)
                    self.nc.sync()
            except WRITE_ERRORS as exc:
                self.broken = True
                raise OutputFileError(f"output {str(self.part)!r}: cannot be written ({_first_line(exc)})") from None
            self.count += 1

    def finish(self, derived: dict[str, tuple[tuple[str, ...], Any]], attrs: dict[str, str]) -> Path:
        """Write the final file: the partial file's records with the derived variables ``name -> (dims,
        values)`` and attributes added in memory (the partial file is only read), then remove it.  The
        lock is given up either way: the run writes nothing more."""
        try:
            return self._finish(derived, attrs)
        finally:
            self.release()

    def __del__(self) -> None:  # a sink dropped on an error path still gives up its lock
        try:
            self.release()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass

    def _finish(self, derived: dict[str, tuple[tuple[str, ...], Any]], attrs: dict[str, str]) -> Path:
        self.close()
        try:
            with xr.open_dataset(self.part, engine="netcdf4") as part:
                ds = part.isel(t=slice(0, self.count)).load()
        except (*WRITE_ERRORS, ValueError) as exc:
            raise OutputFileError(
                f"output {str(self.path)!r}: cannot read {str(self.part)!r} ({_first_line(exc)})"
            ) from None
        keep = {"t", "x", "distance", *self.names}
        ds = ds.drop_vars([name for name in ds.variables if name not in keep])  # bookkeeping, older results
        for name, (dims, values) in derived.items():
            ds[name] = (dims, np.asarray(values, dtype=float))
            ds[name].attrs.update(declared_attributes(name))
        ds.attrs.update(attrs)
        try:
            write_netcdf(ds, self.path)
        except WRITE_ERRORS as exc:
            kept, cause = str(self.part), _first_line(exc)
            raise OutputFileError.naming(
                lambda option: (
                    f"output {str(self.path)!r}: cannot be written ({cause}); the snapshots are kept "
                    f"in {kept!r}: make room and continue with {option('resume')}"
                )
            ) from None
        self.part.unlink(missing_ok=True)
        return self.path

    def abandon(self, reason: str) -> Path:
        """Record why the run stopped early; keep the partial file for --resume."""
        with deferred_interrupts():
            if self.nc.isopen():
                try:
                    if not self.broken:
                        self.nc.setncatts({"stop_reason": reason})
                finally:
                    self.close()
        self.release()
        return self.part

    def release(self) -> None:
        """Give up the lock on the output (:func:`_acquire`); the next writer may start."""
        lock = getattr(self, "lock", None)
        if lock is not None:
            self.lock = None
            _release(self.path, lock)

    def close(self) -> None:
        """Close the partial file; a failure to (a full disk) leaves what was committed before."""
        if self.broken:
            _never_close(self.nc)
        elif self.nc.isopen():
            try:
                self.nc.close()
            except WRITE_ERRORS:
                self.broken = True
                _never_close(self.nc)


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


# --------------------------------------------------------------------------
# the partial file's records: checksums, commits, in-between states
# --------------------------------------------------------------------------


_KEPT_OPEN: list[Any] = []


def lock_path(path: Path) -> Path:
    """The hidden lock file of the output ``path``: ``.FILE.lock`` beside it."""
    return path.with_name(f".{path.name[:200]}.lock")


def _acquire(path: Path) -> int:
    """An exclusive lock (``fcntl.flock``) on the output ``path``, held while a run writes it: a second
    writer of the same output (another run, a resume) is refused in one line instead of mixing the two
    runs' snapshots.  The lock goes with the process, so a killed run leaves none held."""
    import fcntl

    lock = lock_path(path)
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, file_mode())
    except OSError as exc:
        raise OutputFileError(f"output {str(path)!r}: cannot be locked ({_first_line(exc)})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise OutputFileError(
            f"output {str(path)!r}: another heapflow process is writing it (it holds {str(lock)!r}); "
            "wait for it to end, or give another output"
        ) from None
    return fd


def _release(path: Path, fd: int) -> None:
    """Remove the lock file and give up the lock (in that order: a writer that opens the file meanwhile
    finds it gone or locks a new one)."""
    lock_path(path).unlink(missing_ok=True)
    os.close(fd)


def _never_close(nc: Any) -> None:
    """Keep a netCDF file whose write failed open until the process ends: netCDF-C cannot close it
    (it tries to flush what did not fit), and the second close of its garbage collection crashes the
    interpreter.  What was committed before the failure is on disk already."""
    import ctypes

    if not any(kept is nc for kept in _KEPT_OPEN):
        _KEPT_OPEN.append(nc)
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(nc))  # never collected, so never closed again


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _checksum(t: float, values: list[Any]) -> float:
    """crc32 of a record's time and values as float64 (exact in a netCDF double)."""
    crc = zlib.crc32(np.asarray(t, dtype="<f8").tobytes())
    for value in values:
        crc = zlib.crc32(np.ascontiguousarray(value, dtype="<f8").tobytes(), crc)
    return float(crc)


def _good_records(nc: Any) -> tuple[int, int]:
    """``(good, claimed)``: how many leading records read back intact, and how many the file says it
    committed.  A file of an older heapflow (no checksum) counts by its times (:func:`complete_records`)."""
    times = np.asarray(nc["t"][:], dtype=float)
    n = complete_records(times)
    if CHECKSUM not in nc.variables or COMMITTED not in nc.variables:
        return n, n
    claimed = int(np.asarray(nc[COMMITTED][...]))
    claimed = max(0, min(claimed, times.size))
    n = min(n, claimed)
    covers = str(nc[CHECKSUM].getncattr("covers")).split()
    sums = np.asarray(nc[CHECKSUM][:n], dtype=float)
    data = [np.asarray(nc[name][:n], dtype=float) for name in covers[1:]]
    for k in range(n):
        if _checksum(times[k], [values[k] for values in data]) != sums[k]:
            return k, claimed
    return n, claimed


def _holds_no_snapshot(part: Path, scene_toml: str | None = None) -> bool:
    """True for a partial file that holds nothing to resume (created, killed before its first
    snapshot): an empty file, or a heapflow partial file (of ``scene_toml`` if given) with no record."""
    import netCDF4

    try:
        if part.stat().st_size == 0:
            return scene_toml is None  # --resume refuses an empty file: it cannot tell whose it was
        with netCDF4.Dataset(part) as nc:
            nc.set_auto_mask(False)
            if "scene" not in nc.ncattrs() or MODEL_STATE not in nc.variables:
                return False
            if scene_toml is not None and nc.getncattr("scene") != scene_toml:
                return False
            good, claimed = _good_records(nc)
            return good == 0 and claimed == 0
    except Exception:  # unreadable: not ours to start over
        return False


def _is_leftover(path: Path, scene_toml: str | None) -> bool:
    """True when ``path`` is a finished run of this scene, so that its partial file is a leftover of
    the finish (killed between the rename of the final file and the removal of the partial one)."""
    import netCDF4

    if scene_toml is None or not partial_path(path).is_file():
        return False
    try:
        with netCDF4.Dataset(path) as nc:
            attrs = set(nc.ncattrs())
            return (
                "scene" in attrs
                and nc.getncattr("scene") == scene_toml
                and "product" in attrs
                and nc.getncattr("product") == "run"
                and MODEL_STATE not in nc.variables
            )
    except Exception:  # not a finished heapflow file: not ours to judge
        return False


def _remove_stray_temporaries(path: Path) -> None:
    """Remove the temporary files an interrupted final write of ``path`` left (``.NAME.XXXX.part``)."""
    for stray in stray_temporaries(path):
        try:
            stray.unlink()
        except OSError:
            pass
