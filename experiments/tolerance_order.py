"""Error of the transient height against the solver tolerance, and its wall time: the observed order in rtol.

The steady shape does not depend on the time integration (a rigidly translating
profile is a fixed point), so work_precision.py cannot show an order in the
tolerance.  Here the height at a time in the middle of the transient (t = 600 s,
while the crater's floor is still bare) is compared with a reference run of
scipy's variable-order BDF (``persistent-bdf``) at rtol = 1e-11, atol = 1e-14 m, for the default
solver (``auto`` = ``bdf2``) in each error norm (``numerics.error_norm``: volume, the default, and
rms) and for ``persistent-bdf`` (scipy's RMS norm), at nx = 100, with atol = 1e-3 rtol m.  Two
errors: the largest over the cells, over the relief (what the RMS norm holds), and the mean, over
the mean height (what the volume norm holds); and the observed order in rtol of each (least squares
over the table).  ``--write`` puts the table into docs/performance.md between the tolerance_order markers.

    python experiments/tolerance_order.py [--nx 100] [--t 600] [--write]
"""

from __future__ import annotations

import argparse
import datetime
import sys
import time
from pathlib import Path

import numpy as np

from heapflow import load_scene, run

sys.path.insert(0, str(Path(__file__).parent))
from _docs import write_between_markers

DOC = Path(__file__).parent.parent / "docs" / "performance.md"
BEGIN = "<!-- tolerance_order: begin (written by experiments/tolerance_order.py --write) -->"
END = "<!-- tolerance_order: end -->"
TOLERANCES = (1e-4, 1e-5, 1e-6, 1e-7, 1e-8)
#: (label, solver, error norm or None for the solver's own)
CASES = (("auto, volume", "auto", "volume"), ("auto, rms", "auto", "rms"), ("persistent-bdf", "persistent-bdf", None))


def height_at(nx: int, t: float, rtol: float, solver: str, norm: str | None, atol: float | None = None) -> tuple:
    """The height at ``t`` from the empty cell, and the run's wall time."""
    overrides = {
        "numerics.nx": nx,
        "numerics.t_end": t,
        "numerics.rtol": rtol,
        "numerics.atol": 1e-3 * rtol if atol is None else atol,
        "output.interval": t / 10,
        "numerics.max_steps": 10**8,
        "numerics.solver": solver,
    }
    if norm is not None:
        overrides["numerics.error_norm"] = norm
    started = time.perf_counter()
    ds = run(load_scene("lead-beads", overrides), progress=False)
    return ds["height"].isel(t=-1).values, time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nx", type=int, default=100)
    parser.add_argument("--t", type=float, default=600.0)
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    for _, solver, norm in CASES:
        height_at(args.nx, 1.0, 1e-6, solver, norm)  # compile
    reference, _ = height_at(args.nx, args.t, 1e-11, "persistent-bdf", None, atol=1e-14)
    relief, level = float(np.ptp(reference)), float(np.mean(np.abs(reference)))
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    shown = "python experiments/tolerance_order.py" + ("" if args.nx == 100 else f" --nx {args.nx}")
    shown += "" if args.t == 600.0 else f" --t {args.t:g}"
    lines = [
        f"`{shown}`, {date}: lead-beads, nx = {args.nx}, the height at t = {args.t:g} s against `persistent-bdf` "
        "at rtol 1e-11; atol = 1e-3 rtol m; one warm run a row on a shared 2-core machine (walls indicative).",
        "",
        "| solver, norm | rtol | largest error / relief | mean error / mean height | wall (s) |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    orders = []
    for label, solver, norm in CASES:
        largest, mean = [], []
        for rtol in TOLERANCES:
            h, wall = height_at(args.nx, args.t, rtol, solver, norm)
            miss = np.abs(h - reference)
            largest.append(float(miss.max()) / relief)
            mean.append(float(miss.mean()) / level)
            lines.append(f"| {label} | {rtol:.0e} | {largest[-1]:.2e} | {mean[-1]:.2e} | {wall:.2f} |")
            print(lines[-1], flush=True)
        slope_max = np.polyfit(np.log(TOLERANCES), np.log(largest), 1)[0]
        slope_mean = np.polyfit(np.log(TOLERANCES), np.log(mean), 1)[0]
        orders.append(f"{label} {slope_max:.2f} (largest) and {slope_mean:.2f} (mean)")
    lines += ["", "Observed order in rtol (least squares over the table): " + "; ".join(orders) + "."]
    print("\n".join(lines[-1:]))
    if args.write:
        write_between_markers(DOC, BEGIN, END, "\n".join(lines))
        print(f"written into {DOC}")


if __name__ == "__main__":
    main()
