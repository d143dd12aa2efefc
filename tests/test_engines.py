"""The Engine interface: engines by name, one driver for all, and an interrupted run interrupted for every engine.

Ctrl-C (or SIGTERM) stops an automaton run as it stops a pde run: the stop reason starts with
"interrupted", the partial file keeps the snapshots written, ``heapflow run`` exits with 130, and a
sweep member is "interrupted", never "done".  The pde engine's own cases are in tests/test_run.py
(test_interrupted_run_keeps_its_snapshots) and tests/test_reliability.py (signals to a subprocess).
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
import xarray as xr
from helpers import wait_for_snapshots

from heapflow import OutputFileError, RunError, load_scene, run
from heapflow.engines import (
    ENGINES,
    AutomatonEngine,
    EngineError,
    Outcome,
    PDEEngine,
    Progress,
    ResumeError,
    Snapshot,
    make_engine,
)
from heapflow.engines import automaton as automaton_module
from heapflow.io import open_output
from heapflow.model import CellGrid
from heapflow.scene import OutputSize

AUTOMATON = {"engine": "automaton", "automaton.grains": 20_000, "automaton.snapshot_every": 1000}
AUTOMATON_ARGS = [
    "--set",
    "engine=automaton",
    "--set",
    "automaton.grains=20000",
    "--set",
    "automaton.snapshot_every=1000",
]


def interrupt_pour_after(monkeypatch: pytest.MonkeyPatch, snapshots: int) -> None:
    """Ctrl-C in the automaton's loop once ``snapshots`` snapshots are out (the first is before any pour)."""
    original = automaton_module.Automaton.pour
    calls = {"n": 0}

    def pour(self: automaton_module.Automaton, grains: int) -> None:
        calls["n"] += 1
        if calls["n"] >= snapshots:
            raise KeyboardInterrupt
        original(self, grains)

    monkeypatch.setattr(automaton_module.Automaton, "pour", pour)


def interrupt_pde_after(monkeypatch: pytest.MonkeyPatch, snapshots: int) -> None:
    from heapflow.engines.pde import trackers

    original = trackers.SnapshotTracker.handle
    calls = {"n": 0}

    def handle(self: Any, field: Any, t: float) -> None:
        calls["n"] += 1
        if calls["n"] > snapshots:
            raise KeyboardInterrupt
        original(self, field, t)

    monkeypatch.setattr(trackers.SnapshotTracker, "handle", handle)


# --------------------------------------------------------------------------------------------
# the registry and the protocol
# --------------------------------------------------------------------------------------------


def test_engines_are_found_by_the_scenes_name() -> None:
    assert ENGINES == {"pde": PDEEngine, "automaton": AutomatonEngine}
    pde = make_engine(load_scene("lead-beads", {"numerics.nx": 20}))
    auto = make_engine(load_scene("lead-beads", AUTOMATON))
    assert isinstance(pde, PDEEngine) and isinstance(auto, AutomatonEngine)
    assert pde.resumable and not auto.resumable
    assert (pde.steady_window, pde.window) == ("detected", 4)  # the steady tracker's confirm + 1 snapshots
    assert (auto.steady_window, auto.window) == ("last", 11)  # the last half of the 21 snapshots
    assert pde.state_shape == (3, 10) and auto.state_shape is None
    assert pde.grid.nx == 20 and auto.grid.nx == 100
    assert auto.names == ("height", "slope")  # the automaton has no energy


def test_the_pde_engine_refuses_a_resume_past_t_end() -> None:
    engine = PDEEngine(load_scene("lead-beads", {"numerics.nx": 20, "numerics.t_end": 20.0}))
    state = engine.model.initial_state()
    with pytest.raises(ResumeError, match=r"already reached numerics\.t_end = 20 s"):
        engine.restore(np.array([0.0, 10.0, 20.0]), np.array([state, state, state]), {})


