"""``python -m heapflow`` is the ``heapflow`` command."""

import sys

if __name__ == "__main__":  # not when a sweep's worker processes (spawned) import the main module
    try:
        from .cli import main
    except KeyboardInterrupt:  # Ctrl-C while the command line itself is imported: one line, 130
        print("heapflow: interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(main())
