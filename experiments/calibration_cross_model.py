"""Cross-model calibration: the steady continuum model fitted to shapes it was not derived from (issue 18).

1. The automaton (Alonso, Hovi and Herrmann's lattice, ``engine = "automaton"``) on lead-beads for
   Z0 = 1 ... 14 cm: each run's steady shape (the time-averaged co-moving shape over the last half
   of the snapshots), its sigma the scatter of the co-moving snapshots in that window over the square
   root of their number; calibrated by the steady model with r, Gamma, u free, then with delta too.
   The automaton's r, u and delta are its inputs; the continuum's are effective.  theta_c of the fit
   against the automaton's measured far-field slope.
2. The transient model (the PDE engine, nx = 200) on lead-beads for the same drop heights, at the
   scene's mobility D = 0.01 m2/s, 100 times less and 100 times more: each run's steady shape
   (no sigma: an unweighted fit), calibrated by the steady model with r, Gamma, u free, against the
   scene's true values; and the same calibration of the finite-mobility steady profile
   (heapflow.model.FiniteMobilitySteady, no grid) at the same points, which isolates the offset
   due to D from the grid's error.
3. The figures of the automaton's and the scene-D transient calibration
   (heapflow.analysis.plotting.calibration_figure, what ``heapflow plot cal.nc`` draws).

The runs are in-process (``heapflow.run``); the equivalent commands are printed.

    python experiments/calibration_cross_model.py [--heights 1,2,...,14] [--write]

``--write`` puts the printed numbers into docs/calibration.md between its marker lines.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import xarray as xr
from _docs import write_between_markers

from heapflow import calibrate, load_scene, read_profiles, run
from heapflow.analysis.plotting import calibration_figure
from heapflow.model import finite_mobility_height

HERE = Path(__file__).resolve().parent
DOC = HERE.parent / "docs" / "calibration.md"
FIG_AUTOMATON = HERE / "calibration_cross_automaton.png"
FIG_TRANSIENT = HERE / "calibration_cross_transient.png"
BEGIN = "<!-- cross-model: begin (written by experiments/calibration_cross_model.py --write) -->"
END = "<!-- cross-model: end -->"

SCENE = "lead-beads"
FREE3 = ["material.restitution", "material.gamma", "material.trap_energy"]
FREE4 = [*FREE3, "material.jump_length"]
NAMES = {"restitution": "r", "gamma": "Gamma", "trap_energy": "u", "jump_length": "delta"}
#: the automaton's run: 400 000 grains (4000 a column on the 100 columns), a snapshot every 4000
AUTOMATON = {"engine": "automaton", "automaton.grains": 400_000, "automaton.snapshot_every": 4000}
NX = 200
MOBILITIES = (1e-4, 1e-2, 1.0)  # m2/s: the scene's D = 0.01, 100 times less, 100 times more
#: at D = 1 the runs' dh/dt stays non-uniform by 1e-5 of W/width at the source's cells (and at Z0 = 6, 9, 10,
#: 11, 13 cm the default tolerance 1e-6 is never met and the runs go on to t_end = 20000 s, minutes each):
#: there the steady state is declared at 1e-4 (the shape's change over an interval is then ~1e-4 W/width
#: times the interval, 1e-8 m), and t_end = 4000 s (the translating state is reached by 1300-1600 s)
LARGE_D_KEYS = {"numerics.steady_tol": 1e-4, "numerics.t_end": 4000.0}
#: and at D = 1 the runs at Z0 >= 7 cm are stiff (6-23 million right-hand sides, 22-80 s each on 2 loaded
#: cores; 9 cm and above never meet even 1e-4 by t_end): they are not run, the grid-free profile is
LARGE_D_MAX_HEIGHT = 6  # cm
#: the automaton's far-field slope: least squares over this window of distance from the source
SLOPE_WINDOW = (0.03, 0.09)  # m


def truth() -> dict[str, float]:
    m = load_scene(SCENE).material
    return {"restitution": m.restitution, "gamma": m.gamma, "trap_energy": m.trap_energy, "jump_length": m.jump_length}


def theta_c(p: dict[str, float]) -> float:
    """The continuum's angle of repose (1-r)u/(r delta)."""
    return (1 - p["restitution"]) * p["trap_energy"] / (p["restitution"] * p["jump_length"])


