"""Resource guards: refuse, before it starts, a job that would write or hold more than allowed.

Each product estimates its own size (an :class:`OutputSize`): an engine its run's
snapshots (``heapflow.engines``: the fields on the cell, plus the model state a
partial file keeps for --resume), the steady profile its fields once.  The guard
compares it with ``output.max_bytes`` and with the memory available: the same
estimate bounds the memory heapflow needs to hand back the Dataset.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .schema import SceneError

if TYPE_CHECKING:
    from .scene import Scene

__all__ = ["OutputSize", "available_memory", "check_resources"]


@dataclass(frozen=True)
class OutputSize:
    """Upper bound of the float64 values a product writes: ``count`` snapshots (or cells) of ``per`` values.

    ``key`` is the scene key that makes it smaller (named in the refusal).
    """

    count: int
    per: int
    key: str
    what: str = "snapshots"

    @property
    def bytes(self) -> int:
        return 8 * self.count * self.per

    @property
    def how(self) -> str:
        return f"{_count(self.count)} {self.what} x {_count(self.per)} values"


def _count(n: int) -> str:
    """A count as a message shows it: exact up to 10 digits, else to 3 figures (never a 300-digit number)."""
    if n < 10**10:
        return str(n)
    if n < 10**300:
        return f"{float(n):.3g}"
    return f"about 10^{len(str(n // 10**300)) + 299}" if n < 10**4000 else "more than 10^4000"


def available_memory() -> int:
    """Bytes of memory available now (MemAvailable), or the physical memory where that is unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _gb(n: float) -> str:
    if n >= 10**300:  # beyond a float's range once divided: say its size in digits
        return f"{_count(int(n) // 10**9)} GB"
    return f"{n / 1e9:.3g} GB"


def check_resources(scene: Scene, product: str, size: OutputSize) -> None:
    """Raise SceneError when ``product`` (``"run"``, ``"steady"``) of ``size`` would exceed
    ``output.max_bytes`` or half the available memory."""
    need = size.bytes
    if need > scene.output.max_bytes:
        raise SceneError(
            size.key,
            f"the {product} would write up to {_gb(need)} ({size.how}), above output.max_bytes = "
            f"{_gb(scene.output.max_bytes)}; write fewer snapshots or cells, or raise output.max_bytes",
        )
    memory = available_memory()
    if need > memory / 2:
        raise SceneError(
            size.key, f"the {product} would need about {_gb(need)} of memory ({size.how}); {_gb(memory)} is available"
        )
