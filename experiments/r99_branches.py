"""restitution = 0.99 at nx 200: is its cost the solver's or the model's?  Two branches of one trajectory.

issue 13 asks the row to end within 60 s.  Its wall time depended on the machine (90 to 108 s on the
machine of 2026-12-15, 25 to 37 s on that of 2026-12-24, the same code), so this script perturbs the
scene far below every tolerance and counts bdf2's steps in the three phases of the run: the crater
(t <= 8000 s), the burial of the wall deposits (8000 < t <= 10900 s) and the floor that follows (the
tracker stops it after 30 checks).  It then takes the state at t = 9000 s of the scene as it is and of
the perturbation ``--branch`` (r x (1 + 1e-12) by default), integrates each for 2 s with bdf2 (the
compiled loop, the scene's tolerances) and with scipy's BDF (rtol 1e-8, atol 1e-12, heapflow's
banded Jacobian), sampled every millisecond, and reports how far the two integrators differ and how
the height of the most active cell moves: in slips (stick-slip, a face switching between frozen and
flowing) or smoothly.

    python experiments/r99_branches.py [--write]   # about 6 minutes; --write: the tables into docs/stability.md
    python experiments/r99_branches.py --grid 100,400 [--write]   # the phases' table at other nx (its own markers)
    python experiments/r99_branches.py --compare-nx 400 [--write]  # the two integrators' comparison there

``--grid``: does the expensive branch survive refinement of the grid?  The same perturbations at each nx
given, their steps in the three phases (no branch comparison).

``--scan K``: how often is the expensive branch taken?  The restitution perturbed by k 1e-12 of itself,
k = -K ... K, each run only through the crater phase (to t = 8000 s, where the branches have parted:
about 4 400 steps on the cheap one, 24 000 on the expensive one), and the share of runs whose crater
takes more than twice the fewest steps of the scan (its own markers).

    python experiments/r99_branches.py --scan 6 [--write]   # about 1 minute

Counters are exact; walls are from one run on a shared machine.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

from heapflow import load_scene, run
from heapflow.model import HeapModel
from heapflow.model.compiled import evolution_rate
from heapflow.numerics import bdf2
from heapflow.numerics.jacobian import HALF_BAND, band_limits, make_jacobian
from heapflow.numerics.norms import norm_code

sys.path.insert(0, str(Path(__file__).parent))
from _bdf2_watch import watch_bdf2
from _docs import measured_at, write_between_markers

DOC = Path(__file__).parent.parent / "docs" / "stability.md"
BEGIN, END = "<!-- r99_branches begin -->", "<!-- r99_branches end -->"
GRID_BEGIN, GRID_END = "<!-- r99_branches:grid begin -->", "<!-- r99_branches:grid end -->"
COMPARE_BEGIN, COMPARE_END = "<!-- r99_branches:compare begin -->", "<!-- r99_branches:compare end -->"
SCAN_BEGIN, SCAN_END = "<!-- r99_branches:scan begin -->", "<!-- r99_branches:scan end -->"
R = 0.99
#: The phases of the run (s): the crater up to the first, the burial up to the second, the floor after.
CRATER_END, BURIAL_END = 8000.0, 10900.0
#: Where the branches are compared, and for how long (s), sampled at SAMPLE.
BRANCH_T, BRANCH_SPAN, SAMPLE = 9000.0, 2.0, 1e-3

#: (label, overrides besides restitution = 0.99); None values are filled in from the scene.
PERTURBATIONS: list[tuple[str, dict[str, Any]]] = [
    ("as it is", {}),
    ("r x (1 + 1e-12)", {"material.restitution": R * (1 + 1e-12)}),
    ("r x (1 - 1e-12)", {"material.restitution": R * (1 - 1e-12)}),
    ("atol x (1 + 1e-9)", {"numerics.atol": 1e-9 * (1 + 1e-9)}),
    ("W x (1 + 1e-12)", {"source.flux": None}),
]

#: (t_end of a stepper call, bdf2's counters by then), filled by watch_bdf2
_LOG: list[tuple[float, dict[str, Any]]] = []


def _overrides(extra: dict[str, Any], nx: int = 200) -> dict[str, Any]:
    over: dict[str, Any] = {"material.restitution": R, "numerics.nx": nx, **extra}
    if over.get("source.flux", 0) is None:
        over["source.flux"] = load_scene("lead-beads").source.flux * (1 + 1e-12)
    return over


def phases(nx: int = 200) -> list[str]:
    """A row for each perturbation at ``nx``: its wall, its steps in the three phases and its stop."""
    rows = [
        f"{'| nx ' if nx != 200 else ''}| perturbation | wall (s) | steps | crater (t <= 8000 s) "
        "| burial (8000 to 10 900 s) | floor (after) | ends at t (s) | stop reason |",
        f"{'| ---: ' if nx != 200 else ''}| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for label, extra in PERTURBATIONS:
        _LOG.clear()
        started = time.perf_counter()
        ds = run(load_scene("lead-beads", _overrides(extra, nx)), progress=False)
        wall = time.perf_counter() - started
        crater = max(info["steps"] for t, info in _LOG if t <= CRATER_END)
        burial = max(info["steps"] for t, info in _LOG if t <= BURIAL_END)
        total = _LOG[-1][1]["steps"]
        reason = str(ds.attrs.get("stop_reason", "")).split(";")[0]
        rows.append(
            f"{f'| {nx} ' if nx != 200 else ''}| {label} | {wall:.1f} | {total} | {crater} | {burial - crater} "
            f"| {total - burial} "
            f"| {float(ds.t[-1]):.0f} | {reason} |"
        )
        print(rows[-1], flush=True)
    return rows


def scan(k_max: int) -> list[str]:
    """The crater phase's steps for r x (1 + k 1e-12), k = -k_max ... k_max, and the share on the expensive branch."""
    steps: list[int] = []
    walls: list[float] = []
    for k in range(-k_max, k_max + 1):
        _LOG.clear()
        started = time.perf_counter()
        over = _overrides({"material.restitution": R * (1 + k * 1e-12), "numerics.t_end": CRATER_END})
        run(load_scene("lead-beads", over), progress=False)
        walls.append(time.perf_counter() - started)
        steps.append(int(_LOG[-1][1]["steps"]))
        print(f"k = {k:+d}: {steps[-1]} steps, {walls[-1]:.1f} s", flush=True)
    expensive = [n > 2 * min(steps) for n in steps]
    dear = [n for n, e in zip(steps, expensive, strict=True) if e] or [0]
    cheap = [n for n, e in zip(steps, expensive, strict=True) if not e]
    return [
        "| k (r x (1 + k 1e-12)) | " + " | ".join(f"{k:+d}" for k in range(-k_max, k_max + 1)) + " |",
        "| --- |" + " ---: |" * len(steps),
        "| crater steps (t <= 8000 s) | " + " | ".join(str(n) for n in steps) + " |",
        "| wall (s) | " + " | ".join(f"{w:.1f}" for w in walls) + " |",
        "",
        f"On the expensive branch (more than twice the fewest steps, {min(steps)}): **{sum(expensive)} of "
        f"{len(steps)}**; its crater phase takes {np.median(dear):.0f} "
        f"steps (median), the cheap one's {np.median(cheap):.0f}.",
    ]


