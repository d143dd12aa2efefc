"""The energy jump law's validity bound: a first jump too long for the cell is said, with its number."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import xarray as xr

from heapflow import load_scene, run, steady_profile
from heapflow.model import ModelValidityWarning, jump_law_validity
from heapflow.model.validity import MAX_JUMP_FRACTION, first_jump, wall_distance

#: The issue's case: lead beads, beta = 1, Z0 = 14 cm; the first jump is 0.2 + 14 = 14.2 cm.
LONG_JUMPS = {"material.jump_law": "energy", "material.jump_growth": 1.0, "source.drop_height": 0.14}
#: A short, coarse run: enough to write the file and its attributes.
QUICK = {"numerics.nx": 40, "numerics.t_end": 20.0, "output.interval": 10.0}


def test_issue_case_warns_with_the_number() -> None:
    scene = load_scene("lead-beads", LONG_JUMPS)
    assert first_jump(scene) == pytest.approx(0.142)
    assert wall_distance(scene) == pytest.approx(0.1)  # a centre pour: half the 20 cm cell
    text = jump_law_validity(scene)
    assert text is not None and "\n" not in text
    assert "14.2 cm" in text and "1.42" in text and "10 cm" in text and f"{MAX_JUMP_FRACTION:g}" in text


def test_side_pour_measures_to_the_far_wall() -> None:
    # delta(Z0) = 0.2 + 0.5 * 4 = 2.2 cm: 0.22 of the 10 cm half cell, 0.11 of the 20 cm cell
    centre = load_scene("lead-beads", {**LONG_JUMPS, "material.jump_growth": 0.5, "source.drop_height": 0.04})
    side = load_scene(
        "lead-beads", {**LONG_JUMPS, "material.jump_growth": 0.5, "source.drop_height": 0.04, "source.position": "side"}
    )
    assert wall_distance(side) == pytest.approx(0.2)
    assert "0.22 of the 10 cm" in (jump_law_validity(centre) or "")
    assert "0.11 of the 20 cm" in (jump_law_validity(side) or "")


@pytest.mark.parametrize(
    "overrides",
    [
        {},  # constant jumps, Z0 = 5 cm
        {"source.drop_height": 0.14},  # constant jumps at the largest Z0
        {"material.jump_law": "energy", "material.jump_growth": 0.1},  # the energy-law scene: 0.7 cm of 10 cm
    ],
    ids=["constant", "constant-z0-14cm", "energy-default"],
)
def test_scenes_within_the_bound_do_not_warn(overrides: dict[str, object]) -> None:
    scene = load_scene("lead-beads", overrides)
    assert jump_law_validity(scene) is None
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelValidityWarning)
        ds = steady_profile(scene)
    assert "warnings" not in ds.attrs


def test_steady_profile_carries_the_warning() -> None:
    with pytest.warns(ModelValidityWarning, match="14.2 cm") as caught:
        ds = steady_profile(load_scene("lead-beads", LONG_JUMPS))
    assert len([w for w in caught if issubclass(w.category, ModelValidityWarning)]) == 1
    assert caught[0].filename == __file__  # pointed at the caller
    assert "14.2 cm" in ds.attrs["warnings"]


def test_run_file_carries_the_warning(tmp_path: Path) -> None:
    path = tmp_path / "long.nc"
    with pytest.warns(ModelValidityWarning, match="14.2 cm") as caught:
        run(load_scene("lead-beads", {**LONG_JUMPS, **QUICK}), path)
    assert len([w for w in caught if issubclass(w.category, ModelValidityWarning)]) == 1
    assert caught[0].filename == __file__
    with xr.open_dataset(path) as ds:
        assert "14.2 cm" in ds.attrs["warnings"]


def test_run_to_steady_state_warns_once() -> None:
    """A run that reaches the steady state computes its scene's steady profile too: one warning all the same."""
    scene = load_scene(
        "lead-beads",
        {"dynamics.mobility": 1.0, "material.jump_law": "energy", "material.jump_growth": 0.3, "numerics.nx": 50},
    )
    with pytest.warns(ModelValidityWarning, match="1.7 cm") as caught:
        ds = run(scene)
    assert "deviation_from_analytic" in ds  # the steady profile was computed
    assert len([w for w in caught if issubclass(w.category, ModelValidityWarning)]) == 1
    assert "0.17 of the 10 cm" in ds.attrs["warnings"]


def test_run_within_the_bound_has_no_warnings_attribute(tmp_path: Path) -> None:
    path = tmp_path / "ok.nc"
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelValidityWarning)
        run(load_scene("lead-beads", {"material.jump_law": "energy", "material.jump_growth": 0.1, **QUICK}), path)
    with xr.open_dataset(path) as ds:
        assert "warnings" not in ds.attrs


def test_cli_says_it_on_stderr(tmp_path: Path) -> None:
    sets = [a for key, value in LONG_JUMPS.items() for a in ("--set", f"{key}={value}")]
    proc = subprocess.run(
        [sys.executable, "-m", "heapflow", "steady", "lead-beads", *sets, "-o", str(tmp_path / "s.nc")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "14.2 cm" in proc.stderr


def test_z0_rim_table_in_the_docs_is_the_data_file() -> None:
    """docs/paper-claims.md's z0_rim table is what experiments/z0_rim.py writes from experiments/z0_rim.nc."""
    import importlib

    root = Path(__file__).resolve().parent.parent
    sys.path.insert(0, str(root / "experiments"))
    try:
        z0_rim = importlib.import_module("z0_rim")
    finally:
        sys.path.remove(str(root / "experiments"))
    doc = (root / "docs" / "paper-claims.md").read_text()
    block = doc.partition(z0_rim.BEGIN)[2].partition(z0_rim.END)[0].strip()
    with xr.open_dataset(root / "experiments" / "z0_rim.nc") as data:
        assert block == z0_rim.table(data.load())
