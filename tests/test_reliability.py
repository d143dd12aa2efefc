"""Reliability: interruption (Ctrl-C, SIGTERM, SIGKILL), resume, overwrite protection, clear refusals.

A run to be killed is a real `heapflow run` in a subprocess (a signal needs a process of its own); the
commands before and after it, and the refusals, run in-process through heapflow.cli.main (the `cli`
fixture, tests/conftest.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from helpers import wait_for_snapshots

from heapflow import OutputFileError, load_scene, open_output, run

SCENE = {"numerics.nx": 40}  # steady at about t = 1250 s, a few seconds of wall time
#: The killed runs' snapshots every 2 s (about 650 to the steady state, each record fsynced): the
#: signal after the 30th must find the run going.  At the default 10 s (130 records, 0.4 s of wall
#: time) it once came as the run finished, in CI under load: run.nc complete, exit 0.
KILLED = ("--set", "output.interval=2")


def start_run(cwd: Path, *extra: str) -> subprocess.Popen[str]:
    args = ["run", "lead-beads", "-o", "run.nc", "--quiet", "--set", "numerics.nx=40", *extra]
    return subprocess.Popen(
        [sys.executable, "-m", "heapflow", *args], cwd=cwd, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> xr.Dataset:
    return run(load_scene("lead-beads", {**SCENE, "output.interval": 2.0}), tmp_path_factory.mktemp("full") / "run.nc")


@pytest.mark.parametrize(
    "how",
    [
        # SIGTERM takes Ctrl-C's path (io.signals.sigterm_as_interrupt); its clean stop is checked in the
        # default run by test_a_partial_file_is_neither_clobbered_nor_resumed_for_another_scene and
        # test_a_record_cut_short_does_not_count, the resume to the same state by the other two here
        pytest.param(signal.SIGTERM, marks=pytest.mark.slow),
        signal.SIGKILL,
        # Ctrl-C's path is SIGTERM's (above); the fast run keeps SIGKILL, which no handler sees
        pytest.param(signal.SIGINT, marks=pytest.mark.slow),
    ],
)
def test_killed_run_keeps_its_snapshots_and_resumes_to_the_same_state(
    cli, tmp_path: Path, how: signal.Signals, uninterrupted: xr.Dataset
) -> None:
    part = tmp_path / "run.nc.part"
    for _attempt in range(3):
        proc = start_run(tmp_path, *KILLED)
        wait_for_snapshots(part, 30, proc)
        os.kill(proc.pid, how)
        proc.communicate(timeout=60)
        # exit status 0: the signal came after the run had finished (the ~600 records after the 30th take
        # about 1.2 s; a poller starved by two busy workers can miss that, seen once in 2026-12-24's suite).
        # That run proves nothing about a signal, so it is run again; a signal that lands gives -9 or the
        # interrupt's status, never 0.
        if proc.returncode != 0:
            break
        (tmp_path / "run.nc").unlink()
    assert proc.returncode != 0, "the signal found the run finished three times"
    assert not (tmp_path / "run.nc").exists()  # never a half-written file under the final name
    with open_output(part) as cut:  # readable, whatever the signal (a record cut short by SIGKILL is left out)
        kept = cut.sizes["t"]
        assert kept >= 30
        np.testing.assert_array_equal(cut["t"].values, uninterrupted["t"].values[:kept])
        if how != signal.SIGKILL:
            assert cut.attrs["stop_reason"].startswith("interrupted")
    resumed = cli(
        "run", "lead-beads", "-o", "run.nc", "--quiet", "--set", "numerics.nx=40", *KILLED, "--resume", cwd=tmp_path
    )
    assert resumed.returncode == 0, resumed.stderr
    assert not part.exists()
    with xr.open_dataset(tmp_path / "run.nc") as done:
        assert done.attrs["stop_reason"].startswith("steady") and done.attrs["resumed_at"]
        # the resume goes on from the solver checkpoint beside the partial file (the BDF2 loop's whole state
        # at a snapshot): the same steps, so the same numbers bit for bit, and the steady state confirmed
        # at the same snapshot
        np.testing.assert_array_equal(done["t"].values, uninterrupted["t"].values)
        np.testing.assert_array_equal(done["height"].values, uninterrupted["height"].values)
        np.testing.assert_array_equal(done["steady_shape"].values, uninterrupted["steady_shape"].values)
        assert float(done["translation_speed"]) == float(uninterrupted["translation_speed"])


def test_existing_output_is_not_overwritten(cli, tmp_path: Path) -> None:
    out = tmp_path / "s.nc"
    assert cli("steady", "lead-beads", "-o", "s.nc", cwd=tmp_path).returncode == 0
    before = out.read_bytes()
    proc = cli("steady", "lead-beads", "-o", "s.nc", cwd=tmp_path)
    assert proc.returncode == 2 and "exists; pass --overwrite" in proc.stderr and "Traceback" not in proc.stderr
    assert out.read_bytes() == before
    assert cli("steady", "lead-beads", "-o", "s.nc", "--overwrite", cwd=tmp_path).returncode == 0
    proc = cli("run", "lead-beads", "-o", "s.nc", "--quiet", "--set", "numerics.nx=20", cwd=tmp_path)
    assert proc.returncode == 2 and "exists; pass --overwrite" in proc.stderr


#: Runs that a test signals mid-way: a record every simulated second, each synced to disk (about 1300
#: records to the steady state), so that the run is still going when the signal comes; at the
#: default interval a warm run ends within a second, and a signal sent after 5 records can miss it.
SLOW = ("--set", "output.interval=1")


def test_a_partial_file_is_neither_clobbered_nor_resumed_for_another_scene(cli, tmp_path: Path) -> None:
    # never steady (dh/dt is not uniform to 1e-14) and a record every 0.1 s: the run goes on for 11 880 records
    # (16 s) before it stops at a floor, so the signal cannot come after its end (twice the run finished
    # first, exit 0: once in CI with records synced three times each, and on 2026-12-25 with a record a
    # second, 1 300 records in 1.8 s on a warm cache)
    proc = start_run(tmp_path, "--set", "output.interval=0.1", "--set", "numerics.steady_tol=1e-14")
    wait_for_snapshots(tmp_path / "run.nc.part", 3, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    # SIGTERM stops the run as Ctrl-C does: exit 130, one line, a readable partial file that says so
    assert proc.returncode == 130 and len(err.splitlines()) == 1 and err.startswith("heapflow: interrupted"), err
    with open_output(tmp_path / "run.nc.part") as cut:
        assert cut.sizes["t"] >= 3 and cut.attrs["stop_reason"].startswith("interrupted")
    again = cli("run", "lead-beads", "-o", "run.nc", "--quiet", "--set", "numerics.nx=40", *SLOW, cwd=tmp_path)
    assert again.returncode == 2 and "pass --resume to continue it or --overwrite" in again.stderr
    other = cli("run", "lead-beads", "-o", "run.nc", "--quiet", "--set", "numerics.nx=20", "--resume", cwd=tmp_path)
    assert other.returncode == 2 and "written for another scene" in other.stderr
    assert len(other.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("content", [b"", b"garbage, not netCDF", "truncated"])
def test_resume_refuses_a_corrupt_partial_file(cli, tmp_path: Path, content: bytes | str) -> None:
    part = tmp_path / "run.nc.part"
    if content == "truncated":
        ds = run(load_scene("lead-beads", {"numerics.nx": 20, "numerics.t_end": 30.0}), tmp_path / "whole.nc")
        data = (tmp_path / "whole.nc").read_bytes()
        part.write_bytes(data[: len(data) // 3])
        del ds
    else:
        part.write_bytes(content)
    proc = cli("run", "lead-beads", "-o", "run.nc", "--quiet", "--resume", cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.startswith("heapflow: error: --resume") and len(proc.stderr.strip().splitlines()) == 1


def test_resume_without_a_partial_file(cli, tmp_path: Path) -> None:
    """--resume alone ends any interrupted run: killed before its partial file was made, it is started."""
    small = ("--set", "numerics.nx=20", "--set", "numerics.t_end=30")
    proc = cli("run", "lead-beads", "-o", "run.nc", "--quiet", *small, "--resume", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == "heapflow: warning: nothing to resume at 'run.nc.part': starting the run"
    with xr.open_dataset(tmp_path / "run.nc") as done:
        assert float(done["t"][0]) == 0.0 and "resumed_at" not in done.attrs
    with pytest.raises(OutputFileError, match="not resumable"):
        run(load_scene("lead-beads", {"engine": "automaton"}), tmp_path / "a.nc", resume=True)


def test_a_run_too_large_to_write_is_refused_before_it_starts(cli, tmp_path: Path) -> None:
    proc = cli(
        "run",
        "lead-beads",
        "-o",
        "big.nc",
        "--quiet",
        "--set",
        "numerics.nx=100000",
        "--set",
        "output.interval=0.001",
        cwd=tmp_path,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    line = proc.stderr.strip()
    assert line.startswith("heapflow: error: output.interval: the run would write up to")
    assert "snapshots x" in line and "output.max_bytes" in line and len(line.splitlines()) == 1
    assert not list(tmp_path.iterdir())  # nothing was started
    huge = cli("steady", "lead-beads", "--set", "numerics.nx=100000000", "--set", "output.max_bytes=1e8", cwd=tmp_path)
    assert huge.returncode == 2 and "numerics.nx: the steady would" in huge.stderr


def test_the_memory_guard_uses_what_the_machine_has(monkeypatch: pytest.MonkeyPatch) -> None:
    from heapflow import SceneError
    from heapflow.engines import PDEEngine
    from heapflow.scene import resources

    monkeypatch.setattr(resources, "available_memory", lambda: 40_000_000)
    scene = load_scene("lead-beads")  # 2001 snapshots x 902 values x 8 bytes = 14 MB, under half of 40 MB
    assert PDEEngine.output_size(scene).bytes == 2001 * 902 * 8
    resources.check_resources(scene, "run", PDEEngine.output_size(scene))
    finer = load_scene("lead-beads", {"output.interval": 1.0})
    with pytest.raises(SceneError, match=r"would need about .* of memory .* available"):
        resources.check_resources(finer, "run", PDEEngine.output_size(finer))


@pytest.mark.slow
def test_a_record_cut_short_does_not_count(cli, tmp_path: Path) -> None:
    """SIGKILL between a record's fields and its time leaves the time at the fill value: readers and
    --resume stop before that record (found by the kill test above, once in several runs).  Slow (7 s:
    two processes); the default run checks the same in-process, tests/test_write_path.py's
    test_a_record_whose_fields_never_reached_the_disk_does_not_count."""
    import netCDF4

    from heapflow.io import complete_records

    path = tmp_path / "run.nc"
    proc = start_run(tmp_path, *SLOW)
    wait_for_snapshots(tmp_path / "run.nc.part", 5, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    # SIGTERM stops the run as Ctrl-C does: exit 130, one line, a readable partial file that says so
    assert proc.returncode == 130 and len(err.splitlines()) == 1 and err.startswith("heapflow: interrupted"), err
    part = tmp_path / "run.nc.part"
    with open_output(part) as cut:
        assert cut.sizes["t"] >= 5 and cut.attrs["stop_reason"].startswith("interrupted")
    with netCDF4.Dataset(part, "a") as nc:  # imitate the kill: fields of one more record, no time
        k = len(nc.dimensions["t"])
        nc["height"][k, :] = nc["height"][k - 1, :]
    with open_output(part) as ds:
        assert ds.sizes["t"] == k and float(ds["t"][-1]) < 1e30
    assert complete_records([0.0, 10.0, 9.969209968386869e36]) == 2
    assert complete_records([0.0, 10.0, 5.0]) == 2
    resumed = cli(
        "run", "lead-beads", "-o", "run.nc", "--quiet", "--set", "numerics.nx=40", *SLOW, "--resume", cwd=tmp_path
    )
    assert resumed.returncode == 0, resumed.stderr
    with xr.open_dataset(path) as done:
        assert np.all(np.diff(done["t"].values) == 1.0)
