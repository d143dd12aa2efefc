"""heapflow's compiled functions and their disk cache: :func:`jit`, ``numba.njit`` with a cache that knows its sources.

numba's own ``cache=True`` keys a function's cache to its own file: an edit in
:mod:`heapflow.model.processes` would leave the cached BDF2 loop of
:mod:`heapflow.numerics.bdf2`, which has the kernels compiled into it, in force.  :func:`jit`
keys every cache entry to a fingerprint of all the files whose compiled code can end up
inside a compiled function instead (:data:`SOURCES`: every module of ``heapflow.model`` and
``heapflow.numerics``, the layers that hold compiled code, and the function's own file), so
any edit there is a cache miss, and recompiles.

Entries live in ``<cache_dir()>/numba-<fingerprint>/``, one directory per state of the
sources; a process that writes a new one prunes all but the :data:`KEEP` most recently used
(and the generated modules of heapflow's earlier cache).  :func:`cache_dir` is
``$HEAPFLOW_CACHE_DIR``, else ``$XDG_CACHE_HOME/heapflow`` (``~/.cache/heapflow``), read at
each load and save; where it cannot be written, functions are compiled in memory, per
process, as without a cache.

The cache is numba's own index-and-data format (``numba.core.caching``) with a locator of
heapflow's: the index of each function holds one entry per type signature, and every
composition of processes is the same signature (the processes' kinds are values,
:mod:`heapflow.model.processes`), so the loops are compiled once and loaded after.  With
``NUMBA_DISABLE_JIT=1`` the functions stay plain Python (for coverage and debugging) and give
the same numbers.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, ClassVar

import numba as nb
from numba.core.caching import CompileResultCacheImpl, FunctionCache, IndexDataCacheFile, _CacheLocator
from numba.core.dispatcher import Dispatcher

__all__ = ["KEEP", "SOURCES", "cache_dir", "fingerprint", "jit", "prune"]

_PACKAGE = Path(__file__).resolve().parent.parent

#: The files whose compiled code a compiled function of heapflow can contain.
SOURCES: tuple[Path, ...] = tuple(sorted((*_PACKAGE.glob("model/*.py"), *_PACKAGE.glob("numerics/*.py"))))

#: Fingerprint directories kept in the cache (the newest by use); older ones are pruned.
KEEP = 4

_PREFIX = "numba-"


def cache_dir() -> Path:
    """Where numba's cache of heapflow's compiled functions lives."""
    if "HEAPFLOW_CACHE_DIR" in os.environ:
        return Path(os.environ["HEAPFLOW_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "heapflow"


@functools.lru_cache(maxsize=256)
def _file_digest(path: str, mtime_ns: int, size: int) -> bytes:
    return hashlib.sha256(Path(path).read_bytes()).digest()


def fingerprint(paths: Iterable[Path] = SOURCES) -> str:
    """A hash of the contents of ``paths`` (re-read whenever a file's time stamp or size changes)."""
    digest = hashlib.sha256()
    for path in paths:
        stat = os.stat(path)
        digest.update(str(path.name).encode())
        digest.update(_file_digest(str(path), stat.st_mtime_ns, stat.st_size))
    return digest.hexdigest()[:20]


def prune(directory: Path, current: str, keep: int = KEEP) -> list[Path]:
    """Remove all fingerprint directories of ``directory`` but ``current`` and the newest ``keep - 1``
    others (by modification time, which loading refreshes), and the generated modules of heapflow's
    earlier cache; the paths removed."""
    removed: list[Path] = []
    others = [p for p in directory.glob(_PREFIX + "*") if p.is_dir() and p.name != current]
    others.sort(key=lambda p: p.stat().st_mtime, reverse=True)
    for stale in others[max(keep - 1, 0) :]:
        shutil.rmtree(stale, ignore_errors=True)
        removed.append(stale)
    for legacy in (*directory.glob("heapflow_composition_*"), *directory.glob("__pycache__/heapflow_composition_*")):
        legacy.unlink(missing_ok=True)
        removed.append(legacy)
    return removed


class _Locator(_CacheLocator):
    """numba's cache locator for heapflow: the directory and the stamp of the fingerprint."""

    def __init__(self, py_func: Any, py_file: str) -> None:
        self._py_file = py_file
        self._module = py_func.__module__
        self._sources = tuple(sorted({*SOURCES, Path(py_file).resolve()}))
        # the sources as this process imported them (the function is being defined now): a stamp
        # taken at save time instead would file code compiled from the imported source under the
        # fingerprint of a file edited since, and a later process would load that stale code
        self._stamp = fingerprint(self._sources)

    def get_source_stamp(self) -> str:
        return self._stamp

    def get_cache_path(self) -> str:
        return str(cache_dir() / (_PREFIX + self.get_source_stamp()))

    def get_disambiguator(self) -> str:
        return self._module

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> _Locator:
        return cls(py_func, py_file)


class _Impl(CompileResultCacheImpl):
    _locator_classes = [_Locator]  # noqa: RUF012 (numba reads the class attribute)


class DiskCache(FunctionCache):
    """numba's function cache: the directory looked up at each load and save, the stamp fixed at definition.

    An unreadable or unwritable directory is a miss: the function is compiled in memory; a damaged
    entry (its index or data cut short) is a miss too, and is written again.
    """

    _impl_class = _Impl
    _pruned: ClassVar[set[str]] = set()  # directories this process has pruned around

    def __init__(self, py_func: Any) -> None:  # numba's would fix the directory at import
        self._name = repr(py_func)
        self._py_func = py_func
        self._impl = self._impl_class(py_func)
        self._touched: set[str] = set()
        self.enable()

    @property
    def cache_path(self) -> str:
        return str(self._impl.locator.get_cache_path())

    def _file(self) -> IndexDataCacheFile:
        locator = self._impl.locator
        return IndexDataCacheFile(locator.get_cache_path(), self._impl.filename_base, locator.get_source_stamp())

    def flush(self) -> None:
        try:
            self._file().flush()
        except OSError:
            pass

    def _load_overload(self, sig: Any, target_context: Any) -> Any:
        if not self._enabled:
            return None
        try:
            cache_file = self._file()
        except OSError:
            return None
        try:
            data = cache_file.load(self._index_key(sig, target_context.codegen()))
        except OSError:
            return None
        except Exception:  # an entry cut short or damaged (a power cut while it was written): a miss
            self._forget(cache_file)
            return None
        if data is None:
            return None
        path = self.cache_path
        if path not in self._touched:  # mark the directory as in use, against pruning
            self._touched.add(path)
            try:
                os.utime(path)
            except OSError:
                pass
        try:
            return self._impl.rebuild(target_context, data)
        except Exception:  # a damaged entry that unpickled: a miss, compiled again
            self._forget(cache_file)
            return None

    @staticmethod
    def _forget(cache_file: IndexDataCacheFile) -> None:
        """Remove the index of a damaged entry, so that the function compiled again is saved anew."""
        try:
            os.unlink(cache_file._index_path)
        except (OSError, AttributeError):
            pass

    def _save_overload(self, sig: Any, data: Any) -> None:
        if not self._enabled or not self._impl.check_cachable(data):
            return
        try:
            self._impl.locator.ensure_cache_path()
            key = self._index_key(sig, data.codegen)
            self._file().save(key, self._impl.reduce(data))
        except OSError:  # not writable: the function stays compiled in memory
            return
        path = Path(self.cache_path)
        if str(path) not in DiskCache._pruned:
            DiskCache._pruned.add(str(path))
            prune(path.parent, path.name)


def jit(function: Callable[..., Any] | None = None, **options: Any) -> Any:
    """``numba.njit(function, **options)`` with heapflow's disk cache (:class:`DiskCache`)."""

    def decorate(func: Callable[..., Any]) -> Any:
        dispatcher = nb.njit(**options)(func)
        if isinstance(dispatcher, Dispatcher):  # not with NUMBA_DISABLE_JIT=1 (plain Python, e.g. for coverage)
            dispatcher._cache = DiskCache(dispatcher.py_func)  # type: ignore[attr-defined]  # as enable_caching does
        return dispatcher

    return decorate if function is None else decorate(function)
