"""Helpers shared by the tests that run heapflow in a subprocess and signal it."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path


def wait_for_snapshots(part: Path, count: int, proc: subprocess.Popen[str], timeout: float = 120.0) -> None:
    """Poll the partial file (netCDF-3, readable while it grows) until it holds `count` complete snapshots.

    The record count grows before a record's time is written (the time goes last), so the
    records are counted as `heapflow.io.complete_records` counts them, as a reader of the file would.
    """
    import netCDF4

    from heapflow.io import complete_records

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if part.exists():
            try:
                with netCDF4.Dataset(part) as nc:
                    if complete_records(nc["t"][:]) >= count:
                        return
            except (OSError, KeyError, RuntimeError):
                pass  # created but not yet through its header
        time.sleep(0.05)
    raise AssertionError(f"no {count} snapshots in {part} after {timeout} s")
