"""The tables of docs/model.md that a script writes from a data file equal that data file, row by row."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "model.md"
EXPERIMENTS = ROOT / "experiments"


def between(begin: str, end: str) -> list[str]:
    """The lines of docs/model.md between the marker comment starting with ``begin`` and the one ``end``."""
    text = DOC.read_text()
    match = re.search(rf"^{re.escape(begin)}[^\n]*-->\n(.*?)^{re.escape(end)}", text, re.S | re.M)
    assert match, f"docs/model.md has no {begin} ... {end} block"
    return match.group(1).strip().splitlines()


def span(cell: str) -> tuple[float, float]:
    """``"0.100 - 0.115"`` or ``"0.150"`` as (first, last)."""
    parts = [float(p) for p in cell.split(" - ")]
    return parts[0], parts[-1]


def test_staircase_table_equals_its_data() -> None:
    """Every row of the devil's staircase table: its r range is a run of consecutive r of
    automaton_staircase.nc, every slope in it rounds to the row's slope (within the plateau tolerance
    of 1e-3 and the printed 3 decimals), theta_c at its ends is the data's; the rows cover every r in
    order, and neighbouring rows are different plateaus."""
    lines = between("<!-- staircase table:", "<!-- staircase table: end -->")
    assert lines[0].startswith("| r |") and lines[1].startswith("| ---")
    with xr.open_dataset(EXPERIMENTS / "automaton_staircase.nc") as ds:
        rs, slopes, theta = (ds[n].values for n in ("restitution", "automaton_slope", "theta_c"))
    index, previous = 0, None
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        (r0, r1), slope, (t0, t1) = span(cells[0]), float(cells[1]), span(cells[2])
        assert rs[index] == pytest.approx(r0, abs=5e-4), line
        last = index + int(np.sum(rs[index:] <= r1 + 5e-4))
        assert rs[last - 1] == pytest.approx(r1, abs=5e-4), line
        run = slopes[index:last]
        assert np.all(np.abs(run - slope) <= 1e-3 + 5e-4), (line, run)
        assert theta[index] == pytest.approx(t0, abs=5e-4) and theta[last - 1] == pytest.approx(t1, abs=5e-4), line
        if previous is not None:
            assert abs(slopes[index] - previous) > 1e-3, f"{line}: the same plateau as the row before"
        previous, index = slope, last
    assert index == len(rs), "the table stops before the data's last r"


def test_height_step_table_equals_its_data() -> None:
    """The slope-against-height-step table: every r's theta_c and slopes are automaton_height_step.nc's."""
    lines = between("<!-- height step trend:", "<!-- height step trend: end -->")
    with xr.open_dataset(EXPERIMENTS / "automaton_height_step.nc") as ds:
        steps = ds["height_step"].values
        header = [c.strip() for c in lines[0].strip("|").split("|")][2:]
        assert [1 / float(h.split("= ")[1].replace("1/", "")) if "/" in h.split("= ")[1] else 1.0 for h in header] == (
            pytest.approx(steps.tolist())
        )
        rows = [line for line in lines[2:] if line.startswith("|")]
        assert len(rows) == ds.sizes["restitution"]
        for i, line in enumerate(rows):
            cells = [float(c) for c in line.strip("|").split("|")]
            assert cells[0] == pytest.approx(float(ds["restitution"][i]), abs=0.05)
            assert cells[1] == pytest.approx(float(ds["theta_c"][i]), abs=5e-5)
            np.testing.assert_allclose(cells[2:], ds["automaton_slope"][i].values, atol=5e-5)


def test_mutation_report_tables_are_the_stored_summaries() -> None:
    """docs/mutation.md's results block is what experiments/mutation_report.py --write-doc writes
    from the JSON summaries kept in experiments/mutation_results/ (no number typed by hand)."""
    import importlib.util
    import sys

    sys.path.insert(0, str(EXPERIMENTS))
    try:
        spec = importlib.util.spec_from_file_location("mutation_report", EXPERIMENTS / "mutation_report.py")
        assert spec and spec.loader
        report = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(report)
    finally:
        sys.path.remove(str(EXPERIMENTS))
    folders = sorted((EXPERIMENTS / "mutation_results").iterdir())
    assert folders, "no stored mutation summaries"
    text = (ROOT / "docs" / "mutation.md").read_text()
    block = text.split(report.BEGIN, 1)[1].split(report.END, 1)[0].strip()
    assert block == report.render(folders)
