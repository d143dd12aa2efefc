"""Benchmark: the default run beside py-pde's stock solver and the solver issue's hand-written baseline.

In one process, warm (one short run of each first, so numba compilation is not
counted), interleaved, ``--repeat`` times each, median wall times:

* ``default``: ``heapflow.run`` of the scene as it is (heapflow's ``auto`` solver, the
  compiled ``bdf2``);
* ``persistent-bdf``: the same with scipy's BDF kept across interrupts (the same
  compiled Jacobian, stepped from Python; the default before ``bdf2``);
* ``scipy``: the same scene with ``numerics.solver = "scipy"``, py-pde's stock
  ScipySolver (BDF, dense finite-difference Jacobian, restarted at every interrupt);
* ``scipy-sparse``: the same with the Jacobian's sparsity pattern;
* ``mol-baseline``: the solver issue's hand-written method of lines at
  ``--baseline-nx`` cells (experiments/mol_baseline.py: numpy, first-order upwind,
  ``solve_ivp`` BDF with a sparsity pattern) to t = 2000 s, as the issue measured it.

Prints wall times, right-hand-side evaluations, each steady shape's deviation
from the analytic profile, each case's stop reason, and the ratios to the default.  A case
that fails, or stops without reaching the steady state (t_end, the step budget, a
machine under load), is reported with its stop reason (deviation NaN) and the others go on.

    python experiments/bench_run.py [--scene lead-beads] [--repeat 3] [--baseline-nx 200] [--set KEY=VALUE ...]
        [--write]

``--write`` (without ``--against``) puts that table and its ratios into docs/performance.md between the
bench_run markers.

``--against REV``: the default run (``heapflow.run`` of the scene, solver as the scene has it) of the
working tree beside the same run at git revision REV (issue 13: "within 1.3 x of today's bdf2, at the
same error"; today's is 826af8b).  REV's ``heapflow/`` is unpacked by ``git archive`` into a temporary
directory; each side runs in its own process (this script with ``--worker``, ``PYTHONPATH`` its tree,
``HEAPFLOW_CACHE_DIR`` a temporary directory of its own, so the numba caches do not mix), which runs
the scene once to warm up (numba compilation, reported apart) and then times ``--repeat`` runs.  The
sides' processes alternate, ``--rounds`` times each (working tree, REV, working tree, REV, ...), so
that the machine's load falls on both alike.  Prints each side's median and every wall, the ratio
working tree / REV, bdf2's counters and both steady shapes' deviations from the analytic profile,
and whether those agree to 1e-6 relative (the "same error": within a steady shape's time error).
Only the scene's name and the ``--set`` overrides given are passed to either side (REV may not know
newer keys); a side that cannot run the scene is one line and exit status 2.  ``--write`` puts the table into
docs/performance.md between the bench_run against markers.

    python experiments/bench_run.py --against 826af8b [--scene lead-beads] [--repeat 5] [--rounds 2]
        [--set KEY=VALUE ...] [--write]
"""

from __future__ import annotations

import argparse
import datetime
import io
import json
import math
import os
import shlex
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from _bdf2_watch import watch_bdf2
from _docs import write_between_markers

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "performance.md"
BEGIN = "<!-- bench_run: begin (written by experiments/bench_run.py --write) -->"
END = "<!-- bench_run: end -->"
AGAINST_BEGIN = "<!-- bench_run against: begin (written by experiments/bench_run.py --against REV --write) -->"
AGAINST_END = "<!-- bench_run against: end -->"
#: The worker's one line of results on its stdout starts with this (warnings may print other lines).
WORKER_PREFIX = "bench_run worker result: "
#: The "same error": the two steady shapes' deviations from the analytic profile agree to this, relative.
#: A steady shape carries the time error of the steps that led to it, up to ~1e-9 of the relief at
#: rtol 1e-6 (experiments/work_precision.py: 1.2e-9 for 826af8b's bdf2, 3.5e-12 for the volume norm's),
#: and the default scene's deviation is 1.9e-3 of the relief: 1e-6 of it is 1.9e-9 of the relief.
SAME_ERROR_RTOL = 1e-6


def parser() -> argparse.ArgumentParser:
    """The command line of every mode (the default benchmark, ``--against`` and the hidden ``--worker``)."""
    out = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    out.add_argument("--scene", default="lead-beads")
    out.add_argument("--repeat", type=int, default=None, help="timed runs (a side's process, with --against)")
    out.add_argument("--baseline-nx", type=int, default=200)
    out.add_argument("--set", dest="overrides", action="append", default=[])
    out.add_argument("--against", metavar="REV", help="the default run beside the same at git revision REV")
    out.add_argument("--rounds", type=int, default=2, help="processes a side, alternating (with --against)")
    out.add_argument("--write", action="store_true", help="the table into docs/performance.md")
    out.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    return out


