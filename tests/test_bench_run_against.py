"""experiments/bench_run.py --against REV: its command line, the worker's result line, the same-error
check and the table, on made-up worker results (no subprocess, no heapflow run: the comparison itself
is a measurement, run by hand, docs/performance.md)."""

from __future__ import annotations

import importlib.util
import json
import math
import shutil
import subprocess
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _bench_run() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_run", ROOT / "experiments" / "bench_run.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench_run = _bench_run()


def test_command_line_of_against() -> None:
    """--against with repeated --set keeps every override in order, as text (REV's tree parses them);
    --repeat is left unset so that each mode has its own default; --worker is not in the help."""
    args = bench_run.parser().parse_args(
        ["--against", "826af8b", "--set", "numerics.nx=100", "--set", "numerics.rtol=1e-5", "--write"]
    )
    assert (args.against, args.scene, args.repeat, args.rounds, args.write, args.worker) == (
        "826af8b",
        "lead-beads",
        None,
        2,
        True,
        False,
    )
    assert args.overrides == ["numerics.nx=100", "numerics.rtol=1e-5"]
    assert "--worker" not in bench_run.parser().format_help()
    assert bench_run.parser().parse_args([]).against is None  # the default mode stays the default


def test_worker_result_line_is_found_among_other_output() -> None:
    """The last line with the prefix is the result, whatever else the worker printed (a warning, a
    progress line); a NaN deviation (no steady state) survives the round trip as NaN."""
    result = {"walls": [0.4, 0.38], "deviation_from_analytic": [math.nan, 1.865e-3], "stop_reason": ["a", "b"]}
    earlier = bench_run.WORKER_PREFIX + json.dumps({"walls": [9.0]})
    stdout = "\n".join(
        ["UserWarning: something", earlier, "progress 50 %", bench_run.WORKER_PREFIX + json.dumps(result), ""]
    )
    parsed = bench_run.parse_worker_output(stdout)
    assert parsed["walls"] == [0.4, 0.38] and parsed["stop_reason"] == ["a", "b"]
    assert math.isnan(parsed["deviation_from_analytic"][0]) and parsed["deviation_from_analytic"][1] == 1.865e-3
    with pytest.raises(ValueError, match="no result line"):
        bench_run.parse_worker_output("Traceback (most recent call last):\n  ...\nImportError: no heapflow\n")
    with pytest.raises(ValueError, match="not a JSON object"):
        bench_run.parse_worker_output(bench_run.WORKER_PREFIX + "[1, 2]")


def test_same_error_is_relative_1e_6() -> None:
    """Two steady shapes' deviations agree to 1e-6 relative (a steady shape's time error, bench_run's
    SAME_ERROR_RTOL): 5e-7 apart yes, 2e-6 apart no; NaN (a side not steady) never agrees; the scale is the
    larger one, so the check is symmetric."""
    d = 1.864981856e-3
    assert bench_run.same_error(d, d * (1 + 5e-7)) and bench_run.same_error(d * (1 + 5e-7), d)
    assert not bench_run.same_error(d, d * (1 + 2e-6)) and not bench_run.same_error(d * (1 + 2e-6), d)
    assert not bench_run.same_error(math.nan, d) and not bench_run.same_error(d, math.nan)


def _side(walls: list[float], deviation: float, warmup: float = 9.0) -> dict:
    return {
        "walls": walls,
        "warmup": warmup,
        "deviation_from_analytic": [deviation] * len(walls),
        "stop_reason": ["steady: the profile translated rigidly"] * len(walls),
        "t_reached": [1310.0] * len(walls),
        "solver": "auto (bdf2: compiled variable-step BDF2, Newton on the banded Jacobian)",
        "bdf2": {"steps": 6625, "newton_iterations": 34939, "jacobians": 1105},
    }


def test_table_takes_the_median_over_every_round() -> None:
    """The median is over all timed runs of all of a side's processes (here 0.5 s and 0.4 s, each of
    five walls in two processes, not either process's own median; ratio 1.25); deviations differing
    by 1e-5 relative are said not to be the same error."""
    args = bench_run.parser().parse_args(["--against", "826af8b", "--repeat", "2", "--set", "numerics.nx=100"])
    names = {"new": "working tree", "old": "826af8b"}
    d = 1.864981856e-3
    results = {
        "new": [_side([0.6, 0.5, 0.45], d), _side([0.9, 0.4], d)],
        "old": [_side([0.4, 0.3, 0.5], d * (1 + 1e-5)), _side([0.35, 0.45], d * (1 + 1e-5))],
    }
    lines = bench_run.against_table(args, names, results, 2)
    assert lines[0].startswith("`python experiments/bench_run.py --against 826af8b --repeat 2 --set numerics.nx=100`")
    new_row = next(line for line in lines if line.startswith("| working tree"))
    old_row = next(line for line in lines if line.startswith("| 826af8b"))
    assert "| 0.500 s |" in new_row and "| auto: bdf2 |" in new_row and "| 9.0 9.0 |" in new_row
    assert "| 0.400 s |" in old_row and "steady, t = 1310 s" in old_row
    assert "**working tree / 826af8b: 1.25**" in lines[-1]
    assert "do NOT agree to 1e-06 relative" in lines[-1]
    results["old"] = [_side([0.4, 0.3, 0.5], d), _side([0.35, 0.45], d)]
    assert "agree to 1e-06 relative (the same error" in bench_run.against_table(args, names, results, 2)[-1]


def test_solver_name_is_the_auto_choice() -> None:
    assert bench_run.solver_name("auto (bdf2: compiled variable-step BDF2, Newton)") == "auto: bdf2"
    assert bench_run.solver_name("persistent-bdf") == "persistent-bdf"


def test_doc_has_the_against_block_once() -> None:
    """--write replaces the text between the markers; write_between_markers refuses unless each is there once."""
    text = (ROOT / "docs" / "performance.md").read_text()
    assert text.count(bench_run.AGAINST_BEGIN) == 1 and text.count(bench_run.AGAINST_END) == 1
    assert text.index(bench_run.AGAINST_BEGIN) < text.index(bench_run.AGAINST_END)


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="not a git checkout")
def test_unpack_gives_the_revisions_heapflow(tmp_path: Path) -> None:
    """REV's heapflow/ unpacked by git archive is REV's, file for file (here HEAD's __init__.py)."""
    bench_run._unpack("HEAD", tmp_path)
    shown = subprocess.run(
        ["git", "-C", str(ROOT), "show", "HEAD:heapflow/__init__.py"], capture_output=True, check=True
    ).stdout
    assert (tmp_path / "heapflow" / "__init__.py").read_bytes() == shown
    assert not (tmp_path / "tests").exists()  # heapflow only
