"""Compilation cost of a transient run: the first short run in a fresh process against the second.

python experiments/compile_cost.py
"""

import time

started = time.perf_counter()
from heapflow import load_scene, run  # noqa: E402

imported = time.perf_counter()
run(load_scene("lead-beads", {"numerics.t_end": 1.0}), progress=False)
first = time.perf_counter()
run(load_scene("lead-beads", {"numerics.t_end": 1.0}), progress=False)
second = time.perf_counter()
print(f"import {imported - started:.2f} s, first 1-s run {first - imported:.2f} s, second {second - first:.2f} s")
