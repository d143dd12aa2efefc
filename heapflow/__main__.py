"""``python -m heapflow`` is the ``heapflow`` command."""

import sys

from .cli import main

if __name__ == "__main__":  # not when a sweep's worker processes (spawned) import the main module
    sys.exit(main())