def main() -> None:
    args = parser().parse_args()
    if args.worker:
        result = worker(args.scene, args.overrides, args.repeat if args.repeat is not None else 5)
        print(WORKER_PREFIX + json.dumps(result), flush=True)
    elif args.against is not None:
        try:
            sys.exit(against(args))
        except KeyboardInterrupt:  # the temporary trees are gone already (their with-blocks closed)
            print("bench_run: interrupted", file=sys.stderr)
            sys.exit(130)
    else:
        bench(args)


def bench(args: argparse.Namespace) -> None:
    """The default mode: every solver of one scene in this process, interleaved (the module's docstring)."""
    from mol_baseline import baseline_run

    from heapflow import load_scene, run
    from heapflow.scene import parse_override

    repeat = args.repeat if args.repeat is not None else 3
    overrides = dict(parse_override(t) for t in args.overrides)
    scene = load_scene(args.scene, overrides)
    solvers = {
        "default": {},
        "persistent-bdf": {"numerics.solver": "persistent-bdf"},
        "scipy-sparse": {"numerics.solver": "scipy-sparse"},
        "scipy": {"numerics.solver": "scipy"},
    }

    solver_used: dict[tuple, str] = {}  # the run's solver attribute, by the case's overrides

    def heapflow_case(extra):
        def go():
            started = time.perf_counter()
            ds = run(scene.with_overrides(extra), progress=False)
            wall = time.perf_counter() - started
            reason = str(ds.attrs.get("stop_reason", ""))
            # no steady state reached (t_end, a funnel, ...): no steady shape, nothing to compare
            deviation = float(ds["deviation_from_analytic"]) if "deviation_from_analytic" in ds else math.nan
            solver_used[tuple(extra.items())] = str(ds.attrs.get("solver", ""))
            return wall, int(ds.attrs["rhs_evaluations"]), deviation, reason

        return go

    def baseline_case():
        result = baseline_run(scene, 2000.0, args.baseline_nx)
        return result["wall"], result["nfev"], result["error"], "t = 2000 s (the issue's baseline)"

    def guarded(case):
        """One sample of a case; a failure is a row with its reason, not the end of the benchmark."""
        started = time.perf_counter()
        try:
            return case()
        except Exception as exc:  # every failure is reported, whatever its type
            first = (str(exc).splitlines() or [""])[0]
            return time.perf_counter() - started, 0, math.nan, f"failed: {type(exc).__name__}: {first}"

    cases = {name: heapflow_case(extra) for name, extra in solvers.items()}
    cases[f"mol-baseline (nx {args.baseline_nx})"] = baseline_case
    for extra in solvers.values():  # warm-up: compile
        guarded(lambda extra=extra: run(scene.with_overrides({**extra, "numerics.t_end": 1.0}), progress=False))
    guarded(lambda: baseline_run(scene, 1.0, args.baseline_nx))
    samples: dict[str, list] = {name: [] for name in cases}
    for _ in range(repeat):
        for name, case in cases.items():
            samples[name].append(guarded(case))
    print(f"scene {args.scene}, nx = {scene.numerics.nx}, solver {scene.numerics.solver}; median of {repeat}")
    print(f"{'case':<24} {'wall (median)':>13} {'all walls':>26} {'rhs evals':>10} {'deviation':>10}  stop")
    medians = {}
    for name, rows in samples.items():
        walls = [r[0] for r in rows]
        medians[name] = statistics.median(walls)
        shown = " ".join(f"{w:.2f}" for w in walls)
        reasons = sorted({r[3] for r in rows})  # every distinct stop reason of its samples
        stop = " | ".join(reasons)
        print(f"{name:<24} {medians[name]:>12.2f}s {shown:>26} {rows[-1][1]:>10} {rows[-1][2]:>10.3e}  {stop}")
    not_steady = [
        name
        for name, rows in samples.items()
        if not name.startswith("mol-baseline") and any(not r[3].startswith("steady") for r in rows)
    ]
    if not_steady:
        print(f"not steady in every sample (their walls are not the time to the steady state): {', '.join(not_steady)}")
    for name in cases:
        if name != "default":
            print(f"{name} / default wall-time ratio: {medians[name] / medians['default']:.2f}")
    if args.write:
        default_solver = solver_name(solver_used.get((), scene.numerics.solver))
        table = bench_table(args, scene.numerics.nx, default_solver, repeat, samples, not_steady)
        write_between_markers(DOC, BEGIN, END, "\n".join(table))
        print(f"written into {DOC.relative_to(ROOT)}")


