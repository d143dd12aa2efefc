"""Snapshots streamed during a run: to a growing netCDF file that survives a kill, or to memory."""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import xarray as xr

from .faults import fault_point
from .netcdf import (
    BOOKKEEPING,
    CHECKSUM,
    COMMITTED,
    MODEL_STATE,
    WRITE_ERRORS,
    OutputFileError,
    OutputWriteError,
    annotate,
    declared_attributes,
    file_mode,
    first_line,
    fsync_folder,
    intact_records,
    output_exists,
    output_folder,
    padded_reason,
    partial_path,
    record_checksum,
    stop_reason_of,
    stray_temporaries,
    temporary_beside,
    write_netcdf,
)
from .signals import deferred_interrupts

if TYPE_CHECKING:
    from ..model.grid import CellGrid

__all__ = ["TIME_SERIES", "PartialFileWarning", "ResumeNotice", "SnapshotFile", "SnapshotMemory", "finish_run"]

# --------------------------------------------------------------------------
# time series: snapshots streamed during a run
# --------------------------------------------------------------------------

#: Output variables that are time series of one value (the rest are fields on x).
TIME_SERIES = ("drop_height", "outflow", "cumulative_outflow")

#: Wall-clock seconds between two solver checkpoints written beside the partial file (the first is
#: written at once): a resumed run recomputes at most this much, the same numbers bit for bit.
CHECKPOINT_SECONDS = 1.0


class PartialFileWarning(UserWarning):
    """A partial file whose last committed snapshots do not read back intact: resumed before them."""