def _state_at(model: HeapModel, scene: Any, t_stop: float) -> tuple[np.ndarray, Any]:
    """The state of the run at ``t_stop`` by the compiled loop (the same trajectory as ``heapflow.run``:
    the loop's steps do not depend on where it is interrupted), and the loop to go on with."""
    params = model.compiled_params()
    kl, ku = band_limits(model)
    state = model.initial_state()
    nf, n = state.shape
    ws = bdf2.workspace(nf, n, min(HALF_BAND, nf * n - 1), kl, ku)
    loop, counts = bdf2.new_loop_state(0.0, 1e-6), bdf2.new_counts()
    args = (model.source_flux, model.domain.dx, norm_code(scene.numerics.error_norm), model.affine_energy_and_closure)

    def advance(t: float) -> None:
        status = bdf2.integrate(
            state, t, params, scene.numerics.rtol, scene.numerics.atol, 10**9, True, kl, ku, ws, loop, counts, *args
        )
        assert status == bdf2.OK, status

    for t in np.arange(10.0, t_stop + 1.0, 10.0):
        advance(float(t))
    return state, advance


def branch(label: str, extra: dict[str, Any], nx: int = 200) -> str:
    scene = load_scene("lead-beads", _overrides(extra, nx))
    model = HeapModel.from_scene(scene)
    state, advance = _state_at(model, scene, BRANCH_T)
    start = state.copy()
    times = BRANCH_T + np.arange(1, round(BRANCH_SPAN / SAMPLE) + 1) * SAMPLE
    ours = []
    for t in times:
        advance(float(t))
        ours.append(state.copy())
    mine = np.array(ours)
    nf, n = start.shape
    params = model.compiled_params()
    jac, _ = make_jacobian(model)
    sol = solve_ivp(
        lambda t, y: evolution_rate(y.reshape(nf, n), t, params).ravel(),
        (BRANCH_T, times[-1]),
        start.ravel(),
        method="BDF",
        rtol=1e-8,
        atol=1e-12,
        jac=jac,
        t_eval=times,
        first_step=1e-5,
    )
    theirs = sol.y.T.reshape(-1, nf, n)
    height = mine[:, 0, :]
    # the most active cell: the largest departure of its height from a uniform rise over the span
    trend = height[0] + np.outer((times - BRANCH_T) / BRANCH_SPAN, height[-1] - height[0])
    cell = int(np.argmax(np.abs(height - trend).max(axis=0)))
    rise = np.diff(height[:, cell])
    share = float(np.sort(rise)[::-1][: len(rise) // 10].sum() / rise.sum()) if rise.sum() > 0 else float("nan")
    return (
        f"| {label} | {cell} | {np.abs(height - trend).max():.1e} | {share:.2f} "
        f"| {np.abs(mine[:, 0] - theirs[:, 0]).max():.1e} | {sol.nfev} |"
    )


def report(header: str, body: list[str], markers: tuple[str, str], write: bool) -> None:
    """Print ``header``, a blank line and ``body``; with ``write``, put them between ``markers`` in the doc."""
    text = "\n".join([header, "", *body])
    print(text)
    if write:
        write_between_markers(DOC, *markers, text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help="the tables into docs/stability.md")
    parser.add_argument(
        "--branch", type=int, default=1, help="the perturbation (its row, from 0) compared at t = 9000 s"
    )
    parser.add_argument("--grid", default="", help="comma-separated nx: only the phases' table at each")
    parser.add_argument(
        "--compare-nx", type=int, default=0, help="only the two integrators' comparison, at this nx (its own markers)"
    )
    parser.add_argument(
        "--scan", type=int, default=0, help="only the crater phase of r x (1 + k 1e-12), |k| <= SCAN (its own markers)"
    )
    args = parser.parse_args()
    watch_bdf2({}, _LOG)
    run(load_scene("lead-beads", {"numerics.nx": 40, "numerics.t_end": 50.0}), progress=False)  # compile
    if args.scan:
        report(
            f"`python experiments/r99_branches.py --scan {args.scan}` at {measured_at()}: lead-beads, "
            "restitution 0.99, nx 200, the default solver, each run to t = 8000 s (the steps exact).",
            scan(args.scan),
            (SCAN_BEGIN, SCAN_END),
            args.write,
        )
        return
    if args.grid:
        grid: list[str] = []
        for k, nx in enumerate(int(n) for n in args.grid.split(",")):
            table = phases(nx)
            grid.extend(table if k == 0 else table[2:])
        report(
            f"`python experiments/r99_branches.py --grid {args.grid}` at {measured_at()}: lead-beads, "
            "restitution 0.99, the default solver; one run each (the walls indicative, the steps exact).",
            grid,
            (GRID_BEGIN, GRID_END),
            args.write,
        )
        return
    compared = [PERTURBATIONS[0], PERTURBATIONS[args.branch]]
    lines = [
        "| from the state at t = 9000 s of | most active cell | its largest departure from a uniform rise (m) "
        "| share of its 2 s rise in the largest tenth of the 1 ms intervals "
        "| max height difference bdf2 - scipy BDF (m) "
        "| scipy's rate evaluations |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    if args.compare_nx:
        for label, extra in compared:
            lines.append(branch(label, extra, args.compare_nx))
            print(lines[-1], flush=True)
        report(
            f"`python experiments/r99_branches.py --compare-nx {args.compare_nx} --branch {args.branch}` at "
            f"{measured_at()}: lead-beads, restitution 0.99, nx {args.compare_nx}.",
            lines,
            (COMPARE_BEGIN, COMPARE_END),
            args.write,
        )
        return
    rows = phases()
    for label, extra in compared:
        lines.append(branch(label, extra))
        print(lines[-1], flush=True)
    report(
        f"`python experiments/r99_branches.py` at {measured_at()}: lead-beads, restitution 0.99, nx 200, "
        "the default solver; one run each on a shared 2-core machine (the walls indicative, the steps exact).",
        [*rows, "", *lines],
        (BEGIN, END),
        args.write,
    )


if __name__ == "__main__":
    main()