class FakeEngine:
    """A made-up engine: a profile that rises at ``speed`` everywhere, one snapshot a second."""

    name: ClassVar[str] = "fake"
    title: ClassVar[str] = "heapflow fake run"
    resumable: ClassVar[bool] = False
    steady_window: ClassVar[Any] = "last"
    speed = 1e-3
    interrupt_at: int | None = None
    fail_at: int | None = None

    @staticmethod
    def output_size(scene: Any) -> OutputSize:
        return OutputSize(6, 10, "automaton.grains")

    def __init__(self, scene: Any) -> None:
        self.grid = CellGrid(width=0.1, nx=10, source_x=0.05)
        self.names = ("height",)
        self.state_shape = None
        self.dx = self.grid.dx
        self.window = 3
        self.progress = Progress(5, "s", "fake")

    def restore(self, times: Any, states: Any) -> list[Snapshot]:
        raise ResumeError("fake runs do not resume")

    def run(self, emit: Any) -> Outcome:
        shape = -np.abs(self.grid.distance)
        for k in range(6):
            if k == self.interrupt_at:
                return Outcome("at the fake's step", interrupted=True, attrs={"steps": str(k)})
            if k == self.fail_at:
                raise EngineError(f"failed at t = {k:g} s: the fake broke")
            h = shape + self.speed * k
            emit(Snapshot(float(k), {"height": h}, h, None, float(k)))
        return Outcome("the fake ran its course", attrs={"steps": "6"})


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> type[FakeEngine]:
    """FakeEngine registered as the automaton (a scene's engine is one of the known names)."""
    monkeypatch.setitem(ENGINES, "automaton", FakeEngine)
    monkeypatch.setattr(FakeEngine, "interrupt_at", None)
    monkeypatch.setattr(FakeEngine, "fail_at", None)
    return FakeEngine


def test_the_driver_runs_any_engine(fake: type[FakeEngine], tmp_path: Path) -> None:
    ds = run(load_scene("lead-beads", AUTOMATON), tmp_path / "f.nc")
    assert ds.sizes["t"] == 6 and ds.attrs["stop_reason"] == "the fake ran its course" and ds.attrs["steps"] == "6"
    assert ds.attrs["title"].startswith("heapflow fake run: ")
    assert float(ds["translation_speed"]) == pytest.approx(fake.speed, rel=1e-12)
    assert "steady_time" not in ds and "deviation_from_analytic" not in ds  # a "last" window claims no detection
    assert ds.attrs["unavailable_variables"] == "energy, slope"
    assert (tmp_path / "f.nc").is_file() and not (tmp_path / "f.nc.part").exists()


def test_the_driver_keeps_an_interrupted_fake_run(fake: type[FakeEngine], tmp_path: Path) -> None:
    fake.interrupt_at = 4
    ds = run(load_scene("lead-beads", AUTOMATON), tmp_path / "f.nc")
    assert ds.sizes["t"] == 4
    assert ds.attrs["stop_reason"] == (
        "interrupted (Ctrl-C or SIGTERM) at the fake's step; fake runs are not resumable, run again"
    )
    assert not (tmp_path / "f.nc").exists() and (tmp_path / "f.nc.part").is_file()


def test_the_driver_keeps_a_failed_fake_run(fake: type[FakeEngine], tmp_path: Path) -> None:
    fake.fail_at = 2
    with pytest.raises(RunError, match=r"failed at t = 2 s: the fake broke; 2 snapshots kept in .*f.nc.part"):
        run(load_scene("lead-beads", AUTOMATON), tmp_path / "f.nc")
    with open_output(tmp_path / "f.nc.part") as back:
        assert back.sizes["t"] == 2 and back.attrs["stop_reason"] == "failed at t = 2 s: the fake broke"


def test_interrupted_before_the_first_snapshot_is_a_plain_interrupt(fake: type[FakeEngine], tmp_path: Path) -> None:
    fake.interrupt_at = 0
    with pytest.raises(KeyboardInterrupt):
        run(load_scene("lead-beads", AUTOMATON), tmp_path / "f.nc")
    with open_output(tmp_path / "f.nc.part") as back:
        assert back.sizes["t"] == 0 and back.attrs["stop_reason"].startswith("interrupted")


# --------------------------------------------------------------------------------------------
# Ctrl-C and SIGTERM stop an automaton run like a pde run
# --------------------------------------------------------------------------------------------


def test_ctrl_c_stops_an_automaton_run_like_a_pde_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    interrupt_pour_after(monkeypatch, 3)
    path = tmp_path / "a.nc"
    ds = run(load_scene("lead-beads", AUTOMATON), path)
    assert ds.sizes["t"] == 3
    reason = ds.attrs["stop_reason"]
    assert reason.startswith("interrupted (Ctrl-C or SIGTERM) after 2000 grains"), reason
    assert "not resumable" in reason and "translation_speed" not in ds
    assert not path.exists()  # never a half-written file under the final name
    scene = load_scene("lead-beads", AUTOMATON)
    grain_time = scene.material.jump_length**2 / scene.source.flux
    with open_output(tmp_path / "a.nc.part") as back:
        assert back.sizes["t"] == 3 and back.attrs["stop_reason"] == reason
        np.testing.assert_allclose(back["t"].values, np.arange(3) * 1000 * grain_time, rtol=1e-15)
        np.testing.assert_array_equal(back["height"].values, ds["height"].values)
    # the partial file is not clobbered, and the automaton does not resume
    with pytest.raises(OutputFileError, match="an interrupted run left"):
        run(load_scene("lead-beads", AUTOMATON), path)
    with pytest.raises(OutputFileError, match="not resumable"):
        run(load_scene("lead-beads", AUTOMATON), path, resume=True)


