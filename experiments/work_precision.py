"""Work-precision of the time steppers: error of the steady shape against wall time to reach it.

For each solver and a range of resolutions (numerics.nx) and tolerances
(numerics.rtol, atol = 1e-3 rtol m), one warm run of the lead-beads scene from the empty
cell to its steady state, all in this process on this machine.  Two errors of the
steady shape, both max |difference| of the co-moving shapes over the relief:

* ``error_reference``: against a converged reference of the same discrete
  equations (same nx, scipy's variable-order BDF, ``persistent-bdf``, at rtol
  1e-10, an integrator independent of the default ``bdf2``): the time
  integration's error alone;
* ``error_analytic``: against the analytic quasi-static profile (the
  ``deviation_from_analytic`` of the run): discretisation in x plus the
  finite-mobility correction.

Also the hand-written method of lines of the solver issue (experiments/mol_baseline.py,
first-order upwind, numpy, scipy BDF with a sparsity pattern) at the same nx, run
to t = 2000 s as the issue did.  Writes experiments/work_precision.nc and .png and
prints a markdown table with the observed orders and the time ratios; ``--write`` puts them into
docs/performance.md between the work_precision markers.  ``auto`` is ``bdf2`` here, with the scene's
error norm (``numerics.error_norm``, "volume" by default since 2026-12-15).

    python experiments/work_precision.py            # about 4 minutes on 2 cores (13 in the RMS norm)
    python experiments/work_precision.py --quick    # nx 50 and 100 only
    python experiments/work_precision.py --write    # and write the table into docs/performance.md
"""

from __future__ import annotations

import argparse
import datetime
import sys
import time
from pathlib import Path

import numpy as np
import xarray as xr

from heapflow import RunError, load_scene, run
from heapflow.analysis import comoving_shape

HERE = Path(__file__).parent
DOC = HERE.parent / "docs" / "performance.md"
BEGIN = "<!-- work_precision: begin (written by experiments/work_precision.py --write) -->"
END = "<!-- work_precision: end -->"

#: solver -> (resolutions, tolerances); explicit steppers are stiffness-bound, so only the coarse grids.
PLAN = {
    "auto": ((50, 100, 200, 400), (1e-4, 1e-5, 1e-6, 1e-7, 1e-8)),
    "persistent-bdf": ((50, 100, 200), (1e-4, 1e-6, 1e-8)),
    "scipy-sparse": ((50, 100, 200), (1e-4, 1e-6)),
    "scipy": ((50, 100, 200), (1e-6,)),
    "runge-kutta": ((50, 100), (1e-4,)),
    "euler": ((50, 100), (np.nan,)),
}


def scene_for(solver: str, nx: int, rtol: float):
    over = {"numerics.solver": solver, "numerics.nx": nx, "numerics.max_steps": 10**8}
    if np.isfinite(rtol):
        over.update({"numerics.rtol": rtol, "numerics.atol": 1e-3 * rtol})
    return load_scene("lead-beads", over)


def timed_run(scene):
    started = time.perf_counter()
    try:
        ds = run(scene, progress=False)
    except RunError as exc:  # recorded as a row without a steady shape
        print(f"  {scene.numerics.solver} nx={scene.numerics.nx}: {exc}", flush=True)
        ds = xr.Dataset({"mass_balance_error": ((), np.nan)})
    return time.perf_counter() - started, ds