def bench_table(
    args: argparse.Namespace,
    nx: int,
    default_solver: str,
    repeat: int,
    samples: dict[str, list],
    not_steady: list[str],
) -> list[str]:
    """The default mode's result as markdown: the command, a row a case (median, every wall, counters,
    deviation, stop) and the ratios of every case's median to the default's."""
    shown = ["python experiments/bench_run.py"]
    shown += [] if args.scene == "lead-beads" else [f"--scene {shlex.quote(args.scene)}"]
    shown += [] if args.repeat is None else [f"--repeat {repeat}"]
    shown += [] if args.baseline_nx == 200 else [f"--baseline-nx {args.baseline_nx}"]
    shown += [f"--set {shlex.quote(t)}" for t in args.overrides]
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    labels = {
        "default": f"default solver (`{default_solver}`), nx = {nx}",
        "persistent-bdf": f"`persistent-bdf`, nx = {nx}",
        "scipy-sparse": f"`scipy-sparse`, nx = {nx}",
        "scipy": f"`scipy` (py-pde stock), nx = {nx}",
    }
    lines = [
        f"`{' '.join(shown)}`, {date}: one process, warm, interleaved, {repeat} runs a case; "
        "a shared 2-core machine, so the walls are indicative and the counters exact.",
        "",
        f"| case | wall (median of {repeat}) | all walls (s) | rhs evaluations | steady shape vs analytic | stop |",
        "| --- | ---: | ---: | ---: | ---: | --- |",
    ]
    medians = {}
    for name, rows in samples.items():
        walls = [r[0] for r in rows]
        medians[name] = statistics.median(walls)
        label = labels.get(name, f"hand-written baseline, {args.baseline_nx} cells" if name.startswith("mol") else name)
        stop = " / ".join(sorted({r[3].split(":")[0] if r[3].startswith("steady") else r[3][:60] for r in rows}))
        lines.append(
            f"| {label} | {medians[name]:.2f} s | {' '.join(f'{w:.2f}' for w in walls)} "
            f"| {f'{rows[-1][1]:,d}'.replace(',', ' ')} | {rows[-1][2]:.3e} | {stop} |"
        )
    ratios = ", ".join(f"{name} {medians[name] / medians['default']:.1f}" for name in samples if name != "default")
    lines += ["", f"Median wall / the default's: {ratios}."]
    if not_steady:
        listed = ", ".join(not_steady)
        lines.append(f"Not steady in every run (their walls are not the time to the steady state): {listed}.")
    return lines


# -- --against REV: the working tree's default run beside REV's, each side in processes of its own ----------


def _first_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {(str(exc).splitlines() or [''])[0]}"


def worker(scene_name: str, override_texts: list[str], repeat: int) -> dict[str, Any]:
    """One side's process: import heapflow (from this process's PYTHONPATH), run the scene once to warm
    up (numba compilation), then time ``repeat`` runs.  Returns the walls, deviations, stop reasons and,
    where the tree has the bdf2 engine, its counters of the last run; or ``{"error": ...}`` with one line
    when the tree cannot run the scene (an unknown key, a failing warm-up)."""
    import heapflow

    counters: dict[str, Any] = {}
    try:  # bdf2's counters of each run (its solver is made inside run)
        watch_bdf2(counters)
    except (ImportError, AttributeError):  # a tree without it: no counters
        pass
    from heapflow import load_scene, run
    from heapflow.scene import parse_override

    try:
        scene = load_scene(scene_name, dict(parse_override(t) for t in override_texts))
    except Exception as exc:  # whatever this tree refuses, in one line
        return {"error": _first_line(exc), "heapflow": heapflow.__file__}

    def one() -> dict[str, Any]:
        counters.clear()
        started = time.perf_counter()
        try:
            ds = run(scene, progress=False)
        except Exception as exc:  # a failing run is a sample with its reason
            return {"wall": time.perf_counter() - started, "stop": f"failed: {_first_line(exc)}"}
        wall = time.perf_counter() - started
        deviation = float(ds["deviation_from_analytic"]) if "deviation_from_analytic" in ds else math.nan
        return {
            "wall": wall,
            "deviation": deviation,
            "stop": str(ds.attrs.get("stop_reason", "")),
            "t": float(ds["t"][-1]) if "t" in ds.coords else math.nan,
            "solver": str(ds.attrs.get("solver", "")),
            "nx": int(ds.sizes["x"]) if "x" in ds.sizes else None,
            "counters": {k: v for k, v in counters.items() if isinstance(v, int)},
        }

    warm = one()
    if str(warm["stop"]).startswith("failed"):
        return {"error": warm["stop"], "heapflow": heapflow.__file__}
    runs = [one() for _ in range(repeat)]
    return {
        "heapflow": heapflow.__file__,
        "warmup": warm["wall"],
        "walls": [r["wall"] for r in runs],
        "deviation_from_analytic": [r.get("deviation", math.nan) for r in runs],
        "stop_reason": [r["stop"] for r in runs],
        "t_reached": [r.get("t", math.nan) for r in runs],
        "solver": runs[-1].get("solver", warm.get("solver", "")),
        "nx": warm.get("nx"),
        "bdf2": runs[-1].get("counters", {}),
    }


