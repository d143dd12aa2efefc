"""Compilation cost of a transient run: cold (empty cache) and cached start-up, each in a fresh process.

    python experiments/compile_cost.py [--processes 3] [--cache-dir DIR] [--scene lead-beads]
        [--then SCENE[:KEY=VALUE,...]] ...

Runs ``--processes`` fresh Python processes one after the other, each importing heapflow and
running the scene for 1 s of simulated time twice.  They share one cache directory
(``HEAPFLOW_CACHE_DIR``, and ``NUMBA_CACHE_DIR`` for numba's own ``cache=True`` functions, both
in ``--cache-dir``, a new empty temporary directory by default), so the first process is cold
(it compiles and caches everything a run needs) and the others load the cache.  Prints per
process the import time, the first run (compilation or cache loading, and the run; wall
clock and the process's CPU time, which other load on the machine disturbs less) and the
second run in the same process (neither), and the size of the cache.  Each ``--then`` runs one
more fresh process on the same cache, with another scene or other processes (e.g.
``lead-beads:cell.boundary=open``): what a composition not yet run costs once another is cached.

It uses only ``heapflow.load_scene`` and ``heapflow.run``, so it measures any version of the
package: ``PYTHONPATH=/path/to/other/tree python experiments/compile_cost.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def child(case: str) -> None:
    started = time.perf_counter()
    import heapflow

    scene, _, settings = case.partition(":")
    overrides: dict[str, object] = {"numerics.t_end": 1.0}
    for item in filter(None, settings.split(",")):
        key, _, value = item.partition("=")
        try:  # a number, as the CLI's --set reads it; else a word
            overrides[key] = float(value)
        except ValueError:
            overrides[key] = value
    imported = time.perf_counter()
    cpu = time.process_time()
    heapflow.run(heapflow.load_scene(scene, overrides), progress=False)
    first, first_cpu = time.perf_counter(), time.process_time() - cpu
    heapflow.run(heapflow.load_scene(scene, overrides), progress=False)
    second = time.perf_counter()
    times = {"import": imported - started, "first": first - imported, "first_cpu": first_cpu, "second": second - first}
    print(json.dumps({"times": times, "package": str(Path(heapflow.__file__).parent)}))


def size(directory: Path) -> int:
    return sum(f.stat().st_size for f in directory.rglob("*") if f.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--processes", type=int, default=3, help="fresh processes in a row (default 3)")
    parser.add_argument("--cache-dir", type=Path, help="the cache directory (default: a new empty one)")
    parser.add_argument("--scene", default="lead-beads")
    parser.add_argument(
        "--then", action="append", default=[], help="SCENE[:KEY=VALUE,...]: one more fresh process (repeatable)"
    )
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.scene)
        return
    cache = args.cache_dir or Path(tempfile.mkdtemp(prefix="heapflow-compile-cost-"))
    env = {**os.environ, "HEAPFLOW_CACHE_DIR": str(cache / "heapflow"), "NUMBA_CACHE_DIR": str(cache / "numba")}
    print(f"cache {cache} ({'empty' if not any(cache.iterdir()) else 'in use'})")
    for k, case in enumerate([args.scene] * args.processes + args.then):
        command = [sys.executable, __file__, "--child", "--scene", case]
        out = subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout
        result = json.loads(out.strip().splitlines()[-1])
        t = result["times"]
        if k == 0:
            print(f"heapflow from {result['package']}")
        print(
            f"process {k + 1} ({case}): import {t['import']:.2f} s, first 1-s run {t['first']:.2f} s "
            f"(CPU {t['first_cpu']:.2f} s), second {t['second']:.2f} s; cache {size(cache) / 1e6:.1f} MB"
        )


if __name__ == "__main__":
    main()