class ResumeNotice(UserWarning):
    """What ``--resume`` found instead of an interrupted run: nothing (the run starts from t = 0), or
    the run finished already (its file is returned as it is)."""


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

    #: The solver checkpoint read by :meth:`reopen` (the engine's arrays at the last kept record), else None.
    checkpoint: dict[str, np.ndarray] | None
    _pending: tuple[int, float, float, Mapping[str, np.ndarray]] | None  # (record, checksum, t, arrays)
    _written_at: float
    _checkpoints_written: int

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
        if self.part.is_symlink() and not overwrite:
            raise OutputFileError.naming(
                lambda option: (
                    f"output {str(self.path)!r}: {str(self.part)!r} is a symbolic link, never written through; "
                    f"remove it, or pass {option('overwrite')} to replace the link"
                )
            )
        if not overwrite:
            if self.path.exists():
                if _is_leftover(self.path, attrs.get("scene")):
                    self.part.unlink(missing_ok=True)  # the finished run's own partial file
                    checkpoint_path(self.path).unlink(missing_ok=True)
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
            raise OutputFileError(f"output {str(self.path)!r}: cannot be written ({first_line(exc)})") from None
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
        # stop_reason keeps its reserved length: abandon() rewrites it in place, never growing the header
        nc.setncatts({**attrs, "stop_reason": padded_reason("running")})
        self.fd: int | None = None
        try:
            nc.sync()
            self.fd = os.open(tmp, os.O_RDONLY)  # the inode's: it stays valid across the rename
            os.fsync(self.fd)
            os.chmod(tmp, file_mode())
            os.replace(tmp, self.part)  # a symbolic link there (--overwrite) is replaced, not written through
        except WRITE_ERRORS as exc:
            nc.close()
            self._close_fd()
            tmp.unlink(missing_ok=True)
            raise OutputFileError(f"output {str(self.path)!r}: cannot be written ({first_line(exc)})") from None
        checkpoint_path(self.path).unlink(missing_ok=True)  # an older run's, of no record of this one
        fsync_folder(self.path.parent if str(self.path.parent) else Path("."))
        fault_point("part-created")
        self.names = names
        self.with_state = state_shape is not None
        self.checked = True
        self.broken = False
        self.count = 0
        self._checkpoints_begin()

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
        self.fd = None
        self.lock = _acquire(self.path)
        try:
            _remove_stray_temporaries(self.path)
            return self._reopen(scene_toml, state_shape)
        except BaseException:
            self.release()
            raise

    def _reopen(self, scene_toml: str, state_shape: tuple[int, int] | None) -> SnapshotFile:
        import netCDF4

        if self.part.is_symlink():
            raise _resume_error(
                f"{str(self.part)!r} is a symbolic link, never written through; "
                "move the partial file it points to in its place"
            )
        if self.path.is_file() and self.part.is_file() and _is_leftover(self.path, scene_toml):
            self.part.unlink(missing_ok=True)
            checkpoint_path(self.path).unlink(missing_ok=True)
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
            raise _resume_error(f"{str(self.part)!r} is not a readable netCDF file ({first_line(exc)})") from None
        nc = self.nc
        nc.set_auto_mask(False)
        try:
            self.fd = os.open(self.part, os.O_RDONLY)  # to fsync each commit (:meth:`append`)
        except OSError as exc:
            nc.close()
            raise _resume_error(f"{str(self.part)!r} cannot be opened ({first_line(exc)})") from None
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
            good, claimed = intact_records(nc)
            if state_shape is not None and tuple(nc[MODEL_STATE].shape[1:]) != tuple(state_shape):
                raise ValueError(f"its model state has shape {nc[MODEL_STATE].shape[1:]}, not {state_shape}")
            while good and not np.all(np.isfinite(np.asarray(nc[MODEL_STATE][good - 1], dtype=float))):
                good -= 1  # an older heapflow's record cut short (no checksum): not a state to resume from
        except (*WRITE_ERRORS, ValueError, IndexError, KeyError, AttributeError) as exc:
            nc.close()
            raise _resume_error(f"{str(self.part)!r} is corrupt ({first_line(exc)})") from None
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
        self._checkpoints_begin()
        if self.checked and good:
            found = _read_checkpoint(self.path, nc, good)
            if found is not None:  # resumed from the checkpoint's record: the rest is recomputed as it was
                self.count, self.checkpoint = found
        return self

    @classmethod
    def resume(
        cls,
        path: str | os.PathLike[str],
        attrs: dict[str, str],
        grid: CellGrid,
        names: tuple[str, ...],
        state_shape: tuple[int, int] | None,
    ) -> SnapshotFile | None:
        """The sink of ``--resume``, so that it alone ends any interrupted run: the interrupted run's
        partial file reopened; a new one when there is none and no ``FILE`` either (killed before
        the partial file was made) or it holds no snapshot (nothing is lost by starting over), with a
        :class:`ResumeNotice` for the first; None when ``FILE`` is a finished run of this scene (killed
        after its final rename: a leftover partial file is removed), with a :class:`ResumeNotice`."""
        self = cls.__new__(cls)
        self.path = Path(path)
        self.part = partial_path(self.path)
        self.fd = None
        output_folder(self.path)
        self.lock = _acquire(self.path)
        scene_toml = attrs["scene"]
        try:
            _remove_stray_temporaries(self.path)
            if self.part.is_symlink():
                return self._reopen(scene_toml, state_shape)  # refused in one line
            if self.path.is_file() and _is_finished(self.path, scene_toml):
                left = self.part.is_file()
                self.part.unlink(missing_ok=True)
                checkpoint_path(self.path).unlink(missing_ok=True)
                notice = f"{str(self.path)!r} is a finished run; nothing to resume"
                if left:
                    notice += f" (removed the leftover {str(self.part)!r})"
                warnings.warn(notice, ResumeNotice, stacklevel=3)
                self.release()
                return None
            if not self.part.exists() and not self.path.exists():
                warnings.warn(f"nothing to resume at {str(self.part)!r}: starting the run", ResumeNotice, stacklevel=3)
                self._create(attrs, grid, names, state_shape, overwrite=True)
                return self
            if self.part.is_file() and not self.path.exists() and _holds_no_snapshot(self.part, scene_toml):
                self._create(attrs, grid, names, state_shape, overwrite=True)
                return self
            return self._reopen(scene_toml, state_shape)
        except BaseException:
            self.release()
            raise

    def records(self) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """The times, model states and time series of the records resumed from (validated by reopen)."""
        nc, n = self.nc, self.count
        try:
            times = np.asarray(nc["t"][:n], dtype=float)
            states = np.asarray(nc[MODEL_STATE][:n], dtype=float)
            series = {name: np.asarray(nc[name][:n], dtype=float) for name in TIME_SERIES if name in nc.variables}
        except WRITE_ERRORS as exc:
            self.close()
            raise _resume_error(f"{str(self.part)!r} cannot be read ({first_line(exc)})") from None
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(states))):
            self.close()
            raise _resume_error(f"{str(self.part)!r} is corrupt: its snapshots hold non-finite values")
        return times, states, series

    def _var(self, name: str, dims: tuple[str, ...]) -> Any:
        var = self.nc.createVariable(name, "f8", dims, fill_value=False)
        var.setncatts(declared_attributes(name))
        return var

    def _fsync(self) -> None:
        """Flush what netCDF handed the OS to the disk (any descriptor of the file's inode will do)."""
        if self.fd is not None:
            os.fsync(self.fd)

    def _close_fd(self) -> None:
        fd, self.fd = getattr(self, "fd", None), None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:  # pragma: no cover - closed already
                pass

    def append(
        self,
        t: float,
        fields: dict[str, np.ndarray],
        state: np.ndarray | None = None,
        checkpoint: Callable[[], Mapping[str, np.ndarray] | None] | None = None,
    ) -> None:
        """Write one record: its fields, state and checksum, then its time, then the commit (each synced,
        the time and the commit fsynced).

        ``checkpoint``: the solver's state at this record (the engine's, from which a resumed run goes on
        exactly as this one), kept and written beside the file (:func:`checkpoint_path`) at once if
        none was written for :data:`CHECKPOINT_SECONDS`, else at the next record or :meth:`abandon`."""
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
                checksum = record_checksum(t, values)
                if self.checked:
                    self.nc[CHECKSUM][k] = checksum
                self.nc.sync()  # the fields are on disk before their time is written...
                self.nc["t"][k] = t
                self.nc.sync()  # ...and the time before the commit, whenever the process dies
                self._fsync()  # (sync hands them to the OS; fsync to the disk, against a power cut)
                fault_point("record-uncommitted", k)
                if self.checked:
                    self.nc[COMMITTED].assignValue(k + 1)
                    self.nc.sync()
                    self._fsync()  # the commit durable before the run goes on
            except WRITE_ERRORS as exc:
                self.broken = True
                raise OutputFileError(f"output {str(self.part)!r}: cannot be written ({first_line(exc)})") from None
            self.count += 1
            arrays = checkpoint() if checkpoint is not None and self.checked else None
            if arrays is not None:
                self._pending = (k, checksum, float(t), arrays)
                if time.monotonic() - self._written_at >= CHECKPOINT_SECONDS:
                    self._write_checkpoint()

    def _checkpoints_begin(self) -> None:
        self.checkpoint = None
        self._pending = None
        self._written_at = -math.inf
        self._checkpoints_written = 0

    def _write_checkpoint(self) -> None:
        """Write the pending checkpoint beside the file, atomically; a failure (a full disk) leaves the
        one before, from which a resume recomputes a little more."""
        if self._pending is None:
            return
        k, checksum, t, arrays = self._pending
        stored = {f"{SOLVER_PREFIX}{name}": np.asarray(value) for name, value in arrays.items()}

        savez: Any = np.savez  # (its annotations take the arrays' names for its own keywords)
        tmp = temporary_beside(self.path)  # a stray the next run removes, like the final file's
        try:
            with open(tmp, "wb") as out:
                savez(out, record=np.int64(k), record_checksum=np.float64(checksum), t=np.float64(t), **stored)
                out.flush()
                os.fsync(out.fileno())
            fault_point("checkpoint-written", self._checkpoints_written)
            os.replace(tmp, checkpoint_path(self.path))  # complete or not there: the one before stays
        except WRITE_ERRORS:
            tmp.unlink(missing_ok=True)
            return
        self._pending = None
        self._written_at = time.monotonic()
        self._checkpoints_written += 1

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
                f"output {str(self.path)!r}: cannot read {str(self.part)!r} ({first_line(exc)})"
            ) from None
        if "stop_reason" in ds.attrs:  # the partial file's, padded to its reserved length
            ds.attrs["stop_reason"] = stop_reason_of(ds.attrs["stop_reason"])
        keep = {"t", "x", "distance", *self.names}
        ds = ds.drop_vars([name for name in ds.variables if name not in keep])  # bookkeeping, older results
        for name, (dims, values) in derived.items():
            ds[name] = (dims, np.asarray(values, dtype=float))
            ds[name].attrs.update(declared_attributes(name))
        ds.attrs.update(attrs)
        try:
            write_netcdf(ds, self.path)
        except WRITE_ERRORS as exc:
            kept, cause = str(self.part), exc.cause if isinstance(exc, OutputWriteError) else first_line(exc)
            raise OutputFileError.naming(
                lambda option: (
                    f"output {str(self.path)!r}: cannot be written ({cause}); the snapshots are kept "
                    f"in {kept!r}: make room and continue with {option('resume')}"
                )
            ) from None
        fault_point("renamed")
        self.part.unlink(missing_ok=True)
        checkpoint_path(self.path).unlink(missing_ok=True)
        fsync_folder(self.path.parent if str(self.path.parent) else Path("."))
        return self.path

    def abandon(self, reason: str) -> Path:
        """Record why the run stopped early; keep the partial file for --resume.

        The reason is written over the reserved ``stop_reason`` (:func:`~heapflow.io.netcdf.padded_reason`):
        the same number of bytes in place, so the header never grows and no record moves; a kill
        meanwhile leaves the records as they were."""
        with deferred_interrupts():
            if not self.broken:
                self._write_checkpoint()  # the last record's: a resume goes on from it exactly
            if self.nc.isopen():
                try:
                    if not self.broken:
                        self.nc.setncatts({"stop_reason": padded_reason(stop_reason_of(reason))})
                        fault_point("abandon")
                finally:
                    self.close()
                if not self.broken:
                    try:
                        self._fsync()
                    except OSError:
                        pass  # the reason is a courtesy; the records were fsynced when committed
        self._close_fd()
        self.release()
        return self.part

    def release(self) -> None:
        """Give up the lock on the output (:func:`_acquire`); the next writer may start."""
        lock = getattr(self, "lock", None)
        if lock is not None:
            self.lock = None
            _release(self.path, lock)
        self._close_fd()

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

    def append(
        self,
        t: float,
        fields: dict[str, np.ndarray],
        state: np.ndarray | None = None,
        checkpoint: Callable[[], Mapping[str, np.ndarray] | None] | None = None,
    ) -> None:  # the checkpoint is not taken: a run in memory cannot be resumed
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
    if lock.is_symlink():
        raise OutputFileError(
            f"output {str(path)!r}: its lock file {str(lock)!r} is a symbolic link, never written through; remove it"
        )
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), file_mode())
    except OSError as exc:
        raise OutputFileError(f"output {str(path)!r}: cannot be locked ({first_line(exc)})") from None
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
            good, claimed = intact_records(nc)
            return good == 0 and claimed == 0
    except Exception:  # unreadable: not ours to start over
        return False


