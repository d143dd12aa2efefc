"""The non-steady rows of issue 13 on lead-beads: what state each run reaches, physics or numerics.

Cases: material.gamma = 1 and 10 (complex eigenvalues: the critical slope oscillates),
material.restitution = 0.99 (the energy relaxes over 100 jumps, more than the cell) and
source.drop_height = 10 m (the grains reach the walls).  For each:

* the run a user gets (nx 200, the default solver) with its stop reason (the steady tracker names the
  state: heapflow.engines.pde.trackers.classify_regime), the time reached and the wall time;
* two independent integrators (bdf2 and persistent-bdf, scipy's BDF) at nx 50 to a common time:
  the largest difference of their heights over the run, against the relief, and the time at which
  every cell rises (the crater is covered) in each;
* a resolution study (nx 50, 100, 200, and 400 where the wavelength is short) of the same;
* the closed form's numbers: the decay length xi against the cell's half-width, the wavelength
  against the cell size dx, and t_fill = A / W, the least time to its steady state
  (heapflow.engines.pde.engine.steady_fill_time).

    python experiments/regimes.py              # the runs (about 7 minutes on 2 cores), the tables, the figures
    python experiments/regimes.py --write      # also the tables into docs/stability.md, between markers
    python experiments/regimes.py --only gamma=1
    python experiments/regimes.py --cli --write  # issue 13's check from the command line (about 3 minutes)

``--cli`` runs ``heapflow run lead-beads --set KEY=VALUE`` for each case in a process of its own (the
whole process: start-up, compilation from the numba cache, run, file), with a timeout of 120 s, and
writes its table (wall time against issue 13's 60 s, the time reached and the stop reason) between
the regimes:cli markers.

Writes experiments/regimes_profiles.png, regimes_residual.png, regimes_resolution.png; the runs are kept
in --cache (default a directory under the system's temporary one), in a subdirectory named by a hash of
heapflow's source, and reused when there: a run of other code is never reused (the solver's error norm
changed on 2026-12-15 and a stale cache would have given the old numbers).  About 7 minutes on a loaded
2-core machine from an empty cache (restitution 0.99 at nx 200 alone about 2.5, persistent-bdf on gamma = 1
about 1.5).
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import xarray as xr

import heapflow
from heapflow import load_scene, run, steady_profile
from heapflow.engines.pde.engine import steady_fill_time
from heapflow.model import HeapModel, steady_model

HERE = Path(__file__).resolve().parent
DOC = HERE.parent / "docs" / "stability.md"

#: (label, overrides, common end time of the integrator and resolution studies (s), resolutions): nx 400
#: where the closed form's wavelength is short (gamma = 10: 5.7 dx at nx 200)
CASES: list[tuple[str, dict, float, tuple[int, ...]]] = [
    ("gamma = 1", {"material.gamma": 1.0}, 3500.0, (50, 100, 200)),
    ("gamma = 10", {"material.gamma": 10.0}, 8000.0, (50, 100, 200, 400)),
    ("restitution 0.99", {"material.restitution": 0.99}, 7000.0, (50, 100, 200)),
    ("Z0 = 10 m", {"source.drop_height": 10.0}, 20000.0, (50, 100, 200, 400)),
]
#: The two integrators are compared at this nx (persistent-bdf is 5 to 20 times slower than bdf2 here).
NX_PAIR = 50
#: lead-beads' W / width (m/s): no case changes the flux or the cell.
SPEED = 1e-5 / 0.2
#: A cell rising at less than this share of W/width is idle (the tracker's IDLE_SHARE).
IDLE = 1e-2


def code_tag() -> str:
    """A short hash of heapflow's source files: the cache's subdirectory, so that other code's runs are not reused."""
    digest = hashlib.sha1()
    root = Path(heapflow.__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def _slug(overrides: dict) -> str:
    return "_".join(f"{k.split('.')[-1]}-{v}" for k, v in sorted(overrides.items()))


def cached_run(overrides: dict, cache: Path) -> tuple[xr.Dataset, float]:
    """The run of lead-beads with ``overrides`` (netCDF in ``cache``, reused), and its wall time (s)."""
    path = cache / f"{_slug(overrides)}.nc"
    wall_file = path.with_suffix(".wall")
    if not path.exists():
        started = time.perf_counter()
        run(load_scene("lead-beads", overrides), path, progress=False, overwrite=True)
        wall_file.write_text(f"{time.perf_counter() - started:.3f}")
    return xr.load_dataset(path, engine="netcdf4"), float(wall_file.read_text())


def rates(ds: xr.Dataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checks' times, the translation residual max|dh/dt - mean| / (W/width) and the idle cells, per interval."""
    t, h = ds["t"].values, ds["height"].values
    rate = np.diff(h, axis=0) / np.diff(t)[:, None] / SPEED
    residual = np.max(np.abs(rate - rate.mean(axis=1, keepdims=True)), axis=1)
    return t[1:], residual, np.count_nonzero(rate < IDLE, axis=1)


def covered_time(ds: xr.Dataset) -> float:
    """The first check from which every cell rises (the crater covered and every deposit buried), NaN if never."""
    t, _, idle = rates(ds)
    busy = np.flatnonzero(idle > 0)
    if busy.size == 0:
        return float(t[0])
    return float(t[busy[-1] + 1]) if busy[-1] + 1 < t.size else float("nan")


#: Issue 13: each of the four rows must end within this wall time (s) at nx 200, from the command line.
CLI_BUDGET = 60.0
#: The command-line runs are killed after this wall time (s).
CLI_TIMEOUT = 120.0

CLI_HEAD = "| change | wall (s) | within 60 s | ends at t (s) | stop reason |\n| --- | ---: | --- | ---: | --- |"


def cli_rows(only: str) -> list[str]:
    """``heapflow run lead-beads --set KEY=VALUE`` for each case, timed as a whole process; a table row each."""
    heapflow_cli = Path(sys.executable).parent / "heapflow"
    rows = []
    for label, overrides, _, _ in CASES:
        if only and only not in label:
            continue
        ((key, value),) = overrides.items()
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "run.nc"
            command = [str(heapflow_cli), "run", "lead-beads", "--set", f"{key}={value:g}", "-o", str(out)]
            started = time.perf_counter()
            try:
                subprocess.run(command, capture_output=True, text=True, timeout=CLI_TIMEOUT, check=False)
            except subprocess.TimeoutExpired:
                wall, t_last, reason = time.perf_counter() - started, "-", f"none: killed at {CLI_TIMEOUT:g} s"
            else:
                wall = time.perf_counter() - started
                if out.exists():
                    with xr.open_dataset(out, engine="netcdf4") as ds:
                        t_last = f"{float(ds['t'].values[-1]):g}"
                        reason = str(ds.attrs["stop_reason"]).replace("|", "/")
                else:
                    t_last, reason = "-", "no output file"
        ok = "yes" if wall <= CLI_BUDGET and t_last != "-" else "no"
        rows.append(f"| {key} = {value:g} | {wall:.1f} | {ok} | {t_last} | {reason} |")
        print(rows[-1], flush=True)
    return rows


def closed_form_numbers(overrides: dict) -> dict:
    scene = load_scene("lead-beads", overrides)
    model = steady_model(scene)
    wavelength = model.wavelength
    return {
        "regime": model.regime,
        "xi": model.xi_plus,
        "half": scene.cell.width / 2,
        "wavelength": wavelength if wavelength is not None else float("nan"),
        "dx": scene.cell.width / scene.numerics.nx,
        "t_fill": steady_fill_time(scene, HeapModel.from_scene(scene)),
        "relief": float(np.ptp(steady_profile(scene)["height"].values)),
    }


def compare(a: xr.Dataset, b: xr.Dataset, relief: float) -> float:
    """The largest difference of two runs' heights at their common snapshots, over the closed form's relief."""
    common = np.intersect1d(a["t"].values, b["t"].values)
    ha, hb = a["height"].sel(t=common).values, b["height"].sel(t=common).values
    return float(np.max(np.abs(ha - hb)) / relief)


def study(cache: Path, only: str) -> tuple[list[str], list[str], dict]:
    rows_user, rows_study, keep = [], [], {}
    for label, overrides, t_common, resolutions in CASES:
        if only and only not in label:
            continue
        cf = closed_form_numbers(overrides)
        user, wall = cached_run(overrides, cache)
        reason = str(user.attrs["stop_reason"]).replace("|", "/")
        keep[label] = {"user": user, "closed": cf, "overrides": overrides}
        wave = (
            "-"
            if np.isnan(cf["wavelength"])
            else f"{cf['wavelength'] * 100:.3g} cm = {cf['wavelength'] / cf['dx']:.3g} dx"
        )
        rows_user.append(
            f"| {label} | {cf['regime']} | {cf['xi'] * 100:.3g} cm / {cf['half'] * 100:.3g} cm | "
            f"{wave} | {cf['t_fill']:.3g} | "
            f"{float(user['t'].values[-1]):g} | {wall:.1f} | {reason} |"
        )
        short = {"numerics.t_end": t_common}
        pair = {}
        for solver in ("bdf2", "persistent-bdf"):
            pair[solver] = cached_run({**overrides, **short, "numerics.nx": NX_PAIR, "numerics.solver": solver}, cache)
        ds_a, ds_b = pair["bdf2"][0], pair["persistent-bdf"][0]
        resolution = {
            nx: cached_run({**overrides, **short, "numerics.nx": nx, "numerics.solver": "bdf2"}, cache)
            for nx in resolutions
        }
        keep[label]["resolution"] = resolution
        keep[label]["pair"] = pair
        keep[label]["t_common"] = t_common
        _, ra, _ = rates(ds_a)
        _, rb, _ = rates(ds_b)
        floors = " / ".join(f"{np.median(rates(resolution[nx][0])[1][-20:]):.2g}" for nx in resolutions)
        covered = " / ".join(f"{covered_time(resolution[nx][0]):.4g}" for nx in resolutions)
        tops = " / ".join(f"{float(resolution[nx][0]['height'].values[-1].max()) * 100:.3g}" for nx in resolutions)
        rows_study.append(
            f"| {label} | {t_common:g} | {compare(ds_a, ds_b, cf['relief']):.1e} | "
            f"{covered_time(ds_a):.4g} / {covered_time(ds_b):.4g} | "
            f"{np.median(ra[-20:]):.2g} / {np.median(rb[-20:]):.2g} | {pair['bdf2'][1]:.1f} / "
            f"{pair['persistent-bdf'][1]:.1f} | {covered} | {floors} | {tops} |"
        )
        print(rows_user[-1], flush=True)
        print(rows_study[-1], flush=True)
    return rows_user, rows_study, keep


USER_HEAD = (
    "| case | closed form | xi / half-width | wavelength | t_fill = A/W (s) | t reached (s) | wall (s) "
    "| stop reason |\n"
    "| --- | --- | --- | --- | ---: | ---: | ---: | --- |"
)
STUDY_HEAD = (
    "| case | to t (s) | bdf2 vs persistent-bdf at nx 50: max dh / relief | covered at (s), bdf2 / p-bdf | "
    "residual at the end, bdf2 / p-bdf | wall (s), bdf2 / p-bdf | covered at (s), nx 50 / 100 / 200 (/ 400) | "
    "residual at the end, nx 50 / 100 / 200 (/ 400) | highest point (cm), nx 50 / 100 / 200 (/ 400) |\n"
    "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
)


def panel_title(label: str, entry: dict) -> str:
    """The panel's title: the key changed (its name in the scene file, with its unit) and how the run ended."""
    key, value = next(iter(entry["overrides"].items()))
    unit = " m" if key == "source.drop_height" else ""
    name = "source.drop_height (Z0)" if key == "source.drop_height" else key
    ds = entry["user"]
    reason = str(ds.attrs["stop_reason"])
    t_last = float(ds["t"].values[-1])
    if reason.startswith("Reached final time"):
        state = reason.split("; ")[1].split(":")[0] if "; " in reason else "finished"
        t_fill = entry["closed"]["t_fill"]
        how = f"t_end = {t_last:g} s reached, still {state} (steady not before t_fill = {t_fill:.2g} s)"
    else:
        how = f"stopped at t = {t_last:g} s: {reason.split(':')[0]}"
    return f"lead-beads, {name} = {value:g}{unit}, nx 200\n{how}"


def _legend_outside(ax, size: int = 8) -> None:  # type: ignore[no-untyped-def]
    """The legend to the right of the panel, where it hides no curve."""
    ax.legend(fontsize=size, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def figures(keep: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(keep)
    fig, axes = plt.subplots(2, 2, figsize=(14, 8.5), constrained_layout=True)
    for ax, label in zip(axes.flat, labels, strict=False):
        ds = keep[label]["user"]
        t, x, h = ds["t"].values, ds["x"].values, ds["height"].values
        for k in np.unique(np.linspace(1, t.size - 1, 9).astype(int)):
            ax.plot(x * 100, h[k] * 100, lw=1, label=f"t = {t[k]:.0f} s")
        closed = steady_profile(load_scene("lead-beads", keep[label]["overrides"]))["height"].values
        if rates(ds)[2][-1] == 0:  # every cell rises at the end: the shape to compare is at the same mean
            ax.plot(
                x * 100, (closed - closed.mean() + h[-1].mean()) * 100, "k--", lw=1.2, label="closed form,\nsame mean"
            )
        else:  # still filling: the steady heap it is on its way to, the closed form with its lowest point on the floor
            ax.plot(
                x * 100,
                (closed - closed.min()) * 100,
                "k--",
                lw=1.2,
                label="closed form on\nthe floor (the\nsteady heap)",
            )
        ax.set_title(panel_title(label, keep[label]), fontsize=10)
        ax.set(xlabel="x (cm)", ylabel="height h (cm)")
        _legend_outside(ax)
    fig.suptitle("Profiles of the run a user gets (nx 200, default solver), from the empty cell to the stop")
    fig.savefig(HERE / "regimes_profiles.png", dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(2, 2, figsize=(14, 8.5), constrained_layout=True)
    for ax, label in zip(axes.flat, labels, strict=False):
        for solver, (ds, _) in keep[label]["pair"].items():
            t, r, _ = rates(ds)
            ax.semilogy(t, r, lw=1, label=f"{solver}, nx {NX_PAIR}")
        t, r, _ = rates(keep[label]["user"])
        ax.semilogy(t, r, lw=1, label="bdf2, nx 200\n(the tracker's run)")
        ax.axhline(1e-6, color="k", ls=":", lw=1, label="numerics.steady_tol")
        ax.set_title(f"{label}: translation residual", fontsize=10)
        ax.set(xlabel="t (s)", ylabel="max|dh/dt - mean| / (W/width)")
        _legend_outside(ax)
    fig.suptitle("Translation residual per output interval (W/width = 5e-5 m/s; steady below numerics.steady_tol)")
    fig.savefig(HERE / "regimes_residual.png", dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(2, 2, figsize=(14, 8.5), constrained_layout=True)
    for ax, label in zip(axes.flat, labels, strict=False):
        for nx, (ds, _) in keep[label]["resolution"].items():
            t_last = float(ds["t"].values[-1])
            ax.plot(ds["x"].values * 100, ds["height"].values[-1] * 100, lw=1, label=f"nx {nx}, t = {t_last:g} s")
        ax.set_title(
            f"{label}: last height, bdf2 (to t = {keep[label]['t_common']:g} s or the tracker's stop)", fontsize=10
        )
        ax.set(xlabel="x (cm)", ylabel="height h (cm)")
        _legend_outside(ax)
    fig.suptitle("Resolution study: the height at the end of each run")
    fig.savefig(HERE / "regimes_resolution.png", dpi=90)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="write the tables into docs/stability.md")
    parser.add_argument("--only", default="", help="only the cases whose label contains this text")
    parser.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "heapflow-regimes"))
    parser.add_argument("--cli", action="store_true", help="only the command-line runs, timed (issue 13's 60 s)")
    args = parser.parse_args()
    from _docs import measured_at, write_between_markers

    stamp = f"Measured with `python experiments/regimes.py{' --cli' if args.cli else ''}` at {measured_at()}.\n\n"
    if args.cli:
        cli = stamp + CLI_HEAD + "\n" + "\n".join(cli_rows(args.only))
        print(cli)
        if args.write and not args.only:
            write_between_markers(DOC, "<!-- regimes:cli begin -->", "<!-- regimes:cli end -->", cli)
        return
    cache = Path(args.cache) / code_tag()
    cache.mkdir(parents=True, exist_ok=True)
    rows_user, rows_study, keep = study(cache, args.only)
    user = stamp + USER_HEAD + "\n" + "\n".join(rows_user)
    table = stamp + STUDY_HEAD + "\n" + "\n".join(rows_study)
    print(user, table, sep="\n\n")
    if not args.only:
        figures(keep)
    if args.write:
        write_between_markers(DOC, "<!-- regimes:user begin -->", "<!-- regimes:user end -->", user)
        write_between_markers(DOC, "<!-- regimes:study begin -->", "<!-- regimes:study end -->", table)


if __name__ == "__main__":
    main()