def relative(shape: xr.DataArray, reference: xr.DataArray) -> float:
    a, b = comoving_shape(shape), comoving_shape(reference)
    return float(np.abs(a - b).max() / (b.max() - b.min()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="nx 50 and 100 only")
    parser.add_argument("--write", action="store_true", help="the table into docs/performance.md")
    args = parser.parse_args()
    sys.path.insert(0, str(HERE))
    from mol_baseline import baseline_run

    rows = []
    references = {}
    for solver, (grids, tols) in PLAN.items():
        grids = tuple(n for n in grids if not args.quick or n <= 100)
        if not grids:
            continue
        timed_run(load_scene("lead-beads", {"numerics.solver": solver, "numerics.nx": 20, "numerics.t_end": 1.0}))
        for nx in grids:
            if nx not in references:
                _, ref = timed_run(scene_for("persistent-bdf", nx, 1e-10))
                if "steady_shape" in ref:
                    references[nx] = ref["steady_shape"]
            for rtol in tols:
                wall, ds = timed_run(scene_for(solver, nx, rtol))
                steady = "steady_shape" in ds and np.isfinite(float(ds["steady_time"])) and nx in references
                rows.append(
                    {
                        "solver": solver,
                        "nx": nx,
                        "rtol": rtol,
                        "wall_time": wall,
                        "steady_time": float(ds["steady_time"]) if steady else np.nan,
                        "error_reference": relative(ds["steady_shape"], references[nx]) if steady else np.nan,
                        "error_analytic": float(ds["deviation_from_analytic"]) if steady else np.nan,
                        "mass_balance_error": float(ds["mass_balance_error"]),
                        "rhs_evaluations": float(ds.attrs.get("rhs_evaluations") or np.nan),
                    }
                )
                print(rows[-1], flush=True)
    for nx in (50, 100, 200) if not args.quick else (50, 100):
        base = baseline_run(load_scene("lead-beads"), 2000.0, nx)
        rows.append(
            {
                "solver": "mol-baseline",
                "nx": nx,
                "rtol": 1e-6,
                "wall_time": base["wall"],
                "steady_time": np.nan,
                "error_reference": np.nan,
                "error_analytic": base["error"],
                "mass_balance_error": np.nan,
                "rhs_evaluations": float(base["nfev"]),
            }
        )
        print(rows[-1], flush=True)

    ds = xr.Dataset(
        {k: ("run", np.array([r[k] for r in rows])) for k in rows[0]},
        attrs={"title": "heapflow work-precision, lead-beads", "command": "python experiments/work_precision.py"},
    )
    units = {"nx": "1", "rtol": "1", "wall_time": "s", "steady_time": "s", "error_reference": "1"}
    for k, u in units.items():
        ds[k].attrs["units"] = u
    ds.to_netcdf(HERE / "work_precision.nc")
    lines = report(ds)
    print("\n" + "\n".join(lines))
    plot(ds)
    if args.write:
        from _docs import write_between_markers

        command = "python experiments/work_precision.py" + (" --quick" if args.quick else "")
        date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
        norm = load_scene("lead-beads").numerics.error_norm
        head = (
            f"`{command}`, {date}: one process, warm; `auto` is `bdf2` with its local error and Newton's "
            f'corrections in the "{norm}" norm (`numerics.error_norm`); a shared 2-core machine, so the walls '
            "are indicative."
        )
        write_between_markers(DOC, BEGIN, END, "\n".join([head, "", *lines]))
        print(f"written into {DOC.relative_to(HERE.parent)}")


def report(ds: xr.Dataset) -> list[str]:
    """The runs as a markdown table, then the observed orders in nx and rtol and the wall-time ratios
    at the default scene (nx = 200, rtol 1e-6), as a list."""
    lines = [
        "| solver | nx | rtol | wall (s) | steady at (s) | error vs reference | error vs analytic | mass |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for i in range(ds.sizes["run"]):
        r = {k: ds[k].values[i] for k in ds}
        lines.append(
            f"| {r['solver']} | {r['nx']} | {r['rtol']:.0e} | {r['wall_time']:.2f} | {r['steady_time']:.0f} | "
            f"{r['error_reference']:.2e} | {r['error_analytic']:.2e} | {r['mass_balance_error']:.1e} |"
        )
    lines.append("")
    solver = ds["solver"].values
    auto = (solver == "auto") & (ds["rtol"].values == 1e-8)
    nxs, errs = ds["nx"].values[auto], ds["error_analytic"].values[auto]
    orders = np.log(errs[:-1] / errs[1:]) / np.log(nxs[1:] / nxs[:-1])
    shown = ", ".join(f"{o:.2f}" for o in orders)
    lines.append(
        f"* observed order in nx (auto, rtol 1e-8, against the analytic profile, nx = "
        f"{', '.join(str(n) for n in nxs)}): {shown}"
    )
    for nx in np.unique(ds["nx"].values[solver == "auto"]):
        sel = (solver == "auto") & (ds["nx"].values == nx)
        tol, err = ds["rtol"].values[sel], ds["error_reference"].values[sel]
        good = np.isfinite(err) & (err > 0)
        if good.sum() > 1:
            slope = np.polyfit(np.log(tol[good]), np.log(err[good]), 1)[0]
            lines.append(
                f"* observed order in rtol (auto, nx = {nx}, against the reference, the {good.sum()} steady runs): "
                f"{slope:.2f}"
            )
    default = (solver == "auto") & (ds["nx"].values == 200) & (ds["rtol"].values == 1e-6)
    if default.any():
        t_default = ds["wall_time"].values[default][0]
        ratios = []
        for other in ("mol-baseline", "scipy", "scipy-sparse", "persistent-bdf"):
            sel = (solver == other) & (ds["nx"].values == 200)
            if other != "mol-baseline":
                sel &= ds["rtol"].values == 1e-6
            if sel.any():
                ratios.append(f"{other} {ds['wall_time'].values[sel][0] / t_default:.1f}")
        lines.append(f"* wall / the default's (nx = 200, rtol 1e-6): {', '.join(ratios)}")
    return lines


def plot(ds: xr.Dataset) -> None:
    """Both errors against the wall time: a colour a solver, a marker a resolution, each solver's runs at
    one nx (its rtol sweep) joined by a line; two legends, no labels on the points (they overlapped)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    solver, nxs, wall = ds["solver"].values, ds["nx"].values, ds["wall_time"].values
    names = list(dict.fromkeys(solver))
    colours = {name: f"C{i}" for i, name in enumerate(names)}
    markers = dict(zip(sorted(set(nxs.tolist())), "os^Dv<>", strict=False))
    shown: set[str] = set()
    for ax, key in zip(axes, ("error_analytic", "error_reference"), strict=True):
        y = ds[key].values
        for name in names:
            for nx in sorted(set(nxs[solver == name].tolist())):
                sel = (solver == name) & (nxs == nx) & np.isfinite(y)
                if not sel.any():
                    continue
                order = np.argsort(wall[sel])
                ax.loglog(
                    wall[sel][order], y[sel][order], marker=markers[nx], color=colours[name], lw=0.8, ms=6, alpha=0.85
                )
                shown.add(name)
    axes[0].set(xlabel="wall time (s; mol-baseline: to t = 2000 s)", ylabel="steady shape vs analytic (of relief)")
    axes[1].set(xlabel="wall time to the steady state (s)", ylabel="steady shape vs same-nx reference (of relief)")
    solver_handles = [Line2D([], [], color=colours[n], marker="o", lw=0.8, label=n) for n in names if n in shown]
    nx_handles = [Line2D([], [], color="0.3", marker=m, ls="", label=f"nx = {n}") for n, m in markers.items()]
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(handles=solver_handles, fontsize=8, loc="upper right", title="solver", title_fontsize=8)
    axes[1].legend(handles=nx_handles, fontsize=8, loc="upper right", title="resolution", title_fontsize=8)
    fig.suptitle("lead-beads: work-precision (lines join one solver's runs at one nx, rtol 1e-4 to 1e-8)")
    fig.tight_layout()
    fig.savefig(HERE / "work_precision.png", dpi=120)


if __name__ == "__main__":
    main()
