"""Tables in docs/ written by the scripts that measure them: the text between two marker lines."""

from __future__ import annotations

from pathlib import Path


def write_between_markers(doc: Path, begin: str, end: str, text: str) -> None:
    """Replace what stands between the marker lines ``begin`` and ``end`` of ``doc`` (each there once)."""
    content = doc.read_text()
    if content.count(begin) != 1 or content.count(end) != 1:
        raise SystemExit(f"{doc}: expected one {begin!r} and one {end!r}")
    head, _, rest = content.partition(begin)
    _, _, tail = rest.partition(end)
    doc.write_text(f"{head}{begin}\n{text}\n{end}{tail}")


def measured_at() -> str:
    """Where and when a table was measured: ``"HEAD abc1234 (2026-12-24)"``, ``"+ changes"`` when the tree is dirty.

    Written into the table's own line, so that the prose around a table never has to say it (and go stale).
    """
    import subprocess
    import time

    root = Path(__file__).parent.parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", "heapflow"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return time.strftime("%Y-%m-%d", time.gmtime())
    return f"HEAD {head}{' + changes to heapflow/' if dirty else ''} ({time.strftime('%Y-%m-%d', time.gmtime())})"
