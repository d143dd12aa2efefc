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

``--rerun-survivors`` (with the ``--workdir`` of an earlier run) brings each clone up to HEAD, keeps
the first pass's summary as ``NAME.first.json`` and runs the survivors again against the tests of
today, in a new session on today's module: each survivor is found again by its operator and the
text of its source line (edits elsewhere that move the line do not lose it), and its outcome in
the summary is the re-run's.  ``--write-doc``
writes the tables of docs/mutation.md from the JSON summaries of one or more ``--results`` folders,
with the survivors that ``[[equivalent]]`` entries of mutation.toml class as equivalent taken out of
the second score.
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

from _docs import write_between_markers

REPO = Path(__file__).resolve().parent.parent
DOC = REPO / "docs" / "mutation.md"
RESULTS = REPO / "experiments" / "mutation_results"  # the summaries the report is written from, a folder a sample
NOT_SAMPLED = "not sampled"
BEGIN, END = (
    "<!-- mutation_report: begin (written by experiments/mutation_report.py --write-doc) -->",
    ("<!-- mutation_report: end -->"),
)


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
    """Mark all but a seeded random ``n`` of the pending mutants skipped; return how many there were."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    with use_db(str(session), WorkDB.Mode.open) as db:
        pending = sorted(
            db.pending_work_items,
            key=lambda w: (w.mutations[0].start_pos, w.mutations[0].operator_name, w.mutations[0].occurrence),
        )
        if 0 < n < len(pending):
            keep = {w.job_id for w in random.Random(seed).sample(pending, n)}
            drop = [w.job_id for w in pending if w.job_id not in keep]
            db.set_multiple_results(drop, WorkResult(worker_outcome=WorkerOutcome.SKIPPED, output=NOT_SAMPLED))
        return len(pending)


def changed_lines(diff: str) -> tuple[str, str]:
    """The original and the mutated source line of a one-line mutant's diff, stripped."""
    body = [ln for ln in (diff or "").splitlines() if ln[:1] in "+-" and ln[:3] not in ("+++", "---")]
    before = " ".join(ln[1:].strip() for ln in body if ln.startswith("-"))
    after = " ".join(ln[1:].strip() for ln in body if ln.startswith("+"))
    return before, after


