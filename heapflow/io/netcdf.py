"""Datasets and netCDF files: the CF-clean output layer.

Every output is an :class:`xarray.Dataset` whose variables are declared in
:mod:`heapflow.variables`; :func:`annotate` gives each one ``units``,
``long_name`` and ``comment``, and :func:`global_attributes` records the
conventions, the history, the heapflow version and the complete scene (as
TOML), so that a file alone reproduces its run.  ``docs/output.md`` documents
the schema.
"""

from __future__ import annotations

import datetime as _dt
import os
import tempfile
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from ..scene import Scene, scene_from_toml
from .variables import VARIABLES

try:
    __version__ = version("heapflow")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0+unknown"

__all__ = [
    "OPTIONS",
    "OutputFileError",
    "__version__",
    "annotate",
    "complete_records",
    "declared_attributes",
    "global_attributes",
    "history_line",
    "open_output",
    "output_exists",
    "output_folder",
    "partial_path",
    "scene_of",
    "write_netcdf",
]

CONVENTIONS = "CF-1.11"
REFERENCE = (
    'Y. Grasselli, H. J. Herrmann, G. Oron, S. Zapperi, "Effect of impact energy on the shape of granular heaps"'
)


#: The options an output error may tell the user to give, as each interface names them: the
#: argument of the Python call (``heapflow.run(..., overwrite=True)``) and the command-line flag.
#: The one place that decides: :meth:`OutputFileError.naming` builds a message in both terms.
OPTIONS: dict[str, tuple[str, str]] = {
    "overwrite": ("overwrite=True", "--overwrite"),
    "resume": ("resume=True", "--resume"),
    "output": ("another path", "-o NEW.nc"),
}


class OutputFileError(ValueError):
    """A file that is missing, unreadable, corrupt or not written by heapflow.

    ``str(exc)`` is the message in the Python API's terms (``pass overwrite=True``); a message
    that names an option also carries the command line's (``pass --overwrite``), which
    :meth:`cli_message` gives and the ``heapflow`` command prints.
    """

    def __init__(self, message: str, *, cli: str | None = None) -> None:
        super().__init__(message)
        self.cli = message if cli is None else cli

    def __reduce__(self) -> tuple[Any, ...]:  # pickled across dask like any exception, both messages kept
        return (type(self), (str(self),), {"cli": self.cli})

    def cli_message(self) -> str:
        """The message in the command line's terms (flags instead of Python arguments)."""
        return self.cli

    @classmethod
    def naming(cls, message: Callable[[Callable[[str], str]], str]) -> OutputFileError:
        """The error whose ``message(option)`` names options by :data:`OPTIONS`' keys, e.g.
        ``lambda option: f"... pass {option('overwrite')} to replace it"``: rendered once with the
        Python names and once with the flags."""
        return cls(message(lambda name: OPTIONS[name][0]), cli=message(lambda name: OPTIONS[name][1]))


def output_exists(path: Path) -> OutputFileError:
    """The refusal of an output that is there already: heapflow never replaces a result unasked."""
    return OutputFileError.naming(
        lambda option: (
            f"output {str(path)!r}: exists; pass {option('overwrite')} to replace it, "
            f"or give {option('output')} to keep it"
        )
    )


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
        "source": f"heapflow {__version__}",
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


def _encoding(ds: xr.Dataset) -> dict[str, dict[str, Any]]:
    enc: dict[str, dict[str, Any]] = {}
    for name in ds.variables:
        enc[str(name)] = {"_FillValue": None}
    return enc


def file_mode() -> int:
    """The mode a new file gets from the umask (``0o666 & ~umask``): what temporaries are given before
    they are renamed into place (mkstemp makes them 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def temporary_beside(path: Path) -> Path:
    """A new empty hidden file in ``path``'s folder, ``.NAME.XXXXXXXX.part`` (the name cut to 40
    characters, so that the temporary's name fits 255), which :func:`stray_temporaries` finds."""
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:40]}.", suffix=".part", dir=folder)
    os.close(fd)
    return Path(tmp)


def stray_temporaries(path: Path) -> list[Path]:
    """The temporaries of :func:`temporary_beside` for ``path`` that are still there (a kill left them)."""
    folder = path.parent if str(path.parent) else Path(".")
    return [stray for stray in folder.glob(f".{path.name[:40]}.*.part") if stray.is_file()]


def output_folder(path: Path) -> Path:
    """The folder an output ``path`` goes into; OutputFileError when it does not exist, or when
    ``path`` is there and is not a regular file (a folder, a device such as /dev/null, a pipe):
    outputs are renamed into place, which would replace it."""
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise OutputFileError(f"output {str(path)!r}: folder {str(folder)!r} does not exist")
    if path.exists() and not path.is_file():
        raise OutputFileError(
            f"output {str(path)!r}: not a regular file (a folder, device or pipe); give the path of a file to write"
        )
    return folder


def write_atomically(path: str | os.PathLike[str], write: Callable[[Path], object]) -> Path:
    """Make the file ``path`` by ``write(temporary)``: it appears complete or not at all.

    ``write`` fills a temporary file in the same folder, which is then renamed into place:
    an interrupted or failed write (a kill, a full disk) never leaves a truncated file at
    ``path``, and a symbolic link at ``path`` is replaced, never written through.
    """
    target = Path(path)
    output_folder(target)
    tmp = temporary_beside(target)
    try:
        write(tmp)
        os.chmod(tmp, file_mode())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return target


def write_netcdf(ds: xr.Dataset, path: str | os.PathLike[str]) -> Path:
    """Write ``ds`` to a netCDF4 file; the file appears complete or not at all (:func:`write_atomically`)."""
    return write_atomically(
        path, lambda tmp: ds.to_netcdf(tmp, format="NETCDF4", engine="netcdf4", encoding=_encoding(ds))
    )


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
    return scene_from_toml(str(ds.attrs["scene"]), name=str(ds.attrs.get("scene_name", "<file>")))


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