def profile(ds: xr.Dataset, z0: float, sigma: np.ndarray | None) -> xr.Dataset:
    """A run's steady shape as read_profiles returns it (it does not read a ``heapflow run`` file: the
    report's note), with its drop height; the source at the cell's centre, so both halves fold onto one
    distance."""
    width = load_scene(SCENE).cell.width
    x = ds["x"].values
    data = {"height": ("x", ds["steady_shape"].values, {"units": "m"})}
    if sigma is not None:
        data["sigma"] = ("x", sigma, {"units": "m"})
    out = xr.Dataset(data, coords={"x": ("x", x, {"units": "m"})})
    out.attrs["source.drop_height"] = z0
    return read_profiles(out, source_position=width / 2)[0]


def co_moving_scatter(ds: xr.Dataset, every: int, grains: int) -> tuple[np.ndarray, float, int]:
    """The automaton's steady window (the engine's: the last max(2, (grains/every + 2) // 2) snapshots):
    the sigma of the time average (the snapshots' scatter about their mean shape over sqrt(n), at least
    the rounding error of a lattice of height step a, a/sqrt(12), over sqrt(n): columns whose co-moving
    height never changes have no scatter), the largest difference between their mean and the file's
    steady_shape (a check), and n."""
    n = max(2, (grains // every + 2) // 2)
    h = ds["height"].values[-n:]
    shape = h - h.mean(axis=1, keepdims=True)
    mean = shape.mean(axis=0)
    check = float(np.abs(mean - (ds["steady_shape"].values - ds["steady_shape"].values.mean())).max())
    step = load_scene(SCENE).automaton.height_step * load_scene(SCENE).material.jump_length
    return np.maximum(shape.std(axis=0, ddof=1), step / np.sqrt(12)) / np.sqrt(n), check, n


def far_slope(profiles: list[xr.Dataset]) -> float:
    """The automaton's far-field slope: one slope shared by all profiles (each its own intercept),
    least squares over SLOPE_WINDOW of the distance."""
    rows, cols, ys = [], [], []
    for k, p in enumerate(profiles):
        d = p["distance"].values
        m = (d >= SLOPE_WINDOW[0]) & (d <= SLOPE_WINDOW[1])
        rows.append(np.column_stack([-d[m], np.eye(len(profiles))[k][None, :].repeat(m.sum(), 0)]))
        ys.append(p["height"].values[m])
        cols.append(m.sum())
    coef = np.linalg.lstsq(np.vstack(rows), np.concatenate(ys), rcond=None)[0]
    return float(coef[0])


def table(cal: xr.Dataset, reference: dict[str, float], free: list[str], label: str) -> list[str]:
    lines = [
        f"    {'key':<10}{label:>12}{'estimate':>12}{'stderr':>11}{'(est - ' + label + ')/stderr':>24}{'relative':>12}"
    ]
    for key in [k.split(".")[1] for k in free] + ["theta_c"]:
        est, err, ref = float(cal[key]), float(cal[f"{key}_stderr"]), reference[key]
        lines.append(
            f"    {NAMES.get(key, key):<10}{ref:>12.5g}{est:>12.5g}{err:>11.2g}{(est - ref) / err:>+24.1f}"
            f"{f'{(est - ref) / ref * 100:+.2g} %':>12}"
        )
    return lines


def summary(cal: xr.Dataset) -> list[str]:
    out = [f"    misfit chi2/dof = {float(cal['misfit']):.4g} ({int(cal['dof'])} dof)"]
    out += ["    " + line.strip() for line in str(cal.attrs["report"]).splitlines() if line.strip()]
    return out


def part_automaton(heights: list[int], say) -> tuple[float, float]:
    t0 = truth()
    say("(a) the automaton (lead-beads, 100 columns of delta = 2 mm, height step 1: a grain adds delta)")
    say(
        "    heapflow run lead-beads --set engine=automaton --set automaton.grains=400000 "
        "--set automaton.snapshot_every=4000 --set source.drop_height=Z0 -o a.nc   # one for each Z0"
    )
    say("    (profiles: each run's steady_shape as a Dataset, sigma below; read_profiles does not read a run file)")
    start = time.perf_counter()
    profiles, checks, window = [], [], 0
    for z in heights:
        ds = run(load_scene(SCENE, {**AUTOMATON, "source.drop_height": z / 100}))
        sigma, check, window = co_moving_scatter(
            ds, AUTOMATON["automaton.snapshot_every"], AUTOMATON["automaton.grains"]
        )
        checks.append(check)
        profiles.append(profile(ds, z / 100, sigma))
    t_run = time.perf_counter() - start
    sig = np.concatenate([p["height_sigma"].values for p in profiles])
    say(
        f"    {len(heights)} runs in {t_run:.1f} s; steady window {window} snapshots; sigma of the mean shape "
        f"{sig.min() * 1e3:.2g}-{sig.max() * 1e3:.2g} mm (median {np.median(sig) * 1e3:.2g} mm); "
        f"mean of the window's co-moving snapshots against steady_shape: {max(checks):.1g} m"
    )
    slope = far_slope(profiles)
    say(
        f"    the automaton's far-field slope ({SLOPE_WINDOW[0] * 100:g}-{SLOPE_WINDOW[1] * 100:g} cm from the source, "
        f"one slope for all {len(heights)} profiles): {slope:.4f}; continuum theta_c of its inputs "
        f"(1-r)u/(r delta) = {theta_c(t0):.4f}"
    )
    reference = {**t0, "theta_c": slope}
    cals = {}
    for free in (FREE3, FREE4):
        start = time.perf_counter()
        cal = calibrate(profiles, SCENE, free)
        wall = time.perf_counter() - start
        cals[len(free)] = cal
        say("")
        say(
            f"    heapflow.calibrate(profiles, 'lead-beads', '{','.join(free)}')   "
            f"({wall:.2f} s, {int(cal['model_evaluations'])} model evaluations, converged {cal.attrs['converged']})"
        )
        say("    against the automaton's inputs (theta_c: against its measured slope):")
        for line in table(cal, reference, free, "input"):
            say(line)
        for line in summary(cal):
            say(line)
    start = time.perf_counter()
    fig = calibration_figure(cals[3])
    fig.savefig(FIG_AUTOMATON, dpi=110)
    say(
        f"    figure (r, Gamma, u free): {FIG_AUTOMATON.relative_to(HERE.parent)} ({time.perf_counter() - start:.1f} s)"
    )
    return t_run, slope


def part_transient(heights: list[int], say) -> float:
    t0 = truth()
    scene = load_scene(SCENE)
    width, flux = scene.cell.width, scene.source.flux
    say("")
    say(f"(b) the transient model (PDE engine, nx = {NX}), steady shapes; truth: the scene's r, Gamma, u")
    say("    heapflow run lead-beads --set source.drop_height=Z0 [--set dynamics.mobility=D] -o p.nc   # each Z0, D")
    say(
        "    then heapflow.calibrate(profiles, 'lead-beads', 'material.restitution,material.gamma,"
        "material.trap_energy')"
    )
    say("    (profiles: each run's steady_shape as a Dataset; read_profiles does not read a heapflow run file)")
    reference = {**t0, "theta_c": theta_c(t0)}
    total = 0.0
    grids: dict[int, xr.Dataset] = {}
    for mobility in MOBILITIES:
        start = time.perf_counter()
        profiles, exact, dev, grid, unsteady = [], [], [], [], []
        for z in heights:
            keys = {"numerics.nx": NX, "dynamics.mobility": mobility, "source.drop_height": z / 100}
            if mobility >= 1.0:
                keys.update(LARGE_D_KEYS)
            ds = None if mobility >= 1.0 and z > LARGE_D_MAX_HEIGHT else run(load_scene(SCENE, keys))
            if ds is None:
                unsteady.append(f"{z} cm (not run)")
            elif str(ds.attrs["stop_reason"]).startswith("steady"):
                p = profile(ds, z / 100, None)
                grids[z] = p
                profiles.append(p)
                dev.append(float(ds["deviation_from_analytic"]))
                grid.append(float(ds["deviation_from_finite_mobility"]))
            else:  # no steady shape in the file: left out of the runs' calibration
                unsteady.append(f"{z} cm ({ds.attrs['stop_reason']}, t = {float(ds['t'][-1]):g} s)")
            p = grids[z]  # the same grid at every D: the first steady run's points
            fm = finite_mobility_height(load_scene(SCENE, keys), p["distance"].values)
            exact.append(p.copy(data={"height": fm - fm.mean()}))
        t_run = time.perf_counter() - start
        total += t_run
        say("")
        say(
            f"  D = {mobility:g} m2/s: flux term W L/(4 D) = {flux * width / 2 / (4 * mobility) * 1e3:.3g} mm; "
            f"{len(profiles)} runs in {t_run:.1f} s; the runs' deviation_from_analytic {min(dev):.2g}-{max(dev):.2g}, "
            f"deviation_from_finite_mobility (the grid's) {min(grid):.2g}-{max(grid):.2g} of the relief"
        )
        if mobility >= 1.0:
            say("    (at this D: " + ", ".join(f"{k} = {v:g}" for k, v in LARGE_D_KEYS.items()) + "; the default")
            say("     steady_tol 1e-6 is not met at 5 of the 14 drop heights, which then run to t_end = 20000 s;")
            say(f"     runs above Z0 = {LARGE_D_MAX_HEIGHT} cm are stiff, 22-80 s each, and not run)")
        if unsteady:
            say(f"    left out of the runs' calibration: Z0 = {'; '.join(unsteady)}")
        for label, data in (
            ("the runs' steady shapes", profiles),
            ("the finite-mobility steady profile (no grid)", exact),
        ):
            start = time.perf_counter()
            cal = calibrate(data, SCENE, FREE3)
            wall = time.perf_counter() - start
            say(f"    calibrated to {label} ({wall:.2f} s, unweighted):")
            for line in table(cal, reference, FREE3, "truth"):
                say(line)
            rms = float(np.sqrt(np.mean(cal["residual"].values ** 2)))
            say(f"    misfit: rms residual {rms * 1e6:.3g} um, s^2 = chi2/dof = {float(cal['misfit']):.3g} m^2")
            for line in str(cal.attrs["report"]).splitlines():
                if line.strip():
                    say("    " + line.strip())
            if mobility == 1e-2 and label.startswith("the runs"):
                fig = calibration_figure(cal)
                fig.savefig(FIG_TRANSIENT, dpi=110)
                say(f"    figure: {FIG_TRANSIENT.relative_to(HERE.parent)}")
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--heights", default=",".join(str(z) for z in range(1, 15)), help="drop heights, cm")
    parser.add_argument("--write", action="store_true", help="write the results into docs/calibration.md")
    args = parser.parse_args()
    heights = [int(z) for z in args.heights.split(",")]
    lines: list[str] = []

    def say(line: str) -> None:
        print(line, flush=True)
        lines.append(line)

    start = time.perf_counter()
    say(
        f"drop heights Z0 = {', '.join(str(z) for z in heights)} cm; "
        "lead-beads (r = 0.5, Gamma = 0.1, u = 1.08 mm, delta = 2 mm)"
    )
    t_auto, _ = part_automaton(heights, say)
    t_pde = part_transient(heights, say)
    say("")
    say(
        f"wall time (2 shared cores): automaton runs {t_auto:.1f} s, transient runs {t_pde:.1f} s, "
        f"the whole script {time.perf_counter() - start:.0f} s"
    )
    if args.write:
        write_between_markers(DOC, BEGIN, END, "```text\n" + "\n".join(lines) + "\n```")
        print(f"wrote the results into {DOC}")


if __name__ == "__main__":
    main()
