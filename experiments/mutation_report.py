"""Mutation testing of heapflow's core with cosmic-ray (issue 19): ``tox -e mutation``.

Reads ``mutation.toml`` at the repository's top level: the common ``[cosmic-ray]`` settings and one
``[modules.NAME]`` per module (its path and the test files that exercise it).  For each module it
writes a cosmic-ray config whose test command is ``python -m pytest <tests> -x -q -p no:cacheprovider``,
runs ``cosmic-ray init``, drops the excluded operators (``cr-filter-operators``), optionally keeps a
seeded random sample of the rest (``--sample N``), runs ``cosmic-ray exec`` and writes a summary
(counts, score, time, each survivor's line and diff) to ``--out`` as JSON and Markdown.

Cosmic-ray edits the source file of each mutant, so this never runs in the working tree: the
repository is cloned (HEAD) into a temporary folder, ``mutation.toml`` copied in, and every session
runs there with its own ``HEAPFLOW_CACHE_DIR`` (the kernels recompile for each mutant of
heapflow/model or heapflow/numerics anyway: the cache key is a fingerprint of those modules).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def cosmic_ray_exe(name: str) -> str:
    here = Path(sys.executable).parent / name
    if here.exists():
        return str(here)
    found = shutil.which(name)
    if found is None:
        raise SystemExit(f"{name} not found: pip install cosmic-ray (or run `tox -e mutation`)")
    return found


def toml_value(v: object) -> str:
    return json.dumps(v) if not isinstance(v, bool) else str(v).lower()


def write_config(path: Path, common: dict, module_path: str, tests: list[str], python: str) -> None:
    test_command = f"{python} -m pytest {' '.join(tests)} -x -q -p no:cacheprovider"
    lines = ["[cosmic-ray]", f"module-path = {toml_value(module_path)}", f"test-command = {toml_value(test_command)}"]
    lines += [
        f"timeout = {common.get('timeout', 240.0)}",
        f"excluded-modules = {toml_value(common.get('excluded-modules', []))}",
    ]
    lines += [
        "",
        "[cosmic-ray.distributor]",
        f"name = {toml_value(common.get('distributor', {}).get('name', 'local'))}",
    ]
    excl = common.get("filters", {}).get("operators-filter", {}).get("exclude-operators", [])
    lines += ["", "[cosmic-ray.filters.operators-filter]", f"exclude-operators = {toml_value(excl)}", ""]
    path.write_text("\n".join(lines))


def sample(session: Path, n: int, seed: int) -> int:
    """Mark all but a seeded random ``n`` of the pending mutants skipped; return how many remain."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    with use_db(str(session), WorkDB.Mode.open) as db:
        pending = sorted(
            db.pending_work_items,
            key=lambda w: (w.mutations[0].start_pos, w.mutations[0].operator_name, w.mutations[0].occurrence),
        )
        if n >= len(pending):
            return len(pending)
        keep = {w.job_id for w in random.Random(seed).sample(pending, n)}
        drop = [w.job_id for w in pending if w.job_id not in keep]
        db.set_multiple_results(drop, WorkResult(worker_outcome=WorkerOutcome.SKIPPED, output="not sampled"))
        return n


def summarise(session: Path, module_path: str, seconds: float) -> dict:
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome

    out = {
        "module": module_path,
        "seconds": round(seconds, 1),
        "killed": 0,
        "survived": 0,
        "timeout": 0,
        "incompetent": 0,
        "skipped": 0,
        "pending": 0,
        "survivors": [],
    }
    with use_db(str(session), WorkDB.Mode.open) as db:
        results = dict(db.results)
        for item in db.work_items:
            m = item.mutations[0]
            r = results.get(item.job_id)
            if r is None:
                out["pending"] += 1
            elif r.worker_outcome == WorkerOutcome.SKIPPED:
                out["skipped"] += 1
            elif r.test_outcome == TestOutcome.SURVIVED:
                out["survived"] += 1
                out["survivors"].append({"line": m.start_pos[0], "operator": m.operator_name, "diff": r.diff})
            elif r.test_outcome == TestOutcome.INCOMPETENT:
                out["incompetent"] += 1
            elif (r.output or "").strip().lower() == "timeout":  # not a failure whose output says "timeout"
                out["timeout"] += 1
            else:
                out["killed"] += 1
    run = out["killed"] + out["survived"] + out["timeout"]
    out["run"] = run
    out["score"] = round(100.0 * (out["killed"] + out["timeout"]) / run, 1) if run else None
    out["seconds_per_mutant"] = round(seconds / run, 1) if run else None
    out["survivors"].sort(key=lambda s: s["line"])
    return out


