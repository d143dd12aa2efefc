"""Start-up time of the command line: the median wall time of N fresh processes.

Measures ``heapflow --help``, ``heapflow scenes`` and ``python -c "import heapflow"`` beside
``python -c pass`` (the interpreter's own start-up, the floor), each run ``--repeat`` times in a
fresh process, and prints the medians.  With ``--write`` it also replaces the table between the
marker comments of docs/performance.md (section "Start-up time").

    python experiments/bench_startup.py              # print the table
    python experiments/bench_startup.py --write      # and update docs/performance.md

The console script is the one next to the running interpreter (``heapflow`` in the venv's bin);
it falls back to ``python -m heapflow``.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "performance.md"
BEGIN = "<!-- bench_startup: begin (written by experiments/bench_startup.py --write) -->"
END = "<!-- bench_startup: end -->"

#: The budget of the issue: ``heapflow --help`` and ``heapflow scenes`` under half a second.
BUDGET = 0.5


def _console_script() -> list[str]:
    script = Path(sys.executable).with_name("heapflow")
    if script.is_file():
        return [str(script)]
    found = shutil.which("heapflow")
    return [found] if found else [sys.executable, "-m", "heapflow"]


def commands() -> dict[str, list[str]]:
    heapflow = _console_script()
    return {
        "python -c pass (floor)": [sys.executable, "-c", "pass"],
        'python -c "import heapflow"': [sys.executable, "-c", "import heapflow"],
        "heapflow --help": [*heapflow, "--help"],
        "heapflow scenes": [*heapflow, "scenes"],
    }


def measure(argv: Sequence[str], repeat: int) -> list[float]:
    """Wall times of ``repeat`` fresh processes of ``argv`` (after one unmeasured warm-up run)."""
    env = dict(os.environ)
    subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True, env=env)
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True, env=env)
        times.append(time.perf_counter() - started)
    return times


def table(results: dict[str, list[float]], repeat: int) -> str:
    lines = [
        f"Median wall time of {repeat} fresh processes each "
        f"({platform.python_implementation()} {platform.python_version()}, {os.cpu_count()} cores, "
        f"{time.strftime('%Y-%m-%d', time.gmtime())}; budget {BUDGET:g} s for `--help` and `scenes`):",
        "",
        "| command | median | min | max |",
        "| --- | ---: | ---: | ---: |",
    ]
    for name, times in results.items():
        lines.append(f"| `{name}` | {statistics.median(times):.3f} s | {min(times):.3f} s | {max(times):.3f} s |")
    return "\n".join(lines)


def write_doc(text: str, doc: Path = DOC) -> None:
    """Replace the text between the markers of ``doc`` (appending a section with them if missing)."""
    content = doc.read_text() if doc.exists() else ""
    block = f"{BEGIN}\n{text}\n{END}"
    if BEGIN in content and END in content:
        head, _, rest = content.partition(BEGIN)
        _, _, tail = rest.partition(END)
        content = head + block + tail
    else:
        content = content.rstrip("\n") + "\n\n## Start-up time\n\n" + block + "\n"
    doc.write_text(content)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--repeat", type=int, default=11, help="fresh processes per command (default 11)")
    parser.add_argument("--write", action="store_true", help=f"update the table in {DOC.relative_to(ROOT)}")
    args = parser.parse_args(argv)
    results = {name: measure(cmd, args.repeat) for name, cmd in commands().items()}
    text = table(results, args.repeat)
    print(text)
    if args.write:
        write_doc(text)
        print(f"\nwrote the table into {DOC}")
    slow = [n for n in ("heapflow --help", "heapflow scenes") if statistics.median(results[n]) >= BUDGET]
    if slow:
        print(f"\nover the {BUDGET:g} s budget: {', '.join(slow)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