def parse_worker_output(stdout: str) -> dict[str, Any]:
    """The worker's result: the JSON of its last line starting with WORKER_PREFIX (other lines, e.g. a
    warning, are passed over).  Raises ValueError if there is none or it is not a JSON object."""
    lines = [line for line in stdout.splitlines() if line.startswith(WORKER_PREFIX)]
    if not lines:
        raise ValueError("the worker printed no result line")
    result = json.loads(lines[-1][len(WORKER_PREFIX) :])
    if not isinstance(result, dict):
        raise ValueError(f"the worker's result is not a JSON object: {lines[-1][:80]}")
    return result


def solver_name(attribute: str) -> str:
    """The run's ``solver`` attribute, short: ``"auto (bdf2: compiled ...)"`` -> ``"auto: bdf2"``."""
    name, _, rest = attribute.partition(" (")
    return f"{name}: {rest.split(':')[0].split(',')[0]}" if name == "auto" and rest else name


def same_error(a: float, b: float, rtol: float = SAME_ERROR_RTOL) -> bool:
    """|a - b| <= rtol max(|a|, |b|): the two deviations from the analytic profile agree (NaN: no)."""
    return math.isfinite(a) and math.isfinite(b) and abs(a - b) <= rtol * max(abs(a), abs(b))


def _git(*command: str) -> subprocess.CompletedProcess[bytes]:
    return subprocess.run(["git", "-C", str(ROOT), *command], capture_output=True, check=False)


def _unpack(commit: str, into: Path) -> None:
    """REV's heapflow/ into ``into`` (git archive: no worktree to register or remove)."""
    archive = _git("archive", "--format=tar", commit, "heapflow")
    if archive.returncode != 0:
        raise SystemExit(f"bench_run: git archive {commit} heapflow: {archive.stderr.decode().strip()}")
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(into, filter="data")


def _side(tree: Path, cache: Path, args: argparse.Namespace, repeat: int) -> dict[str, Any]:
    """One process of one side: this script's worker with PYTHONPATH ``tree``, its own numba cache."""
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", "--scene", args.scene]
    command += ["--repeat", str(repeat)]
    for text in args.overrides:
        command += ["--set", text]
    env = {**os.environ, "PYTHONPATH": str(tree), "HEAPFLOW_CACHE_DIR": str(cache)}
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    try:
        result = parse_worker_output(done.stdout)
    except ValueError as exc:
        last = (done.stderr.strip().splitlines() or [str(exc)])[-1]
        return {"error": f"its process ended with status {done.returncode}: {last}"}
    located = Path(str(result.get("heapflow", ""))).resolve()
    if tree.resolve() not in located.parents:
        return {"error": f"it imported heapflow from {located}, not from {tree}"}
    return result