def _is_leftover(path: Path, scene_toml: str | None) -> bool:
    """True when ``path`` is a finished run of this scene, so that its partial file is a leftover of
    the finish (killed between the rename of the final file and the removal of the partial one)."""
    return partial_path(path).is_file() and _is_finished(path, scene_toml)


def _is_finished(path: Path, scene_toml: str | None) -> bool:
    """True when ``path`` is a finished run (heapflow's ``run`` product, no model state) of this scene."""
    import netCDF4

    if scene_toml is None:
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


#: The prefix of the solver's arrays in a checkpoint file (beside its record, checksum and time).
SOLVER_PREFIX = "solver."


def checkpoint_path(path: Path) -> Path:
    """The hidden solver checkpoint of the output ``path``: ``.FILE.checkpoint`` beside it (an
    uncompressed ``.npz``), replaced atomically as a run goes on and removed when it is finished."""
    return path.with_name(f".{path.name[:200]}.checkpoint")


def _read_checkpoint(path: Path, nc: Any, good: int) -> tuple[int, dict[str, np.ndarray]] | None:
    """``(count, arrays)``: the records to keep and the solver's arrays, when the checkpoint beside
    ``path`` belongs to one of the ``good`` intact records of ``nc`` (its index, time and checksum);
    None when there is none or it does not (a resume then goes on from the last record's state)."""
    where = checkpoint_path(path)
    if not where.is_file() or where.is_symlink():
        return None
    try:
        with np.load(where, allow_pickle=False) as stored:
            k = int(stored["record"])
            checksum, t = float(stored["record_checksum"]), float(stored["t"])
            arrays = {
                name[len(SOLVER_PREFIX) :]: np.array(stored[name])
                for name in stored.files
                if name.startswith(SOLVER_PREFIX)
            }
    except Exception:  # unreadable or of another format: not a checkpoint to trust
        return None
    if not 0 <= k < good or not arrays:
        return None
    if float(nc[CHECKSUM][k]) != checksum or float(nc["t"][k]) != t:
        return None
    return k + 1, arrays


def _remove_stray_temporaries(path: Path) -> None:
    """Remove the temporary files an interrupted final write of ``path`` left (``.NAME.XXXX.part``)."""
    for stray in stray_temporaries(path):
        try:
            stray.unlink()
        except OSError:
            pass