def test_ctrl_c_in_memory_returns_what_was_computed(monkeypatch: pytest.MonkeyPatch) -> None:
    interrupt_pour_after(monkeypatch, 4)
    ds = run(load_scene("lead-beads", AUTOMATON))
    assert ds.sizes["t"] == 4 and ds.attrs["stop_reason"].startswith("interrupted")
    assert ds.attrs["grains_poured"] == "3000"


@pytest.mark.parametrize("engine", ["pde", "automaton"])
def test_cli_exits_130_on_an_interrupted_run_of_either_engine(
    engine: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    from heapflow.cli import main

    if engine == "pde":
        interrupt_pde_after(monkeypatch, 3)
        args = ["--set", "numerics.nx=20"]
    else:
        interrupt_pour_after(monkeypatch, 3)
        args = AUTOMATON_ARGS
    monkeypatch.chdir(tmp_path)
    assert main(["run", "lead-beads", *args, "-o", "a.nc", "--quiet"]) == 130
    err = capfd.readouterr().err
    assert err.startswith("heapflow: interrupted") and "3 snapshots kept in a.nc.part" in err, err
    assert not (tmp_path / "a.nc").exists()
    with open_output(tmp_path / "a.nc.part") as back:
        assert back.sizes["t"] == 3 and back.attrs["stop_reason"].startswith("interrupted (Ctrl-C or SIGTERM)")


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_an_automaton_run_with_exit_130_and_a_partial_file(tmp_path: Path, how: signal.Signals) -> None:
    # a billion grains, a snapshot every 20000: minutes of pouring, stopped after a few snapshots
    args = [
        "--set",
        "engine=automaton",
        "--set",
        "automaton.grains=1000000000",
        "--set",
        "automaton.snapshot_every=20000",
    ]
    proc = subprocess.Popen(
        [sys.executable, "-m", "heapflow", "run", "lead-beads", *args, "-o", "a.nc", "--quiet"],
        cwd=tmp_path,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    part = tmp_path / "a.nc.part"
    try:
        wait_for_snapshots(part, 3, proc)
        proc.send_signal(how)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and err.startswith("heapflow: interrupted") and len(err.splitlines()) == 1, err
    assert not (tmp_path / "a.nc").exists()
    with open_output(part) as cut:
        assert cut.sizes["t"] >= 3 and cut.attrs["stop_reason"].startswith("interrupted (Ctrl-C or SIGTERM) after")


# --------------------------------------------------------------------------------------------
# a sweep member whose run is interrupted is not done
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("engine", ["pde", "automaton"])
@pytest.mark.parametrize("to_file", [False, True], ids=["memory", "file"])
def test_an_interrupted_member_is_not_done(
    engine: str, to_file: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from heapflow.sweep.member import run_member

    if engine == "pde":
        scene = load_scene("lead-beads", {"numerics.nx": 20})
        interrupt_pde_after(monkeypatch, 3)
    else:
        scene = load_scene("lead-beads", AUTOMATON)
        interrupt_pour_after(monkeypatch, 3)
    path = str(tmp_path / "member.nc") if to_file else None
    result = run_member(scene.to_toml(), scene.name, path)
    assert result.status == "interrupted", result
    assert "translation_speed" not in result.values and result.steady_shape is None
    if to_file:
        assert not (tmp_path / "member.nc").exists()
        with xr.open_dataset(tmp_path / "member.nc.part") as back:
            assert back.sizes["t"] == 3 and back.attrs["stop_reason"].startswith("interrupted")


def test_a_finished_automaton_member_is_done() -> None:
    from heapflow.sweep.member import run_member

    scene = load_scene("lead-beads", AUTOMATON)
    result = run_member(scene.to_toml(), scene.name, None)
    assert result.status == "done" and result.stop_reason == "poured automaton.grains = 20000 grains"
    assert result.value("translation_speed") == pytest.approx(scene.source.flux / scene.cell.width, rel=1e-9)
