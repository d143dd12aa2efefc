"""``python -m heapflow`` is the ``heapflow`` command."""

import sys

from .cli import main

sys.exit(main())
