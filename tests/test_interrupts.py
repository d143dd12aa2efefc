"""Every loop interruptible, every absurd size refused up front (issue 17, item 8).

The compiled loops (the BDF2 stepper, the automaton's pours) return to Python every CHUNK_STEPS steps or
POUR_CHUNK grains, so a SIGINT or SIGTERM is honoured within a second even when the next snapshot is far
away; py-pde's explicit steppers cannot be cut, so a step count beyond numerics.max_steps is refused
before the run; a sweep of more than MAX_MEMBERS members is refused before its members are built.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import wait_for_snapshots

from heapflow import SceneError, load_scene, run, sweep
from heapflow.sweep.plan import MAX_MEMBERS


def start(cwd: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "heapflow", *args], cwd=cwd, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )


def latency(proc: subprocess.Popen[str], how: signal.Signals) -> tuple[float, str]:
    """Seconds from the signal to the process's end, and what it wrote to stderr."""
    sent = time.perf_counter()
    os.kill(proc.pid, how)
    _, err = proc.communicate(timeout=60)
    return time.perf_counter() - sent, err


def test_the_compiled_bdf2_loop_returns_to_python_every_chunk(monkeypatch: pytest.MonkeyPatch) -> None:
    """The stepper calls the compiled loop with a budget of CHUNK_STEPS more steps at a time, so Python (and its
    signal handlers) runs at least every CHUNK_STEPS steps; the run is the same (experiments/trajectory_check.py:
    bit-identical)."""
    from heapflow.engines.pde import bdf2 as face

    calls: list[int] = []
    real = face.integrate

    def counting(*args):
        before = int(args[11]["steps"][0])
        status = real(*args)
        calls.append(int(args[11]["steps"][0]) - before)
        return status

    monkeypatch.setattr(face, "integrate", counting)
    scene = load_scene("lead-beads", {"numerics.nx": 40, "output.interval": 2000.0, "numerics.t_end": 2000.0})
    run(scene)
    assert max(calls) <= face.CHUNK_STEPS
    assert sum(calls) > 2 * face.CHUNK_STEPS and len(calls) >= sum(calls) // face.CHUNK_STEPS


@pytest.mark.slow
@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_compiled_bdf2_loop_within_a_second(tmp_path: Path, how: signal.Signals) -> None:
    """nx = 3200 with one snapshot at the start and none until t_end: the whole run is one compiled call of
    several seconds (it used to be: the signal waited for it).  The scene's kernels are compiled first, by a
    small run of the same composition, so that the signal finds the loop running, not the compiler.  (nx = 800
    took about 8 s when this was written; since b860b4f it takes 1.4 s, and the signal found it finished.)"""
    run(load_scene("lead-beads", {"numerics.nx": 20, "numerics.t_end": 10.0}))  # compiles into the shared cache
    one_call = ("--set", "numerics.nx=3200", "--set", "output.interval=20000")
    proc = start(tmp_path, "run", "lead-beads", "-o", "r.nc", "--quiet", *one_call)
    wait_for_snapshots(tmp_path / "r.nc.part", 1, proc)
    time.sleep(2.0)  # into the loop (the run takes 10 to 13 s, warm)
    assert proc.poll() is None, "the run ended before the signal: the test needs a longer one"
    seconds, err = latency(proc, how)
    assert seconds < 1.0
    assert proc.returncode == 130, err


def test_a_signal_stops_the_automatons_pour_within_a_second(tmp_path: Path) -> None:
    """10^12 grains in one snapshot interval: one pour that would never end (it could not be stopped)."""
    endless = ("--set", "automaton.grains=1000000000000", "--set", "automaton.snapshot_every=1000000000000")
    proc = start(tmp_path, "run", "lead-beads", "-o", "a.nc", "--quiet", "--set", "engine=automaton", *endless)
    wait_for_snapshots(tmp_path / "a.nc.part", 1, proc)
    time.sleep(1.0)
    assert proc.poll() is None
    seconds, err = latency(proc, signal.SIGINT)
    assert seconds < 1.0
    assert proc.returncode == 130 and "interrupted" in err, err


def test_an_explicit_step_that_cannot_reach_t_end_in_the_budget_is_refused(cli, tmp_path: Path) -> None:
    """`--set numerics.solver=euler --set numerics.dt=1e-9`: 2e13 steps in py-pde's compiled loop, which no
    signal reaches (it ran at 100 % CPU for 300 s and more); refused in one line before anything runs."""
    result = cli("run", "lead-beads", "--set", "numerics.solver=euler", "--set", "numerics.dt=1e-9", cwd=tmp_path)
    result.assert_refused("numerics.dt: 1e-09 s needs 2e+13 steps")
    assert "numerics.max_steps = 2000000" in result.stderr and not list(tmp_path.iterdir())


def test_a_sweep_of_too_many_members_is_refused_before_it_is_planned() -> None:
    """`--vary source.drop_height=0:1:1000000` was still planning after 120 s."""
    scene = load_scene("lead-beads", {"numerics.nx": 20})
    count = int(MAX_MEMBERS**0.5) + 1
    started = time.perf_counter()
    with pytest.raises(SceneError, match=rf"--vary: {count} x {count} = {count * count} members, more than"):
        sweep(
            scene,
            {
                "source.drop_height": [0.01 + 1e-6 * i for i in range(count)],
                "material.restitution": [0.3 + 1e-4 * i for i in range(count)],
            },
            progress=False,
        )
    assert time.perf_counter() - started < 5.0  # refused before 10^5 member scenes are built
