"""Ctrl-C and SIGTERM around the parts of a run that must not be cut: one mechanism for both uses.

* :func:`sigterm_as_interrupt`: within the block SIGTERM raises KeyboardInterrupt, so a run
  stopped by ``kill`` ends like one stopped by Ctrl-C (the driver keeps its partial file).
* :func:`deferred_interrupts`: within the block Ctrl-C and SIGTERM are held and acted on
  afterwards, so a KeyboardInterrupt never lands inside the netCDF library halfway
  through a record or a file's header; :func:`held_interrupts` holds them and says which came.

Signal handlers can only be set in the main thread; elsewhere (a dask worker's thread)
both blocks change nothing.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["deferred_interrupts", "held_interrupts", "sigterm_as_interrupt"]

Handler = Callable[[int, Any], None]


@contextlib.contextmanager
def _handlers(handler: Handler, *signums: int) -> Iterator[bool]:
    """Install ``handler`` for ``signums`` within the block and restore the previous ones after;
    yields whether it could (only the main thread can)."""
    if threading.current_thread() is not threading.main_thread():
        yield False
        return
    previous = {sig: signal.signal(sig, handler) for sig in signums}
    try:
        yield True
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM stops the run like Ctrl-C."""
    with _handlers(_raise_interrupt, signal.SIGTERM):
        yield


@contextlib.contextmanager
def held_interrupts() -> Iterator[list[int]]:
    """Hold Ctrl-C and SIGTERM while the block runs; yield the list of the signals that came, for the
    block's caller to act on (also when the block raised)."""
    caught: list[int] = []
    with _handlers(lambda signum, frame: caught.append(signum), signal.SIGINT, signal.SIGTERM):
        yield caught


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold Ctrl-C and SIGTERM while the block runs; raise KeyboardInterrupt after it if one came."""
    with held_interrupts() as caught:
        yield
    if caught:
        raise KeyboardInterrupt