def markdown(summary: dict) -> str:
    s = summary
    rows = [
        f"## {s['module']}",
        "",
        f"mutants run {s['run']}, killed {s['killed']}, survived {s['survived']}, timed out {s['timeout']}, "
        f"incompetent {s['incompetent']}, not run (filtered or not sampled) {s['skipped']}, pending {s['pending']}; "
        f"score {s['score']} %; {s['seconds']} s ({s['seconds_per_mutant']} s a mutant)",
        "",
    ]
    for v in s["survivors"]:
        diff = "\n".join(ln for ln in (v["diff"] or "").splitlines() if ln[:1] in "+-" and ln[:3] not in ("+++", "---"))
        rows += [
            f"- {s['module']}:{v['line']} {v['operator']}",
            "  ```diff",
            *("  " + ln for ln in diff.splitlines()),
            "  ```",
        ]
    return "\n".join(rows) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--module", action="append", help="a [modules.NAME] of mutation.toml (default: all)")
    ap.add_argument("--sample", type=int, default=0, help="run a seeded random sample of N mutants a module (0: all)")
    ap.add_argument("--seed", type=int, default=19)
    ap.add_argument("--python", default=sys.executable, help="the interpreter that runs the tests (default: this one)")
    ap.add_argument("--workdir", type=Path, default=None, help="where to clone (default: a new temporary folder)")
    ap.add_argument(
        "--out", type=Path, default=None, help="folder for the JSON and Markdown summaries (default: WORKDIR/results)"
    )
    args = ap.parse_args()

    config = tomllib.loads((REPO / "mutation.toml").read_text())
    names = args.module or list(config["modules"])
    work = args.workdir or Path(tempfile.mkdtemp(prefix="heapflow-mutation-"))
    args.out = args.out or work / "results"
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"mutating clones under {work}; summaries in {args.out}", flush=True)
    cr, crf = cosmic_ray_exe("cosmic-ray"), cosmic_ray_exe("cr-filter-operators")

    for name in names:
        mod = config["modules"][name]
        # a clone a module: two sessions may run side by side (each mutates its own copy)
        clone = work / f"clone-{name}"
        if not clone.exists():
            subprocess.run(["git", "clone", "-q", str(REPO), str(clone)], check=True)
        if clone.resolve() == REPO:
            raise SystemExit("refusing to mutate the working tree")
        shutil.copy(REPO / "mutation.toml", clone / "mutation.toml")
        cfg, session = work / f"{name}.toml", work / f"{name}.sqlite"
        write_config(cfg, config["cosmic-ray"], mod["path"], mod["tests"], args.python)
        # the clone's heapflow, not an installed (editable) one, and a compiled-kernel cache of its own
        env = dict(os.environ, HEAPFLOW_CACHE_DIR=str(work / f"cache-{name}"), PYTHONPATH=str(clone))
        if not session.exists() or session.stat().st_size == 0:  # a new session (or an empty file)
            subprocess.run([cr, "init", str(cfg), str(session)], cwd=clone, check=True, env=env)
            subprocess.run([crf, str(session), str(cfg)], cwd=clone, check=True, env=env)
            if args.sample:
                sample(session, args.sample, args.seed)
        t0 = time.monotonic()
        subprocess.run([cr, "exec", str(cfg), str(session)], cwd=clone, check=True, env=env)
        summary = summarise(session, mod["path"], time.monotonic() - t0)
        (args.out / f"{name}.json").write_text(json.dumps(summary, indent=1))
        (args.out / f"{name}.md").write_text(markdown(summary))
        print(markdown(summary), flush=True)
        # cosmic-ray restores each file after its mutant: the clone should be clean again
        subprocess.run(["git", "-C", str(clone), "status", "--short", "--untracked-files=no"], check=False)


if __name__ == "__main__":
    main()
