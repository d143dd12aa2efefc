"""Resource guards: refuse, before it starts, a job that would write or hold more than allowed.

The estimate counts the float64 values a product writes: for a run, every
snapshot's fields on the cell (plus the model state a partial file keeps for
--resume); for the steady profile, its fields once.  The same estimate bounds
the memory heapflow needs to hand back the Dataset.
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING

from .schema import SceneError

if TYPE_CHECKING:
    from .scene import Scene

__all__ = ["available_memory", "check_resources", "estimate_bytes"]


def estimate_bytes(scene: Scene, product: str) -> tuple[int, str]:
    """Upper bound of the bytes a product of ``scene`` writes, and how it was counted."""
    fields = len(scene.output.variables)
    if product == "steady":
        nx = scene.numerics.nx
        return 8 * nx * (fields + 2), f"{nx} cells x {fields + 2} values"
    if scene.engine == "automaton":
        columns = round(scene.cell.width / scene.material.jump_length)
        snapshots = scene.automaton.grains // scene.automaton.snapshot_every + 1
        per = columns * (fields + 1)
    else:
        nx = scene.numerics.nx
        snapshots = math.floor(scene.numerics.t_end / scene.output.interval) + 1
        per = nx * fields + 3 * (nx // 2 if scene.source.position == "center" else nx) + 2
    return 8 * snapshots * per, f"{snapshots} snapshots x {per} values"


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
    return f"{n / 1e9:.3g} GB"


def check_resources(scene: Scene, product: str) -> None:
    """Raise SceneError when the product would exceed ``output.max_bytes`` or half the available memory."""
    need, how = estimate_bytes(scene, product)
    key = (
        "numerics.nx"
        if product == "steady"
        else ("automaton.snapshot_every" if scene.engine == "automaton" else "output.interval")
    )
    if need > scene.output.max_bytes:
        raise SceneError(
            key,
            f"the {product} would write up to {_gb(need)} ({how}), above output.max_bytes = "
            f"{_gb(scene.output.max_bytes)}; write fewer snapshots or cells, or raise output.max_bytes",
        )
    memory = available_memory()
    if need > memory / 2:
        raise SceneError(
            key, f"the {product} would need about {_gb(need)} of memory ({how}); {_gb(memory)} is available"
        )