def summarise(
    session: Path, module_path: str, seconds: float, seed: int, sample_size: int, diffs: bool = False
) -> dict:
    """Counts and every run mutant of one session (a survivor with its diff; with ``diffs``, every one)."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome

    out: dict = {
        "module": module_path,
        "seed": seed,
        "sample": sample_size,
        "seconds": round(seconds, 1),
        "pool": 0,  # mutants after the operator filter
        "killed": 0,
        "survived": 0,
        "timeout": 0,
        "incompetent": 0,
        "pending": 0,
        "mutants": [],
    }
    with use_db(str(session), WorkDB.Mode.open) as db:
        results = dict(db.results)
        for item in db.work_items:
            m = item.mutations[0]
            r = results.get(item.job_id)
            if r is not None and r.worker_outcome == WorkerOutcome.SKIPPED:
                out["pool"] += r.output == NOT_SAMPLED
                continue
            out["pool"] += 1
            if r is None:
                out["pending"] += 1
                continue
            if r.test_outcome == TestOutcome.SURVIVED:
                outcome = "survived"
            elif r.test_outcome == TestOutcome.INCOMPETENT:
                outcome = "incompetent"
            elif (r.output or "").strip().lower() == "timeout":  # not a failure whose output says "timeout"
                outcome = "timeout"
            else:
                outcome = "killed"
            out[outcome] += 1
            entry = {"line": m.start_pos[0], "operator": m.operator_name, "occurrence": m.occurrence}
            entry["outcome"] = outcome
            if outcome == "survived" or diffs:
                entry["diff"] = r.diff
            if outcome == "killed":
                entry["killed_by"] = failing_test(r.output or "")
            out["mutants"].append(entry)
    run = out["killed"] + out["survived"] + out["timeout"]
    out["run"] = run
    out["score"] = round(100.0 * (out["killed"] + out["timeout"]) / run, 1) if run else None
    out["mutants"].sort(key=lambda v: (v["line"], v["operator"], v["occurrence"]))
    return out


def failing_test(output: str) -> str:
    """The first test pytest's summary names as failed (or errored) in a mutant's test output."""
    for line in output.splitlines():
        if line.startswith(("FAILED ", "ERROR ")):
            return line.split(" ", 1)[1].split(" - ", 1)[0].strip()
    return ""


def survivors(summary: dict) -> list[dict]:
    return [v for v in summary["mutants"] if v["outcome"] == "survived"]


def markdown(summary: dict) -> str:
    s = summary
    rows = [
        f"## {s['module']}",
        "",
        f"mutants run {s['run']} of {s['pool']}, killed {s['killed']}, survived {s['survived']}, "
        f"timed out {s['timeout']}, incompetent {s['incompetent']}, pending {s['pending']}; "
        f"score {s['score']} %; {s['seconds']} s",
        "",
    ]
    for v in survivors(s):
        before, after = changed_lines(v["diff"])
        rows.append(f"- {s['module']}:{v['line']} `{before}` -> `{after}`")
    return "\n".join(rows) + "\n"


def equivalents() -> dict[tuple[str, str, str], list[tuple[str, str]]]:
    """The survivors mutation.toml classes as equivalent: (module path, original, mutant) -> a list of
    (context, reason); an entry's optional ``context`` is text its diff must hold (for a line whose text
    stands in more than one place)."""
    config = tomllib.loads((REPO / "mutation.toml").read_text())
    paths = {name: mod["path"] for name, mod in config["modules"].items()}
    out: dict[tuple[str, str, str], list[tuple[str, str]]] = {}
    for e in config.get("equivalent", []):
        k = (paths[e["module"]], " ".join(e["original"].split()), " ".join(e["mutant"].split()))
        out.setdefault(k, []).append((e.get("context", ""), e["reason"]))
    return out


def equivalence(equivalent: dict, module: str, diff: str) -> str | None:
    """The reason a survivor (its module and diff) is equivalent, or None."""
    before, after = changed_lines(diff)
    for context, reason in equivalent.get((module, before, after), []):
        if context in (diff or ""):
            return reason
    return None


def key(v: dict) -> tuple[int, str, int]:
    return v["line"], v["operator"], v["occurrence"]


def load(folder: Path) -> list[tuple[dict, dict | None]]:
    """Each module's summary in a results folder, with its first pass's when it was re-run."""
    out = []
    for path in sorted(folder.glob("*.json")):
        if path.stem.endswith(".first"):
            continue
        first = path.with_name(f"{path.stem}.first.json")
        out.append((json.loads(path.read_text()), json.loads(first.read_text()) if first.exists() else None))
    if not out:
        raise SystemExit(f"{folder}: no summaries (run the driver with --out {folder} first)")
    return out


TABLE_HEAD = [
    "| module | mutants after the filter | run | killed | timed out | survived | of which equivalent | "
    "score | of the non-equivalent | time |",
    "|---|---|---|---|---|---|---|---|---|---|",
]


def row(name: str, pool: object, counts: dict, seconds: float, bold: bool = False) -> str:
    killed = counts["killed"] + counts["timeout"]
    cells = [
        name,
        str(pool),
        str(counts["run"]),
        str(counts["killed"]),
        str(counts["timeout"]),
        str(counts["survived"]),
        str(counts["equivalent"]),
        percent(killed, counts["run"]),
        percent(killed, counts["run"] - counts["equivalent"]),
        f"{seconds / 60:.1f} min",
    ]
    if bold:
        cells = [f"**{c}**" if c else c for c in cells]
    return "| " + " | ".join(cells) + " |"


def render(result_dirs: list[Path]) -> str:
    """The tables of docs/mutation.md, from the JSON summaries of each results folder."""
    equivalent = equivalents()
    fields = ("run", "killed", "timeout", "survived", "equivalent")
    lines: list[str] = []
    grand = dict.fromkeys(fields, 0)
    grand_seconds = 0.0
    for folder in result_dirs:
        summaries = load(folder)
        seeds = sorted({s["seed"] for s, _ in summaries})
        sizes = sorted({s["sample"] for s, _ in summaries})
        lines += [f"### Seed {', '.join(map(str, seeds))}, a sample of {'/'.join(map(str, sizes))} a module", ""]
        lines += TABLE_HEAD
        total = dict.fromkeys(fields, 0)
        seconds_all = 0.0
        listed: list[str] = []
        since: list[str] = []
        for s, first in summaries:
            counts = {k: s[k] for k in fields if k != "equivalent"}
            counts["equivalent"] = 0
            for v in survivors(s):
                before, after = changed_lines(v["diff"])
                reason = equivalence(equivalent, s["module"], v["diff"])
                counts["equivalent"] += reason is not None
                verdict = f"equivalent: {reason}" if reason else "**needs a test**"
                listed.append(f"- {s['module']}:{v['line']} `{before}` to `{after}`: {verdict}")
            seconds = s["seconds"] + (first["seconds"] if first else 0.0)
            if first:
                now = {key(v): v for v in s["mutants"]}
                for v in survivors(first):
                    after_rerun = now.get(key(v), {})
                    if after_rerun.get("outcome") in ("killed", "timeout"):
                        before, after = changed_lines(v["diff"])
                        by = after_rerun.get("killed_by") or after_rerun["outcome"]
                        since.append(f"- {s['module']}:{v['line']} `{before}` to `{after}`: `{by}`")
            lines.append(row(s["module"], s["pool"], counts, seconds))
            for k in fields:
                total[k] += counts[k]
            seconds_all += seconds
        lines.append(row("all", "", total, seconds_all, bold=True))
        firsts = [first if first else s for s, first in summaries]
        if any(first for _, first in summaries):
            first_run = sum(f["run"] for f in firsts)
            first_killed = sum(f["killed"] + f["timeout"] for f in firsts)
            first_left = [(f["module"], v) for f in firsts for v in survivors(f)]
            first_equivalent = sum(equivalence(equivalent, module, v["diff"]) is not None for module, v in first_left)
            lines += [
                "",
                f"The first pass killed {first_killed} of {first_run} ({percent(first_killed, first_run)} raw, "
                f"{percent(first_killed, first_run - first_equivalent)} of the non-equivalent) and left "
                f"{len(first_left)} survivors, {first_equivalent} of them equivalent; after the tests written for "
                f"the others, {len(since)} are killed (the test that fails first on each):",
                "",
                *since,
            ]
        lines += ["", "Survivors now:", "", *(listed or ["- none"]), ""]
        for k in fields:
            grand[k] += total[k]
        grand_seconds += seconds_all
    if len(result_dirs) > 1:
        lines += ["### All samples", "", *TABLE_HEAD, row("all", "", grand, grand_seconds, bold=True), ""]
    return "\n".join(lines).rstrip()


def percent(part: int, whole: int) -> str:
    return f"{100.0 * part / whole:.1f} %" if whole else "-"


def bring_up_to_head(clone: Path) -> None:
    """Fast-forward a clone to the repository's HEAD."""
    (clone / "mutation.toml").unlink(missing_ok=True)  # the copy of an older run; the repository's now tracks it
    subprocess.run(["git", "-C", str(clone), "pull", "-q", "--ff-only", str(REPO), "HEAD"], check=True)


