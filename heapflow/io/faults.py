"""Fault points: the places of the write path where a test can kill heapflow's own process.

:func:`fault_point` ``(name)`` does nothing unless the environment variable ``HEAPFLOW_FAULT``
(read at each call) equals ``name``, or ``name@k`` at the point's ``k``-th call (a record's
index); then the process kills itself with SIGKILL, as a power cut or ``kill -9`` would at that
moment.  The SIGKILL harness (``tests/test_kill_harness.py``, in ``tox -e slow``) uses them to
stop a run deterministically in each phase of its write path and checks that ``--resume``
alone ends on the uninterrupted result.  The points:

``part-created``
    the partial file ``FILE.part`` has just been renamed into place (its header complete,
    no record yet).
``record-uncommitted``
    record ``k``'s fields, state, checksum and time are written and synced, its commit
    (``committed_records = k + 1``) is not (``record-uncommitted@k`` for the ``k``-th record,
    counted from 0).
``checkpoint-written``
    a solver checkpoint has been written and fsynced to its temporary beside ``FILE``, not yet
    renamed over ``.FILE.checkpoint`` (the one before is still there; ``checkpoint-written@k``
    for the ``k``-th checkpoint of the process, counted from 0).
``abandon``
    :meth:`~heapflow.io.sink.SnapshotFile.abandon` has set the new ``stop_reason`` in the
    header, which is not yet written back (the partial file is not closed).
``final-written``
    the final file has been written to its temporary beside ``FILE`` (``.FILE.XXXX.part``),
    which is neither synced nor renamed yet (:func:`heapflow.io.write_atomically`).
``renamed``
    the final file has been renamed into place; ``FILE.part`` is not removed yet.
"""

from __future__ import annotations

import os
import signal

__all__ = ["FAULT_VARIABLE", "POINTS", "fault_point"]

#: The environment variable that names the fault point to die at.
FAULT_VARIABLE = "HEAPFLOW_FAULT"

#: Every fault point of heapflow (the module docstring says where each is).
POINTS = ("part-created", "record-uncommitted", "checkpoint-written", "abandon", "final-written", "renamed")


def fault_point(name: str, index: int | None = None) -> None:
    """A place where the process dies by SIGKILL when ``$HEAPFLOW_FAULT`` is ``name`` (or ``name@index``)."""
    wanted = os.environ.get(FAULT_VARIABLE)
    if wanted is None:
        return
    if wanted == name or (index is not None and wanted == f"{name}@{index}"):
        os.kill(os.getpid(), signal.SIGKILL)
