"""Parameter sweeps on dask.distributed (the only part of heapflow that imports it).

``plan`` (the ``--vary`` grammar and the members) -> ``cluster`` (members as futures,
each running ``member.run_member``; a steady sweep's chunks of members along the last
varied key, each running ``member.solve_chain``) -> ``store`` (a file per finished
member) -> ``combine`` (one Dataset); :func:`sweep` drives them.
"""

from .combine import combine
from .plan import RESULTS, STATUS, STEADY_RESULTS, Member, SweepError, dimension_name, parse_vary, plan
from .store import store_path
from .sweep import sweep

__all__ = [
    "RESULTS",
    "STATUS",
    "STEADY_RESULTS",
    "Member",
    "SweepError",
    "combine",
    "dimension_name",
    "parse_vary",
    "plan",
    "store_path",
    "sweep",
]
