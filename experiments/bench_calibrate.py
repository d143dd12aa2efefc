"""Benchmark: the whole calibration of a 14-profile set with the steady model (issue 18: under 5 s on 2 cores).

Writes 14 CSV profiles made by the closed form at lead-beads' material (r = 0.5, u = 1.08 mm,
delta = 2 mm, Gamma = 0.1) for Z0 = 1 ... 14 cm on 0 <= x <= 10 cm, with noise of 1 % of each profile's
relief and that sigma in the file, then runs what a user runs:

    heapflow calibrate z*.csv --scene lead-beads --free material.restitution,material.gamma,material.trap_energy \
        --model steady -o cal.nc

as a new process (imports included) and, in this process, ``heapflow.calibrate`` on the files read
(best of --repeat).  Prints the wall times and the number of model evaluations.

    python experiments/bench_calibrate.py [--points 101] [--repeat 5]
    python experiments/bench_calibrate.py --mcmc [10000]                # the posterior too (issue 18: under 2 min)
    python experiments/bench_calibrate.py --identifiability --write   # docs/calibration.md's table

``--mcmc N`` runs, instead, ``heapflow calibrate ... --mcmc N --seed 1`` (emcee, N samples kept after the
burn-in) as a new process, and ``heapflow.calibrate(..., mcmc=N, seed=1)`` here (best of --repeat, 1 by
default with --mcmc), and prints the wall times, the autocorrelation times and the acceptance.

``--identifiability`` prints, instead, the relative standard errors and verdicts of noise-free profiles
with sigma = 1 % of each profile's relief on 0-10 cm (the errors a noisy set is expected to have), for
several sets of free keys and windows of distance from the source.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _docs import write_between_markers

from heapflow import SteadyModel, calibrate, load_scene, read_profiles

DOC = Path(__file__).resolve().parent.parent / "docs" / "calibration.md"

FREE = "material.restitution,material.gamma,material.trap_energy"


def write_set(folder: Path, points: int, seed: int = 18) -> list[str]:
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, 0.1, points)
    paths = []
    for z0 in np.arange(1, 15) * 0.01:
        h = SteadyModel(0.5, 1.08e-3, 2.0e-3, 0.1, z0).solve(x)["height"]
        sigma = 0.01 * np.ptp(h)
        noisy = h + sigma * rng.standard_normal(x.size) + 0.15  # heights from the floor
        path = folder / f"z{round(z0 * 100):02d}.csv"
        rows = "".join(f"{a * 100:.6f},{b * 1000:.6f},{sigma * 1000:.6f}\n" for a, b in zip(x, noisy, strict=True))
        path.write_text(f"# source.drop_height = {z0:.2f}\nx [cm],h [mm],sigma [mm]\n" + rows)
        paths.append(str(path))
    return paths


BEGIN = "<!-- identifiability table: begin (written by experiments/bench_calibrate.py --identifiability --write) -->"
END = "<!-- identifiability table: end -->"
NUMBERS = {1: "one", 2: "two", 3: "three", 4: "four"}


def percent(value: float) -> str:
    """A relative error in percent: two significant digits, whole numbers from 100 %."""
    return f"{value:.2g} %" if value < 100 else f"{value:.0f} %"


def verdicts(cal) -> str:
    """The directions' verdicts in words: all determined, or how many are weakly / not determined, with the
    weakest's product and relative standard error (from the report's lines, weakest first)."""
    found = [str(v) for v in cal["direction_verdict"].values]
    weak = [line for line in cal.attrs["report"].splitlines() if line.startswith(("weakly", "not determined"))]
    if not weak:
        worst = 100 * float(np.max(cal["direction_stderr"].values))
        return f"all determined (the weakest direction to {percent(worst)})"
    parts = []
    for kind in ("not determined", "weakly determined"):
        n = found.count(kind)
        if n:
            parts.append(f"{NUMBERS.get(n, n)} {kind}")
    product, _, error = weak[0].split(": ", 1)[1].partition(", relative stderr ")
    if error.endswith(" %"):
        error = percent(float(error[:-2]))
    return f"{', '.join(parts)} ({product}, {error})"


def identifiability() -> list[str]:
    """docs/calibration.md's table: relative standard errors and verdicts of noise-free lead-beads profiles."""
    import xarray as xr

    scene = load_scene("lead-beads")
    windows = {"0-10 cm": (0.0, 41), "5-10 cm": (0.05, 21), "8-10 cm": (0.08, 9)}
    frees = [
        ["material.restitution", "material.trap_energy"],
        ["material.restitution", "material.trap_energy", "material.jump_length"],
        ["material.restitution", "material.trap_energy", "material.gamma"],
        ["material.restitution", "material.trap_energy", "material.gamma", "material.jump_length"],
    ]
    symbols = {"restitution": "r", "trap_energy": "u", "gamma": "Gamma", "jump_length": "delta"}
    rows = [
        "| points | free | stderr (in the order of free) | theta_c | verdicts |",
        "|---|---|---|---|---|",
    ]
    for label, (start, points) in windows.items():
        x = np.linspace(start, 0.1, points)
        profiles = []
        for z0 in np.arange(1, 15) * 0.01:
            model = SteadyModel(0.5, 1.08e-3, 2.0e-3, 0.1, z0)
            sigma = 0.01 * np.ptp(model.solve(np.linspace(0, 0.1, 41))["height"])
            ds = xr.Dataset(
                {
                    "height": ("x", model.solve(x)["height"], {"units": "m"}),
                    "sigma": ("x", np.full(x.size, sigma), {"units": "m"}),
                },
                coords={"x": ("x", x, {"units": "m"})},
                attrs={"source.drop_height": z0},
            )
            profiles.append(ds)
        for free in frees:
            cal = calibrate(read_profiles(profiles), scene, free)
            names = [key.split(".")[1] for key in free]
            errors = ", ".join(percent(100 * float(cal[n + "_stderr"]) / float(cal[n])) for n in names)
            theta = 100 * float(cal["theta_c_stderr"]) / float(cal["theta_c"])
            rows.append(
                f"| {label} ({points}) | {', '.join(symbols[n] for n in names)} | {errors} | {percent(theta)} | "
                f"{verdicts(cal)} |"
            )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=101, help="points a profile (default 101)")
    parser.add_argument("--repeat", type=int, help="in-process runs, the best is shown (default 5; 1 with --mcmc)")
    parser.add_argument(
        "--mcmc", type=int, nargs="?", const=10_000, default=0, metavar="N", help="time the MCMC of N samples too"
    )
    parser.add_argument("--identifiability", action="store_true", help="print docs/calibration.md's table")
    parser.add_argument("--write", action="store_true", help="with --identifiability: write it into the doc")
    args = parser.parse_args()
    if args.identifiability:
        rows = identifiability()
        print("\n".join(rows))
        if args.write:
            write_between_markers(DOC, BEGIN, END, "\n".join(rows))
            print(f"wrote {DOC}")
        return
    repeat = args.repeat if args.repeat is not None else (1 if args.mcmc else 5)
    sampling = {"mcmc": args.mcmc, "seed": 1} if args.mcmc else {}
    with tempfile.TemporaryDirectory(prefix="bench-calibrate-") as tmp:
        folder = Path(tmp)
        paths = write_set(folder, args.points)
        command = [sys.executable, "-m", "heapflow", "calibrate", *paths, "--scene", "lead-beads", "--free", FREE]
        command += ["--model", "steady", "-o", str(folder / "cal.nc")]
        if args.mcmc:
            command += ["--mcmc", str(args.mcmc), "--seed", "1"]
        t0 = time.perf_counter()
        proc = subprocess.run(command, capture_output=True, text=True, check=False)
        cli_wall = time.perf_counter() - t0
        if proc.returncode != 0:
            sys.exit(f"heapflow calibrate failed ({proc.returncode}): {proc.stderr.strip()}")
        print(proc.stdout.rstrip())
        scene = load_scene("lead-beads")
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            ds = calibrate(read_profiles(paths), scene, FREE, model="steady", **sampling)
            times.append(time.perf_counter() - t0)
    print()
    print(f"14 profiles x {args.points} points, free {FREE}" + (f", MCMC of {args.mcmc} samples" if args.mcmc else ""))
    print(f"  heapflow calibrate (new process, imports and netCDF output included): {cli_wall:.2f} s wall")
    print(
        f"  heapflow.calibrate (read + fit + report{' + MCMC' if args.mcmc else ''}, best of {repeat}): "
        f"{min(times) * 1e3:.1f} ms; {int(ds['model_evaluations'])} model evaluations in the fit, "
        f"chi2/dof = {float(ds['misfit']):.3f}"
    )
    if args.mcmc:
        print(f"  MCMC: {ds.attrs['mcmc']}")
        print(
            f"  autocorrelation times {ds.attrs['mcmc_autocorr_time']}, "
            f"acceptance {float(ds['acceptance_fraction'].mean()):.3f}"
        )
    target = 120 if args.mcmc else 5
    print(f"  target: under {target} s -> {'met' if cli_wall < target else 'NOT met'}")


if __name__ == "__main__":
    main()