def keep_only_lines_of(session: Path, clone: Path, module_path: str, wanted: set[tuple[str, str]]) -> int:
    """Mark skipped every pending mutant except those of an operator on a source line (stripped) in
    ``wanted``: the first pass's survivors found again by their line's text, which survives edits
    elsewhere in the module that move it.  Returns how many are kept."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    lines = (clone / module_path).read_text().splitlines()
    with use_db(str(session), WorkDB.Mode.open) as db:
        pending = list(db.pending_work_items)
        drop = [
            w.job_id
            for w in pending
            if (w.mutations[0].operator_name, lines[w.mutations[0].start_pos[0] - 1].strip()) not in wanted
        ]
        db.set_multiple_results(drop, WorkResult(worker_outcome=WorkerOutcome.SKIPPED, output=NOT_SAMPLED))
        return len(pending) - len(drop)


def merge_rerun(first: dict, rerun: dict) -> dict:
    """The first pass's summary with each survivor's outcome as the re-run found it (matched by
    operator and the diff's original and mutated line); a survivor not found again stays one."""
    found: dict[tuple[str, tuple[str, str]], list[dict]] = {}
    for v in rerun["mutants"]:
        if v.get("diff"):
            found.setdefault((v["operator"], changed_lines(v["diff"])), []).append(v)
    merged = json.loads(json.dumps(first))
    for v in survivors(merged):
        # the same mutation of the same text may stand on several lines: the one nearest the old line
        candidates = found.get((v["operator"], changed_lines(v["diff"])), [])
        again = min(candidates, key=lambda c: abs(c["line"] - v["line"]), default=None)
        if again is not None:
            v["outcome"] = again["outcome"]
            if "killed_by" in again:
                v["killed_by"] = again["killed_by"]
    for k in ("killed", "survived", "timeout"):
        merged[k] = sum(v["outcome"] == k for v in merged["mutants"])
    merged["score"] = round(100.0 * (merged["killed"] + merged["timeout"]) / merged["run"], 1)
    merged["seconds"] = rerun["seconds"]
    return merged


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
    ap.add_argument("--rerun-survivors", action="store_true", help="run an earlier pass's survivors again (--workdir)")
    ap.add_argument("--write-doc", action="store_true", help="write docs/mutation.md's tables from --results, and stop")
    ap.add_argument(
        "--results", type=Path, action="append", help="a results folder for --write-doc (default: each of RESULTS)"
    )
    args = ap.parse_args()

    if args.write_doc:
        folders = args.results or sorted(p for p in RESULTS.iterdir() if p.is_dir())
        write_between_markers(DOC, BEGIN, END, render(folders))
        return
    config = tomllib.loads((REPO / "mutation.toml").read_text())
    names = args.module or list(config["modules"])
    if args.rerun_survivors and args.workdir is None:
        raise SystemExit("--rerun-survivors needs the --workdir of the earlier run")
    work = args.workdir or Path(tempfile.mkdtemp(prefix="heapflow-mutation-"))
    args.out = args.out or work / "results"
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"mutating clones under {work}; summaries in {args.out}", flush=True)
    cr, crf = cosmic_ray_exe("cosmic-ray"), cosmic_ray_exe("cr-filter-operators")

    for name in names:
        mod = config["modules"][name]
        # a clone a module: two sessions may run side by side (each mutates its own copy)
        clone = work / f"clone-{name}"
        cfg, session = work / f"{name}.toml", work / f"{name}.sqlite"
        first = args.out / f"{name}.first.json"
        if args.rerun_survivors:
            if not (session.exists() and (args.out / f"{name}.json").exists()):
                print(f"{name}: no earlier pass in {work}; skipped", flush=True)
                continue
            if not first.exists():
                shutil.copy(args.out / f"{name}.json", first)
            bring_up_to_head(clone)
            session = work / f"{name}.rerun.sqlite"
        if not clone.exists():
            subprocess.run(["git", "clone", "-q", str(REPO), str(clone)], check=True)
        if clone.resolve() == REPO:
            raise SystemExit("refusing to mutate the working tree")
        shutil.copy(REPO / "mutation.toml", clone / "mutation.toml")
        missing = [t for t in mod["tests"] if not (clone / t).exists()]
        if missing:  # pytest would fail on every mutant, and each would count as killed
            raise SystemExit(f"{name}: test files {missing} are not in the clone (commit them first)")
        write_config(cfg, config["cosmic-ray"], mod["path"], mod["tests"], args.python)
        # the clone's heapflow, not an installed (editable) one, and a compiled-kernel cache of its own
        env = dict(os.environ, HEAPFLOW_CACHE_DIR=str(work / f"cache-{name}"), PYTHONPATH=str(clone))
        if not session.exists() or session.stat().st_size == 0:  # a new session (or an empty file)
            subprocess.run([cr, "init", str(cfg), str(session)], cwd=clone, check=True, env=env)
            subprocess.run([crf, str(session), str(cfg)], cwd=clone, check=True, env=env)
            if args.rerun_survivors:
                before = json.loads(first.read_text())
                wanted = {(v["operator"], changed_lines(v["diff"])[0]) for v in survivors(before)}
                kept = keep_only_lines_of(session, clone, mod["path"], wanted)
                print(f"{name}: {len(wanted)} survivors of the first pass; {kept} mutants on their lines", flush=True)
            else:
                sample(session, args.sample, args.seed)
        t0 = time.monotonic()
        subprocess.run([cr, "exec", str(cfg), str(session)], cwd=clone, check=True, env=env)
        summary = summarise(session, mod["path"], time.monotonic() - t0, args.seed, args.sample, args.rerun_survivors)
        if args.rerun_survivors:
            summary = merge_rerun(json.loads(first.read_text()), summary)
        (args.out / f"{name}.json").write_text(json.dumps(summary, indent=1))
        (args.out / f"{name}.md").write_text(markdown(summary))
        print(markdown(summary), flush=True)
        # cosmic-ray restores each file after its mutant: the clone should be clean again
        subprocess.run(["git", "-C", str(clone), "status", "--short", "--untracked-files=no"], check=False)


if __name__ == "__main__":
    main()
