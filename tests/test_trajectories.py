"""The restructured package computes what the code before it computed (experiments/trajectory_check.py).

The script recomputes 14 cases (pde runs of both built-in scenes and both funnels, the energy
jump law, two other solvers, two automaton runs, a sweep on dask, the steady profile in every
eigenvalue regime, three fits) and compares every number and attribute with
experiments/trajectory_reference.nc, written before the restructuring and anew after issue 13's
deliberate solver changes (1c0f362); the bound is 1e-9 of
each variable's scale (the same machine gives bit-identical numbers: 0 is what it measures).
About 30 s with an empty compile cache, so it runs in `tox -e slow`.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]


@pytest.mark.slow
def test_every_number_agrees_with_the_reference_made_before_the_restructuring() -> None:
    # a subprocess: the sweep spawns dask workers that import the script's main module
    done = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "trajectory_check.py"), "--failures-only"],
        capture_output=True,
        text=True,
        timeout=1200,
        check=False,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "PASSED: every number agrees with the reference" in done.stdout