def against(args: argparse.Namespace) -> int:
    """The working tree's default run beside REV's: alternating processes, medians, ratio, deviations."""
    repeat = args.repeat if args.repeat is not None else 5
    if repeat < 1 or args.rounds < 1:
        print(f"bench_run: --repeat and --rounds: at least 1 (got {repeat} and {args.rounds})", file=sys.stderr)
        return 2
    resolved = _git("rev-parse", "--verify", "--quiet", f"{args.against}^{{commit}}")
    if resolved.returncode != 0:
        print(f"bench_run: --against {args.against}: not a commit of {ROOT}", file=sys.stderr)
        return 2
    commit = resolved.stdout.decode().strip()
    head = _git("rev-parse", "--short", "HEAD").stdout.decode().strip()
    dirty = _git("diff", "--quiet", "HEAD", "--", "heapflow").returncode != 0
    names = {"new": f"working tree ({head}{' + changes' if dirty else ''})", "old": args.against}
    settings = "".join(f" --set {shlex.quote(t)}" for t in args.overrides)
    results: dict[str, list[dict[str, Any]]] = {"new": [], "old": []}
    with tempfile.TemporaryDirectory(prefix="bench_run_against_") as tmp:
        trees = {"new": ROOT, "old": Path(tmp) / "old"}
        _unpack(commit, trees["old"])
        for round_ in range(args.rounds):
            for side in ("new", "old"):
                print(f"round {round_ + 1}/{args.rounds}: {names[side]} ...", file=sys.stderr, flush=True)
                result = _side(trees[side], Path(tmp) / f"cache-{side}", args, repeat)
                if "error" in result:
                    who = "the working tree" if side == "new" else f"revision {args.against}"
                    print(
                        f"bench_run: {who} cannot run scene {args.scene!r}{settings}: {result['error']}",
                        file=sys.stderr,
                    )
                    return 2
                results[side].append(result)
    table = against_table(args, names, results, repeat)
    print("\n".join(table))
    if args.write:
        write_between_markers(DOC, AGAINST_BEGIN, AGAINST_END, "\n".join(table))
        print(f"written into {DOC.relative_to(ROOT)}")
    return 0


def against_table(
    args: argparse.Namespace, names: dict[str, str], results: dict[str, list[dict[str, Any]]], repeat: int
) -> list[str]:
    """The comparison as markdown: the command, a row a side, the ratio and the same-error check."""
    shown = ["python experiments/bench_run.py", f"--against {args.against}"]
    shown += [] if args.scene == "lead-beads" else [f"--scene {shlex.quote(args.scene)}"]
    shown += [f"--repeat {repeat}"] + ([] if args.rounds == 2 else [f"--rounds {args.rounds}"])
    shown += [f"--set {shlex.quote(t)}" for t in args.overrides]
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    rounds_text = f"{args.rounds} round{'s' * (args.rounds != 1)}, {repeat} warm run{'s' * (repeat != 1)} a process"
    lines = [
        f"`{' '.join(shown)}`, {date}: each side in processes of its own, alternating ({rounds_text}, after one "
        "warm-up run that compiles); a shared 2-core machine, so the walls are indicative and the counters exact.",
        "",
        "| side | solver | wall (median) | all walls (s) | warm-up (s) | bdf2 steps | Newton it. | Jacobians "
        "| deviation from analytic | stop |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    medians, deviations = {}, {}
    for side, rounds in results.items():
        walls = [w for r in rounds for w in r["walls"]]
        medians[side] = statistics.median(walls)
        devs = [d for r in rounds for d in r["deviation_from_analytic"]]
        deviations[side] = devs[0]
        counters = rounds[-1].get("bdf2") or {}
        # "steady: the profile translated rigidly ..." -> "steady, t = 1400 s" (a failure: its first 60 characters)
        stops = sorted(
            {
                f"{s.split(':')[0]}, t = {t:.0f} s" if s.startswith("steady") else s.split(";")[0][:60]
                for r in rounds
                for s, t in zip(r["stop_reason"], r.get("t_reached", [math.nan] * len(r["stop_reason"])), strict=True)
            }
        )
        spread = "" if len({repr(d) for d in devs}) == 1 else " (varies between runs)"
        all_walls = " ".join(f"{w:.2f}" for w in walls)
        warmups = " ".join(f"{r['warmup']:.1f}" for r in rounds)
        lines.append(
            f"| {names[side]} | {solver_name(str(rounds[-1].get('solver', '')))} | {medians[side]:.3f} s "
            f"| {all_walls} | {warmups} "
            f"| {counters.get('steps', '–')} | {counters.get('newton_iterations', '–')} "
            f"| {counters.get('jacobians', '–')} | {devs[0]:.9e}{spread} | {' / '.join(stops)} |"
        )
    ratio = medians["new"] / medians["old"]
    agree = same_error(deviations["new"], deviations["old"])
    difference = abs(deviations["new"] - deviations["old"]) / max(abs(deviations["new"]), abs(deviations["old"]))
    lines += [
        "",
        f"**working tree / {args.against}: {ratio:.2f}** (issue 13: at most 1.3); the deviations "
        + (
            f"agree to {SAME_ERROR_RTOL:g} relative (the same error; relative difference {difference:.1e})."
            if agree
            else f"do NOT agree to {SAME_ERROR_RTOL:g} relative: {deviations['new']:.9e} against "
            f"{deviations['old']:.9e} (relative difference {difference:.1e})."
        ),
    ]
    return lines


if __name__ == "__main__":
    main()
