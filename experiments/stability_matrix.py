"""Stability matrix: the transient model on stiff and extreme cases, each a finished run or a clear refusal.

Every case is the lead-beads scene with a few keys changed, run in this process
with the default solver.  A row records how it ended: ``steady`` (reached the
translating state), ``finished`` (reached t_end), ``stopped`` (a tracker stopped
it, with the reason), ``refused`` (a one-line SceneError before any work) or
``failed`` (RunError with its message; the snapshots so far are kept), with the
wall time, mass balance, speed error and deviation from the analytic profile.
Nothing may hang, return NaN silently or leave a corrupt file: each case also
writes its netCDF and reopens it.

    python experiments/stability_matrix.py            # the whole matrix, a few minutes
    python experiments/stability_matrix.py --fast     # the subset tests/test_stability.py runs
    python experiments/stability_matrix.py --solver persistent-bdf   # the same cases with another solver
    python experiments/stability_matrix.py --nx 200   # the cases at nx 40 at the default nx instead

An outcome may also be the state the steady tracker named when it stopped a run that cannot become
steady by t_end: ``periodic``, ``intermittent``, ``relaxing`` or ``at a floor`` (docs/stability.md,
"The non-steady regimes").
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from heapflow import RunError, SceneError, load_scene, open_output, run

sys.path.insert(0, str(Path(__file__).parent))
from _docs import measured_at, write_between_markers

DOC = Path(__file__).resolve().parent.parent / "docs" / "stability.md"

#: (name, overrides, in the fast subset)
CASES: list[tuple[str, dict, bool]] = [
    ("reference (lead-beads, nx 40)", {"numerics.nx": 40}, True),
    ("mobility x 1e3", {"dynamics.mobility": 10.0, "numerics.nx": 40}, False),
    ("mobility x 1e6", {"dynamics.mobility": 1.0e4, "numerics.nx": 40}, False),
    ("grain speed x 1e3", {"dynamics.grain_speed": 500.0, "numerics.nx": 40}, True),
    ("restitution 0.01", {"material.restitution": 0.01, "numerics.nx": 40}, True),
    ("restitution 0.99", {"material.restitution": 0.99, "numerics.nx": 40}, False),
    ("complex eigenvalues (Gamma = 1)", {"material.gamma": 1.0, "numerics.nx": 40}, False),
    ("complex eigenvalues, short wavelength (Gamma = 10)", {"material.gamma": 10.0, "numerics.nx": 40}, False),
    ("Gamma tiny (1e-6)", {"material.gamma": 1e-6, "numerics.nx": 40}, False),
    ("Z0 = 0", {"source.drop_height": 0.0, "numerics.nx": 40}, True),
    ("Z0 = 10 m, far above the cell", {"source.drop_height": 10.0, "numerics.nx": 40}, True),
    ("Z0 = 1e200 m (the rates overflow)", {"source.drop_height": 1e200, "numerics.nx": 40}, False),
    ("u near 0 (1e-9 m)", {"material.trap_energy": 1e-9, "numerics.nx": 40}, False),
    ("nx = 8", {"numerics.nx": 8}, True),
    ("nx = 10^4, to t = 1 s", {"numerics.nx": 10_000, "numerics.t_end": 1.0, "output.interval": 0.25}, False),
    ("very long t_end (1e9 s, snapshots every 10 s: refused)", {"numerics.t_end": 1e9, "numerics.nx": 40}, True),
    (
        "very long t_end (1e9 s, snapshots every 1000 s)",
        {"numerics.t_end": 1e9, "numerics.nx": 40, "output.interval": 1e3},
        True,
    ),
    ("negative restitution (refused)", {"material.restitution": -0.5}, True),
    ("nx = 1e9 (refused)", {"numerics.nx": 1_000_000_000}, True),
    ("explicit step above its limit (refused)", {"numerics.solver": "euler", "numerics.dt": 1.0}, True),
]


#: The states the steady tracker names when it stops a run that cannot become steady by t_end
#: (heapflow.engines.pde.trackers.classify_regime); each is an outcome of its own.
REGIMES = ("periodic", "intermittent", "relaxing", "at a floor")


def run_case(overrides: dict, directory: Path) -> dict:
    """Run one case; a dict with its outcome, message and measured errors (NaN where none)."""
    row = {"outcome": "", "message": "", "wall": np.nan, "t": np.nan, "mass": np.nan, "speed": np.nan, "shape": np.nan}
    started = time.perf_counter()
    try:
        scene = load_scene("lead-beads", overrides)
    except SceneError as exc:
        row.update(outcome="refused", message=str(exc), wall=time.perf_counter() - started)
        return row
    path = directory / "case.nc"
    try:
        ds = run(scene, path, progress=False, overwrite=True)
    except SceneError as exc:
        row.update(outcome="refused", message=str(exc))
    except RunError as exc:
        row.update(outcome="failed", message=str(exc))
        partial = Path(str(path) + ".part")
        if partial.exists():
            with open_output(partial) as kept:
                row["t"] = float(kept["t"].values[-1]) if kept.sizes.get("t", 0) else np.nan
    else:
        reason = str(ds.attrs.get("stop_reason", ""))
        steady = np.isfinite(float(ds["steady_time"])) if "steady_time" in ds else False
        if steady:
            outcome = "steady"
        elif reason.startswith("Reached final time"):
            outcome = "finished"
        elif reason.split(":")[0] in REGIMES:  # the steady tracker named the state it reached
            outcome = reason.split(":")[0]
        else:
            outcome = "stopped"
        row.update(
            outcome=outcome,
            message=reason,
            t=float(ds["t"].values[-1]),
            mass=float(ds["mass_balance_error"]) if "mass_balance_error" in ds else np.nan,
            speed=float(ds["translation_speed"]) / (scene.source.flux / scene.cell.width) - 1 if steady else np.nan,
            shape=float(ds["deviation_from_analytic"]) if steady else np.nan,
        )
        with open_output(path) as reread:  # the file is complete and readable
            assert reread.sizes["t"] == ds.sizes["t"]
        values = ds["height"].values
        if not np.all(np.isfinite(values)):
            row.update(outcome="failed", message="NaN in the output (must never happen)")
    row["wall"] = time.perf_counter() - started
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fast", action="store_true", help="only the subset the test runs")
    parser.add_argument("--only", default="", help="only the cases whose name contains this text")
    parser.add_argument("--solver", default="", help="numerics.solver for every case that does not set one")
    parser.add_argument("--nx", type=int, default=0, help="numerics.nx for every case that sets 40 (e.g. 200)")
    parser.add_argument(
        "--write", action="store_true", help="write the table into docs/stability.md (the whole matrix, with --nx)"
    )
    args = parser.parse_args()
    extra = {"numerics.solver": args.solver} if args.solver else {}
    run_case({"numerics.nx": 20, "numerics.t_end": 1.0, **extra}, Path(tempfile.mkdtemp()))  # compile first
    command = " ".join(["python experiments/stability_matrix.py", *sys.argv[1:]])
    lines = [
        f"Measured with `{command}` at {measured_at()} "
        "(wall times from one run on a 2-core machine shared with other jobs: indicative).",
        "",
        "| case | outcome | t reached (s) | wall (s) | mass balance | speed / (W/width) - 1 | steady shape vs analytic "
        "| what it said |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    print("\n".join(lines), flush=True)
    for name, overrides, fast in CASES:
        if (args.fast and not fast) or args.only not in name:
            continue
        if args.nx and overrides.get("numerics.nx") == 40:
            overrides = {**overrides, "numerics.nx": args.nx}
            name = name.replace("nx 40", f"nx {args.nx}")
        with tempfile.TemporaryDirectory() as tmp:
            r = run_case({**extra, **overrides}, Path(tmp))
        message = r["message"].replace("|", "/")
        line = (
            f"| {name} | {r['outcome']} | {r['t']:.4g} | {r['wall']:.2f} | {r['mass']:.1e} | {r['speed']:.1e} | "
            f"{r['shape']:.2e} | `{message}` |"
        )
        lines.append(line)
        print(line, flush=True)
    if args.write:
        if args.fast or args.only:
            raise SystemExit("--write: the whole matrix only (no --fast, no --only)")
        tag = f"stability-matrix:nx{args.nx or 40}{':' + args.solver if args.solver else ''}"
        write_between_markers(DOC, f"<!-- {tag} begin -->", f"<!-- {tag} end -->", "\n".join(lines))


if __name__ == "__main__":
    main()
