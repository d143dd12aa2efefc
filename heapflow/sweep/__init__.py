"""Parameter sweeps on dask.distributed (the only part of heapflow that imports it).

``plan`` (the ``--vary`` grammar and the members) -> ``cluster`` (members as futures,
each running ``member.run_member``) -> ``store`` (a file per finished member) ->
``combine`` (one Dataset); :func:`sweep` drives them.
"""

from .combine import combine
from .plan import RESULTS, STATUS, Member, SweepError, dimension_name, parse_vary, plan
from .store import store_path
from .sweep import sweep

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
