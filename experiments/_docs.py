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
