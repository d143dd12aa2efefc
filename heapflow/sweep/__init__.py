"""Parameter sweeps on dask.distributed: the only part of heapflow that imports it."""

from .sweep import RESULTS, STATUS, Member, SweepError, combine, dimension_name, parse_vary, plan, store_path, sweep

__all__ = [
    "RESULTS",
    "STATUS",
    "Member",
    "SweepError",
    "combine",
    "dimension_name",
    "parse_vary",
    "plan",
    "store_path",
    "sweep",
]
